//! The process's Prometheus metrics: counters and the run-duration histogram that workers and the
//! service record into, and the text exposition `/metrics` serves (with the queue's gauges, read
//! from the store at scrape time by the service).

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crate::domain::RunStatus;

/// Upper bounds (s) of the run-duration histogram's buckets.
pub const RUN_DURATION_BUCKETS_S: [f64; 14] = [
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0,
];

/// What this process counted since it started.
#[derive(Default)]
pub struct Telemetry {
    submitted: AtomicU64,
    finished: [AtomicU64; 5],
    requeued: AtomicU64,
    wall_time_micros: AtomicU64,
    /// Wall time of the runs this process ended (simulation, encoding and storing).
    run_duration: Histogram,
    /// Time workers spent executing runs (µs), for utilisation.
    busy_micros: AtomicU64,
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

impl Telemetry {
    pub fn runs_submitted(&self, count: usize) {
        self.submitted.fetch_add(count as u64, Ordering::Relaxed);
    }

    /// A run this process ended, with the wall time its simulation took.
    pub fn run_finished(&self, status: RunStatus, simulation_s: f64) {
        self.finished[status_slot(status)].fetch_add(1, Ordering::Relaxed);
        self.wall_time_micros
            .fetch_add((simulation_s * 1e6) as u64, Ordering::Relaxed);
    }

    /// A queued run this process cancelled (no worker involved).
    pub fn run_cancelled(&self) {
        self.finished[status_slot(RunStatus::Cancelled)].fetch_add(1, Ordering::Relaxed);
    }

    pub fn runs_requeued(&self, count: usize) {
        self.requeued.fetch_add(count as u64, Ordering::Relaxed);
    }

    /// A worker spent `elapsed` executing one run (simulating, encoding, storing).
    pub fn run_executed(&self, elapsed: Duration) {
        self.run_duration.observe(elapsed);
        self.busy_micros
            .fetch_add(elapsed.as_micros() as u64, Ordering::Relaxed);
    }

    /// Prometheus text exposition of the counters and `gauges`.
    pub fn render(&self, gauges: &Gauges) -> String {
        let mut out = String::new();
        let count_of = |status: RunStatus| {
            gauges
                .runs_by_status
                .iter()
                .find(|(s, _)| *s == status)
                .map_or(0, |(_, n)| *n)
        };
        header(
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
        value(
            &mut out,
            "rovlab_runs_submitted_total",
            "counter",
            "Runs queued by this process.",
            self.submitted.load(Ordering::Relaxed),
        );
        header(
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
                self.finished[i].load(Ordering::Relaxed)
            );
        }
        value(
            &mut out,
            "rovlab_runs_requeued_total",
            "counter",
            "Runs returned to the queue after a lost lease.",
            self.requeued.load(Ordering::Relaxed),
        );
        value(
            &mut out,
            "rovlab_simulation_seconds_total",
            "counter",
            "Wall-clock time spent simulating.",
            self.wall_time_micros.load(Ordering::Relaxed) as f64 / 1e6,
        );
        value(
            &mut out,
            "rovlab_runs_in_progress",
            "gauge",
            "Runs simulating in this process.",
            gauges.in_progress,
        );
        value(
            &mut out,
            "rovlab_workers",
            "gauge",
            "Simulation worker threads.",
            gauges.workers,
        );
        value(
            &mut out,
            "rovlab_queue_depth",
            "gauge",
            "Runs waiting in the queue.",
            count_of(RunStatus::Queued),
        );
        value(
            &mut out,
            "rovlab_queue_capacity",
            "gauge",
            "Queued runs beyond which submissions get 429.",
            gauges.queue_capacity,
        );
        value(
            &mut out,
            "rovlab_worker_utilisation",
            "gauge",
            "Busy workers over workers, now (0 to 1).",
            gauges.in_progress as f64 / gauges.workers.max(1) as f64,
        );
        value(
            &mut out,
            "rovlab_worker_busy_seconds_total",
            "counter",
            "Time workers spent executing runs; its rate over rovlab_workers is the utilisation over a window.",
            self.busy_micros.load(Ordering::Relaxed) as f64 / 1e6,
        );
        header(
            &mut out,
            "rovlab_run_duration_seconds",
            "histogram",
            "Wall time of runs ended by this process (simulating, encoding, storing).",
        );
        self.run_duration
            .write(&mut out, "rovlab_run_duration_seconds");
        header(
            &mut out,
            "rovlab_trace_bytes",
            "gauge",
            "Bytes of stored traces, raw f64 and encoded.",
        );
        let _ = writeln!(
            out,
            "rovlab_trace_bytes{{form=\"raw\"}} {}\nrovlab_trace_bytes{{form=\"stored\"}} {}",
            gauges.trace_bytes_raw, gauges.trace_bytes_stored
        );
        out
    }
}

fn status_slot(status: RunStatus) -> usize {
    RunStatus::ALL
        .iter()
        .position(|s| *s == status)
        .unwrap_or(3)
}

/// A Prometheus histogram of durations over [`RUN_DURATION_BUCKETS_S`] (the last slot is +Inf).
#[derive(Default)]
struct Histogram {
    counts: [AtomicU64; RUN_DURATION_BUCKETS_S.len() + 1],
    sum_micros: AtomicU64,
}

impl Histogram {
    fn observe(&self, duration: Duration) {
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

/// The `# HELP` and `# TYPE` lines of one Prometheus metric.
fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A Prometheus metric with a single, unlabelled sample.
fn value(out: &mut String, name: &str, kind: &str, help: &str, value: impl std::fmt::Display) {
    header(out, name, kind, help);
    let _ = writeln!(out, "{name} {value}");
}
