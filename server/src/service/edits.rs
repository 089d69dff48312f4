//! Deleting runs and experiments, and renaming and retagging them.
//!
//! Deleting a queued or running run cancels it first: a worker simulating it in this process is
//! asked to stop, one elsewhere finds its claim gone at its next renewal, and watchers get a last
//! `cancelled` event. Its metrics, trace and series go with it. Deleting an experiment deletes its
//! runs the same way. Renaming or retagging an experiment leaves its runs' names and tags alone.

use serde::{Deserialize, Serialize};

use super::views::{ExperimentView, RunView};
use super::{RunEvent, Service, ServiceError, request};
use crate::domain::RunStatus;
use crate::store::{DeletedRun, Patch};

/// `PATCH` of a run or an experiment: fields left out are unchanged; `tags` replaces the set.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EditRequest {
    /// The new name ("" clears it).
    #[serde(default)]
    pub name: Option<String>,
    /// The new tags, replacing the old ones.
    #[serde(default)]
    pub tags: Option<Vec<String>>,
}

/// What a deletion removed.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Deleted {
    /// The run or experiment deleted.
    pub id: String,
    /// The runs deleted with it (the run itself, or the experiment's runs in order).
    pub run_ids: Vec<String>,
}

impl EditRequest {
    fn validated(self) -> Result<Patch, ServiceError> {
        if let Some(name) = &self.name {
            request::validate_name(name, "name")?;
        }
        if let Some(tags) = &self.tags {
            request::validate_tags(tags, "tags")?;
        }
        Ok(Patch {
            name: self.name,
            tags: self.tags,
        })
    }
}

impl Service {
    /// Deletes a run, cancelling it first when it is queued or running.
    pub async fn delete_run(&self, id: &str) -> Result<Deleted, ServiceError> {
        let run = self
            .inner
            .store
            .delete_run(id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "run",
                id: id.to_string(),
            })?;
        self.stop_deleted(std::slice::from_ref(&run));
        Ok(Deleted {
            id: run.id.clone(),
            run_ids: vec![run.id],
        })
    }

    /// Deletes an experiment and its runs, cancelling those not ended.
    pub async fn delete_experiment(&self, id: &str) -> Result<Deleted, ServiceError> {
        let runs = self
            .inner
            .store
            .delete_experiment(id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "experiment",
                id: id.to_string(),
            })?;
        self.stop_deleted(&runs);
        Ok(Deleted {
            id: id.to_string(),
            run_ids: runs.into_iter().map(|run| run.id).collect(),
        })
    }

    /// Stops the simulations of deleted runs here and ends their watchers with `cancelled`.
    fn stop_deleted(&self, runs: &[DeletedRun]) {
        for run in runs
            .iter()
            .filter(|run| matches!(run.status, RunStatus::Queued | RunStatus::Running))
        {
            self.inner.running.cancel(&run.id);
            self.inner.telemetry.run_cancelled();
            self.inner.events.publish(RunEvent {
                id: run.id.clone(),
                status: RunStatus::Cancelled,
                outcome: None,
                sim_time_s: 0.0,
                duration_s: 0.0,
                progress: 0.0,
            });
        }
    }

    /// Renames or retags a run.
    pub async fn edit_run(&self, id: &str, edit: EditRequest) -> Result<RunView, ServiceError> {
        let patch = edit.validated()?;
        if !self.inner.store.update_run(id, &patch).await? {
            return Err(ServiceError::NotFound {
                what: "run",
                id: id.to_string(),
            });
        }
        self.get_run(id).await
    }

    /// Renames or retags an experiment.
    pub async fn edit_experiment(
        &self,
        id: &str,
        edit: EditRequest,
    ) -> Result<ExperimentView, ServiceError> {
        let patch = edit.validated()?;
        if !self.inner.store.update_experiment(id, &patch).await? {
            return Err(ServiceError::NotFound {
                what: "experiment",
                id: id.to_string(),
            });
        }
        self.get_experiment(id).await
    }
}
