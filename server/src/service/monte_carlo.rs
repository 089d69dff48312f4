//! Monte Carlo experiments read back: their runs as columns of N samples, the table of statistics
//! and the paired comparison of two columns.
//!
//! A Monte Carlo experiment stores column c's sample i at position c·N + i (see
//! [`super::request::resolve_experiment`]), labelled `<column> #<i>`; N is read from the stored
//! request, so no run needs more than its label and position.

use std::collections::HashMap;

use rovlab_sim::experiment::metrics::Metrics;
use rovlab_sim::experiment::monte_carlo::MonteCarloSpec;
use rovlab_sim::experiment::sample_table::{
    SampleColumn, monte_carlo_table, paired_table, sampled_metrics,
};
use rovlab_sim::experiment::table::Units;

use super::views::Comparison;
use super::{ExperimentRequest, Service, ServiceError};

/// An experiment's runs as Monte Carlo columns.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleColumns {
    /// Samples per column (N).
    pub samples: usize,
    /// Column labels (the controller, run or grid point), in order.
    pub labels: Vec<String>,
    /// Run ids, column by column: column c's sample i is `run_ids[c·N + i]`.
    pub run_ids: Vec<String>,
}

impl SampleColumns {
    /// Run ids of column `c`, by sample index.
    pub fn column(&self, c: usize) -> &[String] {
        &self.run_ids[c * self.samples..((c + 1) * self.samples).min(self.run_ids.len())]
    }

    fn index_of(&self, label: &str, field: &str) -> Result<usize, ServiceError> {
        self.labels.iter().position(|l| l == label).ok_or_else(|| {
            ServiceError::invalid(
                field,
                format!(
                    "no column is labelled {label:?} (columns: {})",
                    self.labels.join(", ")
                ),
            )
        })
    }
}

/// `PID #3` → `PID`: the column label of a sample's run.
fn column_label(run_label: &str) -> &str {
    run_label
        .rsplit_once(" #")
        .map_or(run_label, |(column, _)| column)
}

impl Service {
    /// The Monte Carlo spec an experiment was submitted with, if any.
    pub async fn monte_carlo_spec(
        &self,
        experiment_id: &str,
    ) -> Result<Option<MonteCarloSpec>, ServiceError> {
        let Some(json) = self
            .inner
            .store
            .experiment_request_json(experiment_id)
            .await?
        else {
            return Err(ServiceError::NotFound {
                what: "experiment",
                id: experiment_id.to_string(),
            });
        };
        let request: ExperimentRequest = serde_json::from_str(&json).map_err(|error| {
            ServiceError::Internal(format!(
                "the stored request of {experiment_id} does not parse: {error}"
            ))
        })?;
        Ok(request.monte_carlo)
    }

    /// The runs of a Monte Carlo experiment as columns of `samples` runs.
    pub async fn sample_columns(
        &self,
        experiment_id: &str,
        samples: usize,
    ) -> Result<SampleColumns, ServiceError> {
        let runs = self
            .inner
            .store
            .experiment_run_labels(experiment_id)
            .await?;
        let labels = runs
            .chunks(samples.max(1))
            .map(|column| column_label(&column[0].1).to_string())
            .collect();
        Ok(SampleColumns {
            samples,
            labels,
            run_ids: runs.into_iter().map(|(id, _)| id).collect(),
        })
    }

    /// A Monte Carlo experiment's columns and the Table-1 metrics of its runs (by run id);
    /// `None` for an experiment without `monte_carlo`.
    pub async fn samples(
        &self,
        experiment_id: &str,
    ) -> Result<Option<(SampleColumns, HashMap<String, Metrics>)>, ServiceError> {
        let Some(spec) = self.monte_carlo_spec(experiment_id).await? else {
            return Ok(None);
        };
        let columns = self.sample_columns(experiment_id, spec.runs).await?;
        let metrics = self.sampled_metrics(experiment_id).await?;
        Ok(Some((columns, metrics)))
    }

    /// Table-1 metrics of every run of an experiment, by run id (one query).
    async fn sampled_metrics(
        &self,
        experiment_id: &str,
    ) -> Result<HashMap<String, Metrics>, ServiceError> {
        let names = sampled_metrics();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let mut metrics: HashMap<String, Metrics> = HashMap::new();
        for (run_id, row) in self
            .inner
            .store
            .experiment_metrics(experiment_id, &names)
            .await?
        {
            let m = metrics.entry(run_id).or_default();
            if row.paper {
                &mut m.paper_units
            } else {
                &mut m.values
            }
            .insert(row.name, row.value.unwrap_or(f64::NAN));
        }
        Ok(metrics)
    }

    /// The statistics table of a Monte Carlo experiment, or with `paired` the paired comparison
    /// of two of its columns (by label).
    pub(super) async fn monte_carlo_comparison(
        &self,
        experiment_id: &str,
        spec: &MonteCarloSpec,
        units: Units,
        paired: Option<&[String]>,
    ) -> Result<Comparison, ServiceError> {
        let columns = self.sample_columns(experiment_id, spec.runs).await?;
        let metrics = self.sampled_metrics(experiment_id).await?;
        let sample_column = |c: usize| -> SampleColumn<'_> {
            (
                columns.labels[c].clone(),
                columns.column(c).iter().map(|id| metrics.get(id)).collect(),
            )
        };
        let table = match paired {
            None => {
                let all: Vec<SampleColumn<'_>> =
                    (0..columns.labels.len()).map(sample_column).collect();
                monte_carlo_table(&all, units)
            }
            Some(pair) => {
                let [a, b] = pair else {
                    return Err(ServiceError::invalid(
                        "columns",
                        "paired=true compares exactly two columns, e.g. columns=PID,MPC",
                    ));
                };
                let a = columns.index_of(a, "columns[0]")?;
                let b = columns.index_of(b, "columns[1]")?;
                paired_table(&sample_column(a), &sample_column(b), units)
            }
        };
        let unfinished_run_ids = self
            .inner
            .store
            .runs_of_experiment(experiment_id)
            .await?
            .into_iter()
            .filter(|run| !run.status.is_terminal())
            .map(|run| run.id)
            .collect();
        Ok(Comparison {
            run_ids: columns.run_ids.clone(),
            units,
            table,
            unfinished_run_ids,
            samples_per_column: Some(spec.runs),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_label_names_its_column() {
        assert_eq!(column_label("PID #12"), "PID");
        assert_eq!(column_label("/controller/kp/0=1 #0"), "/controller/kp/0=1");
        assert_eq!(column_label("PID"), "PID");
    }
}
