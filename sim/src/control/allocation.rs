//! Thrust allocation: the desired body force over the controlled DOFs → one thrust per thruster.
//!
//! The paper's T₄⁻¹ of eq. (22) needs as many thrusters as controlled DOFs. With more thrusters
//! (the BlueROV2 Heavy: 8 for 6 DOFs) the force has many allocations: the weighted
//! pseudo-inverse f = W⁻¹Bᵀ(BW⁻¹Bᵀ)⁻¹τ picks the least Σwᵢfᵢ² one, and a small QP on clarabel
//! respects each thruster's range [f_min, f_max], reporting when the demand is out of reach.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector, SMatrix, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::plant::thrusters::{MAX_THRUSTERS, ROWS_4DOF, ThrustVector, Thrusters};

/// The DOFs the control framework controls (a scenario's `control.dofs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlledDofs {
    /// x, y, z, ψ (the paper, Section 3): roll and pitch are left to the hydrostatics.
    #[default]
    XyzYaw,
    /// All six: x, y, z, ψ by the controller, roll and pitch held at zero by
    /// `control.roll_pitch_hold` (a fully actuated vehicle only).
    All,
}

impl ControlledDofs {
    pub fn is_paper(&self) -> bool {
        *self == ControlledDofs::XyzYaw
    }

    /// Rows of the generalised force [X Y Z K M N] the allocation must produce.
    pub fn rows(&self) -> &'static [usize] {
        match self {
            ControlledDofs::XyzYaw => &ROWS_4DOF,
            ControlledDofs::All => &[0, 1, 2, 3, 4, 5],
        }
    }
}

/// How the desired body force is split among the thrusters (`control.allocation`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum AllocationSpec {
    /// `direct` when thrusters and controlled DOFs are as many, `pseudo_inverse` otherwise.
    #[default]
    Auto,
    /// The inverse of the square block of the controlled rows, eq. (22) (the paper's T₄⁻¹).
    Direct,
    /// Weighted pseudo-inverse: the least Σwᵢfᵢ² allocation; `weights` null: all 1.
    PseudoInverse { weights: Option<Vec<f64>> },
    /// A QP within each thruster's thrust range: the least ρ‖Bf − τ‖² + Σwᵢ(fᵢ/sᵢ)², sᵢ the
    /// thruster's largest |thrust|; the weighted pseudo-inverse when it is within range.
    Qp {
        weights: Option<Vec<f64>>,
        /// ρ: how much more a unit of unmet force costs than a thruster at full range.
        residual_weight: f64,
        /// How much more a unit of unmet moment (N·m) costs than a unit of unmet force (N).
        moment_weight: f64,
        max_iterations: u32,
    },
}

impl AllocationSpec {
    pub fn is_auto(&self) -> bool {
        *self == AllocationSpec::Auto
    }

    /// The QP with its default weights: ρ = 10⁶ (N⁻²), moments weighted [`MOMENT_WEIGHT`].
    pub fn qp() -> Self {
        AllocationSpec::Qp {
            weights: None,
            residual_weight: 1e6,
            moment_weight: MOMENT_WEIGHT,
            max_iterations: 50,
        }
    }

    pub fn validate(&self, thrusters: usize) -> Result<(), SpecError> {
        let weights = match self {
            AllocationSpec::Auto | AllocationSpec::Direct => None,
            AllocationSpec::PseudoInverse { weights } => weights.as_ref(),
            AllocationSpec::Qp {
                weights,
                residual_weight,
                moment_weight,
                max_iterations,
            } => {
                check::in_range("residual_weight", *residual_weight, 1e-3, 1e12)?;
                check::in_range("moment_weight", *moment_weight, 1e-6, 1e6)?;
                if *max_iterations == 0 || *max_iterations > 10_000 {
                    return Err(SpecError::new("max_iterations", "must be 1 to 10000"));
                }
                weights.as_ref()
            }
        };
        if let Some(w) = weights {
            if w.len() != thrusters {
                return Err(SpecError::new(
                    "weights",
                    format!("must have one entry per thruster ({thrusters})"),
                ));
            }
            for (i, v) in w.iter().enumerate() {
                check::in_range(&format!("weights[{i}]"), *v, 1e-9, 1e9)?;
            }
        }
        Ok(())
    }
}

/// Unmet moment costs this much more per (N·m)² than unmet force per N²: 1 N·m counts as 10 N,
/// the force at a 0.1 m arm (thruster arms are 0.1-0.2 m on ROVs of this size), so a saturated
/// allocation gives up translation before attitude.
pub const MOMENT_WEIGHT: f64 = 100.0;

/// One allocation: the thrusts and how well they meet the demand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    pub thrust: ThrustVector,
    /// ‖B·f − τ‖ over the controlled rows, moment rows scaled by √`moment_weight` (QP only).
    pub residual: f64,
}

enum Method {
    /// T₄⁻¹ of the thruster chain.
    Direct,
    PseudoInverse,
    Qp(Box<QpAllocator>),
}

/// The allocation of one run (the QP's solver is built once and reused at every step).
pub struct Allocator {
    method: Method,
    rows: Vec<usize>,
    count: usize,
    /// B: the controlled rows of T (m×N), moment rows scaled by √moment_weight.
    b: DMatrix<f64>,
    row_scale: Vec<f64>,
    /// The weighted pseudo-inverse, zero columns for rows not controlled (MAX×6).
    pseudo_inverse: SMatrix<f64, MAX_THRUSTERS, 6>,
    weights: Vec<f64>,
    range: Vec<(f64, f64)>,
    /// Allocations computed, and of them those that could not meet the demand within range.
    pub calls: usize,
    pub infeasible: usize,
    pub qp_solves: usize,
}

/// A demand counts as met when ‖Bf − τ‖ ≤ this·(1 + ‖τ‖).
const FEASIBLE_TOLERANCE: f64 = 1e-6;

impl Allocator {
    /// `thrusters` validated; the controlled rows must have full rank (checked by the scenario).
    pub fn new(
        spec: &AllocationSpec,
        thrusters: &Thrusters,
        dofs: ControlledDofs,
    ) -> Result<Self, SpecError> {
        let rows = dofs.rows().to_vec();
        let count = thrusters.count();
        let t = thrusters.allocation();
        let b = DMatrix::from_fn(rows.len(), count, |r, c| t[(rows[r], c)]);
        let moment_weight = match spec {
            AllocationSpec::Qp { moment_weight, .. } => *moment_weight,
            _ => 1.0,
        };
        let row_scale: Vec<f64> = rows
            .iter()
            .map(|r| if *r >= 3 { moment_weight.sqrt() } else { 1.0 })
            .collect();
        let scaled_b = DMatrix::from_fn(rows.len(), count, |r, c| b[(r, c)] * row_scale[r]);
        let weights = match spec {
            AllocationSpec::PseudoInverse { weights: Some(w) }
            | AllocationSpec::Qp {
                weights: Some(w), ..
            } => w.clone(),
            _ => vec![1.0; count],
        };
        let square = rows.len() == count;
        let method = match spec {
            AllocationSpec::Auto if square && dofs.is_paper() => Method::Direct,
            AllocationSpec::Direct if square && dofs.is_paper() => Method::Direct,
            AllocationSpec::Direct if !square => {
                return Err(SpecError::new(
                    "allocation",
                    format!(
                        "direct needs as many thrusters ({count}) as controlled DOFs ({})",
                        rows.len()
                    ),
                ));
            }
            AllocationSpec::Qp {
                residual_weight,
                max_iterations,
                ..
            } => {
                let range: Vec<(f64, f64)> =
                    (0..count).map(|i| thrusters.thrust_range(i)).collect();
                Method::Qp(Box::new(QpAllocator::new(
                    &scaled_b,
                    &weights,
                    &range,
                    *residual_weight,
                    *max_iterations,
                )?))
            }
            _ => Method::PseudoInverse,
        };
        let compact = weighted_pseudo_inverse(&b, &weights).ok_or_else(|| {
            SpecError::new(
                "allocation",
                "the controlled rows of the allocation matrix are rank deficient",
            )
        })?;
        let mut pseudo_inverse = SMatrix::<f64, MAX_THRUSTERS, 6>::zeros();
        for (k, r) in rows.iter().enumerate() {
            for i in 0..count {
                pseudo_inverse[(i, *r)] = compact[(i, k)];
            }
        }
        Ok(Self {
            method,
            rows,
            count,
            b: scaled_b,
            row_scale,
            pseudo_inverse,
            weights,
            range: (0..count).map(|i| thrusters.thrust_range(i)).collect(),
            calls: 0,
            infeasible: 0,
            qp_solves: 0,
        })
    }

    /// The paper's T₄⁻¹ (the caller uses the thruster chain's own, bit for bit).
    pub fn is_direct(&self) -> bool {
        matches!(self.method, Method::Direct)
    }

    /// Allocate the body force τ = [X Y Z K M N] (rows not controlled are ignored).
    pub fn allocate(&mut self, body_force: &Vector6<f64>) -> Allocation {
        self.calls += 1;
        let f = self.pseudo_inverse * body_force;
        let within = (0..self.count).all(|i| f[i] >= self.range[i].0 && f[i] <= self.range[i].1);
        let demand = self.demand(body_force);
        let allocation = match &mut self.method {
            Method::Qp(qp) if !within => {
                self.qp_solves += 1;
                let solved = qp.solve(&demand).unwrap_or_else(|| clip(&f, &self.range));
                let polished = polish(&self.b, &self.weights, &self.range, &solved, &demand);
                let best = match polished {
                    Some(p)
                        if residual(&self.b, &p, &demand)
                            <= residual(&self.b, &solved, &demand) =>
                    {
                        p
                    }
                    _ => solved,
                };
                self.finish(best, &demand)
            }
            _ => self.finish(f, &demand),
        };
        let demand_norm = demand.norm();
        let out_of_range = !within && !matches!(self.method, Method::Qp(_));
        if allocation.residual > FEASIBLE_TOLERANCE * (1.0 + demand_norm) || out_of_range {
            self.infeasible += 1;
        }
        allocation
    }

    /// τ over the controlled rows, scaled as B.
    fn demand(&self, body_force: &Vector6<f64>) -> DVector<f64> {
        DVector::from_fn(self.rows.len(), |k, _| {
            body_force[self.rows[k]] * self.row_scale[k]
        })
    }

    fn finish(&self, thrust: ThrustVector, demand: &DVector<f64>) -> Allocation {
        Allocation {
            residual: residual(&self.b, &thrust, demand),
            thrust,
        }
    }

    /// The pseudo-inverse allocation clipped to each thruster's range (the baseline the QP beats).
    pub fn clipped_pseudo_inverse(&self, body_force: &Vector6<f64>) -> Allocation {
        let demand = self.demand(body_force);
        self.finish(
            clip(&(self.pseudo_inverse * body_force), &self.range),
            &demand,
        )
    }

    /// Metrics of the run's allocations.
    pub fn report(&self) -> Vec<(String, f64)> {
        let calls = self.calls.max(1) as f64;
        vec![
            (
                "allocation_infeasible_fraction".into(),
                self.infeasible as f64 / calls,
            ),
            ("allocation_qp_solves".into(), self.qp_solves as f64),
        ]
    }
}

/// ‖B·f − τ‖.
fn residual(b: &DMatrix<f64>, f: &ThrustVector, demand: &DVector<f64>) -> f64 {
    let n = b.ncols();
    let mut r = -demand.clone();
    for j in 0..n {
        for k in 0..b.nrows() {
            r[k] += b[(k, j)] * f[j];
        }
    }
    r.norm()
}

fn clip(f: &ThrustVector, range: &[(f64, f64)]) -> ThrustVector {
    ThrustVector::from_fn(|i, _| match range.get(i) {
        Some((lo, hi)) => f[i].clamp(*lo, *hi),
        None => 0.0,
    })
}

/// W⁻¹Bᵀ(BW⁻¹Bᵀ)⁻¹ (N×m); `None` when BW⁻¹Bᵀ is singular.
pub fn weighted_pseudo_inverse(b: &DMatrix<f64>, weights: &[f64]) -> Option<DMatrix<f64>> {
    let w_inv_bt = DMatrix::from_fn(b.ncols(), b.nrows(), |i, k| b[(k, i)] / weights[i]);
    let gram = b * &w_inv_bt;
    let inverse = gram.clone().cholesky()?.inverse();
    Some(w_inv_bt * inverse)
}

/// Active-set polish of a QP solution: thrusters at a bound stay there, the others take the
/// weighted pseudo-inverse of what remains of the demand; a thruster that this pushes out of its
/// range joins the bound set, until none does. `None` when no free thruster is left.
fn polish(
    b: &DMatrix<f64>,
    weights: &[f64],
    range: &[(f64, f64)],
    solution: &ThrustVector,
    demand: &DVector<f64>,
) -> Option<ThrustVector> {
    let n = b.ncols();
    let scale = |i: usize| range[i].0.abs().max(range[i].1.abs()).max(1e-9);
    let mut bound: Vec<Option<f64>> = (0..n)
        .map(|i| {
            let tol = 1e-5 * scale(i);
            if (solution[i] - range[i].0).abs() < tol {
                Some(range[i].0)
            } else if (solution[i] - range[i].1).abs() < tol {
                Some(range[i].1)
            } else {
                None
            }
        })
        .collect();
    for _ in 0..=n {
        let free: Vec<usize> = (0..n).filter(|i| bound[*i].is_none()).collect();
        if free.is_empty() {
            return None;
        }
        let mut remaining = demand.clone();
        let mut f = ThrustVector::zeros();
        for i in 0..n {
            if let Some(v) = bound[i] {
                f[i] = v;
                for k in 0..b.nrows() {
                    remaining[k] -= b[(k, i)] * v;
                }
            }
        }
        // Least squares when the free thrusters cannot span the rows: the SVD pseudo-inverse.
        let scaled = DMatrix::from_fn(b.nrows(), free.len(), |k, c| {
            b[(k, free[c])] / weights[free[c]].sqrt()
        });
        let g = scaled.pseudo_inverse(1e-12).ok()? * remaining;
        let mut worst: Option<(usize, f64, f64)> = None;
        for (c, i) in free.iter().enumerate() {
            let v = g[c] / weights[*i].sqrt();
            f[*i] = v;
            let (lo, hi) = range[*i];
            let excess = (lo - v).max(v - hi);
            if excess > 1e-12 * scale(*i) && worst.is_none_or(|w| excess > w.1) {
                worst = Some((*i, excess, if v < lo { lo } else { hi }));
            }
        }
        match worst {
            None => return Some(f),
            Some((i, _, at)) => bound[i] = Some(at),
        }
    }
    None
}

/// min ½ρ‖B·S·y − τ‖² + ½Σwᵢyᵢ² over y = S⁻¹f within the scaled ranges; only q changes per step.
struct QpAllocator {
    solver: DefaultSolver<f64>,
    /// ρ·(B·S)ᵀ (N×m): q = −ρ(BS)ᵀτ.
    gradient_map: DMatrix<f64>,
    scale: Vec<f64>,
    q: Vec<f64>,
}

impl QpAllocator {
    fn new(
        b: &DMatrix<f64>,
        weights: &[f64],
        range: &[(f64, f64)],
        residual_weight: f64,
        max_iterations: u32,
    ) -> Result<Self, SpecError> {
        let n = b.ncols();
        let scale: Vec<f64> = range
            .iter()
            .map(|(lo, hi)| lo.abs().max(hi.abs()).max(1e-9))
            .collect();
        let bs = DMatrix::from_fn(b.nrows(), n, |k, i| b[(k, i)] * scale[i]);
        let gradient_map = bs.transpose() * residual_weight;
        let mut p = &gradient_map * &bs;
        for i in 0..n {
            p[(i, i)] += weights[i];
        }
        let mut colptr = vec![0];
        let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
        for j in 0..n {
            for i in 0..=j {
                rowval.push(i);
                nzval.push(0.5 * (p[(i, j)] + p[(j, i)]));
            }
            colptr.push(rowval.len());
        }
        let p = CscMatrix::new(n, n, colptr, rowval, nzval);
        // y ≤ hi/s and −y ≤ −lo/s.
        let mut a_colptr = vec![0];
        let (mut a_rows, mut a_values) = (Vec::new(), Vec::new());
        for j in 0..n {
            a_rows.extend([j, n + j]);
            a_values.extend([1.0, -1.0]);
            a_colptr.push(a_rows.len());
        }
        let a = CscMatrix::new(2 * n, n, a_colptr, a_rows, a_values);
        let mut bounds = vec![0.0; 2 * n];
        for i in 0..n {
            bounds[i] = range[i].1 / scale[i];
            bounds[n + i] = -range[i].0 / scale[i];
        }
        let settings = DefaultSettings {
            verbose: false,
            presolve_enable: false,
            max_iter: max_iterations,
            tol_gap_abs: 1e-10,
            tol_gap_rel: 1e-10,
            tol_feas: 1e-10,
            ..DefaultSettings::default()
        };
        let q = vec![0.0; n];
        let solver = DefaultSolver::new(
            &p,
            &q,
            &a,
            &bounds,
            &[SupportedConeT::NonnegativeConeT(2 * n)],
            settings,
        )
        .map_err(|e| SpecError::new("allocation", format!("clarabel rejected the QP: {e}")))?;
        Ok(Self {
            solver,
            gradient_map,
            scale,
            q,
        })
    }

    /// The thrusts for demand τ over the controlled rows; `None` when clarabel fails.
    fn solve(&mut self, demand: &DVector<f64>) -> Option<ThrustVector> {
        let g = &self.gradient_map * demand;
        for (q, v) in self.q.iter_mut().zip(g.iter()) {
            *q = -v;
        }
        self.solver.update_q(&self.q).ok()?;
        self.solver.solve();
        let solution = &self.solver.solution;
        match solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved
                if solution.x.iter().all(|v| v.is_finite()) =>
            {
                let mut f = ThrustVector::zeros();
                for (i, y) in solution.x.iter().enumerate() {
                    f[i] = y * self.scale[i];
                }
                Some(f)
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::thruster_dynamics::ThrusterDynamics;
    use crate::plant::thrusters::{ForceCurve, InverseMode, ThrusterParams, ThrusterPlacement};

    /// A BlueROV2-Heavy-like layout with the T200 curve (±30.4 N).
    fn eight() -> Thrusters {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let h = |x: f64, y: f64, dx: f64, dy: f64| ThrusterPlacement {
            position_m: [x, y, 0.085],
            direction: [dx, dy, 0.0],
        };
        let v = |x: f64, y: f64| ThrusterPlacement {
            position_m: [x, y, 0.0],
            direction: [0.0, 0.0, -1.0],
        };
        let layout = vec![
            h(0.156, 0.111, s, -s),
            h(0.156, -0.111, s, s),
            h(-0.156, 0.111, -s, -s),
            h(-0.156, -0.111, -s, s),
            v(0.12, 0.218),
            v(0.12, -0.218),
            v(-0.12, 0.218),
            v(-0.12, -0.218),
        ];
        Thrusters::new(&ThrusterParams {
            allocation: None,
            layout,
            thrust_fit: Vec::new(),
            voltage_fit: Vec::new(),
            force_curve: vec![
                ForceCurve::Polynomial {
                    coefficients: vec![0.0, 8.9, 0.0, 176.0, 0.0, -404.1, 0.0, 389.9, 0.0, -140.3],
                };
                8
            ],
            voltage_limit_v: 1.0,
            dead_band_v: 0.0,
            inverse: InverseMode::Exact,
            dynamics: ThrusterDynamics::None,
        })
    }

    /// A small deterministic generator for test inputs.
    fn numbers(seed: u64) -> impl FnMut() -> f64 {
        let mut x = seed;
        move || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((x >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    #[test]
    fn every_allocation_reproduces_a_feasible_demand_to_1e_9() {
        let thrusters = eight();
        for spec in [
            AllocationSpec::Auto,
            AllocationSpec::PseudoInverse {
                weights: Some(vec![1.0, 2.0, 1.0, 2.0, 1.0, 1.0, 3.0, 1.0]),
            },
            AllocationSpec::qp(),
        ] {
            let mut allocator = Allocator::new(&spec, &thrusters, ControlledDofs::All).unwrap();
            let mut next = numbers(7);
            for _ in 0..200 {
                // A demand some in-range thrusts produce (some of them near their limits).
                let f = ThrustVector::from_fn(|i, _| if i < 8 { 29.0 * next() } else { 0.0 });
                let tau = thrusters.generalised_force(&f);
                let a = allocator.allocate(&tau);
                let produced = thrusters.generalised_force(&a.thrust);
                assert!(
                    (produced - tau).norm() < 1e-9,
                    "{spec:?}: {}",
                    (produced - tau).norm()
                );
                if matches!(spec, AllocationSpec::Qp { .. }) {
                    for i in 0..8 {
                        let (lo, hi) = thrusters.thrust_range(i);
                        assert!(a.thrust[i] >= lo && a.thrust[i] <= hi);
                    }
                }
            }
            if matches!(spec, AllocationSpec::Qp { .. }) {
                assert_eq!(allocator.infeasible, 0);
                assert!(
                    allocator.qp_solves > 0,
                    "some pseudo-inverses left the range"
                );
            }
        }
    }

    #[test]
    fn under_saturation_the_qp_residual_is_never_above_the_clipped_pseudo_inverse() {
        let thrusters = eight();
        let mut allocator =
            Allocator::new(&AllocationSpec::qp(), &thrusters, ControlledDofs::All).unwrap();
        let mut next = numbers(11);
        let mut strictly_better = 0;
        for _ in 0..200 {
            let tau = Vector6::from_fn(|i, _| {
                let scale = if i < 3 { 150.0 } else { 12.0 };
                scale * next()
            });
            let before = allocator.infeasible;
            let qp = allocator.allocate(&tau);
            let clipped = allocator.clipped_pseudo_inverse(&tau);
            assert!(
                qp.residual <= clipped.residual + 1e-6 * (1.0 + clipped.residual),
                "QP {} > clipped {}",
                qp.residual,
                clipped.residual
            );
            if qp.residual < clipped.residual * 0.99 {
                strictly_better += 1;
            }
            if qp.residual > 1e-3 {
                assert_eq!(allocator.infeasible, before + 1, "reported as infeasible");
            }
        }
        assert!(strictly_better > 50, "{strictly_better}");
    }

    #[test]
    fn pure_surge_uses_the_horizontal_thrusters_symmetrically() {
        let thrusters = eight();
        let mut allocator =
            Allocator::new(&AllocationSpec::Auto, &thrusters, ControlledDofs::All).unwrap();
        let a = allocator.allocate(&Vector6::new(40.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let f = a.thrust;
        assert!((f[0] - f[1]).abs() < 1e-12 && (f[0] + f[2]).abs() < 1e-12);
        let tau = thrusters.generalised_force(&f);
        assert!(
            tau[1].abs() < 1e-12 && tau[5].abs() < 1e-12,
            "no sway, no yaw: {tau}"
        );
        // The horizontals sit below the CG: the verticals cancel their pitch moment.
        assert!(tau[4].abs() < 1e-12 && f[4] != 0.0, "{f}");
    }

    #[test]
    fn a_direct_allocation_needs_a_square_block() {
        let e = Allocator::new(&AllocationSpec::Direct, &eight(), ControlledDofs::All)
            .err()
            .unwrap();
        assert_eq!(e.field, "allocation");
        let weights = AllocationSpec::PseudoInverse {
            weights: Some(vec![1.0; 3]),
        };
        assert_eq!(weights.validate(8).unwrap_err().field, "weights");
    }
}
