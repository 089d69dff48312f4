//! Thruster dynamics: the applied thrust lags and/or rate-limits the commanded thrust f(V) of (19).
//! The paper takes f_t = f(V) instantly; its closing remark that MF-HOSMC's bang-bang "is unlikely
//! to be achievable in practice due to the inertia associated with the spinning rotors" is what
//! these model. The applied thrust is a plant state, integrated in the RK4 step with η and ν.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};

/// `vehicle.thrusters.dynamics`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ThrusterDynamics {
    /// Thrust follows the command instantly (the paper).
    #[default]
    None,
    /// ḟ = (f_cmd − f)/τ.
    FirstOrder { time_constant_s: f64 },
    /// |ḟ| ≤ r: the thrust moves towards the command at most r N/s (reaching it within a step
    /// when closer than r·Δt).
    RateLimit { max_rate_n_per_s: f64 },
    /// Both: ḟ = clamp((f_cmd − f)/τ, −r, r).
    FirstOrderRateLimit {
        time_constant_s: f64,
        max_rate_n_per_s: f64,
    },
}

impl ThrusterDynamics {
    pub fn is_none(&self) -> bool {
        matches!(self, ThrusterDynamics::None)
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        match *self {
            ThrusterDynamics::None => Ok(()),
            ThrusterDynamics::FirstOrder { time_constant_s } => {
                check::in_range("time_constant_s", time_constant_s, 1e-4, 100.0)
            }
            ThrusterDynamics::RateLimit { max_rate_n_per_s } => {
                check::positive("max_rate_n_per_s", max_rate_n_per_s)
            }
            ThrusterDynamics::FirstOrderRateLimit {
                time_constant_s,
                max_rate_n_per_s,
            } => {
                check::in_range("time_constant_s", time_constant_s, 1e-4, 100.0)?;
                check::positive("max_rate_n_per_s", max_rate_n_per_s)
            }
        }
    }

    /// The time constant of the lag, if any.
    pub fn time_constant_s(&self) -> Option<f64> {
        match *self {
            ThrusterDynamics::FirstOrder { time_constant_s }
            | ThrusterDynamics::FirstOrderRateLimit {
                time_constant_s, ..
            } => Some(time_constant_s),
            _ => None,
        }
    }

    /// ḟ of the applied thrust `applied` towards `commanded`. `step_s` is the plant step: a pure
    /// rate limit closes the gap with gain 1/Δt (RK4 is stable there: λΔt = −1).
    pub fn thrust_rate<const N: usize>(
        &self,
        commanded: &SVector<f64, N>,
        applied: &SVector<f64, N>,
        step_s: f64,
    ) -> SVector<f64, N> {
        let gap = commanded - applied;
        match *self {
            ThrusterDynamics::None => SVector::zeros(),
            ThrusterDynamics::FirstOrder { time_constant_s } => gap / time_constant_s,
            ThrusterDynamics::RateLimit { max_rate_n_per_s } => {
                (gap / step_s).map(|v| v.clamp(-max_rate_n_per_s, max_rate_n_per_s))
            }
            ThrusterDynamics::FirstOrderRateLimit {
                time_constant_s,
                max_rate_n_per_s,
            } => (gap / time_constant_s).map(|v| v.clamp(-max_rate_n_per_s, max_rate_n_per_s)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::dynamics::rk4_step;
    use nalgebra::Vector4;

    fn step_response(d: ThrusterDynamics, dt: f64, until: f64) -> f64 {
        let command = Vector4::repeat(100.0);
        let mut f = SVector::<f64, 4>::zeros();
        for _ in 0..(until / dt).round() as usize {
            f = rk4_step(&f, dt, |_, _, x| d.thrust_rate(&command, x, dt));
        }
        f[0]
    }

    #[test]
    fn a_first_order_step_reaches_one_minus_e_inverse_at_tau() {
        let tau = 0.2;
        let f = step_response(
            ThrusterDynamics::FirstOrder {
                time_constant_s: tau,
            },
            0.01,
            tau,
        );
        let expected = 100.0 * (1.0 - (-1.0_f64).exp());
        assert!((f - expected).abs() < 1e-6 * 100.0, "{f} vs {expected}");
    }

    #[test]
    fn a_rate_limit_ramps_at_its_rate_then_holds() {
        let d = ThrusterDynamics::RateLimit {
            max_rate_n_per_s: 200.0,
        };
        assert!((step_response(d, 0.01, 0.25) - 50.0).abs() < 1e-9);
        assert!((step_response(d, 0.01, 1.0) - 100.0).abs() < 1e-6);
        let both = ThrusterDynamics::FirstOrderRateLimit {
            time_constant_s: 0.1,
            max_rate_n_per_s: 200.0,
        };
        // Far from the command the rate limit binds (100/0.1 = 1000 > 200 N/s).
        assert!((step_response(both, 0.01, 0.1) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn bad_parameters_are_named() {
        let e = ThrusterDynamics::FirstOrder {
            time_constant_s: 0.0,
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "time_constant_s");
        let e = ThrusterDynamics::RateLimit {
            max_rate_n_per_s: f64::NAN,
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "max_rate_n_per_s");
    }
}
