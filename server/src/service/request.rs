//! The requests the service accepts, and their one conversion into validated core scenarios.
//!
//! REST deserialises these from JSON bodies; gRPC builds them from proto messages. Nothing past this
//! module sees unvalidated input: a [`ResolvedRun`] holds a `rovlab_sim::Scenario` that passed
//! `validate()`, its canonical JSON and its hash.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use rovlab_sim::experiment::scenario::{merge_patch, scenario_from_value};
use rovlab_sim::{Scenario, experiment::presets};

use super::ServiceError;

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
    /// A JSON merge patch (RFC 7396) applied to the scenario.
    #[schema(value_type = Option<Object>)]
    pub overrides: Option<Value>,
    pub name: Option<String>,
    #[serde(default)]
    pub tags: Vec<String>,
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
    /// A base scenario (JSON), instead of a preset.
    #[schema(value_type = Option<Object>)]
    pub base: Option<Value>,
    /// One run per entry: the base with this merge patch.
    pub runs: Option<Vec<RunOverride>>,
    /// A grid over numeric fields of the base: one run per combination.
    pub sweep: Option<Sweep>,
    pub name: Option<String>,
    #[serde(default)]
    pub tags: Vec<String>,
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
    pub scenario: Scenario,
    /// Canonical JSON (keys sorted): what is stored and rerun.
    pub scenario_json: String,
    /// SHA-256 of `scenario_json`, hex.
    pub scenario_hash: String,
}

impl ResolvedRun {
    fn new(label: Option<String>, scenario: Scenario) -> Self {
        let scenario_json =
            serde_json::to_string(&scenario.to_value()).expect("a scenario serialises");
        let scenario_hash = sha256_hex(scenario_json.as_bytes());
        let label = label.unwrap_or_else(|| scenario.controller_label());
        ResolvedRun {
            label,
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
    let scenario = base_scenario(
        request.scenario.as_ref(),
        "scenario",
        request.preset.as_deref(),
        request.controller.as_deref(),
        request.variant.as_deref(),
    )?;
    let scenario = match &request.overrides {
        Some(patch) => patched(&scenario, patch, "overrides")?,
        None => scenario_from_value(scenario).map_err(|e| ServiceError::spec(e, "scenario"))?,
    };
    Ok(ResolvedRun::new(None, scenario))
}

/// The base scenario as JSON (not yet validated: overrides may still fix it).
fn base_scenario(
    scenario: Option<&Value>,
    scenario_field: &str,
    preset: Option<&str>,
    controller: Option<&str>,
    variant: Option<&str>,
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
            if !value.is_object() {
                return Err(ServiceError::invalid(
                    scenario_field,
                    "must be a JSON object",
                ));
            }
            Ok(value.clone())
        }
        (None, Some(name)) => {
            let scenario = presets::preset(name, controller, variant)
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

/// Expands an experiment into its validated runs, in column order.
pub fn resolve_experiment(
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
        let suite = presets::suite(preset, request.variant.as_deref())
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
    let mut combinations: usize = 1;
    for (i, parameter) in sweep.parameters.iter().enumerate() {
        let field = format!("sweep.parameters[{i}]");
        if !parameter.path.starts_with('/') {
            return Err(ServiceError::invalid(
                format!("{field}.path"),
                "must be a JSON pointer such as /controller/kp/0",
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
        combinations = combinations.saturating_mul(parameter.values.len());
    }
    if combinations > max_runs {
        return Err(ServiceError::invalid(
            "sweep.parameters",
            format!(
                "the grid has {combinations} combinations; at most {max_runs} runs per experiment"
            ),
        ));
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_request(controller: &str) -> RunRequest {
        RunRequest {
            preset: Some("paper".into()),
            controller: Some(controller.into()),
            ..Default::default()
        }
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
            100,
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
        let runs = resolve_experiment(&request, 100).unwrap();
        assert_eq!(runs.len(), 6);
        assert_eq!(runs[5].scenario.stability.max_position_error_m, 2.0);
        assert_eq!(runs[5].scenario.stability.max_tilt_rad, 0.7);
        assert_eq!(
            runs[1].label,
            "/stability/max_position_error_m=1 /stability/max_tilt_rad=0.6"
        );
        let too_many = resolve_experiment(&request, 5).unwrap_err();
        assert_eq!(too_many.field(), Some("sweep.parameters"));
    }
}
