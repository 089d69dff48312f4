//! The closed loop of Figure 3, integrated with RK4 (Section 4.3): reference → controller →
//! force transform (21) → allocation (22) → inverse fit, saturation → thrusters (18)-(19) → plant (5).

use nalgebra::{SVector, Vector3, Vector4, Vector6};

use crate::control::adaptive_mpc::AdaptiveMpcController;
use crate::control::adaptive_mpc_6dof::FullAdaptiveMpc;
use crate::control::allocation::{Allocator, ControlledDofs};
use crate::control::external::External;
use crate::control::mpc::MpcController;
use crate::control::mpc_6dof::FullMpcController;
use crate::control::open_loop::OpenLoop;
use crate::control::pid::Pid;
use crate::control::sliding_mode::SlidingMode;
use crate::control::{
    ControlInput, Controller, ControllerContext, PayloadChange, body_force_4dof, body_force_6dof,
    inertial_force, tracking_error,
};
use crate::error::SpecError;
use crate::estimation::ekf::{Ekf, EkfModel, EstimatorSpec, STATE_NAMES, estimation_error, nees};
use crate::estimation::sensors::{Measurement, Sensor};
use crate::experiment::channels::{ChannelSet, RowBlock, Sample};
use crate::experiment::metrics::{Metrics, MetricsAccumulator};
use crate::experiment::scenario::{
    ControllerSpec, Evaluation, EventHandling, PayloadAction, Scenario, ThrustSignal,
};
use crate::experiment::trace::{Series, Trace};
use crate::plant::body::RigidBody;
use crate::plant::current::CurrentProcess;
use crate::plant::dynamics::{self, Attitude, State};
use crate::plant::thruster_dynamics::ThrusterDynamics;
use crate::plant::thrusters::{MAX_THRUSTERS, ThrustCommand, ThrustVector, Thrusters};
use crate::reference::{Reference, ReferenceSample};
use crate::stopwatch::Stopwatch;

mod external_run;
pub use external_run::{ExternalRun, OBSERVATION_LEN, OBSERVATION_NAMES, observation_names};

/// Most continuous controller states the integrator carries.
pub const MAX_CONTROLLER_STATES: usize = 8;
/// Index of the first applied-thrust state (thruster dynamics) in the augmented state.
const THRUST_STATE: usize = 12 + MAX_CONTROLLER_STATES;
/// Plant state, controller states and the applied thrusts (up to [`MAX_THRUSTERS`]), integrated
/// together.
type Augmented = SVector<f64, { 12 + MAX_CONTROLLER_STATES + MAX_THRUSTERS }>;
/// Beyond this tilt T(η) of (3c) is numerically singular: the run cannot go on.
const HARD_TILT_LIMIT_RAD: f64 = 1.55;
/// One controller call in this many is timed for `controller_seconds_*`: reading the clock around
/// every call costs 5 % of a PID run, around every fourth still 1 %.
const CONTROLLER_TIMING_EVERY: usize = 16;
/// How often (in plant steps) progress is reported and cancellation asked.
const PROGRESS_EVERY_STEPS: usize = 100;

/// How a run ended. A diverged run is a result, not an error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    Completed,
    /// The state went non-finite or broke a stability criterion at `onset_time_s`.
    Unstable {
        onset_time_s: f64,
    },
    /// Stopped from outside (cancellation, a wall-time limit) at simulated time `at_time_s`.
    Cancelled {
        at_time_s: f64,
    },
}

impl Outcome {
    pub fn label(&self) -> &'static str {
        match self {
            Outcome::Completed => "completed",
            Outcome::Unstable { .. } => "unstable",
            Outcome::Cancelled { .. } => "cancelled",
        }
    }
}

/// Reported to the caller every 100 plant steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub sim_time_s: f64,
    pub duration_s: f64,
}

#[derive(Debug, Clone)]
pub struct RunResult {
    pub outcome: Outcome,
    pub metrics: Metrics,
    pub trace: Trace,
    pub series: Vec<Series>,
}

/// What a run keeps of its trace. Not part of the scenario: it changes what the caller gets back,
/// never what is simulated (the metrics are computed from every step either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Recording {
    /// Every logged row (every `simulation.trace_decimation`-th step and the last).
    #[default]
    Trace,
    /// Every logged row of the channels a store keeps: the derived ones ([`ChannelSet::derived`]:
    /// tracking errors, thrusts) are left out of the trace, for a caller that stores without them
    /// and rebuilds them on read ([`derive_channels`](crate::experiment::trace::derive_channels),
    /// to the bit). 12 of the paper vehicle's 42 values fewer per logged step, ~0.67 MB less held per run.
    StoredChannels,
    /// No trace rows at all (the columns are named, with no rows): for a caller that stores
    /// metrics only, which then neither writes ~40 values per step nor holds ~2 MB per run.
    MetricsOnly,
}

/// Run a scenario to its end.
pub fn run(scenario: &Scenario) -> Result<RunResult, SpecError> {
    run_with(scenario, &mut |_| false)
}

/// Run a scenario, asking `should_stop` every 100 steps (return `true` to cancel).
pub fn run_with(
    scenario: &Scenario,
    should_stop: &mut dyn FnMut(Progress) -> bool,
) -> Result<RunResult, SpecError> {
    run_recording(scenario, should_stop, Recording::Trace)
}

/// [`run_with`], keeping what `recording` says of the trace.
pub fn run_recording(
    scenario: &Scenario,
    should_stop: &mut dyn FnMut(Progress) -> bool,
    recording: Recording,
) -> Result<RunResult, SpecError> {
    scenario.validate()?;
    if matches!(scenario.controller, ControllerSpec::External(_)) {
        return Err(SpecError::new(
            "controller",
            "an external controller runs only with its client attached (the Cosim stream, or ExternalRun)",
        ));
    }
    let mut simulation = Simulation::new(scenario, recording)?;
    Ok(simulation.run(should_stop))
}

enum Actuation {
    Feedback(Box<dyn Controller>),
    Voltages(OpenLoop),
    /// Actions from a client, given step by step through [`ExternalRun`].
    External(External),
}

impl Actuation {
    /// The controller whose continuous states the integrator carries, if any.
    fn integrated(&self) -> Option<&dyn Controller> {
        match self {
            Actuation::Feedback(controller) => Some(controller.as_ref()),
            Actuation::External(external) => Some(&external.integral),
            Actuation::Voltages(_) => None,
        }
    }
}

/// What the controller sees of the plant: the truth, or the estimator's estimate.
#[derive(Clone, Copy)]
struct ControlView {
    pose: Vector6<f64>,
    velocity: Vector6<f64>,
    attitude: Attitude,
    pose_rate: Vector6<f64>,
}

impl ControlView {
    fn of(plant: &State) -> Self {
        let pose = dynamics::pose(plant);
        let velocity = dynamics::velocity(plant);
        let attitude = Attitude::new(&pose);
        let pose_rate = attitude.pose_rate(&velocity);
        Self {
            pose,
            velocity,
            attitude,
            pose_rate,
        }
    }
}

/// What one evaluation of the loop produced: logged at major steps, applied at every stage.
#[derive(Clone, Copy)]
struct LoopOutput {
    /// Attitude, reference and errors at the evaluated (time, state), reused by the derivative there.
    attitude: Attitude,
    reference: ReferenceSample,
    error: Vector4<f64>,
    /// The errors the controller saw (of the estimate when an estimator runs).
    control_error: Vector4<f64>,
    control_error_rate: Vector4<f64>,
    force_inertial: Vector4<f64>,
    /// [K_η, M_η] of the roll/pitch hold (zero unless all six DOFs are controlled).
    roll_pitch_force: [f64; 2],
    command: ThrustCommand,
    body_force: Vector6<f64>,
}

struct Simulation<'a> {
    scenario: &'a Scenario,
    current: Vector3<f64>,
    nominal_body: RigidBody,
    body: RigidBody,
    held: Vec<String>,
    thrusters: Thrusters,
    /// Body force → thrusters over the controlled DOFs (the paper's T₄⁻¹, or N > DOF).
    allocator: Allocator,
    reference: Box<dyn Reference>,
    actuation: Actuation,
    controller_states: usize,
    period_steps: usize,
    /// τ_η,d held between controller periods.
    held_force: Vector4<f64>,
    applied_force_inertial: Vector4<f64>,
    /// Body force applied over the last integrated step.
    last_body_force: Vector6<f64>,
    /// Major-step controller calls so far.
    major_calls: usize,
    /// The last reference sample: RK4's second and third stages share their time, and the fourth
    /// stage's t + dt is often bit for bit the next step's (k + 1)·dt.
    last_reference: std::cell::Cell<ReferenceSample>,
    /// The time of `last_reference` (apart, so a miss does not copy the sample out).
    last_reference_time: std::cell::Cell<f64>,
    /// Where the reference found the last sample (see [`Reference::sample_near`]).
    reference_hint: std::cell::Cell<usize>,
    metrics: MetricsAccumulator,
    stopwatch: Stopwatch,
    /// The trace's columns, written at each logged sample.
    channels: ChannelSet,
    recording: Recording,
    trace: Trace,
    /// Logged rows on their way to `trace`.
    pending_rows: RowBlock,
    /// Steady current plus its time-varying part, advanced once per step.
    current_process: CurrentProcess,
    thruster_dynamics: ThrusterDynamics,
    sensors: Vec<Sensor>,
    delivered: Vec<Measurement>,
    estimator: Option<Ekf>,
    /// The estimator's view of the plant at the current major step.
    estimate_view: Option<ControlView>,
    estimate: Option<State>,
    estimation: EstimationAccumulator,
}

impl<'a> Simulation<'a> {
    fn new(scenario: &'a Scenario, recording: Recording) -> Result<Self, SpecError> {
        let environment = &scenario.environment;
        let nominal_body = RigidBody::vehicle(&scenario.vehicle, environment);
        let thrusters = Thrusters::new(&scenario.vehicle.thrusters);
        let allocator = Allocator::new(
            &scenario.control.allocation,
            &thrusters,
            scenario.control.dofs,
        )
        .map_err(|e| e.within("control"))?;
        let stopwatch = Stopwatch::start();
        let reference = scenario
            .trajectory
            .build()
            .map_err(|e| e.within("trajectory"))?;
        let context = ControllerContext {
            nominal_body: &nominal_body,
            plant_step: scenario.simulation.step_s,
            duration: scenario.simulation.duration_s,
            thrusters: &thrusters,
            stopwatch,
            dofs: scenario.control.dofs,
            force_transform: scenario.control.force_transform,
        };
        let actuation =
            build_actuation(&scenario.controller, &context).map_err(|e| e.within("controller"))?;
        let controller_states = actuation
            .integrated()
            .map_or(0, |c| c.continuous_state_len());
        if controller_states > MAX_CONTROLLER_STATES {
            return Err(SpecError::new(
                "controller",
                "has more continuous states than the integrator carries",
            ));
        }
        let sensors =
            Sensor::build_all(&scenario.sensors, scenario.seed, scenario.simulation.step_s);
        let estimator = build_estimator(scenario, &sensors);
        let period_steps = scenario.control.period_s.map_or(1, |p| {
            (p / scenario.simulation.step_s).round().max(1.0) as usize
        });
        let steps = scenario.steps();
        let channels = match recording {
            Recording::StoredChannels => ChannelSet::for_scenario(scenario).without_derived(),
            Recording::Trace | Recording::MetricsOnly => ChannelSet::for_scenario(scenario),
        };
        Ok(Self {
            scenario,
            current: Vector3::from(environment.current_m_s),
            body: nominal_body.clone(),
            nominal_body,
            held: Vec::new(),
            thrusters,
            allocator,
            reference,
            actuation,
            controller_states,
            period_steps,
            held_force: Vector4::zeros(),
            applied_force_inertial: Vector4::zeros(),
            last_body_force: Vector6::zeros(),
            major_calls: 0,
            last_reference: std::cell::Cell::new(ReferenceSample::default()),
            last_reference_time: std::cell::Cell::new(f64::NAN),
            reference_hint: std::cell::Cell::new(0),
            metrics: MetricsAccumulator::new(scenario.simulation.step_s).for_vehicle(
                scenario.vehicle.thrusters.count(),
                scenario.control.dofs == ControlledDofs::All,
            ),
            stopwatch,
            trace: Trace::new(
                channels.names(),
                match recording {
                    Recording::Trace | Recording::StoredChannels => {
                        steps / scenario.simulation.trace_decimation + 2
                    }
                    Recording::MetricsOnly => 0,
                },
            ),
            recording,
            pending_rows: channels.row_block(),
            channels,
            current_process: CurrentProcess::new(
                environment.current_m_s,
                &environment.current,
                scenario.seed,
                scenario.simulation.step_s,
            ),
            thruster_dynamics: scenario.vehicle.thrusters.dynamics,
            sensors,
            delivered: Vec::new(),
            estimator,
            estimate_view: None,
            estimate: None,
            estimation: EstimationAccumulator::default(),
        })
    }

    fn run(&mut self, should_stop: &mut dyn FnMut(Progress) -> bool) -> RunResult {
        let started = self.stopwatch.seconds();
        let sim = &self.scenario.simulation;
        let (dt, steps) = (sim.step_s, self.scenario.steps());
        let mut state = self.initial_state();
        let mut next_event = 0;
        let mut unstable_onset: Option<f64> = None;
        let mut outcome = Outcome::Completed;
        let mut k = 0;
        loop {
            let time = k as f64 * dt;
            let output = self.major_step(k, time, &state);
            self.record(k, time, &state, &output, k == steps);
            if unstable_onset.is_none() {
                unstable_onset = self.check_stability(time, &state, &output.error);
            }
            if k == steps {
                break;
            }
            if k % PROGRESS_EVERY_STEPS == 0
                && should_stop(Progress {
                    sim_time_s: time,
                    duration_s: sim.duration_s,
                })
            {
                outcome = Outcome::Cancelled { at_time_s: time };
                break;
            }
            if unstable_onset.is_some() && self.scenario.stability.stop_when_unstable {
                break;
            }
            self.advance(k, &mut state, &output, &mut next_event);
            k += 1;
            if dynamics_out_of_range(&state) {
                unstable_onset.get_or_insert(k as f64 * dt);
                break;
            }
        }
        self.result(outcome, unstable_onset, started)
    }

    /// From step `k` to `k + 1`: the plant and controller states integrated (unless a restart
    /// event skips the step), the current advanced, and the payload events due applied.
    fn advance(
        &mut self,
        k: usize,
        state: &mut Augmented,
        output: &LoopOutput,
        next_event: &mut usize,
    ) {
        let sim = &self.scenario.simulation;
        let dt = sim.step_s;
        let (time, next_time) = (k as f64 * dt, (k + 1) as f64 * dt);
        let event_due = self.event_due(*next_event, next_time, dt);
        let skip_step = event_due && sim.event_handling == EventHandling::Restart;
        if !skip_step {
            self.integrate(time, dt, state, output);
            self.last_body_force = output.body_force;
        }
        self.current_process.advance();
        self.current = self.current_process.velocity();
        while self.event_due(*next_event, next_time, dt) {
            self.apply_event(*next_event, next_time, state);
            *next_event += 1;
        }
    }

    /// The state at t = 0, with the payloads held from the start.
    fn initial_state(&mut self) -> Augmented {
        let mut state = Augmented::zeros();
        if let Some(initial) = &self.scenario.initial_state {
            state.fixed_rows_mut::<12>(0).copy_from(&initial.state());
            if !initial.payloads.is_empty() {
                self.held = initial.payloads.clone();
                self.rebuild_bodies();
                self.notify_payload_change(0.0, true);
            }
        }
        state
    }

    /// The run's result once its loop ended with `outcome` (unstable if an onset was seen).
    fn result(
        &mut self,
        mut outcome: Outcome,
        unstable_onset: Option<f64>,
        started: f64,
    ) -> RunResult {
        if let Some(onset) = unstable_onset
            && outcome == Outcome::Completed
        {
            outcome = Outcome::Unstable {
                onset_time_s: onset,
            };
        }
        let mut metrics = self
            .metrics
            .finish(unstable_onset, self.stopwatch.seconds_since(started));
        if self.estimator.is_some() {
            metrics.values.extend(self.estimation.finish());
        }
        if !self.allocator.is_direct() {
            metrics.values.extend(self.allocator.report());
        }
        let mut series = Vec::new();
        if let Actuation::Feedback(controller) = &self.actuation {
            let report = controller.report();
            metrics.values.extend(report.metrics);
            series = report
                .series
                .into_iter()
                .map(|(name, points)| Series {
                    name,
                    time: points.iter().map(|p| p.0).collect(),
                    values: points.iter().map(|p| p.1).collect(),
                })
                .collect();
        }
        self.pending_rows.flush(&mut self.trace.data);
        RunResult {
            outcome,
            metrics,
            trace: std::mem::take(&mut self.trace),
            series,
        }
    }

    fn event_due(&self, index: usize, next_time: f64, dt: f64) -> bool {
        self.scenario
            .payload_events
            .get(index)
            .is_some_and(|e| e.time_s <= next_time + 0.5 * dt)
    }

    /// Pickup or release: the plant's body changes, controllers hear of it.
    fn apply_event(&mut self, index: usize, time: f64, state: &mut Augmented) {
        let event = &self.scenario.payload_events[index];
        match event.action {
            PayloadAction::Pickup => self.held.push(event.payload.clone()),
            PayloadAction::Release => self.held.retain(|n| *n != event.payload),
        }
        self.rebuild_bodies();
        let restart = self.scenario.simulation.event_handling == EventHandling::Restart;
        self.notify_payload_change(time, event.action == PayloadAction::Pickup);
        if let Actuation::Feedback(controller) = &mut self.actuation
            && (self.scenario.control.reset_on_payload_event || restart)
        {
            controller.reset();
            for i in 0..self.controller_states {
                state[12 + i] = 0.0;
            }
            self.held_force = Vector4::zeros();
        } else if let Actuation::External(_) = &self.actuation
            && (self.scenario.control.reset_on_payload_event || restart)
        {
            // The error integral offered to the client restarts like a PID's integral states.
            for i in 0..self.controller_states {
                state[12 + i] = 0.0;
            }
        }
    }

    /// The plant's body (and a payload-aware estimator's model) with the payloads now held.
    fn rebuild_bodies(&mut self) {
        let env = &self.scenario.environment;
        let with_held = |nominal: &RigidBody| {
            self.held.iter().fold(nominal.clone(), |body, name| {
                let payload = self
                    .scenario
                    .payloads
                    .iter()
                    .find(|p| &p.name == name)
                    .expect("validated name");
                body.with_payload(&payload.contribution(env), env)
            })
        };
        self.body = with_held(&self.nominal_body);
        if let (Some(ekf), EstimatorSpec::Ekf(settings)) =
            (&mut self.estimator, &self.scenario.estimator)
            && settings.payload_aware
        {
            let vehicle = settings.vehicle.as_ref().unwrap_or(&self.scenario.vehicle);
            ekf.set_body(with_held(&RigidBody::vehicle(vehicle, env)));
        }
    }

    fn notify_payload_change(&mut self, time: f64, pickup: bool) {
        if let Actuation::Feedback(controller) = &mut self.actuation {
            controller.on_payload_change(&PayloadChange {
                time,
                body: &self.body,
                nominal_body: &self.nominal_body,
                pickup,
            });
        }
    }

    /// The evaluation at the start of step `k`, which is logged. Sensors sample the truth first, the
    /// estimator fuses what they deliver, the controller acts on its estimate, and the estimator
    /// predicts the next step with the thrust commanded.
    fn major_step(&mut self, k: usize, time: f64, state: &Augmented) -> LoopOutput {
        self.sense(k, state);
        self.control_step(k, time, state)
    }

    /// Step `k`'s sensor samples, fused by the estimator (if any) into the controller's view.
    fn sense(&mut self, k: usize, state: &Augmented) {
        let plant: State = state.fixed_rows::<12>(0).into_owned();
        if !self.sensors.is_empty() {
            self.delivered.clear();
            for sensor in &mut self.sensors {
                sensor.sample(k, &plant);
                sensor.deliver(k, &mut self.delivered);
            }
        }
        if let Some(ekf) = &mut self.estimator {
            ekf.correct(&self.delivered);
            let estimate = *ekf.estimate();
            self.estimation.record(&plant, ekf);
            self.estimate = Some(estimate);
            self.estimate_view = Some(ControlView::of(&estimate));
        }
    }

    /// The controller's part of step `k` (after [`Self::sense`]): the loop evaluated, and the
    /// estimator's prediction with the thrust commanded.
    fn control_step(&mut self, k: usize, time: f64, state: &Augmented) -> LoopOutput {
        let update = k.is_multiple_of(self.period_steps);
        let output = self.evaluate(0, time, state, update);
        if let Some(ekf) = &mut self.estimator {
            ekf.predict(&output.command.thrust);
        }
        output
    }

    /// The thrust the motors give at `x`: the commanded one, or the plant's thrust state.
    fn applied_thrust(&self, x: &Augmented, command: &ThrustCommand) -> ThrustVector {
        if self.thruster_dynamics.is_none() {
            command.thrust
        } else {
            x.fixed_rows::<MAX_THRUSTERS>(THRUST_STATE).into_owned()
        }
    }

    /// One pass through the loop at (time, state). `update`: run the controller (else hold its force).
    fn evaluate(&mut self, stage: usize, time: f64, state: &Augmented, update: bool) -> LoopOutput {
        let plant: State = state.fixed_rows::<12>(0).into_owned();
        let truth = ControlView::of(&plant);
        // The truth, or (at a major step with an estimator) the estimate: copied only then.
        let estimate_view;
        let seen = match (stage, &self.estimate_view) {
            (0, Some(view)) => {
                estimate_view = *view;
                &estimate_view
            }
            _ => &truth,
        };
        if stage == 0 {
            if !self.thruster_dynamics.is_none() {
                let applied: ThrustVector =
                    state.fixed_rows::<MAX_THRUSTERS>(THRUST_STATE).into_owned();
                self.last_body_force = self.thrusters.generalised_force(&applied);
            }
            self.applied_force_inertial = inertial_force(
                self.scenario.control.force_transform,
                &seen.attitude,
                &self.last_body_force,
            );
        }
        let reference = self.reference_at(time);
        let (error, error_rate) = tracking_error(&reference, &truth.pose, &truth.pose_rate);
        let (control_error, control_error_rate) = if self.estimate_view.is_some() {
            tracking_error(&reference, &seen.pose, &seen.pose_rate)
        } else {
            (error, error_rate)
        };
        let force_inertial = match &mut self.actuation {
            Actuation::Voltages(_) => Vector4::zeros(),
            Actuation::External(external) => external.force_inertial(),
            Actuation::Feedback(controller) if update => {
                let input = ControlInput {
                    time,
                    pose: &seen.pose,
                    velocity: &seen.velocity,
                    pose_rate: seen.pose_rate,
                    reference,
                    error: control_error,
                    error_rate: control_error_rate,
                    trajectory: self.reference.as_ref(),
                    applied_force_inertial: self.applied_force_inertial,
                    applied_body_force: self.last_body_force,
                    plant_step: self.scenario.simulation.step_s,
                    stage,
                };
                let continuous = &state.as_slice()[12..12 + self.controller_states];
                // Every CONTROLLER_TIMING_EVERY-th major-step call is timed (per-stage calls are
                // the same work again).
                let timed = stage == 0 && self.major_calls.is_multiple_of(CONTROLLER_TIMING_EVERY);
                if stage == 0 {
                    self.major_calls += 1;
                }
                let started = timed.then(|| self.stopwatch.seconds());
                let force = controller.evaluate(&input, continuous);
                if let Some(started) = started {
                    self.metrics
                        .record_controller_call(self.stopwatch.seconds_since(started));
                }
                self.held_force = force;
                force
            }
            Actuation::Feedback(_) => self.held_force,
        };
        let own_roll_pitch = match &self.actuation {
            Actuation::Feedback(controller) => controller.roll_pitch_force(),
            _ => None,
        };
        let roll_pitch_force = match (own_roll_pitch, &self.scenario.control.roll_pitch_hold) {
            _ if self.scenario.control.dofs != ControlledDofs::All => [0.0; 2],
            (Some(force), _) => force,
            (None, Some(hold)) => hold.force(&seen.pose, &seen.pose_rate),
            (None, None) => [0.0; 2],
        };
        let direct = match &self.actuation {
            Actuation::Voltages(open_loop) => Some(open_loop.command_at(&self.thrusters, time)),
            Actuation::External(external) => external.direct_command(&self.thrusters),
            Actuation::Feedback(_) => None,
        };
        let command = match direct {
            Some(command) => command,
            None => self.allocate(&seen.attitude, &force_inertial, roll_pitch_force),
        };
        let body_force = self
            .thrusters
            .generalised_force(&self.applied_thrust(state, &command));
        LoopOutput {
            attitude: truth.attitude,
            reference,
            error,
            control_error,
            control_error_rate,
            force_inertial,
            roll_pitch_force,
            command,
            body_force,
        }
    }

    /// τ_η,d → τ_d (21) → thrusters: the paper's T₄⁻¹ (22), or the allocator over the controlled DOFs.
    fn allocate(
        &mut self,
        attitude: &Attitude,
        force_inertial: &Vector4<f64>,
        [roll, pitch]: [f64; 2],
    ) -> ThrustCommand {
        let transform = self.scenario.control.force_transform;
        if self.allocator.is_direct() {
            return self
                .thrusters
                .command(&body_force_4dof(transform, attitude, force_inertial));
        }
        let body = match self.scenario.control.dofs {
            ControlledDofs::XyzYaw => {
                let f = body_force_4dof(transform, attitude, force_inertial);
                Vector6::new(f[0], f[1], f[2], 0.0, 0.0, f[3])
            }
            ControlledDofs::All => {
                let f = force_inertial;
                let six = Vector6::new(f[0], f[1], f[2], roll, pitch, f[3]);
                body_force_6dof(transform, attitude, &six)
            }
        };
        let allocation = self.allocator.allocate(&body);
        self.thrusters.drive(&allocation.thrust)
    }

    fn reference_at(&self, time: f64) -> ReferenceSample {
        if self.last_reference_time.get() == time {
            return self.last_reference.get();
        }
        let mut hint = self.reference_hint.get();
        let sample = self.reference.sample_near(time, &mut hint);
        self.reference_hint.set(hint);
        self.last_reference.set(sample);
        self.last_reference_time.set(time);
        sample
    }

    /// One RK4 step of plant and controller states, `state` advanced in place. With zero-order
    /// hold the thrust of the major step is held; per stage, the loop is evaluated again at every
    /// stage.
    fn integrate(&mut self, time: f64, dt: f64, state: &mut Augmented, major: &LoopOutput) {
        let per_stage = self.scenario.control.evaluation == Evaluation::PerStage;
        // The classical RK4 of `dynamics::rk4_step`, element by element in its order, over the
        // entries that move only (the rest stay exactly zero): k₁…k₄ are folded into one sum
        // ((k₁ + 2k₂) + 2k₃) + k₄ as they come, and each stage's state built in place (`x`, which
        // ends as the step's result).
        let active = self.active_entries();
        let half = 0.5 * dt;
        let start = *state;
        let x = state;
        let mut d = Augmented::zeros();
        let mut sum = Augmented::zeros();
        for stage in 0..4 {
            let offset = [0.0, half, half, dt][stage];
            // The loop output was evaluated at this very (time, state) at stage 0, and at every
            // stage when evaluating per stage.
            let at_this_point = stage == 0 || per_stage;
            if stage > 0 && per_stage {
                let output = self.evaluate(stage, time + offset, x, true);
                self.augmented_derivative(stage, time + offset, x, &output, at_this_point, &mut d);
            } else {
                self.augmented_derivative(stage, time + offset, x, major, at_this_point, &mut d);
            }
            for range in active.clone() {
                rk4_fold(
                    stage,
                    [half, dt],
                    &start.as_slice()[range.clone()],
                    &d.as_slice()[range.clone()],
                    &mut sum.as_mut_slice()[range.clone()],
                    &mut x.as_mut_slice()[range],
                );
            }
        }
        if let Some(controller) = self.actuation.integrated() {
            let n = self.controller_states;
            controller.limit_state(&mut x.as_mut_slice()[12..12 + n]);
        }
    }

    fn augmented_derivative(
        &self,
        stage: usize,
        time: f64,
        x: &Augmented,
        output: &LoopOutput,
        at_this_point: bool,
        d: &mut Augmented,
    ) {
        let plant: State = x.fixed_rows::<12>(0).into_owned();
        let own_attitude;
        let attitude = if at_this_point {
            &output.attitude
        } else {
            own_attitude = Attitude::new(&dynamics::pose(&plant));
            &own_attitude
        };
        let body_force = if self.thruster_dynamics.is_none() {
            output.body_force
        } else {
            let applied: ThrustVector = x.fixed_rows::<MAX_THRUSTERS>(THRUST_STATE).into_owned();
            let rate = self.thruster_dynamics.thrust_rate(
                &output.command.thrust,
                &applied,
                self.scenario.simulation.step_s,
            );
            d.fixed_rows_mut::<MAX_THRUSTERS>(THRUST_STATE)
                .copy_from(&rate);
            self.thrusters.generalised_force(&applied)
        };
        let plant_rate =
            dynamics::state_derivative_at(&self.body, &self.current, &plant, &body_force, attitude);
        d.fixed_rows_mut::<12>(0).copy_from(&plant_rate);
        if let Some(controller) = self.actuation.integrated() {
            let n = self.controller_states;
            if n > 0 {
                // With an estimator the controller's states integrate what it saw at the step start.
                let (pose, velocity, pose_rate) = match &self.estimate_view {
                    Some(v) => (v.pose, v.velocity, v.pose_rate),
                    // η̇ = J(η)ν is the plant rate's first half, computed just above.
                    None => (
                        dynamics::pose(&plant),
                        dynamics::velocity(&plant),
                        plant_rate.fixed_rows::<6>(0).into_owned(),
                    ),
                };
                let (reference, error, error_rate) = if at_this_point {
                    (
                        output.reference,
                        output.control_error,
                        output.control_error_rate,
                    )
                } else {
                    let reference = self.reference_at(time);
                    let (error, error_rate) = tracking_error(&reference, &pose, &pose_rate);
                    (reference, error, error_rate)
                };
                let input = ControlInput {
                    time,
                    pose: &pose,
                    velocity: &velocity,
                    pose_rate,
                    reference,
                    error,
                    error_rate,
                    trajectory: self.reference.as_ref(),
                    applied_force_inertial: self.applied_force_inertial,
                    applied_body_force: self.last_body_force,
                    plant_step: self.scenario.simulation.step_s,
                    stage,
                };
                // The states and their rates in place (no copies through stack arrays); a rate the
                // controller leaves unset is zero.
                let rate = &mut d.as_mut_slice()[12..12 + n];
                rate.fill(0.0);
                controller.state_derivative(&input, &x.as_slice()[12..12 + n], rate);
            }
        }
    }

    /// The entries of the augmented state that move: the plant, the controller's continuous states
    /// and, with thruster dynamics, the thrust states. The others are zero throughout.
    fn active_entries(&self) -> [std::ops::Range<usize>; 2] {
        let thrust = if self.thruster_dynamics.is_none() {
            THRUST_STATE..THRUST_STATE
        } else {
            THRUST_STATE..THRUST_STATE + MAX_THRUSTERS
        };
        [0..12 + self.controller_states, thrust]
    }

    fn record(&mut self, k: usize, time: f64, state: &Augmented, output: &LoopOutput, last: bool) {
        let c = &output.command;
        let applied = self.applied_thrust(state, c);
        let thrust_signal = match self.scenario.metrics.thrust_signal {
            ThrustSignal::Applied => applied,
            ThrustSignal::Desired => match &self.scenario.metrics.desired_thrust_limits_n {
                Some(limits) => ThrustVector::from_fn(|i, _| match limits.get(i) {
                    Some([lo, hi]) => c.desired_thrust[i].clamp(*lo, *hi),
                    None => 0.0,
                }),
                None => c.desired_thrust,
            },
        };
        self.metrics.record(
            &output.error,
            &thrust_signal,
            &c.saturated,
            state[3],
            state[4],
        );
        let logged = k.is_multiple_of(self.scenario.simulation.trace_decimation) || last;
        if !logged || self.recording == Recording::MetricsOnly {
            return;
        }
        // The trace's `thrust_*` is what the motors gave (the thrust state under thruster dynamics).
        let sample = Sample {
            time,
            state: &state.as_slice()[0..12],
            reference: &output.reference,
            error: &output.error,
            force_inertial: &output.force_inertial,
            roll_pitch_force: &output.roll_pitch_force,
            command: c,
            thrust: &applied,
            payloads_held: self.held.len(),
            estimate: self.estimate.as_ref().map(|e| e.as_slice()),
        };
        self.channels
            .record(&sample, &mut self.pending_rows, &mut self.trace.data);
    }

    /// The first time a stability criterion is broken, if now.
    fn check_stability(&self, time: f64, state: &Augmented, error: &Vector4<f64>) -> Option<f64> {
        let s = &self.scenario.stability;
        let position = (0..3).any(|i| !(error[i].abs() <= s.max_position_error_m));
        let yaw = !(error[3].abs() <= s.max_yaw_error_rad);
        let tilt = !(state[3].abs() <= s.max_tilt_rad && state[4].abs() <= s.max_tilt_rad);
        (position || yaw || tilt).then_some(time)
    }
}

/// Stage `stage` of RK4 on a run of entries: its derivative `k` folded into `sum` (the weighted
/// sum ((k₁ + 2k₂) + 2k₃) + k₄ of `dynamics::rk4_step`, in its order) and the next stage's state
/// (or, after the fourth, the step's result) written to `x`. Whole-slice loops, so they vectorise.
fn rk4_fold(
    stage: usize,
    [half, dt]: [f64; 2],
    state: &[f64],
    k: &[f64],
    sum: &mut [f64],
    x: &mut [f64],
) {
    let entries = state.iter().zip(k).zip(sum.iter_mut()).zip(x.iter_mut());
    match stage {
        0 => entries.for_each(|(((s, k), sum), x)| {
            *sum = *k;
            *x = s + k * half;
        }),
        1 => entries.for_each(|(((s, k), sum), x)| {
            *sum += k * 2.0;
            *x = s + k * half;
        }),
        2 => entries.for_each(|(((s, k), sum), x)| {
            *sum += k * 2.0;
            *x = s + k * dt;
        }),
        _ => entries.for_each(|(((s, k), sum), x)| *x = s + (*sum + k) * (dt / 6.0)),
    }
}

/// A state the run cannot go on from: not finite, beyond 1e9 anywhere, or tilted past
/// [`HARD_TILT_LIMIT_RAD`]. One branch-free pass over the slice (nalgebra's iterator costs 7 % of a run).
fn dynamics_out_of_range(state: &Augmented) -> bool {
    let in_range = state
        .as_slice()
        .iter()
        .fold(true, |ok, v| ok & (v.abs() <= 1e9));
    !in_range || state[4].abs() > HARD_TILT_LIMIT_RAD
}

fn build_actuation(
    spec: &ControllerSpec,
    context: &ControllerContext,
) -> Result<Actuation, SpecError> {
    Ok(match spec {
        ControllerSpec::Pid(s) => Actuation::Feedback(Box::new(Pid::new(s))),
        ControllerSpec::MfHosmc(s) => Actuation::Feedback(Box::new(SlidingMode::new(s))),
        ControllerSpec::Mpc(s) if context.dofs == ControlledDofs::All => {
            Actuation::Feedback(Box::new(FullMpcController::new(s, context)?))
        }
        ControllerSpec::Mpc(s) => Actuation::Feedback(Box::new(MpcController::new(s, context)?)),
        ControllerSpec::Ampc(s) if context.dofs == ControlledDofs::All => {
            Actuation::Feedback(Box::new(FullAdaptiveMpc::new(s, context)?))
        }
        ControllerSpec::Ampc(s) => {
            Actuation::Feedback(Box::new(AdaptiveMpcController::new(s, context)?))
        }
        ControllerSpec::OpenLoop(s) => Actuation::Voltages(OpenLoop::new(s)),
        ControllerSpec::External(s) => Actuation::External(External::new(s)),
    })
}

/// The scenario's estimator, starting from the true initial state.
fn build_estimator(scenario: &Scenario, sensors: &[Sensor]) -> Option<Ekf> {
    let EstimatorSpec::Ekf(settings) = &scenario.estimator else {
        return None;
    };
    let env = &scenario.environment;
    let vehicle = settings.vehicle.as_ref().unwrap_or(&scenario.vehicle);
    let model = EkfModel {
        body: RigidBody::vehicle(vehicle, env),
        thrusters: Thrusters::new(&vehicle.thrusters),
        current: Vector3::from(env.current_m_s),
    };
    let initial = scenario
        .initial_state
        .as_ref()
        .map_or_else(State::zeros, |s| s.state());
    let max_delay = sensors.iter().map(Sensor::delay_steps).max().unwrap_or(0);
    Some(Ekf::new(
        settings,
        model,
        initial,
        scenario.simulation.step_s,
        max_delay,
    ))
}

/// RMS estimation error per state and mean NEES, over every major step.
#[derive(Default)]
struct EstimationAccumulator {
    samples: usize,
    error_squares: [f64; 12],
    nees_sum: f64,
    nees_samples: usize,
}

/// The mean NEES samples every this many plant steps.
const NEES_EVERY: usize = 10;

impl EstimationAccumulator {
    /// The filter's error at this step; its covariance is asked for (brought forward) only when
    /// a NEES sample is due.
    fn record(&mut self, truth: &State, ekf: &mut Ekf) {
        let e = estimation_error(truth, ekf.estimate());
        self.samples += 1;
        for i in 0..12 {
            self.error_squares[i] += e[i] * e[i];
        }
        // NEES needs a Cholesky factorisation: every NEES_EVERY-th step is enough for a mean.
        if (self.samples - 1).is_multiple_of(NEES_EVERY) {
            self.nees_sum += nees(&e, ekf.covariance());
            self.nees_samples += 1;
        }
    }

    fn finish(&self) -> Vec<(String, f64)> {
        let n = self.samples.max(1) as f64;
        let mut values: Vec<(String, f64)> = STATE_NAMES
            .iter()
            .zip(self.error_squares)
            .map(|(name, sq)| (format!("rmse_est_{name}"), (sq / n).sqrt()))
            .collect();
        values.push((
            "nees_mean".into(),
            self.nees_sum / self.nees_samples.max(1) as f64,
        ));
        values
    }
}
