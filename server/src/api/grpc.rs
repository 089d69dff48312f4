//! gRPC (tonic): `rovlab.v1.Experiments` over the same [`Service`] calls and error mapping as REST.

use std::pin::Pin;

use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use rovlab_sim::experiment::table::Units;

use super::error::to_status;
use super::grpc_edits as edits;
use crate::domain::{RunOutcome, RunStatus, TraceRetention};
use crate::pb;
use crate::service::{
    Comparison, ComparisonRequest, ExperimentRequest, ExperimentView, ListRuns, RunEvent,
    RunOverride, RunRequest, RunSummary, RunView, Service, ServiceError, Sweep, TraceBlocks,
    TraceRequest,
};

/// Trace chunks stay under 1 MB: samples per chunk across its channels (9 bytes each on the wire).
const TRACE_CHUNK_SAMPLES: usize = 100_000;

pub struct GrpcApi {
    service: Service,
}

impl GrpcApi {
    pub fn new(service: Service) -> Self {
        GrpcApi { service }
    }

    /// The tonic service. Messages over `--max-grpc-message-bytes` are refused by tonic itself
    /// (OUT_OF_RANGE) before they are decoded; below that, each JSON field is checked against
    /// `--max-body-bytes` and answered with INVALID_ARGUMENT.
    pub fn server(service: Service) -> pb::experiments_server::ExperimentsServer<GrpcApi> {
        let limit = service.config().max_grpc_message_bytes;
        pb::experiments_server::ExperimentsServer::new(GrpcApi::new(service))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit)
    }

    /// The submitting client, for the per-client quota (see `extract::client_identity`).
    fn client<T>(&self, request: &Request<T>) -> String {
        let peer = request
            .extensions()
            .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
            .map(|axum::extract::ConnectInfo(address)| *address)
            .or_else(|| request.remote_addr());
        let headers = request.metadata().clone().into_headers();
        super::extract::client_identity(self.service.config(), &headers, peer)
    }

    /// Parses an optional JSON text field, checking its size first.
    fn json_field(
        &self,
        field: &str,
        text: &str,
    ) -> Result<Option<serde_json::Value>, ServiceError> {
        if text.trim().is_empty() {
            return Ok(None);
        }
        let limit = self.service.config().max_body_bytes;
        if text.len() > limit {
            return Err(ServiceError::TooLarge {
                field: field.into(),
                limit,
            });
        }
        serde_json::from_str(text)
            .map(Some)
            .map_err(|error| ServiceError::malformed(field, format!("must be valid JSON: {error}")))
    }

    /// `trace_json`: a trace retention, or `None` when empty.
    fn trace_field(&self, text: &str) -> Result<Option<TraceRetention>, ServiceError> {
        self.json_field("trace_json", text)?
            .map(|value| {
                TraceRetention::from_json(&value)
                    .map_err(|rule| ServiceError::invalid("trace_json", rule))
            })
            .transpose()
    }
}

/// proto3 cannot tell an unset `page_size` from 0: 0 asks for the default page.
fn default_page_size(size: u32) -> Option<u32> {
    (size != 0).then_some(size)
}

fn optional(text: String) -> Option<String> {
    (!text.is_empty()).then_some(text)
}

pub(super) fn status_pb(status: RunStatus) -> i32 {
    (match status {
        RunStatus::Queued => pb::RunStatus::Queued,
        RunStatus::Running => pb::RunStatus::Running,
        RunStatus::Done => pb::RunStatus::Done,
        RunStatus::Failed => pb::RunStatus::Failed,
        RunStatus::Cancelled => pb::RunStatus::Cancelled,
    }) as i32
}

fn outcome_pb(outcome: Option<RunOutcome>) -> i32 {
    (match outcome {
        None => pb::RunOutcome::Unspecified,
        Some(RunOutcome::Completed) => pb::RunOutcome::Completed,
        Some(RunOutcome::Unstable) => pb::RunOutcome::Unstable,
    }) as i32
}

fn run_pb(run: RunView) -> pb::Run {
    pb::Run {
        scenario_json: serde_json::to_string(&run.scenario).unwrap_or_default(),
        status: status_pb(run.status),
        outcome: outcome_pb(run.outcome),
        name: run.name,
        tags: run.tags,
        controller: run.controller,
        experiment_id: run.experiment_id.unwrap_or_default(),
        scenario_hash: run.scenario_hash,
        code_version: run.code_version,
        attempts: run.attempts.max(0) as u32,
        created_at: run.created_at,
        started_at: run.started_at.unwrap_or_default(),
        finished_at: run.finished_at.unwrap_or_default(),
        progress: run.progress,
        error: run.error.unwrap_or_default(),
        label: run.label,
        duration_s: run.duration_s,
        outcome_time_s: run.outcome_time_s,
        wall_time_s: run.wall_time_s,
        worker: run.worker.unwrap_or_default(),
        attempt_workers: run.attempt_workers,
        id: run.id,
    }
}

/// A listed run: a `Run` without its scenario (`scenario_json` empty; GetRun has it).
fn summary_pb(run: RunSummary) -> pb::Run {
    pb::Run {
        scenario_json: String::new(),
        status: status_pb(run.status),
        outcome: outcome_pb(run.outcome),
        name: run.name,
        tags: run.tags,
        controller: run.controller,
        experiment_id: run.experiment_id.unwrap_or_default(),
        scenario_hash: run.scenario_hash,
        code_version: run.code_version,
        attempts: run.attempts.max(0) as u32,
        created_at: run.created_at,
        started_at: run.started_at.unwrap_or_default(),
        finished_at: run.finished_at.unwrap_or_default(),
        progress: run.progress,
        error: run.error.unwrap_or_default(),
        label: run.label,
        duration_s: run.duration_s,
        outcome_time_s: run.outcome_time_s,
        wall_time_s: run.wall_time_s,
        worker: run.worker.unwrap_or_default(),
        attempt_workers: Vec::new(),
        id: run.id,
    }
}

fn event_pb(event: RunEvent) -> pb::RunEvent {
    pb::RunEvent {
        status: status_pb(event.status),
        outcome: outcome_pb(event.outcome),
        sim_time_s: event.sim_time_s,
        duration_s: event.duration_s,
        progress: event.progress,
        id: event.id,
    }
}

fn experiment_pb(experiment: ExperimentView) -> pb::Experiment {
    pb::Experiment {
        id: experiment.id,
        name: experiment.name,
        status: experiment.status,
        runs: experiment
            .runs
            .into_iter()
            .map(|run| pb::ExperimentRun {
                id: run.id,
                status: status_pb(run.status),
                outcome: outcome_pb(run.outcome),
                label: run.label,
                controller: run.controller,
            })
            .collect(),
        created_at: experiment.created_at,
        tags: experiment.tags,
    }
}

fn table_pb(comparison: Comparison) -> pb::ComparisonTable {
    pb::ComparisonTable {
        markdown: comparison.markdown(),
        status: comparison.status().into(),
        csv: comparison.table.to_csv(),
        units: if comparison.units == Units::Paper {
            "paper"
        } else {
            "si"
        }
        .into(),
        columns: comparison.table.columns,
        run_ids: comparison.run_ids,
        unfinished_run_ids: comparison.unfinished_run_ids,
        samples_per_column: comparison
            .samples_per_column
            .map_or(0, |n| u32::try_from(n).unwrap_or(u32::MAX)),
        rows: comparison
            .table
            .rows
            .into_iter()
            .map(|row| pb::TableRow {
                metric: row.metric,
                stat: row.stat.unwrap_or_default(),
                label: row.label,
                values: row
                    .values
                    .into_iter()
                    .map(|v| v.unwrap_or(f64::NAN))
                    .collect(),
            })
            .collect(),
    }
}

type GrpcStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl pb::experiments_server::Experiments for GrpcApi {
    async fn get_metric_columns(
        &self,
        request: Request<pb::GetMetricColumnsRequest>,
    ) -> Result<Response<pb::MetricColumns>, Status> {
        super::grpc_export::metric_columns(&self.service, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn export_trace(
        &self,
        request: Request<pb::GetTraceRequest>,
    ) -> Result<Response<pb::ArrowData>, Status> {
        super::grpc_export::export_trace(&self.service, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn export_comparison(
        &self,
        request: Request<pb::GetComparisonRequest>,
    ) -> Result<Response<pb::ArrowData>, Status> {
        super::grpc_export::export_comparison(&self.service, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn export_metric_columns(
        &self,
        request: Request<pb::GetMetricColumnsRequest>,
    ) -> Result<Response<pb::ArrowData>, Status> {
        super::grpc_export::export_metric_columns(&self.service, request.into_inner())
            .await
            .map(Response::new)
    }

    async fn submit_run(
        &self,
        request: Request<pb::SubmitRunRequest>,
    ) -> Result<Response<pb::SubmitRunResponse>, Status> {
        let client = self.client(&request);
        let message = request.into_inner();
        let run_request = (|| {
            Ok::<_, ServiceError>(RunRequest {
                scenario: self.json_field("scenario_json", &message.scenario_json)?,
                overrides: self.json_field("overrides_json", &message.overrides_json)?,
                preset: optional(message.preset),
                controller: optional(message.controller),
                variant: optional(message.variant),
                vehicle: optional(message.vehicle),
                name: optional(message.name),
                tags: message.tags,
                trace: self.trace_field(&message.trace_json)?,
                idempotency_key: optional(message.idempotency_key),
                client: Some(client),
            })
        })()
        .map_err(to_status)?;
        let submitted = self
            .service
            .submit_run(run_request)
            .await
            .map_err(|error| {
                // The proto names the scenario `scenario_json`.
                to_status(rename_scenario_field(error))
            })?;
        Ok(Response::new(pb::SubmitRunResponse { id: submitted.id }))
    }

    async fn get_run(
        &self,
        request: Request<pb::GetRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        let run = self
            .service
            .get_run(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        Ok(Response::new(run_pb(run)))
    }

    async fn list_runs(
        &self,
        request: Request<pb::ListRunsRequest>,
    ) -> Result<Response<pb::ListRunsResponse>, Status> {
        let message = request.into_inner();
        let page = self
            .service
            .list_runs(ListRuns {
                status: optional(message.status),
                controller: optional(message.controller),
                tag: optional(message.tag),
                experiment_id: optional(message.experiment_id),
                page_size: default_page_size(message.page_size),
                page_token: optional(message.page_token),
            })
            .await
            .map_err(to_status)?;
        Ok(Response::new(pb::ListRunsResponse {
            runs: page.items.into_iter().map(summary_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn cancel_run(
        &self,
        request: Request<pb::CancelRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        let run = self
            .service
            .cancel_run(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        Ok(Response::new(run_pb(run)))
    }

    type WatchRunStream = GrpcStream<pb::RunEvent>;

    async fn watch_run(
        &self,
        request: Request<pb::WatchRunRequest>,
    ) -> Result<Response<Self::WatchRunStream>, Status> {
        let events = self
            .service
            .watch_run(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        Ok(Response::new(Box::pin(
            events.map(|event| Ok(event_pb(event))),
        )))
    }

    async fn get_metrics(
        &self,
        request: Request<pb::GetMetricsRequest>,
    ) -> Result<Response<pb::Metrics>, Status> {
        let metrics = self
            .service
            .metrics(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        let nan = |map: std::collections::BTreeMap<String, Option<f64>>| {
            map.into_iter()
                .map(|(k, v)| (k, v.unwrap_or(f64::NAN)))
                .collect()
        };
        Ok(Response::new(pb::Metrics {
            values: nan(metrics.values),
            paper_units: nan(metrics.paper_units),
        }))
    }

    type GetTraceStream = GrpcStream<pb::TraceChunk>;

    async fn get_trace(
        &self,
        request: Request<pb::GetTraceRequest>,
    ) -> Result<Response<Self::GetTraceStream>, Status> {
        let message = request.into_inner();
        let trace_request = TraceRequest {
            channels: message.channels,
            from_s: message.from_s,
            to_s: message.to_s,
            max_points: message.max_points,
        };
        if let Some(blocks) = self
            .service
            .trace_blocks(&message.id, &trace_request)
            .await
            .map_err(to_status)?
        {
            return Ok(Response::new(stream_trace(blocks)));
        }
        let trace = self
            .service
            .trace(&message.id, trace_request)
            .await
            .map_err(to_status)?;
        let rows = trace.channels.first().map_or(0, |(_, v)| v.len());
        let rows_per_chunk = (TRACE_CHUNK_SAMPLES / trace.channels.len().max(1)).max(1);
        let mut chunks = Vec::new();
        let mut offset = 0;
        loop {
            let end = (offset + rows_per_chunk).min(rows);
            chunks.push(Ok(pb::TraceChunk {
                offset: offset as u64,
                channels: trace
                    .channels
                    .iter()
                    .map(|(name, values)| pb::TraceChannel {
                        name: name.clone(),
                        values: values[offset..end].to_vec(),
                    })
                    .collect(),
            }));
            offset = end;
            if offset >= rows {
                break;
            }
        }
        Ok(Response::new(Box::pin(futures::stream::iter(chunks))))
    }

    async fn submit_experiment(
        &self,
        request: Request<pb::SubmitExperimentRequest>,
    ) -> Result<Response<pb::SubmitExperimentResponse>, Status> {
        let client = self.client(&request);
        let message = request.into_inner();
        let experiment = (|| {
            let runs = match self.json_field("runs_json", &message.runs_json)? {
                None => None,
                Some(value) => Some(
                    serde_path_to_error::deserialize::<_, Vec<RunOverride>>(value).map_err(
                        |e| {
                            ServiceError::invalid(
                                format!("runs_json{}", path_suffix(&e)),
                                e.inner().to_string(),
                            )
                        },
                    )?,
                ),
            };
            let sweep = match self.json_field("sweep_json", &message.sweep_json)? {
                None => None,
                Some(value) => Some(serde_path_to_error::deserialize::<_, Sweep>(value).map_err(
                    |e| {
                        ServiceError::invalid(
                            format!("sweep_json{}", path_suffix(&e)),
                            e.inner().to_string(),
                        )
                    },
                )?),
            };
            let monte_carlo =
                match self.json_field("monte_carlo_json", &message.monte_carlo_json)? {
                    None => None,
                    Some(value) => Some(serde_path_to_error::deserialize(value).map_err(|e| {
                        ServiceError::invalid(
                            format!("monte_carlo_json{}", path_suffix(&e)),
                            e.inner().to_string(),
                        )
                    })?),
                };
            Ok::<_, ServiceError>(ExperimentRequest {
                preset: optional(message.preset),
                monte_carlo,
                variant: optional(message.variant),
                controller: optional(message.controller),
                vehicle: optional(message.vehicle),
                base: self.json_field("base_scenario_json", &message.base_scenario_json)?,
                runs,
                sweep,
                name: optional(message.name),
                tags: message.tags,
                trace: self.trace_field(&message.trace_json)?,
                idempotency_key: optional(message.idempotency_key),
                client: Some(client),
            })
        })()
        .map_err(to_status)?;
        let submitted = self
            .service
            .submit_experiment(experiment)
            .await
            .map_err(to_status)?;
        Ok(Response::new(pb::SubmitExperimentResponse {
            id: submitted.id,
            run_ids: submitted.run_ids,
        }))
    }

    async fn get_experiment(
        &self,
        request: Request<pb::GetExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let experiment = self
            .service
            .get_experiment(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        Ok(Response::new(experiment_pb(experiment)))
    }

    async fn get_comparison(
        &self,
        request: Request<pb::GetComparisonRequest>,
    ) -> Result<Response<pb::ComparisonTable>, Status> {
        let message = request.into_inner();
        let comparison = self
            .service
            .comparison(ComparisonRequest {
                experiment_id: optional(message.experiment_id),
                run_ids: message.run_ids,
                units: optional(message.units),
                paired: message.paired,
                columns: message.columns,
            })
            .await
            .map_err(|error| match error {
                ServiceError::Invalid { field, rule } if field.starts_with("runs") => {
                    to_status(ServiceError::Invalid {
                        field: field.replacen("runs", "run_ids", 1),
                        rule,
                    })
                }
                error => to_status(error),
            })?;
        Ok(Response::new(table_pb(comparison)))
    }

    async fn get_series(
        &self,
        request: Request<pb::GetSeriesRequest>,
    ) -> Result<Response<pb::RunSeries>, Status> {
        let view = self
            .service
            .series(&request.into_inner().id)
            .await
            .map_err(to_status)?;
        let nan =
            |values: Vec<Option<f64>>| values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect();
        Ok(Response::new(pb::RunSeries {
            run_id: view.run_id,
            series: view
                .series
                .into_iter()
                .map(|series| pb::Series {
                    name: series.name,
                    time_s: nan(series.time_s),
                    values: nan(series.values),
                })
                .collect(),
        }))
    }

    async fn list_experiments(
        &self,
        request: Request<pb::ListExperimentsRequest>,
    ) -> Result<Response<pb::ListExperimentsResponse>, Status> {
        let message = request.into_inner();
        let page = self
            .service
            .list_experiments(
                default_page_size(message.page_size),
                optional(message.page_token),
            )
            .await
            .map_err(to_status)?;
        Ok(Response::new(pb::ListExperimentsResponse {
            experiments: page.items.into_iter().map(experiment_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    async fn delete_run(
        &self,
        request: Request<pb::DeleteRunRequest>,
    ) -> Result<Response<pb::Deleted>, Status> {
        let deleted = self.service.delete_run(&request.into_inner().id).await;
        edits::deleted(deleted)
    }

    async fn delete_experiment(
        &self,
        request: Request<pb::DeleteExperimentRequest>,
    ) -> Result<Response<pb::Deleted>, Status> {
        let deleted = self
            .service
            .delete_experiment(&request.into_inner().id)
            .await;
        edits::deleted(deleted)
    }

    async fn update_run(
        &self,
        request: Request<pb::UpdateRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        let message = request.into_inner();
        let edit = edits::edit(message.name, message.tags);
        let run = self.service.edit_run(&message.id, edit).await;
        Ok(Response::new(run_pb(run.map_err(to_status)?)))
    }

    async fn update_experiment(
        &self,
        request: Request<pb::UpdateExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let message = request.into_inner();
        let edit = edits::edit(message.name, message.tags);
        let experiment = self.service.edit_experiment(&message.id, edit).await;
        Ok(Response::new(experiment_pb(experiment.map_err(to_status)?)))
    }
}

/// A full-resolution trace as chunks of under 1 MB, each read and decoded when the one before
/// has been taken by the client (a channel of one chunk), so memory stays bounded.
fn stream_trace(blocks: TraceBlocks) -> GrpcStream<pb::TraceChunk> {
    let (sender, receiver) = tokio::sync::mpsc::channel(1);
    tokio::spawn(async move {
        let plan = &blocks.plan;
        let names = plan.names();
        let all: Vec<usize> = (0..names.len()).collect();
        let rows_per_chunk = (TRACE_CHUNK_SAMPLES / names.len().max(1)).max(1);
        let mut offset = plan.start;
        loop {
            let end = (offset + rows_per_chunk).min(plan.end);
            let chunk = blocks
                .rows(&all, offset, end)
                .await
                .map(|channels| pb::TraceChunk {
                    offset: (offset - plan.start) as u64,
                    channels: names
                        .iter()
                        .zip(channels)
                        .map(|(name, values)| pb::TraceChannel {
                            name: name.clone(),
                            values,
                        })
                        .collect(),
                });
            let failed = chunk.is_err();
            if sender.send(chunk.map_err(to_status)).await.is_err() || failed {
                return;
            }
            offset = end;
            if offset >= plan.end {
                return;
            }
        }
    });
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(receiver))
}

fn path_suffix<E>(error: &serde_path_to_error::Error<E>) -> String {
    let path = error.path().to_string();
    if path == "." {
        String::new()
    } else if path.starts_with('[') {
        path
    } else {
        format!(".{path}")
    }
}

/// REST names the scenario `scenario`; the proto field is `scenario_json`.
fn rename_scenario_field(error: ServiceError) -> ServiceError {
    match error {
        ServiceError::Invalid { field, rule }
            if field == "scenario" || field.starts_with("scenario.") =>
        {
            ServiceError::Invalid {
                field: field.replacen("scenario", "scenario_json", 1),
                rule,
            }
        }
        error => error,
    }
}
