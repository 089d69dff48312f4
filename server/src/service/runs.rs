//! Runs: submitting, reading, listing, cancelling and watching them, and their metrics.

use std::collections::BTreeMap;
use std::time::Duration;

use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;

use super::RunRequest;
use super::views::{MetricsView, Page, RunSummary, RunView, Submitted};
use super::{
    RunEvent, Service, ServiceError, limits, not_empty, page_size, page_token, parse_page_token,
    request,
};
use crate::clock::{new_id, rfc3339};
use crate::domain::RunStatus;
use crate::store::{
    BatchOptions, CancelOutcome, InsertOutcome, NewRun, RunFilter, RunRecord, controller_key,
};

#[derive(Debug, Clone, Default)]
pub struct ListRuns {
    pub status: Option<String>,
    pub controller: Option<String>,
    pub tag: Option<String>,
    pub experiment_id: Option<String>,
    pub page_size: Option<u32>,
    pub page_token: Option<String>,
}

impl Service {
    pub(super) fn new_run(
        &self,
        resolved: &request::ResolvedRun,
        position: Option<i64>,
        name: String,
        tags: Vec<String>,
    ) -> NewRun {
        NewRun {
            id: new_id("run"),
            position,
            label: resolved.label.clone(),
            name,
            tags,
            controller: resolved.scenario.controller_label(),
            scenario_json: resolved.scenario_json.clone(),
            scenario_hash: resolved.scenario_hash.clone(),
            code_version: self.inner.code_version.clone(),
            duration_s: resolved.scenario.duration_s(),
            idempotency_key: None,
            request_hash: None,
            trace: resolved.trace,
            seed: resolved.seed(),
        }
    }

    pub(super) fn queue_full(queued: i64) -> ServiceError {
        ServiceError::QueueFull {
            queued,
            retry_after_s: 1,
        }
    }

    /// Queues one run; durable before it returns. The scenario is resolved and checked on a
    /// blocking thread.
    pub async fn submit_run(&self, request: RunRequest) -> Result<Submitted, ServiceError> {
        self.check_writable()?;
        let config = &self.inner.config;
        let max_points = config.max_trace_points;
        // A preset resolved before is only copied: no need of a blocking thread.
        let (request, resolved) = match request::resolved_before(&request) {
            Some(resolved) => {
                limits::check_trace_points(&resolved.scenario, max_points, "")?;
                (request, resolved)
            }
            None => {
                limits::blocking(move || {
                    let resolved = request::resolve_run(&request)?;
                    limits::check_trace_points(&resolved.scenario, max_points, "")?;
                    Ok((request, resolved))
                })
                .await?
            }
        };
        limits::check_stored_bytes(
            resolved.scenario_json.len(),
            config.max_request_stored_bytes,
            "scenario",
        )?;
        let name = request.name.clone().unwrap_or_default();
        request::validate_name(&name, "name")?;
        request::validate_tags(&request.tags, "tags")?;
        let mut run = self.new_run(&resolved, None, name, request.tags.clone());
        if let Some(key) = not_empty(request.idempotency_key.clone()) {
            request::validate_idempotency_key(&key)?;
            // The retention joins the fingerprint only when it is not the default, so keys
            // stored before it existed still match.
            let mut fingerprint = serde_json::json!([resolved.scenario_hash, run.name, run.tags]);
            if run.trace != crate::domain::TraceRetention::Full
                && let Some(parts) = fingerprint.as_array_mut()
            {
                parts.push(run.trace.to_json());
            }
            let fingerprint = fingerprint.to_string();
            run.request_hash = Some(request::sha256_hex(fingerprint.as_bytes()));
            run.idempotency_key = Some(key);
        }
        let outcome = self
            .inner
            .store
            .insert_batch(
                None,
                std::slice::from_ref(&run),
                BatchOptions {
                    scenario_patches: &[],
                    client: request.client.as_deref(),
                    max_queue: config.max_queue,
                    max_per_client: config.max_queued_runs_per_client,
                },
            )
            .await?;
        match outcome {
            InsertOutcome::Inserted => {
                self.inner.telemetry.runs_submitted(1);
                self.inner.work.notify_one();
                Ok(Submitted {
                    id: run.id,
                    replayed: false,
                })
            }
            InsertOutcome::Replayed { id } => Ok(Submitted { id, replayed: true }),
            InsertOutcome::KeyReused => Err(ServiceError::Conflict {
                field: "idempotency_key".into(),
                rule: "was already used with a different request".into(),
            }),
            InsertOutcome::QueueFull { queued } => Err(Self::queue_full(queued)),
            InsertOutcome::ClientQuota { queued } => Err(self.client_quota(queued)),
            InsertOutcome::ReplayedExperiment { .. } => Err(ServiceError::Internal(
                "a lone run was answered as an experiment".into(),
            )),
        }
    }

    pub(super) async fn record(&self, id: &str) -> Result<RunRecord, ServiceError> {
        self.inner
            .store
            .get_run(id)
            .await?
            .ok_or_else(|| ServiceError::NotFound {
                what: "run",
                id: id.to_string(),
            })
    }

    pub(super) fn live_progress(&self, run: &RunRecord) -> Option<f64> {
        (run.status == RunStatus::Running)
            .then(|| self.inner.running.progress(&run.id))
            .flatten()
    }

    pub(super) fn view(&self, run: RunRecord) -> RunView {
        let progress = match run.status {
            RunStatus::Done => 1.0,
            _ => self.live_progress(&run).unwrap_or(run.progress),
        };
        RunView {
            scenario: serde_json::from_str(&run.scenario_json).unwrap_or(serde_json::Value::Null),
            status: run.status,
            outcome: run.outcome,
            tags: run.tags,
            controller: run.controller,
            label: run.label,
            experiment_id: run.experiment_id,
            scenario_hash: run.scenario_hash,
            code_version: run.code_version,
            attempts: run.attempts,
            progress,
            duration_s: run.duration_s,
            outcome_time_s: run.outcome_time_s,
            wall_time_s: run.wall_time_s,
            error: run
                .error
                .or_else(|| self.inner.running.storage_error(&run.id)),
            created_at: rfc3339(run.created_ms),
            started_at: run.started_ms.map(rfc3339),
            finished_at: run.finished_ms.map(rfc3339),
            worker: run.worker,
            attempt_workers: run.attempt_workers,
            trace: run.trace,
            name: run.name,
            id: run.id,
        }
    }

    pub async fn get_run(&self, id: &str) -> Result<RunView, ServiceError> {
        Ok(self.view(self.record(id).await?))
    }

    /// Runs newest first, filtered, with keyset pagination (stable under concurrent inserts).
    /// Summaries only: a listing never reads or sends scenarios.
    pub async fn list_runs(&self, query: ListRuns) -> Result<Page<RunSummary>, ServiceError> {
        let status = match not_empty(query.status) {
            None => None,
            Some(text) => Some(text.parse::<RunStatus>().map_err(|_| {
                ServiceError::invalid(
                    "status",
                    "must be one of: queued, running, done, failed, cancelled",
                )
            })?),
        };
        let filter = RunFilter {
            status,
            controller_key: not_empty(query.controller).map(|c| controller_key(&c)),
            tag: not_empty(query.tag),
            experiment_id: not_empty(query.experiment_id),
        };
        let limit = page_size(query.page_size)?;
        let before = parse_page_token(query.page_token.as_deref())?;
        let mut runs = self
            .inner
            .store
            .list_runs(&filter, before, limit + 1)
            .await?;
        let next_page_token = if runs.len() > limit as usize {
            runs.truncate(limit as usize);
            runs.last().map(|run| page_token(run.seq))
        } else {
            None
        };
        Ok(Page {
            items: runs
                .into_iter()
                .map(|run| RunSummary::from(self.view(run)))
                .collect(),
            next_page_token,
        })
    }

    /// Cancels a queued run at once; asks a running run to stop (it ends `cancelled` within about
    /// 100 plant steps). Cancelling a cancelled run is a no-op; a done or failed run is a conflict.
    pub async fn cancel_run(&self, id: &str) -> Result<RunView, ServiceError> {
        match self.inner.store.request_cancel(id).await? {
            CancelOutcome::NotFound => {
                return Err(ServiceError::NotFound {
                    what: "run",
                    id: id.to_string(),
                });
            }
            CancelOutcome::Requested => self.inner.running.cancel(id),
            CancelOutcome::Cancelled => {
                let run = self.record(id).await?;
                self.inner.events.publish(RunEvent::from_record(&run, None));
                self.inner.telemetry.run_cancelled();
                return Ok(self.view(run));
            }
            CancelOutcome::AlreadyEnded(RunStatus::Cancelled) => {}
            CancelOutcome::AlreadyEnded(status) => {
                return Err(ServiceError::Conflict {
                    field: "id".into(),
                    rule: format!(
                        "the run has already ended ({}) and cannot be cancelled",
                        status.as_str()
                    ),
                });
            }
        }
        self.get_run(id).await
    }

    /// Events of a run until it ends: its current state first, then progress and status changes;
    /// the last event has a terminal status. Each stream holds one of `--max-event-streams`
    /// slots until it ends (SSE and gRPC alike); with none free it is refused.
    pub async fn watch_run(&self, id: &str) -> Result<ReceiverStream<RunEvent>, ServiceError> {
        let slot = self
            .inner
            .watch_slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServiceError::TooManyStreams {
                limit: self.inner.config.max_event_streams,
            })?;
        let mut events = self.inner.events.subscribe();
        let run = self.record(id).await?;
        let (sender, receiver) = mpsc::channel(32);
        let service = self.clone();
        let mut closing = self.inner.closing.subscribe();
        tokio::spawn(async move {
            // Freed when the client goes away or the run ends.
            let _slot = slot;
            let mut last = RunEvent::from_record(&run, service.live_progress(&run));
            if sender.send(last.clone()).await.is_err() || last.is_terminal() {
                return;
            }
            if *closing.borrow_and_update() {
                return;
            }
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            tick.reset();
            loop {
                let next = tokio::select! {
                    _ = sender.closed() => return,
                    _ = closing.changed() => return,
                    received = events.recv() => match received {
                        Ok(event) if event.id == last.id => Some(event),
                        Ok(_) => None,
                        Err(broadcast::error::RecvError::Lagged(_)) => service.reread(&last.id).await,
                        Err(broadcast::error::RecvError::Closed) => return,
                    },
                    _ = tick.tick() => service.reread(&last.id).await,
                };
                if let Some(event) = next
                    && event != last
                {
                    // Progress only moves forward: a stale re-read does not rewind it.
                    if event.status == last.status
                        && !event.is_terminal()
                        && event.progress < last.progress
                    {
                        continue;
                    }
                    last = event.clone();
                    if sender.send(event).await.is_err() || last.is_terminal() {
                        return;
                    }
                }
            }
        });
        Ok(ReceiverStream::new(receiver))
    }

    async fn reread(&self, id: &str) -> Option<RunEvent> {
        let run = self.inner.store.get_run(id).await.ok()??;
        Some(RunEvent::from_record(&run, self.live_progress(&run)))
    }

    pub async fn metrics(&self, id: &str) -> Result<MetricsView, ServiceError> {
        let run = self.record(id).await?;
        let rows = self.inner.store.metrics(id).await?;
        if rows.is_empty() && run.status != RunStatus::Done {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no metrics yet", run.status.as_str()),
            });
        }
        let mut view = MetricsView {
            run_id: run.id,
            values: BTreeMap::new(),
            paper_units: BTreeMap::new(),
        };
        for row in rows {
            let finite = row.value.filter(|v| v.is_finite());
            if row.paper {
                &mut view.paper_units
            } else {
                &mut view.values
            }
            .insert(row.name, finite);
        }
        Ok(view)
    }
}
