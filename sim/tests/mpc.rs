//! MPC and adaptive MPC in closed loop: on the linear model (17) itself, where the answers are exact,
//! and on the paper's nonlinear scenario.

use nalgebra::{Vector4, Vector6};
use rovlab_sim::control::adaptive_mpc::{AdaptiveMpcSettings, ChangeDetection};
use rovlab_sim::control::linear_model::{LinearModel, StateVector};
use rovlab_sim::control::mpc::{
    MpcConstraints, MpcController, MpcSettings, OffsetFreeSettings, PredictionModel,
    ReferencePreview, thrust_range,
};
use rovlab_sim::control::{ControlInput, Controller, ControllerContext};
use rovlab_sim::estimation::kalman::DisturbanceModel;
use rovlab_sim::experiment::scenario::{ControllerSpec, Scenario};
use rovlab_sim::experiment::trace::Series;
use rovlab_sim::math::wrap_angle;
use rovlab_sim::plant::body::RigidBody;
use rovlab_sim::plant::payload::PayloadParams;
use rovlab_sim::plant::thrusters::{ThrusterParams, Thrusters};
use rovlab_sim::plant::vehicle::{Environment, VehicleParams};
use rovlab_sim::reference::{MinimumSnapSpec, TrajectorySpec, Waypoint};
use rovlab_sim::reference::{Reference, ReferenceSample};
use rovlab_sim::{Outcome, RunResult, experiment::presets};

const PLANT_STEP: f64 = 0.01;

fn kaxan() -> RigidBody {
    let env = Environment::default();
    RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
}

fn kaxan_with_sphere() -> RigidBody {
    let env = Environment::default();
    kaxan().with_payload(&PayloadParams::paper_sphere().contribution(&env), &env)
}

/// A step of the reference at `at` seconds to `target` [x y z ψ].
struct Step {
    at: f64,
    target: Vector4<f64>,
}

impl Reference for Step {
    fn sample(&self, time: f64) -> ReferenceSample {
        let position = if time >= self.at {
            self.target
        } else {
            Vector4::zeros()
        };
        ReferenceSample {
            position,
            ..ReferenceSample::default()
        }
    }
}

/// The linear model (17) as the plant, integrated exactly (ZOH over each plant step), with an extra
/// constant inertial force the controller does not know about. Returns the state at every step.
fn run_linear_plant(
    controller: &mut dyn Controller,
    plant: &LinearModel,
    extra_force: Vector4<f64>,
    reference: &dyn Reference,
    duration: f64,
) -> Vec<(f64, StateVector)> {
    let discrete = plant.discretise(PLANT_STEP);
    let mut x = StateVector::zeros();
    let mut applied = Vector4::zeros();
    let steps = (duration / PLANT_STEP).round() as usize;
    let mut history = Vec::with_capacity(steps + 1);
    for k in 0..=steps {
        let time = k as f64 * PLANT_STEP;
        history.push((time, x));
        let pose = Vector6::new(x[0], x[1], x[2], 0.0, 0.0, x[3]);
        let (s, c) = x[3].sin_cos();
        let velocity = Vector6::new(
            c * x[4] + s * x[5],
            -s * x[4] + c * x[5],
            x[6],
            0.0,
            0.0,
            x[7],
        );
        let pose_rate = Vector6::new(x[4], x[5], x[6], 0.0, 0.0, x[7]);
        let r = reference.sample(time);
        let error = Vector4::new(
            r.position[0] - x[0],
            r.position[1] - x[1],
            r.position[2] - x[2],
            wrap_angle(r.position[3] - x[3]),
        );
        let error_rate = r.velocity - Vector4::new(x[4], x[5], x[6], x[7]);
        let input = ControlInput {
            time,
            pose: &pose,
            velocity: &velocity,
            pose_rate,
            reference: r,
            error,
            error_rate,
            trajectory: reference,
            applied_force_inertial: applied,
            applied_body_force: nalgebra::Vector6::zeros(),
            plant_step: PLANT_STEP,
            stage: 0,
        };
        let force = controller.evaluate(&input, &[]);
        applied = force + extra_force;
        x = discrete.step(&x, &applied);
    }
    history
}

fn mpc(settings: &MpcSettings, duration: f64) -> MpcController {
    let body = kaxan();
    let thrusters = Thrusters::new(&ThrusterParams::kaxan());
    let context = ControllerContext {
        nominal_body: &body,
        plant_step: PLANT_STEP,
        duration,
        thrusters: &thrusters,
        stopwatch: rovlab_sim::stopwatch::Stopwatch::start(),
        dofs: rovlab_sim::control::allocation::ControlledDofs::XyzYaw,
        force_transform: rovlab_sim::control::ForceTransform::Transpose,
    };
    MpcController::new(settings, &context).unwrap()
}

#[test]
fn mpc_tracks_a_step_on_the_linear_model() {
    let target = Vector4::new(1.0, -1.0, 0.5, 0.5);
    let reference = Step { at: 1.0, target };
    let mut controller = mpc(&MpcSettings::default(), 40.0);
    let history = run_linear_plant(
        &mut controller,
        &LinearModel::from_body(&kaxan()),
        Vector4::zeros(),
        &reference,
        40.0,
    );
    let (_, last) = history.last().unwrap();
    let position = Vector4::new(last[0], last[1], last[2], last[3]);
    assert!(
        (position - target).abs().max() < 1e-3,
        "final position {position}"
    );
    // Well damped: no overshoot beyond 10 % on any axis.
    for (_, x) in &history {
        for i in 0..4 {
            assert!(x[i] / target[i] < 1.1, "overshoot on axis {i}: {}", x[i]);
        }
    }
    // Moves only at MPC samples: the force is held for 10 plant steps.
    let report = controller.report();
    let updates = report
        .metrics
        .iter()
        .find(|(n, _)| n == "mpc_updates")
        .unwrap()
        .1;
    assert_eq!(updates, 401.0);
}

#[test]
fn offset_free_mpc_removes_a_constant_heave_disturbance_with_the_nominal_model() {
    // The plant carries the sphere (its net weight ≈ 54 N pulls it down); the MPC predicts with the
    // bare vehicle and does not know about it.
    let plant = LinearModel::from_body(&kaxan_with_sphere());
    let target = Vector4::new(0.5, 0.0, 1.0, 0.0);
    let reference = Step { at: 1.0, target };
    let heave_error = |settings: &MpcSettings| {
        let mut controller = mpc(settings, 60.0);
        let history = run_linear_plant(&mut controller, &plant, Vector4::zeros(), &reference, 60.0);
        let (_, last) = history.last().unwrap();
        (last[2] - target[2], last[0] - target[0])
    };
    let (plain_heave, _) = heave_error(&MpcSettings::default());
    assert!(
        plain_heave > 0.05,
        "without estimation the net weight leaves an offset: {plain_heave}"
    );
    let offset_free = MpcSettings {
        offset_free: Some(OffsetFreeSettings::default()),
        ..MpcSettings::default()
    };
    let (heave, surge) = heave_error(&offset_free);
    assert!(
        heave.abs() < 1e-3 && surge.abs() < 1e-3,
        "offset-free: heave {heave}, surge {surge}"
    );
}

#[test]
fn matlabs_output_position_disturbance_model_does_not_remove_a_force_offset() {
    // Integrators on the measured positions (unit measurement noise, gain T_s): with all 8 states
    // measured and integrating positions the model cannot explain a constant force, so the heave
    // offset stays (here it even grows); see `kalman`. The input-force model removes it (above).
    let plant = LinearModel::from_body(&kaxan_with_sphere());
    let target = Vector4::new(0.0, 0.0, 1.0, 0.0);
    let matlab_like = OffsetFreeSettings {
        disturbance_model: DisturbanceModel::OutputPosition,
        measurement_noise_std: [1.0; 8],
        state_noise_std: 0.0,
        disturbance_noise_std: [0.1; 4],
    };
    let settings = MpcSettings {
        offset_free: Some(matlab_like),
        ..MpcSettings::default()
    };
    let mut controller = mpc(&settings, 60.0);
    let history = run_linear_plant(
        &mut controller,
        &plant,
        Vector4::zeros(),
        &Step { at: 1.0, target },
        60.0,
    );
    let (_, last) = history.last().unwrap();
    assert!(
        (last[2] - target[2]).abs() > 0.5,
        "heave offset {}",
        last[2] - target[2]
    );
}

#[test]
fn the_preview_from_the_next_sample_reacts_one_sample_before_the_preview_from_the_current_time() {
    // The 25-sample preview first reaches the step at 2.95 s from t = 0.5 s (r at t + 2.5 s) or
    // from t = 0.6 s (r at t + 2.4 s).
    let reference = Step {
        at: 2.95,
        target: Vector4::new(1.0, 0.0, 0.0, 0.0),
    };
    let surge_force_at = |preview: ReferencePreview, time: f64| {
        let mut controller = mpc(
            &MpcSettings {
                reference_preview: preview,
                ..MpcSettings::default()
            },
            2.0,
        );
        let plant = LinearModel::from_body(&kaxan());
        let history = run_linear_plant(&mut controller, &plant, Vector4::zeros(), &reference, 2.0);
        let k = (time / PLANT_STEP).round() as usize;
        // The surge velocity one plant step after `time` shows whether a force acted from `time`.
        history[k + 1].1[4]
    };
    assert_eq!(surge_force_at(ReferencePreview::FromNextSample, 0.4), 0.0);
    assert!(surge_force_at(ReferencePreview::FromNextSample, 0.5) > 0.0);
    assert_eq!(surge_force_at(ReferencePreview::FromCurrentTime, 0.5), 0.0);
    assert!(surge_force_at(ReferencePreview::FromCurrentTime, 0.6) > 0.0);
}

/// The paper scenario (Section 4) with another controller.
fn paper_with(controller: ControllerSpec, variant: &str) -> Scenario {
    let mut scenario = presets::preset("paper", Some("mpc"), Some(variant)).unwrap();
    scenario.controller = controller;
    scenario
}

fn metric(result: &RunResult, name: &str) -> f64 {
    result
        .metrics
        .get(name)
        .unwrap_or_else(|| panic!("no metric {name}"))
}

fn series<'a>(result: &'a RunResult, name: &str) -> &'a Series {
    result
        .series
        .iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no series {name}"))
}

#[test]
fn ampc_completes_the_paper_scenario_without_instability() {
    // (RMS bounds in m.) The authors' AMPC predicts from MATLAB's default estimator, which trusts
    // its model and restarts from the nominal state at 35 s: Table 1 prints RMS errors of
    // 0.40 m (x) and 0.29 m (z) for it.
    for (variant, settings, max_x, max_z) in [
        ("text", AdaptiveMpcSettings::default(), 0.15, 0.35),
        ("authors", AdaptiveMpcSettings::authors(), 0.6, 0.5),
    ] {
        let result = rovlab_sim::run(&paper_with(ControllerSpec::Ampc(settings), variant)).unwrap();
        assert_eq!(result.outcome, Outcome::Completed, "{variant}");
        assert!(metric(&result, "identification_count") >= 10.0, "{variant}");
        let (x, z) = (metric(&result, "rmse_x"), metric(&result, "rmse_z"));
        assert!(x < max_x && z < max_z, "{variant}: x {x}, z {z}");
    }
}

#[test]
fn ampc_identifies_the_heave_terms_of_the_rov_with_the_sphere_from_closed_loop_data() {
    let truth = LinearModel::from_body(&kaxan_with_sphere());
    let result = rovlab_sim::run(&paper_with(
        ControllerSpec::Ampc(AdaptiveMpcSettings::default()),
        "text",
    ))
    .unwrap();
    assert_eq!(metric(&result, "identification_rejections"), 0.0);
    for (name, expected) in [
        ("ident_a_zdot_zdot", truth.a[(6, 6)]),
        ("ident_b_zdot_Z", truth.b[(6, 2)]),
        ("ident_e_zdot", truth.e[6]),
    ] {
        let s = series(&result, name);
        let after: Vec<(f64, f64)> = s
            .time
            .iter()
            .zip(&s.values)
            .filter(|(t, _)| **t > 35.0)
            .map(|(t, v)| (*t, *v))
            .collect();
        assert!(after.len() >= 10, "{name}: {after:?}");
        // The first fit after the pickup (2.5 s of hovering and sinking) is within 1 %.
        let (t0, first) = after[0];
        assert!(
            (first / expected - 1.0).abs() < 0.01,
            "{name} at {t0}: {first} vs {expected}"
        );
        // Later fits mix in the roll/pitch and Coriolis effects of the manoeuvres: within 10 %.
        for (t, v) in &after {
            assert!(
                (v / expected - 1.0).abs() < 0.1,
                "{name} at {t}: {v} vs {expected}"
            );
        }
    }
}

#[test]
fn ampc_still_identifies_when_the_simulator_calls_it_once_per_controller_period() {
    let mut scenario = paper_with(ControllerSpec::Ampc(AdaptiveMpcSettings::default()), "text");
    scenario.control.period_s = Some(0.1);
    let result = rovlab_sim::run(&scenario).unwrap();
    assert_eq!(result.outcome, Outcome::Completed);
    assert!(metric(&result, "identification_count") >= 10.0);
}

#[test]
fn rls_flags_the_pickup_within_one_second_in_the_paper_scenario() {
    let settings = AdaptiveMpcSettings {
        change_detection: ChangeDetection::Rls,
        ..AdaptiveMpcSettings::default()
    };
    let result = rovlab_sim::run(&paper_with(ControllerSpec::Ampc(settings), "text")).unwrap();
    assert_eq!(result.outcome, Outcome::Completed);
    let alarms = &series(&result, "rls_alarm").time;
    assert_eq!(
        alarms.len(),
        1,
        "exactly one alarm, no false ones: {alarms:?}"
    );
    assert!(alarms[0] >= 35.0 && alarms[0] < 36.0, "{alarms:?}");
}

#[test]
fn offset_free_mpc_removes_the_steady_heave_offset_after_pickup_with_the_nominal_model() {
    // Hover at the origin and pick the sphere up at 5 s; the MPC predicts with the bare vehicle.
    let hover = |offset_free: Option<OffsetFreeSettings>| {
        let mut scenario = paper_with(
            ControllerSpec::Mpc(MpcSettings {
                offset_free,
                ..MpcSettings::default()
            }),
            "text",
        );
        scenario.trajectory = TrajectorySpec::MinimumSnap(MinimumSnapSpec {
            waypoints: [0.0, 40.0]
                .iter()
                .map(|&time_s| Waypoint {
                    time_s,
                    position: [0.0; 4],
                    stop: true,
                })
                .collect(),
        });
        scenario.payload_events[0].time_s = 5.0;
        scenario.simulation.duration_s = 40.0;
        let result = rovlab_sim::run(&scenario).unwrap();
        *result.trace.column("error_z").unwrap().last().unwrap()
    };
    let plain = hover(None);
    assert!(
        plain < -0.3,
        "the nominal MPC sinks under the net weight: {plain}"
    );
    let offset_free = hover(Some(OffsetFreeSettings::default()));
    assert!(offset_free.abs() < 0.01, "offset-free: {offset_free}");
}

#[test]
fn payload_aware_mpc_and_the_authors_models_complete_the_paper_scenario() {
    for model in [
        PredictionModel::PayloadAware,
        PredictionModel::AuthorsPayloadAware,
    ] {
        let settings = MpcSettings {
            prediction_model: model.clone(),
            ..MpcSettings::default()
        };
        let result = rovlab_sim::run(&paper_with(ControllerSpec::Mpc(settings), "text")).unwrap();
        assert_eq!(result.outcome, Outcome::Completed, "{model:?}");
        assert!(
            metric(&result, "rmse_z") < 0.2,
            "{model:?}: {}",
            metric(&result, "rmse_z")
        );
    }
}

#[test]
fn constrained_mpc_keeps_the_desired_thrust_in_the_box_at_every_mpc_sample() {
    let settings = MpcSettings {
        constraints: MpcConstraints {
            thrust_limits: true,
            ..MpcConstraints::default()
        },
        prediction_model: PredictionModel::PayloadAware,
        ..MpcSettings::default()
    };
    let scenario = paper_with(ControllerSpec::Mpc(settings), "text");
    let result = rovlab_sim::run(&scenario).unwrap();
    assert_eq!(result.outcome, Outcome::Completed);
    assert!(
        metric(&result, "mpc_qp_solved") > 0.0,
        "the box must bind somewhere in the run"
    );
    assert_eq!(metric(&result, "mpc_infeasible"), 0.0);
    let thrusters = Thrusters::new(&scenario.vehicle.thrusters);
    let (low, high) = thrust_range(&thrusters, 1.0);
    let time = result.trace.column("t").unwrap();
    for i in 0..4 {
        let desired = result
            .trace
            .column(&format!("desired_thrust_{}", i + 1))
            .unwrap();
        for (k, (t, f)) in time.iter().zip(desired).enumerate() {
            if k % 10 == 0 {
                let slack = 1e-4 * (1.0 + high[i].abs());
                assert!(
                    *f <= high[i] + slack && *f >= low[i] - slack,
                    "thruster {} at {t}: {f}",
                    i + 1
                );
            }
        }
    }
}

#[test]
fn the_mpc_computes_a_move_in_well_under_100_microseconds() {
    let result = rovlab_sim::run(&paper_with(
        ControllerSpec::Mpc(MpcSettings::default()),
        "text",
    ))
    .unwrap();
    assert_eq!(metric(&result, "mpc_updates"), 701.0);
    let median = metric(&result, "mpc_solve_seconds_median");
    assert!(median < 100e-6, "median {median} s");
}

#[test]
fn the_mpc_reports_its_computing_time_per_update_as_a_series() {
    let result = rovlab_sim::run(&paper_with(
        ControllerSpec::Mpc(MpcSettings::authors()),
        "authors",
    ))
    .unwrap();
    let solve = series(&result, "mpc_solve_seconds");
    assert_eq!(solve.time.len() as f64, metric(&result, "mpc_updates"));
    assert_eq!(solve.time.len(), solve.values.len());
    // One point per 0.1 s sample, from t = 0; both halves of the authors' run sample 35.0 s.
    assert_eq!(solve.time[0], 0.0);
    assert!((solve.time[1] - 0.1).abs() < 1e-9);
    assert!(solve.values.iter().all(|s| *s >= 0.0 && *s < 0.1));
}

#[test]
fn the_constant_input_start_holds_w_off_for_the_first_samples_after_a_restart() {
    // With the authors' identified model the constant input carries the sphere's net weight:
    // holding it off for the first samples after the pickup shows in heave only.
    let run = |start: Vec<f64>| {
        let settings = MpcSettings {
            constant_input_start: start,
            ..MpcSettings::authors()
        };
        rovlab_sim::run(&paper_with(ControllerSpec::Mpc(settings), "authors")).unwrap()
    };
    let (held, immediate) = (run(vec![0.0, 0.01]), run(Vec::new()));
    assert_ne!(metric(&held, "rmse_z"), metric(&immediate, "rmse_z"));
    assert!(
        (metric(&held, "rmse_x") - metric(&immediate, "rmse_x")).abs()
            < 0.01 * metric(&held, "rmse_x")
    );
}
