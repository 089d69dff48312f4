//! The operations both APIs call: submit, read, list, cancel and watch runs; metrics and traces;
//! experiments and comparison tables. Requests become validated core types in [`request`], once.

mod error;
pub mod events;
pub mod request;
pub mod trace;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use serde::Serialize;
use tokio::sync::{Notify, broadcast, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use rovlab_sim::experiment::metrics::Metrics;
use rovlab_sim::experiment::table::{ComparisonTable, Units, comparison_table};
use rovlab_sim::experiment::trace::{Trace, derivation_sources, derive_channels};
use rovlab_sim::parse_scenario;

pub use error::ServiceError;
pub use events::{EventBus, RunEvent};
pub use request::{ExperimentRequest, RunOverride, RunRequest, Sweep, SweepParameter};

use crate::clock::{new_id, rfc3339};
use crate::config::Config;
use crate::store::{
    CancelOutcome, ExperimentRecord, InsertOutcome, NewExperiment, NewRun, RunFilter, RunOutcome,
    RunRecord, RunStatus, Store, TraceInfo, controller_key,
};
use crate::trace_codec::decode_chunk;
use crate::worker::Registry;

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
    running: Registry,
    work: Notify,
    accepting: AtomicBool,
    /// Set once when the server stops: watchers end their streams.
    closing: watch::Sender<bool>,
    counters: Counters,
    code_version: String,
}

/// Counters for `/metrics`.
#[derive(Default)]
pub struct Counters {
    pub submitted: AtomicU64,
    pub finished: [AtomicU64; 5],
    pub requeued: AtomicU64,
    pub wall_time_micros: AtomicU64,
    /// Wall time of the runs this process ended (simulation, encoding and storing).
    pub run_duration: Histogram,
    /// Time workers spent executing runs (µs), for utilisation.
    pub busy_micros: AtomicU64,
}

/// Upper bounds (s) of the run-duration histogram's buckets.
pub const RUN_DURATION_BUCKETS_S: [f64; 14] = [
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0,
];

/// A Prometheus histogram of durations over [`RUN_DURATION_BUCKETS_S`] (the last slot is +Inf).
#[derive(Default)]
pub struct Histogram {
    counts: [AtomicU64; RUN_DURATION_BUCKETS_S.len() + 1],
    sum_micros: AtomicU64,
}

impl Histogram {
    pub fn observe(&self, duration: Duration) {
        let seconds = duration.as_secs_f64();
        let slot = RUN_DURATION_BUCKETS_S
            .iter()
            .position(|bound| seconds <= *bound)
            .unwrap_or(RUN_DURATION_BUCKETS_S.len());
        self.counts[slot].fetch_add(1, Ordering::Relaxed);
        self.sum_micros
            .fetch_add(duration.as_micros() as u64, Ordering::Relaxed);
    }

    fn write(&self, out: &mut String, name: &str) {
        use std::fmt::Write as _;
        let mut cumulative = 0;
        for (i, count) in self.counts.iter().enumerate() {
            cumulative += count.load(Ordering::Relaxed);
            let bound = RUN_DURATION_BUCKETS_S
                .get(i)
                .map_or("+Inf".to_string(), |b| b.to_string());
            let _ = writeln!(out, "{name}_bucket{{le=\"{bound}\"}} {cumulative}");
        }
        let _ = writeln!(
            out,
            "{name}_sum {}\n{name}_count {cumulative}",
            self.sum_micros.load(Ordering::Relaxed) as f64 / 1e6
        );
    }
}

/// A run as the APIs show it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RunView {
    pub id: String,
    pub status: RunStatus,
    /// How a done run ended; null otherwise.
    pub outcome: Option<RunOutcome>,
    pub name: String,
    pub tags: Vec<String>,
    /// Controller label as in Table 1.
    pub controller: String,
    /// Column label within its experiment (the controller label for a lone run).
    pub label: String,
    pub experiment_id: Option<String>,
    /// The fully resolved scenario; POSTing it to /v1/runs reruns this run exactly.
    #[schema(value_type = Object)]
    pub scenario: serde_json::Value,
    /// SHA-256 of the scenario's canonical JSON.
    pub scenario_hash: String,
    pub code_version: String,
    pub attempts: i64,
    /// Simulated time over duration, 0 to 1.
    pub progress: f64,
    pub duration_s: f64,
    /// Onset of instability (unstable runs) or where a cancelled or stopped run ended (s).
    pub outcome_time_s: Option<f64>,
    /// Wall-clock time the simulation took (s).
    pub wall_time_s: Option<f64>,
    /// Why a failed run failed.
    pub error: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Pass as `page_token` for the next page; null on the last page.
    pub next_page_token: Option<String>,
}

#[derive(Debug, Clone, Default)]
pub struct ListRuns {
    pub status: Option<String>,
    pub controller: Option<String>,
    pub tag: Option<String>,
    pub experiment_id: Option<String>,
    pub page_size: Option<u32>,
    pub page_token: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Submitted {
    pub id: String,
    /// True when an earlier submission with the same idempotency key is returned.
    #[serde(skip)]
    pub replayed: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SubmittedExperiment {
    pub id: String,
    pub run_ids: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ExperimentRunView {
    pub id: String,
    pub status: RunStatus,
    pub outcome: Option<RunOutcome>,
    pub controller: String,
    /// Column label: the controller, or the run's label within the experiment.
    pub label: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ExperimentView {
    pub id: String,
    pub name: String,
    pub tags: Vec<String>,
    /// queued | running | done (every run ended)
    pub status: String,
    pub runs: Vec<ExperimentRunView>,
    pub created_at: String,
}

/// A run's metrics; NaN is shown as null.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MetricsView {
    pub run_id: String,
    /// SI values by name (rmse_x in m, rms_thrust_1 in N, unstable as 0/1, ...).
    pub values: BTreeMap<String, Option<f64>>,
    /// Table 1's own units under the same names.
    pub paper_units: BTreeMap<String, Option<f64>>,
}

impl MetricsView {
    /// The core's metrics type (for comparison tables); nulls become NaN.
    pub fn to_metrics(&self) -> Metrics {
        let nan = |map: &BTreeMap<String, Option<f64>>| {
            map.iter()
                .map(|(k, v)| (k.clone(), v.unwrap_or(f64::NAN)))
                .collect()
        };
        Metrics {
            values: nan(&self.values),
            paper_units: nan(&self.paper_units),
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct TraceRequest {
    /// Channel names; empty means all.
    pub channels: Vec<String>,
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
    /// 0 means full resolution.
    pub max_points: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TraceData {
    pub run_id: String,
    /// Rows of the whole stored trace.
    pub total_rows: usize,
    /// First selected row within the stored trace, and the number selected (before downsampling).
    pub first_row: usize,
    pub selected_rows: usize,
    pub downsampled: bool,
    pub channels: Vec<(String, Vec<f64>)>,
}

/// The controller series of a run: each a name, sample times and values.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SeriesView {
    pub run_id: String,
    pub series: Vec<SeriesData>,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SeriesData {
    /// `mpc_solve_time_s`, `identified_*`, ... as the controller names them.
    pub name: String,
    pub points: usize,
    /// Simulated time of each sample (s).
    pub time_s: Vec<Option<f64>>,
    /// The values; NaN and infinities are null.
    pub values: Vec<Option<f64>>,
}

#[derive(Debug, Clone, Default)]
pub struct ComparisonRequest {
    pub experiment_id: Option<String>,
    pub run_ids: Vec<String>,
    pub units: Option<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub run_ids: Vec<String>,
    pub units: Units,
    pub table: ComparisonTable,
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
        None | Some(0) => Ok(DEFAULT_PAGE_SIZE),
        Some(size) if size <= MAX_PAGE_SIZE => Ok(size),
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
        Service {
            inner: Arc::new(Inner {
                store,
                config,
                events: EventBus::new(4096),
                running: Registry::default(),
                work: Notify::new(),
                accepting: AtomicBool::new(true),
                closing: watch::channel(false).0,
                counters: Counters::default(),
                code_version: code_version(),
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

    pub fn running(&self) -> &Registry {
        &self.inner.running
    }

    pub fn counters(&self) -> &Counters {
        &self.inner.counters
    }

    /// Waits until a submission may have made work available.
    pub async fn work_available(&self) {
        self.inner.work.notified().await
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

    pub async fn ready(&self) -> Result<(), ServiceError> {
        self.check_accepting()?;
        self.inner.store.ping().await?;
        Ok(())
    }

    fn new_run(
        &self,
        resolved: &request::ResolvedRun,
        position: Option<i64>,
        name: String,
        tags: Vec<String>,
    ) -> NewRun {
        NewRun {
            id: new_id("run"),
            position,
            label: resolved.label.clone(),
            name,
            tags,
            controller: resolved.scenario.controller_label(),
            scenario_json: resolved.scenario_json.clone(),
            scenario_hash: resolved.scenario_hash.clone(),
            code_version: self.inner.code_version.clone(),
            duration_s: resolved.scenario.duration_s(),
            idempotency_key: None,
            request_hash: None,
        }
    }

    fn queue_full(queued: i64) -> ServiceError {
        ServiceError::QueueFull {
            queued,
            retry_after_s: 1,
        }
    }

    /// Queues one run; durable before it returns.
    pub async fn submit_run(&self, request: RunRequest) -> Result<Submitted, ServiceError> {
        self.check_accepting()?;
        let resolved = request::resolve_run(&request)?;
        let name = request.name.clone().unwrap_or_default();
        request::validate_name(&name, "name")?;
        request::validate_tags(&request.tags, "tags")?;
        let mut run = self.new_run(&resolved, None, name, request.tags.clone());
        if let Some(key) = not_empty(request.idempotency_key.clone()) {
            request::validate_idempotency_key(&key)?;
            let fingerprint =
                serde_json::json!([resolved.scenario_hash, run.name, run.tags]).to_string();
            run.request_hash = Some(request::sha256_hex(fingerprint.as_bytes()));
            run.idempotency_key = Some(key);
        }
        let outcome = self
            .inner
            .store
            .insert_runs(
                None,
                std::slice::from_ref(&run),
                self.inner.config.max_queue,
            )
            .await?;
        match outcome {
            InsertOutcome::Inserted => {
                self.inner
                    .counters
                    .submitted
                    .fetch_add(1, Ordering::Relaxed);
                self.inner.work.notify_one();
                Ok(Submitted {
                    id: run.id,
                    replayed: false,
                })
            }
            InsertOutcome::Replayed { id } => Ok(Submitted { id, replayed: true }),
            InsertOutcome::KeyReused => Err(ServiceError::Conflict {
                field: "idempotency_key".into(),
                rule: "was already used with a different request".into(),
            }),
            InsertOutcome::QueueFull { queued } => Err(Self::queue_full(queued)),
        }
    }

    async fn record(&self, id: &str) -> Result<RunRecord, ServiceError> {
        self.inner
            .store
            .get_run(id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "run",
                id: id.to_string(),
            })
    }

    fn live_progress(&self, run: &RunRecord) -> Option<f64> {
        (run.status == RunStatus::Running)
            .then(|| self.inner.running.progress(&run.id))
            .flatten()
    }

    fn view(&self, run: RunRecord) -> RunView {
        let progress = match run.status {
            RunStatus::Done => 1.0,
            _ => self.live_progress(&run).unwrap_or(run.progress),
        };
        RunView {
            scenario: serde_json::from_str(&run.scenario_json).unwrap_or(serde_json::Value::Null),
            status: run.status,
            outcome: run.outcome,
            tags: run.tags,
            controller: run.controller,
            label: run.label,
            experiment_id: run.experiment_id,
            scenario_hash: run.scenario_hash,
            code_version: run.code_version,
            attempts: run.attempts,
            progress,
            duration_s: run.duration_s,
            outcome_time_s: run.outcome_time_s,
            wall_time_s: run.wall_time_s,
            error: run.error,
            created_at: rfc3339(run.created_ms),
            started_at: run.started_ms.map(rfc3339),
            finished_at: run.finished_ms.map(rfc3339),
            name: run.name,
            id: run.id,
        }
    }

    pub async fn get_run(&self, id: &str) -> Result<RunView, ServiceError> {
        Ok(self.view(self.record(id).await?))
    }

    /// Runs newest first, filtered, with keyset pagination (stable under concurrent inserts).
    pub async fn list_runs(&self, query: ListRuns) -> Result<Page<RunView>, ServiceError> {
        let status = match not_empty(query.status) {
            None => None,
            Some(text) => Some(text.parse::<RunStatus>().map_err(|_| {
                ServiceError::invalid(
                    "status",
                    "must be one of: queued, running, done, failed, cancelled",
                )
            })?),
        };
        let filter = RunFilter {
            status,
            controller_key: not_empty(query.controller).map(|c| controller_key(&c)),
            tag: not_empty(query.tag),
            experiment_id: not_empty(query.experiment_id),
        };
        let limit = page_size(query.page_size)?;
        let before = parse_page_token(query.page_token.as_deref())?;
        let mut runs = self
            .inner
            .store
            .list_runs(&filter, before, limit + 1)
            .await?;
        let next_page_token = if runs.len() > limit as usize {
            runs.truncate(limit as usize);
            runs.last().map(|run| page_token(run.seq))
        } else {
            None
        };
        Ok(Page {
            items: runs.into_iter().map(|run| self.view(run)).collect(),
            next_page_token,
        })
    }

    /// Cancels a queued run at once; asks a running run to stop (it ends `cancelled` within about
    /// 100 plant steps). Cancelling a cancelled run is a no-op; a done or failed run is a conflict.
    pub async fn cancel_run(&self, id: &str) -> Result<RunView, ServiceError> {
        match self.inner.store.request_cancel(id).await? {
            CancelOutcome::NotFound => {
                return Err(ServiceError::NotFound {
                    what: "run",
                    id: id.to_string(),
                });
            }
            CancelOutcome::Requested => self.inner.running.cancel(id),
            CancelOutcome::Cancelled => {
                let run = self.record(id).await?;
                self.inner.events.publish(RunEvent::from_record(&run, None));
                self.inner.counters.finished[4].fetch_add(1, Ordering::Relaxed);
                return Ok(self.view(run));
            }
            CancelOutcome::AlreadyEnded(RunStatus::Cancelled) => {}
            CancelOutcome::AlreadyEnded(status) => {
                return Err(ServiceError::Conflict {
                    field: "id".into(),
                    rule: format!(
                        "the run has already ended ({}) and cannot be cancelled",
                        status.as_str()
                    ),
                });
            }
        }
        self.get_run(id).await
    }

    /// Events of a run until it ends: its current state first, then progress and status changes;
    /// the last event has a terminal status.
    pub async fn watch_run(&self, id: &str) -> Result<ReceiverStream<RunEvent>, ServiceError> {
        let mut events = self.inner.events.subscribe();
        let run = self.record(id).await?;
        let (sender, receiver) = mpsc::channel(32);
        let service = self.clone();
        let mut closing = self.inner.closing.subscribe();
        tokio::spawn(async move {
            let mut last = RunEvent::from_record(&run, service.live_progress(&run));
            if sender.send(last.clone()).await.is_err() || last.is_terminal() {
                return;
            }
            if *closing.borrow_and_update() {
                return;
            }
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            tick.reset();
            loop {
                let next = tokio::select! {
                    _ = sender.closed() => return,
                    _ = closing.changed() => return,
                    received = events.recv() => match received {
                        Ok(event) if event.id == last.id => Some(event),
                        Ok(_) => None,
                        Err(broadcast::error::RecvError::Lagged(_)) => service.reread(&last.id).await,
                        Err(broadcast::error::RecvError::Closed) => return,
                    },
                    _ = tick.tick() => service.reread(&last.id).await,
                };
                if let Some(event) = next
                    && event != last
                {
                    // Progress only moves forward: a stale re-read does not rewind it.
                    if event.status == last.status
                        && !event.is_terminal()
                        && event.progress < last.progress
                    {
                        continue;
                    }
                    last = event.clone();
                    if sender.send(event).await.is_err() || last.is_terminal() {
                        return;
                    }
                }
            }
        });
        Ok(ReceiverStream::new(receiver))
    }

    async fn reread(&self, id: &str) -> Option<RunEvent> {
        let run = self.inner.store.get_run(id).await.ok()??;
        Some(RunEvent::from_record(&run, self.live_progress(&run)))
    }

    pub async fn metrics(&self, id: &str) -> Result<MetricsView, ServiceError> {
        let run = self.record(id).await?;
        let rows = self.inner.store.metrics(id).await?;
        if rows.is_empty() && run.status != RunStatus::Done {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no metrics yet", run.status.as_str()),
            });
        }
        let mut view = MetricsView {
            run_id: run.id,
            values: BTreeMap::new(),
            paper_units: BTreeMap::new(),
        };
        for row in rows {
            let finite = row.value.filter(|v| v.is_finite());
            if row.paper {
                &mut view.paper_units
            } else {
                &mut view.values
            }
            .insert(row.name, finite);
        }
        Ok(view)
    }

    /// The stored trace, or part of it.
    pub async fn trace(&self, id: &str, request: TraceRequest) -> Result<TraceData, ServiceError> {
        let run = self.record(id).await?;
        let Some(info) = self.inner.store.trace_info(id).await? else {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no trace", run.status.as_str()),
            });
        };
        for (field, value) in [("from", request.from_s), ("to", request.to_s)] {
            if value.is_some_and(|v| !v.is_finite()) {
                return Err(ServiceError::invalid(
                    field,
                    "must be a finite number of seconds",
                ));
            }
        }
        if let (Some(from), Some(to)) = (request.from_s, request.to_s)
            && from > to
        {
            return Err(ServiceError::invalid("from", "must not be after to"));
        }
        if request.max_points == 1 {
            return Err(ServiceError::invalid(
                "max_points",
                "must be 0 (full resolution) or at least 2",
            ));
        }
        let mut selected = Vec::new();
        if request.channels.is_empty() {
            selected.extend(0..info.columns.len());
        } else {
            for (i, name) in request.channels.iter().enumerate() {
                let index = info.columns.iter().position(|c| c == name).ok_or_else(|| {
                    ServiceError::invalid(
                        if request.channels.len() == 1 {
                            "channels".to_string()
                        } else {
                            format!("channels[{i}]")
                        },
                        format!(
                            "unknown channel {name:?}; known: {}",
                            info.columns.join(", ")
                        ),
                    )
                })?;
                selected.push(index);
            }
        }
        let (start, end) = if request.from_s.is_some() || request.to_s.is_some() {
            let t = self.channel_rows(id, 0, 0, info.row_count).await?;
            trace::time_window(&t, request.from_s, request.to_s)
        } else {
            (0, info.row_count)
        };
        let mut channels = self
            .selected_rows(id, &run.scenario_json, &info, &selected, start, end)
            .await?;
        let max_points = request.max_points as usize;
        let downsampled = max_points >= 2 && end - start > max_points;
        if downsampled {
            channels = trace::min_max_downsample(&channels, max_points);
        }
        Ok(TraceData {
            run_id: run.id,
            total_rows: info.row_count,
            first_row: start,
            selected_rows: end - start,
            downsampled,
            channels: selected
                .iter()
                .map(|&i| info.columns[i].clone())
                .zip(channels)
                .collect(),
        })
    }

    /// The controller series a run reported (MPC solve times, identified parameters), decoded.
    /// A run that has not ended is a conflict; an ended run without series has none.
    pub async fn series(&self, id: &str) -> Result<SeriesView, ServiceError> {
        let run = self.record(id).await?;
        if !run.status.is_terminal() {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no series yet", run.status.as_str()),
            });
        }
        let rows = self.inner.store.series(id).await?;
        let mut series = Vec::with_capacity(rows.len());
        for row in rows {
            let finite = |values: Vec<f64>| {
                values
                    .into_iter()
                    .map(|v| v.is_finite().then_some(v))
                    .collect()
            };
            series.push(SeriesData {
                time_s: finite(decode_chunk(&row.time, row.points)?),
                values: finite(decode_chunk(&row.value, row.points)?),
                points: row.points,
                name: row.name,
            });
        }
        Ok(SeriesView {
            run_id: run.id,
            series,
        })
    }

    /// Rows `[start, end)` of one channel, decoded from the chunks that hold them.
    /// Rows `[start, end)` of the channels `selected` (indices into `info.columns`). A derived
    /// channel (one without chunks) is rebuilt from its sources over those rows, with the run's
    /// scenario, exactly as the simulation computed it.
    async fn selected_rows(
        &self,
        id: &str,
        scenario_json: &str,
        info: &TraceInfo,
        selected: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        let is_derived = |index: usize| info.derived.contains(&info.columns[index]);
        if !selected.iter().any(|&index| is_derived(index)) {
            let mut channels = Vec::with_capacity(selected.len());
            for &index in selected {
                channels.push(self.channel_rows(id, index, start, end).await?);
            }
            return Ok(channels);
        }
        // `derive_channels` rebuilds every channel missing from the trace it is given, so it is
        // given the sources of all of them along with the stored channels asked for.
        let mut stored: Vec<usize> = selected
            .iter()
            .copied()
            .filter(|&index| !is_derived(index))
            .collect();
        for name in &info.derived {
            for source in derivation_sources(name) {
                let index = info
                    .columns
                    .iter()
                    .position(|c| *c == source)
                    .filter(|&index| !is_derived(index))
                    .ok_or_else(|| {
                        ServiceError::Internal(format!(
                            "trace of {id}: {name} is derived from {source}, which is not stored"
                        ))
                    })?;
                if !stored.contains(&index) {
                    stored.push(index);
                }
            }
        }
        let mut trace = Trace::default();
        for index in stored {
            trace.columns.push(info.columns[index].clone());
            trace
                .data
                .push(self.channel_rows(id, index, start, end).await?);
        }
        let scenario = parse_scenario(scenario_json).map_err(|error| {
            ServiceError::Internal(format!("the stored scenario of {id} is invalid: {error}"))
        })?;
        derive_channels(&scenario, &mut trace)
            .map_err(|error| ServiceError::Internal(format!("trace of {id}: {error}")))?;
        selected
            .iter()
            .map(|&index| {
                let name = &info.columns[index];
                trace
                    .column(name)
                    .map(<[f64]>::to_vec)
                    .ok_or_else(|| ServiceError::Internal(format!("trace of {id}: no {name}")))
            })
            .collect()
    }

    async fn channel_rows(
        &self,
        id: &str,
        channel: usize,
        start: usize,
        end: usize,
    ) -> Result<Vec<f64>, ServiceError> {
        let mut values = Vec::with_capacity(end - start);
        if start >= end {
            return Ok(values);
        }
        for chunk in self
            .inner
            .store
            .trace_chunks(id, channel, start, end)
            .await?
        {
            let decoded = decode_chunk(&chunk.data, chunk.rows)?;
            let from = start.saturating_sub(chunk.first_row);
            let to = (end - chunk.first_row).min(chunk.rows);
            values.extend_from_slice(&decoded[from..to]);
        }
        Ok(values)
    }

    /// Queues a batch of runs in one transaction.
    pub async fn submit_experiment(
        &self,
        request: ExperimentRequest,
    ) -> Result<SubmittedExperiment, ServiceError> {
        self.check_accepting()?;
        let name = request.name.clone().unwrap_or_default();
        request::validate_name(&name, "name")?;
        request::validate_tags(&request.tags, "tags")?;
        let runs = request::resolve_experiment(&request, self.inner.config.max_experiment_runs)?;
        let experiment = NewExperiment {
            id: new_id("exp"),
            name: name.clone(),
            tags: request.tags.clone(),
            request_json: serde_json::to_string(&request).unwrap_or_default(),
        };
        let new_runs: Vec<NewRun> = runs
            .iter()
            .enumerate()
            .map(|(position, run)| {
                let run_name = if name.is_empty() {
                    run.label.clone()
                } else {
                    format!("{name}: {}", run.label)
                };
                self.new_run(run, Some(position as i64), run_name, request.tags.clone())
            })
            .collect();
        match self
            .inner
            .store
            .insert_runs(Some(&experiment), &new_runs, self.inner.config.max_queue)
            .await?
        {
            InsertOutcome::QueueFull { queued } => Err(Self::queue_full(queued)),
            _ => {
                self.inner
                    .counters
                    .submitted
                    .fetch_add(new_runs.len() as u64, Ordering::Relaxed);
                for _ in &new_runs {
                    self.inner.work.notify_one();
                }
                Ok(SubmittedExperiment {
                    id: experiment.id,
                    run_ids: new_runs.into_iter().map(|run| run.id).collect(),
                })
            }
        }
    }

    async fn experiment_record(&self, id: &str) -> Result<ExperimentRecord, ServiceError> {
        self.inner
            .store
            .get_experiment(id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "experiment",
                id: id.to_string(),
            })
    }

    async fn experiment_view(
        &self,
        experiment: ExperimentRecord,
    ) -> Result<ExperimentView, ServiceError> {
        let runs = self.inner.store.runs_of_experiment(&experiment.id).await?;
        let ended = runs.iter().filter(|run| run.status.is_terminal()).count();
        let status = if ended == runs.len() {
            "done"
        } else if ended > 0 || runs.iter().any(|run| run.status == RunStatus::Running) {
            "running"
        } else {
            "queued"
        };
        Ok(ExperimentView {
            id: experiment.id,
            name: experiment.name,
            tags: experiment.tags,
            status: status.to_string(),
            runs: runs
                .into_iter()
                .map(|run| ExperimentRunView {
                    id: run.id,
                    status: run.status,
                    outcome: run.outcome,
                    controller: run.controller,
                    label: run.label,
                })
                .collect(),
            created_at: rfc3339(experiment.created_ms),
        })
    }

    pub async fn get_experiment(&self, id: &str) -> Result<ExperimentView, ServiceError> {
        let experiment = self.experiment_record(id).await?;
        self.experiment_view(experiment).await
    }

    pub async fn list_experiments(
        &self,
        size: Option<u32>,
        token: Option<String>,
    ) -> Result<Page<ExperimentView>, ServiceError> {
        let limit = page_size(size)?;
        let before = parse_page_token(token.as_deref())?;
        let mut experiments = self.inner.store.list_experiments(before, limit + 1).await?;
        let next_page_token = if experiments.len() > limit as usize {
            experiments.truncate(limit as usize);
            experiments.last().map(|e| page_token(e.seq))
        } else {
            None
        };
        let mut items = Vec::with_capacity(experiments.len());
        for experiment in experiments {
            items.push(self.experiment_view(experiment).await?);
        }
        Ok(Page {
            items,
            next_page_token,
        })
    }

    /// Table 1 for an experiment (its runs in order, labelled by their column label) or for any
    /// runs (labelled by controller). Runs without metrics yet have empty columns.
    pub async fn comparison(&self, request: ComparisonRequest) -> Result<Comparison, ServiceError> {
        let units = match request.units.as_deref() {
            None => Units::Si,
            Some(name) => Units::parse(name)
                .ok_or_else(|| ServiceError::invalid("units", "must be si or paper"))?,
        };
        let experiment_id = not_empty(request.experiment_id);
        let columns: Vec<(String, String)> = match (experiment_id, request.run_ids.is_empty()) {
            (Some(_), false) => {
                return Err(ServiceError::invalid(
                    "runs",
                    "give an experiment or runs, not both",
                ));
            }
            (None, true) => return Err(ServiceError::invalid("runs", "give at least one run id")),
            (Some(id), true) => {
                self.experiment_record(&id).await?;
                self.inner
                    .store
                    .runs_of_experiment(&id)
                    .await?
                    .into_iter()
                    .map(|run| (run.id, run.label))
                    .collect()
            }
            (None, false) => {
                if request.run_ids.len() > MAX_COMPARED_RUNS {
                    return Err(ServiceError::invalid(
                        "runs",
                        format!("at most {MAX_COMPARED_RUNS} runs"),
                    ));
                }
                let mut columns = Vec::new();
                for (i, id) in request.run_ids.iter().enumerate() {
                    let run = self.inner.store.get_run(id).await?.ok_or_else(|| {
                        ServiceError::invalid(format!("runs[{i}]"), format!("no run has id {id:?}"))
                    })?;
                    columns.push((run.id, run.controller));
                }
                columns
            }
        };
        let mut metrics = Vec::with_capacity(columns.len());
        for (id, _) in &columns {
            let rows = self.inner.store.metrics(id).await?;
            let mut m = Metrics::default();
            for row in rows {
                if row.paper {
                    &mut m.paper_units
                } else {
                    &mut m.values
                }
                .insert(row.name, row.value.unwrap_or(f64::NAN));
            }
            metrics.push(m);
        }
        let labelled: Vec<(String, &Metrics)> = columns
            .iter()
            .zip(&metrics)
            .map(|((_, label), metrics)| (label.clone(), metrics))
            .collect();
        let table = comparison_table(&labelled, units);
        Ok(Comparison {
            run_ids: columns.into_iter().map(|(id, _)| id).collect(),
            units,
            table,
        })
    }

    /// Prometheus text exposition of the service's counters and the queue.
    pub async fn prometheus(&self) -> Result<String, ServiceError> {
        use std::fmt::Write as _;
        let counters = &self.inner.counters;
        let mut out = String::new();
        let counts = self.inner.store.status_counts().await?;
        let count_of = |status: RunStatus| {
            counts
                .iter()
                .find(|(s, _)| *s == status)
                .map_or(0, |(_, n)| *n)
        };
        prometheus_header(
            &mut out,
            "rovlab_runs",
            "gauge",
            "Runs in the database by status.",
        );
        for status in RunStatus::ALL {
            let _ = writeln!(
                out,
                "rovlab_runs{{status=\"{}\"}} {}",
                status.as_str(),
                count_of(status)
            );
        }
        prometheus_value(
            &mut out,
            "rovlab_runs_submitted_total",
            "counter",
            "Runs queued by this process.",
            counters.submitted.load(Ordering::Relaxed),
        );
        prometheus_header(
            &mut out,
            "rovlab_runs_finished_total",
            "counter",
            "Runs ended by this process's workers, by status.",
        );
        for (i, status) in RunStatus::ALL.iter().enumerate().skip(2) {
            let _ = writeln!(
                out,
                "rovlab_runs_finished_total{{status=\"{}\"}} {}",
                status.as_str(),
                counters.finished[i].load(Ordering::Relaxed)
            );
        }
        prometheus_value(
            &mut out,
            "rovlab_runs_requeued_total",
            "counter",
            "Runs returned to the queue after a lost lease.",
            counters.requeued.load(Ordering::Relaxed),
        );
        prometheus_value(
            &mut out,
            "rovlab_simulation_seconds_total",
            "counter",
            "Wall-clock time spent simulating.",
            counters.wall_time_micros.load(Ordering::Relaxed) as f64 / 1e6,
        );
        prometheus_value(
            &mut out,
            "rovlab_runs_in_progress",
            "gauge",
            "Runs simulating in this process.",
            self.inner.running.len(),
        );
        let workers = self.inner.config.worker_count();
        prometheus_value(
            &mut out,
            "rovlab_workers",
            "gauge",
            "Simulation worker threads.",
            workers,
        );
        prometheus_value(
            &mut out,
            "rovlab_queue_depth",
            "gauge",
            "Runs waiting in the queue.",
            count_of(RunStatus::Queued),
        );
        prometheus_value(
            &mut out,
            "rovlab_queue_capacity",
            "gauge",
            "Queued runs beyond which submissions get 429.",
            self.inner.config.max_queue,
        );
        prometheus_value(
            &mut out,
            "rovlab_worker_utilisation",
            "gauge",
            "Busy workers over workers, now (0 to 1).",
            self.inner.running.len() as f64 / workers.max(1) as f64,
        );
        prometheus_value(
            &mut out,
            "rovlab_worker_busy_seconds_total",
            "counter",
            "Time workers spent executing runs; its rate over rovlab_workers is the utilisation over a window.",
            counters.busy_micros.load(Ordering::Relaxed) as f64 / 1e6,
        );
        prometheus_header(
            &mut out,
            "rovlab_run_duration_seconds",
            "histogram",
            "Wall time of runs ended by this process (simulating, encoding, storing).",
        );
        counters
            .run_duration
            .write(&mut out, "rovlab_run_duration_seconds");
        let (raw, stored) = self.inner.store.trace_bytes().await?;
        prometheus_header(
            &mut out,
            "rovlab_trace_bytes",
            "gauge",
            "Bytes of stored traces, raw f64 and encoded.",
        );
        let _ = writeln!(
            out,
            "rovlab_trace_bytes{{form=\"raw\"}} {raw}\nrovlab_trace_bytes{{form=\"stored\"}} {stored}"
        );
        Ok(out)
    }
}

/// The `# HELP` and `# TYPE` lines of one Prometheus metric.
fn prometheus_header(out: &mut String, name: &str, kind: &str, help: &str) {
    use std::fmt::Write as _;
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A Prometheus metric with a single, unlabelled sample.
fn prometheus_value(
    out: &mut String,
    name: &str,
    kind: &str,
    help: &str,
    value: impl std::fmt::Display,
) {
    use std::fmt::Write as _;
    prometheus_header(out, name, kind, help);
    let _ = writeln!(out, "{name} {value}");
}
