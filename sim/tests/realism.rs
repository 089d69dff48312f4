//! Issue 12 end to end: the sensors, EKF, thruster dynamics, current and initial state inside the
//! closed loop, against what must hold (bit reproducibility, analytic responses, named rejections).

use rovlab_sim::control::schedule::{Interpolation, Schedule, SchedulePoint, ScheduledSignal};
use rovlab_sim::estimation::sensors::{Outage, SensorKind};
use rovlab_sim::experiment::initial_state::InitialState;
use rovlab_sim::experiment::presets;
use rovlab_sim::experiment::scenario::{ControllerSpec, merge_patch, scenario_from_value};
use rovlab_sim::plant::thruster_dynamics::ThrusterDynamics;
use rovlab_sim::plant::thrusters::cubic;
use rovlab_sim::{Outcome, Scenario, run};
use serde_json::json;

fn noisy(controller: &str, duration_s: f64) -> Scenario {
    let mut s = presets::preset("paper-noise", Some(controller), None).unwrap();
    s.simulation.duration_s = duration_s;
    s.payload_events.retain(|e| e.time_s < duration_s);
    s
}

fn bits(s: &Scenario) -> Vec<Vec<u64>> {
    let trace = run(s).unwrap().trace;
    trace
        .data
        .iter()
        .map(|c| c.iter().map(|v| v.to_bits()).collect())
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_trace_bits_and_another_seed_another_trace() {
    let s = noisy("pid", 5.0);
    assert_eq!(bits(&s), bits(&s));
    let mut other = s.clone();
    other.seed += 1;
    assert_ne!(bits(&s), bits(&other));
    // Through JSON too: the stored scenario reruns to the same bits.
    let reparsed = rovlab_sim::parse_scenario(&serde_json::to_string(&s).unwrap()).unwrap();
    assert_eq!(bits(&s), bits(&reparsed));
}

#[test]
fn the_estimate_columns_are_in_the_trace_and_the_metrics_report_estimation_errors() {
    let result = run(&noisy("mf_hosmc_aw", 10.0)).unwrap();
    for name in ["x_est", "psi_est", "r_est"] {
        assert!(result.trace.column(name).is_some(), "{name}");
    }
    let m = &result.metrics;
    for dof in [
        "x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r",
    ] {
        let e = m.get(&format!("rmse_est_{dof}")).unwrap();
        assert!(e.is_finite() && e > 0.0, "{dof}: {e}");
    }
    // The estimate is close to the truth: centimetres for a USBL of 0.1 m σ fused with a DVL.
    assert!(m.get("rmse_est_x").unwrap() < 0.1);
    let nees = m.get("nees_mean").unwrap();
    assert!(nees.is_finite() && nees > 0.0);
    // The noise-free paper run has none of these.
    let plain = run(&presets::preset("paper", Some("pid"), None).unwrap()).unwrap();
    assert!(plain.trace.column("x_est").is_none());
    assert!(plain.metrics.get("nees_mean").is_none());
}

#[test]
fn the_closed_loop_survives_a_ten_second_usbl_outage() {
    let mut s = noisy("pid", 30.0);
    for sensor in &mut s.sensors {
        if sensor.kind == SensorKind::Usbl {
            sensor.outages.push(Outage {
                start_s: 10.0,
                duration_s: 10.0,
            });
        }
    }
    let result = run(&s).unwrap();
    assert_eq!(result.outcome, Outcome::Completed);
    let trace = &result.trace;
    let (x, x_est) = (trace.column("x").unwrap(), trace.column("x_est").unwrap());
    let worst = x
        .iter()
        .zip(x_est)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    // Dead reckoning on the DVL for 10 s drifts by centimetres, not metres.
    assert!(worst < 0.5, "{worst}");
}

/// Open loop: thruster 1 stepped to 4 V at t = 0, first-order thrusters with τ.
fn voltage_step(tau: f64) -> Scenario {
    let mut s = presets::preset("paper", Some("open_loop"), None).unwrap();
    s.payload_events.clear();
    s.simulation.duration_s = 1.0;
    s.vehicle.thrusters.dynamics = ThrusterDynamics::FirstOrder {
        time_constant_s: tau,
    };
    if let ControllerSpec::OpenLoop(o) = &mut s.controller {
        o.voltages = vec![4.0, 0.0, 0.0, 0.0];
    }
    s
}

#[test]
fn a_commanded_thrust_step_reaches_one_minus_e_inverse_at_tau_in_the_plant() {
    let tau = 0.2;
    let s = voltage_step(tau);
    let trace = run(&s).unwrap().trace;
    let thrust = trace.column("thrust_1").unwrap();
    let target = cubic(&s.vehicle.thrusters.thrust_fit[0], 4.0);
    let at_tau = thrust[(tau / s.simulation.step_s).round() as usize];
    let expected = target * (1.0 - (-1.0_f64).exp());
    assert!(
        ((at_tau - expected) / target).abs() < 1e-6,
        "{at_tau} vs {expected}"
    );
    assert_eq!(thrust[0], 0.0, "the motors start at rest");
}

fn rms_rate_and_error(s: &Scenario) -> (f64, f64) {
    let m = run(s).unwrap().metrics;
    let rate = (1..=4)
        .map(|i| m.get(&format!("rms_thrust_rate_{i}")).unwrap())
        .fold(0.0, f64::max);
    let error = ["x", "y", "z"]
        .iter()
        .map(|d| m.get(&format!("rmse_{d}")).unwrap().powi(2))
        .sum::<f64>()
        .sqrt();
    (rate, error)
}

#[test]
fn lagging_thrusters_smooth_mf_hosmc_aw_by_orders_of_magnitude_and_cost_tracking() {
    let instant = presets::preset("paper", Some("mf_hosmc_aw"), None).unwrap();
    let mut lagged = instant.clone();
    lagged.vehicle.thrusters.dynamics = ThrusterDynamics::FirstOrder {
        time_constant_s: 0.2,
    };
    let (rate_0, error_0) = rms_rate_and_error(&instant);
    let (rate_lag, error_lag) = rms_rate_and_error(&lagged);
    println!(
        "instant: rate {rate_0:.1} N/s, error {error_0:.4} m; lagged: rate {rate_lag:.1} N/s, error {error_lag:.4} m"
    );
    // Measured: 10148 → 342 N/s (30×, 1.5 orders of magnitude), error 0.118 → 0.235 m (README).
    assert!(rate_0 / rate_lag > 10.0, "{rate_0} vs {rate_lag}");
    assert!(error_lag > error_0, "{error_lag} vs {error_0}");
}

#[test]
fn starting_at_rest_at_its_own_reference_equals_the_run_without_an_initial_state() {
    let plain = presets::preset("paper", Some("pid"), None).unwrap();
    let mut explicit = plain.clone();
    explicit.initial_state = Some(InitialState {
        position_m: [0.0; 3],
        attitude_rad: [0.0; 3],
        velocity: [0.0; 6],
        payloads: Vec::new(),
    });
    assert_eq!(bits(&plain), bits(&explicit));
}

#[test]
fn an_initial_roll_decays_as_the_small_angle_restoring_moment_predicts() {
    let mut s = presets::preset("paper", Some("open_loop"), None).unwrap();
    s.payload_events.clear();
    s.simulation.duration_s = 6.0;
    let phi0 = 0.3;
    s.initial_state = Some(InitialState {
        position_m: [0.0; 3],
        attitude_rad: [phi0, 0.0, 0.0],
        velocity: [0.0; 6],
        payloads: Vec::new(),
    });
    let trace = run(&s).unwrap().trace;
    let (t, phi) = (trace.column("t").unwrap(), trace.column("phi").unwrap());
    // Independently: (I_x + A_p)·φ̈ + D_p·φ̇ + (z_g·W − z_b·B)·φ = 0, a damped oscillator.
    let v = &s.vehicle;
    let g = s.environment.gravity_m_s2;
    let weight = v.mass_kg * g;
    let buoyancy = s.environment.water_density_kg_m3 * v.displaced_volume_m3 * g;
    let k = v.center_of_gravity_m[2] * weight - v.center_of_buoyancy_m[2] * buoyancy;
    let j = v.inertia_kg_m2[0] + v.added_mass[3];
    let d = v.linear_damping[3];
    let wn = (k / j).sqrt();
    let zeta = d / (2.0 * (j * k).sqrt());
    let wd = wn * (1.0 - zeta * zeta).sqrt();
    let predicted = |t: f64| {
        phi0 * (-zeta * wn * t).exp()
            * ((wd * t).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * t).sin())
    };
    let worst = t
        .iter()
        .zip(phi)
        .map(|(t, p)| (p - predicted(*t)).abs())
        .fold(0.0, f64::max);
    // sin(0.3) = 0.2955: the linearisation is good to ~1.5 % of the restoring moment.
    assert!(worst < 0.01 * phi0, "worst deviation {worst} rad");
    assert!(phi.last().unwrap().abs() < 0.01, "roll did not decay");
}

#[test]
fn an_open_loop_thrust_schedule_is_what_the_thrusters_give() {
    let mut s = presets::preset("paper", Some("open_loop"), None).unwrap();
    s.payload_events.clear();
    s.simulation.duration_s = 4.0;
    if let ControllerSpec::OpenLoop(o) = &mut s.controller {
        o.schedule = Some(Schedule {
            signal: ScheduledSignal::Thrust,
            interpolation: Interpolation::PiecewiseConstant,
            points: vec![
                SchedulePoint {
                    time_s: 0.0,
                    values: [10.0, 0.0, 0.0, 0.0],
                },
                SchedulePoint {
                    time_s: 2.0,
                    values: [-10.0, 5.0, 0.0, 1e4],
                },
            ],
        });
    }
    let trace = run(&s).unwrap().trace;
    let (t1, t4) = (
        trace.column("thrust_1").unwrap(),
        trace.column("thrust_4").unwrap(),
    );
    assert_eq!(t1[100], 10.0);
    assert_eq!(t1[300], -10.0);
    // 10 kN is beyond what 5 V gives: clipped to the fit at +5 V.
    assert_eq!(t4[300], cubic(&s.vehicle.thrusters.thrust_fit[3], 5.0));
}

#[test]
fn every_new_field_is_validated_with_its_name() {
    let base =
        serde_json::to_value(presets::preset("paper-noise", Some("pid"), None).unwrap()).unwrap();
    let cases = [
        (json!({"seed": -1}), "seed"),
        (json!({"sensors": [{"kind": "sonar"}]}), "sensors[0].kind"),
        (json!({"estimator": {"type": "ukf"}}), "estimator"),
        (
            json!({"estimator": {"process_noise": [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, -1]}}),
            "estimator.process_noise[11]",
        ),
        (
            json!({"estimator": {"initial_std": [0,1,1,1,1,1,1,1,1,1,1,1]}}),
            "estimator.initial_std[0]",
        ),
        (
            json!({"estimator": {"thruster_time_constant_s": 0}}),
            "estimator.thruster_time_constant_s",
        ),
        (
            json!({"estimator": {"linearisation_period_s": -1}}),
            "estimator.linearisation_period_s",
        ),
        (
            json!({"vehicle": {"thrusters": {"dynamics": {"type": "first_order", "time_constant_s": -0.1}}}}),
            "vehicle.thrusters.dynamics.time_constant_s",
        ),
        (
            json!({"vehicle": {"thrusters": {"dynamics": {"type": "rate_limit", "time_constant_s": null, "max_rate_n_per_s": 0}}}}),
            "vehicle.thrusters.dynamics.max_rate_n_per_s",
        ),
        (
            json!({"environment": {"current": {"type": "gauss_markov", "mean_speed_m_s": 0.2, "speed_std_m_s": 0.05,
                "speed_time_constant_s": 60, "speed_bounds_m_s": [0.3, 0.5], "mean_direction_rad": 0,
                "direction_std_rad": 0.1, "direction_time_constant_s": 60, "max_direction_deviation_rad": 0.5}}}),
            "environment.current.speed_bounds_m_s",
        ),
        (
            json!({"initial_state": {"position_m": [0, 0, 0], "attitude_rad": [1.4, 0, 0], "velocity": [0, 0, 0, 0, 0, 0]}}),
            "initial_state.attitude_rad[0]",
        ),
        (
            json!({"initial_state": {"position_m": [0, 0, 0], "attitude_rad": [0, 0, 0], "velocity": [0, 0, 0, 0, 0, 0], "payloads": ["box"]}}),
            "initial_state.payloads[0]",
        ),
        (
            json!({"payloads": [{"rotational_block": "cube"}]}),
            "payloads[0].rotational_block",
        ),
        (
            json!({"control": {"evaluation": "per_stage"}}),
            "control.evaluation",
        ),
    ];
    for (patch, field) in cases {
        let mut value = base.clone();
        if let Some(sensors) = patch.get("sensors") {
            // Arrays replace in a merge patch: merge into the first sensor instead.
            merge_patch(&mut value["sensors"][0], &sensors[0]);
        } else if let Some(payloads) = patch.get("payloads") {
            merge_patch(&mut value["payloads"][0], &payloads[0]);
        } else {
            merge_patch(&mut value, &patch);
        }
        let error = scenario_from_value(value).unwrap_err();
        assert!(error.field.starts_with(field), "{patch}: got {error}");
    }
    // Sensor fields one by one.
    let sensor_cases = [
        (json!({"rate_hz": 0}), "sensors[0].rate_hz"),
        (json!({"rate_hz": 30}), "sensors[0].rate_hz"),
        (json!({"latency_s": 0.005}), "sensors[0].latency_s"),
        (json!({"noise_std": [0.1, 0.1]}), "sensors[0].noise_std"),
        (json!({"bias": ["x"]}), "sensors[0].bias"),
        (
            json!({"bias_random_walk": [-1]}),
            "sensors[0].bias_random_walk",
        ),
        (
            json!({"dropout_probability": 1.5}),
            "sensors[0].dropout_probability",
        ),
        (
            json!({"outages": [{"start_s": -1, "duration_s": 1}]}),
            "sensors[0].outages[0].start_s",
        ),
    ];
    for (patch, field) in sensor_cases {
        let mut value = base.clone();
        merge_patch(&mut value["sensors"][0], &patch);
        let error = scenario_from_value(value).unwrap_err();
        assert!(error.field.starts_with(field), "{patch}: got {error}");
    }
    // An estimator without sensors.
    let mut value = base.clone();
    value["sensors"] = json!([]);
    assert_eq!(scenario_from_value(value).unwrap_err().field, "estimator");
}
