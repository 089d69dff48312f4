//! gRPC `rovlab.v1.Cosim`: external controllers over a bidirectional stream (issue 17), a thin
//! adapter over [`crate::service::external`].

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use rovlab_sim::control::external::ActionKind;

use super::error::to_status;
use crate::domain::{RunOutcome, RunStatus};
use crate::pb;
use crate::pb::control_request::Message as In;
use crate::pb::control_response::Message as Out;
use crate::service::external::{
    ControllerLink, ExternalFinished, ExternalStart, ExternalStarted, FromClient,
};
use crate::service::{RunRequest, Service, ServiceError};

/// Responses buffered towards the client: one observation is in flight at a time.
const OUTBOUND_BUFFER: usize = 4;

pub struct CosimApi {
    service: Service,
}

impl CosimApi {
    pub fn server(service: Service) -> pb::cosim_server::CosimServer<CosimApi> {
        let limit = service.config().max_grpc_message_bytes;
        pb::cosim_server::CosimServer::new(CosimApi { service })
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit)
    }

    fn client<T>(&self, request: &Request<T>) -> String {
        let peer = request
            .extensions()
            .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
            .map(|axum::extract::ConnectInfo(address)| *address)
            .or_else(|| request.remote_addr());
        let headers = request.metadata().clone().into_headers();
        super::extract::client_identity(self.service.config(), &headers, peer)
    }

    /// The `Start` message as the service's request; errors name the field.
    fn start(&self, start: pb::Start) -> Result<ExternalStart, ServiceError> {
        let limit = self.service.config().max_body_bytes;
        if start.request_json.len() > limit {
            return Err(ServiceError::TooLarge {
                field: "request_json".into(),
                limit,
            });
        }
        let request: RunRequest = serde_json::from_str(&start.request_json).map_err(|error| {
            ServiceError::malformed("request_json", format!("must be a run request: {error}"))
        })?;
        let action = match pb::ActionKind::try_from(start.action) {
            Ok(pb::ActionKind::Unspecified) => None,
            Ok(pb::ActionKind::Force) => Some(ActionKind::Force),
            Ok(pb::ActionKind::Thrust) => Some(ActionKind::Thrust),
            Ok(pb::ActionKind::Voltage) => Some(ActionKind::Voltage),
            Err(_) => return Err(ServiceError::invalid("action", "must be an ActionKind")),
        };
        let timeout = start.action_timeout_s;
        if !(timeout.is_finite() && timeout >= 0.0) {
            return Err(ServiceError::invalid(
                "action_timeout_s",
                "must be a non-negative number of seconds",
            ));
        }
        Ok(ExternalStart {
            request,
            controller_name: start.controller_name,
            controller_version: start.controller_version,
            action,
            action_timeout: (timeout > 0.0).then(|| Duration::from_secs_f64(timeout.min(1e6))),
        })
    }
}

/// The gRPC stream pair as the service's link to the client.
struct GrpcLink {
    inbound: Streaming<pb::ControlRequest>,
    outbound: mpsc::Sender<Result<pb::ControlResponse, Status>>,
}

impl ControllerLink for GrpcLink {
    async fn observe(&mut self, values: &[f64]) -> bool {
        let message = Out::Observation(pb::Observation {
            values: values.to_vec(),
        });
        self.outbound
            .send(Ok(pb::ControlResponse {
                message: Some(message),
            }))
            .await
            .is_ok()
    }

    async fn receive(&mut self) -> Option<Result<FromClient, String>> {
        match self.inbound.message().await {
            Ok(None) => None,
            Ok(Some(request)) => Some(Ok(match request.message {
                Some(In::Action(action)) => FromClient::Action(action.values),
                Some(In::Cancel(_)) => FromClient::Cancel,
                Some(In::Fail(fail)) => FromClient::Failed(fail.reason),
                Some(In::Start(_)) => FromClient::Unexpected("a second start".into()),
                None => FromClient::Unexpected("an empty message".into()),
            })),
            Err(status) => Some(Err(status.message().to_string())),
        }
    }
}

fn started_pb(started: ExternalStarted) -> pb::ControlResponse {
    pb::ControlResponse {
        message: Some(Out::Started(pb::Started {
            run_id: started.run_id,
            observation_names: started.observation_names,
            action_names: started.action_names,
            control_steps: started.control_steps,
            scenario_json: started.scenario_json,
            action_timeout_s: started.action_timeout.as_secs_f64(),
        })),
    }
}

fn finished_pb(finished: ExternalFinished) -> pb::ControlResponse {
    let status = match finished.status {
        RunStatus::Queued => pb::RunStatus::Queued,
        RunStatus::Running => pb::RunStatus::Running,
        RunStatus::Done => pb::RunStatus::Done,
        RunStatus::Failed => pb::RunStatus::Failed,
        RunStatus::Cancelled => pb::RunStatus::Cancelled,
    };
    let outcome = match finished.outcome {
        None => pb::RunOutcome::Unspecified,
        Some(RunOutcome::Completed) => pb::RunOutcome::Completed,
        Some(RunOutcome::Unstable) => pb::RunOutcome::Unstable,
    };
    let metrics: serde_json::Map<String, serde_json::Value> = finished
        .metrics
        .into_iter()
        .map(|(name, value)| (name, serde_json::json!(value)))
        .collect();
    pb::ControlResponse {
        message: Some(Out::Finished(pb::Finished {
            run_id: finished.run_id,
            status: status as i32,
            outcome: outcome as i32,
            error: finished.error.unwrap_or_default(),
            metrics_json: serde_json::Value::Object(metrics).to_string(),
        })),
    }
}

#[tonic::async_trait]
impl pb::cosim_server::Cosim for CosimApi {
    type ControlStream = ReceiverStream<Result<pb::ControlResponse, Status>>;

    /// Waits for `Start` (within the action timeout), opens the run (errors are the call's
    /// status: nothing is stored), then steps it on its own task.
    async fn control(
        &self,
        request: Request<Streaming<pb::ControlRequest>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let client = self.client(&request);
        let mut inbound = request.into_inner();
        let wait = self.service.config().external_action_timeout();
        let first = tokio::time::timeout(wait, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no Start message within the action timeout"))?;
        let start = match first? {
            Some(pb::ControlRequest {
                message: Some(In::Start(start)),
            }) => start,
            _ => {
                return Err(to_status(ServiceError::invalid(
                    "start",
                    "the first message must be a Start",
                )));
            }
        };
        let start = self.start(start).map_err(to_status)?;
        let session = self
            .service
            .open_external(start, Some(client))
            .await
            .map_err(to_status)?;
        let (outbound, receiver) = mpsc::channel(OUTBOUND_BUFFER);
        let started = started_pb(session.started.clone());
        let _ = outbound.send(Ok(started)).await;
        let grace = session.started.action_timeout;
        tokio::spawn(async move {
            let mut link = GrpcLink {
                inbound,
                outbound: outbound.clone(),
            };
            let finished = session.run(&mut link).await;
            let _ = outbound.send(Ok(finished_pb(finished))).await;
            // A client still writing (a late action) would see its call fail before it reads
            // `Finished`: keep reading until it closes its side, for at most an action timeout.
            let drain = async { while let Some(Ok(_)) = link.receive().await {} };
            let _ = tokio::time::timeout(grace, drain).await;
        });
        Ok(Response::new(ReceiverStream::new(receiver)))
    }
}
