//! Model-free high-order sliding-mode control (MF-HOSMC), eqs. (24)-(26).

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::control::{ControlInput, Controller};
use crate::error::{SpecError, check};

/// Gains and options of MF-HOSMC, eqs. (24)-(26), diagonal over {x, y, z, ψ}.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlidingModeSettings {
    /// K_p,sm of (24a), eq. (41a).
    pub kp: [f64; 4],
    /// K_i,sm of (24b), eq. (41b).
    pub ki: [f64; 4],
    /// K_τ of (25), eq. (41c).
    pub k_tau: [f64; 4],
    /// How the sign integral of (24b) accumulates.
    pub sign_integral: SignIntegral,
    /// Clamp the sign integral to ±`anti_windup_limit`, eq. (26) (MF-HOSMC-AW).
    pub anti_windup: bool,
    /// Bound of the clamped sign integral, eq. (26b): 1.
    pub anti_windup_limit: f64,
}

/// ∫sign(s) of (24b).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SignIntegral {
    /// ∫sign(s)dt as written, integrated with the plant.
    Time,
    /// sign(s) summed once per controller call, without dt, as the authors' S-function did: with a
    /// call every 10 ms it grows 100× faster, which made the paper's MF-HOSMC bang-bang and, without
    /// anti-wind-up, unstable in heave.
    PerCall,
}

impl SlidingModeSettings {
    /// Gains of eq. (41), with the per-call accumulator that reproduces the published behaviour.
    pub fn paper(anti_windup: bool) -> Self {
        Self {
            kp: [1.0; 4],
            ki: [0.1; 4],
            k_tau: [500.0; 4],
            sign_integral: SignIntegral::PerCall,
            anti_windup,
            anti_windup_limit: 1.0,
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        for (name, gains) in [("kp", &self.kp), ("ki", &self.ki), ("k_tau", &self.k_tau)] {
            for (i, g) in gains.iter().enumerate() {
                check::in_range(&format!("{name}[{i}]"), *g, 0.0, 1e9)?;
            }
        }
        check::positive("anti_windup_limit", self.anti_windup_limit)
    }
}

/// MF-HOSMC. With `Time` the four sign integrals are continuous states; with `PerCall` they are a
/// discrete accumulator advanced at every evaluation.
pub struct SlidingMode {
    settings: SlidingModeSettings,
    accumulator: Vector4<f64>,
}

impl SlidingMode {
    pub fn new(settings: &SlidingModeSettings) -> Self {
        Self {
            settings: settings.clone(),
            accumulator: Vector4::zeros(),
        }
    }

    /// Sliding variable s = η̃̇ + K_p,sm·η̃, eq. (24a).
    fn sliding_variable(&self, input: &ControlInput) -> Vector4<f64> {
        Vector4::from_fn(|i, _| input.error_rate[i] + self.settings.kp[i] * input.error[i])
    }

    fn clamp(&self, value: f64) -> f64 {
        if self.settings.anti_windup {
            value.clamp(
                -self.settings.anti_windup_limit,
                self.settings.anti_windup_limit,
            )
        } else {
            value
        }
    }
}

/// sign with sign(0) = 0 (f64::signum gives ±1 at ±0).
fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

impl Controller for SlidingMode {
    fn continuous_state_len(&self) -> usize {
        match self.settings.sign_integral {
            SignIntegral::Time => 4,
            SignIntegral::PerCall => 0,
        }
    }

    fn state_derivative(&self, input: &ControlInput, _state: &[f64], derivative: &mut [f64]) {
        if self.settings.sign_integral == SignIntegral::Time {
            let s = self.sliding_variable(input);
            for i in 0..4 {
                derivative[i] = sign(s[i]);
            }
        }
    }

    /// Eq. (26b): the integral state itself is clamped, so it cannot wind up beyond the bound.
    fn limit_state(&self, state: &mut [f64]) {
        for v in state.iter_mut() {
            *v = self.clamp(*v);
        }
    }

    fn evaluate(&mut self, input: &ControlInput, state: &[f64]) -> Vector4<f64> {
        let s = self.sliding_variable(input);
        let integral = match self.settings.sign_integral {
            SignIntegral::Time => Vector4::from_fn(|i, _| state[i]),
            SignIntegral::PerCall => {
                for i in 0..4 {
                    self.accumulator[i] = self.clamp(self.accumulator[i] + sign(s[i]));
                }
                self.accumulator
            }
        };
        // (24b)/(26c) and (25): τ_η,d = K_τ·(s + K_i,sm·i).
        Vector4::from_fn(|i, _| self.settings.k_tau[i] * (s[i] + self.settings.ki[i] * integral[i]))
    }

    fn reset(&mut self) {
        self.accumulator = Vector4::zeros();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{Reference, ReferenceSample};
    use nalgebra::Vector6;

    struct Hold;
    impl Reference for Hold {
        fn sample(&self, _time: f64) -> ReferenceSample {
            ReferenceSample::default()
        }
    }

    fn evaluate_with_error(
        controller: &mut SlidingMode,
        error: f64,
        state: &[f64],
    ) -> Vector4<f64> {
        let (pose, velocity) = (Vector6::zeros(), Vector6::zeros());
        let input = ControlInput {
            time: 0.0,
            pose: &pose,
            velocity: &velocity,
            pose_rate: Vector6::zeros(),
            reference: ReferenceSample::default(),
            error: Vector4::repeat(error),
            error_rate: Vector4::zeros(),
            trajectory: &Hold,
            applied_force_inertial: Vector4::zeros(),
            applied_body_force: Vector6::zeros(),
            plant_step: 0.01,
            stage: 0,
        };
        controller.evaluate(&input, state)
    }

    #[test]
    fn the_anti_windup_accumulator_stays_within_one() {
        let mut smc = SlidingMode::new(&SlidingModeSettings::paper(true));
        for _ in 0..1000 {
            evaluate_with_error(&mut smc, 0.2, &[]);
        }
        assert!(
            smc.accumulator.iter().all(|a| *a == 1.0),
            "{}",
            smc.accumulator
        );
        // τ = K_τ·(s + K_i·1) with s = 0.2.
        let tau = evaluate_with_error(&mut smc, 0.2, &[]);
        assert!((tau[0] - 500.0 * (0.2 + 0.1)).abs() < 1e-9);
        let mut state = [3.0, -7.0, 0.5, -0.2];
        smc.limit_state(&mut state);
        assert_eq!(state, [1.0, -1.0, 0.5, -0.2]);
    }

    #[test]
    fn without_anti_windup_the_per_call_accumulator_grows_one_per_call() {
        let mut smc = SlidingMode::new(&SlidingModeSettings::paper(false));
        for _ in 0..250 {
            evaluate_with_error(&mut smc, -0.1, &[]);
        }
        assert_eq!(smc.accumulator[2], -250.0);
        smc.reset();
        assert_eq!(smc.accumulator, Vector4::zeros());
    }

    #[test]
    fn sign_of_zero_is_zero_so_a_perfect_start_does_not_accumulate() {
        let mut smc = SlidingMode::new(&SlidingModeSettings::paper(false));
        let tau = evaluate_with_error(&mut smc, 0.0, &[]);
        assert_eq!(tau, Vector4::zeros());
        assert_eq!(smc.accumulator, Vector4::zeros());
    }
}
