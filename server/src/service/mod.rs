//! The operations both APIs call, by noun: [`runs`] (submit, read, list, cancel, watch, metrics),
//! [`traces`] (stored traces and controller series), [`experiments`] (batches and comparison
//! tables; [`monte_carlo`] their statistics), with the response structs in [`views`]. Requests become validated core types in
//! [`request`], once. The service knows the workers only through the [`Registry`] of runs they
//! are simulating and the [`Telemetry`] they record into.

mod batch;
mod edits;
mod error;
pub mod events;
mod experiments;
pub mod export;
pub mod external;
mod limits;
pub mod metric_columns;
mod monte_carlo;
pub mod request;
mod runs;
mod trace_reader;
mod traces;
pub mod views;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tokio::sync::{Notify, Semaphore, watch};

pub use edits::{Deleted, EditRequest};
pub use error::ServiceError;
pub use events::{EventBus, RunEvent};
pub use experiments::ComparisonRequest;
pub use export::ExportFormat;
pub use metric_columns::{MetricColumns, MetricColumnsRequest, MetricRunRow};
pub use monte_carlo::SampleColumns;
pub use request::{ExperimentRequest, RunOverride, RunRequest, Sweep, SweepParameter};
pub use runs::ListRuns;
pub use trace_reader::{TraceBlocks, TracePlan};
pub use traces::{DecodedSeries, TraceRequest, TraceShape};
pub use views::{
    Comparison, ExperimentRunView, ExperimentView, MetricsView, Page, RunSummary, RunView,
    SeriesData, SeriesView, Submitted, SubmittedExperiment, TraceData,
};

use crate::config::Config;
use crate::run_control::Registry;
use crate::store::Store;
use crate::telemetry::{Gauges, Telemetry};

/// Default and largest page of a listing.
pub const DEFAULT_PAGE_SIZE: u32 = 50;
pub const MAX_PAGE_SIZE: u32 = 500;
/// Most runs one comparison may hold.
pub const MAX_COMPARED_RUNS: usize = 100;

/// The code that runs the scenarios: crate versions and the commit the server was built from.
pub fn code_version() -> String {
    format!(
        "rovlab {} (commit {})",
        env!("CARGO_PKG_VERSION"),
        env!("ROVLAB_GIT_COMMIT")
    )
}

#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
}

struct Inner {
    store: Store,
    config: Config,
    events: EventBus,
    running: Arc<Registry>,
    work: Arc<Notify>,
    accepting: AtomicBool,
    /// Set once when the server stops: watchers end their streams.
    closing: watch::Sender<bool>,
    telemetry: Arc<Telemetry>,
    code_version: String,
    /// Permits of concurrent trace reads (`--max-concurrent-trace-reads`).
    trace_reads: Arc<tokio::sync::Semaphore>,
    /// Slots of open watch streams (SSE and gRPC WatchRun share `--max-event-streams`).
    watch_slots: Arc<Semaphore>,
    /// Slots of external-controller runs (`--max-external-runs`).
    external_slots: Arc<Semaphore>,
}

fn page_token(seq: i64) -> String {
    format!("s{seq:x}")
}

fn parse_page_token(token: Option<&str>) -> Result<Option<i64>, ServiceError> {
    match token {
        None | Some("") => Ok(None),
        Some(token) => token
            .strip_prefix('s')
            .and_then(|hex| i64::from_str_radix(hex, 16).ok())
            .map(Some)
            .ok_or_else(|| {
                ServiceError::invalid(
                    "page_token",
                    "must be a next_page_token returned by this API",
                )
            }),
    }
}

fn page_size(size: Option<u32>) -> Result<u32, ServiceError> {
    match size {
        None => Ok(DEFAULT_PAGE_SIZE),
        Some(size) if (1..=MAX_PAGE_SIZE).contains(&size) => Ok(size),
        Some(_) => Err(ServiceError::invalid(
            "page_size",
            format!("must be 1 to {MAX_PAGE_SIZE}"),
        )),
    }
}

fn not_empty(value: Option<String>) -> Option<String> {
    value.filter(|v| !v.is_empty())
}

impl Service {
    pub fn new(store: Store, config: Config) -> Self {
        let watch_slots = Arc::new(Semaphore::new(config.max_event_streams));
        Service {
            inner: Arc::new(Inner {
                store,
                events: EventBus::new(4096),
                running: Arc::default(),
                work: Arc::new(Notify::new()),
                accepting: AtomicBool::new(true),
                closing: watch::channel(false).0,
                telemetry: Arc::default(),
                code_version: code_version(),
                trace_reads: Arc::new(tokio::sync::Semaphore::new(
                    config.max_concurrent_trace_reads.max(1),
                )),
                watch_slots,
                external_slots: Arc::new(Semaphore::new(config.max_external_runs)),
                config,
            }),
        }
    }

    pub fn store(&self) -> &Store {
        &self.inner.store
    }

    pub fn config(&self) -> &Config {
        &self.inner.config
    }

    pub fn events(&self) -> &EventBus {
        &self.inner.events
    }

    /// The runs this process is simulating (shared with the workers).
    pub fn running(&self) -> &Arc<Registry> {
        &self.inner.running
    }

    /// The process's counters (shared with the workers).
    pub fn telemetry(&self) -> &Arc<Telemetry> {
        &self.inner.telemetry
    }

    /// Notified once per queued run, and for everyone at shutdown (shared with the workers).
    pub fn work_signal(&self) -> &Arc<Notify> {
        &self.inner.work
    }

    /// Stops taking submissions (shutdown) and ends watch streams.
    pub fn stop_accepting(&self) {
        self.inner.accepting.store(false, Ordering::SeqCst);
        self.inner.closing.send_replace(true);
        self.inner.work.notify_waiters();
    }

    pub fn is_accepting(&self) -> bool {
        self.inner.accepting.load(Ordering::SeqCst)
    }

    fn check_accepting(&self) -> Result<(), ServiceError> {
        if self.is_accepting() {
            Ok(())
        } else {
            Err(ServiceError::Unavailable)
        }
    }

    /// Submissions: accepting, and the storage has room (see [`Self::check_storage`]).
    fn check_writable(&self) -> Result<(), ServiceError> {
        self.check_accepting()?;
        self.check_storage()
    }

    /// Ready: accepting, and the storage takes writes (see [`Self::check_storage`]).
    pub async fn ready(&self) -> Result<(), ServiceError> {
        self.check_accepting()?;
        // The file first: with the file deleted, a ping that opens a new connection fails with
        // SQLite's bare "unable to open database file" instead of naming what happened.
        self.check_storage()?;
        self.inner.store.ping().await?;
        let health = self.inner.store.health();
        if let Some(cause) = health.fault_within(crate::storage::FAULT_MEMORY) {
            return Err(ServiceError::storage(cause));
        }
        if let Err(error) = self.inner.store.probe_write().await {
            if let Some(cause) = crate::storage::fault_cause(&error) {
                health.record_fault(&cause);
            }
            return Err(error.into());
        }
        Ok(())
    }

    /// The database file is the one opened and the disk has its reserve free; checked before
    /// every submission, so a full disk refuses new runs (503) instead of failing accepted ones.
    fn check_storage(&self) -> Result<(), ServiceError> {
        let health = self.inner.store.health();
        health.check_file().map_err(ServiceError::storage)?;
        health.check_space().map_err(ServiceError::storage)
    }

    /// Prometheus text exposition of the service's counters and the queue.
    pub async fn prometheus(&self) -> Result<String, ServiceError> {
        let (trace_bytes_raw, trace_bytes_stored) = self.inner.store.trace_bytes().await?;
        let gauges = Gauges {
            runs_by_status: self.inner.store.status_counts().await?,
            in_progress: self.inner.running.len(),
            workers: self.inner.config.worker_count(),
            queue_capacity: self.inner.config.max_queue,
            trace_bytes_raw,
            trace_bytes_stored,
        };
        Ok(self.inner.telemetry.render(&gauges))
    }
}
