//! A scenario: everything one run needs, as data. Its JSON is what `rovlab-sim preset` prints and
//! what the service accepts; every field is explicit, so a stored scenario reruns exactly.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::control::adaptive_mpc::AdaptiveMpcSettings;
use crate::control::external::ExternalSettings;
use crate::control::mpc::MpcSettings;
use crate::control::pid::PidSettings;
use crate::control::sliding_mode::SlidingModeSettings;
use crate::error::{SpecError, check};
use crate::estimation::ekf::EstimatorSpec;
use crate::estimation::sensors::{SensorSpec, validate_sensors};
use crate::experiment::initial_state::InitialState;
use crate::plant::payload::PayloadParams;
use crate::plant::vehicle::{Environment, VehicleParams};
use crate::reference::TrajectorySpec;

pub use crate::control::ForceTransform;
pub use crate::control::RollPitchHold;
pub use crate::control::allocation::{AllocationSpec, ControlledDofs};
pub use crate::control::open_loop::OpenLoopSettings;

/// Longest simulated duration accepted (s): an hour at 100 Hz is 360 000 steps.
pub const MAX_DURATION_S: f64 = 3600.0;
/// Most plant steps one run may take.
pub const MAX_STEPS: f64 = 2.0e6;
/// Most payload events and payloads in one scenario.
pub const MAX_PAYLOAD_EVENTS: usize = 100;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub vehicle: VehicleParams,
    pub environment: Environment,
    /// Objects that payload events refer to by name.
    pub payloads: Vec<PayloadParams>,
    /// Pickups and releases, in time order.
    pub payload_events: Vec<PayloadEvent>,
    pub trajectory: TrajectorySpec,
    pub controller: ControllerSpec,
    pub control: ControlOptions,
    pub simulation: SimulationSettings,
    pub stability: StabilityCriteria,
    pub metrics: MetricsSettings,
    /// Key of every random stream of the run (sensor noise, current): same seed, same bits.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub seed: u64,
    /// Sensors sampling the plant; none: controllers see the true state.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensors: Vec<SensorSpec>,
    /// State estimator feeding the controllers: `none` (the true state) or `ekf`.
    #[serde(default, skip_serializing_if = "EstimatorSpec::is_none")]
    pub estimator: EstimatorSpec,
    /// State and payloads at t = 0; `null`: at rest at the origin, nothing held.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_state: Option<InitialState>,
}

fn is_zero(seed: &u64) -> bool {
    *seed == 0
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadEvent {
    /// When the event happens (s).
    pub time_s: f64,
    pub action: PayloadAction,
    /// Name of an entry of `payloads`.
    pub payload: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PayloadAction {
    Pickup,
    Release,
}

/// Which controller, with its gains, horizons and options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ControllerSpec {
    /// PID, eq. (23).
    Pid(PidSettings),
    /// MF-HOSMC, eqs. (24)-(26); `anti_windup: true` is MF-HOSMC-AW.
    MfHosmc(SlidingModeSettings),
    /// Linear MPC, eqs. (27)-(33).
    Mpc(MpcSettings),
    /// Adaptive MPC, Section 3.3.3.
    Ampc(AdaptiveMpcSettings),
    /// Fixed thruster voltages, no feedback (physics checks, identification experiments).
    OpenLoop(OpenLoopSettings),
    /// A controller in a client, asked for an action at every control step over the `Cosim`
    /// stream (issue 17); see [`crate::control::external`].
    External(ExternalSettings),
}

/// The control framework of Figure 3 around the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlOptions {
    /// Inertial → body force map: `transpose` (τ_d = Jᵀ·τ_η,d, correct for generalised forces, and the
    /// authors' code) or `inverse` (τ_d = J⁻¹·τ_η,d, as eq. (21) is printed).
    pub force_transform: ForceTransform,
    /// `zero_order_hold`: the controller runs at the step start and its force is held over the RK4
    /// step; `per_stage`: controller and thruster chain are evaluated at every RK4 stage, like a
    /// continuous-time Simulink diagram (the authors' runs).
    pub evaluation: Evaluation,
    /// Controller period (s), a multiple of the plant step; `null`: every plant step.
    pub period_s: Option<f64>,
    /// Reset the controller's internal states at every payload event (the authors' runs restarted
    /// their simulation at the pickup).
    pub reset_on_payload_event: bool,
    /// Controlled DOFs: `xyz_yaw` (the paper; roll and pitch passive) or `all` (roll and pitch
    /// held at zero by `roll_pitch_hold`, for a fully actuated vehicle).
    #[serde(default, skip_serializing_if = "ControlledDofs::is_paper")]
    pub dofs: ControlledDofs,
    /// Gains holding roll and pitch at zero with `dofs: all`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roll_pitch_hold: Option<RollPitchHold>,
    /// Thrust allocation: `auto` (T₄⁻¹ when square, else the pseudo-inverse), `direct`,
    /// `pseudo_inverse` or `qp`.
    #[serde(default, skip_serializing_if = "AllocationSpec::is_auto")]
    pub allocation: AllocationSpec,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Evaluation {
    ZeroOrderHold,
    PerStage,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulationSettings {
    /// Simulated duration (s); the run has duration/step + 1 samples.
    pub duration_s: f64,
    /// RK4 step (s), Section 4.3: 0.01.
    pub step_s: f64,
    /// Keep every n-th sample in the trace (metrics always use every step).
    pub trace_decimation: usize,
    /// How a payload event is simulated: `continuous` (the plant integrates through the event time)
    /// or `restart` (as the authors' two-part run: the step into the event time is not integrated, so
    /// the sample at the event equals the one before, and the controllers are reset).
    pub event_handling: EventHandling,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventHandling {
    Continuous,
    Restart,
}

/// When a run counts as unstable (the paper judged it by eye; these make it a rule).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StabilityCriteria {
    /// A position error beyond this (m) in x, y or z flags the run unstable: 1.5 m, three quarters
    /// of the paper's 2 m manoeuvre, is lost tracking rather than lag (its stable runs peak under
    /// 1.1 m, MPC on the nominal model while thruster 4 saturates; the unstable MF-HOSMC near 2 m).
    pub max_position_error_m: f64,
    /// A yaw error beyond this (rad) flags the run unstable (half the paper's 1 rad turn).
    pub max_yaw_error_rad: f64,
    /// |roll| or |pitch| beyond this (rad) flags the run unstable (T(η) is singular at 90°).
    pub max_tilt_rad: f64,
    /// Stop simulating once unstable (`false`: simulate to the end, metrics over the whole run).
    pub stop_when_unstable: bool,
}

/// What the metrics measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSettings {
    /// Thrust signal of the thrust metrics: `applied` (f(V), what the plant gets) or `desired`
    /// (f_t,d of eq. (22), clipped to `desired_thrust_limits_n`: what the authors logged).
    pub thrust_signal: ThrustSignal,
    /// [min, max] of the logged desired thrust per thruster (N); `null`: unclipped.
    pub desired_thrust_limits_n: Option<Vec<[f64; 2]>>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThrustSignal {
    Applied,
    Desired,
}

impl Default for ControlOptions {
    fn default() -> Self {
        Self {
            force_transform: ForceTransform::Transpose,
            evaluation: Evaluation::ZeroOrderHold,
            period_s: None,
            reset_on_payload_event: false,
            dofs: ControlledDofs::XyzYaw,
            roll_pitch_hold: None,
            allocation: AllocationSpec::Auto,
        }
    }
}

impl Default for SimulationSettings {
    fn default() -> Self {
        Self {
            duration_s: 70.0,
            step_s: 0.01,
            trace_decimation: 1,
            event_handling: EventHandling::Continuous,
        }
    }
}

impl Default for StabilityCriteria {
    fn default() -> Self {
        Self {
            max_position_error_m: 1.5,
            max_yaw_error_rad: 0.5,
            max_tilt_rad: 1.2,
            stop_when_unstable: false,
        }
    }
}

impl Default for MetricsSettings {
    fn default() -> Self {
        Self {
            thrust_signal: ThrustSignal::Applied,
            desired_thrust_limits_n: None,
        }
    }
}

impl ControllerSpec {
    /// Column label as in Table 1.
    pub fn label(&self) -> String {
        match self {
            ControllerSpec::Pid(_) => "PID".into(),
            ControllerSpec::MfHosmc(s) if s.anti_windup => "MF-HOSMC-AW".into(),
            ControllerSpec::MfHosmc(_) => "MF-HOSMC".into(),
            ControllerSpec::Mpc(_) => "MPC".into(),
            ControllerSpec::Ampc(_) => "AMPC".into(),
            ControllerSpec::OpenLoop(_) => "open loop".into(),
            ControllerSpec::External(s) => s.name.clone(),
        }
    }

    fn validate(&self) -> Result<(), SpecError> {
        match self {
            ControllerSpec::Pid(s) => s.validate(),
            ControllerSpec::MfHosmc(s) => s.validate(),
            ControllerSpec::Mpc(s) => s.validate(),
            ControllerSpec::Ampc(s) => s.validate(),
            ControllerSpec::OpenLoop(s) => s.validate(),
            ControllerSpec::External(s) => s.validate(),
        }
    }
}

impl Scenario {
    pub fn controller_label(&self) -> String {
        self.controller.label()
    }

    pub fn duration_s(&self) -> f64 {
        self.simulation.duration_s
    }

    /// Number of plant steps.
    pub fn steps(&self) -> usize {
        (self.simulation.duration_s / self.simulation.step_s).round() as usize
    }

    pub fn to_value(&self) -> Value {
        serde_json::to_value(self).expect("a scenario always serialises")
    }

    /// Every rule a scenario must satisfy; the error names the field (JSON path) and the rule.
    pub fn validate(&self) -> Result<(), SpecError> {
        self.environment
            .validate()
            .map_err(|e| e.within("environment"))?;
        self.vehicle.validate().map_err(|e| e.within("vehicle"))?;
        self.validate_simulation()?;
        self.validate_payloads()?;
        self.trajectory
            .validate()
            .map_err(|e| e.within("trajectory"))?;
        self.controller
            .validate()
            .map_err(|e| e.within("controller"))?;
        self.validate_control()?;
        self.validate_realism()?;
        let s = &self.stability;
        check::positive("stability.max_position_error_m", s.max_position_error_m)?;
        check::positive("stability.max_yaw_error_rad", s.max_yaw_error_rad)?;
        check::in_range("stability.max_tilt_rad", s.max_tilt_rad, 1e-3, 1.5)?;
        if let Some(limits) = &self.metrics.desired_thrust_limits_n {
            let n = self.vehicle.thrusters.count();
            if limits.len() != n {
                return Err(SpecError::new(
                    "metrics.desired_thrust_limits_n",
                    format!("must have one [min, max] per thruster ({n})"),
                ));
            }
            for (i, [lo, hi]) in limits.iter().enumerate() {
                let f = format!("metrics.desired_thrust_limits_n[{i}]");
                check::all_finite(&f, &[*lo, *hi])?;
                if lo > hi {
                    return Err(SpecError::new(f, "min must not exceed max"));
                }
            }
        }
        Ok(())
    }

    fn validate_simulation(&self) -> Result<(), SpecError> {
        let s = &self.simulation;
        check::in_range("simulation.step_s", s.step_s, 1e-5, 0.1)?;
        check::positive("simulation.duration_s", s.duration_s)?;
        if s.duration_s > MAX_DURATION_S {
            return Err(SpecError::new(
                "simulation.duration_s",
                format!("must be at most {MAX_DURATION_S} s"),
            ));
        }
        if s.duration_s / s.step_s > MAX_STEPS {
            return Err(SpecError::new(
                "simulation.step_s",
                format!("duration/step must be at most {MAX_STEPS} steps"),
            ));
        }
        if s.trace_decimation == 0 || s.trace_decimation > 10_000 {
            return Err(SpecError::new(
                "simulation.trace_decimation",
                "must be 1 to 10000",
            ));
        }
        Ok(())
    }

    fn validate_payloads(&self) -> Result<(), SpecError> {
        if self.payloads.len() > MAX_PAYLOAD_EVENTS {
            return Err(SpecError::new(
                "payloads",
                format!("at most {MAX_PAYLOAD_EVENTS} payloads"),
            ));
        }
        if self.payload_events.len() > MAX_PAYLOAD_EVENTS {
            return Err(SpecError::new(
                "payload_events",
                format!("at most {MAX_PAYLOAD_EVENTS} events"),
            ));
        }
        for (i, p) in self.payloads.iter().enumerate() {
            p.validate()
                .map_err(|e| e.within(&format!("payloads[{i}]")))?;
            if self.payloads[..i].iter().any(|q| q.name == p.name) {
                return Err(SpecError::new(
                    format!("payloads[{i}].name"),
                    "must be unique",
                ));
            }
        }
        let mut held: Vec<&str> = Vec::new();
        let mut last_time = f64::NEG_INFINITY;
        for (i, e) in self.payload_events.iter().enumerate() {
            let field = format!("payload_events[{i}]");
            check::finite(&format!("{field}.time_s"), e.time_s)?;
            if e.time_s <= 0.0 || e.time_s >= self.simulation.duration_s {
                return Err(SpecError::new(
                    format!("{field}.time_s"),
                    "must lie strictly inside the simulated duration",
                ));
            }
            if e.time_s < last_time {
                return Err(SpecError::new(
                    format!("{field}.time_s"),
                    "events must be in time order",
                ));
            }
            last_time = e.time_s;
            if !self.payloads.iter().any(|p| p.name == e.payload) {
                return Err(SpecError::new(
                    format!("{field}.payload"),
                    "must name an entry of payloads",
                ));
            }
            let holding = held.contains(&e.payload.as_str());
            match e.action {
                PayloadAction::Pickup if holding => {
                    return Err(SpecError::new(
                        format!("{field}.action"),
                        "cannot pick up a payload already held",
                    ));
                }
                PayloadAction::Release if !holding => {
                    return Err(SpecError::new(
                        format!("{field}.action"),
                        "cannot release a payload not held",
                    ));
                }
                PayloadAction::Pickup => held.push(&e.payload),
                PayloadAction::Release => held.retain(|n| *n != e.payload),
            }
        }
        Ok(())
    }

    /// Sensors, estimator and initial state (issue 12).
    fn validate_realism(&self) -> Result<(), SpecError> {
        let sim = &self.simulation;
        validate_sensors(&self.sensors, sim.step_s, sim.duration_s)?;
        self.estimator
            .validate()
            .map_err(|e| e.within("estimator"))?;
        if !self.estimator.is_none() {
            if self.sensors.is_empty() {
                return Err(SpecError::new(
                    "estimator",
                    "an estimator needs at least one entry in sensors",
                ));
            }
            if self.control.evaluation == Evaluation::PerStage {
                return Err(SpecError::new(
                    "control.evaluation",
                    "must be zero_order_hold when an estimator runs (estimates exist at plant steps only)",
                ));
            }
        }
        if let Some(initial) = &self.initial_state {
            let names: Vec<&str> = self.payloads.iter().map(|p| p.name.as_str()).collect();
            initial
                .validate(self.stability.max_tilt_rad, &names)
                .map_err(|e| e.within("initial_state"))?;
        }
        Ok(())
    }

    fn validate_control(&self) -> Result<(), SpecError> {
        self.validate_actuation()?;
        if matches!(self.controller, ControllerSpec::External(_))
            && self.control.evaluation == Evaluation::PerStage
        {
            return Err(SpecError::new(
                "control.evaluation",
                "must be zero_order_hold with an external controller (it answers once per control step)",
            ));
        }
        if let Some(period) = self.control.period_s {
            check::positive("control.period_s", period)?;
            let ratio = period / self.simulation.step_s;
            if (ratio - ratio.round()).abs() > 1e-6 || ratio.round() < 1.0 {
                return Err(SpecError::new(
                    "control.period_s",
                    "must be a whole multiple of simulation.step_s",
                ));
            }
            if period > self.simulation.duration_s {
                return Err(SpecError::new(
                    "control.period_s",
                    "must not exceed simulation.duration_s",
                ));
            }
        }
        Ok(())
    }
}

impl Scenario {
    /// Controlled DOFs, allocation and thruster counts agree with the vehicle.
    fn validate_actuation(&self) -> Result<(), SpecError> {
        let thrusters = &self.vehicle.thrusters;
        let n = thrusters.count();
        let control = &self.control;
        thrusters
            .check_rank(control.dofs.rows())
            .map_err(|e| e.within("vehicle.thrusters"))?;
        control
            .allocation
            .validate(n)
            .map_err(|e| e.within("control.allocation"))?;
        if control.allocation == AllocationSpec::Direct && control.dofs.rows().len() != n {
            return Err(SpecError::new(
                "control.allocation",
                format!("direct needs as many thrusters ({n}) as controlled DOFs"),
            ));
        }
        // The 6-DOF MPC and adaptive MPC control roll and pitch themselves.
        let own_roll_pitch = match &self.controller {
            ControllerSpec::Mpc(m) if control.dofs == ControlledDofs::All => {
                crate::control::mpc_6dof::validate_for_all_dofs(m)
                    .map_err(|e| e.within("controller"))?;
                true
            }
            ControllerSpec::Ampc(a) if control.dofs == ControlledDofs::All => {
                crate::control::adaptive_mpc_6dof::validate_for_all_dofs(a)
                    .map_err(|e| e.within("controller"))?;
                true
            }
            _ => false,
        };
        match (&control.dofs, &control.roll_pitch_hold) {
            (ControlledDofs::All, None) if !own_roll_pitch => {
                return Err(SpecError::new(
                    "control.roll_pitch_hold",
                    "is required when control.dofs is all (except with mpc and ampc, which control roll and pitch)",
                ));
            }
            (_, Some(hold)) => hold
                .validate()
                .map_err(|e| e.within("control.roll_pitch_hold"))?,
            _ => {}
        }
        if let ControllerSpec::OpenLoop(open_loop) = &self.controller
            && open_loop.voltages.len() != n
        {
            return Err(SpecError::new(
                "controller.voltages",
                format!("must have one entry per thruster ({n})"),
            ));
        }
        let four_thrusters = n == crate::plant::thrusters::THRUSTERS && control.dofs.is_paper();
        let constrained_mpc = match &self.controller {
            ControllerSpec::Mpc(m) => m.constraints.thrust_limits,
            ControllerSpec::Ampc(a) => a.mpc.constraints.thrust_limits,
            _ => false,
        };
        if constrained_mpc && !four_thrusters {
            return Err(SpecError::new(
                "controller.constraints.thrust_limits",
                "needs a four-thruster vehicle with the paper's DOFs (T₄⁻¹ maps the limits)",
            ));
        }
        Ok(())
    }
}

/// Parse and validate scenario JSON. Errors name the JSON path of the offending field.
pub fn parse_scenario(json: &str) -> Result<Scenario, SpecError> {
    let deserializer = &mut serde_json::Deserializer::from_str(json);
    let scenario: Scenario = serde_path_to_error::deserialize(deserializer).map_err(|error| {
        let error = path_error(error);
        match serde_json::from_str::<Value>(json) {
            Ok(value) => within_tagged(&value, error),
            Err(_) => error,
        }
    })?;
    scenario.validate()?;
    Ok(scenario)
}

/// [`parse_scenario`] for an already parsed JSON value.
pub fn scenario_from_value(value: Value) -> Result<Scenario, SpecError> {
    let scenario: Scenario = match serde_path_to_error::deserialize(&value) {
        Ok(scenario) => scenario,
        Err(error) => return Err(within_tagged(&value, path_error(error))),
    };
    scenario.validate()?;
    Ok(scenario)
}

/// serde reports any error inside an internally tagged enum at the enum (`controller: invalid
/// type ...`), because it buffers the object before it knows the variant. For the controller,
/// deserialize the tag first and then its variant with the path tracked, so the error names the
/// field (`controller.kp`).
fn within_tagged(scenario: &Value, error: SpecError) -> SpecError {
    if error.field != "controller" {
        return error;
    }
    let Some(Value::Object(controller)) = scenario.get("controller") else {
        return error;
    };
    let mut settings = controller.clone();
    let Some(Value::String(kind)) = settings.remove("type") else {
        return error;
    };
    let settings = Value::Object(settings);
    let inner = match kind.as_str() {
        "pid" => variant_error::<PidSettings>(settings),
        "mf_hosmc" => variant_error::<SlidingModeSettings>(settings),
        "mpc" => variant_error::<MpcSettings>(settings),
        "ampc" => variant_error::<AdaptiveMpcSettings>(settings),
        "open_loop" => variant_error::<OpenLoopSettings>(settings),
        "external" => variant_error::<ExternalSettings>(settings),
        _ => None,
    };
    inner.map_or(error, |inner| inner.within("controller"))
}

/// The error of deserializing `value` as `T`, naming the path inside it.
fn variant_error<T: serde::de::DeserializeOwned>(value: Value) -> Option<SpecError> {
    serde_path_to_error::deserialize::<_, T>(value)
        .err()
        .map(path_error)
}

fn path_error<E: std::fmt::Display>(error: serde_path_to_error::Error<E>) -> SpecError {
    let path = error.path().to_string();
    let parent = if path == "." { String::new() } else { path };
    let rule = error.inner().to_string();
    // serde reports a missing field at its parent ("missing field `x`"): name the field itself.
    let missing = rule
        .strip_prefix("missing field `")
        .and_then(|rest| rest.split('`').next());
    let field = match missing {
        Some(name) if parent.is_empty() => name.to_string(),
        Some(name) => format!("{parent}.{name}"),
        None => parent,
    };
    SpecError::new(field, rule)
}

/// RFC 7396 JSON merge patch: objects merge recursively, `null` deletes, anything else replaces.
pub fn merge_patch(target: &mut Value, patch: &Value) {
    match patch {
        Value::Object(entries) => {
            if !target.is_object() {
                *target = Value::Object(Default::default());
            }
            let object = target.as_object_mut().expect("made an object above");
            for (key, value) in entries {
                if value.is_null() {
                    object.remove(key);
                } else {
                    merge_patch(object.entry(key.clone()).or_insert(Value::Null), value);
                }
            }
        }
        other => *target = other.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_pid_with(patch: Value) -> Value {
        let mut value = serde_json::to_value(
            crate::experiment::presets::paper("pid", crate::experiment::presets::Variant::Text)
                .unwrap(),
        )
        .unwrap();
        merge_patch(&mut value, &patch);
        value
    }

    #[test]
    fn an_error_inside_the_controller_names_the_field() {
        let cases = [
            (
                serde_json::json!({"controller": {"kp": "lots"}}),
                "controller.kp",
            ),
            (
                serde_json::json!({"controller": {"kp": [1.0, 2.0, 3.0]}}),
                "controller.kp",
            ),
            (
                serde_json::json!({"controller": {"ki": [1.0, 2.0, 3.0, "x"]}}),
                "controller.ki[3]",
            ),
            (
                serde_json::json!({"controller": {"kd": null}}),
                "controller.kd",
            ),
            (
                serde_json::json!({"controller": {"gain": 1.0}}),
                "controller.gain",
            ),
            (
                serde_json::json!({"controller": {"type": "bang_bang"}}),
                "controller.type",
            ),
        ];
        for (patch, field) in cases {
            let value = paper_pid_with(patch.clone());
            let from_value = scenario_from_value(value.clone()).unwrap_err();
            assert_eq!(from_value.field, field, "{patch}: {from_value}");
            let from_text = parse_scenario(&value.to_string()).unwrap_err();
            assert_eq!(from_text.field, field, "{patch}: {from_text}");
        }
        let wrong_length = scenario_from_value(paper_pid_with(
            serde_json::json!({"controller": {"kp": [1.0, 2.0, 3.0]}}),
        ))
        .unwrap_err();
        assert!(wrong_length.rule.contains("length"), "{wrong_length}");
    }

    #[test]
    fn a_missing_controller_field_is_named_inside_the_controller() {
        let mut value = paper_pid_with(serde_json::json!({}));
        value["controller"].as_object_mut().unwrap().remove("kp");
        let error = scenario_from_value(value).unwrap_err();
        assert_eq!(error.field, "controller.kp", "{error}");
    }
}
