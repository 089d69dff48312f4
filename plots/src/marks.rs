//! What a figure marks from a run's resolved scenario (its JSON, as the server stores it and the
//! client fetches it): the pickup time, drawn as a vertical line, and each thruster's saturation
//! limits, drawn on Figure 8. Server and client both read them here, so they draw the same marks.

use serde_json::Value;

use crate::ThrustLimits;

/// The marks a scenario gives a figure.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScenarioMarks {
    /// The earliest `payload_events[]` pickup within the simulated duration (s).
    pub pickup_time_s: Option<f64>,
    /// One per thruster; empty if the thruster parameters are missing or not usable.
    pub thrust_limits: Vec<ThrustLimits>,
}

/// The marks of a resolved scenario; what it lacks is left out.
pub fn scenario_marks(scenario: &Value) -> ScenarioMarks {
    ScenarioMarks {
        pickup_time_s: pickup_time_s(scenario),
        thrust_limits: scenario
            .pointer("/vehicle/thrusters")
            .map(thruster_limits)
            .unwrap_or_default(),
    }
}

/// The earliest pickup event, if it is finite and not after `simulation.duration_s` (when given).
fn pickup_time_s(scenario: &Value) -> Option<f64> {
    let duration_s = scenario
        .pointer("/simulation/duration_s")
        .and_then(Value::as_f64)
        .unwrap_or(f64::INFINITY);
    scenario
        .get("payload_events")?
        .as_array()?
        .iter()
        .filter(|event| event.get("action").and_then(Value::as_str) == Some("pickup"))
        .filter_map(|event| event.get("time_s")?.as_f64())
        .filter(|time| time.is_finite() && *time <= duration_s)
        .reduce(f64::min)
}

/// Saturation limits from `thrust_fit` (one `[c₃, c₂, c₁, c₀]` per thruster) and
/// `voltage_limit_v`: the extremes of the forward fit f(V) = c₃V³ + c₂V² + c₁V + c₀ (eq. 38i) over
/// |V| ≤ `voltage_limit_v`, which bound the applied thrust a trace records.
fn thruster_limits(thrusters: &Value) -> Vec<ThrustLimits> {
    let Some(voltage_limit) = thrusters.get("voltage_limit_v").and_then(Value::as_f64) else {
        return Vec::new();
    };
    let Some(fits) = thrusters.get("thrust_fit").and_then(Value::as_array) else {
        return Vec::new();
    };
    let limits: Option<Vec<ThrustLimits>> = fits
        .iter()
        .map(|fit| {
            let values: Vec<f64> = fit
                .as_array()?
                .iter()
                .map(Value::as_f64)
                .collect::<Option<_>>()?;
            let fit: [f64; 4] = values.try_into().ok()?;
            cubic_extremes(&fit, voltage_limit)
        })
        .collect();
    limits.unwrap_or_default()
}

/// The minimum and maximum of the cubic `fit` over [-limit, limit]: at an end or where its
/// derivative 3c₃V² + 2c₂V + c₁ vanishes inside. `None` unless both are finite and differ.
pub fn cubic_extremes(fit: &[f64; 4], limit: f64) -> Option<ThrustLimits> {
    let [c3, c2, c1, _] = *fit;
    let f = |v: f64| ((fit[0] * v + fit[1]) * v + fit[2]) * v + fit[3];
    let mut candidates = vec![-limit, limit];
    let (a, b, c) = (3.0 * c3, 2.0 * c2, c1);
    if a != 0.0 {
        let discriminant = b * b - 4.0 * a * c;
        if discriminant >= 0.0 {
            let root = discriminant.sqrt();
            candidates.extend([(-b - root) / (2.0 * a), (-b + root) / (2.0 * a)]);
        }
    } else if b != 0.0 {
        candidates.push(-c / b);
    }
    let values = candidates.into_iter().filter(|v| v.abs() <= limit).map(f);
    let (low, high) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(low, high), value| {
        (low.min(value), high.max(value))
    });
    (low.is_finite() && high.is_finite() && low < high).then_some(ThrustLimits {
        min_newtons: low,
        max_newtons: high,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pickup_time_and_thrust_limits_come_from_the_scenario() {
        let scenario = serde_json::json!({
            "simulation": {"duration_s": 60.0},
            "vehicle": {"thrusters": {
                "thrust_fit": [[0.0, 0.0, 10.0, 0.0], [0.0, 0.0, 20.0, 1.0]],
                "voltage_limit_v": 5.0
            }},
            "payload_events": [
                {"time_s": 50.0, "action": "release", "payload": "sphere"},
                {"time_s": 35.0, "action": "pickup", "payload": "sphere"}
            ]
        });
        let marks = scenario_marks(&scenario);
        assert_eq!(marks.pickup_time_s, Some(35.0));
        assert_eq!(marks.thrust_limits.len(), 2);
        assert!((marks.thrust_limits[0].min_newtons + 50.0).abs() < 1e-9);
        assert!((marks.thrust_limits[1].max_newtons - 101.0).abs() < 1e-9);
    }

    #[test]
    fn a_pickup_after_the_end_is_not_marked() {
        let scenario = serde_json::json!({
            "simulation": {"duration_s": 10.0},
            "payload_events": [{"time_s": 35.0, "action": "pickup"}]
        });
        assert_eq!(scenario_marks(&scenario).pickup_time_s, None);
    }

    #[test]
    fn a_cubic_that_turns_inside_the_range_is_bounded_by_its_turning_points() {
        // f(V) = V³ - 3V turns at V = ±1 (f = ∓2), inside ±1.5 where f(±1.5) = ±1.125.
        let limits = cubic_extremes(&[1.0, 0.0, -3.0, 0.0], 1.5).unwrap();
        assert!((limits.min_newtons + 2.0).abs() < 1e-12, "{limits:?}");
        assert!((limits.max_newtons - 2.0).abs() < 1e-12, "{limits:?}");
    }

    #[test]
    fn missing_or_unusable_thrusters_give_no_limits() {
        assert!(
            scenario_marks(&serde_json::json!({"vehicle": {}}))
                .thrust_limits
                .is_empty()
        );
        assert_eq!(
            scenario_marks(&serde_json::json!({"vehicle": 1})),
            ScenarioMarks::default()
        );
        let flat = serde_json::json!({"vehicle": {"thrusters": {
            "thrust_fit": [[0.0, 0.0, 0.0, 1.0]], "voltage_limit_v": 5.0}}});
        assert!(scenario_marks(&flat).thrust_limits.is_empty());
    }
}
