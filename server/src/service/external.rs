//! External controllers (issue 17): a run whose controller is in the client. The service opens
//! it (checks, the concurrency cap, the run stored `running` under a claim), then drives the
//! core's [`ExternalRun`] over a [`ControllerLink`]: an observation out, an action in, per
//! control step, with no database write and no allocation besides the messages themselves. The
//! result is stored by the worker's own code ([`worker::store_until_lease_ends`]), so the run
//! is stored, listed, compared and plotted like any other.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::OwnedSemaphorePermit;

use rovlab_sim::Scenario;
use rovlab_sim::control::external::{ActionKind, ExternalSettings};
use rovlab_sim::experiment::scenario::ControllerSpec;
use rovlab_sim::experiment::simulation::{ExternalRun, Progress, observation_names};

use super::{RunEvent, RunRequest, Service, ServiceError, limits, request};
use crate::domain::{RunOutcome, RunStatus};
use crate::queue::{self, Claim, Renewal};
use crate::result_writer::ResultWriter;
use crate::run_control::{RunControl, StopReason};
use crate::worker::{self, Encoding, WorkerContext};

/// How often a run waiting on its client looks at cancellation, progress and its lease.
const HOUSEKEEPING: Duration = Duration::from_millis(100);

/// Longest reason a client's `Fail` may store (characters).
const MAX_REASON_CHARS: usize = 1000;

/// What the client asks for when it opens the stream.
#[derive(Debug, Clone, Default)]
pub struct ExternalStart {
    pub request: RunRequest,
    /// The controller's name; empty: the scenario's controller must be external already.
    pub controller_name: String,
    pub controller_version: String,
    /// `None`: the scenario's own (or `force`).
    pub action: Option<ActionKind>,
    /// `None`: the server's `--external-action-timeout-seconds`.
    pub action_timeout: Option<Duration>,
}

/// What the server tells the client once the run is stored.
#[derive(Debug, Clone)]
pub struct ExternalStarted {
    pub run_id: String,
    pub observation_names: Vec<String>,
    pub action_names: Vec<String>,
    pub control_steps: u64,
    pub scenario_json: String,
    pub action_timeout: Duration,
}

/// How an external run ended, as stored.
#[derive(Debug, Clone)]
pub struct ExternalFinished {
    pub run_id: String,
    pub status: RunStatus,
    pub outcome: Option<RunOutcome>,
    pub error: Option<String>,
    /// SI metrics.
    pub metrics: Vec<(String, f64)>,
}

/// One message from the client after its start.
#[derive(Debug, Clone, PartialEq)]
pub enum FromClient {
    Action(Vec<f64>),
    Cancel,
    /// The client's controller broke, for this reason.
    Failed(String),
    /// Something that is not an action or a cancellation (a second start, an empty message).
    Unexpected(String),
}

/// The transport between a run and its client (the gRPC stream).
pub trait ControllerLink: Send {
    /// Sends an observation; false when the client is gone.
    fn observe(&mut self, values: &[f64]) -> impl Future<Output = bool> + Send;
    /// The client's next message; `None` when its stream ended, `Err` when it broke (a
    /// message that does not decode, a reset).
    fn receive(&mut self) -> impl Future<Output = Option<Result<FromClient, String>>> + Send;
}

/// An opened external run, stored `running`, holding one of `--max-external-runs` slots.
pub struct ExternalSession {
    service: Service,
    claim: Claim,
    scenario: Arc<Scenario>,
    control: Arc<RunControl>,
    action_timeout: Duration,
    pub started: ExternalStarted,
    _slot: OwnedSemaphorePermit,
}

/// Why the loop ended before the run did.
enum Interruption {
    Failed(String),
    Cancelled,
    Stop(StopReason),
}

impl Service {
    /// Opens an external run: the request resolved with the external controller put in, checked
    /// like a submission, and stored `running`. Refused with RESOURCE_EXHAUSTED when
    /// `--max-external-runs` are running.
    pub async fn open_external(
        &self,
        start: ExternalStart,
        client: Option<String>,
    ) -> Result<ExternalSession, ServiceError> {
        self.check_writable()?;
        let config = &self.inner.config;
        let slot = self
            .inner
            .external_slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServiceError::TooManyExternalRuns {
                limit: config.max_external_runs,
            })?;
        let max_points = config.max_trace_points;
        let limit = config.external_action_timeout();
        let action_timeout = start
            .action_timeout
            .filter(|t| !t.is_zero() && *t < limit)
            .unwrap_or(limit);
        let name = start.request.name.clone().unwrap_or_default();
        request::validate_name(&name, "name")?;
        request::validate_tags(&start.request.tags, "tags")?;
        let tags = start.request.tags.clone();
        let resolved = limits::blocking(move || {
            let resolved = resolve_external(&start)?;
            limits::check_trace_points(&resolved.scenario, max_points, "")?;
            Ok(resolved)
        })
        .await?;
        limits::check_stored_bytes(
            resolved.scenario_json.len(),
            config.max_request_stored_bytes,
            "scenario",
        )?;
        let run = self.new_run(&resolved, None, name, tags);
        let claim = queue::insert_running(
            &self.inner.store,
            &run,
            client.as_deref(),
            config.lease(),
            &config.worker_name(),
        )
        .await?;
        self.inner.telemetry.runs_submitted(1);
        let control = self.inner.running.insert(&claim.run_id);
        let scenario = Arc::new(resolved.scenario);
        let ControllerSpec::External(settings) = &scenario.controller else {
            unreachable!("resolve_external puts an external controller in");
        };
        let period = scenario
            .control
            .period_s
            .unwrap_or(scenario.simulation.step_s);
        let period_steps = (period / scenario.simulation.step_s).round().max(1.0) as usize;
        let thrusters = scenario.vehicle.thrusters.count();
        let started = ExternalStarted {
            run_id: claim.run_id.clone(),
            observation_names: observation_names(thrusters),
            action_names: settings.action.value_names(thrusters),
            control_steps: (scenario.steps() / period_steps + 1) as u64,
            scenario_json: resolved.scenario_json,
            action_timeout,
        };
        self.inner.events.publish(RunEvent {
            id: claim.run_id.clone(),
            status: RunStatus::Running,
            outcome: None,
            sim_time_s: 0.0,
            duration_s: claim.duration_s,
            progress: 0.0,
        });
        Ok(ExternalSession {
            service: self.clone(),
            claim,
            scenario,
            control,
            action_timeout,
            started,
            _slot: slot,
        })
    }

    /// The worker's view of the service, with a result writer of its own (an external run stores
    /// one result; the writer's task ends when the context is dropped).
    fn worker_context(&self) -> WorkerContext {
        let inner = &self.inner;
        let (results, writer) = ResultWriter::new(inner.store.clone());
        tokio::spawn(writer);
        WorkerContext {
            store: inner.store.clone(),
            events: inner.events.clone(),
            running: inner.running.clone(),
            telemetry: inner.telemetry.clone(),
            work: inner.work.clone(),
            lease: inner.config.lease(),
            run_timeout: inner.config.run_timeout(),
            results,
            workers: inner.config.worker_count(),
            name: inner.config.worker_name().into(),
        }
    }
}

/// The request's scenario with the client's controller in it, validated for stepping.
fn resolve_external(start: &ExternalStart) -> Result<request::ResolvedRun, ServiceError> {
    let mut scenario = request::resolve_run(&start.request)?.scenario;
    let settings = match (&scenario.controller, start.controller_name.is_empty()) {
        (_, false) => ExternalSettings {
            name: start.controller_name.clone(),
            version: start.controller_version.clone(),
            action: start.action.unwrap_or_default(),
        },
        (ControllerSpec::External(own), true) => ExternalSettings {
            action: start.action.unwrap_or(own.action),
            ..own.clone()
        },
        (_, true) => {
            return Err(ServiceError::invalid(
                "controller_name",
                "must be given unless the scenario's controller is {\"type\": \"external\", ...}",
            ));
        }
    };
    settings.validate().map_err(|error| {
        let field = error.field.clone();
        let named = format!("controller_{field}");
        ServiceError::invalid(
            if start.controller_name.is_empty() {
                format!("scenario.controller.{field}")
            } else {
                named
            },
            error.rule,
        )
    })?;
    scenario.controller = ControllerSpec::External(settings);
    ExternalRun::new(&scenario).map_err(|error| ServiceError::spec(error, "scenario"))?;
    Ok(request::ResolvedRun::new(None, scenario))
}

impl ExternalSession {
    pub fn run_id(&self) -> &str {
        &self.claim.run_id
    }

    /// Drives the run over `link` to its end, stores it, and says how it ended.
    pub async fn run(self, link: &mut impl ControllerLink) -> ExternalFinished {
        let context = self.service.worker_context();
        let begun = Instant::now();
        let mut lease_until = begun + context.lease;
        let scenario = self.scenario.clone();
        let mut run = ExternalRun::new(&scenario).expect("validated when the run was opened");
        let interruption = self
            .step_until_end(&mut run, link, &context, &mut lease_until, begun)
            .await;
        let wall_time = begun.elapsed();
        let time_s = run.progress().sim_time_s;
        let result = run.finish();
        let finished = match interruption {
            Some(Interruption::Failed(reason)) => worker::failed(reason, wall_time),
            Some(Interruption::Stop(StopReason::Shutdown)) => worker::failed(
                format!("the server shut down at simulated t = {time_s:.2} s"),
                wall_time,
            ),
            Some(Interruption::Stop(StopReason::TimedOut)) => worker::failed(
                format!(
                    "stopped by the wall-time limit of {} s at simulated t = {time_s:.2} s",
                    context.run_timeout.as_secs_f64()
                ),
                wall_time,
            ),
            Some(Interruption::Stop(StopReason::LeaseLost)) => {
                self.service.inner.running.remove(&self.claim.run_id);
                return self.finished(
                    RunStatus::Failed,
                    None,
                    Some("the run's lease was lost; its result is discarded".into()),
                    Vec::new(),
                );
            }
            Some(Interruption::Cancelled | Interruption::Stop(StopReason::Cancelled)) | None => {
                let stop = interruption.is_some().then_some(StopReason::Cancelled);
                let scenario = scenario.clone();
                let trace = self.claim.trace;
                let duration_s = self.claim.duration_s;
                let encoded = tokio::task::spawn_blocking(move || {
                    worker::encode_result(
                        &scenario,
                        &result,
                        stop,
                        Duration::ZERO,
                        wall_time,
                        &Encoding { duration_s, trace },
                    )
                })
                .await;
                encoded.unwrap_or_else(|error| {
                    worker::failed(format!("encoding the result failed: {error}"), wall_time)
                })
            }
        };
        let finished = Arc::new(finished);
        worker::store_until_lease_ends(
            &context,
            &Arc::new(self.claim.clone()),
            finished.clone(),
            &self.control,
            lease_until,
        )
        .await;
        self.service.inner.running.remove(&self.claim.run_id);
        let metrics = finished
            .metrics
            .iter()
            .filter(|m| !m.paper)
            .filter_map(|m| Some((m.name.clone(), m.value?)))
            .collect();
        self.finished(
            finished.status,
            finished.outcome,
            finished.error.clone(),
            metrics,
        )
    }

    fn finished(
        &self,
        status: RunStatus,
        outcome: Option<RunOutcome>,
        error: Option<String>,
        metrics: Vec<(String, f64)>,
    ) -> ExternalFinished {
        ExternalFinished {
            run_id: self.claim.run_id.clone(),
            status,
            outcome,
            error,
            metrics,
        }
    }

    /// Observation out, action in, until the run ends (`None`) or is interrupted.
    async fn step_until_end(
        &self,
        run: &mut ExternalRun<'_>,
        link: &mut impl ControllerLink,
        context: &WorkerContext,
        lease_until: &mut Instant,
        begun: Instant,
    ) -> Option<Interruption> {
        let mut housekeeping = tokio::time::interval(HOUSEKEEPING);
        housekeeping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last_renewal = Instant::now();
        let deadline = tokio::time::sleep(self.action_timeout);
        tokio::pin!(deadline);
        loop {
            if let Some(reason) = self.control.stop_reason() {
                return Some(Interruption::Stop(reason));
            }
            // No observation: the run has ended, uninterrupted.
            let observation = run.observation()?;
            let time_s = observation[0];
            if !link.observe(observation).await {
                return Some(Interruption::Failed(format!(
                    "the client disconnected at simulated t = {time_s:.2} s"
                )));
            }
            deadline
                .as_mut()
                .reset(tokio::time::Instant::now() + self.action_timeout);
            let message = loop {
                tokio::select! {
                    biased;
                    message = link.receive() => break message,
                    () = &mut deadline => {
                        return Some(Interruption::Failed(format!(
                            "no action within the action timeout of {} s at simulated t = {time_s:.2} s",
                            self.action_timeout.as_secs_f64()
                        )));
                    }
                    _ = housekeeping.tick() => {
                        if let Some(stop) = self
                            .housekeeping(run.progress(), context, lease_until, &mut last_renewal, begun)
                            .await
                        {
                            return Some(stop);
                        }
                    }
                }
            };
            let action = match message {
                None => {
                    return Some(Interruption::Failed(format!(
                        "the client ended its stream at simulated t = {time_s:.2} s without finishing the run"
                    )));
                }
                Some(Err(error)) => {
                    return Some(Interruption::Failed(format!(
                        "the client's stream broke at simulated t = {time_s:.2} s: {error}"
                    )));
                }
                Some(Ok(FromClient::Cancel)) => return Some(Interruption::Cancelled),
                Some(Ok(FromClient::Failed(reason))) => {
                    let reason: String = reason.chars().take(MAX_REASON_CHARS).collect();
                    return Some(Interruption::Failed(format!(
                        "the client's controller failed at simulated t = {time_s:.2} s: {reason}"
                    )));
                }
                Some(Ok(FromClient::Unexpected(what))) => {
                    return Some(Interruption::Failed(format!(
                        "the client sent {what} at simulated t = {time_s:.2} s instead of an action"
                    )));
                }
                Some(Ok(FromClient::Action(values))) => values,
            };
            if let Err(error) = run.act(&action) {
                return Some(Interruption::Failed(format!(
                    "the client's action at simulated t = {time_s:.2} s was refused: {error}"
                )));
            }
        }
    }

    /// Every [`HOUSEKEEPING`] while waiting on the client: progress, the wall-time limit, and the
    /// lease renewed every third of it (a cancellation asked in the database is seen there).
    async fn housekeeping(
        &self,
        progress: Progress,
        context: &WorkerContext,
        lease_until: &mut Instant,
        last_renewal: &mut Instant,
        begun: Instant,
    ) -> Option<Interruption> {
        let fraction = (progress.sim_time_s / progress.duration_s.max(f64::MIN_POSITIVE)).min(1.0);
        self.control.set_progress(fraction);
        if begun.elapsed() > context.run_timeout {
            self.control.request_stop(StopReason::TimedOut);
        }
        self.service.inner.events.publish(RunEvent {
            id: self.claim.run_id.clone(),
            status: RunStatus::Running,
            outcome: None,
            sim_time_s: progress.sim_time_s,
            duration_s: progress.duration_s,
            progress: fraction,
        });
        if last_renewal.elapsed() >= context.lease / 3 {
            *last_renewal = Instant::now();
            let asked = Instant::now();
            match queue::renew(&context.store, &self.claim, context.lease, fraction).await {
                Ok(Renewal::Renewed { cancel_requested }) => {
                    *lease_until = asked + context.lease;
                    if cancel_requested {
                        self.control.request_stop(StopReason::Cancelled);
                    }
                }
                Ok(Renewal::Lost) => self.control.request_stop(StopReason::LeaseLost),
                Err(error) => tracing::warn!(%error, "renewing an external run's lease failed"),
            }
        }
        self.control.stop_reason().map(Interruption::Stop)
    }
}
