//! Thrusters of Section 2.4: allocation (18), the thrust model (19) and its inverse, with
//! saturation and dead-band. The Kaxan's voltage fits are eqs. (38h)-(38k); any vehicle is data:
//! N thrusters, each with a position and direction (the allocation's columns) or a given 6×N
//! matrix, and a force model (the voltage cubics, a polynomial in a normalised input such as the
//! BlueROV2 benchmark's T200 curve, or a table with linear interpolation).

use nalgebra::{Matrix4, SMatrix, SVector, Vector3, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
pub use crate::plant::thruster_dynamics::ThrusterDynamics;

/// Number of thrusters n_p of the Kaxan.
pub const THRUSTERS: usize = 4;
/// Most thrusters a vehicle may have: the loop carries vectors of this size (unused entries 0).
pub const MAX_THRUSTERS: usize = 12;
/// Most coefficients of a polynomial force curve, and most rows of a tabulated one.
pub const MAX_CURVE_POINTS: usize = 256;

/// One value per thruster; entries beyond the vehicle's count are 0.
pub type ThrustVector = SVector<f64, MAX_THRUSTERS>;

/// Layout and force models of the thrusters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrusterParams {
    /// Thrust allocation matrix T (6×N, rows X Y Z K M N), eq. (18); the Kaxan's is (38h).
    /// `null`: computed from `layout`, column i = [dᵢ; rᵢ × dᵢ].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allocation: Option<Vec<Vec<f64>>>,
    /// Position (m, body frame from the origin) and direction of each thruster.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub layout: Vec<ThrusterPlacement>,
    /// Forward fit f(V) per thruster, cubic coefficients [c₃, c₂, c₁, c₀] (N), eq. (38i): what the
    /// plant applies. Empty when `force_curve` is given.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub thrust_fit: Vec<[f64; 4]>,
    /// Inverse fit f⁻¹ per thruster, eqs. (38j)-(38k): what the controller uses (`printed_fit`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub voltage_fit: Vec<VoltageFit>,
    /// A force curve per thruster instead of the voltage cubics: thrust as a function of the
    /// thruster's input (then a normalised command, bounded by `voltage_limit_v`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub force_curve: Vec<ForceCurve>,
    /// Symmetric saturation of the input (V; for a force curve, the curve's input unit).
    pub voltage_limit_v: f64,
    /// |input| at or below this gives no thrust.
    pub dead_band_v: f64,
    /// Which inverse the controller uses (`exact` for force curves).
    pub inverse: InverseMode,
    /// How the applied thrust follows f(V): instantly (the paper), lagged and/or rate-limited.
    #[serde(default, skip_serializing_if = "ThrusterDynamics::is_none")]
    pub dynamics: ThrusterDynamics,
}

/// Where a thruster sits and where it pushes for a positive input.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrusterPlacement {
    /// r (m), body frame.
    pub position_m: [f64; 3],
    /// d, body frame (normalised before use).
    pub direction: [f64; 3],
}

/// Thrust as a function of a thruster's input u.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ForceCurve {
    /// f(u) = Σₖ cₖ·uᵏ, coefficients in ascending powers (N). The BlueROV2 benchmark's eq. (18):
    /// f(u) = −140.3u⁹ + 389.9u⁷ − 404.1u⁵ + 176.0u³ + 8.9u on u ∈ [−1, 1].
    Polynomial { coefficients: Vec<f64> },
    /// Linear interpolation between (input, thrust) rows, held at the end values outside them.
    Table { input: Vec<f64>, thrust_n: Vec<f64> },
}

impl ForceCurve {
    /// f(u).
    pub fn thrust(&self, u: f64) -> f64 {
        match self {
            ForceCurve::Polynomial { coefficients } => {
                coefficients.iter().rev().fold(0.0, |acc, c| acc * u + c)
            }
            ForceCurve::Table { input, thrust_n } => interpolate(input, thrust_n, u),
        }
    }

    fn validate(&self) -> Result<(), SpecError> {
        match self {
            ForceCurve::Polynomial { coefficients } => {
                if coefficients.is_empty() || coefficients.len() > MAX_CURVE_POINTS {
                    return Err(SpecError::new(
                        "coefficients",
                        format!("must have 1 to {MAX_CURVE_POINTS} entries"),
                    ));
                }
                check::all_finite("coefficients", coefficients)
            }
            ForceCurve::Table { input, thrust_n } => {
                if input.len() < 2 || input.len() > MAX_CURVE_POINTS {
                    return Err(SpecError::new(
                        "input",
                        format!("must have 2 to {MAX_CURVE_POINTS} rows"),
                    ));
                }
                if thrust_n.len() != input.len() {
                    return Err(SpecError::new(
                        "thrust_n",
                        "must have as many rows as input",
                    ));
                }
                check::all_finite("input", input)?;
                check::all_finite("thrust_n", thrust_n)?;
                if input.windows(2).any(|w| w[1] <= w[0]) {
                    return Err(SpecError::new("input", "must be strictly increasing"));
                }
                Ok(())
            }
        }
    }
}

/// Piecewise-linear interpolation in increasing `xs`, clamped to the end values.
fn interpolate(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let last = xs.len() - 1;
    if !(x > xs[0]) {
        return if x.is_nan() { f64::NAN } else { ys[0] };
    }
    if x >= xs[last] {
        return ys[last];
    }
    let k = xs.partition_point(|v| *v <= x) - 1;
    let s = (x - xs[k]) / (xs[k + 1] - xs[k]);
    ys[k] + s * (ys[k + 1] - ys[k])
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
    /// Solve f(V) = f_d on the monotone branches of the forward model.
    Exact,
}

/// Rows of the generalised force a DOF set controls: {X, Y, Z, N} (the paper) or all six.
pub const ROWS_4DOF: [usize; 4] = [0, 1, 2, 5];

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
            allocation: Some(vec![
                vec![1.0, 1.0, 0.0, 0.0],
                vec![0.0, 0.0, 1.0, 0.0],
                vec![0.0, 0.0, 0.0, 1.0],
                vec![0.0, 0.0, -0.07, 0.0],
                vec![-0.1, -0.1, 0.0, 0.022],
                vec![0.175, -0.215, 0.135, 0.0],
            ]),
            layout: Vec::new(),
            thrust_fit: vec![cubic_12, cubic_12, cubic_34, cubic_34],
            voltage_fit: vec![fit_12, fit_12, fit_34, fit_34],
            force_curve: Vec::new(),
            voltage_limit_v: 5.0,
            dead_band_v: 0.5,
            inverse: InverseMode::PrintedFit,
            dynamics: ThrusterDynamics::None,
        }
    }

    /// Number of thrusters N: the allocation's columns, else the layout's entries.
    pub fn count(&self) -> usize {
        match &self.allocation {
            Some(rows) => rows.first().map_or(0, Vec::len),
            None => self.layout.len(),
        }
    }

    /// Whether the force model is a curve of a normalised input (not a voltage).
    pub fn normalised_input(&self) -> bool {
        !self.force_curve.is_empty()
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        self.validate_layout()?;
        let n = self.count();
        self.validate_force_model(n)?;
        check::positive("voltage_limit_v", self.voltage_limit_v)?;
        self.dynamics.validate().map_err(|e| e.within("dynamics"))?;
        check::non_negative("dead_band_v", self.dead_band_v)?;
        if self.dead_band_v >= self.voltage_limit_v {
            return Err(SpecError::new(
                "dead_band_v",
                "must be smaller than voltage_limit_v",
            ));
        }
        Ok(())
    }

    fn validate_layout(&self) -> Result<(), SpecError> {
        for (i, p) in self.layout.iter().enumerate() {
            check::all_finite(&format!("layout[{i}].position_m"), &p.position_m)?;
            check::all_finite(&format!("layout[{i}].direction"), &p.direction)?;
            if Vector3::from(p.direction).norm() < 1e-6 {
                return Err(SpecError::new(
                    format!("layout[{i}].direction"),
                    "must be a non-zero vector",
                ));
            }
        }
        match &self.allocation {
            None if self.layout.is_empty() => Err(SpecError::new(
                "allocation",
                "give the 6×N allocation matrix or a layout of thruster positions and directions",
            )),
            None => Self::check_count(self.layout.len(), "layout"),
            Some(rows) => {
                if rows.len() != 6 {
                    return Err(SpecError::new(
                        "allocation",
                        "must have 6 rows (X, Y, Z, K, M, N)",
                    ));
                }
                let n = rows[0].len();
                Self::check_count(n, "allocation[0]")?;
                for (r, row) in rows.iter().enumerate() {
                    if row.len() != n {
                        return Err(SpecError::new(
                            format!("allocation[{r}]"),
                            format!("must have {n} entries, one per thruster, as row 0"),
                        ));
                    }
                    check::all_finite(&format!("allocation[{r}]"), row)?;
                }
                if !self.layout.is_empty() && self.layout.len() != n {
                    return Err(SpecError::new(
                        "layout",
                        format!("must have one entry per allocation column ({n})"),
                    ));
                }
                Ok(())
            }
        }
    }

    fn check_count(n: usize, field: &str) -> Result<(), SpecError> {
        if n == 0 || n > MAX_THRUSTERS {
            return Err(SpecError::new(
                field,
                format!("must describe 1 to {MAX_THRUSTERS} thrusters"),
            ));
        }
        Ok(())
    }

    fn validate_force_model(&self, n: usize) -> Result<(), SpecError> {
        if !self.force_curve.is_empty() {
            if !self.thrust_fit.is_empty() || !self.voltage_fit.is_empty() {
                return Err(SpecError::new(
                    "force_curve",
                    "give either force_curve or thrust_fit/voltage_fit, not both",
                ));
            }
            if self.force_curve.len() != n {
                return Err(SpecError::new(
                    "force_curve",
                    format!("must have one entry per thruster ({n})"),
                ));
            }
            if self.inverse != InverseMode::Exact {
                return Err(SpecError::new(
                    "inverse",
                    "must be exact with a force_curve (printed_fit needs voltage_fit)",
                ));
            }
            for (i, c) in self.force_curve.iter().enumerate() {
                c.validate()
                    .map_err(|e| e.within(&format!("force_curve[{i}]")))?;
            }
            return Ok(());
        }
        if self.thrust_fit.len() != n {
            return Err(SpecError::new(
                "thrust_fit",
                format!("must have one cubic per thruster ({n}), or give force_curve"),
            ));
        }
        for (i, c) in self.thrust_fit.iter().enumerate() {
            check::all_finite(&format!("thrust_fit[{i}]"), c)?;
        }
        if self.inverse == InverseMode::PrintedFit && self.voltage_fit.len() != n {
            return Err(SpecError::new(
                "voltage_fit",
                format!("must have one inverse fit per thruster ({n}) with inverse printed_fit"),
            ));
        }
        for (i, fit) in self.voltage_fit.iter().enumerate() {
            for (name, b) in [("negative", fit.negative), ("positive", fit.positive)] {
                let f = format!("voltage_fit[{i}].{name}");
                check::finite(&format!("{f}.gain"), b.gain)?;
                check::in_range(&format!("{f}.exponent"), b.exponent, 0.0, 10.0)?;
                check::finite(&format!("{f}.offset"), b.offset)?;
            }
        }
        Ok(())
    }

    /// T (6×MAX, columns beyond N zero): the given matrix, or [dᵢ; rᵢ × dᵢ] from the layout.
    pub fn allocation_matrix(&self) -> SMatrix<f64, 6, MAX_THRUSTERS> {
        let mut t = SMatrix::<f64, 6, MAX_THRUSTERS>::zeros();
        match &self.allocation {
            Some(rows) => {
                for (r, row) in rows.iter().enumerate().take(6) {
                    for (c, v) in row.iter().enumerate().take(MAX_THRUSTERS) {
                        t[(r, c)] = *v;
                    }
                }
            }
            None => {
                for (c, p) in self.layout.iter().enumerate().take(MAX_THRUSTERS) {
                    let column = placement_column(p);
                    t.fixed_view_mut::<6, 1>(0, c).copy_from(&column);
                }
            }
        }
        t
    }

    /// T₄: the rows {X, Y, Z, N} of a 4-thruster T.
    pub fn allocation_4dof(&self) -> Matrix4<f64> {
        let t = self.allocation_matrix();
        Matrix4::from_fn(|r, c| t[(ROWS_4DOF[r], c)])
    }

    /// Refuse an allocation that cannot produce every force and moment of the controlled `rows`.
    pub fn check_rank(&self, rows: &[usize]) -> Result<(), SpecError> {
        let t = self.allocation_matrix();
        let n = self.count();
        let b = nalgebra::DMatrix::from_fn(rows.len(), n, |r, c| t[(rows[r], c)]);
        let singular = b.clone().svd(false, false).singular_values;
        let largest = singular.iter().cloned().fold(0.0, f64::max);
        let rank = singular
            .iter()
            .filter(|s| **s > 1e-9 * largest.max(1e-300))
            .count();
        if rank < rows.len() {
            let names = ["X", "Y", "Z", "K", "M", "N"];
            let listed: Vec<&str> = rows.iter().map(|r| names[*r]).collect();
            return Err(SpecError::new(
                "allocation",
                format!(
                    "has rank {rank} over the controlled rows {{{}}}: the thrusters cannot produce every one of them (need rank {})",
                    listed.join(", "),
                    rows.len()
                ),
            ));
        }
        Ok(())
    }
}

/// Column [d; r × d] of a thruster at r pushing along the unit vector d, eq. (18).
pub fn placement_column(p: &ThrusterPlacement) -> Vector6<f64> {
    let d = Vector3::from(p.direction).normalize();
    let moment = Vector3::from(p.position_m).cross(&d);
    Vector6::new(d[0], d[1], d[2], moment[0], moment[1], moment[2])
}

/// The thruster chain, ready to evaluate: T, T₄⁻¹ and the force models.
#[derive(Debug, Clone)]
pub struct Thrusters {
    pub params: ThrusterParams,
    count: usize,
    allocation: SMatrix<f64, 6, MAX_THRUSTERS>,
    /// T₄⁻¹ when the vehicle has four thrusters and T₄ is invertible (zero otherwise).
    allocation_4dof_inverse: Matrix4<f64>,
    /// Per thruster, the inputs (−, +) where thrust stops growing away from 0: the ends of the
    /// monotone branches the inverse searches, and of the thrust range.
    branch_ends: Vec<(f64, f64)>,
}

/// One pass through the thruster chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustCommand {
    /// Desired thrust per thruster f_t,d (N), eq. (22).
    pub desired_thrust: ThrustVector,
    /// Input after the inverse model and saturation (V, or the curve's normalised input).
    pub voltage: ThrustVector,
    /// Thrust the plant receives, f(V) with the dead-band (N), eq. (19).
    pub thrust: ThrustVector,
    /// Which thrusters sit at their input limit.
    pub saturated: [bool; MAX_THRUSTERS],
}

/// Samples per branch when scanning a force model for where it stops increasing.
const BRANCH_SCAN: usize = 1000;

impl Thrusters {
    /// Validated parameters only (`ThrusterParams::validate`).
    pub fn new(params: &ThrusterParams) -> Self {
        let count = params.count().min(MAX_THRUSTERS);
        let allocation_4dof_inverse = if count == THRUSTERS {
            params
                .allocation_4dof()
                .try_inverse()
                .unwrap_or_else(Matrix4::zeros)
        } else {
            Matrix4::zeros()
        };
        let mut thrusters = Self {
            params: params.clone(),
            count,
            allocation: params.allocation_matrix(),
            allocation_4dof_inverse,
            branch_ends: Vec::new(),
        };
        thrusters.branch_ends = (0..count).map(|i| thrusters.scan_branches(i)).collect();
        thrusters
    }

    /// N.
    pub fn count(&self) -> usize {
        self.count
    }

    /// T (6×MAX, zero beyond N).
    pub fn allocation(&self) -> &SMatrix<f64, 6, MAX_THRUSTERS> {
        &self.allocation
    }

    /// τ = T·f, eq. (18), over the first min(len, N) thrusters. Column by column, in the order of
    /// nalgebra's matrix-vector product (the Kaxan's 6×4 product, bit for bit).
    pub fn generalised_force<const L: usize>(&self, thrust: &SVector<f64, L>) -> Vector6<f64> {
        let n = self.count.min(L);
        if n == 0 {
            return Vector6::zeros();
        }
        let mut tau: Vector6<f64> = self.allocation.column(0) * thrust[0];
        for j in 1..n {
            let x = thrust[j];
            for r in 0..6 {
                tau[r] += self.allocation[(r, j)] * x;
            }
        }
        tau
    }

    /// f_t,d = T₄⁻¹·τ_d over {X, Y, Z, N}, eq. (22) (four thrusters).
    pub fn allocate(&self, body_force_4dof: &Vector4<f64>) -> Vector4<f64> {
        self.allocation_4dof_inverse * body_force_4dof
    }

    /// Desired body force over {X, Y, Z, N} → T₄⁻¹ → voltages → applied thrust.
    pub fn command(&self, body_force_4dof: &Vector4<f64>) -> ThrustCommand {
        let desired = self.allocate(body_force_4dof);
        let mut padded = ThrustVector::zeros();
        padded.fixed_rows_mut::<4>(0).copy_from(&desired);
        self.drive(&padded)
    }

    /// Desired thrust per thruster → inputs (inverse model, saturation) → applied thrust.
    pub fn drive(&self, desired_thrust: &ThrustVector) -> ThrustCommand {
        let limit = self.params.voltage_limit_v;
        let mut voltage = ThrustVector::zeros();
        let mut thrust = ThrustVector::zeros();
        let mut saturated = [false; MAX_THRUSTERS];
        for i in 0..self.count {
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
            desired_thrust: *desired_thrust,
            voltage,
            thrust,
            saturated,
        }
    }

    /// Forward model of thruster `i` with the dead-band, eqs. (19), (38i).
    pub fn thrust_at(&self, i: usize, voltage: f64) -> f64 {
        if voltage.abs() <= self.params.dead_band_v {
            0.0
        } else if let Some(curve) = self.params.force_curve.get(i) {
            curve.thrust(voltage)
        } else {
            cubic(&self.params.thrust_fit[i], voltage)
        }
    }

    /// The thrust range [f_min, f_max] of thruster `i` (N): its monotone branches' ends.
    pub fn thrust_range(&self, i: usize) -> (f64, f64) {
        let (lo, hi) = self.branch_ends[i];
        (
            self.thrust_at(i, lo).min(0.0),
            self.thrust_at(i, hi).max(0.0),
        )
    }

    /// Input the controller asks of thruster `i` for thrust `f` (before saturation).
    pub fn voltage_for(&self, i: usize, f: f64) -> f64 {
        match self.params.inverse {
            InverseMode::PrintedFit => printed_inverse(&self.params.voltage_fit[i], f),
            InverseMode::Exact if self.params.force_curve.is_empty() => self.exact_inverse(i, f),
            InverseMode::Exact => self.curve_inverse(i, f),
        }
    }

    /// The voltage whose forward thrust is closest to `f`, searched on the monotone branches of
    /// the cubic outside the dead-band; 0 V when no voltage does better than no thrust.
    fn exact_inverse(&self, i: usize, f: f64) -> f64 {
        let c = &self.params.thrust_fit[i];
        let (db, limit) = (self.params.dead_band_v, self.params.voltage_limit_v);
        let (lo_pos, hi_neg) = monotone_branches(c, db, limit);
        let cubic_at = |v| cubic(c, v);
        let candidates = [
            bisect_increasing(&cubic_at, f, lo_pos, limit),
            bisect_increasing(&cubic_at, f, -limit, hi_neg),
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

    /// A force curve's input for `f` on the branch of f's sign, between the dead-band and where
    /// the curve stops increasing; 0 when no input does better than no thrust.
    fn curve_inverse(&self, i: usize, f: f64) -> f64 {
        if f.is_nan() {
            return f;
        }
        let db = self.params.dead_band_v;
        let (lo, hi) = self.branch_ends[i];
        let curve = &self.params.force_curve[i];
        let at = |v| curve.thrust(v);
        let v = if f > 0.0 {
            bisect_increasing(&at, f, db, hi)
        } else if f < 0.0 {
            bisect_increasing(&at, f, lo, -db)
        } else {
            0.0
        };
        if (at(v) - f).abs() < f.abs() { v } else { 0.0 }
    }

    /// Where thruster `i`'s thrust stops increasing away from the dead-band, each way.
    fn scan_branches(&self, i: usize) -> (f64, f64) {
        let (db, limit) = (self.params.dead_band_v, self.params.voltage_limit_v);
        let step = (limit - db) / BRANCH_SCAN as f64;
        let model = |v: f64| {
            if let Some(curve) = self.params.force_curve.get(i) {
                curve.thrust(v)
            } else {
                cubic(&self.params.thrust_fit[i], v)
            }
        };
        let end = |sign: f64| {
            let mut last = model(sign * db);
            for k in 1..=BRANCH_SCAN {
                let v = sign * (db + step * k as f64);
                let f = model(v);
                if sign * f < sign * last {
                    return sign * (db + step * (k - 1) as f64);
                }
                last = f;
            }
            sign * limit
        };
        (end(-1.0), end(1.0))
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

/// Root of f(v) = target on [lo, hi] where f increases; clamps to an end when the target lies
/// outside the branch's range.
fn bisect_increasing(f: &dyn Fn(f64) -> f64, target: f64, lo: f64, hi: f64) -> f64 {
    if lo >= hi || !target.is_finite() {
        return lo;
    }
    if target <= f(lo) {
        return lo;
    }
    if target >= f(hi) {
        return hi;
    }
    let (mut a, mut b) = (lo, hi);
    for _ in 0..60 {
        let m = 0.5 * (a + b);
        if f(m) < target { a = m } else { b = m }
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

    fn heavy_like() -> ThrusterParams {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let layout = vec![
            ThrusterPlacement {
                position_m: [0.156, 0.111, 0.085],
                direction: [s, -s, 0.0],
            },
            ThrusterPlacement {
                position_m: [0.156, -0.111, 0.085],
                direction: [s, s, 0.0],
            },
            ThrusterPlacement {
                position_m: [-0.156, 0.111, 0.085],
                direction: [-s, -s, 0.0],
            },
            ThrusterPlacement {
                position_m: [-0.156, -0.111, 0.085],
                direction: [-s, s, 0.0],
            },
            ThrusterPlacement {
                position_m: [0.12, 0.218, 0.0],
                direction: [0.0, 0.0, -1.0],
            },
            ThrusterPlacement {
                position_m: [0.12, -0.218, 0.0],
                direction: [0.0, 0.0, -1.0],
            },
            ThrusterPlacement {
                position_m: [-0.12, 0.218, 0.0],
                direction: [0.0, 0.0, -1.0],
            },
            ThrusterPlacement {
                position_m: [-0.12, -0.218, 0.0],
                direction: [0.0, 0.0, -1.0],
            },
        ];
        let t200 = ForceCurve::Polynomial {
            coefficients: vec![0.0, 8.9, 0.0, 176.0, 0.0, -404.1, 0.0, 389.9, 0.0, -140.3],
        };
        ThrusterParams {
            allocation: None,
            layout,
            thrust_fit: Vec::new(),
            voltage_fit: Vec::new(),
            force_curve: vec![t200; 8],
            voltage_limit_v: 1.0,
            dead_band_v: 0.0,
            inverse: InverseMode::Exact,
            dynamics: ThrusterDynamics::None,
        }
    }

    #[test]
    fn the_allocation_from_positions_and_directions_is_direction_over_moment_arm() {
        let p = heavy_like();
        p.validate().unwrap();
        let t = p.allocation_matrix();
        // Thruster 1: d = (c, −c, 0) at r = (0.156, 0.111, 0.085): r × d = (0.0601, 0.0601, −0.1888).
        let c = std::f64::consts::FRAC_1_SQRT_2;
        let expected = [c, -c, 0.0, 0.085 * c, 0.085 * c, -(0.156 + 0.111) * c];
        for r in 0..6 {
            assert!(
                (t[(r, 0)] - expected[r]).abs() < 1e-12,
                "row {r}: {}",
                t[(r, 0)]
            );
        }
        // Vertical thruster 5 pushes up (−z) at (0.12, 0.218, 0): K = −0.218, M = 0.12.
        assert_eq!([t[(2, 4)], t[(3, 4)], t[(4, 4)]], [-1.0, -0.218, 0.12]);
        assert!(t.columns(8, MAX_THRUSTERS - 8).iter().all(|v| *v == 0.0));
        p.check_rank(&[0, 1, 2, 3, 4, 5]).unwrap();
    }

    #[test]
    fn the_t200_curve_gives_30_4_newtons_at_full_input_and_inverts_on_its_branch() {
        let t = Thrusters::new(&heavy_like());
        assert_eq!(t.count(), 8);
        assert!((t.thrust_at(0, 1.0) - 30.4).abs() < 1e-9);
        assert!((t.thrust_at(0, -1.0) + 30.4).abs() < 1e-9);
        let (low, high) = t.thrust_range(0);
        // The curve peaks at 30.62 N near u = 0.972, above its end value.
        assert!(
            (high - 30.62).abs() < 0.01 && (low + 30.62).abs() < 0.01,
            "{low} {high}"
        );
        for f in [-30.0, -10.0, -0.5, 0.3, 5.0, 29.9] {
            let u = t.voltage_for(3, f);
            assert!((t.thrust_at(3, u) - f).abs() < 1e-9, "f {f} u {u}");
            assert!(u.abs() < 0.973);
        }
        assert_eq!(t.voltage_for(3, 0.0), 0.0);
        let c = t.drive(&ThrustVector::from_fn(
            |i, _| if i < 8 { 100.0 } else { 0.0 },
        ));
        assert!(c.saturated[..8].iter().all(|s| !s) || c.thrust[0] <= 30.62);
    }

    #[test]
    fn a_tabulated_curve_interpolates_linearly_and_holds_its_ends() {
        let curve = ForceCurve::Table {
            input: vec![-1.0, 0.0, 0.5, 1.0],
            thrust_n: vec![-20.0, 0.0, 10.0, 30.0],
        };
        assert_eq!(curve.thrust(0.25), 5.0);
        assert_eq!(curve.thrust(0.75), 20.0);
        assert_eq!(curve.thrust(-0.5), -10.0);
        assert_eq!(curve.thrust(3.0), 30.0);
        assert_eq!(curve.thrust(-3.0), -20.0);
        let mut p = heavy_like();
        p.force_curve = vec![curve; 8];
        let t = Thrusters::new(&p);
        assert!((t.thrust_at(1, t.voltage_for(1, 17.0)) - 17.0).abs() < 1e-9);
    }

    #[test]
    fn malformed_thrusters_are_refused_with_the_field_named() {
        let mut p = heavy_like();
        p.layout[2].direction = [0.0; 3];
        assert_eq!(p.validate().unwrap_err().field, "layout[2].direction");
        let mut p = heavy_like();
        p.force_curve.pop();
        assert_eq!(p.validate().unwrap_err().field, "force_curve");
        let mut p = ThrusterParams::kaxan();
        p.allocation.as_mut().unwrap()[3].push(1.0);
        assert_eq!(p.validate().unwrap_err().field, "allocation[3]");
        let mut p = ThrusterParams::kaxan();
        p.allocation.as_mut().unwrap().pop();
        assert_eq!(p.validate().unwrap_err().field, "allocation");
        let mut p = ThrusterParams::kaxan();
        p.allocation.as_mut().unwrap()[1][2] = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "allocation[1][2]");
        let mut p = heavy_like();
        p.force_curve[0] = ForceCurve::Table {
            input: vec![0.0, 0.0],
            thrust_n: vec![0.0, 1.0],
        };
        assert_eq!(p.validate().unwrap_err().field, "force_curve[0].input");
        // The Kaxan cannot produce roll and pitch moments independently: rank 4 < 6.
        let e = ThrusterParams::kaxan()
            .check_rank(&[0, 1, 2, 3, 4, 5])
            .unwrap_err();
        assert_eq!(e.field, "allocation");
        assert!(e.rule.contains("rank 4"), "{e}");
        ThrusterParams::kaxan().check_rank(&ROWS_4DOF).unwrap();
    }

    #[test]
    fn the_generalised_force_equals_the_matrix_product() {
        let t = Thrusters::new(&heavy_like());
        let f = ThrustVector::from_fn(|i, _| if i < 8 { i as f64 - 3.5 } else { 0.0 });
        let expected = t.allocation() * f;
        assert!((t.generalised_force(&f) - expected).norm() < 1e-12);
        let k = kaxan();
        let f4 = Vector4::new(12.0, -7.5, 3.25, 40.0);
        let exact = k.params.allocation_matrix().fixed_columns::<4>(0) * f4;
        assert_eq!(k.generalised_force(&f4), exact, "bit for bit");
    }
}
