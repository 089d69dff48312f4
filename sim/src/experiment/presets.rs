//! Named scenarios: the paper's runs, as its text describes them (`text`) or as its authors'
//! published implementation ran them (`authors`). Every difference is an ordinary option of the
//! scenario; a variant is only a choice of values (see `docs/MODEL.md`).

use crate::control::RollPitchHold;
use crate::control::adaptive_mpc::AdaptiveMpcSettings;
use crate::control::allocation::{AllocationSpec, ControlledDofs};
use crate::control::mpc::MpcSettings;
use crate::control::pid::PidSettings;
use crate::control::sliding_mode::SignIntegral;
use crate::control::sliding_mode::SlidingModeSettings;
use crate::control::system_id::ParameterCoupling;
use crate::error::SpecError;
use crate::estimation::ekf::{EkfSettings, EstimatorSpec};
use crate::estimation::sensors::SensorSpec;
use crate::experiment::scenario::{
    ControlOptions, ControllerSpec, Evaluation, EventHandling, MetricsSettings, OpenLoopSettings,
    PayloadAction, PayloadEvent, Scenario, SimulationSettings, StabilityCriteria, ThrustSignal,
};
use crate::plant::bluerov2;
use crate::plant::payload::{InertiaTransfer, PayloadParams, PayloadShape, SphereParams};
use crate::plant::thruster_dynamics::ThrusterDynamics;
use crate::plant::thrusters::cubic;
use crate::plant::vehicle::{Environment, VehicleParams};
use crate::reference::TrajectorySpec;

/// Controllers of Table 1, in its column order.
pub const PAPER_CONTROLLERS: [&str; 5] = ["pid", "mf_hosmc", "mf_hosmc_aw", "mpc", "ampc"];
/// Preset names.
pub const PRESETS: [&str; 2] = ["paper", "paper-noise"];
/// Seed of the `paper-noise` preset (the paper's year of submission and its month, 2016-11).
pub const PAPER_NOISE_SEED: u64 = 201_611;
/// Thruster time constant of the `paper-noise` preset (s): the 63 % rise time of the T200 thruster
/// model K(s) of the BlueROV2 Heavy benchmark (von Benzon et al. 2022, as ported in
/// ViktorNfa/bluerov2_dynamics), a T200-class figure. See docs/MODEL.md.
pub const PAPER_NOISE_THRUSTER_TAU_S: f64 = 0.02;
/// Vehicle presets: the paper's Kaxan and the BlueROV2 Heavy of von Benzon et al. (2022).
pub const VEHICLES: [&str; 2] = ["kaxan", "bluerov2_heavy"];
/// The Heavy's payload: a sphere of the paper's density whose net weight is this fraction of the
/// four vertical thrusters' upward thrust (4 × 30.4 N): one thruster's worth, 30.4 N.
pub const HEAVY_PAYLOAD_THRUST_FRACTION: f64 = 0.25;
/// Where the Heavy holds it (m, body z): under the frame (its height is 0.254 m), in line with the
/// centres of gravity and buoyancy as Section 2.3 assumes.
pub const HEAVY_PAYLOAD_DEPTH_M: f64 = 0.25;

/// Variants of the paper preset.
pub const VARIANTS: [&str; 2] = ["text", "authors"];

/// Time of the pickup of the sphere (s), Section 4.3.
pub const PICKUP_TIME_S: f64 = 35.0;

/// Offset (V) of the positive branch of thrusters 3-4's inverse fit (38k) in the authors' parameter
/// file; the text prints it rounded to −0.0763.
pub const AUTHORS_INVERSE_OFFSET_34_V: f64 = -0.07633;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// As the paper's text describes the runs, with its printed typos fixed.
    Text,
    /// As the authors' published MATLAB/Simulink implementation ran them.
    Authors,
}

impl Variant {
    pub fn parse(name: Option<&str>) -> Result<Self, SpecError> {
        match name.unwrap_or("text") {
            "" | "text" | "paper" => Ok(Variant::Text),
            "authors" => Ok(Variant::Authors),
            _ => Err(SpecError::new("variant", "must be one of: text, authors")),
        }
    }
}

/// A preset by name. `controller` defaults to `pid`.
pub fn preset(
    name: &str,
    controller: Option<&str>,
    variant: Option<&str>,
) -> Result<Scenario, SpecError> {
    preset_on(name, controller, variant, None)
}

/// A preset on a vehicle preset (`None` or `kaxan`: the paper's).
pub fn preset_on(
    name: &str,
    controller: Option<&str>,
    variant: Option<&str>,
    vehicle: Option<&str>,
) -> Result<Scenario, SpecError> {
    let parsed = Variant::parse(variant)?;
    let mut scenario = match name {
        "paper" => paper(controller.unwrap_or("pid"), parsed),
        "paper-noise" => paper_noise(controller.unwrap_or("pid"), parsed),
        _ => Err(SpecError::new(
            "preset",
            format!("unknown preset; known: {}", PRESETS.join(", ")),
        )),
    }?;
    match vehicle.unwrap_or("kaxan") {
        "kaxan" => {}
        "bluerov2_heavy" => {
            if parsed == Variant::Authors {
                return Err(SpecError::new(
                    "variant",
                    "authors is the Kaxan's implementation; use text with bluerov2_heavy",
                ));
            }
            on_heavy(&mut scenario, controller.unwrap_or("pid"))?;
        }
        _ => return Err(unknown_vehicle()),
    }
    Ok(scenario)
}

fn unknown_vehicle() -> SpecError {
    SpecError::new(
        "vehicle",
        format!("unknown vehicle; known: {}", VEHICLES.join(", ")),
    )
}

/// A vehicle preset's parameters with the environment it was identified in.
pub fn vehicle(name: &str) -> Result<(VehicleParams, Environment), SpecError> {
    match name {
        "kaxan" => {
            let environment = Environment::default();
            Ok((VehicleParams::kaxan(&environment), environment))
        }
        "bluerov2_heavy" => Ok((bluerov2::vehicle(), bluerov2::environment())),
        _ => Err(unknown_vehicle()),
    }
}

/// The paper's run moved to the BlueROV2 Heavy: its parameters and water, a payload it can lift,
/// all six DOFs controlled with a QP allocation, and gains tuned for it.
fn on_heavy(s: &mut Scenario, controller: &str) -> Result<(), SpecError> {
    let (vehicle, environment) = vehicle("bluerov2_heavy")?;
    let dynamics = s.vehicle.thrusters.dynamics;
    s.vehicle = vehicle;
    s.vehicle.thrusters.dynamics = dynamics;
    s.environment = environment;
    s.payloads = vec![heavy_sphere(&s.environment)];
    s.control.dofs = ControlledDofs::All;
    s.control.roll_pitch_hold = Some(HEAVY_ROLL_PITCH_HOLD);
    s.control.allocation = AllocationSpec::qp();
    s.controller = heavy_controller(controller)?;
    Ok(())
}

/// The paper's sphere material (1415 kg/m³) with the radius that gives a net weight of
/// [`HEAVY_PAYLOAD_THRUST_FRACTION`] of the vertical thrust.
pub fn heavy_sphere(environment: &Environment) -> PayloadParams {
    let density = SphereParams::paper().density_kg_m3;
    let vertical_thrust = 4.0 * 30.4;
    let net_weight = HEAVY_PAYLOAD_THRUST_FRACTION * vertical_thrust;
    let volume =
        net_weight / ((density - environment.water_density_kg_m3) * environment.gravity_m_s2);
    let radius_m = (volume * 3.0 / (4.0 * std::f64::consts::PI)).cbrt();
    PayloadParams {
        name: "sphere".into(),
        position_m: [0.0, 0.0, HEAVY_PAYLOAD_DEPTH_M],
        shape: PayloadShape::Sphere(SphereParams {
            radius_m,
            ..SphereParams::paper()
        }),
        ..PayloadParams::paper_sphere()
    }
}

/// Roll and pitch hold of the Heavy: ω ≈ 7 rad/s, ζ ≈ 0.8 on I_x + K_ṗ = 0.45 kg·m².
pub const HEAVY_ROLL_PITCH_HOLD: RollPitchHold = RollPitchHold {
    kp: [20.0, 20.0],
    kd: [5.0, 5.0],
};

/// The five controllers with gains for the Heavy (docs/MODEL.md lists them and why).
fn heavy_controller(name: &str) -> Result<ControllerSpec, SpecError> {
    let mut spec = paper_controller(name)?;
    match &mut spec {
        ControllerSpec::Pid(pid) => {
            pid.kp = HEAVY_PID_KP;
            pid.ki = HEAVY_PID_KI;
            pid.kd = HEAVY_PID_KD;
        }
        ControllerSpec::MfHosmc(smc) => {
            smc.k_tau = HEAVY_SMC_K_TAU;
            smc.ki = HEAVY_SMC_KI;
            smc.sign_integral = SignIntegral::Time;
        }
        ControllerSpec::OpenLoop(open_loop) => open_loop.voltages = vec![0.0; 8],
        ControllerSpec::Ampc(ampc) => ampc.parameter_coupling = ParameterCoupling::Diagonal,
        _ => {}
    }
    Ok(spec)
}

/// PID on the Heavy: K_p ≈ 15·M per DOF (M = 20, 21, 32 kg, 0.59 kg·m²: ω ≈ 3.9 rad/s, twice the
/// paper's on the Kaxan), K_d for ζ ≈ 0.5 (its damping is quadratic, small at tracking speeds),
/// K_i ≈ K_p/15. Halving K_p and K_d gives 1.5× the RMSE; the thrusters still have 5× margin.
pub const HEAVY_PID_KP: [f64; 4] = [300.0, 300.0, 450.0, 30.0];
pub const HEAVY_PID_KI: [f64; 4] = [20.0, 20.0, 40.0, 3.0];
pub const HEAVY_PID_KD: [f64; 4] = [80.0, 80.0, 120.0, 5.0];
/// MF-HOSMC on the Heavy: K_τ scaled from (41c) by the mass ratio; K_i,sm so that the clamped
/// sign integral (±1) can hold the 30.4 N payload (K_τ·K_i = 39 N in heave).
pub const HEAVY_SMC_K_TAU: [f64; 4] = [80.0, 80.0, 130.0, 3.0];
pub const HEAVY_SMC_KI: [f64; 4] = [0.3; 4];

/// A suite of runs labelled by controller: `paper` is Table 1's five columns.
pub fn suite(name: &str, variant: Option<&str>) -> Result<Vec<(String, Scenario)>, SpecError> {
    suite_on(name, variant, None)
}

/// [`suite`] on a vehicle preset.
pub fn suite_on(
    name: &str,
    variant: Option<&str>,
    vehicle: Option<&str>,
) -> Result<Vec<(String, Scenario)>, SpecError> {
    if !PRESETS.contains(&name) {
        return Err(SpecError::new(
            "preset",
            format!("unknown preset; known: {}", PRESETS.join(", ")),
        ));
    }
    PAPER_CONTROLLERS
        .iter()
        .map(|c| {
            let s = preset_on(name, Some(c), variant, vehicle)?;
            Ok((s.controller_label(), s))
        })
        .collect()
}

/// The run of Section 4: Kaxan, sphere picked up at 35 s, the 70 s minimum-snap trajectory.
pub fn paper(controller: &str, variant: Variant) -> Result<Scenario, SpecError> {
    let environment = Environment::default();
    let mut scenario = Scenario {
        vehicle: VehicleParams::kaxan(&environment),
        environment,
        payloads: vec![PayloadParams::paper_sphere()],
        payload_events: vec![PayloadEvent {
            time_s: PICKUP_TIME_S,
            action: PayloadAction::Pickup,
            payload: "sphere".into(),
        }],
        trajectory: TrajectorySpec::paper(),
        controller: paper_controller(controller)?,
        control: ControlOptions::default(),
        simulation: SimulationSettings::default(),
        stability: StabilityCriteria::default(),
        metrics: MetricsSettings::default(),
        seed: 0,
        sensors: Vec::new(),
        estimator: EstimatorSpec::None,
        initial_state: None,
    };
    if variant == Variant::Authors {
        apply_authors(&mut scenario);
    }
    Ok(scenario)
}

/// The paper's run on an "actual ROV" (issue 12): the realistic sensor suite of
/// [`SensorSpec::suite`], the EKF with its default tuning and its own copy of the thruster lag,
/// first-order thrusters with τ = [`PAPER_NOISE_THRUSTER_TAU_S`], and seed [`PAPER_NOISE_SEED`].
pub fn paper_noise(controller: &str, variant: Variant) -> Result<Scenario, SpecError> {
    let mut s = paper(controller, variant)?;
    if s.control.evaluation == Evaluation::PerStage {
        // An estimate exists at plant steps only.
        s.control.evaluation = Evaluation::ZeroOrderHold;
    }
    let tau = PAPER_NOISE_THRUSTER_TAU_S;
    s.vehicle.thrusters.dynamics = ThrusterDynamics::FirstOrder {
        time_constant_s: tau,
    };
    s.seed = PAPER_NOISE_SEED;
    s.sensors = SensorSpec::suite();
    s.estimator = EstimatorSpec::Ekf(Box::new(EkfSettings {
        thruster_time_constant_s: Some(tau),
        ..EkfSettings::default()
    }));
    Ok(s)
}

fn paper_controller(name: &str) -> Result<ControllerSpec, SpecError> {
    Ok(match name {
        "pid" => ControllerSpec::Pid(PidSettings::paper()),
        "mf_hosmc" => ControllerSpec::MfHosmc(SlidingModeSettings::paper(false)),
        "mf_hosmc_aw" => ControllerSpec::MfHosmc(SlidingModeSettings::paper(true)),
        "mpc" => ControllerSpec::Mpc(MpcSettings::default()),
        "ampc" => ControllerSpec::Ampc(AdaptiveMpcSettings::default()),
        "open_loop" => ControllerSpec::OpenLoop(OpenLoopSettings {
            voltages: vec![0.0; 4],
            schedule: None,
        }),
        _ => {
            return Err(SpecError::new(
                "controller",
                format!(
                    "unknown controller; known: {}, open_loop",
                    PAPER_CONTROLLERS.join(", ")
                ),
            ));
        }
    })
}

/// The authors' implementation, as issue 7 lists it: each line is an option documented in MODEL.md.
fn apply_authors(s: &mut Scenario) {
    // Continuous-time Simulink diagram: controllers and thrusters evaluated at every RK4 stage.
    s.control.evaluation = Evaluation::PerStage;
    // Two simulations, 0-34.99 s and 35-70 s: the step into the pickup is not integrated and all
    // controller states restart.
    s.simulation.event_handling = EventHandling::Restart;
    s.control.reset_on_payload_event = true;
    if let Some(PayloadShape::Sphere(sphere)) = s.payloads.first_mut().map(|p| &mut p.shape) {
        sphere.mass_override_kg = Some(20.0);
        sphere.own_inertia = false;
        sphere.inertia_transfer = InertiaTransfer::ZSquaredAllAxes;
        sphere.drag_radius_power = 3;
    }
    // Their parameter file (`kaxanData.m`, θ_540,2) has the positive branch of thrusters 3-4's
    // inverse fit (38k) with offset −0.07633 V; the text rounds it to −0.0763. The 3·10⁻⁵ V is
    // below PID's sensitivity except in the last printed digit of RMS df_t,1/dt, but it moves the
    // sign decisions of the bang-bang MF-HOSMC, whose whole column depends on it.
    for fit in &mut s.vehicle.thrusters.voltage_fit[2..] {
        fit.positive.offset = AUTHORS_INVERSE_OFFSET_34_V;
    }
    // MPC and AMPC: the MPC Toolbox object of their scripts (`uuvSimRun_mpc_fr.m`,
    // `uuvSimRun_ampc_fr.m`), see `MpcSettings::authors` and `AdaptiveMpcSettings::authors`.
    match &mut s.controller {
        ControllerSpec::Mpc(mpc) => *mpc = MpcSettings::authors(),
        ControllerSpec::Ampc(ampc) => *ampc = AdaptiveMpcSettings::authors(),
        _ => {}
    }
    if let ControllerSpec::Pid(pid) = &mut s.controller {
        pid.ki = [10.0, 5.0, 10.0, 10.0];
        pid.kd = [5.0, 10.0, 5.0, 5.0];
        pid.derivative_filter = Some(100.0);
    }
    // Table 1's thrust columns are the logged desired thrust, clipped by a saturation block: its
    // upper limits are the forward cubics at +5 V with thrusters 3-4's evaluated with the constant
    // term of 1-2 (102.1185 N), its lower limits the cubics at −5 V (−101.758 N for 3-4).
    s.metrics.thrust_signal = ThrustSignal::Desired;
    let fits = s.vehicle.thrusters.thrust_fit.clone();
    let mut upper_fits = fits.clone();
    upper_fits[2][3] = fits[0][3];
    upper_fits[3][3] = fits[0][3];
    let v = s.vehicle.thrusters.voltage_limit_v;
    s.metrics.desired_thrust_limits_n = Some(
        (0..fits.len())
            .map(|i| [cubic(&fits[i], -v), cubic(&upper_fits[i], v)])
            .collect(),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_paper_preset_is_valid_and_round_trips_through_json() {
        for name in PRESETS {
            for variant in VARIANTS {
                for c in PAPER_CONTROLLERS.iter().chain(&["open_loop"]) {
                    let s = preset(name, Some(c), Some(variant)).unwrap();
                    s.validate().unwrap();
                    let json = serde_json::to_string(&s).unwrap();
                    assert_eq!(
                        crate::parse_scenario(&json).unwrap(),
                        s,
                        "{name} {c} {variant}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_paper_preset_json_has_none_of_the_realism_fields() {
        let json = serde_json::to_value(preset("paper", Some("pid"), None).unwrap()).unwrap();
        for field in ["seed", "sensors", "estimator", "initial_state"] {
            assert!(json.get(field).is_none(), "{field}");
        }
        assert!(json["vehicle"]["thrusters"].get("dynamics").is_none());
        assert!(json["environment"].get("current").is_none());
        let noisy =
            serde_json::to_value(preset("paper-noise", Some("pid"), None).unwrap()).unwrap();
        assert_eq!(noisy["seed"], PAPER_NOISE_SEED);
        assert_eq!(noisy["estimator"]["type"], "ekf");
        assert_eq!(noisy["sensors"].as_array().unwrap().len(), 5);
    }

    #[test]
    fn the_authors_logged_thrust_limit_of_thrusters_3_and_4_is_102_1185_newtons() {
        let s = preset("paper", Some("pid"), Some("authors")).unwrap();
        let limits = s.metrics.desired_thrust_limits_n.unwrap();
        assert!((limits[2][1] - 102.1185).abs() < 1e-3, "{:?}", limits[2]);
    }

    #[test]
    fn the_authors_inverse_fit_of_thrusters_3_and_4_has_their_five_digit_offset() {
        let text = preset("paper", Some("pid"), None).unwrap();
        let authors = preset("paper", Some("pid"), Some("authors")).unwrap();
        for i in 2..4 {
            assert_eq!(
                text.vehicle.thrusters.voltage_fit[i].positive.offset,
                -0.0763
            );
            assert_eq!(
                authors.vehicle.thrusters.voltage_fit[i].positive.offset,
                AUTHORS_INVERSE_OFFSET_34_V
            );
        }
        // Only that branch differs.
        assert_eq!(
            text.vehicle.thrusters.voltage_fit[..2],
            authors.vehicle.thrusters.voltage_fit[..2]
        );
    }

    #[test]
    fn unknown_names_are_rejected_with_the_field() {
        assert_eq!(preset("nope", None, None).unwrap_err().field, "preset");
        assert_eq!(
            preset("paper", Some("lqr"), None).unwrap_err().field,
            "controller"
        );
        assert_eq!(
            preset("paper", None, Some("x")).unwrap_err().field,
            "variant"
        );
    }
}
