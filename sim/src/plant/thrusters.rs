//! Thrusters of Section 2.4: allocation (18), voltage-thrust fit (19) and its inverse,
//! eqs. (38h)-(38k), with saturation and dead-band.

use nalgebra::{Matrix4, SMatrix, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
pub use crate::plant::thruster_dynamics::ThrusterDynamics;

/// Number of thrusters n_p of the Kaxan.
pub const THRUSTERS: usize = 4;

/// Layout and fits of the four thrusters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrusterParams {
    /// Thrust allocation matrix T (6×4, rows X Y Z K M N), eq. (38h).
    pub allocation: [[f64; THRUSTERS]; 6],
    /// Forward fit f(V) per thruster, cubic coefficients [c₃, c₂, c₁, c₀] (N), eq. (38i): what the plant applies.
    pub thrust_fit: [[f64; 4]; THRUSTERS],
    /// Inverse fit f⁻¹ per thruster, eqs. (38j)-(38k): what the controller uses.
    pub voltage_fit: [VoltageFit; THRUSTERS],
    /// Symmetric voltage saturation (V).
    pub voltage_limit_v: f64,
    /// |V| at or below this gives no thrust (V).
    pub dead_band_v: f64,
    /// Which inverse the controller uses.
    pub inverse: InverseMode,
    /// How the applied thrust follows f(V): instantly (the paper), lagged and/or rate-limited.
    #[serde(default, skip_serializing_if = "ThrusterDynamics::is_none")]
    pub dynamics: ThrusterDynamics,
}

/// V = gain·|f|^exponent + offset, one branch of eqs. (38j)-(38k).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PowerFit {
    pub gain: f64,
    pub exponent: f64,
    pub offset: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoltageFit {
    /// Branch for f < 0.
    pub negative: PowerFit,
    /// Branch for f ≥ 0.
    pub positive: PowerFit,
}

/// How desired thrust becomes a voltage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InverseMode {
    /// The printed power-law fits (38j)-(38k); not exact inverses of (38i), a real model mismatch.
    PrintedFit,
    /// Solve f(V) = f_d on the monotone branches of the forward cubic.
    Exact,
}

impl ThrusterParams {
    /// The Kaxan's thrusters, eqs. (38h)-(38k), with thrusters 3-4's linear coefficient +1.256 (the
    /// printed −1.2560 is a sign typo: with it thrusters 3-4 reach only ~91 N at 5 V).
    pub fn kaxan() -> Self {
        let fit_12 = VoltageFit {
            negative: PowerFit {
                gain: -2.684,
                exponent: 0.2097,
                offset: 1.4730,
            },
            positive: PowerFit {
                gain: 0.9795,
                exponent: 0.3427,
                offset: 0.2088,
            },
        };
        let fit_34 = VoltageFit {
            negative: PowerFit {
                gain: -0.6473,
                exponent: 0.4223,
                offset: -0.4759,
            },
            positive: PowerFit {
                gain: 1.003,
                exponent: 0.3495,
                offset: -0.0763,
            },
        };
        let cubic_12 = [0.6738, 0.7566, -0.3969, -1.2410];
        let cubic_34 = [0.7696, 0.03518, 1.256, -0.1574];
        Self {
            allocation: [
                [1.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [0.0, 0.0, -0.07, 0.0],
                [-0.1, -0.1, 0.0, 0.022],
                [0.175, -0.215, 0.135, 0.0],
            ],
            thrust_fit: [cubic_12, cubic_12, cubic_34, cubic_34],
            voltage_fit: [fit_12, fit_12, fit_34, fit_34],
            voltage_limit_v: 5.0,
            dead_band_v: 0.5,
            inverse: InverseMode::PrintedFit,
            dynamics: ThrusterDynamics::None,
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        for (r, row) in self.allocation.iter().enumerate() {
            check::all_finite(&format!("allocation[{r}]"), row)?;
        }
        for (i, c) in self.thrust_fit.iter().enumerate() {
            check::all_finite(&format!("thrust_fit[{i}]"), c)?;
        }
        for (i, fit) in self.voltage_fit.iter().enumerate() {
            for (name, b) in [("negative", fit.negative), ("positive", fit.positive)] {
                let f = format!("voltage_fit[{i}].{name}");
                check::finite(&format!("{f}.gain"), b.gain)?;
                check::in_range(&format!("{f}.exponent"), b.exponent, 0.0, 10.0)?;
                check::finite(&format!("{f}.offset"), b.offset)?;
            }
        }
        check::positive("voltage_limit_v", self.voltage_limit_v)?;
        self.dynamics.validate().map_err(|e| e.within("dynamics"))?;
        check::non_negative("dead_band_v", self.dead_band_v)?;
        if self.dead_band_v >= self.voltage_limit_v {
            return Err(SpecError::new(
                "dead_band_v",
                "must be smaller than voltage_limit_v",
            ));
        }
        if self.allocation_4dof().try_inverse().is_none() {
            return Err(SpecError::new(
                "allocation",
                "rows {X, Y, Z, N} must form an invertible 4x4 matrix (eq. 22)",
            ));
        }
        Ok(())
    }

    pub fn allocation_matrix(&self) -> SMatrix<f64, 6, THRUSTERS> {
        SMatrix::<f64, 6, THRUSTERS>::from_fn(|r, c| self.allocation[r][c])
    }

    /// T₄: the rows {X, Y, Z, N} of T.
    pub fn allocation_4dof(&self) -> Matrix4<f64> {
        const ROWS: [usize; 4] = [0, 1, 2, 5];
        Matrix4::from_fn(|r, c| self.allocation[ROWS[r]][c])
    }
}

/// The thruster chain, ready to evaluate: T, T₄⁻¹ and the fits.
#[derive(Debug, Clone)]
pub struct Thrusters {
    pub params: ThrusterParams,
    allocation: SMatrix<f64, 6, THRUSTERS>,
    allocation_4dof_inverse: Matrix4<f64>,
}

/// One pass through the thruster chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustCommand {
    /// Desired thrust per thruster f_t,d (N), eq. (22).
    pub desired_thrust: Vector4<f64>,
    /// Voltage after the inverse fit and saturation (V).
    pub voltage: Vector4<f64>,
    /// Thrust the plant receives, f(V) with the dead-band (N), eq. (19).
    pub thrust: Vector4<f64>,
    /// Which thrusters sit at their voltage limit.
    pub saturated: [bool; THRUSTERS],
}

impl Thrusters {
    /// Validated parameters only (`ThrusterParams::validate`): T₄ must be invertible.
    pub fn new(params: &ThrusterParams) -> Self {
        let allocation_4dof_inverse = params
            .allocation_4dof()
            .try_inverse()
            .unwrap_or_else(Matrix4::zeros);
        Self {
            params: params.clone(),
            allocation: params.allocation_matrix(),
            allocation_4dof_inverse,
        }
    }

    /// τ = T·f, eq. (18).
    pub fn generalised_force(&self, thrust: &Vector4<f64>) -> Vector6<f64> {
        self.allocation * thrust
    }

    /// f_t,d = T₄⁻¹·τ_d over {X, Y, Z, N}, eq. (22).
    pub fn allocate(&self, body_force_4dof: &Vector4<f64>) -> Vector4<f64> {
        self.allocation_4dof_inverse * body_force_4dof
    }

    /// Desired body force over {X, Y, Z, N} → voltages → applied thrust.
    pub fn command(&self, body_force_4dof: &Vector4<f64>) -> ThrustCommand {
        let desired_thrust = self.allocate(body_force_4dof);
        let limit = self.params.voltage_limit_v;
        let mut voltage = Vector4::zeros();
        let mut thrust = Vector4::zeros();
        let mut saturated = [false; THRUSTERS];
        for i in 0..THRUSTERS {
            let v = self.voltage_for(i, desired_thrust[i]);
            // NaN (a diverged controller) maps to 0 V rather than poisoning the plant.
            let v = if v.is_nan() {
                0.0
            } else {
                v.clamp(-limit, limit)
            };
            saturated[i] = v.abs() >= limit;
            voltage[i] = v;
            thrust[i] = self.thrust_at(i, v);
        }
        ThrustCommand {
            desired_thrust,
            voltage,
            thrust,
            saturated,
        }
    }

    /// Forward fit f(V) of thruster `i` with the dead-band, eqs. (19), (38i).
    pub fn thrust_at(&self, i: usize, voltage: f64) -> f64 {
        if voltage.abs() <= self.params.dead_band_v {
            0.0
        } else {
            cubic(&self.params.thrust_fit[i], voltage)
        }
    }

    /// Voltage the controller asks of thruster `i` for thrust `f` (before saturation).
    pub fn voltage_for(&self, i: usize, f: f64) -> f64 {
        match self.params.inverse {
            InverseMode::PrintedFit => printed_inverse(&self.params.voltage_fit[i], f),
            InverseMode::Exact => self.exact_inverse(i, f),
        }
    }

    /// The voltage whose forward thrust is closest to `f`, searched on the monotone branches of
    /// the cubic outside the dead-band; 0 V when no voltage does better than no thrust.
    fn exact_inverse(&self, i: usize, f: f64) -> f64 {
        let c = &self.params.thrust_fit[i];
        let (db, limit) = (self.params.dead_band_v, self.params.voltage_limit_v);
        let (lo_pos, hi_neg) = monotone_branches(c, db, limit);
        let candidates = [
            bisect_increasing(c, f, lo_pos, limit),
            bisect_increasing(c, f, -limit, hi_neg),
        ];
        let mut best = (0.0, f.abs());
        for v in candidates {
            let err = (cubic(c, v) - f).abs();
            if err < best.1 {
                best = (v, err);
            }
        }
        best.0
    }
}

/// c₃V³ + c₂V² + c₁V + c₀.
pub fn cubic(c: &[f64; 4], v: f64) -> f64 {
    ((c[0] * v + c[1]) * v + c[2]) * v + c[3]
}

/// Eqs. (38j)-(38k): the branch by the sign of the desired thrust.
pub fn printed_inverse(fit: &VoltageFit, f: f64) -> f64 {
    let b = if f < 0.0 { fit.negative } else { fit.positive };
    b.gain * f.abs().powf(b.exponent) + b.offset
}

/// The intervals [lo, limit] and [−limit, hi] outside the dead-band on which the cubic increases.
fn monotone_branches(c: &[f64; 4], dead_band: f64, limit: f64) -> (f64, f64) {
    // Stationary points of the cubic: 3c₃V² + 2c₂V + c₁ = 0.
    let (a, b, k) = (3.0 * c[0], 2.0 * c[1], c[2]);
    let mut lo_pos = dead_band;
    let mut hi_neg = -dead_band;
    let disc = b * b - 4.0 * a * k;
    if a != 0.0 && disc > 0.0 {
        let r1 = (-b - disc.sqrt()) / (2.0 * a);
        let r2 = (-b + disc.sqrt()) / (2.0 * a);
        for r in [r1, r2] {
            if r > lo_pos && r < limit {
                lo_pos = r;
            }
            if r < hi_neg && r > -limit {
                hi_neg = r;
            }
        }
    }
    (lo_pos, hi_neg)
}

/// Root of cubic(v) = target on [lo, hi] where the cubic increases; clamps to an end when the
/// target lies outside the branch's range.
fn bisect_increasing(c: &[f64; 4], target: f64, lo: f64, hi: f64) -> f64 {
    if lo >= hi || !target.is_finite() {
        return lo;
    }
    if target <= cubic(c, lo) {
        return lo;
    }
    if target >= cubic(c, hi) {
        return hi;
    }
    let (mut a, mut b) = (lo, hi);
    for _ in 0..60 {
        let m = 0.5 * (a + b);
        if cubic(c, m) < target { a = m } else { b = m }
    }
    0.5 * (a + b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kaxan() -> Thrusters {
        Thrusters::new(&ThrusterParams::kaxan())
    }

    #[test]
    fn thrusters_3_and_4_reach_103_newtons_at_5_volts_with_the_sign_fix() {
        let t = kaxan();
        assert!(
            (t.thrust_at(2, 5.0) - 103.2).abs() < 0.1,
            "{}",
            t.thrust_at(2, 5.0)
        );
        assert!(
            (t.thrust_at(3, -5.0) + 101.76).abs() < 0.01,
            "{}",
            t.thrust_at(3, -5.0)
        );
        // The printed −1.2560 would give only ~91 N.
        let typo = [0.7696, 0.0352, -1.2560, -0.1574];
        assert!((cubic(&typo, 5.0) - 90.6).abs() < 0.5);
    }

    #[test]
    fn the_dead_band_gives_no_thrust() {
        let t = kaxan();
        for v in [-0.5, -0.2, 0.0, 0.3, 0.5] {
            for i in 0..4 {
                assert_eq!(t.thrust_at(i, v), 0.0);
            }
        }
        assert!(t.thrust_at(0, 0.51) != 0.0);
    }

    #[test]
    fn voltages_saturate_at_the_limit() {
        let t = kaxan();
        let c = t.command(&Vector4::new(1e5, -1e5, 1e5, 0.0));
        assert!(c.voltage.iter().all(|v| v.abs() <= 5.0));
        assert!(c.saturated[0] && c.saturated[2]);
    }

    #[test]
    fn allocation_round_trips_through_t4() {
        let t = kaxan();
        let tau = Vector4::new(40.0, -12.0, 30.0, 3.5);
        let f = t.allocate(&tau);
        let back = t.generalised_force(&f);
        let back4 = Vector4::new(back[0], back[1], back[2], back[5]);
        assert!((back4 - tau).norm() < 1e-9);
    }

    #[test]
    fn the_exact_inverse_reproduces_the_forward_fit() {
        let mut p = ThrusterParams::kaxan();
        p.inverse = InverseMode::Exact;
        let t = Thrusters::new(&p);
        for i in 0..4 {
            for f in [-60.0, -20.0, -3.0, 2.0, 10.0, 50.0, 90.0] {
                let v = t.voltage_for(i, f);
                assert!(
                    (t.thrust_at(i, v) - f).abs() < 1e-6,
                    "thruster {i} f {f} v {v}"
                );
            }
        }
    }

    #[test]
    fn the_printed_inverse_is_close_to_but_not_the_forward_fit() {
        let t = kaxan();
        let v = t.voltage_for(2, 50.0);
        let f = t.thrust_at(2, v);
        assert!((f - 50.0).abs() < 5.0 && (f - 50.0).abs() > 1e-3, "{f}");
    }
}
