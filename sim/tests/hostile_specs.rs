//! Hostile input: generated scenario JSON never panics the parser or the simulator, every rejection
//! names a field and a rule, and valid but numerically extreme scenarios end as a result.
//!
//! `PROPTEST_CASES` overrides the number of generated specs (default 100 000 for the parser).

use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use rovlab_sim::control::schedule::{Interpolation, Schedule, SchedulePoint, ScheduledSignal};
use rovlab_sim::estimation::ekf::EstimatorSpec;
use rovlab_sim::estimation::sensors::Outage;
use rovlab_sim::experiment::initial_state::InitialState;
use rovlab_sim::experiment::presets::{self, PAPER_CONTROLLERS};
use rovlab_sim::experiment::scenario::ControllerSpec;
use rovlab_sim::plant::current::{CurrentModel, GaussMarkovCurrent};
use rovlab_sim::plant::payload::RotationalBlock;
use rovlab_sim::plant::thruster_dynamics::ThrusterDynamics;
use rovlab_sim::{Outcome, Scenario, parse_scenario};
use serde_json::{Value, json};

/// Every JSON pointer to a leaf or container of `value`.
fn pointers(value: &Value, prefix: String, out: &mut Vec<String>) {
    out.push(prefix.clone());
    match value {
        Value::Object(map) => {
            for (k, v) in map {
                pointers(v, format!("{prefix}/{k}"), out);
            }
        }
        Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                pointers(v, format!("{prefix}/{i}"), out);
            }
        }
        _ => {}
    }
}

/// A scenario with every optional field of issue 12 set: sensors with an outage, the EKF with its
/// own vehicle, a Gauss–Markov current, lagged and rate-limited thrusters, an initial state holding
/// the sphere, eq. (16)'s point-mass block, and an open-loop thrust schedule.
fn every_realism_field() -> Scenario {
    let mut s = presets::preset("paper-noise", Some("open_loop"), None).unwrap();
    s.sensors[4].outages.push(Outage {
        start_s: 10.0,
        duration_s: 10.0,
    });
    if let EstimatorSpec::Ekf(ekf) = &mut s.estimator {
        ekf.vehicle = Some(s.vehicle.clone());
        ekf.payload_aware = false;
    }
    s.environment.current = CurrentModel::GaussMarkov(GaussMarkovCurrent::example());
    s.vehicle.thrusters.dynamics = ThrusterDynamics::FirstOrderRateLimit {
        time_constant_s: 0.2,
        max_rate_n_per_s: 400.0,
    };
    s.payloads[0].rotational_block = RotationalBlock::PointMass;
    s.payload_events.clear();
    s.initial_state = Some(InitialState {
        position_m: [1.0, -1.0, 2.0],
        attitude_rad: [0.1, -0.1, 0.5],
        velocity: [0.1, 0.0, 0.0, 0.0, 0.0, 0.1],
        payloads: vec!["sphere".into()],
    });
    if let ControllerSpec::OpenLoop(o) = &mut s.controller {
        o.schedule = Some(Schedule {
            signal: ScheduledSignal::Thrust,
            interpolation: Interpolation::PiecewiseLinear,
            points: vec![
                SchedulePoint {
                    time_s: 0.0,
                    values: [0.0; 4],
                },
                SchedulePoint {
                    time_s: 5.0,
                    values: [20.0, -20.0, 10.0, 30.0],
                },
            ],
        });
    }
    s
}

fn bases() -> Vec<(Value, Vec<String>)> {
    let noisy = PAPER_CONTROLLERS
        .iter()
        .map(|c| presets::preset("paper-noise", Some(c), None).unwrap());
    PAPER_CONTROLLERS
        .iter()
        .chain(&["open_loop"])
        .flat_map(|c| {
            ["text", "authors"].map(|v| presets::preset("paper", Some(c), Some(v)).unwrap())
        })
        .chain(noisy)
        .chain([every_realism_field()])
        .map(|s| {
            let value = serde_json::to_value(&s).unwrap();
            let mut p = Vec::new();
            pointers(&value, String::new(), &mut p);
            (value, p)
        })
        .collect()
}

fn hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(5e-324)),
        Just(json!(u64::MAX)),
        any::<f64>().prop_map(|f| if f.is_finite() { json!(f) } else { Value::Null }),
        any::<i64>().prop_map(|i| json!(i)),
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        "[a-z_]{0,12}".prop_map(Value::String),
        Just(json!([])),
        Just(json!({})),
        Just(json!([1.0, 2.0, 3.0])),
        Just(json!({"type": "pid"})),
    ]
}

#[derive(Debug, Clone)]
enum Mutation {
    Replace(usize, Value),
    Remove(usize),
    AddKey(usize, String, Value),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        6 => (any::<usize>(), hostile_value()).prop_map(|(i, v)| Mutation::Replace(i, v)),
        2 => any::<usize>().prop_map(Mutation::Remove),
        1 => (any::<usize>(), "[a-z_]{1,10}", hostile_value()).prop_map(|(i, k, v)| Mutation::AddKey(i, k, v)),
    ]
}

fn apply(base: &Value, pointers: &[String], mutation: &Mutation) -> Value {
    let mut value = base.clone();
    match mutation {
        Mutation::Replace(i, v) => {
            if let Some(slot) = value.pointer_mut(&pointers[i % pointers.len()]) {
                *slot = v.clone();
            }
        }
        Mutation::Remove(i) => {
            let p = &pointers[i % pointers.len()];
            if let Some((parent, key)) = p.rsplit_once('/') {
                match value.pointer_mut(parent) {
                    Some(Value::Object(m)) => {
                        m.remove(key);
                    }
                    Some(Value::Array(a)) => {
                        if let Ok(i) = key.parse::<usize>()
                            && i < a.len()
                        {
                            a.remove(i);
                        }
                    }
                    _ => {}
                }
            }
        }
        Mutation::AddKey(i, k, v) => {
            if let Some(Value::Object(m)) = value.pointer_mut(&pointers[i % pointers.len()]) {
                m.insert(k.clone(), v.clone());
            }
        }
    }
    value
}

fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[test]
fn a_hundred_thousand_generated_specs_never_panic_and_every_rejection_names_a_field() {
    let bases = bases();
    let mut runner = TestRunner::new(Config {
        cases: cases(100_000),
        failure_persistence: None,
        ..Config::default()
    });
    let strategy = (0..bases.len(), prop::collection::vec(mutation(), 1..4));
    let (accepted, rejected) = (std::cell::Cell::new(0u32), std::cell::Cell::new(0u32));
    runner
        .run(&strategy, |(b, mutations)| {
            let (base, pointers) = &bases[b];
            let spec = mutations
                .iter()
                .fold(base.clone(), |v, m| apply(&v, pointers, m));
            match parse_scenario(&spec.to_string()) {
                Ok(scenario) => {
                    prop_assert!(scenario.validate().is_ok());
                    accepted.set(accepted.get() + 1);
                }
                Err(e) => {
                    prop_assert!(!e.rule.is_empty());
                    // Only a document that is not an object at all has no field to name.
                    prop_assert!(!e.field.is_empty() || !spec.is_object(), "{e} for {spec}");
                    rejected.set(rejected.get() + 1);
                }
            }
            Ok(())
        })
        .unwrap();
    let (accepted, rejected) = (accepted.get(), rejected.get());
    assert!(
        accepted > 100 && rejected > 100,
        "accepted {accepted}, rejected {rejected}"
    );
}

/// Valid but extreme numbers: huge gains, tiny or huge masses, zero damping, strong currents.
fn extreme_scenario() -> impl Strategy<Value = (usize, Vec<(usize, f64)>)> {
    let magnitudes = prop_oneof![
        Just(0.0),
        Just(1e-9),
        Just(1e-3),
        Just(1e3),
        Just(1e6),
        Just(1e9),
        0.0..1e4f64
    ];
    (
        0..2 * PAPER_CONTROLLERS.len(),
        prop::collection::vec((0..8usize, magnitudes), 1..4),
    )
}

#[test]
fn the_scenario_with_every_realism_field_is_valid_round_trips_and_runs() {
    let s = every_realism_field();
    s.validate().unwrap();
    let json = serde_json::to_string(&s).unwrap();
    assert_eq!(parse_scenario(&json).unwrap(), s);
    let mut short = s;
    short.simulation.duration_s = 25.0;
    let result = rovlab_sim::run(&short).unwrap();
    assert!(matches!(
        result.outcome,
        Outcome::Completed | Outcome::Unstable { .. }
    ));
    assert!(result.trace.column("x_est").is_some());
}

#[test]
fn numerically_hostile_valid_specs_end_as_completed_or_unstable() {
    let mut runner = TestRunner::new(Config {
        cases: cases(100_000).min(60),
        failure_persistence: None,
        ..Config::default()
    });
    runner
        .run(&extreme_scenario(), |(c, edits)| {
            // The second half: the same controllers with sensors, the EKF and lagging thrusters.
            let name = if c < PAPER_CONTROLLERS.len() {
                "paper"
            } else {
                "paper-noise"
            };
            let controller = PAPER_CONTROLLERS[c % PAPER_CONTROLLERS.len()];
            let mut s = presets::preset(name, Some(controller), None).unwrap();
            s.simulation.duration_s = 40.0;
            for (field, x) in edits {
                match field {
                    0 => s.vehicle.mass_kg = x.max(1e-6),
                    1 => s.vehicle.linear_damping = [0.0; 6],
                    2 => s.vehicle.added_mass = [x; 6],
                    3 => s.environment.current_m_s = [x.min(1e3), -x.min(1e3), 0.0],
                    4 => s.vehicle.inertia_kg_m2 = [x.max(1e-9); 3],
                    5 => s.vehicle.quadratic_damping = [x; 6],
                    6 => s.vehicle.displaced_volume_m3 = x,
                    _ => s.payloads[0].position_m = [0.0, 0.0, x.min(100.0)],
                }
            }
            if s.validate().is_err() {
                return Ok(());
            }
            let result = rovlab_sim::run(&s).unwrap();
            let ended = matches!(
                result.outcome,
                Outcome::Completed | Outcome::Unstable { .. }
            );
            prop_assert!(ended, "outcome {:?}", result.outcome);
            prop_assert!(result.metrics.get("samples").unwrap() >= 1.0);
            Ok(())
        })
        .unwrap();
}
