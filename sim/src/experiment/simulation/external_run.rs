//! The closed loop of [`super`] driven step by step from outside: an external controller (issue 17)
//! is asked for an action at every control step. The loop is the built-in one, piece for piece
//! (sensing, the controller's step, logging, the stability rules, integration and payload events),
//! so a client that computes what a built-in controller computes gets the same trace.

use super::{
    Actuation, Augmented, CONTROLLER_TIMING_EVERY, ControlView, Outcome, Progress, Recording,
    RunResult, Simulation, THRUST_STATE, dynamics_out_of_range,
};
use crate::control::external::{ActionError, ActionKind, FORCE_LEN, check_action};
use crate::control::tracking_error;
use crate::error::SpecError;
use crate::experiment::scenario::{ControllerSpec, Scenario};
use crate::plant::dynamics::State;
use crate::plant::thrusters::{MAX_THRUSTERS, ThrustVector};

/// Values in one observation of a four-thruster vehicle (the Kaxan): one thrust per thruster ends it.
pub const OBSERVATION_LEN: usize = 42;
/// Values before the thrusts.
const OBSERVATION_HEAD: usize = OBSERVATION_LEN - 4;

/// What each value of an observation of a four-thruster vehicle is, in order (with N thrusters
/// it ends at `thrust_N`: [`observation_names`]). The pose, velocity and errors are what a
/// built-in controller sees: the estimate when an estimator runs, else the true state.
pub const OBSERVATION_NAMES: [&str; OBSERVATION_LEN] = [
    // Simulated time (s).
    "time",
    // η = [x y z φ θ ψ] (m, rad), eq. (1a).
    "x",
    "y",
    "z",
    "roll",
    "pitch",
    "yaw",
    // ν = [u v w p q r] (m/s, rad/s), eq. (1b).
    "u",
    "v",
    "w",
    "p",
    "q",
    "r",
    // η_t over {x, y, z, ψ} and its first two derivatives.
    "ref_x",
    "ref_y",
    "ref_z",
    "ref_psi",
    "ref_rate_x",
    "ref_rate_y",
    "ref_rate_z",
    "ref_rate_psi",
    "ref_accel_x",
    "ref_accel_y",
    "ref_accel_z",
    "ref_accel_psi",
    // η̃ (20a), yaw wrapped to (−π, π], and η̃̇ (20b).
    "error_x",
    "error_y",
    "error_z",
    "error_psi",
    "error_rate_x",
    "error_rate_y",
    "error_rate_z",
    "error_rate_psi",
    // ∫η̃ dt, integrated with the plant (see `ErrorIntegral`).
    "error_integral_x",
    "error_integral_y",
    "error_integral_z",
    "error_integral_psi",
    // Payloads held now.
    "payloads_held",
    // Thrust the motors gave over the previous step (N).
    "thrust_1",
    "thrust_2",
    "thrust_3",
    "thrust_4",
];

/// The observation's value names on a vehicle of `thrusters` thrusters.
pub fn observation_names(thrusters: usize) -> Vec<String> {
    OBSERVATION_NAMES[..OBSERVATION_HEAD]
        .iter()
        .map(|n| n.to_string())
        .chain((1..=thrusters).map(|i| format!("thrust_{i}")))
        .collect()
}

/// A run whose controller is a client: [`ExternalRun::observation`] is what to send it,
/// [`ExternalRun::act`] applies its answer and runs on to the next control step.
pub struct ExternalRun<'a> {
    simulation: Simulation<'a>,
    state: Augmented,
    k: usize,
    steps: usize,
    next_event: usize,
    unstable_onset: Option<f64>,
    ended: Option<Outcome>,
    started: f64,
    kind: ActionKind,
    awaiting: bool,
    observation: Vec<f64>,
    /// When the current observation was ready (stopwatch seconds), for `controller_seconds_*`.
    asked_at: f64,
    actions: usize,
    last_thrust: ThrustVector,
    thrusters: usize,
}

impl<'a> ExternalRun<'a> {
    /// Validates the scenario (its controller must be `external`) and runs to the first control
    /// step.
    pub fn new(scenario: &'a Scenario) -> Result<Self, SpecError> {
        scenario.validate()?;
        let ControllerSpec::External(settings) = &scenario.controller else {
            return Err(SpecError::new("controller.type", "must be external"));
        };
        let kind = settings.action;
        let mut simulation = Simulation::new(scenario, Recording::Trace)?;
        let started = simulation.stopwatch.seconds();
        let state = simulation.initial_state();
        let thrusters = scenario.vehicle.thrusters.count();
        let mut run = Self {
            simulation,
            state,
            k: 0,
            steps: scenario.steps(),
            next_event: 0,
            unstable_onset: None,
            ended: None,
            started,
            kind,
            awaiting: false,
            observation: vec![0.0; OBSERVATION_HEAD + thrusters],
            asked_at: started,
            actions: 0,
            last_thrust: ThrustVector::zeros(),
            thrusters,
        };
        run.pump();
        Ok(run)
    }

    /// What the action is (the scenario's `controller.action`).
    pub fn action_kind(&self) -> ActionKind {
        self.kind
    }

    /// Control steps of the whole run (actions asked for, if it runs to its end).
    pub fn control_steps(&self) -> usize {
        self.steps / self.simulation.period_steps + 1
    }

    /// The observation to answer, while the run waits for an action; `None` once it ended.
    pub fn observation(&self) -> Option<&[f64]> {
        self.awaiting.then_some(&self.observation[..])
    }

    pub fn is_finished(&self) -> bool {
        self.ended.is_some()
    }

    pub fn progress(&self) -> Progress {
        let sim = &self.simulation.scenario.simulation;
        Progress {
            sim_time_s: self.k as f64 * sim.step_s,
            duration_s: sim.duration_s,
        }
    }

    /// Applies the client's answer to the current observation and runs to the next control step
    /// (or the end). A refused action leaves the run waiting.
    pub fn act(&mut self, action: &[f64]) -> Result<(), ActionError> {
        if !self.awaiting {
            return Err(ActionError::NotAwaiting);
        }
        let action = check_action(self.kind, action, self.thrusters)?;
        if let Actuation::External(external) = &mut self.simulation.actuation {
            external.action = action;
        }
        if self.actions.is_multiple_of(CONTROLLER_TIMING_EVERY) {
            let seconds = self.simulation.stopwatch.seconds_since(self.asked_at);
            self.simulation.metrics.record_controller_call(seconds);
        }
        self.actions += 1;
        self.awaiting = false;
        self.complete_step();
        self.pump();
        Ok(())
    }

    /// Stops the run where it is (cancellation from either side, a timeout): it ends cancelled.
    pub fn stop(&mut self) {
        if self.ended.is_none() {
            let at_time_s = self.progress().sim_time_s;
            self.ended = Some(Outcome::Cancelled { at_time_s });
        }
        self.awaiting = false;
    }

    /// The result: trace, metrics and outcome, as a built-in run's.
    pub fn finish(mut self) -> RunResult {
        self.stop();
        let outcome = self.ended.expect("stopped above");
        self.simulation
            .result(outcome, self.unstable_onset, self.started)
    }

    /// Runs steps on the held action until a control step needs an action or the run ends.
    fn pump(&mut self) {
        while self.ended.is_none() {
            self.simulation.sense(self.k, &self.state);
            if self.k.is_multiple_of(self.simulation.period_steps) {
                self.observe();
                self.awaiting = true;
                self.asked_at = self.simulation.stopwatch.seconds();
                return;
            }
            self.complete_step();
        }
    }

    /// The rest of step `k` once the action is known, as in the built-in loop.
    fn complete_step(&mut self) {
        let dt = self.simulation.scenario.simulation.step_s;
        let (k, time) = (self.k, self.k as f64 * dt);
        let output = self.simulation.control_step(k, time, &self.state);
        self.last_thrust = output.command.thrust;
        self.simulation
            .record(k, time, &self.state, &output, k == self.steps);
        if self.unstable_onset.is_none() {
            self.unstable_onset = self
                .simulation
                .check_stability(time, &self.state, &output.error);
        }
        let stop_when_unstable = self.simulation.scenario.stability.stop_when_unstable;
        if k == self.steps || (self.unstable_onset.is_some() && stop_when_unstable) {
            self.ended = Some(Outcome::Completed);
            return;
        }
        self.simulation
            .advance(k, &mut self.state, &output, &mut self.next_event);
        self.k += 1;
        if !self.state.iter().all(|v| v.is_finite()) || dynamics_out_of_range(&self.state) {
            self.unstable_onset.get_or_insert(self.k as f64 * dt);
            self.ended = Some(Outcome::Completed);
        }
    }

    /// Fills the observation of step `k` (after sensing): what the controller would see.
    fn observe(&mut self) {
        let sim = &self.simulation;
        let time = self.k as f64 * sim.scenario.simulation.step_s;
        let plant: State = self.state.fixed_rows::<12>(0).into_owned();
        let seen = sim.estimate_view.unwrap_or_else(|| ControlView::of(&plant));
        let reference = sim.reference_at(time);
        let (error, error_rate) = tracking_error(&reference, &seen.pose, &seen.pose_rate);
        let thrust = if sim.thruster_dynamics.is_none() {
            self.last_thrust
        } else {
            self.state
                .fixed_rows::<MAX_THRUSTERS>(THRUST_STATE)
                .into_owned()
        };
        let o = &mut self.observation;
        o[0] = time;
        o[1..7].copy_from_slice(seen.pose.as_slice());
        o[7..13].copy_from_slice(seen.velocity.as_slice());
        o[13..17].copy_from_slice(reference.position.as_slice());
        o[17..21].copy_from_slice(reference.velocity.as_slice());
        o[21..25].copy_from_slice(reference.acceleration.as_slice());
        o[25..29].copy_from_slice(error.as_slice());
        o[29..33].copy_from_slice(error_rate.as_slice());
        for i in 0..FORCE_LEN {
            o[33 + i] = self.state[12 + i];
        }
        o[37] = sim.held.len() as f64;
        o[OBSERVATION_HEAD..].copy_from_slice(&thrust.as_slice()[..self.thrusters]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::external::ExternalSettings;
    use crate::control::pid::PidSettings;
    use crate::experiment::presets::{PICKUP_TIME_S, preset, preset_on};
    use crate::experiment::trace::{Trace, derive_channels};

    fn external(scenario: &Scenario, action: ActionKind) -> Scenario {
        let mut s = scenario.clone();
        s.controller = ControllerSpec::External(ExternalSettings {
            name: "PID (client)".into(),
            version: "test".into(),
            action,
        });
        s
    }

    /// Eq. (23) as a client computes it from an observation, in the built-in PID's order.
    fn pid_action(gains: &PidSettings, o: &[f64]) -> [f64; 4] {
        std::array::from_fn(|i| {
            gains.kp[i] * o[25 + i] + gains.ki[i] * o[33 + i] + gains.kd[i] * o[29 + i]
        })
    }

    fn drive(
        scenario: &Scenario,
        mut controller: impl FnMut(&[f64]) -> Vec<f64>,
    ) -> (RunResult, usize) {
        let mut run = ExternalRun::new(scenario).unwrap();
        let mut calls = 0;
        while let Some(observation) = run.observation() {
            let action = controller(observation);
            calls += 1;
            run.act(&action).unwrap();
        }
        assert!(run.is_finished());
        (run.finish(), calls)
    }

    fn assert_same_columns(a: &Trace, b: &Trace, what: &str) {
        let mut compared = 0;
        for (name, column) in a.columns.iter().zip(&a.data) {
            let Some(other) = b.column(name) else {
                continue;
            };
            assert_eq!(column.len(), other.len(), "{what}: {name}");
            let same = column
                .iter()
                .zip(other)
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{what}: {name} differs");
            compared += 1;
        }
        assert!(compared > 20, "{what}: only {compared} common columns");
    }

    fn pid_gains(scenario: &Scenario) -> PidSettings {
        match &scenario.controller {
            ControllerSpec::Pid(s) => s.clone(),
            _ => panic!("a PID scenario"),
        }
    }

    #[test]
    fn a_client_pid_reproduces_the_built_in_pid_bit_for_bit() {
        for name in ["paper", "paper-noise"] {
            let mut builtin = preset(name, Some("pid"), None).unwrap();
            builtin.control.period_s = Some(0.02);
            let gains = pid_gains(&builtin);
            let expected = crate::run(&builtin).unwrap();
            let (result, calls) = drive(&external(&builtin, ActionKind::Force), |o| {
                pid_action(&gains, o).to_vec()
            });
            assert_eq!(calls, builtin.steps() / 2 + 1, "{name}");
            assert_eq!(result.outcome, expected.outcome, "{name}");
            assert_same_columns(&result.trace, &expected.trace, name);
            for metric in ["rmse_x", "rmse_psi", "rms_thrust_1", "rms_thrust_rate_4"] {
                let (a, b) = (result.metrics.get(metric), expected.metrics.get(metric));
                assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits), "{name}: {metric}");
            }
            assert!(result.metrics.get("controller_seconds_mean").unwrap() > 0.0);
        }
    }

    #[test]
    fn a_client_pid_on_the_heavy_goes_through_its_allocation_and_roll_pitch_hold() {
        let mut builtin = preset_on("paper", Some("pid"), None, Some("bluerov2_heavy")).unwrap();
        builtin.simulation.duration_s = 3.0;
        builtin.payload_events.clear();
        let gains = pid_gains(&builtin);
        let expected = crate::run(&builtin).unwrap();
        let (result, _) = drive(&external(&builtin, ActionKind::Force), |o| {
            pid_action(&gains, o).to_vec()
        });
        assert_same_columns(&result.trace, &expected.trace, "heavy");
        assert!(result.trace.column("thrust_8").is_some());
    }

    #[test]
    fn heavy_thrust_actions_and_observations_have_eight_thrusts() {
        let mut s = external(
            &preset_on("paper", Some("pid"), None, Some("bluerov2_heavy")).unwrap(),
            ActionKind::Thrust,
        );
        s.simulation.duration_s = 0.1;
        s.payload_events.clear();
        let names = observation_names(8);
        assert_eq!(names.len(), OBSERVATION_LEN + 4);
        assert_eq!(names[OBSERVATION_LEN + 3], "thrust_8");
        assert_eq!(observation_names(4), OBSERVATION_NAMES.to_vec());
        let mut run = ExternalRun::new(&s).unwrap();
        assert!(matches!(
            run.act(&[1.0; 4]),
            Err(ActionError::WrongLength { expected: 8, .. })
        ));
        let thrust: Vec<f64> = (1..=8).map(f64::from).collect();
        run.act(&thrust).unwrap();
        let o = run.observation().unwrap();
        assert_eq!(o.len(), names.len());
        assert_eq!(o[OBSERVATION_LEN - 4..], thrust[..]);
    }

    #[test]
    fn zero_voltages_are_the_open_loop_run() {
        let mut open = preset("paper", Some("open_loop"), None).unwrap();
        open.simulation.duration_s = PICKUP_TIME_S + 5.0;
        let expected = crate::run(&open).unwrap();
        let (result, calls) = drive(&external(&open, ActionKind::Voltage), |_| vec![0.0; 4]);
        assert_eq!(calls, open.steps() + 1);
        assert_same_columns(&result.trace, &expected.trace, "open loop");
    }

    #[test]
    fn the_observation_holds_the_reference_the_payload_and_the_thrust() {
        let mut s = external(
            &preset("paper", Some("pid"), None).unwrap(),
            ActionKind::Thrust,
        );
        s.simulation.duration_s = PICKUP_TIME_S + 1.0;
        let reference = s.trajectory.build().unwrap();
        let mut run = ExternalRun::new(&s).unwrap();
        let mut step = 0;
        while let Some(o) = run.observation() {
            let time = step as f64 * s.simulation.step_s;
            assert_eq!(o[0], time);
            assert_eq!(o[13..17], *reference.sample(time).position.as_slice());
            let held = if time > PICKUP_TIME_S - 1e-9 {
                1.0
            } else {
                0.0
            };
            assert_eq!(o[37], held, "t = {time}");
            if step > 0 {
                // Constant 5 N in every thruster: what the previous step applied.
                assert_eq!(o[38..42], [5.0; 4], "t = {time}");
            }
            run.act(&[5.0; 4]).unwrap();
            step += 1;
        }
        let result = run.finish();
        // Constant thrust drifts away: unstable, but simulated to the end.
        assert!(matches!(result.outcome, Outcome::Unstable { .. }));
        assert_eq!(result.trace.len(), s.steps() + 1);
        assert!(
            result.trace.column("thrust_1").unwrap()[1..]
                .iter()
                .all(|t| *t == 5.0)
        );
    }

    #[test]
    fn bad_actions_are_refused_and_the_run_waits() {
        let mut s = external(&preset("paper", None, None).unwrap(), ActionKind::Force);
        s.simulation.duration_s = 1.0;
        s.payload_events.clear();
        let mut run = ExternalRun::new(&s).unwrap();
        assert!(matches!(
            run.act(&[1.0; 3]),
            Err(ActionError::WrongLength { got: 3, .. })
        ));
        assert!(matches!(
            run.act(&[1.0, 1.0, f64::NAN, 1.0]),
            Err(ActionError::NotFinite { index: 2, .. })
        ));
        assert_eq!(run.observation().unwrap()[0], 0.0);
        run.act(&[0.0; 4]).unwrap();
        assert_eq!(run.observation().unwrap()[0], s.simulation.step_s);
        run.stop();
        assert_eq!(run.act(&[0.0; 4]), Err(ActionError::NotAwaiting));
        let result = run.finish();
        assert_eq!(
            result.outcome,
            Outcome::Cancelled {
                at_time_s: s.simulation.step_s
            }
        );
        assert_eq!(result.trace.len(), 1);
    }

    #[test]
    fn external_scenarios_are_refused_by_the_batch_loop_and_checked() {
        let s = external(&preset("paper", None, None).unwrap(), ActionKind::Force);
        assert_eq!(crate::run(&s).unwrap_err().field, "controller");
        let mut per_stage = s.clone();
        per_stage.control.evaluation = crate::experiment::scenario::Evaluation::PerStage;
        assert_eq!(
            ExternalRun::new(&per_stage).err().unwrap().field,
            "control.evaluation"
        );
        let builtin = preset("paper", None, None).unwrap();
        assert_eq!(
            ExternalRun::new(&builtin).err().unwrap().field,
            "controller.type"
        );
        let json = serde_json::json!({"type": "external", "name": "mine", "action": "thrust"});
        let parsed: ControllerSpec = serde_json::from_value(json).unwrap();
        assert_eq!(parsed.label(), "mine");
    }

    #[test]
    fn derived_channels_of_external_runs_rebuild_bit_for_bit() {
        let base = preset("paper", Some("pid"), None).unwrap();
        for kind in [ActionKind::Force, ActionKind::Thrust, ActionKind::Voltage] {
            let mut s = external(&base, kind);
            s.simulation.duration_s = PICKUP_TIME_S + 2.0;
            let (result, _) = drive(&s, |o| match kind {
                ActionKind::Force => pid_action(&pid_gains(&base), o).to_vec(),
                ActionKind::Thrust => vec![10.0 * o[25], -4.0, 3.0, 60.0],
                ActionKind::Voltage => vec![2.0 * o[25], -0.5, 0.05, 9.0],
            });
            let full = result.trace;
            let mut stripped = full.clone();
            for name in crate::experiment::channels::ChannelSet::for_scenario(&s).derived_names() {
                let i = stripped.columns.iter().position(|c| *c == name).unwrap();
                stripped.columns.remove(i);
                stripped.data.remove(i);
            }
            derive_channels(&s, &mut stripped).unwrap();
            assert_eq!(stripped.columns, full.columns, "{kind:?}");
            for (name, (a, b)) in full
                .columns
                .iter()
                .zip(full.data.iter().zip(&stripped.data))
            {
                let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "{kind:?}: {name} differs");
            }
        }
    }
}
