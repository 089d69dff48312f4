//! The worker pool: claims runs from the queue and simulates them on a thread of each worker's own.
//!
//! Each worker is an async task that claims a run, hands the simulation to its long-lived
//! simulation thread at a lowered priority ([`SimulationThread`]: CPU work never runs on the async
//! runtime), and meanwhile renews the lease. The simulation's stop closure (called by the core
//! every ~100 plant steps) publishes progress and checks the run's [`RunControl`]: cancellation,
//! the per-run wall-time limit, a lost lease, or shutdown.
//!
//! A worker sees the rest of the server only through a [`WorkerContext`]: the store, the event
//! bus, the registry of running runs, the telemetry and the submission signal.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{Notify, watch};
use tracing::{Instrument, info, info_span, warn};

use rovlab_sim::experiment::channels::ChannelSet;
use rovlab_sim::experiment::scenario::ControllerSpec;
use rovlab_sim::experiment::trace::Trace;
use rovlab_sim::{Outcome, Recording, RunResult, Scenario, parse_scenario};

use crate::domain::{RunOutcome, RunStatus, TraceRetention};
use crate::queue::{self, Claim, EncodedSeries, FinishedRun, Renewal};
use crate::result_writer::ResultWriter;
use crate::run_control::{Registry, RunControl, StopReason};
use crate::service::events::{EventBus, RunEvent};
use crate::simulation_thread::{self, SimulationThread};
use crate::storage::{FAULT_LOG_INTERVAL, Throttle, fault_cause, warn_fault};
use crate::store::{DbResult, MetricRow, Store};
use crate::telemetry::{Phase as RunPhase, Telemetry};
use crate::trace_codec::{DEFAULT_CHUNK_ROWS, encode_chunk, encode_trace};

/// What a worker needs of the rest of the server, and no more.
#[derive(Clone)]
pub struct WorkerContext {
    pub store: Store,
    pub events: EventBus,
    /// The runs simulating in this process, for cancellation and live progress.
    pub running: Arc<Registry>,
    pub telemetry: Arc<Telemetry>,
    /// Notified when a submission may have made work available.
    pub work: Arc<Notify>,
    pub lease: Duration,
    /// Recorded with each attempt this worker takes (`--name`, by default hostname:pid).
    pub name: Arc<str>,
    /// Wall-time limit of one run.
    pub run_timeout: Duration,
    /// Where finished runs are stored (grouped into shared transactions).
    pub results: ResultWriter,
    /// Workers in the pool (a worker takes its next run ahead only beyond this many queued).
    pub workers: usize,
}

/// The pool's phase, set by the application on shutdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Running,
    /// Take no new runs; let running ones finish.
    Draining,
}

/// How often an idle worker looks at the queue even without a submission nudge (other processes
/// may share the database, and expired leases come back without one).
const IDLE_POLL: Duration = Duration::from_millis(500);
/// Progress is published at most this often per run (plus at every whole percent).
const PROGRESS_INTERVAL: Duration = Duration::from_millis(100);
/// First and longest wait between attempts to store a result the store refused.
const STORE_RETRY_FIRST: Duration = Duration::from_millis(250);
const STORE_RETRY_MAX: Duration = Duration::from_secs(5);

/// One log line per interval for each kind of failing write, however many workers hit it.
static CLAIM_LOG: Throttle = Throttle::new(FAULT_LOG_INTERVAL);
static RENEW_LOG: Throttle = Throttle::new(FAULT_LOG_INTERVAL);
static STORE_LOG: Throttle = Throttle::new(FAULT_LOG_INTERVAL);

/// One worker: claims and runs until the phase leaves `Running`. A run's result is stored while
/// the worker simulates its next run (at most one result of each worker waits to be stored), so
/// the cores simulate while the writer writes.
pub async fn run_worker(context: WorkerContext, index: usize, mut phase: watch::Receiver<Phase>) {
    let mut storing: Option<tokio::task::JoinHandle<()>> = None;
    let mut next: Option<Prefetched> = None;
    let simulator = SimulationThread::start();
    loop {
        if *phase.borrow() != Phase::Running {
            break;
        }
        let claimed = match next.take() {
            Some(prefetched) => match still_held(&context, prefetched).await {
                Some(claim) => Ok(Some(claim)),
                None => timed_claim(&context, 0).await,
            },
            None => timed_claim(&context, 0).await,
        };
        match claimed {
            Ok(Some(claim)) => {
                let span = info_span!("run", run_id = %claim.run_id, attempt = claim.attempt, worker = index);
                let started = Instant::now();
                let executed = Notify::new();
                let (store, prefetched) = tokio::join!(
                    async {
                        let store = execute(&context, &simulator, Arc::new(claim), started)
                            .instrument(span)
                            .await;
                        executed.notify_one();
                        store
                    },
                    prefetch(&context, &phase, &executed),
                );
                next = prefetched;
                wait_stored(storing.take()).await;
                storing = store;
            }
            Ok(None) => {
                tokio::select! {
                    _ = context.work.notified() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = phase.changed() => {}
                }
            }
            Err(error) => {
                warn_fault(&CLAIM_LOG, context.store.health(), "claiming a run", &error);
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    if let Some(prefetched) = next
        && let Err(error) = queue::release(&context.store, &prefetched.claim).await
    {
        warn!(%error, "handing a run taken ahead back failed; its lease will expire");
    }
    wait_stored(storing).await;
}

/// A run claimed while the worker simulated the one before.
struct Prefetched {
    claim: Claim,
    at: Instant,
}

/// Claims a run (when more than `keep_queued` are queued), counting the time as the claim phase.
async fn timed_claim(context: &WorkerContext, keep_queued: usize) -> DbResult<Option<Claim>> {
    let claiming = Instant::now();
    let claimed =
        queue::claim_beyond_as(&context.store, context.lease, keep_queued, &context.name).await;
    if let Ok(Some(_)) = &claimed {
        context.telemetry.phase(RunPhase::Claim, claiming.elapsed());
    }
    claimed
}

/// Takes the next run while this one simulates, so the claim's transaction is off the critical
/// path; only while more runs are queued than there are workers, so the last ones go to idle
/// workers rather than wait behind a busy one. The claim is renewed until `executed` is notified
/// (the current run's simulation has ended): a simulation longer than the lease must not let a
/// run taken ahead lapse, be reaped and spend an attempt it never ran.
async fn prefetch(
    context: &WorkerContext,
    phase: &watch::Receiver<Phase>,
    executed: &Notify,
) -> Option<Prefetched> {
    if *phase.borrow() != Phase::Running {
        return None;
    }
    let mut held = match timed_claim(context, context.workers).await {
        Ok(Some(claim)) => Prefetched {
            claim,
            at: Instant::now(),
        },
        Ok(None) => return None,
        Err(error) => {
            warn_fault(&CLAIM_LOG, context.store.health(), "claiming a run", &error);
            return None;
        }
    };
    loop {
        tokio::select! {
            _ = executed.notified() => return Some(held),
            _ = tokio::time::sleep_until((held.at + context.lease / 3).into()) => {
                held = Prefetched {
                    claim: still_held(context, held).await?,
                    at: Instant::now(),
                };
            }
        }
    }
}

/// A prefetched claim, its lease renewed if a third of it has passed; `None` when it was lost.
async fn still_held(context: &WorkerContext, prefetched: Prefetched) -> Option<Claim> {
    if prefetched.at.elapsed() < context.lease / 3 {
        return Some(prefetched.claim);
    }
    match queue::renew(&context.store, &prefetched.claim, context.lease, 0.0).await {
        Ok(Renewal::Renewed { .. }) => Some(prefetched.claim),
        Ok(Renewal::Lost) => None,
        Err(error) => {
            // As for any renewal the storage refused: the attempt is given back when it lapses.
            if fault_cause(&error).is_some() {
                context.store.health().note_lost(&prefetched.claim.token);
            }
            warn_fault(
                &RENEW_LOG,
                context.store.health(),
                "renewing a lease",
                &error,
            );
            None
        }
    }
}

async fn wait_stored(storing: Option<tokio::task::JoinHandle<()>>) {
    if let Some(Err(error)) = match storing {
        Some(handle) => Some(handle.await),
        None => None,
    } {
        warn!(%error, "storing a result panicked; its lease will expire and it will rerun");
    }
}

/// How a simulation thread ended: its output, or the message of the panic that ended it.
type Joined = simulation_thread::Outcome<Simulated>;

/// What the simulation thread hands back (the result itself is dropped there, encoded: its
/// memory goes back to the thread's own malloc arena).
struct Simulated {
    /// The simulation's error, if it failed.
    result: Result<(), String>,
    wall_time: Duration,
    encoded: Option<FinishedRun>,
    /// Time spent encoding the result after the simulation.
    encode_time: Duration,
}

/// What becomes of a run once its simulation thread has ended.
enum Settled {
    /// Store this result.
    Store(FinishedRun),
    /// Shutdown stopped it part-way: back to the queue.
    HandBack,
    /// Another worker holds the run now: drop the result.
    Discard,
}

/// Runs one claimed run to its end (begun at `started`) and starts storing the result, returning
/// that task (or hands the run back, or drops it).
async fn execute(
    context: &WorkerContext,
    simulator: &SimulationThread,
    claim: Arc<Claim>,
    started: Instant,
) -> Option<tokio::task::JoinHandle<()>> {
    let control = context.running.insert(&claim.run_id);
    context.events.publish(running_event(&claim, 0.0));
    info!("run started");
    let mut lease_until = Instant::now() + context.lease;
    let simulation = spawn_simulation(context, simulator, &claim, control.clone());
    let joined = renew_until_done(context, &claim, &control, simulation, &mut lease_until).await;
    if let Ok(simulated) = &joined {
        context
            .telemetry
            .phase(RunPhase::Simulate, simulated.wall_time);
        context
            .telemetry
            .phase(RunPhase::Encode, simulated.encode_time);
    }
    match settle(joined, &control) {
        Settled::Discard => warn!("lease lost: the result is discarded"),
        Settled::HandBack => match queue::release(&context.store, &claim).await {
            Ok(_) => info!("run handed back to the queue at shutdown"),
            Err(error) => {
                warn!(%error, "handing a run back failed; its lease will expire")
            }
        },
        Settled::Store(finished) => {
            let context = context.clone();
            let store = async move {
                let storing = Instant::now();
                let finished = Arc::new(finished);
                store_until_lease_ends(&context, &claim, finished, &control, lease_until).await;
                context.telemetry.phase(RunPhase::Store, storing.elapsed());
                context.running.remove(&claim.run_id);
                context.telemetry.run_executed(started.elapsed());
            };
            return Some(tokio::spawn(store.in_current_span()));
        }
    }
    context.running.remove(&claim.run_id);
    context.telemetry.run_executed(started.elapsed());
    None
}

/// A `running` event of `claim` at `progress` (0 to 1).
fn running_event(claim: &Claim, progress: f64) -> RunEvent {
    RunEvent {
        id: claim.run_id.clone(),
        status: RunStatus::Running,
        outcome: None,
        sim_time_s: progress * claim.duration_s,
        duration_s: claim.duration_s,
        progress,
    }
}

/// Starts the simulation of `claim` on the worker's simulation thread.
fn spawn_simulation(
    context: &WorkerContext,
    simulator: &SimulationThread,
    claim: &Claim,
    control: Arc<RunControl>,
) -> impl Future<Output = Joined> + use<> {
    let scenario_json = claim.scenario_json.clone();
    let events = context.events.clone();
    let run_id = claim.run_id.clone();
    let time_limit = context.run_timeout;
    let duration_s = claim.duration_s;
    let trace = claim.trace;
    let span = tracing::Span::current();
    simulator.run(move || {
        let _span = span.enter();
        simulate(
            &scenario_json,
            &control,
            &events,
            &run_id,
            time_limit,
            Encoding { duration_s, trace },
        )
    })
}

/// What the stored result needs beside the simulation's output.
pub(crate) struct Encoding {
    pub(crate) duration_s: f64,
    /// How much of the trace to encode (none: metrics and series only).
    pub(crate) trace: TraceRetention,
}

/// Simulates a stored scenario, publishing progress and stopping when `control` says so, then
/// encodes the result (encoding is CPU work too: it is done here, not on the runtime).
fn simulate(
    scenario_json: &str,
    control: &RunControl,
    events: &EventBus,
    run_id: &str,
    time_limit: Duration,
    encoding: Encoding,
) -> Simulated {
    let started = Instant::now();
    let scenario = parse_scenario(scenario_json);
    let result = match &scenario {
        Ok(scenario) if matches!(scenario.controller, ControllerSpec::External(_)) => Err(
            "its external controller's stream was lost (the server stopped during the run); \
             an external run cannot be resumed"
                .to_string(),
        ),
        Ok(scenario) => {
            let mut stop = progress_reporter(control, events, run_id, started, time_limit);
            // What will not be stored is not recorded either: the derived channels (rebuilt on
            // read), or with metrics only the whole trace.
            let recording = match encoding.trace.stride() {
                Some(_) => Recording::StoredChannels,
                None => Recording::MetricsOnly,
            };
            rovlab_sim::run_recording(scenario, &mut stop, recording)
                .map_err(|error| format!("the stored scenario is invalid: {error}"))
        }
        Err(error) => Err(format!("the stored scenario is invalid: {error}")),
    };
    let wall_time = started.elapsed();
    let encoding_started = Instant::now();
    let encoded = result
        .as_ref()
        .ok()
        .zip(scenario.as_ref().ok())
        .map(|(result, scenario)| {
            encode_result(
                scenario,
                result,
                control.stop_reason(),
                time_limit,
                wall_time,
                &encoding,
            )
        });
    Simulated {
        result: result.map(drop),
        wall_time,
        encoded,
        encode_time: encoding_started.elapsed(),
    }
}

/// The core's stop closure: records progress, publishes it every whole percent or
/// [`PROGRESS_INTERVAL`] while somebody watches ([`EventBus::has_watchers`]), enforces the
/// wall-time limit, and answers whether to stop.
fn progress_reporter<'a>(
    control: &'a RunControl,
    events: &'a EventBus,
    run_id: &'a str,
    started: Instant,
    time_limit: Duration,
) -> impl FnMut(rovlab_sim::experiment::simulation::Progress) -> bool + 'a {
    let mut last_published = (0.0f64, Instant::now());
    move |progress| {
        let fraction = if progress.duration_s > 0.0 {
            (progress.sim_time_s / progress.duration_s).clamp(0.0, 1.0)
        } else {
            1.0
        };
        control.set_progress(fraction);
        // Nobody watching: no event to build (nor a clock to read for it).
        if events.has_watchers()
            && (fraction - last_published.0 >= 0.01
                || last_published.1.elapsed() >= PROGRESS_INTERVAL)
        {
            last_published = (fraction, Instant::now());
            events.publish(RunEvent {
                id: run_id.to_string(),
                status: RunStatus::Running,
                outcome: None,
                sim_time_s: progress.sim_time_s,
                duration_s: progress.duration_s,
                progress: fraction,
            });
        }
        if started.elapsed() > time_limit {
            control.request_stop(StopReason::TimedOut);
        }
        control.stop_reason().is_some()
    }
}

/// Renews the lease every third of it until the simulation ends, moving `lease_until` on with
/// each renewal; a lost lease or a cancellation seen in the database asks the simulation to stop.
async fn renew_until_done(
    context: &WorkerContext,
    claim: &Claim,
    control: &RunControl,
    simulation: impl Future<Output = Joined>,
    lease_until: &mut Instant,
) -> Joined {
    let mut simulation = std::pin::pin!(simulation);
    let lease = context.lease;
    let mut renew = tokio::time::interval(lease / 3);
    renew.reset();
    loop {
        tokio::select! {
            joined = &mut simulation => break joined,
            _ = renew.tick() => match renew_once(context, claim, control, lease_until).await {
                Some(Renewal::Renewed { cancel_requested: true }) => control.request_stop(StopReason::Cancelled),
                Some(Renewal::Lost) => control.request_stop(StopReason::LeaseLost),
                _ => {}
            },
        }
    }
}

/// One renewal: on success `lease_until` moves on; a failure is logged (rate-limited) and `None`.
async fn renew_once(
    context: &WorkerContext,
    claim: &Claim,
    control: &RunControl,
    lease_until: &mut Instant,
) -> Option<Renewal> {
    let asked = Instant::now();
    match queue::renew(&context.store, claim, context.lease, control.progress()).await {
        Ok(renewal) => {
            if let Renewal::Renewed { .. } = renewal {
                *lease_until = asked + context.lease;
            }
            Some(renewal)
        }
        Err(error) => {
            // Should the lease lapse for this, the attempt is given back (`queue::refund_attempts`).
            if fault_cause(&error).is_some() {
                context.store.health().note_lost(&claim.token);
            }
            warn_fault(
                &RENEW_LOG,
                context.store.health(),
                "renewing a lease",
                &error,
            );
            None
        }
    }
}

/// Decides what becomes of a simulation's result, given how its thread ended and why (if at all)
/// it was asked to stop.
fn settle(joined: Joined, control: &RunControl) -> Settled {
    match joined {
        Ok(Simulated {
            encoded: Some(mut finished),
            wall_time,
            ..
        }) => {
            // The stop reason may have been set after the core finished a complete run.
            match control.stop_reason() {
                Some(StopReason::Shutdown) if finished.status != RunStatus::Done => {
                    Settled::HandBack
                }
                Some(StopReason::LeaseLost) => Settled::Discard,
                _ => {
                    finished.wall_time_s = wall_time.as_secs_f64();
                    Settled::Store(finished)
                }
            }
        }
        Ok(Simulated {
            result, wall_time, ..
        }) => Settled::Store(failed(result.err().unwrap_or_default(), wall_time)),
        Err(panic) => Settled::Store(failed(
            format!("the simulation panicked: {panic}"),
            Duration::ZERO,
        )),
    }
}

/// Stores an ended run's result, retrying with backoff while the store refuses it (a full disk)
/// and renewing the lease meanwhile when the store allows; the attempt is not spent. At the end
/// of the lease the result is given up and the run noted, so the reaper re-queues it without
/// counting the attempt. The cause shows in the run's `error` while it lasts.
pub(crate) async fn store_until_lease_ends(
    context: &WorkerContext,
    claim: &Arc<Claim>,
    finished: Arc<FinishedRun>,
    control: &RunControl,
    mut lease_until: Instant,
) {
    let mut wait = STORE_RETRY_FIRST;
    loop {
        let error = match context.results.store(claim.clone(), finished.clone()).await {
            Ok(stored) => return announce_stored(context, claim, &finished, stored),
            Err(error) => error,
        };
        let cause = fault_cause(&error).unwrap_or_else(|| error.to_string());
        control.set_storage_error(Some(format!(
            "its result is not stored yet ({cause}); retrying"
        )));
        warn_fault(
            &STORE_LOG,
            context.store.health(),
            "storing a result",
            &error,
        );
        if Instant::now() + wait >= lease_until
            || control.stop_reason() == Some(StopReason::Shutdown)
        {
            context.store.health().note_lost(&claim.token);
            warn!(%cause, "the result could not be stored before the lease ended; the run will rerun");
            return;
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(STORE_RETRY_MAX);
        if let Some(Renewal::Lost) = renew_once(context, claim, control, &mut lease_until).await {
            queue::remove_trace_file(&context.store, claim).await;
            return warn!("lease lost while storing: the result is discarded");
        }
    }
}

/// Counts and announces a stored result (`stored` false: the claim was no longer current).
fn announce_stored(context: &WorkerContext, claim: &Claim, finished: &FinishedRun, stored: bool) {
    if !stored {
        return warn!("the claim was no longer current: the result is discarded");
    }
    context
        .telemetry
        .run_finished(finished.status, finished.wall_time_s);
    info!(
        status = finished.status.as_str(),
        wall_time_s = finished.wall_time_s,
        "run ended"
    );
    context.events.publish(RunEvent {
        outcome: finished.outcome,
        status: finished.status,
        progress: finished.progress,
        sim_time_s: finished.progress * claim.duration_s,
        ..running_event(claim, finished.progress)
    });
}

pub(crate) fn failed(error: String, wall_time: Duration) -> FinishedRun {
    FinishedRun {
        status: RunStatus::Failed,
        outcome: None,
        outcome_time_s: None,
        error: Some(error),
        wall_time_s: wall_time.as_secs_f64(),
        progress: 0.0,
        metrics: Vec::new(),
        trace: None,
        trace_decimation: 1,
        series: Vec::new(),
    }
}

/// A trace's columns as stored: the names of the run's channel set in its order, each recorded
/// one with its values and each derived one with none, and the derived names. The derived
/// channels are never stored: [`derive_channels`](rovlab_sim::experiment::trace::derive_channels)
/// rebuilds them on read, to the bit (a unit test of the core,
/// `derived_channels_rebuild_every_preset_bit_for_bit`, holds it to that). `trace` holds them
/// ([`Recording::Trace`], an external run's) or not ([`Recording::StoredChannels`]): either is
/// stored alike.
pub(crate) fn stored_columns<'t>(
    scenario: &Scenario,
    trace: &'t Trace,
) -> (Vec<String>, Vec<&'t [f64]>, Vec<String>) {
    let set = ChannelSet::for_scenario(scenario);
    let derived = set.derived_names();
    let (columns, data) = set
        .names()
        .into_iter()
        .filter_map(|name| {
            if derived.contains(&name) {
                return Some((name, &[][..]));
            }
            trace.column(&name).map(|values| (name, values))
        })
        .unzip();
    (columns, data, derived)
}

/// The stored form of a result: status, outcome, metric rows, the encoded trace and series.
pub(crate) fn encode_result(
    scenario: &Scenario,
    result: &RunResult,
    stop: Option<StopReason>,
    time_limit: Duration,
    wall_time: Duration,
    encoding: &Encoding,
) -> FinishedRun {
    let duration = encoding.duration_s;
    let (status, outcome, outcome_time_s, error) = match result.outcome {
        Outcome::Completed => (RunStatus::Done, Some(RunOutcome::Completed), None, None),
        Outcome::Unstable { onset_time_s } => (
            RunStatus::Done,
            Some(RunOutcome::Unstable),
            Some(onset_time_s),
            None,
        ),
        Outcome::Cancelled { at_time_s } => match stop {
            Some(StopReason::TimedOut) => (
                RunStatus::Failed,
                None,
                Some(at_time_s),
                Some(format!(
                    "stopped by the wall-time limit of {} s at simulated t = {at_time_s:.2} s",
                    time_limit.as_secs_f64()
                )),
            ),
            _ => (RunStatus::Cancelled, None, Some(at_time_s), None),
        },
    };
    let progress = match result.outcome {
        Outcome::Cancelled { at_time_s } if duration > 0.0 => {
            (at_time_s / duration).clamp(0.0, 1.0)
        }
        Outcome::Cancelled { .. } => 0.0,
        _ => 1.0,
    };
    let mut metrics: Vec<MetricRow> = result
        .metrics
        .values
        .iter()
        .map(|(name, value)| MetricRow {
            name: name.clone(),
            paper: false,
            value: Some(*value),
        })
        .collect();
    metrics.extend(
        result
            .metrics
            .paper_units
            .iter()
            .map(|(name, value)| MetricRow {
                name: name.clone(),
                paper: true,
                value: Some(*value),
            }),
    );
    let stride = encoding.trace.stride();
    let trace = stride.map(|stride| {
        let (columns, data, derived) = stored_columns(scenario, &result.trace);
        match decimated(&data, stride) {
            None => encode_trace(&columns, &data, DEFAULT_CHUNK_ROWS, &derived),
            Some(data) => encode_trace(&columns, &data, DEFAULT_CHUNK_ROWS, &derived),
        }
    });
    let series = result
        .series
        .iter()
        .map(|series| EncodedSeries {
            name: series.name.clone(),
            points: series.time.len(),
            time: encode_chunk(&series.time),
            value: encode_chunk(&series.values),
        })
        .collect();
    FinishedRun {
        status,
        outcome,
        outcome_time_s,
        error,
        wall_time_s: wall_time.as_secs_f64(),
        progress,
        metrics,
        trace,
        trace_decimation: stride.unwrap_or(1),
        series,
    }
}

/// Rows 0, k, 2k, ... of every channel, or `None` when every row is kept (k = 1). The derived
/// channels are functions of their row, so they are rebuilt from the kept rows exactly.
fn decimated(data: &[&[f64]], stride: u32) -> Option<Vec<Vec<f64>>> {
    let stride = usize::try_from(stride).ok().filter(|k| *k > 1)?;
    Some(
        data.iter()
            .map(|values| values.iter().step_by(stride).copied().collect())
            .collect(),
    )
}
