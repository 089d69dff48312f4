//! The process's Prometheus metrics (with `prometheus-client`, the official Rust client): the
//! counters and the run-duration histogram that workers and the service record into, and the
//! gauges of the queue, set from the store at scrape time by the service.

use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

use crate::domain::RunStatus;

/// Upper bounds (s) of the run-duration histogram's buckets.
pub const RUN_DURATION_BUCKETS_S: [f64; 14] = [
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0,
];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabel {
    status: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PhaseLabel {
    phase: &'static str,
}

/// The phases of a run's life in a worker, as `rovlab_run_phase_seconds_total` labels them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Taking a run from the queue (its transaction and rebuilding its scenario).
    Claim,
    /// The simulation itself.
    Simulate,
    /// Encoding the trace, metrics and series for storage (on the simulation thread).
    Encode,
    /// Writing the result: waiting for the writer and the transaction that ends the run.
    Store,
}

impl Phase {
    pub const ALL: [Phase; 4] = [Phase::Claim, Phase::Simulate, Phase::Encode, Phase::Store];

    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Claim => "claim",
            Phase::Simulate => "simulate",
            Phase::Encode => "encode",
            Phase::Store => "store",
        }
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct FormLabel {
    form: &'static str,
}

type SecondsCounter = Counter<f64, AtomicU64>;

/// What this process counted since it started, and the registry `/metrics` encodes.
pub struct Telemetry {
    registry: Registry,
    submitted: Counter,
    finished: Family<StatusLabel, Counter>,
    requeued: Counter,
    simulation_seconds: SecondsCounter,
    /// Wall time of the runs this process ended (simulation, encoding and storing).
    run_duration: Histogram,
    /// Time workers spent executing runs, for utilisation over a window.
    busy_seconds: SecondsCounter,
    runs: Family<StatusLabel, Gauge>,
    in_progress: Gauge,
    workers: Gauge,
    queue_depth: Gauge,
    queue_capacity: Gauge,
    utilisation: Gauge<f64, AtomicU64>,
    trace_bytes: Family<FormLabel, Gauge>,
    /// Worker time per phase of a run, so a benchmark can split where a run's time goes.
    phase_seconds: Family<PhaseLabel, SecondsCounter>,
}

/// The gauges read at scrape time: the queue from the store, the workers from the process.
pub struct Gauges {
    pub runs_by_status: Vec<(RunStatus, i64)>,
    pub in_progress: usize,
    pub workers: usize,
    pub queue_capacity: usize,
    pub trace_bytes_raw: i64,
    pub trace_bytes_stored: i64,
}

/// Statuses a run ends with, as `rovlab_runs_finished_total` labels them.
const ENDED: [RunStatus; 3] = [RunStatus::Done, RunStatus::Failed, RunStatus::Cancelled];

impl Default for Telemetry {
    fn default() -> Self {
        let mut telemetry = Telemetry {
            registry: Registry::default(),
            submitted: Counter::default(),
            finished: Family::default(),
            requeued: Counter::default(),
            simulation_seconds: SecondsCounter::default(),
            run_duration: Histogram::new(RUN_DURATION_BUCKETS_S),
            busy_seconds: SecondsCounter::default(),
            runs: Family::default(),
            in_progress: Gauge::default(),
            workers: Gauge::default(),
            queue_depth: Gauge::default(),
            queue_capacity: Gauge::default(),
            utilisation: Gauge::default(),
            trace_bytes: Family::default(),
            phase_seconds: Family::default(),
        };
        // Every label is shown from the start, at zero.
        for status in RunStatus::ALL {
            let _ = telemetry.runs.get_or_create(&label(status));
        }
        for status in ENDED {
            let _ = telemetry.finished.get_or_create(&label(status));
        }
        for phase in Phase::ALL {
            let _ = telemetry.phase_seconds.get_or_create(&phase_label(phase));
        }
        telemetry.register();
        telemetry
    }
}

fn label(status: RunStatus) -> StatusLabel {
    StatusLabel {
        status: status.as_str(),
    }
}

fn phase_label(phase: Phase) -> PhaseLabel {
    PhaseLabel {
        phase: phase.as_str(),
    }
}

/// `usize` and `i64` as a gauge value (saturating; the counts are far below).
fn int(value: impl TryInto<i64>) -> i64 {
    value.try_into().unwrap_or(i64::MAX)
}

impl Telemetry {
    /// Registers every metric under its exposition name (counters gain `_total`).
    fn register(&mut self) {
        let registry = &mut self.registry;
        registry.register(
            "rovlab_runs",
            "Runs in the database by status.",
            self.runs.clone(),
        );
        registry.register(
            "rovlab_runs_submitted",
            "Runs queued by this process.",
            self.submitted.clone(),
        );
        registry.register(
            "rovlab_runs_finished",
            "Runs ended by this process's workers, by status.",
            self.finished.clone(),
        );
        registry.register(
            "rovlab_runs_requeued",
            "Runs returned to the queue after a lost lease.",
            self.requeued.clone(),
        );
        registry.register(
            "rovlab_simulation_seconds",
            "Wall-clock time spent simulating.",
            self.simulation_seconds.clone(),
        );
        registry.register(
            "rovlab_runs_in_progress",
            "Runs simulating in this process.",
            self.in_progress.clone(),
        );
        registry.register(
            "rovlab_workers",
            "Simulation worker threads.",
            self.workers.clone(),
        );
        registry.register(
            "rovlab_queue_depth",
            "Runs waiting in the queue.",
            self.queue_depth.clone(),
        );
        registry.register(
            "rovlab_queue_capacity",
            "Queued runs beyond which submissions get 429.",
            self.queue_capacity.clone(),
        );
        registry.register(
            "rovlab_worker_utilisation",
            "Busy workers over workers, now (0 to 1).",
            self.utilisation.clone(),
        );
        registry.register(
            "rovlab_worker_busy_seconds",
            "Time workers spent executing runs; its rate over rovlab_workers is the utilisation over a window.",
            self.busy_seconds.clone(),
        );
        registry.register(
            "rovlab_run_duration_seconds",
            "Wall time of runs ended by this process (simulating, encoding, storing).",
            self.run_duration.clone(),
        );
        registry.register(
            "rovlab_trace_bytes",
            "Bytes of stored traces, raw f64 and encoded.",
            self.trace_bytes.clone(),
        );
        registry.register(
            "rovlab_run_phase_seconds",
            "Worker time spent per phase of a run: claim, simulate, encode, store.",
            self.phase_seconds.clone(),
        );
    }

    /// A worker spent `elapsed` in `phase` of one run.
    pub fn phase(&self, phase: Phase, elapsed: Duration) {
        self.phase_seconds
            .get_or_create(&phase_label(phase))
            .inc_by(elapsed.as_secs_f64());
    }

    pub fn runs_submitted(&self, count: usize) {
        self.submitted.inc_by(count as u64);
    }

    /// A run this process ended, with the wall time its simulation took.
    pub fn run_finished(&self, status: RunStatus, simulation_s: f64) {
        if ENDED.contains(&status) {
            self.finished.get_or_create(&label(status)).inc();
        }
        self.simulation_seconds.inc_by(simulation_s);
    }

    /// A queued run this process cancelled (no worker involved).
    pub fn run_cancelled(&self) {
        self.finished
            .get_or_create(&label(RunStatus::Cancelled))
            .inc();
    }

    pub fn runs_requeued(&self, count: usize) {
        self.requeued.inc_by(count as u64);
    }

    /// A worker spent `elapsed` executing one run (simulating, encoding, storing).
    pub fn run_executed(&self, elapsed: Duration) {
        self.run_duration.observe(elapsed.as_secs_f64());
        self.busy_seconds.inc_by(elapsed.as_secs_f64());
    }

    /// The exposition of the counters and `gauges`, in the Prometheus/OpenMetrics text format.
    pub fn render(&self, gauges: &Gauges) -> String {
        let count_of = |status: RunStatus| {
            gauges
                .runs_by_status
                .iter()
                .find(|(s, _)| *s == status)
                .map_or(0, |(_, n)| *n)
        };
        for status in RunStatus::ALL {
            self.runs
                .get_or_create(&label(status))
                .set(count_of(status));
        }
        self.in_progress.set(int(gauges.in_progress));
        self.workers.set(int(gauges.workers));
        self.queue_depth.set(count_of(RunStatus::Queued));
        self.queue_capacity.set(int(gauges.queue_capacity));
        self.utilisation
            .set(gauges.in_progress as f64 / gauges.workers.max(1) as f64);
        self.trace_bytes
            .get_or_create(&FormLabel { form: "raw" })
            .set(gauges.trace_bytes_raw);
        self.trace_bytes
            .get_or_create(&FormLabel { form: "stored" })
            .set(gauges.trace_bytes_stored);
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = encode(&mut out, &self.registry);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gauges() -> Gauges {
        Gauges {
            runs_by_status: vec![(RunStatus::Queued, 2), (RunStatus::Done, 1)],
            in_progress: 1,
            workers: 2,
            queue_capacity: 10,
            trace_bytes_raw: 800,
            trace_bytes_stored: 100,
        }
    }

    #[test]
    fn the_exposition_keeps_the_metric_names_and_labels() {
        let telemetry = Telemetry::default();
        telemetry.runs_submitted(3);
        telemetry.run_finished(RunStatus::Done, 0.5);
        telemetry.run_cancelled();
        telemetry.run_executed(Duration::from_millis(700));
        let text = telemetry.render(&gauges());
        for line in [
            "rovlab_runs{status=\"queued\"} 2",
            "rovlab_runs{status=\"running\"} 0",
            "rovlab_runs_submitted_total 3",
            "rovlab_runs_finished_total{status=\"done\"} 1",
            "rovlab_runs_finished_total{status=\"failed\"} 0",
            "rovlab_runs_finished_total{status=\"cancelled\"} 1",
            "rovlab_runs_requeued_total 0",
            "rovlab_queue_depth 2",
            "rovlab_queue_capacity 10",
            "rovlab_worker_utilisation 0.5",
            "rovlab_run_duration_seconds_bucket{le=\"+Inf\"} 1",
            "rovlab_run_duration_seconds_count 1",
            "rovlab_trace_bytes{form=\"raw\"} 800",
            "rovlab_trace_bytes{form=\"stored\"} 100",
            "# TYPE rovlab_run_duration_seconds histogram",
            "rovlab_run_phase_seconds_total{phase=\"encode\"} 0.0",
        ] {
            assert!(text.lines().any(|l| l == line), "{line} missing:\n{text}");
        }
    }
}
