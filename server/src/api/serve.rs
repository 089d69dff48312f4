//! Serving connections: HTTP/1.1 and HTTP/2 (REST and gRPC) on one listener, with the limits
//! that keep slow or idle clients from holding the server's sockets.
//!
//! `axum::serve` has no timeouts and no connection cap, so this is hyper-util's auto builder
//! over an accept loop:
//! - at most `max_connections` connections are open; beyond that the listener is not polled, so
//!   new connections wait in the kernel's backlog until a slot frees (probes queue, nothing
//!   starves for file descriptors);
//! - an HTTP/1 request's headers must arrive within `header_read_timeout`;
//! - a request's body must have arrived `request_body_timeout` after its headers, or reading it
//!   fails (the handler answers or gives up; a trickled gRPC body gets an error status, a
//!   trickled HTTP/1 body loses its connection); response bodies are not limited, so streams stay;
//! - a connection that carries no request for `idle_timeout` is closed (an idle TCP connection,
//!   an idle keep-alive connection, an idle HTTP/2 connection however it answers pings); a
//!   request is carried until its response body ends, so long streams stay;
//! - HTTP/2 connections are pinged every `http2_keepalive_interval` and closed when a ping is not
//!   answered within `http2_keepalive_timeout`;
//! - accept errors (`EMFILE` and the like) are retried with a backoff instead of a busy loop.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::ConnectInfo;
use hyper::body::{Body as HttpBody, Frame, Incoming, SizeHint};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};
use tokio::time::{Instant, Sleep};
use tokio_rustls::TlsAcceptor;
use tower::ServiceExt;
use tracing::{debug, warn};

use crate::config::Config;

/// The limits of [`serve`], from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub request_body_timeout: Duration,
    pub idle_timeout: Duration,
    pub http2_keepalive_interval: Duration,
    pub http2_keepalive_timeout: Duration,
}

impl ConnectionLimits {
    pub fn from_config(config: &Config) -> Self {
        ConnectionLimits {
            max_connections: config.max_connections,
            header_read_timeout: config.header_read_timeout(),
            request_body_timeout: config.request_body_timeout(),
            idle_timeout: config.idle_timeout(),
            http2_keepalive_interval: config.http2_keepalive_interval(),
            http2_keepalive_timeout: config.http2_keepalive_timeout(),
        }
    }
}

/// Paths whose request body is a long stream of messages (`rovlab.v1.Cosim`).
const COSIM_PREFIX: &str = "/rovlab.v1.Cosim/";
/// Their body deadline: a week, the longest run's wall-time limit.
const STREAMED_BODY_TIMEOUT: Duration = Duration::from_secs(7 * 24 * 3600);

/// First and longest wait after a failed `accept`.
const ACCEPT_BACKOFF: (Duration, Duration) = (Duration::from_millis(5), Duration::from_secs(1));

/// Serves `router` on `listener` until `stop` turns true; then stops accepting and lets open
/// connections finish (the caller bounds how long it waits).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    tls: Option<TlsAcceptor>,
    mut stop: watch::Receiver<bool>,
) {
    let builder = builder(&limits);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let graceful = GracefulShutdown::new();
    let mut backoff = ACCEPT_BACKOFF.0;
    let stopped = async move {
        let _ = stop.wait_for(|stop| *stop).await;
    };
    tokio::pin!(stopped);
    loop {
        // Wait for a free slot before accepting, so a full server leaves new connections queued.
        let slot = tokio::select! {
            slot = slots.clone().acquire_owned() => slot.expect("the semaphore is never closed"),
            _ = &mut stopped => break,
        };
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    warn!(%error, retry_in = ?backoff, "accepting a connection failed");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(ACCEPT_BACKOFF.1);
                    continue;
                }
            },
            _ = &mut stopped => break,
        };
        backoff = ACCEPT_BACKOFF.0;
        let _ = stream.set_nodelay(true);
        let activity = Activity::new();
        let service = hyper::service::service_fn({
            let router = router.clone();
            let activity = activity.clone();
            let body_timeout = limits.request_body_timeout;
            move |mut request: hyper::Request<hyper::body::Incoming>| {
                let in_flight = activity.begin();
                request.extensions_mut().insert(ConnectInfo(peer));
                // An external controller's request body lasts as long as its run: each of its
                // messages has the action timeout instead.
                let body_timeout = if request.uri().path().starts_with(COSIM_PREFIX) {
                    STREAMED_BODY_TIMEOUT
                } else {
                    body_timeout
                };
                let request = request.map(|body| Body::new(BodyDeadline::new(body, body_timeout)));
                let response = router.clone().oneshot(request);
                async move {
                    let response = response.await?;
                    Ok::<_, Infallible>(response.map(|body| {
                        Body::new(Tracked {
                            body,
                            _in_flight: in_flight,
                        })
                    }))
                }
            }
        });
        let builder = builder.clone();
        let watcher = graceful.watcher();
        let idle_timeout = limits.idle_timeout;
        let handshake_timeout = limits.header_read_timeout;
        let tls = tls.clone();
        tokio::spawn(async move {
            // Over TLS the handshake comes first, within the time a client has for its headers.
            let stream: Box<dyn Io> = match tls {
                None => Box::new(stream),
                Some(acceptor) => {
                    match tokio::time::timeout(handshake_timeout, acceptor.accept(stream)).await {
                        Ok(Ok(stream)) => Box::new(stream),
                        Ok(Err(error)) => return debug!(%peer, %error, "TLS handshake failed"),
                        Err(_) => return debug!(%peer, "TLS handshake timed out"),
                    }
                }
            };
            let connection = builder
                .serve_connection_with_upgrades(TokioIo::new(stream), service)
                .into_owned();
            let connection = watcher.watch(connection);
            tokio::select! {
                result = connection => if let Err(error) = result {
                    debug!(%peer, error = %error, "connection ended with an error");
                },
                _ = activity.idle_for(idle_timeout) => debug!(%peer, "idle connection closed"),
            }
            drop(slot);
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// A connection's byte stream, plain TCP or TLS over it.
trait Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send> Io for T {}

fn builder(limits: &ConnectionLimits) -> auto::Builder<TokioExecutor> {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(limits.http2_keepalive_interval)
        .keep_alive_timeout(limits.http2_keepalive_timeout);
    builder
}

/// A connection's requests: how many are in flight (until their response bodies end) and when
/// the last one began or ended, as ms since `start`.
struct Activity {
    start: Instant,
    last_ms: AtomicU64,
    in_flight: AtomicUsize,
}

impl Activity {
    fn new() -> Arc<Self> {
        Arc::new(Activity {
            start: Instant::now(),
            last_ms: AtomicU64::new(0),
            in_flight: AtomicUsize::new(0),
        })
    }

    fn touch(&self) {
        let elapsed = self.start.elapsed().as_millis() as u64;
        self.last_ms.store(elapsed, Ordering::Relaxed);
    }

    fn last(&self) -> Instant {
        self.start + Duration::from_millis(self.last_ms.load(Ordering::Relaxed))
    }

    fn begin(self: &Arc<Self>) -> InFlight {
        self.in_flight.fetch_add(1, Ordering::Relaxed);
        self.touch();
        InFlight(self.clone())
    }

    /// Completes once no request has been in flight for `timeout`. HTTP/2 pings and TCP
    /// keep-alives do not count: a connection is idle when it carries no request.
    async fn idle_for(self: Arc<Self>, timeout: Duration) {
        loop {
            let deadline = self.last() + timeout;
            let now = Instant::now();
            if self.in_flight.load(Ordering::Relaxed) > 0 {
                tokio::time::sleep(timeout).await;
            } else if now >= deadline {
                return;
            } else {
                tokio::time::sleep_until(deadline).await;
            }
        }
    }
}

/// One request in flight, from its start to the end (or drop) of its response body.
struct InFlight(Arc<Activity>);

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.touch();
        self.0.in_flight.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A response body that holds its request's [`InFlight`] until it ends, so a long stream (server-
/// sent events, a gRPC stream) keeps its connection from being idle.
struct Tracked {
    body: Body,
    _in_flight: InFlight,
}

impl HttpBody for Tracked {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// A request body that fails once it has not ended `timeout` after its request began, so a
/// client trickling a body (a byte a second) cannot hold a request, and its slot, for ever.
struct BodyDeadline {
    body: Incoming,
    timeout: Duration,
    deadline: Pin<Box<Sleep>>,
}

impl BodyDeadline {
    fn new(body: Incoming, timeout: Duration) -> Self {
        BodyDeadline {
            body,
            timeout,
            deadline: Box::pin(tokio::time::sleep(timeout)),
        }
    }
}

/// Why a request body was cut.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within {0:?}")]
struct BodyTimedOut(Duration);

impl HttpBody for BodyDeadline {
    type Data = Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.body).poll_frame(cx) {
            return Poll::Ready(frame.map(|frame| frame.map_err(Into::into)));
        }
        match self.deadline.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Some(Err(BodyTimedOut(self.timeout).into()))),
            Poll::Pending => Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}
