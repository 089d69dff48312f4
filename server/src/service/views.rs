//! What the APIs show: the response structs of runs, experiments, metrics, traces and tables.

use std::collections::BTreeMap;

use serde::Serialize;

use rovlab_sim::experiment::metrics::Metrics;
use rovlab_sim::experiment::table::{ComparisonTable, Units};

use crate::domain::{RunOutcome, RunStatus};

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
    /// The worker that claimed the run last (its `--name`, by default hostname:pid).
    pub worker: Option<String>,
    /// The worker of each attempt, oldest first.
    pub attempt_workers: Vec<String>,
    /// How much of the trace is stored: `"full"`, `{"decimate": k}` or `"none"`.
    #[schema(value_type = crate::domain::TraceRetention)]
    pub trace: crate::domain::TraceRetention,
}

/// A run in a listing: a [`RunView`] without the scenario (which can be megabytes; read it from
/// `GET /v1/runs/{id}`).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RunSummary {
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
    /// The worker that claimed the run last.
    pub worker: Option<String>,
}

impl From<RunView> for RunSummary {
    fn from(run: RunView) -> Self {
        RunSummary {
            id: run.id,
            status: run.status,
            outcome: run.outcome,
            name: run.name,
            tags: run.tags,
            controller: run.controller,
            label: run.label,
            experiment_id: run.experiment_id,
            scenario_hash: run.scenario_hash,
            code_version: run.code_version,
            attempts: run.attempts,
            progress: run.progress,
            duration_s: run.duration_s,
            outcome_time_s: run.outcome_time_s,
            wall_time_s: run.wall_time_s,
            error: run.error,
            created_at: run.created_at,
            started_at: run.started_at,
            finished_at: run.finished_at,
            worker: run.worker,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Pass as `page_token` for the next page; null on the last page.
    pub next_page_token: Option<String>,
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
    /// True when an earlier submission with the same idempotency key is returned.
    #[serde(skip)]
    pub replayed: bool,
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

#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// One per column; for a Monte Carlo experiment every run, column by column.
    pub run_ids: Vec<String>,
    /// The compared runs that have not ended yet (queued or running): their columns are empty.
    pub unfinished_run_ids: Vec<String>,
    pub units: Units,
    pub table: ComparisonTable,
    /// Samples per column of a Monte Carlo experiment (its rows carry a `stat`).
    pub samples_per_column: Option<usize>,
}

impl Comparison {
    /// `complete` when every compared run has ended, else `incomplete`.
    pub fn status(&self) -> &'static str {
        if self.unfinished_run_ids.is_empty() {
            "complete"
        } else {
            "incomplete"
        }
    }

    /// The table as Markdown, with a note under it while runs have not ended.
    pub fn markdown(&self) -> String {
        let mut text = self.table.to_markdown();
        if !self.unfinished_run_ids.is_empty() {
            text.push_str(&format!(
                "\n_Incomplete: {} of {} runs have not finished; their columns are empty._\n",
                self.unfinished_run_ids.len(),
                self.run_ids.len()
            ));
        }
        text
    }
}
