//! An experiment request expanded into the rows to store: its base scenario once, and per run a
//! summary and the replacements that turn the base into its scenario ([`crate::scenario_patch`]).
//!
//! The expansion runs on a blocking thread and holds one resolved scenario at a time, so a sweep
//! of a large scenario costs the base plus the runs' changes, in memory and in the database.

use serde_json::Value;

use super::request::{self, ExperimentRequest, ResolvedRun};
use super::{ServiceError, limits};
use crate::domain::TraceRetention;
use crate::scenario_patch;

/// What a batch may hold.
#[derive(Debug, Clone, Copy)]
pub struct BatchLimits {
    pub max_runs: usize,
    pub max_trace_points: usize,
    pub max_stored_bytes: usize,
    /// Samples of one Monte Carlo experiment (N).
    pub max_samples: usize,
}

/// One run of a batch, without its scenario (that is the base with `patch`, or `scenario_json`
/// when the patch could not reproduce it exactly).
#[derive(Debug, Clone)]
pub struct BatchRun {
    pub label: String,
    pub controller: String,
    pub duration_s: f64,
    pub scenario_hash: String,
    /// Empty when `patch` is given.
    pub scenario_json: String,
    pub patch: Option<String>,
    /// How much of the trace to store (none for Monte Carlo samples beyond `keep_traces`).
    pub trace: crate::domain::TraceRetention,
    /// The scenario's seed, none when 0 ([`crate::store::NewRun::seed`]).
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, Default)]
pub struct Batch {
    /// The first run's scenario, which every patch applies to.
    pub base_scenario_json: Option<String>,
    pub runs: Vec<BatchRun>,
}

/// The field of the request that made run `index`, for errors.
fn source_field(request: &ExperimentRequest, index: usize) -> String {
    if request.runs.is_some() {
        format!("runs[{index}]")
    } else if request.sweep.is_some() {
        "sweep".into()
    } else {
        "preset".into()
    }
}

/// Expands `request` (whose stored JSON is `request_bytes` long) into its runs, checking each
/// run's trace points and the bytes the whole batch will store.
pub fn expand(
    request: &ExperimentRequest,
    request_bytes: usize,
    limits: BatchLimits,
) -> Result<Batch, ServiceError> {
    let mut batch = Batch::default();
    let mut base: Option<Value> = None;
    let mut stored_bytes = request_bytes;
    for_each_run(request, limits, &mut |run: ResolvedRun| {
        let index = batch.runs.len();
        let context = format!(" (run {index}, {})", run.label);
        limits::check_trace_points(&run.scenario, limits.max_trace_points, &context)?;
        if base.is_none() {
            // Parsed back from its text, as it will be read, so the patches rebuild exactly.
            base = serde_json::from_str(&run.scenario_json).ok();
            stored_bytes += run.scenario_json.len();
            batch.base_scenario_json = Some(run.scenario_json.clone());
        }
        let patch = base
            .as_ref()
            .and_then(|base| scenario_patch::patch_for(base, &run.scenario_json));
        stored_bytes += patch.as_ref().map_or(run.scenario_json.len(), String::len);
        limits::check_stored_bytes(
            stored_bytes,
            limits.max_stored_bytes,
            &source_field(request, index),
        )?;
        batch.runs.push(BatchRun {
            seed: run.seed(),
            controller: run.scenario.controller_label(),
            duration_s: run.scenario.duration_s(),
            scenario_json: if patch.is_some() {
                String::new()
            } else {
                run.scenario_json
            },
            scenario_hash: run.scenario_hash,
            // The experiment's retention, but none for the samples Monte Carlo drops.
            trace: match run.trace {
                TraceRetention::Full => request.trace.unwrap_or_default(),
                other => other,
            },
            label: run.label,
            patch,
        });
        Ok(())
    })?;
    Ok(batch)
}

/// Hands every run of `request` to `emit`, in column order. A Monte Carlo experiment is resolved
/// whole first (its samples are drawn per column, G × N capped by `max_runs`); any other batch is
/// expanded one run at a time.
fn for_each_run(
    request: &ExperimentRequest,
    limits: BatchLimits,
    emit: &mut dyn FnMut(ResolvedRun) -> Result<(), ServiceError>,
) -> Result<(), ServiceError> {
    if request.monte_carlo.is_none() {
        return request::for_each_experiment_run(request, limits.max_runs, emit);
    }
    let experiment_limits = request::ExperimentLimits {
        max_runs: limits.max_runs,
        max_samples: limits.max_samples,
    };
    for run in request::resolve_experiment(request, experiment_limits)? {
        emit(run)?;
    }
    Ok(())
}
