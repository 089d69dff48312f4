//! Closed-loop properties of the simulator on whole scenarios.

use rovlab_sim::experiment::channels::ChannelSet;
use rovlab_sim::experiment::presets::{self, PICKUP_TIME_S};
use rovlab_sim::experiment::scenario::{ControllerSpec, EventHandling, Scenario};
use rovlab_sim::experiment::trace::derive_channels;
use rovlab_sim::reference::{MinimumSnapSpec, TrajectorySpec, Waypoint};
use rovlab_sim::{Outcome, Recording, parse_scenario, run, run_recording, run_with};

fn paper(controller: &str) -> Scenario {
    presets::preset("paper", Some(controller), None).unwrap()
}

/// The paper's set-up holding the origin, with the sphere picked up at 5 s.
fn hold_with_sphere(controller: &str) -> Scenario {
    let mut s = paper(controller);
    s.simulation.duration_s = 80.0;
    s.payload_events[0].time_s = 5.0;
    s.trajectory = TrajectorySpec::MinimumSnap(MinimumSnapSpec {
        waypoints: vec![
            Waypoint {
                time_s: 0.0,
                position: [0.0; 4],
                stop: true,
            },
            Waypoint {
                time_s: 80.0,
                position: [0.0; 4],
                stop: true,
            },
        ],
    });
    s
}

fn column(result: &rovlab_sim::RunResult, name: &str) -> Vec<f64> {
    result.trace.column(name).unwrap().to_vec()
}

#[test]
fn pid_holds_a_set_point_with_the_sphere_because_the_integral_removes_the_offset() {
    let mut fast_integral = hold_with_sphere("pid");
    if let ControllerSpec::Pid(p) = &mut fast_integral.controller {
        p.ki = [100.0; 4];
    }
    let z = column(&run(&fast_integral).unwrap(), "z");
    assert!(
        z.last().unwrap().abs() < 1e-4,
        "final heave error {}",
        z.last().unwrap()
    );
    // The paper's K_i = 5 has a time constant of K_p/K_i = 100 s: the offset is still decaying.
    let paper_gains = column(&run(&hold_with_sphere("pid")).unwrap(), "z");
    let (at_40, at_80) = (paper_gains[4000], *paper_gains.last().unwrap());
    assert!(
        at_80.abs() < at_40.abs() && at_80 > 0.0,
        "{at_40} -> {at_80}"
    );
    let mut no_integral = hold_with_sphere("pid");
    if let ControllerSpec::Pid(p) = &mut no_integral.controller {
        p.ki = [0.0; 4];
    }
    let result = run(&no_integral).unwrap();
    let offset = *column(&result, "z").last().unwrap();
    // P alone leaves the sphere's net weight over K_p: 54.2 N / 500 N/m ≈ 0.108 m.
    assert!((offset - 54.23 / 500.0).abs() < 5e-3, "offset {offset}");
}

#[test]
fn the_paper_runs_are_stable_except_mf_hosmc_without_anti_windup() {
    for (controller, unstable) in [
        ("pid", false),
        ("mf_hosmc", true),
        ("mf_hosmc_aw", false),
        ("mpc", false),
        ("ampc", false),
    ] {
        let result = run(&paper(controller)).unwrap();
        assert_eq!(
            result.metrics.unstable(),
            unstable,
            "{controller}: {:?}",
            result.outcome
        );
        if unstable {
            let Outcome::Unstable { onset_time_s } = result.outcome else {
                panic!("{:?}", result.outcome)
            };
            assert!(
                onset_time_s > 50.0,
                "heave goes unstable when returning with the sphere, not {onset_time_s}"
            );
        }
        assert_eq!(result.trace.len(), 7001);
    }
}

#[test]
fn pid_saturates_thruster_four_at_minus_five_volts_between_57_and_63_seconds() {
    for variant in ["text", "authors"] {
        let s = presets::preset("paper", Some("pid"), Some(variant)).unwrap();
        let result = run(&s).unwrap();
        let (t, v) = (column(&result, "t"), column(&result, "voltage_4"));
        let start = v
            .iter()
            .position(|v| *v <= -5.0)
            .expect("thruster 4 saturates");
        let end = start + v[start..].iter().position(|v| *v > -5.0).unwrap();
        let (first, last) = (t[start], t[end - 1]);
        assert!(
            (55.0..59.0).contains(&first) && (61.0..65.0).contains(&last),
            "{variant}: {first}..{last}"
        );
        assert!(first > PICKUP_TIME_S, "only with the sphere");
    }
}

#[test]
fn with_restart_handling_the_sample_at_the_pickup_equals_the_one_before() {
    let mut s = paper("pid");
    s.simulation.event_handling = EventHandling::Restart;
    let result = run(&s).unwrap();
    let z = column(&result, "z");
    let u = column(&result, "u");
    assert_eq!(z[3500], z[3499]);
    assert_eq!(u[3500], u[3499]);
    assert_ne!(z[3501], z[3500]);
    let attached = column(&result, "payload_attached");
    assert_eq!((attached[3499], attached[3500]), (0.0, 1.0));
}

#[test]
fn a_diverging_run_is_an_unstable_result_not_a_panic() {
    // A valid but absurd vehicle: 1 g with no added mass makes the dynamics far too stiff for RK4
    // at 10 ms, so the state overflows.
    let mut s = paper("pid");
    s.vehicle.mass_kg = 1e-3;
    s.vehicle.displaced_volume_m3 = 1e-3 / 1024.0;
    s.vehicle.added_mass = [0.0; 6];
    s.vehicle.inertia_kg_m2 = [1e-6; 3];
    let result = run(&s).unwrap();
    assert!(
        matches!(result.outcome, Outcome::Unstable { .. }),
        "{:?}",
        result.outcome
    );
    assert!(result.metrics.unstable());
    assert!(result.trace.len() < 7001);
}

#[test]
fn cancellation_is_checked_inside_the_loop() {
    let s = paper("pid");
    let result = run_with(&s, &mut |p| p.sim_time_s >= 10.0).unwrap();
    let Outcome::Cancelled { at_time_s } = result.outcome else {
        panic!("{:?}", result.outcome)
    };
    assert!((at_time_s - 10.0).abs() < 1e-9);
    assert!(result.trace.len() < 1100);
}

#[test]
fn zero_voltage_open_loop_with_the_sphere_sinks_at_the_terminal_velocity() {
    let mut s = paper("open_loop");
    s.payload_events[0].time_s = 1.0;
    s.simulation.duration_s = 60.0;
    s.stability.max_position_error_m = 1e6;
    let result = run(&s).unwrap();
    let w = *column(&result, "w").last().unwrap();
    // (W − B)/D_z with the sphere's 18.1 N·s/m damping: 54.23 / 113.1.
    assert!((w - 54.23 / (95.0 + 18.096)).abs() < 2e-3, "w {w}");
    assert!(column(&result, "phi").iter().all(|p| p.abs() < 1e-9));
}

#[test]
fn bad_scenarios_name_the_field_and_the_rule() {
    let base = serde_json::to_value(paper("pid")).unwrap();
    let cases: Vec<(&str, serde_json::Value, &str)> = vec![
        (
            "/simulation/step_s",
            serde_json::json!(0.0),
            "simulation.step_s",
        ),
        (
            "/simulation/step_s",
            serde_json::json!(-0.01),
            "simulation.step_s",
        ),
        (
            "/simulation/duration_s",
            serde_json::json!(1e7),
            "simulation.duration_s",
        ),
        (
            "/vehicle/mass_kg",
            serde_json::json!(-1.0),
            "vehicle.mass_kg",
        ),
        (
            "/vehicle/mass_kg",
            serde_json::json!("heavy"),
            "vehicle.mass_kg",
        ),
        (
            "/payload_events/0/time_s",
            serde_json::json!(500.0),
            "payload_events[0].time_s",
        ),
        (
            "/payload_events/0/payload",
            serde_json::json!("anvil"),
            "payload_events[0].payload",
        ),
        (
            "/controller/kp/0",
            serde_json::json!(-3.0),
            "controller.kp[0]",
        ),
        (
            "/control/period_s",
            serde_json::json!(0.015),
            "control.period_s",
        ),
    ];
    for (pointer, value, field) in cases {
        let mut v = base.clone();
        *v.pointer_mut(pointer).unwrap() = value.clone();
        let err = parse_scenario(&v.to_string()).unwrap_err();
        assert!(
            err.field.starts_with(field),
            "{pointer} = {value}: got field '{}' ({})",
            err.field,
            err.rule
        );
        assert!(!err.rule.is_empty());
    }
    let mut unknown = base.clone();
    unknown["simulation"]["stepsize"] = serde_json::json!(0.01);
    let err = parse_scenario(&unknown.to_string()).unwrap_err();
    assert!(
        err.field.starts_with("simulation") && err.rule.contains("stepsize"),
        "{err}"
    );
    assert!(parse_scenario("{not json").is_err());
}

#[test]
fn derived_channels_are_rebuilt_bit_for_bit_from_the_others() {
    use rovlab_sim::experiment::trace::{DERIVED_CHANNELS, derive_channels};
    for variant in ["text", "authors"] {
        for controller in ["pid", "mf_hosmc", "mpc", "open_loop"] {
            let s = presets::preset("paper", Some(controller), Some(variant)).unwrap();
            let full = run(&s).unwrap().trace;
            let mut stripped = full.clone();
            for name in DERIVED_CHANNELS {
                let i = stripped.columns.iter().position(|c| c == name).unwrap();
                stripped.columns.remove(i);
                stripped.data.remove(i);
            }
            derive_channels(&s, &mut stripped).unwrap();
            assert_eq!(stripped.columns, full.columns);
            for (name, (a, b)) in full
                .columns
                .iter()
                .zip(full.data.iter().zip(&stripped.data))
            {
                let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "{controller}/{variant}: {name} differs");
            }
        }
    }
}

#[test]
fn a_missing_field_is_named_itself_not_its_parent() {
    let mut v = serde_json::to_value(paper("pid")).unwrap();
    v["simulation"].as_object_mut().unwrap().remove("step_s");
    assert_eq!(
        parse_scenario(&v.to_string()).unwrap_err().field,
        "simulation.step_s"
    );
    v.as_object_mut().unwrap().remove("stability");
    let err = parse_scenario(&v.to_string()).unwrap_err();
    assert!(
        err.field == "stability" || err.field == "simulation.step_s",
        "{err}"
    );
}

/// A run that records only the channels a store keeps is the same run: its columns are the traced
/// run's without the derived ones, bit for bit, `derive_channels` rebuilds those, and the metrics
/// but the wall-clock ones are the same bits (the paper runs, as below).
#[test]
fn a_stored_channels_run_records_the_traced_runs_other_channels_and_rebuilds_its_derived_ones() {
    for controller in ["pid", "mf_hosmc", "mpc"] {
        let scenario = paper(controller);
        let traced = run(&scenario).unwrap();
        let mut stored =
            run_recording(&scenario, &mut |_| false, Recording::StoredChannels).unwrap();
        assert_eq!(stored.outcome, traced.outcome, "{controller}");
        let set = ChannelSet::for_scenario(&scenario);
        let derived = set.derived_names();
        assert!(derived.len() >= 12, "{controller}: {derived:?}");
        let kept: Vec<&String> = traced
            .trace
            .columns
            .iter()
            .filter(|name| !derived.contains(name))
            .collect();
        assert_eq!(
            stored.trace.columns.iter().collect::<Vec<_>>(),
            kept,
            "{controller}"
        );
        for name in &stored.trace.columns {
            assert_eq!(
                bits(stored.trace.column(name).unwrap()),
                bits(traced.trace.column(name).unwrap()),
                "{controller} {name}"
            );
        }
        derive_channels(&scenario, &mut stored.trace).unwrap();
        assert_eq!(stored.trace.columns, traced.trace.columns, "{controller}");
        for (name, values) in traced.trace.columns.iter().zip(&traced.trace.data) {
            assert_eq!(
                bits(stored.trace.column(name).unwrap()),
                bits(values),
                "{controller} {name}"
            );
        }
        for (name, value) in traced
            .metrics
            .values
            .iter()
            .filter(|(n, _)| !n.contains("_seconds"))
        {
            assert_eq!(
                stored.metrics.values[name].to_bits(),
                value.to_bits(),
                "{controller} {name}"
            );
        }
    }
}

fn bits(values: &[f64]) -> Vec<u64> {
    values.iter().map(|v| v.to_bits()).collect()
}

/// A run that keeps no trace is the same run: every metric but the wall-clock ones (the
/// `*_seconds*` timings of the run, the controller and the solver) has the traced run's bits, and only the trace's rows are left out: the paper
/// runs (the sphere picked up mid-run) of PID, MPC and MF-HOSMC, which goes unstable.
#[test]
fn a_metrics_only_run_has_the_metrics_of_the_traced_run_and_no_trace_rows() {
    for controller in ["pid", "mf_hosmc", "mpc"] {
        let scenario = paper(controller);
        let traced = run(&scenario).unwrap();
        let bare = run_recording(&scenario, &mut |_| false, Recording::MetricsOnly).unwrap();
        assert_eq!(bare.outcome, traced.outcome, "{controller}");
        let unstable = matches!(traced.outcome, Outcome::Unstable { .. });
        assert_eq!(unstable, controller == "mf_hosmc", "{controller}");
        assert_eq!(bare.trace.columns, traced.trace.columns, "{controller}");
        assert!(traced.trace.len() > 7000, "{controller}");
        assert_eq!(bare.trace.len(), 0, "{controller}");
        assert!(bare.trace.data.iter().all(Vec::is_empty), "{controller}");
        for units in [
            (&bare.metrics.values, &traced.metrics.values),
            (&bare.metrics.paper_units, &traced.metrics.paper_units),
        ] {
            let (bare, traced) = units;
            assert_eq!(
                bare.keys().collect::<Vec<_>>(),
                traced.keys().collect::<Vec<_>>(),
                "{controller}"
            );
            for (name, value) in traced.iter().filter(|(n, _)| !n.contains("_seconds")) {
                assert_eq!(bare[name].to_bits(), value.to_bits(), "{controller} {name}");
            }
        }
        assert_eq!(bare.series.len(), traced.series.len(), "{controller}");
    }
}
