//! Metrics of a run: Table 1's quantities in SI units and in the paper's own units.
//!
//! SI: `rmse_*` is the true RMS error √(Σe²/N) (m, rad); `rms_thrust_*` √(Σf²/N) (N);
//! `rms_thrust_rate_*` √(Σ(Δf/Δt)²/(N−1)) (N/s). Paper units (Table 1, as the authors computed
//! them): "RMSE" is the ℓ2 norm √Σe² over all N samples; "RMS f (kN)" is ‖f‖₂/1000; "RMS df/dt"
//! is ‖Δf‖₂ per sample, without dividing by Δt.

use std::collections::BTreeMap;

use nalgebra::Vector4;

use crate::plant::thrusters::{MAX_THRUSTERS, THRUSTERS, ThrustVector};
use serde_json::{Map, Value, json};

const DOF: [&str; 4] = ["x", "y", "z", "psi"];

/// Named metric values. `values` holds SI figures (booleans as 0/1); `paper_units` the same
/// names in Table 1's units.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics {
    pub values: BTreeMap<String, f64>,
    pub paper_units: BTreeMap<String, f64>,
}

impl Metrics {
    pub fn get(&self, name: &str) -> Option<f64> {
        self.values.get(name).copied()
    }

    pub fn unstable(&self) -> bool {
        self.get("unstable").is_some_and(|v| v != 0.0)
    }

    /// Flat JSON: every SI value under its name (`unstable` as a bool, `unstable_onset` null when
    /// stable), and a `paper_units` object.
    pub fn to_json(&self) -> Value {
        let mut object = Map::new();
        for (k, v) in &self.values {
            object.insert(k.clone(), number(*v));
        }
        object.insert("unstable".into(), Value::Bool(self.unstable()));
        if !self.values.contains_key("unstable_onset") {
            object.insert("unstable_onset".into(), Value::Null);
        }
        let paper: Map<String, Value> = self
            .paper_units
            .iter()
            .map(|(k, v)| (k.clone(), number(*v)))
            .collect();
        object.insert("paper_units".into(), Value::Object(paper));
        Value::Object(object)
    }
}

fn number(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

/// Streaming sums over the samples of a run, so no trace is needed to compute the metrics.
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    samples: usize,
    step_s: f64,
    error_squares: Vector4<f64>,
    max_abs_error: Vector4<f64>,
    thrust_squares: ThrustVector,
    thrust_change_squares: ThrustVector,
    last_thrust: Option<ThrustVector>,
    saturated: [usize; MAX_THRUSTERS],
    /// Thrusters of the vehicle: `rms_thrust_1` … `rms_thrust_N`.
    thrusters: usize,
    /// Roll and pitch are controlled (to zero): `rmse_phi`, `rmse_theta`.
    roll_pitch_controlled: bool,
    roll_pitch_squares: [f64; 2],
    max_abs_roll: f64,
    max_abs_pitch: f64,
    controller_calls: usize,
    controller_seconds_total: f64,
    controller_seconds_max: f64,
}

impl MetricsAccumulator {
    pub fn new(step_s: f64) -> Self {
        Self {
            samples: 0,
            step_s,
            error_squares: Vector4::zeros(),
            max_abs_error: Vector4::zeros(),
            thrust_squares: ThrustVector::zeros(),
            thrust_change_squares: ThrustVector::zeros(),
            last_thrust: None,
            saturated: [0; MAX_THRUSTERS],
            thrusters: THRUSTERS,
            roll_pitch_controlled: false,
            roll_pitch_squares: [0.0; 2],
            max_abs_roll: 0.0,
            max_abs_pitch: 0.0,
            controller_calls: 0,
            controller_seconds_total: 0.0,
            controller_seconds_max: 0.0,
        }
    }

    /// A vehicle with `thrusters` thrusters, roll and pitch controlled or not.
    pub fn for_vehicle(mut self, thrusters: usize, roll_pitch_controlled: bool) -> Self {
        self.thrusters = thrusters.min(MAX_THRUSTERS);
        self.roll_pitch_controlled = roll_pitch_controlled;
        self
    }

    /// One sample: tracking error, thrust signal, saturation flags and attitude.
    pub fn record<const L: usize>(
        &mut self,
        error: &Vector4<f64>,
        thrust: &nalgebra::SVector<f64, L>,
        saturated: &[bool],
        roll: f64,
        pitch: f64,
    ) {
        self.samples += 1;
        for i in 0..4 {
            self.error_squares[i] += error[i] * error[i];
            self.max_abs_error[i] = self.max_abs_error[i].max(error[i].abs());
        }
        // Over the vehicle's thrusters only: the others' sums are never reported.
        let first = self.last_thrust.is_none();
        let last = self.last_thrust.get_or_insert_with(ThrustVector::zeros);
        for i in 0..self.thrusters.min(L) {
            let f = thrust[i];
            self.thrust_squares[i] += f * f;
            if saturated.get(i).copied().unwrap_or(false) {
                self.saturated[i] += 1;
            }
            if !first {
                let change = f - last[i];
                self.thrust_change_squares[i] += change * change;
            }
            last[i] = f;
        }
        self.roll_pitch_squares[0] += roll * roll;
        self.roll_pitch_squares[1] += pitch * pitch;
        self.max_abs_roll = self.max_abs_roll.max(roll.abs());
        self.max_abs_pitch = self.max_abs_pitch.max(pitch.abs());
    }

    /// Wall time of one controller call.
    pub fn record_controller_call(&mut self, seconds: f64) {
        self.controller_calls += 1;
        self.controller_seconds_total += seconds;
        self.controller_seconds_max = self.controller_seconds_max.max(seconds);
    }

    pub fn finish(&self, unstable_onset: Option<f64>, compute_seconds: f64) -> Metrics {
        let n = self.samples.max(1) as f64;
        let changes = self.samples.saturating_sub(1).max(1) as f64;
        let mut m = Metrics::default();
        let (si, paper) = (&mut m.values, &mut m.paper_units);
        for i in 0..4 {
            let dof = DOF[i];
            si.insert(format!("rmse_{dof}"), (self.error_squares[i] / n).sqrt());
            paper.insert(format!("rmse_{dof}"), self.error_squares[i].sqrt());
            si.insert(format!("max_abs_error_{dof}"), self.max_abs_error[i]);
        }
        if self.roll_pitch_controlled {
            for (dof, sq) in ["phi", "theta"].iter().zip(self.roll_pitch_squares) {
                si.insert(format!("rmse_{dof}"), (sq / n).sqrt());
                paper.insert(format!("rmse_{dof}"), sq.sqrt());
            }
        }
        for i in 0..self.thrusters {
            let k = i + 1;
            si.insert(
                format!("rms_thrust_{k}"),
                (self.thrust_squares[i] / n).sqrt(),
            );
            paper.insert(
                format!("rms_thrust_{k}"),
                self.thrust_squares[i].sqrt() / 1000.0,
            );
            si.insert(
                format!("rms_thrust_rate_{k}"),
                (self.thrust_change_squares[i] / changes).sqrt() / self.step_s,
            );
            paper.insert(
                format!("rms_thrust_rate_{k}"),
                self.thrust_change_squares[i].sqrt(),
            );
            si.insert(
                format!("saturated_fraction_{k}"),
                self.saturated[i] as f64 / n,
            );
        }
        si.insert("max_abs_roll".into(), self.max_abs_roll);
        si.insert("max_abs_pitch".into(), self.max_abs_pitch);
        si.insert(
            "unstable".into(),
            if unstable_onset.is_some() { 1.0 } else { 0.0 },
        );
        paper.insert(
            "unstable".into(),
            if unstable_onset.is_some() { 1.0 } else { 0.0 },
        );
        if let Some(t) = unstable_onset {
            si.insert("unstable_onset".into(), t);
        }
        si.insert("samples".into(), self.samples as f64);
        si.insert("compute_seconds".into(), compute_seconds);
        paper.insert("compute_seconds".into(), compute_seconds);
        let calls = self.controller_calls.max(1) as f64;
        si.insert(
            "controller_calls_timed".into(),
            self.controller_calls as f64,
        );
        si.insert(
            "controller_seconds_mean".into(),
            self.controller_seconds_total / calls,
        );
        si.insert("controller_seconds_max".into(), self.controller_seconds_max);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_is_the_true_rms_and_the_paper_figure_is_the_l2_norm() {
        let mut acc = MetricsAccumulator::new(0.01);
        for e in [3.0, 4.0] {
            acc.record(
                &Vector4::new(e, 0.0, 0.0, 0.0),
                &Vector4::zeros(),
                &[false; 4],
                0.0,
                0.0,
            );
        }
        let m = acc.finish(None, 0.0);
        assert!((m.values["rmse_x"] - (12.5f64).sqrt()).abs() < 1e-12);
        assert!((m.paper_units["rmse_x"] - 5.0).abs() < 1e-12);
    }

    #[test]
    fn thrust_rate_divides_by_the_step_in_si_only() {
        let mut acc = MetricsAccumulator::new(0.01);
        for f in [0.0, 1.0, 3.0] {
            acc.record(
                &Vector4::zeros(),
                &Vector4::new(f, 0.0, 0.0, 0.0),
                &[false; 4],
                0.0,
                0.0,
            );
        }
        let m = acc.finish(None, 0.0);
        // Changes 1 and 2: ‖Δf‖₂ = √5 per sample; RMS rate √(5/2)/0.01 N/s.
        assert!((m.paper_units["rms_thrust_rate_1"] - 5f64.sqrt()).abs() < 1e-12);
        assert!((m.values["rms_thrust_rate_1"] - (2.5f64).sqrt() / 0.01).abs() < 1e-9);
        assert!((m.paper_units["rms_thrust_1"] - 10f64.sqrt() / 1000.0).abs() < 1e-15);
    }

    #[test]
    fn the_json_form_is_flat_with_a_paper_units_object() {
        let m = MetricsAccumulator::new(0.01).finish(Some(12.5), 0.1);
        let j = m.to_json();
        assert_eq!(j["unstable"], Value::Bool(true));
        assert_eq!(j["unstable_onset"], json!(12.5));
        assert!(j["paper_units"]["rmse_z"].is_number());
    }
}
