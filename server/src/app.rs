//! The application: opens the store, starts the workers and the lease reaper, serves REST and
//! gRPC, and shuts everything down on one signal with a deadline.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use axum::response::IntoResponse;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinSet;
use tower_http::trace::{DefaultMakeSpan, DefaultOnResponse, TraceLayer};
use tracing::{Level, error, info, warn};

use crate::api::serve::{self, ConnectionLimits};
use crate::api::{self, auth, auth::Guard, auth::Tokens};
use crate::config::Config;
use crate::queue;
use crate::result_writer::ResultWriter;
use crate::run_control::StopReason;
use crate::service::Service;
use crate::storage::{FAULT_LOG_INTERVAL, Throttle, warn_fault};
use crate::store::Store;
use crate::worker::{self, Phase, WorkerContext};

/// How long runs stopped at the end of the grace period get to hand themselves back.
const HANDBACK_DEADLINE: Duration = Duration::from_secs(5);

/// A built application: configuration checked, tokens loaded, listeners bound (port 0 resolves
/// here).
pub struct Application {
    config: Config,
    tokens: Tokens,
    listener: TcpListener,
    grpc_listener: Option<TcpListener>,
    tls: Option<tokio_rustls::TlsAcceptor>,
}

impl Application {
    /// Validates the configuration, loads the tokens and binds the listeners.
    pub async fn build(config: Config) -> anyhow::Result<Application> {
        config.validate().map_err(anyhow::Error::msg)?;
        let tokens = Tokens::load(&config)?;
        auth::check_exposure(&config, &tokens)?;
        let tls = api::tls::acceptor(&config)?;
        let listener = bind(config.listen).await?;
        let grpc_listener = match config.grpc_listen {
            Some(address) => Some(bind(address).await?),
            None => None,
        };
        Ok(Application {
            config,
            tokens,
            listener,
            grpc_listener,
            tls,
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

    /// Serves REST and gRPC on the listener (and gRPC alone on the gRPC listener) until
    /// `shutdown` completes or a background task dies. Then: stop taking work, let running runs
    /// finish within the grace period, stop the rest and hand them back to the queue. A dead
    /// background task takes readiness down at once and ends the process with an error.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let Application {
            config,
            tokens,
            listener,
            grpc_listener,
            tls,
        } = self;
        log_access(&config, &tokens);
        let guard = Guard::new(&config, tokens);
        let service = open_service(&config).await?;
        let mut background = Background::start(&service);
        let grpc = api::grpc_services(service.clone()).await?;
        let (stop, stop_rx) = watch::channel(false);
        let listeners = Listeners {
            main: listener,
            grpc: grpc_listener,
            tls,
        };
        let servers = serve_all(&service, &grpc, guard, listeners, stop_rx)?;

        let ending = background.supervise(shutdown).await;
        if let Ending::TaskDied(cause) = &ending {
            error!(%cause, "a background task died: not ready, shutting down");
        }
        info!(
            "shutting down: no new work; running runs get {:?}",
            config.shutdown_grace()
        );
        service.stop_accepting();
        grpc.health
            .set_not_serving::<crate::pb::experiments_server::ExperimentsServer<api::grpc::GrpcApi>>()
            .await;
        let _ = stop.send(true);
        background.drain(&service).await;
        close_servers(servers).await;
        service.store().close().await;
        info!("stopped");
        match ending {
            Ending::Signal => Ok(()),
            Ending::TaskDied(cause) => Err(anyhow::anyhow!("a background task died: {cause}")),
        }
    }
}

async fn bind(address: SocketAddr) -> anyhow::Result<TcpListener> {
    TcpListener::bind(address)
        .await
        .with_context(|| format!("binding {address}"))
}

fn log_access(config: &Config, tokens: &Tokens) {
    if !tokens.is_empty() {
        info!(
            tokens = tokens.len(),
            reads = if config.auth_reads { "closed" } else { "open" },
            "API tokens required for writes"
        );
    }
}

/// Opens the store, returns leases that expired while the server was down, and builds the
/// service on it.
async fn open_service(config: &Config) -> anyhow::Result<Service> {
    let location = crate::store::Location::parse(&config.database);
    let store = Store::open_with_traces(
        &location,
        config.read_connections,
        config.trace_dir.as_deref(),
    )
    .await
    .with_context(|| format!("opening the database {}", location.redacted()))?;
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
    // No worker runs yet: a trace file no row names is an orphan of a crash (see `trace_files`).
    let orphans = store
        .sweep_trace_files()
        .await
        .context("removing orphaned trace files")?;
    if orphans > 0 {
        info!(
            orphans,
            "trace files no stored trace names removed at start-up"
        );
    }
    let service = Service::new(store, config.clone());
    service.telemetry().runs_requeued(reaped.requeued.len());
    Ok(service)
}

/// A worker-only node (`rovlab-server worker`): workers, the lease reaper and the cross-node
/// relay on a shared PostgreSQL store, and no API port; Prometheus metrics on `metrics_listen`
/// when given. It shuts down like the API node: SIGTERM lets running runs finish within the grace
/// period, then hands the rest back to the queue.
pub async fn run_worker_node(
    config: Config,
    metrics_listen: Option<SocketAddr>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate().map_err(anyhow::Error::msg)?;
    let location = crate::store::Location::parse(&config.database);
    if !location.is_shared() {
        anyhow::bail!(
            "a worker-only node needs a shared PostgreSQL store (--database postgres://...); {} \
             is a SQLite file, which only the one host that owns it can use: run `rovlab-server` \
             (API and workers) there instead",
            location.redacted()
        );
    }
    if config.worker_count() == 0 {
        anyhow::bail!("--workers must be at least 1 on a worker-only node");
    }
    let metrics = match metrics_listen {
        Some(address) => Some(bind(address).await?),
        None => None,
    };
    let service = open_service(&config).await?;
    let mut background = Background::start(&service);
    let (stop, stop_rx) = watch::channel(false);
    let mut servers = JoinSet::new();
    if let Some(listener) = metrics {
        info!(address = %listener.local_addr()?, "serving Prometheus metrics");
        let limits = ConnectionLimits::from_config(&config);
        let router = metrics_router(service.clone());
        servers.spawn(serve::serve(listener, router, limits, None, stop_rx));
    }
    info!(
        workers = config.worker_count(),
        name = %config.worker_name(),
        database = %location.redacted(),
        "worker node running"
    );
    let ending = background.supervise(shutdown).await;
    if let Ending::TaskDied(cause) = &ending {
        error!(%cause, "a background task died: shutting down");
    }
    info!(
        "shutting down: no new work; running runs get {:?}",
        config.shutdown_grace()
    );
    service.stop_accepting();
    let _ = stop.send(true);
    background.drain(&service).await;
    close_servers(servers).await;
    service.store().close().await;
    info!("stopped");
    match ending {
        Ending::Signal => Ok(()),
        Ending::TaskDied(cause) => Err(anyhow::anyhow!("a background task died: {cause}")),
    }
}

/// `/metrics` alone, for a worker node.
fn metrics_router(service: Service) -> axum::Router {
    axum::Router::new()
        .route(
            "/metrics",
            axum::routing::get(
                |axum::extract::State(service): axum::extract::State<Service>| async move {
                    match service.prometheus().await {
                        Ok(text) => (
                            [(
                                axum::http::header::CONTENT_TYPE,
                                "text/plain; version=0.0.4; charset=utf-8",
                            )],
                            text,
                        )
                            .into_response(),
                        Err(error) => (
                            axum::http::StatusCode::SERVICE_UNAVAILABLE,
                            error.to_string(),
                        )
                            .into_response(),
                    }
                },
            ),
        )
        .with_state(service)
}

/// Why serving ended.
#[derive(Debug, PartialEq)]
enum Ending {
    /// The shutdown future completed.
    Signal,
    /// A worker, the reaper or the checkpointer ended while it should have been running.
    TaskDied(String),
}

/// The workers, the lease reaper and the WAL checkpointer. Dropping it (if the run future is
/// dropped) aborts them.
struct Background {
    tasks: JoinSet<()>,
    phase: watch::Sender<Phase>,
}

impl Background {
    fn start(service: &Service) -> Self {
        let mut tasks = JoinSet::new();
        let (phase, phase_rx) = watch::channel(Phase::Running);
        let (results, writer) = ResultWriter::new(service.store().clone());
        let context = worker_context(service, results);
        for index in 0..service.config().worker_count() {
            tasks.spawn(worker::run_worker(context.clone(), index, phase_rx.clone()));
        }
        drop(context);
        // Ends when the last worker has ended and its last result is stored (an API-only node,
        // `--workers 0`, has none: nothing to write).
        if service.config().worker_count() > 0 {
            tasks.spawn(writer);
        }
        tasks.spawn(reap_periodically(service.clone(), phase_rx.clone()));
        let relay = crate::relay::Relay {
            store: service.store().clone(),
            events: service.events().clone(),
            running: service.running().clone(),
            work: service.work_signal().clone(),
        };
        tasks.spawn(relay.run(phase_rx.clone()));
        tasks.spawn(checkpoint_periodically(
            service.store().clone(),
            phase_rx.clone(),
        ));
        Background { tasks, phase }
    }

    /// Waits for `shutdown`; while running, every task runs until told to stop, so one that ends
    /// (a panic, or a return) is a death.
    async fn supervise(&mut self, shutdown: impl Future<Output = ()>) -> Ending {
        supervise(&mut self.tasks, shutdown).await
    }

    /// Tells the tasks to stop taking work and waits for the running runs within the grace
    /// period; then stops the rest and hands them back to the queue.
    async fn drain(mut self, service: &Service) {
        let _ = self.phase.send(Phase::Draining);
        let deadline = tokio::time::Instant::now() + service.config().shutdown_grace();
        let drained = tokio::time::timeout_at(deadline, async {
            while let Some(joined) = self.tasks.join_next().await {
                if let Err(error) = joined {
                    warn!(%error, "a worker task failed");
                }
            }
        })
        .await;
        if drained.is_ok() {
            return;
        }
        warn!(
            runs = service.running().len(),
            "grace period over: stopping runs and handing them back to the queue"
        );
        service.running().stop_all(StopReason::Shutdown);
        if tokio::time::timeout(HANDBACK_DEADLINE, async {
            while self.tasks.join_next().await.is_some() {}
        })
        .await
        .is_err()
        {
            warn!("some runs did not stop in time; their leases will expire and they will rerun");
        }
    }
}

async fn supervise(tasks: &mut JoinSet<()>, shutdown: impl Future<Output = ()>) -> Ending {
    tokio::select! {
        _ = shutdown => Ending::Signal,
        Some(joined) = tasks.join_next() => Ending::TaskDied(match joined {
            Ok(()) => "a task returned while the server was running".to_owned(),
            Err(error) if error.is_panic() => format!("a task panicked: {}", panic_message(error.into_panic())),
            Err(error) => error.to_string(),
        }),
    }
}

fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|text| text.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".to_owned())
}

/// Every request gets a span (method, path; never headers, which carry tokens), then the token
/// check and the rate limit, then its route.
fn layered(router: axum::Router, guard: &Arc<Guard>) -> axum::Router {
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
}

/// The bound listeners and the TLS they serve with (none: plaintext).
struct Listeners {
    main: TcpListener,
    grpc: Option<TcpListener>,
    tls: Option<tokio_rustls::TlsAcceptor>,
}

/// Starts serving REST and gRPC on the main listener, and gRPC alone on the gRPC one, until
/// `stop`.
fn serve_all(
    service: &Service,
    grpc: &api::GrpcServices,
    guard: Arc<Guard>,
    listeners: Listeners,
    stop: watch::Receiver<bool>,
) -> anyhow::Result<JoinSet<()>> {
    let Listeners {
        main: listener,
        grpc: grpc_listener,
        tls,
    } = listeners;
    let config = service.config();
    let limits = ConnectionLimits::from_config(config);
    let router = layered(
        api::rest::router(service.clone())
            .merge(api::figures::router(service.clone()))
            .merge(api::edits::router(service.clone()))
            .merge(api::sampled_figures::router(service.clone()))
            .merge(api::dashboard::router())
            .merge(grpc.router.clone()),
        &guard,
    );
    info!(
        address = %listener.local_addr()?,
        workers = config.worker_count(),
        database = %crate::store::Location::parse(&config.database).redacted(),
        tls = tls.is_some(),
        "serving REST and gRPC"
    );
    let mut servers = JoinSet::new();
    servers.spawn(serve::serve(
        listener,
        router,
        limits,
        tls.clone(),
        stop.clone(),
    ));
    if let Some(grpc_listener) = grpc_listener {
        info!(address = %grpc_listener.local_addr()?, "serving gRPC");
        let grpc_router = layered(grpc.router.clone(), &guard);
        servers.spawn(serve::serve(grpc_listener, grpc_router, limits, tls, stop));
    }
    Ok(servers)
}

/// Waits a little for open connections to finish after `stop`.
async fn close_servers(mut servers: JoinSet<()>) {
    if tokio::time::timeout(HANDBACK_DEADLINE, async {
        while servers.join_next().await.is_some() {}
    })
    .await
    .is_err()
    {
        warn!("some connections were still open at the deadline");
    }
}

/// The parts of the service the workers share with it.
fn worker_context(service: &Service, results: ResultWriter) -> WorkerContext {
    WorkerContext {
        store: service.store().clone(),
        events: service.events().clone(),
        running: service.running().clone(),
        telemetry: service.telemetry().clone(),
        work: service.work_signal().clone(),
        lease: service.config().lease(),
        name: service.config().worker_name().into(),
        run_timeout: service.config().run_timeout(),
        results,
        workers: service.config().worker_count(),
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
        reap_once(&service).await;
    }
}

/// One log line per interval for a failing reaper or checkpointer (a full disk fails them all).
static REAP_LOG: Throttle = Throttle::new(FAULT_LOG_INTERVAL);
static CHECKPOINT_LOG: Throttle = Throttle::new(FAULT_LOG_INTERVAL);
/// A storage fault seen this recently is named in the error of runs the reaper fails.
const FAULT_NOTE_WINDOW: Duration = Duration::from_secs(600);

/// Refunds the attempts of runs whose results the storage refused (see
/// `worker::store_until_lease_ends`), then returns expired leases to the queue.
async fn reap_once(service: &Service) {
    let store = service.store();
    let health = store.health();
    let fault = health.fault_within(FAULT_NOTE_WINDOW);
    let lost = health.take_lost();
    if !lost.is_empty() {
        let cause = fault.as_deref().unwrap_or("the store refused its writes");
        match queue::refund_attempts(store, &lost, cause).await {
            Ok(later) => later.iter().for_each(|token| health.note_lost(token)),
            Err(error) => {
                lost.iter().for_each(|token| health.note_lost(token));
                return warn_fault(&REAP_LOG, health, "refunding attempts", &error);
            }
        }
    }
    let note = fault.map(|cause| format!("; the last storage fault: {cause}"));
    match queue::reap_expired_noting(store, service.config().max_attempts, note.as_deref()).await {
        Ok(reaped) if !reaped.is_empty() => {
            info!(requeued = ?reaped.requeued, failed = ?reaped.failed, "expired leases returned to the queue");
            service.telemetry().runs_requeued(reaped.requeued.len());
        }
        Ok(_) => {}
        Err(error) => warn_fault(&REAP_LOG, health, "re-queueing expired leases", &error),
    }
}

/// How often the WAL is checkpointed and freed pages returned.
const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(200);

/// Keeps the WAL and the database file their size until shutdown (see [`Store::maintain`]).
async fn checkpoint_periodically(store: Store, mut phase: watch::Receiver<Phase>) {
    let mut tick = tokio::time::interval(CHECKPOINT_INTERVAL);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = phase.changed() => return,
        }
        if let Err(error) = store.maintain().await {
            warn_fault(
                &CHECKPOINT_LOG,
                store.health(),
                "checkpointing the WAL",
                &error,
            );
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

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_task_that_dies_ends_supervision_with_its_cause() {
        let mut tasks = JoinSet::new();
        tasks.spawn(std::future::pending::<()>());
        tasks.spawn(async { panic!("cannot convert float seconds to Duration") });
        let ending = supervise(&mut tasks, std::future::pending::<()>()).await;
        assert_eq!(
            ending,
            Ending::TaskDied(
                "a task panicked: cannot convert float seconds to Duration".to_owned()
            )
        );
        let mut tasks = JoinSet::new();
        tasks.spawn(async {});
        let ending = supervise(&mut tasks, std::future::pending::<()>()).await;
        assert!(matches!(ending, Ending::TaskDied(cause) if cause.contains("returned")));
    }

    #[tokio::test]
    async fn the_shutdown_signal_ends_supervision_while_tasks_run() {
        let mut tasks = JoinSet::new();
        tasks.spawn(std::future::pending::<()>());
        assert_eq!(supervise(&mut tasks, async {}).await, Ending::Signal);
    }
}
