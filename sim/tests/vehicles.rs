//! Vehicles as data: the BlueROV2 Heavy preset's physics, every controller on it, a vehicle given
//! only by thruster positions and directions, and malformed vehicles refused with the field named.

use nalgebra::Vector6;
use rovlab_sim::control::allocation::{AllocationSpec, Allocator, ControlledDofs};
use rovlab_sim::experiment::presets::{self, PAPER_CONTROLLERS};
use rovlab_sim::experiment::scenario::scenario_from_value;
use rovlab_sim::experiment::scenario::{ControllerSpec, merge_patch};
use rovlab_sim::plant::thrusters::Thrusters;
use rovlab_sim::{Outcome, Scenario, parse_scenario, run};
use serde_json::{Value, json};

fn heavy(controller: &str) -> Scenario {
    presets::preset_on("paper", Some(controller), None, Some("bluerov2_heavy")).unwrap()
}

/// The Heavy with nothing to carry and fixed thruster inputs, for `duration` s.
fn heavy_open_loop(inputs: Vec<f64>, duration: f64) -> Scenario {
    let mut s = heavy("open_loop");
    s.payloads.clear();
    s.payload_events.clear();
    s.simulation.duration_s = duration;
    if let ControllerSpec::OpenLoop(o) = &mut s.controller {
        o.voltages = inputs;
    }
    s
}

fn last(result: &rovlab_sim::RunResult, channel: &str) -> f64 {
    *result.trace.column(channel).unwrap().last().unwrap()
}

#[test]
fn with_zero_thrust_the_heavy_sinks_at_the_terminal_velocity_of_its_damping() {
    let s = heavy_open_loop(vec![0.0; 8], 60.0);
    let result = run(&s).unwrap();
    // W − B = 13.5·9.82 − 1000·0.0134·9.82 = 0.982 N heavy; 33·w + 190·w² = W − B.
    let net = (13.5 - 1000.0 * 0.0134) * 9.82;
    let terminal = (-33.0 + (33.0f64.powi(2) + 4.0 * 190.0 * net).sqrt()) / (2.0 * 190.0);
    let w = last(&result, "w");
    assert!((w - terminal).abs() < 1e-6, "w {w} vs {terminal}");
    assert!((terminal - 0.02585).abs() < 1e-4);
    // Only heave: the CB is straight above the CG, nothing turns it or pushes it sideways.
    for channel in ["x", "y", "phi", "theta", "psi", "u", "v"] {
        assert!(last(&result, channel).abs() < 1e-12, "{channel} drifts");
    }
}

#[test]
fn a_pure_surge_demand_gives_no_sway_or_yaw_at_steady_state() {
    let s = heavy_open_loop(vec![0.0; 8], 40.0);
    let thrusters = Thrusters::new(&s.vehicle.thrusters);
    let mut allocator =
        Allocator::new(&AllocationSpec::Auto, &thrusters, ControlledDofs::All).unwrap();
    let surge = 20.0;
    let f = allocator
        .allocate(&Vector6::new(surge, 0.0, 0.0, 0.0, 0.0, 0.0))
        .thrust;
    let inputs: Vec<f64> = (0..8).map(|i| thrusters.voltage_for(i, f[i])).collect();
    let mut s = s;
    if let ControllerSpec::OpenLoop(o) = &mut s.controller {
        o.voltages = inputs;
    }
    let result = run(&s).unwrap();
    // 13.7·u + 141·u² = X.
    let terminal = (-13.7 + (13.7f64.powi(2) + 4.0 * 141.0 * surge).sqrt()) / (2.0 * 141.0);
    let u = last(&result, "u");
    assert!((u - terminal).abs() < 1e-3, "u {u} vs {terminal}");
    for channel in ["v", "r", "y", "psi"] {
        assert!(
            last(&result, channel).abs() < 1e-9,
            "{channel}: {}",
            last(&result, channel)
        );
    }
}

#[test]
fn every_controller_tracks_the_paper_trajectory_on_the_heavy_stably() {
    for c in PAPER_CONTROLLERS {
        let s = heavy(c);
        let result = run(&s).unwrap();
        assert_eq!(result.outcome, Outcome::Completed, "{c}");
        let m = &result.metrics;
        for dof in ["x", "y", "z"] {
            let rmse = m.get(&format!("rmse_{dof}")).unwrap();
            assert!(rmse < 0.75, "{c} rmse_{dof} {rmse}");
        }
        assert!(m.get("rmse_psi").unwrap() < 0.05, "{c}");
        for dof in ["phi", "theta"] {
            assert!(m.get(&format!("rmse_{dof}")).unwrap() < 0.1, "{c} {dof}");
        }
        assert!(m.get("rms_thrust_8").is_some() && m.get("rms_thrust_9").is_none());
        let names = &result.trace.columns;
        assert!(names.iter().any(|n| n == "input_8") && names.iter().any(|n| n == "thrust_8"));
        assert!(names.iter().any(|n| n == "error_theta"));
    }
}

#[test]
fn the_heavy_preset_round_trips_through_json() {
    for c in PAPER_CONTROLLERS {
        let s = heavy(c);
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(parse_scenario(&text).unwrap(), s, "{c}");
    }
}

/// The Heavy's paper PID run with its thruster block replaced.
fn with_thrusters(thrusters: Value) -> Result<Scenario, rovlab_sim::SpecError> {
    let mut value = heavy("pid").to_value();
    value["vehicle"]["thrusters"] = thrusters;
    scenario_from_value(value)
}

fn t200(n: usize) -> Value {
    let curve = json!({"type": "polynomial",
        "coefficients": [0.0, 8.9, 0.0, 176.0, 0.0, -404.1, 0.0, 389.9, 0.0, -140.3]});
    Value::Array(vec![curve; n])
}

#[test]
fn a_six_thruster_vehicle_given_only_by_positions_and_directions_runs() {
    let layout = json!([
        {"position_m": [0.0, 0.2, 0.0], "direction": [1.0, 0.0, 0.0]},
        {"position_m": [0.0, -0.2, 0.0], "direction": [1.0, 0.0, 0.0]},
        {"position_m": [0.2, 0.0, 0.0], "direction": [0.0, 1.0, 0.0]},
        {"position_m": [0.2, 0.0, 0.0], "direction": [0.0, 0.0, -1.0]},
        {"position_m": [-0.1, 0.17, 0.0], "direction": [0.0, 0.0, -1.0]},
        {"position_m": [-0.1, -0.17, 0.0], "direction": [0.0, 0.0, -1.0]}
    ]);
    let s = with_thrusters(json!({
        "layout": layout, "force_curve": t200(6), "voltage_limit_v": 1.0,
        "dead_band_v": 0.0, "inverse": "exact"
    }))
    .unwrap();
    let result = run(&s).unwrap();
    assert_eq!(result.outcome, Outcome::Completed);
    assert!(result.metrics.get("rmse_z").unwrap() < 0.3);
    assert!(result.metrics.get("rms_thrust_6").is_some());
    assert!(result.trace.columns.iter().any(|n| n == "thrust_6"));
}

#[test]
fn malformed_vehicles_are_refused_with_the_field_named() {
    // All four thrusters vertical and on one line: no surge, sway or yaw, rank 3 of 6.
    let collinear = json!([
        {"position_m": [0.1, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
        {"position_m": [0.2, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
        {"position_m": [0.3, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
        {"position_m": [0.4, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]}
    ]);
    let e = with_thrusters(json!({
        "layout": collinear, "force_curve": t200(4), "voltage_limit_v": 1.0,
        "dead_band_v": 0.0, "inverse": "exact"
    }))
    .unwrap_err();
    assert_eq!(e.field, "vehicle.thrusters.allocation", "{e}");
    assert!(e.rule.contains("rank"), "{e}");
    // The Kaxan's four thrusters cannot hold roll and pitch.
    let mut kaxan = presets::preset("paper", Some("pid"), None)
        .unwrap()
        .to_value();
    merge_patch(
        &mut kaxan,
        &json!({"control": {"dofs": "all", "roll_pitch_hold": {"kp": [1.0, 1.0], "kd": [1.0, 1.0]}}}),
    );
    let e = scenario_from_value(kaxan).unwrap_err();
    assert_eq!(e.field, "vehicle.thrusters.allocation", "{e}");
    let cases = [
        (json!({"vehicle": {"mass_kg": -13.5}}), "vehicle.mass_kg"),
        (
            json!({"vehicle": {"added_mass": [6.36, -30.0, 18.68, 0.189, 0.135, 0.222]}}),
            "vehicle.added_mass",
        ),
        (
            json!({"vehicle": {"thrusters": {"force_curve": null}}}),
            "vehicle.thrusters.thrust_fit",
        ),
        (
            json!({"vehicle": {"thrusters": {"layout": [{"position_m": [0.0, 0.0, 0.0], "direction": [0.0, 0.0, 0.0]}]}}}),
            "vehicle.thrusters.layout[0].direction",
        ),
        (
            json!({"control": {"roll_pitch_hold": null}}),
            "control.roll_pitch_hold",
        ),
        (
            json!({"control": {"allocation": {"type": "qp", "weights": [1.0], "residual_weight": 1e6, "moment_weight": 100.0, "max_iterations": 50}}}),
            "control.allocation.weights",
        ),
    ];
    for (patch, field) in cases {
        let mut value = heavy("pid").to_value();
        merge_patch(&mut value, &patch);
        let e = scenario_from_value(value).unwrap_err();
        assert_eq!(e.field, field, "{patch}: {e}");
    }
}

/// With `dofs: all` the MPC and the adaptive MPC predict with the 12-state model and hold roll and
/// pitch themselves: the Heavy stays level (φ, θ as close to 0 as under the PD hold), and the
/// adaptive MPC's identification cuts the nominal model's tracking error.
#[test]
fn the_6dof_mpc_and_ampc_track_the_paper_trajectory_on_the_heavy_with_roll_and_pitch_held() {
    let mpc = run(&heavy("mpc")).unwrap();
    let ampc = run(&heavy("ampc")).unwrap();
    for (name, result) in [("mpc", &mpc), ("ampc", &ampc)] {
        assert_eq!(result.outcome, Outcome::Completed, "{name}");
        let m = &result.metrics;
        let get = |k: &str| m.get(k).unwrap_or_else(|| panic!("{name} {k}"));
        assert!(
            get("rmse_phi") < 0.02,
            "{name} rmse_phi {}",
            get("rmse_phi")
        );
        assert!(
            get("rmse_theta") < 0.04,
            "{name} rmse_theta {}",
            get("rmse_theta")
        );
        assert!(
            get("max_abs_roll") < 0.1,
            "{name} max φ {}",
            get("max_abs_roll")
        );
        assert!(
            get("max_abs_pitch") < 0.2,
            "{name} max θ {}",
            get("max_abs_pitch")
        );
        assert!(
            get("rmse_psi") < 0.02,
            "{name} rmse_psi {}",
            get("rmse_psi")
        );
        assert_eq!(get("mpc_updates"), 701.0, "{name}");
    }
    let (m, a) = (&mpc.metrics, &ampc.metrics);
    for (dof, mpc_bound, ampc_bound) in [("x", 0.3, 0.15), ("y", 0.35, 0.15), ("z", 0.65, 0.3)] {
        let key = format!("rmse_{dof}");
        let (em, ea) = (m.get(&key).unwrap(), a.get(&key).unwrap());
        assert!(em < mpc_bound, "mpc {key} {em}");
        assert!(
            ea < ampc_bound && ea < 0.6 * em,
            "ampc {key} {ea} (mpc {em})"
        );
    }
    assert!(a.get("identification_count").unwrap() >= 3.0);
}

/// The 6-DOF MPC's roll and pitch forces replace the PD hold: removing the hold changes nothing.
#[test]
fn the_6dof_mpc_needs_no_roll_pitch_hold() {
    let with_hold = heavy("mpc");
    let mut without = with_hold.clone();
    without.control.roll_pitch_hold = None;
    without.simulation.duration_s = 40.0;
    let mut with_hold = with_hold;
    with_hold.simulation.duration_s = 40.0;
    let (a, b) = (run(&with_hold).unwrap(), run(&without).unwrap());
    assert_eq!(a.trace.column("theta"), b.trace.column("theta"));
    assert_eq!(a.metrics.get("rmse_z"), b.metrics.get("rmse_z"));
    // The PID has no roll/pitch law of its own: it still needs the hold.
    let mut pid = heavy("pid").to_value();
    merge_patch(&mut pid, &json!({"control": {"roll_pitch_hold": null}}));
    assert_eq!(
        scenario_from_value(pid).unwrap_err().field,
        "control.roll_pitch_hold"
    );
}

#[test]
fn settings_the_6dof_mpc_and_ampc_lack_are_refused_with_the_field_named() {
    let cases = [
        ("mpc", json!({"offset_free": {}}), "controller.offset_free"),
        (
            "mpc",
            json!({"constraints": {"thrust_limits": true}}),
            "controller.constraints",
        ),
        (
            "mpc",
            json!({"prediction_model": "authors_ss_rov"}),
            "controller.prediction_model",
        ),
        (
            "mpc",
            json!({"roll_pitch": {"output_weights": [-1.0, 1.0, 1.0, 1.0]}}),
            "controller.roll_pitch.output_weights[0]",
        ),
        (
            "ampc",
            json!({"change_detection": "rls"}),
            "controller.change_detection",
        ),
        (
            "ampc",
            json!({"mpc": {"estimator": {"matlab_default": {}}}}),
            "controller.mpc.estimator",
        ),
    ];
    for (controller, patch, field) in cases {
        let mut value = heavy(controller).to_value();
        merge_patch(&mut value, &json!({ "controller": patch }));
        let e = scenario_from_value(value).unwrap_err();
        assert_eq!(e.field, field, "{controller} {patch}: {e}");
    }
}
