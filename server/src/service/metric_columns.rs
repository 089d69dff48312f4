//! Metric columns of an experiment: one row per run (id, label, controller, status, tags, the
//! scenario's seed and the parameters its label names) with the named metrics, read in one query
//! so that a plot over 10 000 runs does not cost 10 000 round trips.

use std::collections::BTreeSet;

use sqlx::Row;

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
    pub seed: Option<i64>,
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
    label
        .split_whitespace()
        .filter_map(|word| {
            let (name, value) = word.split_once('=')?;
            let value: f64 = value.parse().ok()?;
            (!name.is_empty()).then(|| (name.to_string(), value))
        })
        .collect()
}

impl MetricColumns {
    /// The parameter columns the runs' labels name, in first-seen order; a run whose label does
    /// not name one has `None` there.
    pub fn parameter_columns(&self) -> Vec<(String, Vec<Option<f64>>)> {
        let parsed: Vec<Vec<(String, f64)>> = self
            .rows
            .iter()
            .map(|row| label_parameters(&row.label))
            .collect();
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
        // A run of a batch is stored as replacements of the batch's base scenario: its seed is
        // its own replacement of `/seed`, or the base's seed (read once, not once per run).
        let base_seed: Option<i64> = sqlx::query_scalar(
            "SELECT json_extract(base_scenario_json, '$.seed') FROM experiments WHERE id = ?",
        )
        .bind(&request.experiment_id)
        .fetch_optional(self.inner.store.reader())
        .await?
        .flatten();
        let runs = sqlx::query(
            "SELECT id, label, controller, status, tags_json, COALESCE(\
               (SELECT json_extract(p.value, '$[1]') FROM json_each(scenario_patch_json) p \
                WHERE json_extract(p.value, '$[0]') = '/seed'), \
               CASE WHEN scenario_json <> '' THEN json_extract(scenario_json, '$.seed') END) AS seed \
             FROM runs WHERE experiment_id = ? ORDER BY position, seq",
        )
        .bind(&request.experiment_id)
        .fetch_all(self.inner.store.reader())
        .await?;
        let mut rows = Vec::with_capacity(runs.len());
        for run in &runs {
            let status: String = run.try_get("status")?;
            let tags: String = run.try_get("tags_json")?;
            rows.push(MetricRunRow {
                id: run.try_get("id")?,
                label: run.try_get("label")?,
                controller: run.try_get("controller")?,
                status: status.parse().map_err(|_| {
                    ServiceError::Internal(format!("a run has the status {status:?}"))
                })?,
                tags: serde_json::from_str(&tags).unwrap_or_default(),
                seed: run
                    .try_get::<Option<i64>, _>("seed")
                    .unwrap_or(None)
                    .or(base_seed),
                values: vec![None; names.len()],
            });
        }
        self.fill_metric_values(&request.experiment_id, units, &names, &mut rows)
            .await?;
        Ok(MetricColumns {
            experiment_id: request.experiment_id,
            units,
            names,
            rows,
        })
    }

    /// Reads the metric values of the experiment's runs into `rows` (in the same order as the run
    /// query). Paper units fall back to SI for metrics without a paper figure, as Table 1 does.
    async fn fill_metric_values(
        &self,
        experiment_id: &str,
        units: Units,
        names: &[String],
        rows: &mut [MetricRunRow],
    ) -> Result<(), ServiceError> {
        let index: std::collections::HashMap<String, usize> = rows
            .iter()
            .enumerate()
            .map(|(i, row)| (row.id.clone(), i))
            .collect();
        let names_json = serde_json::to_string(names).unwrap_or_else(|_| "[]".into());
        let values = sqlx::query(
            "SELECT m.run_id, m.name, m.units, m.value FROM runs r \
             JOIN metrics m ON m.run_id = r.id \
             WHERE r.experiment_id = ? AND m.name IN (SELECT value FROM json_each(?))",
        )
        .bind(experiment_id)
        .bind(names_json)
        .fetch_all(self.inner.store.reader())
        .await?;
        let column: std::collections::HashMap<&str, usize> = names
            .iter()
            .enumerate()
            .map(|(i, name)| (name.as_str(), i))
            .collect();
        // SI values first; in paper units the paper values then override them (SI stays the
        // fallback for metrics without a paper figure).
        let passes: &[&str] = if units == Units::Paper {
            &["si", "paper"]
        } else {
            &["si"]
        };
        for &pass in passes {
            for value in &values {
                let unit: String = value.try_get("units")?;
                if unit != pass {
                    continue;
                }
                let run_id: String = value.try_get("run_id")?;
                let name: String = value.try_get("name")?;
                if let (Some(&row), Some(&col)) = (index.get(&run_id), column.get(name.as_str())) {
                    let v: Option<f64> = value.try_get("value")?;
                    rows[row].values[col] = v.filter(|v| v.is_finite());
                }
            }
        }
        Ok(())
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
