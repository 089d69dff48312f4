//! PID control, eq. (23): τ_η,d = K_p·η̃ + K_i·∫η̃ dt + K_d·η̃̇.

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::{ControlInput, Controller};
use crate::error::{SpecError, check};

/// Gains and options of the PID of eq. (23); diagonal gains over {x, y, z, ψ}.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidSettings {
    /// K_p, eq. (40a).
    pub kp: [f64; 4],
    /// K_i, eq. (40b).
    pub ki: [f64; 4],
    /// K_d, eq. (40c).
    pub kd: [f64; 4],
    /// Derivative filter coefficient N (1/s): the D term becomes K_d·N·s/(s + N) acting on η̃, as in
    /// Simulink's PID block (the authors' runs used 100). `null`: the exact error rate η̃̇ of (20b).
    pub derivative_filter: Option<f64>,
    /// Clamp of each integral state |∫η̃| ≤ limit (m·s, rad·s). `null`: none, as in the paper.
    pub integral_limit: Option<[f64; 4]>,
}

impl PidSettings {
    /// Gains of eq. (40).
    pub fn paper() -> Self {
        Self {
            kp: [500.0, 500.0, 500.0, 100.0],
            ki: [5.0; 4],
            kd: [10.0; 4],
            derivative_filter: None,
            integral_limit: None,
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        for (name, gains) in [("kp", &self.kp), ("ki", &self.ki), ("kd", &self.kd)] {
            check::all_non_negative(name, gains)?;
            for (i, g) in gains.iter().enumerate() {
                check::in_range(&format!("{name}[{i}]"), *g, 0.0, 1e9)?;
            }
        }
        if let Some(n) = self.derivative_filter {
            check::in_range("derivative_filter", n, 1e-6, 1e6)?;
        }
        if let Some(limit) = &self.integral_limit {
            check::all_non_negative("integral_limit", limit)?;
        }
        Ok(())
    }
}

/// PID of eq. (23). Continuous states: the four integrals, then (with a filter) the four filter states.
pub struct Pid {
    settings: PidSettings,
}

impl Pid {
    pub fn new(settings: &PidSettings) -> Self {
        Self {
            settings: settings.clone(),
        }
    }

    fn filtered(&self) -> bool {
        self.settings.derivative_filter.is_some()
    }
}

impl Controller for Pid {
    fn continuous_state_len(&self) -> usize {
        if self.filtered() { 8 } else { 4 }
    }

    fn state_derivative(&self, input: &ControlInput, state: &[f64], derivative: &mut [f64]) {
        for i in 0..4 {
            derivative[i] = input.error[i];
        }
        if let Some(n) = self.settings.derivative_filter {
            // Filter state x with ẋ = N·(η̃ − x); the D term is K_d·N·(η̃ − x) = K_d·N·s/(s+N)·η̃.
            for i in 0..4 {
                derivative[4 + i] = n * (input.error[i] - state[4 + i]);
            }
        }
    }

    fn limit_state(&self, state: &mut [f64]) {
        if let Some(limit) = &self.settings.integral_limit {
            for i in 0..4 {
                state[i] = state[i].clamp(-limit[i], limit[i]);
            }
        }
    }

    fn evaluate(&mut self, input: &ControlInput, state: &[f64]) -> Vector4<f64> {
        let s = &self.settings;
        Vector4::from_fn(|i, _| {
            let derivative = match s.derivative_filter {
                Some(n) => n * (input.error[i] - state[4 + i]),
                None => input.error_rate[i],
            };
            s.kp[i] * input.error[i] + s.ki[i] * state[i] + s.kd[i] * derivative
        })
    }
}
