//! The worker pool: claims runs from the queue and simulates them on blocking threads.
//!
//! Each worker is an async task that claims a run, hands the simulation to `spawn_blocking` (CPU
//! work never runs on the async runtime), and meanwhile renews the lease. The simulation's stop
//! closure (called by the core every ~100 plant steps) publishes progress and checks the run's
//! [`RunControl`]: cancellation, the per-run wall-time limit, a lost lease, or shutdown.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::watch;
use tracing::{Instrument, info, info_span, warn};

use rovlab_sim::experiment::channels::ChannelSet;
use rovlab_sim::experiment::trace::Trace;
use rovlab_sim::{Outcome, RunResult, Scenario, parse_scenario};

use crate::queue::{self, Claim, EncodedSeries, FinishedRun, Renewal};
use crate::service::{RunEvent, Service};
use crate::store::{MetricRow, RunOutcome, RunStatus};
use crate::trace_codec::{DEFAULT_CHUNK_ROWS, encode_chunk, encode_trace};

/// Why a simulation was asked to stop early. The first reason set wins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StopReason {
    Cancelled = 1,
    TimedOut = 2,
    /// The server is shutting down past its grace period: the run goes back to the queue.
    Shutdown = 3,
    /// Another worker holds the run now: our result must not be stored.
    LeaseLost = 4,
}

/// Shared between a worker task, its simulation thread and the service (for cancellation).
pub struct RunControl {
    stop: AtomicU8,
    /// Bits of the latest progress (0 to 1) as `f64`.
    progress: AtomicU64,
}

impl RunControl {
    fn new() -> Self {
        RunControl {
            stop: AtomicU8::new(0),
            progress: AtomicU64::new(0f64.to_bits()),
        }
    }

    pub fn request_stop(&self, reason: StopReason) {
        let _ = self
            .stop
            .compare_exchange(0, reason as u8, Ordering::SeqCst, Ordering::SeqCst);
    }

    pub fn stop_reason(&self) -> Option<StopReason> {
        match self.stop.load(Ordering::SeqCst) {
            1 => Some(StopReason::Cancelled),
            2 => Some(StopReason::TimedOut),
            3 => Some(StopReason::Shutdown),
            4 => Some(StopReason::LeaseLost),
            _ => None,
        }
    }

    pub fn progress(&self) -> f64 {
        f64::from_bits(self.progress.load(Ordering::Relaxed))
    }

    fn set_progress(&self, progress: f64) {
        self.progress.store(progress.to_bits(), Ordering::Relaxed);
    }
}

/// The runs this process is simulating, by id.
#[derive(Default)]
pub struct Registry {
    runs: Mutex<HashMap<String, Arc<RunControl>>>,
}

impl Registry {
    fn insert(&self, id: &str) -> Arc<RunControl> {
        let control = Arc::new(RunControl::new());
        self.runs
            .lock()
            .expect("registry lock")
            .insert(id.to_string(), control.clone());
        control
    }

    fn remove(&self, id: &str) {
        self.runs.lock().expect("registry lock").remove(id);
    }

    pub fn progress(&self, id: &str) -> Option<f64> {
        self.runs
            .lock()
            .expect("registry lock")
            .get(id)
            .map(|control| control.progress())
    }

    /// Asks a local run to stop as cancelled; a no-op for runs not simulating here.
    pub fn cancel(&self, id: &str) {
        if let Some(control) = self.runs.lock().expect("registry lock").get(id) {
            control.request_stop(StopReason::Cancelled);
        }
    }

    pub fn stop_all(&self, reason: StopReason) {
        for control in self.runs.lock().expect("registry lock").values() {
            control.request_stop(reason);
        }
    }

    pub fn len(&self) -> usize {
        self.runs.lock().expect("registry lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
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

/// One worker: claims and runs until the phase leaves `Running`.
pub async fn run_worker(service: Service, index: usize, mut phase: watch::Receiver<Phase>) {
    let lease = service.config().lease();
    loop {
        if *phase.borrow() != Phase::Running {
            break;
        }
        match queue::claim(service.store(), lease).await {
            Ok(Some(claim)) => {
                let span = info_span!("run", run_id = %claim.run_id, attempt = claim.attempt, worker = index);
                let started = Instant::now();
                execute(&service, claim).instrument(span).await;
                let counters = service.counters();
                counters.run_duration.observe(started.elapsed());
                counters
                    .busy_micros
                    .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
            }
            Ok(None) => {
                tokio::select! {
                    _ = service.work_available() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = phase.changed() => {}
                }
            }
            Err(error) => {
                warn!(worker = index, %error, "claiming a run failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// What the simulation thread hands back.
struct Simulated {
    result: Result<RunResult, String>,
    wall_time: Duration,
    encoded: Option<FinishedRun>,
}

/// Runs one claimed run to its end and stores the result (or hands the run back).
async fn execute(service: &Service, claim: Claim) {
    let control = service.running().insert(&claim.run_id);
    let events = service.events().clone();
    let running_event = |progress: f64| RunEvent {
        id: claim.run_id.clone(),
        status: RunStatus::Running,
        outcome: None,
        sim_time_s: progress * claim.duration_s,
        duration_s: claim.duration_s,
        progress,
    };
    events.publish(running_event(0.0));
    info!("run started");

    let scenario_json = claim.scenario_json.clone();
    let thread_control = control.clone();
    let thread_events = events.clone();
    let run_id = claim.run_id.clone();
    let time_limit = service.config().run_timeout();
    let duration_s = claim.duration_s;
    let span = tracing::Span::current();
    let simulation = tokio::task::spawn_blocking(move || {
        let _span = span.enter();
        lower_thread_priority();
        let started = Instant::now();
        let scenario = parse_scenario(&scenario_json);
        let result = match &scenario {
            Ok(scenario) => {
                let mut last_published = (0.0f64, Instant::now());
                rovlab_sim::run_with(scenario, &mut |progress| {
                    let fraction = if progress.duration_s > 0.0 {
                        (progress.sim_time_s / progress.duration_s).clamp(0.0, 1.0)
                    } else {
                        1.0
                    };
                    thread_control.set_progress(fraction);
                    if fraction - last_published.0 >= 0.01
                        || last_published.1.elapsed() >= PROGRESS_INTERVAL
                    {
                        last_published = (fraction, Instant::now());
                        thread_events.publish(RunEvent {
                            id: run_id.clone(),
                            status: RunStatus::Running,
                            outcome: None,
                            sim_time_s: progress.sim_time_s,
                            duration_s: progress.duration_s,
                            progress: fraction,
                        });
                    }
                    if started.elapsed() > time_limit {
                        thread_control.request_stop(StopReason::TimedOut);
                    }
                    thread_control.stop_reason().is_some()
                })
                .map_err(|error| format!("the stored scenario is invalid: {error}"))
            }
            Err(error) => Err(format!("the stored scenario is invalid: {error}")),
        };
        let wall_time = started.elapsed();
        // Encoding is CPU work too: do it here, not on the runtime.
        let encoded = result
            .as_ref()
            .ok()
            .zip(scenario.as_ref().ok())
            .map(|(result, scenario)| {
                encode_result(
                    scenario,
                    result,
                    thread_control.stop_reason(),
                    time_limit,
                    wall_time,
                    duration_s,
                )
            });
        Simulated {
            result,
            wall_time,
            encoded,
        }
    });

    let mut simulation = std::pin::pin!(simulation);
    let lease = service.config().lease();
    let mut renew = tokio::time::interval(lease / 3);
    renew.reset();
    let outcome = loop {
        tokio::select! {
            joined = &mut simulation => break joined,
            _ = renew.tick() => match queue::renew(service.store(), &claim, lease, control.progress()).await {
                Ok(Renewal::Renewed { cancel_requested: true }) => control.request_stop(StopReason::Cancelled),
                Ok(Renewal::Renewed { .. }) => {}
                Ok(Renewal::Lost) => control.request_stop(StopReason::LeaseLost),
                Err(error) => warn!(%error, "renewing a lease failed"),
            },
        }
    };

    let finished = match outcome {
        Ok(Simulated {
            encoded: Some(mut finished),
            wall_time,
            ..
        }) => {
            // The stop reason may have been set after the core finished a complete run.
            match control.stop_reason() {
                Some(StopReason::Shutdown) if finished.status != RunStatus::Done => None,
                Some(StopReason::LeaseLost) => {
                    warn!("lease lost: the result is discarded");
                    service.running().remove(&claim.run_id);
                    return;
                }
                _ => {
                    finished.wall_time_s = wall_time.as_secs_f64();
                    Some(finished)
                }
            }
        }
        Ok(Simulated {
            result, wall_time, ..
        }) => Some(failed(result.err().unwrap_or_default(), wall_time)),
        Err(join_error) => {
            let message = match join_error.try_into_panic() {
                Ok(payload) => payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into()),
                Err(error) => error.to_string(),
            };
            Some(failed(
                format!("the simulation panicked: {message}"),
                Duration::ZERO,
            ))
        }
    };

    match finished {
        None => match queue::release(service.store(), &claim).await {
            Ok(_) => info!("run handed back to the queue at shutdown"),
            Err(error) => {
                warn!(%error, "handing a run back failed; its lease will expire")
            }
        },
        Some(finished) => match queue::finish(service.store(), &claim, &finished).await {
            Ok(true) => {
                let counters = service.counters();
                let slot = RunStatus::ALL
                    .iter()
                    .position(|s| *s == finished.status)
                    .unwrap_or(3);
                counters.finished[slot].fetch_add(1, Ordering::Relaxed);
                counters
                    .wall_time_micros
                    .fetch_add((finished.wall_time_s * 1e6) as u64, Ordering::Relaxed);
                info!(
                    status = finished.status.as_str(),
                    wall_time_s = finished.wall_time_s,
                    "run ended"
                );
                events.publish(RunEvent {
                    outcome: finished.outcome,
                    status: finished.status,
                    progress: finished.progress,
                    sim_time_s: finished.progress * claim.duration_s,
                    ..running_event(finished.progress)
                });
            }
            Ok(false) => {
                warn!("the claim was no longer current: the result is discarded")
            }
            Err(error) => {
                warn!(%error, "storing a result failed; its lease will expire and it will rerun")
            }
        },
    }
    service.running().remove(&claim.run_id);
}

/// Simulations yield the CPU to the async runtime: with as many workers as cores, a submission
/// would otherwise wait for a time slice behind the simulations. On Linux the nice value is per
/// thread; elsewhere this does nothing.
fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls about the calling thread; no pointers are involved.
    unsafe {
        let thread = libc::gettid() as libc::id_t;
        if libc::getpriority(libc::PRIO_PROCESS, thread) < SIMULATION_NICE {
            libc::setpriority(libc::PRIO_PROCESS, thread, SIMULATION_NICE);
        }
    }
}

/// Nice value of simulation threads (0 is normal, 19 the lowest priority).
#[cfg(target_os = "linux")]
const SIMULATION_NICE: libc::c_int = 10;

fn failed(error: String, wall_time: Duration) -> FinishedRun {
    FinishedRun {
        status: RunStatus::Failed,
        outcome: None,
        outcome_time_s: None,
        error: Some(error),
        wall_time_s: wall_time.as_secs_f64(),
        progress: 0.0,
        metrics: Vec::new(),
        trace: None,
        series: Vec::new(),
    }
}

/// The channels that need not be stored: the derived ones of the run's channel set, which
/// [`derive_channels`](rovlab_sim::experiment::trace::derive_channels) rebuilds on read, to the bit
/// (a unit test of the core, `derived_channels_rebuild_every_preset_bit_for_bit`, holds it to that).
pub(crate) fn derivable_channels(scenario: &Scenario, trace: &Trace) -> Vec<String> {
    ChannelSet::for_scenario(scenario)
        .derived_names()
        .into_iter()
        .filter(|name| trace.column(name).is_some())
        .collect()
}

/// The stored form of a result: status, outcome, metric rows, the encoded trace and series.
fn encode_result(
    scenario: &Scenario,
    result: &RunResult,
    stop: Option<StopReason>,
    time_limit: Duration,
    wall_time: Duration,
    duration: f64,
) -> FinishedRun {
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
    let trace = encode_trace(
        &result.trace.columns,
        &result.trace.data,
        DEFAULT_CHUNK_ROWS,
        &derivable_channels(scenario, &result.trace),
    );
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
        trace: Some(trace),
        series,
    }
}
