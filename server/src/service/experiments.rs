//! Experiments (batches of runs submitted together) and comparison tables over runs.

use rovlab_sim::experiment::metrics::Metrics;
use rovlab_sim::experiment::table::{Units, column_heading, comparison_table};

use super::batch::{self, BatchLimits, BatchRun};
use super::views::{Comparison, ExperimentRunView, ExperimentView, Page, SubmittedExperiment};
use super::{
    ExperimentRequest, MAX_COMPARED_RUNS, Service, ServiceError, limits, not_empty, page_size,
    page_token, parse_page_token, request,
};
use crate::clock::{new_id, rfc3339};
use crate::domain::RunStatus;
use crate::store::{
    BatchOptions, ExperimentRecord, InsertOutcome, NewExperiment, NewRun, RunRecord,
};

#[derive(Debug, Clone, Default)]
pub struct ComparisonRequest {
    pub experiment_id: Option<String>,
    pub run_ids: Vec<String>,
    pub units: Option<String>,
    /// The paired comparison of two columns of a Monte Carlo experiment (named in `columns`).
    pub paired: bool,
    /// Column labels, for `paired`.
    pub columns: Vec<String>,
}

impl Service {
    /// Queues a batch of runs in one transaction: the base scenario stored once, each run as its
    /// changes to it. The request is expanded and checked on a blocking thread.
    pub async fn submit_experiment(
        &self,
        request: ExperimentRequest,
    ) -> Result<SubmittedExperiment, ServiceError> {
        self.check_writable()?;
        let config = &self.inner.config;
        let name = request.name.clone().unwrap_or_default();
        request::validate_name(&name, "name")?;
        request::validate_tags(&request.tags, "tags")?;
        let key = not_empty(request.idempotency_key.clone());
        if let Some(key) = &key {
            request::validate_idempotency_key(key)?;
        }
        let request_json = serde_json::to_string(&request).unwrap_or_default();
        let batch_limits = BatchLimits {
            max_runs: config.max_experiment_runs,
            max_trace_points: config.max_trace_points,
            max_stored_bytes: config.max_request_stored_bytes,
            max_samples: config.max_monte_carlo_runs,
        };
        let request_bytes = request_json.len();
        let (request, batch) = limits::blocking(move || {
            let batch = batch::expand(&request, request_bytes, batch_limits)?;
            Ok((request, batch))
        })
        .await?;
        let experiment = NewExperiment {
            id: new_id("exp"),
            name: name.clone(),
            tags: request.tags.clone(),
            request_hash: key
                .as_ref()
                .map(|_| request::sha256_hex(request_json.as_bytes())),
            request_json,
            base_scenario_json: batch.base_scenario_json,
            idempotency_key: key,
        };
        let (new_runs, patches): (Vec<NewRun>, Vec<Option<String>>) = batch
            .runs
            .into_iter()
            .enumerate()
            .map(|(position, run)| {
                let run_name = if name.is_empty() {
                    run.label.clone()
                } else {
                    format!("{name}: {}", run.label)
                };
                let patch = run.patch.clone();
                (
                    self.batch_run(run, position as i64, run_name, request.tags.clone()),
                    patch,
                )
            })
            .unzip();
        let options = BatchOptions {
            scenario_patches: &patches,
            client: request.client.as_deref(),
            max_queue: config.max_queue,
            max_per_client: config.max_queued_runs_per_client,
        };
        match self
            .inner
            .store
            .insert_batch(Some(&experiment), &new_runs, options)
            .await?
        {
            InsertOutcome::QueueFull { queued } => Err(Self::queue_full(queued)),
            InsertOutcome::ClientQuota { queued } => Err(self.client_quota(queued)),
            InsertOutcome::KeyReused => Err(ServiceError::Conflict {
                field: "idempotency_key".into(),
                rule: "was already used with a different request".into(),
            }),
            InsertOutcome::ReplayedExperiment { id, run_ids } => Ok(SubmittedExperiment {
                id,
                run_ids,
                replayed: true,
            }),
            InsertOutcome::Inserted | InsertOutcome::Replayed { .. } => {
                self.inner.telemetry.runs_submitted(new_runs.len());
                for _ in &new_runs {
                    self.inner.work.notify_one();
                }
                Ok(SubmittedExperiment {
                    id: experiment.id,
                    run_ids: new_runs.into_iter().map(|run| run.id).collect(),
                    replayed: false,
                })
            }
        }
    }

    fn batch_run(&self, run: BatchRun, position: i64, name: String, tags: Vec<String>) -> NewRun {
        NewRun {
            id: new_id("run"),
            position: Some(position),
            label: run.label,
            name,
            tags,
            controller: run.controller,
            scenario_json: run.scenario_json,
            scenario_hash: run.scenario_hash,
            code_version: self.inner.code_version.clone(),
            duration_s: run.duration_s,
            idempotency_key: None,
            request_hash: None,
            trace: run.trace,
            seed: run.seed,
        }
    }

    pub(super) async fn experiment_record(
        &self,
        id: &str,
    ) -> Result<ExperimentRecord, ServiceError> {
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

    /// Table 1 for an experiment (its runs in order, headed by their column label) or for any
    /// runs (headed by run name), each heading with the controller ([`column_heading`]). Runs
    /// without metrics yet have empty columns, and the comparison lists them as unfinished.
    pub async fn comparison(&self, request: ComparisonRequest) -> Result<Comparison, ServiceError> {
        let units = match request.units.as_deref() {
            None => Units::Si,
            Some(name) => Units::parse(name)
                .ok_or_else(|| ServiceError::invalid("units", "must be si or paper"))?,
        };
        let experiment_id = not_empty(request.experiment_id);
        if let (Some(id), true) = (&experiment_id, request.run_ids.is_empty()) {
            self.experiment_record(id).await?;
            if let Some(spec) = self.monte_carlo_spec(id).await? {
                let paired = request.paired.then_some(request.columns.as_slice());
                return self.monte_carlo_comparison(id, &spec, units, paired).await;
            }
        }
        if request.paired {
            return Err(ServiceError::invalid(
                "paired",
                "needs experiment: the id of a Monte Carlo experiment",
            ));
        }
        if !request.columns.is_empty() {
            return Err(ServiceError::invalid("columns", "only with paired=true"));
        }
        let scope = experiment_id.clone();
        let runs: Vec<ComparedRun> = match (experiment_id, request.run_ids.is_empty()) {
            (Some(_), false) => {
                return Err(ServiceError::invalid(
                    "runs",
                    "give an experiment or runs, not both",
                ));
            }
            (None, true) => return Err(ServiceError::invalid("runs", "give at least one run id")),
            (Some(id), true) => {
                self.experiment_record(&id).await?;
                // From the experiment's index alone: no run row (with its scenario) is read.
                let mut runs = Vec::new();
                for run in self
                    .inner
                    .store
                    .metric_column_runs(&id, false, &[], false)
                    .await?
                {
                    let status = run.status.parse().map_err(|_| {
                        ServiceError::Internal(format!("a run has the status {:?}", run.status))
                    })?;
                    runs.push(ComparedRun {
                        id: run.id,
                        label: run.label,
                        name: String::new(),
                        controller: run.controller,
                        status,
                    });
                }
                runs
            }
            (None, false) => {
                if request.run_ids.len() > MAX_COMPARED_RUNS {
                    return Err(ServiceError::invalid(
                        "runs",
                        format!("at most {MAX_COMPARED_RUNS} runs"),
                    ));
                }
                let mut runs = Vec::new();
                for (i, id) in request.run_ids.iter().enumerate() {
                    let run = self.inner.store.get_run(id).await?.ok_or_else(|| {
                        ServiceError::invalid(format!("runs[{i}]"), format!("no run has id {id:?}"))
                    })?;
                    runs.push(ComparedRun::from(run));
                }
                runs
            }
        };
        // An experiment's runs are told apart by their column label; other runs by their name
        // (an experiment's run names repeat the experiment's name before the label).
        let columns: Vec<(String, String)> = runs
            .iter()
            .map(|run| {
                let by_label = request.run_ids.is_empty() || run.name.is_empty();
                let name = if by_label { &run.label } else { &run.name };
                (run.id.clone(), column_heading(name, &run.controller))
            })
            .collect();
        let unfinished_run_ids = runs
            .iter()
            .filter(|run| !run.status.is_terminal())
            .map(|run| run.id.clone())
            .collect();
        let metrics = self
            .stored_metrics(scope.as_deref(), &columns, units)
            .await?;
        let labelled: Vec<(String, &Metrics)> = columns
            .iter()
            .zip(&metrics)
            .map(|((_, label), metrics)| (label.clone(), metrics))
            .collect();
        let table = comparison_table(&labelled, units);
        Ok(Comparison {
            run_ids: columns.into_iter().map(|(id, _)| id).collect(),
            unfinished_run_ids,
            units,
            table,
            samples_per_column: None,
        })
    }

    /// The stored metrics of each column's run: an experiment's in one query (a table over
    /// 10 000 runs would otherwise make 10 000 round trips), any runs one by one.
    async fn stored_metrics(
        &self,
        experiment_id: Option<&str>,
        columns: &[(String, String)],
        units: Units,
    ) -> Result<Vec<Metrics>, ServiceError> {
        let mut by_run: std::collections::HashMap<String, Vec<crate::store::MetricRow>> =
            match experiment_id {
                Some(id) => {
                    self.inner
                        .store
                        .metrics_of_experiment(id, &table_metric_names(), units == Units::Paper)
                        .await?
                }
                None => {
                    let mut by_run = std::collections::HashMap::new();
                    for (id, _) in columns {
                        by_run.insert(id.clone(), self.inner.store.metrics(id).await?);
                    }
                    by_run
                }
            };
        Ok(columns
            .iter()
            .map(|(id, _)| {
                let mut m = Metrics::default();
                for row in by_run.remove(id).unwrap_or_default() {
                    if row.paper {
                        &mut m.paper_units
                    } else {
                        &mut m.values
                    }
                    .insert(row.name, row.value.unwrap_or(f64::NAN));
                }
                m
            })
            .collect())
    }
}

/// What a comparison reads of a run: its id, what heads its column, and whether it ended.
struct ComparedRun {
    id: String,
    label: String,
    /// Empty for an experiment's runs, headed by their label.
    name: String,
    controller: String,
    status: RunStatus,
}

impl From<RunRecord> for ComparedRun {
    fn from(run: RunRecord) -> Self {
        ComparedRun {
            id: run.id,
            label: run.label,
            name: run.name,
            controller: run.controller,
            status: run.status,
        }
    }
}

/// Every metric a comparison table shows (its rows' keys: Table 1's, then the extra ones).
fn table_metric_names() -> Vec<String> {
    comparison_table(&[], Units::Si)
        .rows
        .into_iter()
        .map(|row| row.metric)
        .collect()
}
