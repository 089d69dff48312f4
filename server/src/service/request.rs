//! The requests the service accepts, and their one conversion into validated core scenarios.
//!
//! REST deserialises these from JSON bodies; gRPC builds them from proto messages. Nothing past this
//! module sees unvalidated input: a [`ResolvedRun`] holds a `rovlab_sim::Scenario` that passed
//! `validate()`, its canonical JSON and its hash.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use rovlab_sim::experiment::monte_carlo::MonteCarloSpec;
use rovlab_sim::experiment::scenario::{merge_patch, scenario_from_value};
use rovlab_sim::{Scenario, experiment::presets};

use super::ServiceError;
use crate::domain::TraceRetention;

/// Monte Carlo samples per column whose traces are kept when `keep_traces` is not given: enough
/// to look at a few runs of each controller; the rest store metrics only.
pub const DEFAULT_KEEP_TRACES: usize = 5;

/// Longest run or experiment name (characters).
pub const MAX_NAME_CHARS: usize = 200;
/// Most tags on one run or experiment.
pub const MAX_TAGS: usize = 32;
/// Longest tag (characters).
pub const MAX_TAG_CHARS: usize = 64;
/// Longest idempotency key (characters).
pub const MAX_IDEMPOTENCY_KEY_CHARS: usize = 200;
/// Most parameters of one sweep.
pub const MAX_SWEEP_PARAMETERS: usize = 8;

/// One run: a whole scenario, or a preset with overrides.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunRequest {
    /// A whole scenario: the JSON printed by `rovlab-sim preset` (or a run's `scenario`).
    #[schema(value_type = Option<Object>)]
    pub scenario: Option<Value>,
    /// A preset name (`paper`), instead of `scenario`.
    pub preset: Option<String>,
    /// With a preset: pid | mf_hosmc | mf_hosmc_aw | mpc | ampc | open_loop (default pid).
    pub controller: Option<String>,
    /// With a preset: text (default) | authors.
    pub variant: Option<String>,
    /// With a preset: the vehicle preset, kaxan (default, the paper's) | bluerov2_heavy.
    pub vehicle: Option<String>,
    /// A JSON merge patch (RFC 7396) applied to the scenario.
    #[schema(value_type = Option<Object>)]
    pub overrides: Option<Value>,
    pub name: Option<String>,
    #[serde(default)]
    pub tags: Vec<String>,
    /// How much of the trace to store: `"full"` (default), `{"decimate": k}` (every k-th row,
    /// lossless) or `"none"` (metrics only).
    #[serde(default)]
    #[schema(value_type = Option<TraceRetention>)]
    pub trace: Option<TraceRetention>,
    /// Resubmitting with the same key returns the same run (REST: the `Idempotency-Key` header).
    #[serde(skip)]
    pub idempotency_key: Option<String>,
    /// Who submits it (set by the API from the token or address), for the per-client quota.
    #[serde(skip)]
    pub client: Option<String>,
}

/// A batch of runs: a preset suite, or a base scenario with per-run overrides or a grid sweep.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExperimentRequest {
    /// `paper` alone submits Table 1's suite (PID, MF-HOSMC, MF-HOSMC-AW, MPC, AMPC). With
    /// `controller`, it is the base scenario of `runs` or `sweep`.
    pub preset: Option<String>,
    pub variant: Option<String>,
    pub controller: Option<String>,
    /// With a preset: the vehicle preset, kaxan (default) | bluerov2_heavy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<String>,
    /// A base scenario (JSON), instead of a preset.
    #[schema(value_type = Option<Object>)]
    pub base: Option<Value>,
    /// One run per entry: the base with this merge patch.
    pub runs: Option<Vec<RunOverride>>,
    /// A grid over numeric fields of the base: one run per combination.
    pub sweep: Option<Sweep>,
    /// `{"runs": N, "seed": S, "vary": [...]}`: N samples of every column (suite controller, run
    /// or grid point), the same N for each (common random numbers). Each sample has its own
    /// scenario seed and, per `vary` entry, a value drawn for a JSON pointer into the scenario:
    /// `{"path": "/payloads/0/shape/density_kg_m3", "distribution": "normal", "mean": 1000,
    /// "std": 50}`, `uniform` (low, high), `log_normal` (mu, sigma of ln x), `choice` (values).
    /// `keep_traces: K` stores the traces (as `trace` says) of the first K samples of each column
    /// only (default 5); the others keep metrics only.
    #[schema(value_type = Option<Object>)]
    pub monte_carlo: Option<MonteCarloSpec>,
    pub name: Option<String>,
    #[serde(default)]
    pub tags: Vec<String>,
    /// The trace retention of every run (as a run's `trace`); Monte Carlo samples beyond
    /// `keep_traces` store none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<TraceRetention>)]
    pub trace: Option<TraceRetention>,
    /// Resubmitting with the same key returns the same experiment (REST: the `Idempotency-Key`
    /// header).
    #[serde(skip)]
    pub idempotency_key: Option<String>,
    /// Who submits it (set by the API from the token or address), for the per-client quota.
    #[serde(skip)]
    pub client: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunOverride {
    /// Column label (default: the controller label of the patched scenario).
    pub label: Option<String>,
    #[schema(value_type = Object)]
    pub overrides: Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Sweep {
    pub parameters: Vec<SweepParameter>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepParameter {
    /// JSON pointer (RFC 6901) to a numeric field of the scenario, e.g. `/controller/kp/0`.
    pub path: String,
    pub values: Vec<f64>,
}

/// A validated run, ready to be queued.
#[derive(Debug, Clone)]
pub struct ResolvedRun {
    pub label: String,
    /// How much of its trace to store (none for Monte Carlo samples beyond `keep_traces`).
    pub trace: TraceRetention,
    pub scenario: Scenario,
    /// Canonical JSON (keys sorted): what is stored and rerun.
    pub scenario_json: String,
    /// SHA-256 of `scenario_json`, hex.
    pub scenario_hash: String,
}

impl ResolvedRun {
    /// The scenario's seed; 0 (left out of the canonical JSON) is none.
    pub fn seed(&self) -> Option<u64> {
        (self.scenario.seed != 0).then_some(self.scenario.seed)
    }

    pub(crate) fn new(label: Option<String>, scenario: Scenario) -> Self {
        let scenario_json =
            serde_json::to_string(&scenario.to_value()).expect("a scenario serialises");
        let scenario_hash = sha256_hex(scenario_json.as_bytes());
        let label = label.unwrap_or_else(|| scenario.controller_label());
        ResolvedRun {
            label,
            trace: TraceRetention::Full,
            scenario,
            scenario_json,
            scenario_hash,
        }
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|byte| format!("{byte:02x}"))
        .collect()
}

/// Resolves a run request into a validated scenario; errors name the field under `scenario`,
/// `preset`, `controller`, `variant` or `overrides`.
pub fn resolve_run(request: &RunRequest) -> Result<ResolvedRun, ServiceError> {
    if let Some(run) = resolved_before(request) {
        return Ok(run);
    }
    if let Some(key) = PresetKey::of(request) {
        let mut run = key.resolve()?;
        run.trace = request.trace.unwrap_or_default();
        return Ok(run);
    }
    let scenario = base_scenario(
        request.scenario.as_ref(),
        "scenario",
        request.preset.as_deref(),
        request.controller.as_deref(),
        request.variant.as_deref(),
        request.vehicle.as_deref(),
    )?;
    let scenario = match &request.overrides {
        Some(patch) => patched(&scenario, patch, "overrides")?,
        None => scenario_from_value(scenario).map_err(|e| ServiceError::spec(e, "scenario"))?,
    };
    let mut run = ResolvedRun::new(None, scenario);
    run.trace = request.trace.unwrap_or_default();
    Ok(run)
}

/// `request`'s run when it is a bare preset resolved before: no JSON work, so cheap enough for
/// the async runtime. `None` otherwise ([`resolve_run`] then does the work).
pub fn resolved_before(request: &RunRequest) -> Option<ResolvedRun> {
    let mut run = PresetKey::of(request)?.resolved()?;
    run.trace = request.trace.unwrap_or_default();
    Some(run)
}

/// A preset named without a scenario or overrides: a pure function of these four names, so its
/// run is resolved, validated and serialised once per process and then copied ([`PRESET_RUNS`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct PresetKey {
    preset: String,
    controller: Option<String>,
    variant: Option<String>,
    vehicle: Option<String>,
}

/// The runs of the presets submitted so far, by their names. Only presets that resolved are
/// kept, so it holds at most one entry per valid combination of names (a few dozen).
static PRESET_RUNS: std::sync::LazyLock<
    std::sync::Mutex<std::collections::HashMap<PresetKey, ResolvedRun>>,
> = std::sync::LazyLock::new(Default::default);

impl PresetKey {
    /// The key of `request` when it is a bare preset (no scenario, no overrides).
    fn of(request: &RunRequest) -> Option<PresetKey> {
        match (&request.scenario, &request.preset, &request.overrides) {
            (None, Some(preset), None) => Some(PresetKey {
                preset: preset.clone(),
                controller: request.controller.clone(),
                variant: request.variant.clone(),
                vehicle: request.vehicle.clone(),
            }),
            _ => None,
        }
    }

    /// The run resolved before for these names, if any.
    fn resolved(&self) -> Option<ResolvedRun> {
        PRESET_RUNS
            .lock()
            .expect("preset runs lock")
            .get(self)
            .cloned()
    }

    /// Resolves the preset (errors as [`base_scenario`] and [`scenario_from_value`] name them)
    /// and keeps the run. The preset's scenario is validated as it is, not through JSON: the
    /// canonical JSON is the same (`preset_runs_are_the_runs_of_their_json_round_trip`).
    fn resolve(&self) -> Result<ResolvedRun, ServiceError> {
        let scenario = presets::preset_on(
            &self.preset,
            self.controller.as_deref(),
            self.variant.as_deref(),
            self.vehicle.as_deref(),
        )
        .map_err(|e| ServiceError::spec(e, ""))?;
        scenario
            .validate()
            .map_err(|e| ServiceError::spec(e, "scenario"))?;
        let run = ResolvedRun::new(None, scenario);
        PRESET_RUNS
            .lock()
            .expect("preset runs lock")
            .insert(self.clone(), run.clone());
        Ok(run)
    }
}

/// The base scenario as JSON (not yet validated: overrides may still fix it).
fn base_scenario(
    scenario: Option<&Value>,
    scenario_field: &str,
    preset: Option<&str>,
    controller: Option<&str>,
    variant: Option<&str>,
    vehicle: Option<&str>,
) -> Result<Value, ServiceError> {
    match (scenario, preset) {
        (Some(_), Some(_)) => Err(ServiceError::invalid(
            "preset",
            format!("give either {scenario_field} or preset, not both"),
        )),
        (None, None) => Err(ServiceError::invalid(
            scenario_field,
            format!("give {scenario_field} or preset"),
        )),
        (Some(value), None) => {
            if controller.is_some() {
                return Err(ServiceError::invalid(
                    "controller",
                    "only with preset (set it in the scenario instead)",
                ));
            }
            if variant.is_some() {
                return Err(ServiceError::invalid("variant", "only with preset"));
            }
            if vehicle.is_some() {
                return Err(ServiceError::invalid(
                    "vehicle",
                    "only with preset (set the scenario's vehicle instead)",
                ));
            }
            if !value.is_object() {
                return Err(ServiceError::invalid(
                    scenario_field,
                    "must be a JSON object",
                ));
            }
            Ok(value.clone())
        }
        (None, Some(name)) => {
            let scenario = presets::preset_on(name, controller, variant, vehicle)
                .map_err(|e| ServiceError::spec(e, ""))?;
            Ok(scenario.to_value())
        }
    }
}

/// `base` with a merge patch, validated. Errors inside the patched scenario are reported under
/// `scenario` with the rule saying which patch made it.
fn patched(base: &Value, patch: &Value, patch_field: &str) -> Result<Scenario, ServiceError> {
    if !patch.is_object() {
        return Err(ServiceError::invalid(
            patch_field,
            "must be a JSON object (an RFC 7396 merge patch)",
        ));
    }
    let mut value = base.clone();
    merge_patch(&mut value, patch);
    scenario_from_value(value).map_err(|e| {
        let e = e.within("scenario");
        ServiceError::invalid(
            e.field,
            format!("{} (after applying {patch_field})", e.rule),
        )
    })
}

/// Checks a name: at most [`MAX_NAME_CHARS`] characters, no control characters.
pub fn validate_name(name: &str, field: &str) -> Result<(), ServiceError> {
    if name.chars().count() > MAX_NAME_CHARS {
        return Err(ServiceError::invalid(
            field,
            format!("must be at most {MAX_NAME_CHARS} characters"),
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(ServiceError::invalid(
            field,
            "must not contain control characters",
        ));
    }
    Ok(())
}

/// Checks tags: at most [`MAX_TAGS`], each 1 to [`MAX_TAG_CHARS`] of `A-Z a-z 0-9 . _ - : / =`.
pub fn validate_tags(tags: &[String], field: &str) -> Result<(), ServiceError> {
    if tags.len() > MAX_TAGS {
        return Err(ServiceError::invalid(
            field,
            format!("at most {MAX_TAGS} tags"),
        ));
    }
    for (i, tag) in tags.iter().enumerate() {
        if tag.is_empty() || tag.chars().count() > MAX_TAG_CHARS {
            return Err(ServiceError::invalid(
                format!("{field}[{i}]"),
                format!("must be 1 to {MAX_TAG_CHARS} characters"),
            ));
        }
        if !tag
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "._-:/=".contains(c))
        {
            return Err(ServiceError::invalid(
                format!("{field}[{i}]"),
                "may contain only letters, digits and . _ - : / =",
            ));
        }
    }
    Ok(())
}

pub fn validate_idempotency_key(key: &str) -> Result<(), ServiceError> {
    if key.is_empty() || key.chars().count() > MAX_IDEMPOTENCY_KEY_CHARS {
        return Err(ServiceError::invalid(
            "idempotency_key",
            format!("must be 1 to {MAX_IDEMPOTENCY_KEY_CHARS} characters"),
        ));
    }
    if key.chars().any(char::is_control) {
        return Err(ServiceError::invalid(
            "idempotency_key",
            "must not contain control characters",
        ));
    }
    Ok(())
}

/// Caps on what one experiment may create (from the configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExperimentLimits {
    /// Runs of one experiment, Monte Carlo samples included (G × N).
    pub max_runs: usize,
    /// Samples of one Monte Carlo experiment (N).
    pub max_samples: usize,
}

/// Expands an experiment into its validated runs, in column order; with `monte_carlo`, each
/// column's N samples in sample order (position = column · N + sample).
pub fn resolve_experiment(
    request: &ExperimentRequest,
    limits: ExperimentLimits,
) -> Result<Vec<ResolvedRun>, ServiceError> {
    let columns = resolve_columns(request, limits.max_runs)?;
    match &request.monte_carlo {
        None => Ok(columns),
        Some(spec) => resolve_monte_carlo(&columns, spec, request.sweep.as_ref(), limits),
    }
}

/// The experiment without its Monte Carlo part: one run per column.
fn resolve_columns(
    request: &ExperimentRequest,
    max_runs: usize,
) -> Result<Vec<ResolvedRun>, ServiceError> {
    let mut runs = Vec::new();
    for_each_experiment_run(request, max_runs, &mut |run| {
        runs.push(run);
        Ok(())
    })?;
    Ok(runs)
}

/// Expands an experiment into its validated runs, in column order, handing each to `emit` as it
/// is made, so a large batch need not hold every scenario at once.
pub fn for_each_experiment_run(
    request: &ExperimentRequest,
    max_runs: usize,
    emit: &mut dyn FnMut(ResolvedRun) -> Result<(), ServiceError>,
) -> Result<(), ServiceError> {
    if request.runs.is_some() && request.sweep.is_some() {
        return Err(ServiceError::invalid(
            "sweep",
            "give runs or sweep, not both",
        ));
    }
    let suite = request.base.is_none()
        && request.controller.is_none()
        && request.runs.is_none()
        && request.sweep.is_none();
    if suite {
        let Some(preset) = &request.preset else {
            return Err(ServiceError::invalid(
                "preset",
                "give preset (a suite), or base or preset with controller, with runs or sweep",
            ));
        };
        let suite = presets::suite_on(
            preset,
            request.variant.as_deref(),
            request.vehicle.as_deref(),
        )
        .map_err(|e| ServiceError::spec(e, ""))?;
        for (label, scenario) in suite {
            emit(ResolvedRun::new(Some(label), scenario))?;
        }
        return Ok(());
    }
    let base = base_scenario(
        request.base.as_ref(),
        "base",
        request.preset.as_deref(),
        request
            .controller
            .as_deref()
            .or(request.preset.as_ref().map(|_| "pid")),
        request.variant.as_deref(),
        request.vehicle.as_deref(),
    )?;
    if let Some(runs) = &request.runs {
        if runs.is_empty() {
            return Err(ServiceError::invalid("runs", "must hold at least one run"));
        }
        if runs.len() > max_runs {
            return Err(ServiceError::invalid(
                "runs",
                format!("at most {max_runs} runs per experiment"),
            ));
        }
        for (i, run) in runs.iter().enumerate() {
            if let Some(label) = &run.label {
                validate_name(label, &format!("runs[{i}].label"))?;
            }
            let scenario = patched(&base, &run.overrides, &format!("runs[{i}].overrides"))?;
            emit(ResolvedRun::new(run.label.clone(), scenario))?;
        }
        return Ok(());
    }
    if let Some(sweep) = &request.sweep {
        return resolve_sweep(&base, sweep, max_runs, emit);
    }
    let scenario = scenario_from_value(base).map_err(|e| ServiceError::spec(e, "base"))?;
    emit(ResolvedRun::new(None, scenario))
}

fn resolve_sweep(
    base: &Value,
    sweep: &Sweep,
    max_runs: usize,
    emit: &mut dyn FnMut(ResolvedRun) -> Result<(), ServiceError>,
) -> Result<(), ServiceError> {
    if sweep.parameters.is_empty() {
        return Err(ServiceError::invalid(
            "sweep.parameters",
            "must hold at least one parameter",
        ));
    }
    if sweep.parameters.len() > MAX_SWEEP_PARAMETERS {
        return Err(ServiceError::invalid(
            "sweep.parameters",
            format!("at most {MAX_SWEEP_PARAMETERS} parameters"),
        ));
    }
    let mut combinations: Option<usize> = Some(1);
    for (i, parameter) in sweep.parameters.iter().enumerate() {
        let field = format!("sweep.parameters[{i}]");
        if !parameter.path.starts_with('/') {
            return Err(ServiceError::invalid(
                format!("{field}.path"),
                "must be a JSON pointer such as /controller/kp/0",
            ));
        }
        if let Some(first) = sweep.parameters[..i]
            .iter()
            .position(|other| other.path == parameter.path)
        {
            return Err(ServiceError::invalid(
                format!("{field}.path"),
                format!(
                    "repeats sweep.parameters[{first}].path; give each path once, with all its values"
                ),
            ));
        }
        if !base.pointer(&parameter.path).is_some_and(Value::is_number) {
            return Err(ServiceError::invalid(
                format!("{field}.path"),
                "must point to a numeric field of the scenario",
            ));
        }
        if parameter.values.is_empty() {
            return Err(ServiceError::invalid(
                format!("{field}.values"),
                "must hold at least one value",
            ));
        }
        for (j, value) in parameter.values.iter().enumerate() {
            if !value.is_finite() {
                return Err(ServiceError::invalid(
                    format!("{field}.values[{j}]"),
                    "must be a finite number",
                ));
            }
        }
        combinations = combinations.and_then(|n| n.checked_mul(parameter.values.len()));
    }
    let combinations = match combinations {
        Some(n) if n <= max_runs => n,
        _ => {
            return Err(ServiceError::invalid(
                "sweep.parameters",
                format!(
                    "the grid has {} combinations; at most {max_runs} runs per experiment",
                    grid_size(sweep)
                ),
            ));
        }
    };
    for index in 0..combinations {
        let mut value = base.clone();
        let mut label = Vec::new();
        let mut rest = index;
        for parameter in sweep.parameters.iter().rev() {
            let choice = parameter.values[rest % parameter.values.len()];
            rest /= parameter.values.len();
            *value.pointer_mut(&parameter.path).expect("checked above") = serde_json::json!(choice);
            label.push(format!("{}={choice}", parameter.path));
        }
        label.reverse();
        let label = label.join(" ");
        let scenario = scenario_from_value(value).map_err(|e| {
            let e = e.within("scenario");
            ServiceError::invalid(e.field, format!("{} (sweep point {label})", e.rule))
        })?;
        emit(ResolvedRun::new(Some(label), scenario))?;
    }
    Ok(())
}

/// The number of grid points, in words: exact, or "more than 10^k" when it overflows `usize`.
fn grid_size(sweep: &Sweep) -> String {
    let exact = sweep
        .parameters
        .iter()
        .try_fold(1usize, |n, p| n.checked_mul(p.values.len()));
    match exact {
        Some(n) => n.to_string(),
        None => {
            let digits: f64 = sweep
                .parameters
                .iter()
                .map(|p| (p.values.len() as f64).log10())
                .sum();
            format!("about 10^{}", digits.floor())
        }
    }
}

/// Each column's N samples: its scenario with the sample's draws and seed, labelled
/// `<column> #<sample>`. Paths are checked against every column's scenario.
fn resolve_monte_carlo(
    columns: &[ResolvedRun],
    spec: &MonteCarloSpec,
    sweep: Option<&Sweep>,
    limits: ExperimentLimits,
) -> Result<Vec<ResolvedRun>, ServiceError> {
    let total = columns.len().checked_mul(spec.runs);
    if total.is_none_or(|total| total > limits.max_runs) && spec.runs <= limits.max_samples {
        return Err(ServiceError::invalid(
            "monte_carlo.runs",
            format!(
                "{} columns × {} samples is more than {} runs per experiment",
                columns.len(),
                spec.runs,
                limits.max_runs
            ),
        ));
    }
    let mut runs = Vec::with_capacity(columns.len() * spec.runs.min(limits.max_samples));
    for column in columns {
        let base = column.scenario.to_value();
        if spec.vary.is_empty() && base.get("seed").is_none() {
            return Err(ServiceError::invalid(
                "monte_carlo.vary",
                "must draw at least one parameter: this scenario has no seed, so samples without draws would all be the same",
            ));
        }
        let monte_carlo = spec
            .validate(&base, limits.max_samples)
            .map_err(|e| monte_carlo_error(e, columns.len(), &column.label))?;
        if let Some(sweep) = sweep {
            for (k, (path, _)) in monte_carlo.vary.iter().enumerate() {
                if let Some(j) = sweep.parameters.iter().position(|p| &p.path == path) {
                    return Err(ServiceError::invalid(
                        format!("monte_carlo.vary[{k}].path"),
                        format!("is swept by sweep.parameters[{j}]; vary it or sweep it, not both"),
                    ));
                }
            }
        }
        let keep = spec.keep_traces.unwrap_or(DEFAULT_KEEP_TRACES);
        for sample in monte_carlo.samples() {
            let mut value = base.clone();
            sample.apply(&mut value);
            let label = format!("{} {}", column.label, sample.label());
            let scenario = scenario_from_value(value).map_err(|e| {
                let e = e.within("scenario");
                ServiceError::invalid(e.field, format!("{} (Monte Carlo sample {label})", e.rule))
            })?;
            let mut run = ResolvedRun::new(Some(label), scenario);
            if sample.index >= keep {
                run.trace = TraceRetention::None;
            }
            runs.push(run);
        }
    }
    Ok(runs)
}

/// A spec error under `monte_carlo`, saying which column's scenario broke it when there are several.
fn monte_carlo_error(error: rovlab_sim::SpecError, columns: usize, label: &str) -> ServiceError {
    let error = error.within("monte_carlo");
    let rule = if columns > 1 && error.field.ends_with(".path") {
        format!("{} (in the scenario of column {label})", error.rule)
    } else {
        error.rule
    };
    ServiceError::invalid(error.field, rule)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(max_runs: usize) -> ExperimentLimits {
        ExperimentLimits {
            max_runs,
            max_samples: 100,
        }
    }

    fn paper_request(controller: &str) -> RunRequest {
        RunRequest {
            preset: Some("paper".into()),
            controller: Some(controller.into()),
            ..Default::default()
        }
    }

    /// A bare preset is resolved from its scenario as built, and then from the cache; both must
    /// give the run that the JSON round trip (preset → JSON → validated scenario) gives, to the
    /// byte of its canonical JSON, for every preset, controller, variant and vehicle.
    #[test]
    fn preset_runs_are_the_runs_of_their_json_round_trip() {
        let mut resolved = 0;
        for preset in presets::PRESETS {
            for controller in presets::PAPER_CONTROLLERS.into_iter().chain(["open_loop"]) {
                for variant in [None, Some("authors")] {
                    for vehicle in presets::VEHICLES {
                        let Ok(scenario) =
                            presets::preset_on(preset, Some(controller), variant, Some(vehicle))
                        else {
                            continue;
                        };
                        let round_trip = ResolvedRun::new(
                            None,
                            scenario_from_value(scenario.to_value()).unwrap(),
                        );
                        let request = RunRequest {
                            preset: Some(preset.into()),
                            controller: Some(controller.into()),
                            variant: variant.map(Into::into),
                            vehicle: Some(vehicle.into()),
                            ..Default::default()
                        };
                        for _fresh_then_cached in 0..2 {
                            let run = resolve_run(&request).unwrap();
                            let what = format!("{preset} {controller} {variant:?} {vehicle}");
                            assert_eq!(run.scenario_json, round_trip.scenario_json, "{what}");
                            assert_eq!(run.scenario_hash, round_trip.scenario_hash, "{what}");
                            assert_eq!(run.label, round_trip.label, "{what}");
                            assert_eq!(run.scenario.to_value(), round_trip.scenario.to_value());
                        }
                        resolved += 1;
                    }
                }
            }
        }
        assert!(resolved >= 20, "{resolved} presets resolved");
    }

    #[test]
    fn a_cached_preset_keeps_the_retention_of_each_request() {
        let mut request = paper_request("pid");
        request.trace = Some(TraceRetention::None);
        assert_eq!(resolve_run(&request).unwrap().trace, TraceRetention::None);
        request.trace = None;
        assert_eq!(resolve_run(&request).unwrap().trace, TraceRetention::Full);
        request.trace = Some(TraceRetention::Decimate(10));
        assert_eq!(
            resolve_run(&request).unwrap().trace,
            TraceRetention::Decimate(10)
        );
    }

    #[test]
    fn an_unknown_preset_name_is_refused_every_time_not_cached() {
        for _ in 0..2 {
            let error = resolve_run(&paper_request("lqr")).unwrap_err();
            assert_eq!(error.field(), Some("controller"), "{error}");
        }
        assert!(
            PresetKey::of(&paper_request("lqr"))
                .unwrap()
                .resolved()
                .is_none()
        );
    }

    #[test]
    fn the_paper_noise_preset_resolves_by_name() {
        let run = resolve_run(&RunRequest {
            preset: Some("paper-noise".into()),
            controller: Some("mpc".into()),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(run.label, "MPC");
        assert!(!run.scenario.estimator.is_none());
        assert_eq!(run.scenario.sensors.len(), 5);
        let plain = resolve_run(&paper_request("mpc")).unwrap();
        assert_ne!(run.scenario_hash, plain.scenario_hash);
    }

    #[test]
    fn a_preset_resolves_to_its_scenario_and_a_stable_hash() {
        let a = resolve_run(&paper_request("pid")).unwrap();
        let b = resolve_run(&RunRequest {
            scenario: Some(a.scenario.to_value()),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(a.label, "PID");
        assert_eq!(
            a.scenario_hash, b.scenario_hash,
            "resubmitting the resolved scenario reruns the same run"
        );
        assert_eq!(a.scenario_hash.len(), 64);
    }

    #[test]
    fn an_override_that_breaks_a_rule_names_the_scenario_field() {
        let mut request = paper_request("pid");
        request.overrides = Some(serde_json::json!({"simulation": {"step_s": 0.0}}));
        let error = resolve_run(&request).unwrap_err();
        assert_eq!(error.field(), Some("scenario.simulation.step_s"), "{error}");
    }

    #[test]
    fn a_preset_on_the_bluerov2_heavy_resolves_and_an_unknown_vehicle_is_named() {
        let request: RunRequest = serde_json::from_value(serde_json::json!({
            "preset": "paper", "controller": "mpc", "vehicle": "bluerov2_heavy"
        }))
        .unwrap();
        let run = resolve_run(&request).unwrap();
        assert_eq!(run.scenario.vehicle.thrusters.count(), 8);
        assert_eq!(run.scenario.vehicle.mass_kg, 13.5);
        let kaxan = resolve_run(&paper_request("mpc")).unwrap();
        assert_ne!(run.scenario_hash, kaxan.scenario_hash);
        let mut wrong = paper_request("pid");
        wrong.vehicle = Some("nautilus".into());
        assert_eq!(resolve_run(&wrong).unwrap_err().field(), Some("vehicle"));
        let mut without_preset = RunRequest {
            scenario: Some(kaxan.scenario.to_value()),
            ..Default::default()
        };
        without_preset.vehicle = Some("bluerov2_heavy".into());
        assert_eq!(
            resolve_run(&without_preset).unwrap_err().field(),
            Some("vehicle")
        );
    }

    #[test]
    fn an_unknown_controller_is_named() {
        let error = resolve_run(&paper_request("lqr")).unwrap_err();
        assert_eq!(error.field(), Some("controller"), "{error}");
    }

    #[test]
    fn the_paper_suite_has_table_1s_five_columns() {
        let runs = resolve_experiment(
            &ExperimentRequest {
                preset: Some("paper".into()),
                ..Default::default()
            },
            limits(100),
        )
        .unwrap();
        let labels: Vec<_> = runs.iter().map(|r| r.label.as_str()).collect();
        assert_eq!(labels, ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]);
    }

    #[test]
    fn a_sweep_makes_one_run_per_grid_point_with_the_values_in_place() {
        let request = ExperimentRequest {
            preset: Some("paper".into()),
            controller: Some("pid".into()),
            sweep: Some(Sweep {
                parameters: vec![
                    SweepParameter {
                        path: "/stability/max_position_error_m".into(),
                        values: vec![1.0, 2.0],
                    },
                    SweepParameter {
                        path: "/stability/max_tilt_rad".into(),
                        values: vec![0.5, 0.6, 0.7],
                    },
                ],
            }),
            ..Default::default()
        };
        let runs = resolve_experiment(&request, limits(100)).unwrap();
        assert_eq!(runs.len(), 6);
        assert_eq!(runs[5].scenario.stability.max_position_error_m, 2.0);
        assert_eq!(runs[5].scenario.stability.max_tilt_rad, 0.7);
        assert_eq!(
            runs[1].label,
            "/stability/max_position_error_m=1 /stability/max_tilt_rad=0.6"
        );
        let too_many = resolve_experiment(&request, limits(5)).unwrap_err();
        assert_eq!(too_many.field(), Some("sweep.parameters"));
    }

    fn paper_sweep(parameters: Vec<SweepParameter>) -> ExperimentRequest {
        ExperimentRequest {
            preset: Some("paper".into()),
            controller: Some("pid".into()),
            sweep: Some(Sweep { parameters }),
            ..Default::default()
        }
    }

    #[test]
    fn a_sweep_that_repeats_a_path_is_refused_naming_the_repeat() {
        let kp = |values: Vec<f64>| SweepParameter {
            path: "/controller/kp/0".into(),
            values,
        };
        let error = resolve_experiment(
            &paper_sweep(vec![kp(vec![1.0]), kp(vec![3.0])]),
            limits(100),
        )
        .unwrap_err();
        assert_eq!(error.field(), Some("sweep.parameters[1].path"), "{error}");
        assert!(error.to_string().contains("sweep.parameters[0]"), "{error}");
    }

    #[test]
    fn an_overflowing_grid_is_reported_without_saturating() {
        let parameters = ["kp", "ki"]
            .iter()
            .flat_map(|gain| (0..4).map(move |i| format!("/controller/{gain}/{i}")))
            .map(|path| SweepParameter {
                path,
                values: vec![1.0; 400],
            })
            .collect();
        let mut request = paper_sweep(parameters);
        let error = resolve_experiment(&request, limits(1000)).unwrap_err();
        let message = error.to_string();
        assert_eq!(error.field(), Some("sweep.parameters"), "{message}");
        assert!(!message.contains(&usize::MAX.to_string()), "{message}");
        // 400^8 = 6.5536e20 combinations.
        assert!(message.contains("about 10^20 combinations"), "{message}");
        request.sweep.as_mut().unwrap().parameters.truncate(2);
        let message = resolve_experiment(&request, limits(1000))
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("the grid has 160000 combinations"),
            "{message}"
        );
    }

    fn monte_carlo(runs: usize, vary: serde_json::Value) -> MonteCarloSpec {
        serde_json::from_value(serde_json::json!({"runs": runs, "seed": 11, "vary": vary})).unwrap()
    }

    fn density(std: f64) -> serde_json::Value {
        serde_json::json!([{"path": "/payloads/0/shape/density_kg_m3", "distribution": "normal",
                            "mean": 1200.0, "std": std}])
    }

    #[test]
    fn a_monte_carlo_suite_gives_every_controller_the_same_samples() {
        let request = ExperimentRequest {
            preset: Some("paper".into()),
            monte_carlo: Some(monte_carlo(4, density(50.0))),
            ..Default::default()
        };
        let runs = resolve_experiment(&request, limits(100)).unwrap();
        assert_eq!(runs.len(), 5 * 4);
        assert_eq!(runs[0].label, "PID #0");
        assert_eq!(runs[7].label, "MF-HOSMC #3");
        let density_of = |run: &ResolvedRun| {
            run.scenario.to_value()["payloads"][0]["shape"]["density_kg_m3"]
                .as_f64()
                .unwrap()
        };
        for sample in 0..4 {
            let first = density_of(&runs[sample]);
            for column in 1..5 {
                assert_eq!(density_of(&runs[column * 4 + sample]), first, "CRN");
            }
        }
        assert_ne!(density_of(&runs[0]), density_of(&runs[1]));
        let kept: Vec<bool> = runs
            .iter()
            .map(|r| r.trace == TraceRetention::Full)
            .collect();
        assert!(
            kept.iter().all(|kept| *kept),
            "4 samples, under the default of 5 kept"
        );
    }

    #[test]
    fn monte_carlo_over_a_sweep_labels_grid_point_and_sample_and_keeps_few_traces() {
        let mut request = paper_sweep(vec![SweepParameter {
            path: "/controller/kp/2".into(),
            values: vec![100.0, 200.0],
        }]);
        let mut spec = monte_carlo(3, density(10.0));
        spec.keep_traces = Some(1);
        request.monte_carlo = Some(spec);
        let runs = resolve_experiment(&request, limits(100)).unwrap();
        let labels: Vec<_> = runs.iter().map(|r| r.label.as_str()).collect();
        assert_eq!(labels[0], "/controller/kp/2=100 #0");
        assert_eq!(labels[5], "/controller/kp/2=200 #2");
        let kept: Vec<bool> = runs
            .iter()
            .map(|r| r.trace == TraceRetention::Full)
            .collect();
        assert_eq!(kept, [true, false, false, true, false, false]);
    }

    #[test]
    fn monte_carlo_limits_and_fields_are_named() {
        let field = |request: &ExperimentRequest, max_runs: usize| {
            resolve_experiment(request, limits(max_runs))
                .unwrap_err()
                .field()
                .map(str::to_string)
        };
        let mut request = ExperimentRequest {
            preset: Some("paper".into()),
            monte_carlo: Some(monte_carlo(101, density(1.0))),
            ..Default::default()
        };
        assert_eq!(
            field(&request, 1000).as_deref(),
            Some("monte_carlo.runs"),
            "N cap"
        );
        request.monte_carlo = Some(monte_carlo(30, density(1.0)));
        assert_eq!(
            field(&request, 100).as_deref(),
            Some("monte_carlo.runs"),
            "G×N cap"
        );
        // Without draws, samples differ only in their seed: refused where a scenario has none.
        request.monte_carlo = Some(monte_carlo(3, serde_json::json!([])));
        let seeded = resolve_run(&paper_request("pid"))
            .unwrap()
            .scenario
            .to_value()
            .get("seed")
            .is_some();
        let result = resolve_experiment(&request, limits(100));
        if seeded {
            assert!(result.is_ok());
        } else {
            assert_eq!(result.unwrap_err().field(), Some("monte_carlo.vary"));
        }
        request.monte_carlo = Some(monte_carlo(3, density(-1.0)));
        assert_eq!(
            field(&request, 100).as_deref(),
            Some("monte_carlo.vary[0].std")
        );
        // A path into PID's gains does not exist in the other controllers' scenarios.
        request.monte_carlo = Some(monte_carlo(
            3,
            serde_json::json!([{"path": "/controller/kp/0", "distribution": "uniform",
                                "low": 1.0, "high": 2.0}]),
        ));
        let error = resolve_experiment(&request, limits(100)).unwrap_err();
        assert_eq!(error.field(), Some("monte_carlo.vary[0].path"));
        assert!(
            error.to_string().contains("in the scenario of column MPC"),
            "{error}"
        );
        let mut swept = paper_sweep(vec![SweepParameter {
            path: "/payloads/0/shape/density_kg_m3".into(),
            values: vec![1000.0],
        }]);
        swept.monte_carlo = Some(monte_carlo(2, density(1.0)));
        assert_eq!(
            field(&swept, 100).as_deref(),
            Some("monte_carlo.vary[0].path")
        );
    }
}
