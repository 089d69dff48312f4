//! The state at t = 0: pose, body velocities and payloads already held. Without one a run starts
//! at rest at the origin with nothing attached (the paper).

use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::plant::dynamics::State;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    /// x, y, z (m, NED).
    pub position_m: [f64; 3],
    /// φ, θ, ψ (rad); |φ|, |θ| below `stability.max_tilt_rad`.
    pub attitude_rad: [f64; 3],
    /// u, v, w (m/s), p, q, r (rad/s), body frame.
    pub velocity: [f64; 6],
    /// Names of `payloads` held from t = 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub payloads: Vec<String>,
}

impl InitialState {
    pub fn state(&self) -> State {
        let mut x = State::zeros();
        for i in 0..3 {
            x[i] = self.position_m[i];
            x[3 + i] = self.attitude_rad[i];
        }
        for i in 0..6 {
            x[6 + i] = self.velocity[i];
        }
        x
    }

    pub fn validate(&self, max_tilt_rad: f64, payload_names: &[&str]) -> Result<(), SpecError> {
        for (i, p) in self.position_m.iter().enumerate() {
            check::in_range(&format!("position_m[{i}]"), *p, -1e4, 1e4)?;
        }
        for (i, a) in self.attitude_rad.iter().enumerate() {
            let limit = if i < 2 { max_tilt_rad } else { 100.0 };
            check::in_range(&format!("attitude_rad[{i}]"), *a, -limit, limit)?;
        }
        for (i, v) in self.velocity.iter().enumerate() {
            check::in_range(&format!("velocity[{i}]"), *v, -100.0, 100.0)?;
        }
        for (i, name) in self.payloads.iter().enumerate() {
            if !payload_names.contains(&name.as_str()) {
                return Err(SpecError::new(
                    format!("payloads[{i}]"),
                    "must name an entry of the scenario's payloads",
                ));
            }
            if self.payloads[..i].contains(name) {
                return Err(SpecError::new(format!("payloads[{i}]"), "listed twice"));
            }
        }
        Ok(())
    }
}
