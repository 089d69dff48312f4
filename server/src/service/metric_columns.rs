//! Metric columns of an experiment: one row per run (id, label, controller, status, tags, the
//! scenario's seed and the parameters its label names) with the named metrics, read in one query
//! so that a plot over 10 000 runs does not cost 10 000 round trips.

use std::collections::BTreeSet;

use rovlab_sim::experiment::metrics::MetricsAccumulator;
use rovlab_sim::experiment::table::Units;

use super::{Service, ServiceError};
use crate::domain::RunStatus;

/// Most metrics one request may name (every known metric fits).
const MAX_NAMES: usize = 64;

#[derive(Debug, Clone, Default)]
pub struct MetricColumnsRequest {
    pub experiment_id: String,
    /// Metric names; empty means every known metric.
    pub names: Vec<String>,
    pub units: Option<String>,
}

/// One run's row.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricRunRow {
    pub id: String,
    pub label: String,
    pub controller: String,
    pub status: RunStatus,
    pub tags: Vec<String>,
    /// The scenario's `seed`, when it has one (Monte Carlo samples).
    pub seed: Option<u64>,
    /// A Monte Carlo sample's drawn parameters: `(JSON pointer, value)` per `vary` path.
    pub drawn: Vec<(String, f64)>,
    /// One per requested name; `None` where the run has no such metric or it is not finite.
    pub values: Vec<Option<f64>>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MetricColumns {
    pub experiment_id: String,
    pub units: Units,
    pub names: Vec<String>,
    pub rows: Vec<MetricRunRow>,
}

/// Every metric name a run can have: the keys a finished accumulator reports (with an unstable
/// onset, so `unstable_onset` is among them).
pub fn known_metric_names() -> BTreeSet<String> {
    MetricsAccumulator::new(0.01)
        .finish(Some(1.0), 0.0)
        .values
        .into_keys()
        .collect()
}

/// The numeric `name=value` words of a run label (a sweep point "a.b=1 c=2", a Monte Carlo draw).
pub fn label_parameters(label: &str) -> Vec<(String, f64)> {
    label_parameter_words(label)
        .map(|(name, value)| (name.to_string(), value))
        .collect()
}

/// [`label_parameters`] borrowed from the label.
pub fn label_parameter_words(label: &str) -> impl Iterator<Item = (&str, f64)> {
    label.split_whitespace().filter_map(|word| {
        let (name, value) = word.split_once('=')?;
        let value: f64 = value.parse().ok()?;
        (!name.is_empty()).then_some((name, value))
    })
}

impl MetricRunRow {
    /// The run's parameters: those its label names (a sweep point), then its drawn ones.
    pub fn parameters(&self) -> Vec<(String, f64)> {
        let mut parameters = label_parameters(&self.label);
        parameters.extend(self.drawn.iter().cloned());
        parameters
    }
}

/// Where a run's scenario values are: its replacements of the batch's base, or the whole JSON.
struct RunScenario<'a> {
    patch: Option<String>,
    whole: Option<String>,
    base: Option<&'a serde_json::Value>,
}

impl RunScenario<'_> {
    fn replacements(&self) -> Option<Vec<crate::scenario_patch::Replacement>> {
        serde_json::from_str(self.patch.as_deref()?).ok()
    }

    /// The number at each pointer (skipped where there is none).
    fn numbers_at(&self, pointers: &[String]) -> Vec<(String, f64)> {
        if pointers.is_empty() {
            return Vec::new();
        }
        let patch = self.replacements();
        let whole: Option<serde_json::Value> = match &patch {
            Some(_) => None,
            None => self
                .whole
                .as_deref()
                .and_then(|w| serde_json::from_str(w).ok()),
        };
        pointers
            .iter()
            .filter_map(|pointer| {
                let value = match &patch {
                    Some(patch) => value_at(patch, self.base, pointer)?,
                    None => whole.as_ref()?.pointer(pointer)?,
                };
                Some((pointer.clone(), value.as_f64()?))
            })
            .collect()
    }
}

/// The value at `pointer` of the base with `patch` applied, without applying it: the
/// replacement at the pointer or at a parent of it, else the base's value.
fn value_at<'a>(
    patch: &'a [crate::scenario_patch::Replacement],
    base: Option<&'a serde_json::Value>,
    pointer: &str,
) -> Option<&'a serde_json::Value> {
    for (at, value) in patch.iter().rev() {
        if at == pointer {
            return Some(value);
        }
        if let Some(rest) = pointer.strip_prefix(at.as_str())
            && rest.starts_with('/')
        {
            return value.pointer(rest);
        }
    }
    base?.pointer(pointer)
}

impl MetricColumns {
    /// The parameter columns of the runs (label parameters, then drawn ones), in first-seen
    /// order; a run without one has `None` there.
    pub fn parameter_columns(&self) -> Vec<(String, Vec<Option<f64>>)> {
        let parsed: Vec<Vec<(String, f64)>> =
            self.rows.iter().map(MetricRunRow::parameters).collect();
        let mut names: Vec<String> = Vec::new();
        for (name, _) in parsed.iter().flatten() {
            if !names.contains(name) {
                names.push(name.clone());
            }
        }
        names
            .into_iter()
            .map(|name| {
                let values = parsed
                    .iter()
                    .map(|params| params.iter().find(|(n, _)| *n == name).map(|(_, v)| *v))
                    .collect();
                (name, values)
            })
            .collect()
    }

    /// True when some run's scenario has a seed (so the seed gets a column).
    pub fn has_seed(&self) -> bool {
        self.rows.iter().any(|row| row.seed.is_some())
    }
}

/// Checks the requested names against the known ones; an unknown name is an error naming it.
fn validate_names(names: &[String]) -> Result<Vec<String>, ServiceError> {
    let known = known_metric_names();
    if names.is_empty() {
        return Ok(known.into_iter().collect());
    }
    if names.len() > MAX_NAMES {
        return Err(ServiceError::invalid(
            "names",
            format!("at most {MAX_NAMES} names"),
        ));
    }
    for (i, name) in names.iter().enumerate() {
        if !known.contains(name) {
            let field = if names.len() == 1 {
                "names".to_string()
            } else {
                format!("names[{i}]")
            };
            return Err(ServiceError::invalid(
                field,
                format!(
                    "unknown metric {name:?}; known: {}",
                    known.into_iter().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    let mut unique = Vec::with_capacity(names.len());
    for name in names {
        if !unique.contains(name) {
            unique.push(name.clone());
        }
    }
    Ok(unique)
}

impl Service {
    /// The named metrics of every run of an experiment, in the experiment's order.
    pub async fn metric_columns(
        &self,
        request: MetricColumnsRequest,
    ) -> Result<MetricColumns, ServiceError> {
        let units = match request.units.as_deref() {
            None | Some("") => Units::Si,
            Some(name) => Units::parse(name)
                .ok_or_else(|| ServiceError::invalid("units", "must be si or paper"))?,
        };
        let names = validate_names(&request.names)?;
        self.experiment_record(&request.experiment_id).await?;
        // A Monte Carlo experiment's drawn parameters are the values at its `vary` paths.
        let drawn_paths: Vec<String> = self
            .monte_carlo_spec(&request.experiment_id)
            .await?
            .map(|spec| spec.vary.into_iter().map(|v| v.path).collect())
            .unwrap_or_default();
        let base = self
            .inner
            .store
            .experiment_base_scenario(&request.experiment_id)
            .await?;
        let base: Option<serde_json::Value> = base.and_then(|b| serde_json::from_str(&b).ok());
        // The seed is a column of its own; the scenarios (a batch run's replacements of the base,
        // or a run stored whole) are read only when drawn parameters are asked of them.
        let runs = self
            .inner
            .store
            .metric_column_runs(
                &request.experiment_id,
                !drawn_paths.is_empty(),
                &names,
                units == Units::Paper,
            )
            .await?;
        let mut rows = Vec::with_capacity(runs.len());
        for run in runs {
            let status = run.status;
            let tags = run.tags_json;
            let scenario = RunScenario {
                patch: run.scenario_patch_json,
                whole: run.whole_scenario,
                base: base.as_ref(),
            };
            rows.push(MetricRunRow {
                id: run.id,
                label: run.label,
                controller: run.controller,
                status: status.parse().map_err(|_| {
                    ServiceError::Internal(format!("a run has the status {status:?}"))
                })?,
                tags: serde_json::from_str(&tags).unwrap_or_default(),
                seed: run.seed.as_deref().and_then(|seed| seed.parse().ok()),
                drawn: scenario.numbers_at(&drawn_paths),
                values: run
                    .values
                    .into_iter()
                    .map(|value| value.filter(|v| v.is_finite()))
                    .collect(),
            });
        }
        Ok(MetricColumns {
            experiment_id: request.experiment_id,
            units,
            names,
            rows,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_known_names_are_the_metrics_a_run_reports() {
        let known = known_metric_names();
        for name in ["rmse_z", "rms_thrust_rate_4", "unstable", "unstable_onset"] {
            assert!(known.contains(name), "{name}");
        }
        assert!(!known.contains("rmse_w"));
    }

    #[test]
    fn an_unknown_name_is_named_with_its_index() {
        let error = validate_names(&["rmse_z".into(), "rmse_w".into()]).unwrap_err();
        match error {
            ServiceError::Invalid { field, rule } => {
                assert_eq!(field, "names[1]");
                assert!(rule.contains("\"rmse_w\""), "{rule}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            validate_names(&["rmse_z".into(), "rmse_z".into()]).unwrap(),
            ["rmse_z"]
        );
    }

    #[test]
    fn label_parameters_are_the_numeric_assignments() {
        assert_eq!(
            label_parameters("controller.pid.kp=2.5 payload.mass_kg=10 PID"),
            [
                ("controller.pid.kp".to_string(), 2.5),
                ("payload.mass_kg".to_string(), 10.0)
            ]
        );
        assert!(label_parameters("MF-HOSMC-AW").is_empty());
        assert!(label_parameters("mode=fast").is_empty());
    }
}
