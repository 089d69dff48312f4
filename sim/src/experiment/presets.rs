//! Named scenarios: the paper's runs, as its text describes them (`text`) or as its authors'
//! published implementation ran them (`authors`). Every difference is an ordinary option of the
//! scenario; a variant is only a choice of values (see `docs/MODEL.md`).

use crate::control::adaptive_mpc::AdaptiveMpcSettings;
use crate::control::mpc::MpcSettings;
use crate::control::pid::PidSettings;
use crate::control::sliding_mode::SlidingModeSettings;
use crate::error::SpecError;
use crate::estimation::ekf::{EkfSettings, EstimatorSpec};
use crate::estimation::sensors::SensorSpec;
use crate::experiment::scenario::{
    ControlOptions, ControllerSpec, Evaluation, EventHandling, MetricsSettings, OpenLoopSettings,
    PayloadAction, PayloadEvent, Scenario, SimulationSettings, StabilityCriteria, ThrustSignal,
};
use crate::plant::payload::{InertiaTransfer, PayloadParams, PayloadShape};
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
    let variant = Variant::parse(variant)?;
    match name {
        "paper" => paper(controller.unwrap_or("pid"), variant),
        "paper-noise" => paper_noise(controller.unwrap_or("pid"), variant),
        _ => Err(SpecError::new(
            "preset",
            format!("unknown preset; known: {}", PRESETS.join(", ")),
        )),
    }
}

/// A suite of runs labelled by controller: `paper` is Table 1's five columns.
pub fn suite(name: &str, variant: Option<&str>) -> Result<Vec<(String, Scenario)>, SpecError> {
    if !PRESETS.contains(&name) {
        return Err(SpecError::new(
            "preset",
            format!("unknown preset; known: {}", PRESETS.join(", ")),
        ));
    }
    PAPER_CONTROLLERS
        .iter()
        .map(|c| {
            let s = preset(name, Some(c), variant)?;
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
            voltages: [0.0; 4],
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
    let fits = s.vehicle.thrusters.thrust_fit;
    let mut upper_fits = fits;
    upper_fits[2][3] = fits[0][3];
    upper_fits[3][3] = fits[0][3];
    let v = s.vehicle.thrusters.voltage_limit_v;
    s.metrics.desired_thrust_limits_n = Some(std::array::from_fn(|i| {
        [cubic(&fits[i], -v), cubic(&upper_fits[i], v)]
    }));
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
