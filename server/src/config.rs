//! Settings of the service: every knob has a flag, a `ROVLAB_*` environment variable, a documented
//! default and a range check in [`Config::validate`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

#[derive(Debug, Clone, Parser)]
#[command(
    name = "rovlab-server",
    version,
    about = "rovlab experiment service: REST and gRPC over a durable SQLite queue"
)]
pub struct Config {
    /// Address for REST and gRPC (both on one port unless --grpc-listen is given).
    #[arg(long, env = "ROVLAB_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,

    /// Optional separate address for gRPC only (gRPC is still served on --listen too).
    #[arg(long, env = "ROVLAB_GRPC_LISTEN")]
    pub grpc_listen: Option<SocketAddr>,

    /// The store: a SQLite database file (created and migrated on first start), or a
    /// `postgres://user@host/db` URL of a PostgreSQL database that several nodes share (migrated
    /// by whichever starts first; TLS options go in the URL, e.g. `?sslmode=verify-full`).
    #[arg(long, env = "ROVLAB_DATABASE", default_value = "rovlab.db")]
    pub database: PathBuf,

    /// Where a SQLite store keeps the chunk bytes of stored traces, one file per trace (default:
    /// `<database>.traces` beside the database file). Back it up with the database (docs/DEPLOY.md).
    /// PostgreSQL keeps them in its rows.
    #[arg(long, env = "ROVLAB_TRACE_DIR")]
    pub trace_dir: Option<PathBuf>,

    /// Simulation worker threads (default: one per core); 0 serves the API only, for replicas
    /// whose runs execute on worker nodes (`rovlab-server worker`).
    #[arg(long, env = "ROVLAB_WORKERS", default_value_t = cores())]
    pub workers: usize,

    /// This node's name, recorded with each run attempt its workers take (default: hostname:pid).
    #[arg(long = "name", env = "ROVLAB_WORKER_NAME")]
    pub worker_name: Option<String>,

    /// A role other than API and workers together (the default).
    #[command(subcommand)]
    pub role: Option<Role>,

    /// Most runs waiting in the queue; beyond it submissions get 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "ROVLAB_MAX_QUEUE", default_value_t = 10_000)]
    pub max_queue: usize,

    /// Lease a worker holds on a claimed run (s); renewed every third of it.
    #[arg(long, env = "ROVLAB_LEASE_SECONDS", default_value_t = 30.0)]
    pub lease_seconds: f64,

    /// How often expired leases are returned to the queue (s); also done at start-up.
    #[arg(long, env = "ROVLAB_REAP_INTERVAL_SECONDS", default_value_t = 10.0)]
    pub reap_interval_seconds: f64,

    /// Claims of one run after which a run whose worker keeps dying is marked failed.
    #[arg(long, env = "ROVLAB_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,

    /// Wall-clock limit of one run (s); a run over it is stopped and marked failed.
    #[arg(long, env = "ROVLAB_RUN_TIMEOUT_SECONDS", default_value_t = 600.0)]
    pub run_timeout_seconds: f64,

    /// On SIGINT/SIGTERM, how long running runs may take to finish before they are stopped and
    /// put back in the queue (s).
    #[arg(long, env = "ROVLAB_SHUTDOWN_GRACE_SECONDS", default_value_t = 10.0)]
    pub shutdown_grace_seconds: f64,

    /// Largest accepted request body (bytes), REST and gRPC alike.
    #[arg(long, env = "ROVLAB_MAX_BODY_BYTES", default_value_t = 1 << 20)]
    pub max_body_bytes: usize,

    /// Most runs one experiment (or sweep) may create.
    #[arg(long, env = "ROVLAB_MAX_EXPERIMENT_RUNS", default_value_t = 1000)]
    pub max_experiment_runs: usize,

    /// Most samples of one Monte Carlo experiment (`monte_carlo.runs`); every column gets that
    /// many runs, and all of them count against --max-experiment-runs.
    #[arg(long, env = "ROVLAB_MAX_MONTE_CARLO_RUNS", default_value_t = 1000)]
    pub max_monte_carlo_runs: usize,

    /// Connections of the read pool (writes go through a single connection).
    #[arg(long, env = "ROVLAB_READ_CONNECTIONS", default_value_t = 4)]
    pub read_connections: u32,

    /// Log as JSON lines instead of text.
    #[arg(long, env = "ROVLAB_LOG_JSON", default_value_t = false)]
    pub log_json: bool,

    /// File of API tokens, one a line (`#` at the start or after a blank starts a comment; a
    /// `#` inside a token is part of it); a line `sha256:<64 hex digits>` is
    /// a token given by its SHA-256. With tokens, every write needs `Authorization: Bearer`.
    #[arg(long, env = "ROVLAB_API_TOKEN_FILE")]
    pub api_token_file: Option<PathBuf>,

    /// API tokens, comma-separated (or `sha256:<hex>` each), in addition to --api-token-file.
    /// Prefer the file or the environment: a flag's value shows in the process list.
    #[arg(
        long,
        env = "ROVLAB_API_TOKENS",
        hide_env_values = true,
        default_value = ""
    )]
    pub api_tokens: Secret,

    /// With tokens configured, reads (GET /v1/..., /metrics, gRPC Get/List/Watch) need one too;
    /// otherwise only writes do.
    #[arg(long, env = "ROVLAB_AUTH_READS", default_value_t = false)]
    pub auth_reads: bool,

    /// PEM certificate chain: every listener serves REST and gRPC over TLS (with --tls-key).
    #[arg(long, env = "ROVLAB_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// PEM private key of --tls-cert.
    #[arg(long, env = "ROVLAB_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Accept API tokens in plaintext on a non-loopback address (refused otherwise: a token
    /// would cross the network readable), for a server behind a TLS-terminating load balancer.
    #[arg(long, env = "ROVLAB_ALLOW_PLAINTEXT_PUBLIC", default_value_t = false)]
    pub allow_plaintext_public: bool,

    /// Serve a non-loopback address without API tokens (refused otherwise).
    #[arg(
        long,
        env = "ROVLAB_ALLOW_UNAUTHENTICATED_PUBLIC",
        default_value_t = false
    )]
    pub allow_unauthenticated_public: bool,

    /// Requests per second each client (its token, or else its IP address) may make to the API
    /// on average; 0 turns the limit off.
    #[arg(long, env = "ROVLAB_RATE_LIMIT_PER_SECOND", default_value_t = 0.0)]
    pub rate_limit_per_second: f64,

    /// Requests a client may make at once above its rate (the burst of its allowance).
    #[arg(long, env = "ROVLAB_RATE_LIMIT_BURST", default_value_t = 100)]
    pub rate_limit_burst: u32,

    /// Most open client connections (REST and gRPC together, per listener); beyond it new
    /// connections wait in the listen backlog until one closes.
    #[arg(long, env = "ROVLAB_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,

    /// Most open run event streams, `GET /v1/runs/{id}/events` and gRPC `WatchRun` together;
    /// beyond it the route answers 503 with Retry-After, the RPC RESOURCE_EXHAUSTED.
    #[arg(long, env = "ROVLAB_MAX_EVENT_STREAMS", default_value_t = 256)]
    pub max_event_streams: usize,

    /// Time an HTTP/1 client has to send a request's headers (s).
    #[arg(
        long,
        env = "ROVLAB_HEADER_READ_TIMEOUT_SECONDS",
        default_value_t = 10.0
    )]
    pub header_read_timeout_seconds: f64,

    /// Time a client has to send a whole request body, from its headers on (s); a body still
    /// arriving then fails its request. Response streams are not limited by it.
    #[arg(
        long,
        env = "ROVLAB_REQUEST_BODY_TIMEOUT_SECONDS",
        default_value_t = 60.0
    )]
    pub request_body_timeout_seconds: f64,

    /// A connection that carries no request for this long is closed (s); a request lasts until
    /// its response body ends.
    #[arg(long, env = "ROVLAB_IDLE_TIMEOUT_SECONDS", default_value_t = 90.0)]
    pub idle_timeout_seconds: f64,

    /// How often HTTP/2 connections are pinged (s).
    #[arg(
        long,
        env = "ROVLAB_HTTP2_KEEPALIVE_INTERVAL_SECONDS",
        default_value_t = 20.0
    )]
    pub http2_keepalive_interval_seconds: f64,

    /// An HTTP/2 connection whose ping is not answered within this is closed (s).
    #[arg(
        long,
        env = "ROVLAB_HTTP2_KEEPALIVE_TIMEOUT_SECONDS",
        default_value_t = 10.0
    )]
    pub http2_keepalive_timeout_seconds: f64,

    /// Largest gRPC message the server decodes or sends (bytes); over it the call fails with
    /// OUT_OF_RANGE.
    #[arg(long, env = "ROVLAB_MAX_GRPC_MESSAGE_BYTES", default_value_t = 16 << 20)]
    pub max_grpc_message_bytes: usize,

    /// Most trace points (rows × channels) one run may store; a scenario over it is refused at
    /// submission (422 naming `simulation.trace_decimation`). 10 million points is 80 MB decoded.
    #[arg(long, env = "ROVLAB_MAX_TRACE_POINTS", default_value_t = 10_000_000)]
    pub max_trace_points: usize,

    /// Most bytes one submission may store: its request, scenarios and run overrides (a batch
    /// stores its base scenario once and each run's changes to it).
    #[arg(long, env = "ROVLAB_MAX_REQUEST_STORED_BYTES", default_value_t = 16 << 20)]
    pub max_request_stored_bytes: usize,

    /// Most runs one client (its token, or else its IP address) may have queued; over it
    /// submissions get 429 with Retry-After. 0 turns the quota off.
    #[arg(
        long,
        env = "ROVLAB_MAX_QUEUED_RUNS_PER_CLIENT",
        default_value_t = 5_000
    )]
    pub max_queued_runs_per_client: usize,

    /// Trace reads (REST, gRPC, figures) decoded at once; beyond it a read gets 503 with
    /// Retry-After.
    #[arg(long, env = "ROVLAB_MAX_CONCURRENT_TRACE_READS", default_value_t = 4)]
    pub max_concurrent_trace_reads: usize,

    /// Most external-controller runs (gRPC `Cosim.Control` streams) at once; beyond it a new
    /// stream is refused with RESOURCE_EXHAUSTED. They simulate on the server's async threads, not
    /// the worker pool's.
    #[arg(long, env = "ROVLAB_MAX_EXTERNAL_RUNS", default_value_t = 8)]
    pub max_external_runs: usize,

    /// Longest wait for an external controller's action (s), and the default; a client may ask
    /// for less when it opens the stream. An action that does not come in time fails the run.
    #[arg(
        long,
        env = "ROVLAB_EXTERNAL_ACTION_TIMEOUT_SECONDS",
        default_value_t = 10.0
    )]
    pub external_action_timeout_seconds: f64,
}

/// One per core, the default of `--workers`.
fn cores() -> usize {
    std::thread::available_parallelism()
        .map(usize::from)
        .unwrap_or(1)
}

/// What a node does besides (or instead of) serving the API.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Role {
    /// Workers only, on a shared PostgreSQL store: claims and runs simulations, listens on no API
    /// port. Settings of leases, attempts and timeouts are the server's flags (given before
    /// `worker`) or their ROVLAB_* variables.
    Worker(WorkerRole),
    /// Copies every experiment, run, metric and trace of a SQLite store into an empty PostgreSQL
    /// one, then verifies counts and trace checksums.
    MigrateStore(MigrateStore),
}

#[derive(Debug, Clone, clap::Args)]
pub struct WorkerRole {
    /// The shared store: a `postgres://` URL (a SQLite file cannot be shared between hosts).
    #[arg(long, env = "ROVLAB_DATABASE")]
    pub database: PathBuf,
    /// Simulation worker threads (default: one per core).
    #[arg(long, env = "ROVLAB_WORKERS", default_value_t = cores())]
    pub workers: usize,
    /// This worker's name in each run attempt it takes (default: hostname:pid).
    #[arg(long, env = "ROVLAB_WORKER_NAME")]
    pub name: Option<String>,
    /// Serve Prometheus metrics (`/metrics`) on this address; none by default.
    #[arg(long, env = "ROVLAB_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
}

#[derive(Debug, Clone, clap::Args)]
pub struct MigrateStore {
    /// The SQLite store to copy from (read only).
    #[arg(long)]
    pub from: PathBuf,
    /// The trace directory of the SQLite store, when not the default `<from>.traces`.
    #[arg(long)]
    pub from_trace_dir: Option<PathBuf>,
    /// The empty PostgreSQL store to copy into (`postgres://...`).
    #[arg(long)]
    pub to: PathBuf,
}

/// A configuration value that must not be shown: `Debug` prints `[redacted]`.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct Secret(pub String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_empty() {
            "\"\""
        } else {
            "[redacted]"
        })
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Ok(Secret(text.to_string()))
    }
}

/// Smallest and largest value of a duration setting (s).
type DurationRange = (f64, f64);

/// Highest per-client request rate (a 1 µs period).
const MAX_RATE_PER_SECOND: f64 = 1e6;

const DAY_S: f64 = 86_400.0;
/// A lease is renewed every third of it, so it must leave the renewal a usable period.
const LEASE_RANGE: DurationRange = (0.1, DAY_S);
const REAP_INTERVAL_RANGE: DurationRange = (0.01, DAY_S);
const RUN_TIMEOUT_RANGE: DurationRange = (0.01, 7.0 * DAY_S);
const SHUTDOWN_GRACE_RANGE: DurationRange = (0.0, DAY_S);
const CONNECTION_TIMEOUT_RANGE: DurationRange = (0.05, DAY_S);

fn check_duration(flag: &str, value: f64, (low, high): DurationRange) -> Result<(), String> {
    if value.is_finite() && (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(format!(
            "--{flag} must be a number of seconds from {low} to {high}, got {value:e}"
        ))
    }
}

impl Config {
    /// Defaults for `database` with every other setting at its default (tests and embedding).
    pub fn with_database(database: impl Into<PathBuf>) -> Self {
        let mut config = Config::parse_from(["rovlab-server"]);
        config.database = database.into();
        config
    }

    pub fn validate(&self) -> Result<(), String> {
        for (flag, value, range) in self.durations() {
            check_duration(flag, value, range)?;
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err("--tls-cert and --tls-key must be given together".into());
        }
        if self.workers > 1024 {
            return Err("--workers must be at most 1024".into());
        }
        if self.max_queue == 0 {
            return Err("--max-queue must be at least 1".into());
        }
        if self.max_attempts == 0 {
            return Err("--max-attempts must be at least 1".into());
        }
        if self.max_body_bytes < 1024 {
            return Err("--max-body-bytes must be at least 1024".into());
        }
        if self.max_experiment_runs == 0 {
            return Err("--max-experiment-runs must be at least 1".into());
        }
        if self.max_monte_carlo_runs == 0 {
            return Err("--max-monte-carlo-runs must be at least 1".into());
        }
        if self.read_connections == 0 {
            return Err("--read-connections must be at least 1".into());
        }
        if !(self.rate_limit_per_second.is_finite()
            && (0.0..=MAX_RATE_PER_SECOND).contains(&self.rate_limit_per_second))
        {
            return Err(format!(
                "--rate-limit-per-second must be zero (off) up to {MAX_RATE_PER_SECOND}"
            ));
        }
        if self.rate_limit_burst == 0 {
            return Err("--rate-limit-burst must be at least 1".into());
        }
        if self.max_connections == 0 {
            return Err("--max-connections must be at least 1".into());
        }
        if !(1..=1024).contains(&self.max_external_runs) {
            return Err("--max-external-runs must be 1 to 1024".into());
        }
        if self.max_event_streams == 0 {
            return Err("--max-event-streams must be at least 1".into());
        }
        if self.max_grpc_message_bytes < 1024 {
            return Err("--max-grpc-message-bytes must be at least 1024".into());
        }
        self.validate_read_limits()?;
        Ok(())
    }

    /// The caps on what one request may store or read.
    fn validate_read_limits(&self) -> Result<(), String> {
        if self.max_trace_points < 1000 {
            return Err("--max-trace-points must be at least 1000".into());
        }
        if self.max_request_stored_bytes < 1024 {
            return Err("--max-request-stored-bytes must be at least 1024".into());
        }
        if !(1..=1024).contains(&self.max_concurrent_trace_reads) {
            return Err("--max-concurrent-trace-reads must be 1 to 1024".into());
        }
        Ok(())
    }

    /// Every duration setting with its flag and accepted range (s). The bounds keep each one a
    /// valid `Duration` (and a lease's third a valid timer period) with room to spare.
    fn durations(&self) -> [(&'static str, f64, DurationRange); 10] {
        [
            (
                "external-action-timeout-seconds",
                self.external_action_timeout_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            (
                "request-body-timeout-seconds",
                self.request_body_timeout_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            (
                "header-read-timeout-seconds",
                self.header_read_timeout_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            (
                "idle-timeout-seconds",
                self.idle_timeout_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            (
                "http2-keepalive-interval-seconds",
                self.http2_keepalive_interval_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            (
                "http2-keepalive-timeout-seconds",
                self.http2_keepalive_timeout_seconds,
                CONNECTION_TIMEOUT_RANGE,
            ),
            ("lease-seconds", self.lease_seconds, LEASE_RANGE),
            (
                "reap-interval-seconds",
                self.reap_interval_seconds,
                REAP_INTERVAL_RANGE,
            ),
            (
                "run-timeout-seconds",
                self.run_timeout_seconds,
                RUN_TIMEOUT_RANGE,
            ),
            (
                "shutdown-grace-seconds",
                self.shutdown_grace_seconds,
                SHUTDOWN_GRACE_RANGE,
            ),
        ]
    }

    /// Worker threads of this node (0: API only).
    pub fn worker_count(&self) -> usize {
        self.workers
    }

    /// The name this node's workers record with each attempt.
    pub fn worker_name(&self) -> String {
        self.worker_name
            .clone()
            .unwrap_or_else(crate::queue::default_worker_name)
    }

    pub fn lease(&self) -> Duration {
        Duration::from_secs_f64(self.lease_seconds)
    }

    pub fn reap_interval(&self) -> Duration {
        Duration::from_secs_f64(self.reap_interval_seconds)
    }

    pub fn run_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.run_timeout_seconds)
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_seconds)
    }

    pub fn header_read_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.header_read_timeout_seconds)
    }

    pub fn external_action_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.external_action_timeout_seconds)
    }

    pub fn request_body_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_body_timeout_seconds)
    }

    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.idle_timeout_seconds)
    }

    pub fn http2_keepalive_interval(&self) -> Duration {
        Duration::from_secs_f64(self.http2_keepalive_interval_seconds)
    }

    pub fn http2_keepalive_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.http2_keepalive_timeout_seconds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_duration_out_of_range_is_refused_naming_its_flag() {
        let flags = [
            "--header-read-timeout-seconds",
            "--request-body-timeout-seconds",
            "--idle-timeout-seconds",
            "--http2-keepalive-interval-seconds",
            "--http2-keepalive-timeout-seconds",
            "--lease-seconds",
            "--reap-interval-seconds",
            "--run-timeout-seconds",
            "--shutdown-grace-seconds",
        ];
        for flag in flags {
            for value in ["1e300", "-1", "NaN", "inf"] {
                let argument = format!("{flag}={value}");
                let config = Config::try_parse_from(["rovlab-server", &argument]).unwrap();
                let error = config.validate().unwrap_err();
                assert!(error.starts_with(flag), "{argument}: {error}");
                assert!(error.contains("seconds from"), "{error}");
            }
        }
        assert!(Config::with_database("x.db").validate().is_ok());
    }

    #[test]
    fn every_accepted_duration_converts_without_panicking() {
        let mut config = Config::with_database("x.db");
        config.lease_seconds = LEASE_RANGE.1;
        config.reap_interval_seconds = REAP_INTERVAL_RANGE.1;
        config.run_timeout_seconds = RUN_TIMEOUT_RANGE.1;
        config.shutdown_grace_seconds = SHUTDOWN_GRACE_RANGE.1;
        config.validate().unwrap();
        let _ = (
            config.lease() / 3,
            config.reap_interval(),
            config.run_timeout(),
        );
        config.lease_seconds = LEASE_RANGE.0;
        config.validate().unwrap();
        assert!(config.lease() / 3 > Duration::ZERO);
    }
}
