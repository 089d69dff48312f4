//! The application: opens the store, starts the workers and the lease reaper, serves REST and
//! gRPC, and shuts everything down on one signal with a deadline.

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinSet;
use tower_http::trace::{DefaultMakeSpan, DefaultOnResponse, TraceLayer};
use tracing::{Level, info, warn};

use crate::api::{self, auth, auth::Guard, auth::Tokens};
use crate::config::Config;
use crate::queue;
use crate::run_control::StopReason;
use crate::service::Service;
use crate::store::Store;
use crate::worker::{self, Phase, WorkerContext};

/// How long runs stopped at the end of the grace period get to hand themselves back.
const HANDBACK_DEADLINE: Duration = Duration::from_secs(5);

/// A built application with its listeners bound (port 0 resolves here).
pub struct Application {
    config: Config,
    listener: TcpListener,
    grpc_listener: Option<TcpListener>,
}

impl Application {
    /// Validates the configuration and binds the listeners.
    pub async fn build(config: Config) -> anyhow::Result<Application> {
        config.validate().map_err(anyhow::Error::msg)?;
        let tokens = Tokens::load(&config)?;
        auth::check_exposure(&config, &tokens)?;
        let listener = TcpListener::bind(config.listen)
            .await
            .with_context(|| format!("binding {}", config.listen))?;
        let grpc_listener = match config.grpc_listen {
            Some(address) => Some(
                TcpListener::bind(address)
                    .await
                    .with_context(|| format!("binding {address}"))?,
            ),
            None => None,
        };
        Ok(Application {
            config,
            listener,
            grpc_listener,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    pub fn grpc_addr(&self) -> Option<SocketAddr> {
        self.grpc_listener
            .as_ref()
            .map(|l| l.local_addr().expect("a bound listener has an address"))
    }

    /// Serves until `shutdown` completes, then shuts down gracefully.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        run(self.config, self.listener, self.grpc_listener, shutdown).await
    }
}

/// Serves REST and gRPC on `listener` (and gRPC alone on `grpc_listener`) until `shutdown`
/// completes. Then: stop taking work, let running runs finish within the grace period, stop the
/// rest and hand them back to the queue.
pub async fn run(
    config: Config,
    listener: TcpListener,
    grpc_listener: Option<TcpListener>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate().map_err(anyhow::Error::msg)?;
    let tokens = Tokens::load(&config)?;
    auth::check_exposure(&config, &tokens)?;
    if !tokens.is_empty() {
        info!(
            tokens = tokens.len(),
            reads = if config.auth_reads { "closed" } else { "open" },
            "API tokens required for writes"
        );
    }
    let guard = Guard::new(&config, tokens);
    let store = Store::open(&config.database, config.read_connections)
        .await
        .with_context(|| format!("opening the database {}", config.database.display()))?;
    let reaped = queue::reap_expired(&store, config.max_attempts)
        .await
        .context("re-queueing expired leases")?;
    if !reaped.is_empty() {
        info!(
            requeued = reaped.requeued.len(),
            failed = reaped.failed.len(),
            "expired leases returned at start-up"
        );
    }
    let service = Service::new(store.clone(), config.clone());
    service.telemetry().runs_requeued(reaped.requeued.len());

    // Dropping `tasks` (if this future is dropped) aborts the workers and the reaper.
    let mut tasks = JoinSet::new();
    let (phase, phase_rx) = watch::channel(Phase::Running);
    let workers = config.worker_count();
    let context = worker_context(&service);
    for index in 0..workers {
        tasks.spawn(worker::run_worker(context.clone(), index, phase_rx.clone()));
    }
    tasks.spawn(reap_periodically(service.clone(), phase_rx.clone()));
    tasks.spawn(checkpoint_periodically(store.clone(), phase_rx.clone()));

    let grpc = api::grpc_services(service.clone()).await?;
    // Every request gets a span (method, path; never headers, which carry tokens), then the
    // token check and the rate limit, then its route.
    let layered = |router: axum::Router| {
        router
            .layer(axum::middleware::from_fn_with_state(
                guard.clone(),
                auth::guard,
            ))
            .layer(
                TraceLayer::new_for_http()
                    .make_span_with(DefaultMakeSpan::new().level(Level::INFO))
                    .on_request(())
                    .on_response(DefaultOnResponse::new().level(Level::DEBUG)),
            )
    };
    let router = layered(
        api::rest::router(service.clone())
            .merge(api::figures::router(service.clone()))
            .merge(api::sampled_figures::router(service.clone()))
            .merge(api::dashboard::router())
            .merge(grpc.router.clone()),
    );
    let grpc_router = layered(grpc.router.clone());
    let (stop, stop_rx) = watch::channel(false);
    let stopped = move |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|stop| *stop).await;
    };
    info!(address = %listener.local_addr()?, workers, database = %config.database.display(), "serving REST and gRPC");
    let mut servers = JoinSet::new();
    servers.spawn(
        axum::serve(
            listener,
            router.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(stopped(stop_rx.clone()))
        .into_future(),
    );
    if let Some(grpc_listener) = grpc_listener {
        info!(address = %grpc_listener.local_addr()?, "serving gRPC");
        servers.spawn(
            axum::serve(
                grpc_listener,
                grpc_router.into_make_service_with_connect_info::<SocketAddr>(),
            )
            .with_graceful_shutdown(stopped(stop_rx.clone()))
            .into_future(),
        );
    }

    shutdown.await;
    info!(
        "shutting down: no new work; running runs get {:?}",
        config.shutdown_grace()
    );
    service.stop_accepting();
    grpc.health
        .set_not_serving::<crate::pb::experiments_server::ExperimentsServer<api::grpc::GrpcApi>>()
        .await;
    let _ = phase.send(Phase::Draining);
    let _ = stop.send(true);

    let deadline = tokio::time::Instant::now() + config.shutdown_grace();
    let drained = tokio::time::timeout_at(deadline, async {
        while let Some(joined) = tasks.join_next().await {
            if let Err(error) = joined {
                warn!(%error, "a worker task failed");
            }
        }
    })
    .await;
    if drained.is_err() {
        warn!(
            runs = service.running().len(),
            "grace period over: stopping runs and handing them back to the queue"
        );
        service.running().stop_all(StopReason::Shutdown);
        if tokio::time::timeout(HANDBACK_DEADLINE, async {
            while tasks.join_next().await.is_some() {}
        })
        .await
        .is_err()
        {
            warn!("some runs did not stop in time; their leases will expire and they will rerun");
        }
    }
    if tokio::time::timeout(HANDBACK_DEADLINE, async {
        while servers.join_next().await.is_some() {}
    })
    .await
    .is_err()
    {
        warn!("some connections were still open at the deadline");
    }
    drop(tasks);
    drop(servers);
    store.close().await;
    info!("stopped");
    Ok(())
}

/// The parts of the service the workers share with it.
fn worker_context(service: &Service) -> WorkerContext {
    WorkerContext {
        store: service.store().clone(),
        events: service.events().clone(),
        running: service.running().clone(),
        telemetry: service.telemetry().clone(),
        work: service.work_signal().clone(),
        lease: service.config().lease(),
        run_timeout: service.config().run_timeout(),
    }
}

/// Returns expired leases to the queue every `reap_interval` until shutdown.
async fn reap_periodically(service: Service, mut phase: watch::Receiver<Phase>) {
    let mut tick = tokio::time::interval(service.config().reap_interval());
    tick.reset();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = phase.changed() => return,
        }
        match queue::reap_expired(service.store(), service.config().max_attempts).await {
            Ok(reaped) if !reaped.is_empty() => {
                info!(requeued = ?reaped.requeued, failed = ?reaped.failed, "expired leases returned to the queue");
                service.telemetry().runs_requeued(reaped.requeued.len());
            }
            Ok(_) => {}
            Err(error) => warn!(%error, "re-queueing expired leases failed"),
        }
    }
}

/// How often the WAL is copied into the database.
const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);

/// Checkpoints the WAL off the writer connection until shutdown (see [`Store::checkpoint`]).
async fn checkpoint_periodically(store: Store, mut phase: watch::Receiver<Phase>) {
    let mut tick = tokio::time::interval(CHECKPOINT_INTERVAL);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = phase.changed() => return,
        }
        if let Err(error) = store.checkpoint().await {
            warn!(%error, "checkpointing the WAL failed");
        }
    }
}

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = interrupt => {}
        _ = terminate => {}
    }
}
