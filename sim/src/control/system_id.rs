//! On-line identification, Section 3.3.2: batch prediction-error minimisation (34)-(37) of the
//! structured continuous model (17), and a recursive-least-squares change detector.
//!
//! ## The criterion
//!
//! With the whole state measured, the data Z^N of (34) are pairs (x(k), u(k)) → x(k+1) one plant
//! step h apart. We minimise the one-step-ahead prediction error of the ZOH-discretised model,
//!
//! ```text
//! θ = argmin Σ_k ‖x(k+1) − A_d(θ)·x(k) − B_d(θ)·u(k) − E_d(θ)‖²,   [A_d B_d E_d] = exp([A B E; 0 0]·h)
//! ```
//!
//! which is (37) for the innovations model of (35) with Kalman gain K = A_d (the predictor
//! ŷ(k+1|k) = A_d·y(k) + B_d·u(k) + E_d uses the measured state). It is the well-conditioned choice
//! here: a simulation (output-error) criterion would chain thousands of steps of a marginally stable
//! model (four integrators) and weight the slow position drift over the dynamics.
//!
//! Because the predictor is linear in the data, the sum depends on the data only through the
//! moments Σzzᵀ, ΣΔx·zᵀ and Σ‖Δx‖² (z = [x; u; 1], Δx = x(k+1) − x(k)), accumulated as samples
//! arrive: an identification costs the same for 100 or 100 000 samples, and clearing the data is
//! zeroing three matrices. Writing Σzzᵀ = L·Lᵀ, the criterion is ‖Φ(θ)·L − C‖²_F + const with
//! Φ = [A_d − I, B_d, E_d], a 8×13 least-squares residual minimised by Levenberg-Marquardt with
//! the analytic Jacobian ∂Φ/∂θ_i (Fréchet derivatives of the exponential, all directions in one
//! Taylor-Horner pass with scaling and squaring).
//!
//! ## The parameters
//!
//! The continuous-time structure of Section 3.3.2: the lower-right 4×4 block of A (16 parameters),
//! the lower 4×4 block of B (16) and the constant-input column, either its heave entry alone (the
//! text: "a single entry (W − B)") or its four lower entries (the authors' code). The upper rows
//! (ṗ = v) and any other entry stay as in the model the fit starts from.

use nalgebra::{DMatrix, DVector, SMatrix, SVector, Vector3, Vector4};
use serde::{Deserialize, Serialize};

use crate::control::linear_model::{
    AUGMENTED, INPUT_NAMES, INPUTS, LinearModel, STATE_NAMES, STATES, StateVector,
};
use crate::error::{SpecError, check};
use crate::linalg::one_norm;

/// Regressor z = [x; u; 1].
pub const REGRESSORS: usize = AUGMENTED;
type Regressor = SVector<f64, REGRESSORS>;
/// Φ = [A_d − I, B_d, E_d] (8×13): the increment predictor Δx̂ = Φ·z.
pub type IncrementMap = SMatrix<f64, STATES, REGRESSORS>;

/// The constant-input column's identified entries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConstantInputEntries {
    /// The heave entry only: the hydrostatic imbalance W − B (Section 3.3.2).
    Heave,
    /// All four acceleration rows (the authors' code).
    AllFour,
}

/// Which entries of the lower A and B blocks are identified.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParameterCoupling {
    /// The full 4×4 blocks: 16 + 16 parameters (Section 3.3.2).
    Full,
    /// Their diagonals only: 4 + 4 (decoupled DOF; fewer parameters for poor excitation).
    Diagonal,
}

/// The identified entries of [A B E] (rows and columns of the 8×13 augmented generator).
#[derive(Debug, Clone, PartialEq)]
pub struct ParameterStructure {
    positions: Vec<(usize, usize)>,
}

impl ParameterStructure {
    pub fn new(coupling: ParameterCoupling, constant: ConstantInputEntries) -> Self {
        let mut positions = Vec::new();
        for row in 4..STATES {
            for col in 4..STATES {
                if coupling == ParameterCoupling::Full || row == col {
                    positions.push((row, col));
                }
            }
        }
        for row in 4..STATES {
            for input in 0..INPUTS {
                if coupling == ParameterCoupling::Full || row - 4 == input {
                    positions.push((row, STATES + input));
                }
            }
        }
        match constant {
            ConstantInputEntries::Heave => positions.push((6, STATES + INPUTS)),
            ConstantInputEntries::AllFour => {
                positions.extend((4..STATES).map(|row| (row, STATES + INPUTS)))
            }
        }
        Self { positions }
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// (row, column) of parameter i in [A B E].
    pub fn position(&self, i: usize) -> (usize, usize) {
        self.positions[i]
    }

    /// θ of a model.
    pub fn parameters(&self, model: &LinearModel) -> DVector<f64> {
        let g = model.augmented();
        DVector::from_iterator(self.len(), self.positions.iter().map(|&(r, c)| g[(r, c)]))
    }

    /// The model with θ in place, other entries from `base`.
    pub fn with_parameters(&self, base: &LinearModel, theta: &DVector<f64>) -> LinearModel {
        let mut g = base.augmented();
        for (&(r, c), v) in self.positions.iter().zip(theta.iter()) {
            g[(r, c)] = *v;
        }
        LinearModel::from_augmented(&g)
    }

    /// A series name for parameter i: `ident_a_zdot_zdot`, `ident_b_zdot_Z`, `ident_e_zdot`.
    pub fn name(&self, i: usize) -> String {
        let (r, c) = self.positions[i];
        let row = STATE_NAMES[r];
        if c < STATES {
            format!("ident_a_{row}_{}", STATE_NAMES[c])
        } else if c < STATES + INPUTS {
            format!("ident_b_{row}_{}", INPUT_NAMES[c - STATES])
        } else {
            format!("ident_e_{row}")
        }
    }
}

/// The data Z^N of (34) as the sufficient statistics Σzzᵀ, ΣΔx·zᵀ, Σ‖Δx‖² of the one-step
/// predictor Δx = Φ·z, over `S` states and `R` regressors: the 4-DOF fit here
/// ([`IdentificationData`]) and the 6-DOF one (`system_id_6dof`) share it.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments<const S: usize, const R: usize> {
    /// h: the time between x(k) and x(k+1) (s).
    pub sample_time: f64,
    count: usize,
    pub(crate) zz: SMatrix<f64, R, R>,
    pub(crate) dz: SMatrix<f64, S, R>,
    dd: f64,
}

/// The 4-DOF data: 8 states, z = [x; u; 1].
pub type IdentificationData = Moments<STATES, REGRESSORS>;

impl IdentificationData {
    /// One record of Z^N: state, input held over the step, next state.
    pub fn push(&mut self, state: &StateVector, input: &Vector4<f64>, next: &StateVector) {
        self.push_increment(&regressor(state, input), &(next - state));
    }
}

impl<const S: usize, const R: usize> Moments<S, R> {
    pub fn new(sample_time: f64) -> Self {
        Self {
            sample_time,
            count: 0,
            zz: SMatrix::zeros(),
            dz: SMatrix::zeros(),
            dd: 0.0,
        }
    }

    /// One record as its regressor z and increment Δx = x(k+1) − x(k); a record with a
    /// non-finite value is left out.
    pub fn push_increment(&mut self, z: &SVector<f64, R>, dx: &SVector<f64, S>) {
        if !z.iter().chain(dx.iter()).all(|v| v.is_finite()) {
            return;
        }
        self.zz.ger(1.0, z, z, 1.0);
        self.dz.ger(1.0, dx, z, 1.0);
        self.dd += dx.norm_squared();
        self.count += 1;
    }

    pub fn clear(&mut self) {
        *self = Self::new(self.sample_time);
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Σ‖Δx − Φ·z‖² over the data (the criterion (37) of the one-step predictor).
    pub fn sum_of_squares(&self, map: &SMatrix<f64, S, R>) -> f64 {
        let zz = self.zz.symmetric_part();
        (self.dd - 2.0 * (map.component_mul(&self.dz)).sum() + (map * zz).component_mul(map).sum())
            .max(0.0)
    }

    /// Σzzᵀ = L·Lᵀ and C with ΣΔx·zᵀ = C·Lᵀ, so that the criterion is ‖Φ·L − C‖² + (Σ‖Δx‖² − ‖C‖²).
    /// Directions the data never excite (relative eigenvalue below 1e-12) are dropped.
    pub(crate) fn square_root(&self) -> (DMatrix<f64>, DMatrix<f64>, f64) {
        let zz = self.zz.symmetric_part();
        // Dynamic sizes: nalgebra's eigen-decomposition of a const-generic size needs bounds
        // its callers cannot name; the algorithm (and every operation in it) is the same.
        let scale = DVector::from_fn(R, |i, _| {
            let d = zz[(i, i)];
            if d > 0.0 { d.sqrt() } else { 1.0 }
        });
        let normalised = DMatrix::from_fn(R, R, |i, j| zz[(i, j)] / (scale[i] * scale[j]));
        let eigen = normalised.symmetric_eigen();
        let largest = eigen.eigenvalues.max().max(0.0);
        let kept: Vec<usize> = (0..R)
            .filter(|&i| eigen.eigenvalues[i] > 1e-12 * largest)
            .collect();
        let mut l = DMatrix::zeros(R, kept.len());
        let mut c = DMatrix::zeros(S, kept.len());
        for (col, &i) in kept.iter().enumerate() {
            let lambda = eigen.eigenvalues[i];
            let v = eigen.eigenvectors.column(i);
            for r in 0..R {
                l[(r, col)] = scale[r] * v[r] * lambda.sqrt();
            }
            // C = ΣΔx·zᵀ·D⁻¹·V·Λ^(−1/2).
            for s in 0..S {
                let mut acc = 0.0;
                for r in 0..R {
                    acc += self.dz[(s, r)] * v[r] / scale[r];
                }
                c[(s, col)] = acc / lambda.sqrt();
            }
        }
        let floor = self.dd - c.norm_squared();
        (l, c, floor)
    }
}

/// z = [x; u; 1].
fn regressor(state: &StateVector, input: &Vector4<f64>) -> Regressor {
    let mut z = Regressor::zeros();
    z.fixed_rows_mut::<STATES>(0).copy_from(state);
    z.fixed_rows_mut::<INPUTS>(STATES).copy_from(input);
    z[REGRESSORS - 1] = 1.0;
    z
}

/// Φ = [A_d − I, B_d, E_d] of the model discretised with step h.
pub fn increment_map(model: &LinearModel, h: f64) -> IncrementMap {
    let phi = crate::linalg::expm(&(model.augmented() * h));
    let mut map: IncrementMap = phi.fixed_view::<STATES, REGRESSORS>(0, 0).into_owned();
    for i in 0..STATES {
        map[(i, i)] -= 1.0;
    }
    map
}

/// Φ and ∂Φ/∂θ_i for each parameter position (r_i, c_i) of the generator, i.e. the Fréchet
/// derivatives L(Γh, h·e_r·e_cᵀ) of the exponential: Taylor-Horner on Γh/2^s with
/// ‖Γh/2^s‖₁ ≤ 1/2 to a truncation error below 1e-18, then s squarings. Only the upper 8 rows are
/// carried: the lower 5 rows of exp(Γh) are [0 I] and those of every derivative are zero.
pub fn increment_map_with_derivatives(
    model: &LinearModel,
    h: f64,
    structure: &ParameterStructure,
    derivatives: &mut Vec<IncrementMap>,
) -> IncrementMap {
    type Square = SMatrix<f64, STATES, STATES>;
    type Side = SMatrix<f64, STATES, { INPUTS + 1 }>;
    let generator = model.augmented() * h;
    let norm = one_norm(&generator);
    let squarings = if norm > 0.5 {
        (norm / 0.5).log2().ceil() as i32
    } else {
        0
    };
    let factor = 2f64.powi(-squarings);
    let f: Square = generator.fixed_view::<STATES, STATES>(0, 0) * factor;
    let g: Side = generator.fixed_view::<STATES, { INPUTS + 1 }>(0, STATES) * factor;
    let scaled_norm = norm * factor;
    let mut order = 1;
    let mut bound = scaled_norm;
    while order < 30 && bound > 1e-18 {
        order += 1;
        bound *= scaled_norm / order as f64;
    }
    // T = [tf tg; 0 I] and dT_i = [df_i dg_i; 0 0].
    let n = structure.len();
    let mut tf = Square::identity();
    let mut tg = Side::zeros();
    let mut df = vec![Square::zeros(); n];
    let mut dg = vec![Side::zeros(); n];
    let step = h * factor;
    for k in (1..=order).rev() {
        let inv_k = 1.0 / k as f64;
        for i in 0..n {
            let (r, c) = structure.position(i);
            // E_i·T: row r is step·(row c of T).
            let mut new_df = f * df[i];
            let mut new_dg = f * dg[i];
            if c < STATES {
                for j in 0..STATES {
                    new_df[(r, j)] += step * tf[(c, j)];
                }
                for j in 0..INPUTS + 1 {
                    new_dg[(r, j)] += step * tg[(c, j)];
                }
            } else {
                new_dg[(r, c - STATES)] += step;
            }
            df[i] = new_df * inv_k;
            dg[i] = new_dg * inv_k;
        }
        // T ← I + X·T/k with X·T = [f·tf, f·tg + g].
        let new_tf = Square::identity() + f * tf * inv_k;
        let new_tg = (f * tg + g) * inv_k;
        tf = new_tf;
        tg = new_tg;
    }
    for _ in 0..squarings {
        for i in 0..n {
            let (a, b) = (df[i], dg[i]);
            df[i] = a * tf + tf * a;
            dg[i] = a * tg + b + tf * b;
        }
        tg = tf * tg + tg;
        tf = tf * tf;
    }
    derivatives.clear();
    for i in 0..n {
        let mut d = IncrementMap::zeros();
        d.fixed_view_mut::<STATES, STATES>(0, 0).copy_from(&df[i]);
        d.fixed_view_mut::<STATES, { INPUTS + 1 }>(0, STATES)
            .copy_from(&dg[i]);
        derivatives.push(d);
    }
    let mut map = IncrementMap::zeros();
    map.fixed_view_mut::<STATES, STATES>(0, 0)
        .copy_from(&(tf - Square::identity()));
    map.fixed_view_mut::<STATES, { INPUTS + 1 }>(0, STATES)
        .copy_from(&tg);
    map
}

/// Options of the prediction-error fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PemSettings {
    /// Levenberg-Marquardt iterations at most. Default 30 (warm starts converge in 2-6).
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the criterion by less than this fraction. Default 1e-10.
    pub tolerance: f64,
    /// Also try the finite-difference (equation-error) fit of the accelerations as a starting
    /// point, and start from whichever of it and the current model fits the batch better.
    /// Default true: it lands next to the optimum after a payload change, where the current model
    /// is far off.
    pub finite_difference_start: bool,
}

impl Default for PemSettings {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            tolerance: 1e-10,
            finite_difference_start: true,
        }
    }
}

impl PemSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.max_iterations == 0 || self.max_iterations > 1000 {
            return Err(SpecError::new("max_iterations", "must be 1 to 1000"));
        }
        check::in_range("tolerance", self.tolerance, 1e-16, 1e-2)
    }
}

/// A finished fit.
#[derive(Debug, Clone, PartialEq)]
pub struct PemFit {
    pub model: LinearModel,
    /// Criterion (37) of the model the fit started from, Σ‖e‖² over the batch.
    pub initial_cost: f64,
    /// Criterion of the fitted model.
    pub cost: f64,
    /// Accepted Levenberg-Marquardt steps.
    pub iterations: usize,
    /// Whether the start was the finite-difference estimate rather than the given model.
    pub started_from_finite_differences: bool,
}

/// Minimise (37) over the structured parameters, starting from `initial` (the current model).
/// `None` without data.
pub fn fit(
    data: &IdentificationData,
    initial: &LinearModel,
    structure: &ParameterStructure,
    settings: &PemSettings,
) -> Option<PemFit> {
    if data.is_empty() || structure.is_empty() {
        return None;
    }
    let (l, c, floor) = data.square_root();
    if l.ncols() == 0 {
        return None;
    }
    let problem = PemProblem {
        sample_time: data.sample_time,
        l,
        c,
        initial,
        structure,
    };
    let initial_theta = structure.parameters(initial);
    let initial_cost = problem.cost(&initial_theta);
    let (mut theta, mut cost, started_from_finite_differences) =
        problem.starting_point(data, settings, initial_theta, initial_cost);
    let mut derivatives = Vec::with_capacity(structure.len());
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..settings.max_iterations {
        let (jacobian, r) = problem.linearise(&theta, &mut derivatives);
        let Some((candidate, candidate_cost)) =
            problem.damped_step(&jacobian, &r, &theta, cost, &mut lambda)
        else {
            break;
        };
        let decrease = cost - candidate_cost;
        theta = candidate;
        cost = candidate_cost;
        iterations += 1;
        if decrease <= settings.tolerance * (cost + floor.max(0.0)) {
            break;
        }
    }
    Some(PemFit {
        model: structure.with_parameters(initial, &theta),
        initial_cost: initial_cost + floor.max(0.0),
        cost: cost + floor.max(0.0),
        iterations,
        started_from_finite_differences,
    })
}

/// Criterion (37) of a batch in its square-root form: the residual of a model is `Φ·L − C`.
struct PemProblem<'a> {
    sample_time: f64,
    l: DMatrix<f64>,
    c: DMatrix<f64>,
    initial: &'a LinearModel,
    structure: &'a ParameterStructure,
}

impl PemProblem<'_> {
    fn residual(&self, map: &IncrementMap) -> DMatrix<f64> {
        let m = DMatrix::from_column_slice(STATES, REGRESSORS, map.as_slice());
        &m * &self.l - &self.c
    }

    fn cost(&self, theta: &DVector<f64>) -> f64 {
        let model = self.structure.with_parameters(self.initial, theta);
        if !model.is_finite() {
            return f64::INFINITY;
        }
        self.residual(&increment_map(&model, self.sample_time))
            .norm_squared()
    }

    /// The given model's parameters, or the finite-difference estimate when asked for and better.
    fn starting_point(
        &self,
        data: &IdentificationData,
        settings: &PemSettings,
        theta: DVector<f64>,
        cost: f64,
    ) -> (DVector<f64>, f64, bool) {
        let candidate = settings
            .finite_difference_start
            .then(|| finite_difference_estimate(data, self.initial, self.structure));
        if let Some(candidate) = candidate.flatten() {
            let candidate_cost = self.cost(&candidate);
            if candidate_cost < cost {
                return (candidate, candidate_cost, true);
            }
        }
        (theta, cost, false)
    }

    /// The residual at `theta` and its Jacobian in the parameters (from the analytic derivatives
    /// of the exponential).
    fn linearise(
        &self,
        theta: &DVector<f64>,
        derivatives: &mut Vec<IncrementMap>,
    ) -> (DMatrix<f64>, DVector<f64>) {
        let model = self.structure.with_parameters(self.initial, theta);
        let map =
            increment_map_with_derivatives(&model, self.sample_time, self.structure, derivatives);
        let r = self.residual(&map);
        let mut jacobian = DMatrix::zeros(r.len(), self.structure.len());
        for (i, d) in derivatives.iter().enumerate() {
            let column = DMatrix::from_column_slice(STATES, REGRESSORS, d.as_slice()) * &self.l;
            jacobian.column_mut(i).copy_from_slice(column.as_slice());
        }
        (jacobian, DVector::from_column_slice(r.as_slice()))
    }

    /// One Levenberg-Marquardt step: raise the damping `lambda` until a step lowers the cost (then
    /// relax it), or give up at 1e12.
    fn damped_step(
        &self,
        jacobian: &DMatrix<f64>,
        r: &DVector<f64>,
        theta: &DVector<f64>,
        cost: f64,
        lambda: &mut f64,
    ) -> Option<(DVector<f64>, f64)> {
        let n = self.structure.len();
        let normal = jacobian.transpose() * jacobian;
        let gradient = jacobian.transpose() * r;
        let diagonal_max = normal.diagonal().max().max(f64::MIN_POSITIVE);
        while *lambda < 1e12 {
            let mut damped = normal.clone();
            for i in 0..n {
                damped[(i, i)] += *lambda * (normal[(i, i)] + 1e-12 * diagonal_max);
            }
            let Some(cholesky) = damped.cholesky() else {
                *lambda *= 4.0;
                continue;
            };
            let step = -cholesky.solve(&gradient);
            let candidate = theta + &step;
            let candidate_cost = self.cost(&candidate);
            if candidate_cost < cost {
                *lambda = (*lambda / 3.0).max(1e-12);
                return Some((candidate, candidate_cost));
            }
            *lambda *= 4.0;
        }
        None
    }
}

/// Equation-error fit of the accelerations: each acceleration row ∆v/h ≈ [A B E]_row·z by linear
/// least squares over its identified entries (others fixed), with a tiny ridge towards `initial`
/// so that directions the data do not excite keep their current values.
pub fn finite_difference_estimate(
    data: &IdentificationData,
    initial: &LinearModel,
    structure: &ParameterStructure,
) -> Option<DVector<f64>> {
    let h = data.sample_time;
    let zz = data.zz.symmetric_part();
    let generator = initial.augmented();
    let mut theta = structure.parameters(initial);
    for row in 4..STATES {
        let indices: Vec<usize> = (0..structure.len())
            .filter(|&i| structure.position(i).0 == row)
            .collect();
        if indices.is_empty() {
            continue;
        }
        let columns: Vec<usize> = indices.iter().map(|&i| structure.position(i).1).collect();
        let free: Vec<usize> = (0..REGRESSORS).filter(|c| !columns.contains(c)).collect();
        let k = columns.len();
        let mut normal = DMatrix::from_fn(k, k, |a, b| zz[(columns[a], columns[b])]);
        let mut rhs = DVector::from_fn(k, |a, _| {
            let fixed: f64 = free
                .iter()
                .map(|&f| zz[(columns[a], f)] * generator[(row, f)])
                .sum();
            data.dz[(row, columns[a])] / h - fixed
        });
        let ridge = 1e-9 * (normal.trace() / k as f64).max(f64::MIN_POSITIVE);
        for a in 0..k {
            let mu = 1e-9 * normal[(a, a)] + ridge;
            normal[(a, a)] += mu;
            rhs[a] += mu * generator[(row, columns[a])];
        }
        let solution = normal.cholesky()?.solve(&rhs);
        for (a, &i) in indices.iter().enumerate() {
            theta[i] = solution[a];
        }
    }
    theta.iter().all(|v| v.is_finite()).then_some(theta)
}

/// Options of the RLS change detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RlsSettings {
    /// Forgetting factor λ per data sample (0.01 s). Default 0.99: a memory of about 1 s, so the
    /// estimates follow the vehicle's manoeuvres and a change stands out against recent data.
    pub forgetting_factor: f64,
    /// CUSUM drift per DOF [surge sway heave yaw] (m/s², rad/s²): a-priori acceleration errors
    /// below it count as ordinary model mismatch. Default [0.05, 0.05, 0.05, 0.1] (the sphere's
    /// net weight gives 0.25 m/s² in heave).
    pub cusum_drift: [f64; 4],
    /// CUSUM alarm threshold per DOF (m/s, rad/s): the integrated excess error. Default 0.02 each
    /// (0.1 s of a 0.25 m/s² jump).
    pub cusum_threshold: [f64; 4],
    /// After an alarm no new alarm for this long (s). Default 2: the estimator re-converges.
    pub holdoff_s: f64,
    /// Scale of the force regressor (N): the RLS regresses on [v, τ/scale, 1]. Default 100 (the
    /// thrusters' range), so the three regressors are of one size.
    pub force_scale_n: f64,
}

impl Default for RlsSettings {
    fn default() -> Self {
        Self {
            forgetting_factor: 0.99,
            cusum_drift: [0.05, 0.05, 0.05, 0.1],
            cusum_threshold: [0.02; 4],
            holdoff_s: 2.0,
            force_scale_n: 100.0,
        }
    }
}

impl RlsSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        check::in_range("forgetting_factor", self.forgetting_factor, 0.5, 1.0)?;
        for i in 0..4 {
            check::positive(&format!("cusum_drift[{i}]"), self.cusum_drift[i])?;
            check::positive(&format!("cusum_threshold[{i}]"), self.cusum_threshold[i])?;
        }
        check::non_negative("holdoff_s", self.holdoff_s)?;
        check::positive("force_scale_n", self.force_scale_n)
    }
}

/// Per-DOF recursive least squares with forgetting on the decoupled acceleration model
/// v̇_j = a_j·v_j + b_j·τ_j + c_j, and a two-sided CUSUM on its a-priori prediction errors: an
/// abrupt change of the coefficients (a pickup: c_z jumps by (W − B)/m, b_z drops with the mass)
/// shows as a persistent error before the estimator re-adapts.
#[derive(Debug, Clone)]
pub struct RlsChangeDetector {
    settings: RlsSettings,
    coefficients: [Vector3<f64>; 4],
    covariance: [SMatrix<f64, 3, 3>; 4],
    cusum_high: [f64; 4],
    cusum_low: [f64; 4],
    last_alarm: Option<f64>,
    /// Covariance cap: without excitation P would grow as λ^(−k) (wind-up).
    max_covariance: f64,
}

impl RlsChangeDetector {
    pub fn new(settings: &RlsSettings, model: &LinearModel) -> Self {
        let mut this = Self {
            settings: settings.clone(),
            coefficients: [Vector3::zeros(); 4],
            covariance: [SMatrix::identity(); 4],
            cusum_high: [0.0; 4],
            cusum_low: [0.0; 4],
            last_alarm: None,
            max_covariance: 1e4,
        };
        this.restart(model);
        this
    }

    /// Start again from a model's diagonal coefficients, with a fresh covariance.
    pub fn restart(&mut self, model: &LinearModel) {
        for j in 0..4 {
            self.coefficients[j] = Vector3::new(
                model.a[(4 + j, 4 + j)],
                model.b[(4 + j, j)] * self.settings.force_scale_n,
                model.e[4 + j],
            );
            self.covariance[j] = SMatrix::identity() * 10.0;
        }
        self.cusum_high = [0.0; 4];
        self.cusum_low = [0.0; 4];
    }

    /// The current coefficients [a, b·scale, c] per DOF.
    pub fn coefficients(&self) -> &[Vector3<f64>; 4] {
        &self.coefficients
    }

    /// One data record (h apart); `true` when an abrupt change is detected at `time`.
    pub fn push(
        &mut self,
        time: f64,
        state: &StateVector,
        input: &Vector4<f64>,
        next: &StateVector,
        h: f64,
    ) -> bool {
        let lambda = self.settings.forgetting_factor;
        let mut alarm = false;
        for j in 0..4 {
            let phi = Vector3::new(state[4 + j], input[j] / self.settings.force_scale_n, 1.0);
            let y = (next[4 + j] - state[4 + j]) / h;
            if !(phi.iter().all(|v| v.is_finite()) && y.is_finite()) {
                continue;
            }
            let error = y - phi.dot(&self.coefficients[j]);
            let drift = self.settings.cusum_drift[j];
            self.cusum_high[j] = (self.cusum_high[j] + (error - drift) * h).max(0.0);
            self.cusum_low[j] = (self.cusum_low[j] + (-error - drift) * h).max(0.0);
            if self.cusum_high[j].max(self.cusum_low[j]) > self.settings.cusum_threshold[j] {
                alarm = true;
            }
            let p = &self.covariance[j];
            let p_phi = p * phi;
            let gain = p_phi / (lambda + phi.dot(&p_phi));
            self.coefficients[j] += gain * error;
            let mut next_p = p - gain * p_phi.transpose();
            if next_p.trace() < self.max_covariance {
                next_p /= lambda;
            }
            self.covariance[j] = next_p.symmetric_part();
        }
        if alarm {
            let held_off = self
                .last_alarm
                .is_some_and(|t| time - t < self.settings.holdoff_s);
            self.cusum_high = [0.0; 4];
            self.cusum_low = [0.0; 4];
            if held_off {
                return false;
            }
            self.last_alarm = Some(time);
            // Re-learn quickly after the change.
            for p in &mut self.covariance {
                *p = SMatrix::identity() * 10.0;
            }
        }
        alarm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::body::RigidBody;
    use crate::plant::payload::PayloadParams;
    use crate::plant::vehicle::{Environment, VehicleParams};

    fn kaxan() -> RigidBody {
        let env = Environment::default();
        RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
    }

    fn kaxan_with_sphere() -> RigidBody {
        let env = Environment::default();
        kaxan().with_payload(&PayloadParams::paper_sphere().contribution(&env), &env)
    }

    /// A coupled "true" model: the ROV with the sphere plus cross terms in A and B.
    fn coupled_truth() -> LinearModel {
        let mut m = LinearModel::from_body(&kaxan_with_sphere());
        m.a[(4, 7)] = 0.03;
        m.a[(5, 4)] = -0.02;
        m.a[(7, 6)] = 0.05;
        m.b[(4, 3)] = -0.001;
        m.b[(6, 0)] = 0.0004;
        m
    }

    /// A rich, deterministic input: sums of sines per channel.
    fn excitation(t: f64) -> Vector4<f64> {
        Vector4::new(
            40.0 * (0.7 * t).sin() + 15.0 * (2.3 * t).sin(),
            35.0 * (0.9 * t + 1.0).sin() + 10.0 * (3.1 * t).cos(),
            50.0 * (0.5 * t + 2.0).sin() + 20.0 * (1.7 * t).sin(),
            6.0 * (1.1 * t).sin() + 3.0 * (4.3 * t).cos(),
        )
    }

    fn simulate(truth: &LinearModel, seconds: f64, h: f64) -> IdentificationData {
        let discrete = truth.discretise(h);
        let mut data = IdentificationData::new(h);
        let mut x = StateVector::zeros();
        for k in 0..(seconds / h) as usize {
            let u = excitation(k as f64 * h);
            let next = discrete.step(&x, &u);
            data.push(&x, &u, &next);
            x = next;
        }
        data
    }

    #[test]
    fn the_analytic_jacobian_matches_finite_differences_of_the_exponential() {
        let model = coupled_truth();
        let structure =
            ParameterStructure::new(ParameterCoupling::Full, ConstantInputEntries::AllFour);
        for h in [0.01, 0.1, 3.0] {
            let mut derivatives = Vec::new();
            let map = increment_map_with_derivatives(&model, h, &structure, &mut derivatives);
            assert!(
                (map - increment_map(&model, h)).abs().max() < 1e-13,
                "h {h}"
            );
            let theta = structure.parameters(&model);
            for i in 0..structure.len() {
                let step = 1e-5 * theta[i].abs().max(1e-2);
                let mut plus = theta.clone();
                plus[i] += step;
                let mut minus = theta.clone();
                minus[i] -= step;
                let fd = (increment_map(&structure.with_parameters(&model, &plus), h)
                    - increment_map(&structure.with_parameters(&model, &minus), h))
                    / (2.0 * step);
                let scale = fd.abs().max().max(1e-12);
                assert!(
                    (fd - derivatives[i]).abs().max() < 1e-6 * scale + 1e-12,
                    "h {h}, {}",
                    structure.name(i)
                );
            }
        }
    }

    #[test]
    fn the_moment_form_equals_the_sum_of_squared_prediction_errors() {
        let truth = coupled_truth();
        let data = simulate(&truth, 5.0, 0.01);
        let other = LinearModel::from_body(&kaxan());
        let discrete = other.discretise(0.01);
        let truth_discrete = truth.discretise(0.01);
        let mut direct = 0.0;
        let mut x = StateVector::zeros();
        for k in 0..500 {
            let u = excitation(k as f64 * 0.01);
            let next = truth_discrete.step(&x, &u);
            direct += (next - discrete.step(&x, &u)).norm_squared();
            x = next;
        }
        let moments = data.sum_of_squares(&increment_map(&other, 0.01));
        assert!(
            (moments - direct).abs() < 1e-9 * direct,
            "{moments} vs {direct}"
        );
    }

    #[test]
    fn pem_recovers_a_known_linear_model_from_simulated_data() {
        let truth = coupled_truth();
        let data = simulate(&truth, 30.0, 0.01);
        let start = LinearModel::from_body(&kaxan());
        for constant in [ConstantInputEntries::Heave, ConstantInputEntries::AllFour] {
            let structure = ParameterStructure::new(ParameterCoupling::Full, constant);
            for finite_difference_start in [false, true] {
                let settings = PemSettings {
                    finite_difference_start,
                    ..PemSettings::default()
                };
                let fit = fit(&data, &start, &structure, &settings).unwrap();
                let found = structure.parameters(&fit.model);
                let expected = structure.parameters(&truth);
                for i in 0..structure.len() {
                    let tolerance = 1e-6 * expected.abs().max() + 1e-7 * expected[i].abs();
                    assert!(
                        (found[i] - expected[i]).abs() < tolerance.max(1e-9),
                        "{} ({constant:?}, fd {finite_difference_start}): {} vs {}",
                        structure.name(i),
                        found[i],
                        expected[i]
                    );
                }
                assert!(
                    fit.cost < 1e-10 * fit.initial_cost && fit.initial_cost > 1e-3,
                    "{} {}",
                    fit.cost,
                    fit.initial_cost
                );
            }
        }
    }

    #[test]
    fn cleared_data_is_empty_and_unexcited_parameters_keep_their_values() {
        let truth = LinearModel::from_body(&kaxan_with_sphere());
        let discrete = truth.discretise(0.01);
        let mut data = IdentificationData::new(0.01);
        let mut x = StateVector::zeros();
        // Only heave is excited.
        for k in 0..2000 {
            let u = Vector4::new(0.0, 0.0, 40.0 * (0.01 * k as f64).sin(), 0.0);
            let next = discrete.step(&x, &u);
            data.push(&x, &u, &next);
            x = next;
        }
        let start = LinearModel::from_body(&kaxan());
        let structure =
            ParameterStructure::new(ParameterCoupling::Full, ConstantInputEntries::Heave);
        let fitted = fit(&data, &start, &structure, &PemSettings::default())
            .unwrap()
            .model;
        assert!(
            (fitted.a[(6, 6)] - truth.a[(6, 6)]).abs() < 1e-6,
            "{}",
            fitted.a[(6, 6)]
        );
        assert!((fitted.b[(6, 2)] - truth.b[(6, 2)]).abs() < 1e-8);
        assert!((fitted.e[6] - truth.e[6]).abs() < 1e-6);
        // Surge never moved: its gain is where it started.
        assert!(
            (fitted.b[(4, 0)] - start.b[(4, 0)]).abs() < 1e-9,
            "{}",
            fitted.b[(4, 0)]
        );
        data.clear();
        assert!(
            data.is_empty() && fit(&data, &start, &structure, &PemSettings::default()).is_none()
        );
    }

    #[test]
    fn rls_flags_an_abrupt_parameter_change_within_one_second() {
        let before = LinearModel::from_body(&kaxan());
        let after = LinearModel::from_body(&kaxan_with_sphere());
        let (d_before, d_after) = (before.discretise(0.01), after.discretise(0.01));
        let mut detector = RlsChangeDetector::new(&RlsSettings::default(), &before);
        let mut x = StateVector::zeros();
        let change_time = 20.0;
        let mut alarms = Vec::new();
        for k in 0..4000 {
            let t = k as f64 * 0.01;
            // A feedback-like input that keeps the vehicle moving and bounded.
            let u =
                excitation(t) - Vector4::new(30.0 * x[0], 30.0 * x[1], 30.0 * x[2], 10.0 * x[3]);
            let next = if t < change_time {
                d_before.step(&x, &u)
            } else {
                d_after.step(&x, &u)
            };
            if detector.push(t, &x, &u, &next, 0.01) {
                alarms.push(t);
            }
            x = next;
        }
        assert!(!alarms.is_empty(), "no alarm");
        assert!(
            alarms[0] >= change_time && alarms[0] < change_time + 1.0,
            "alarms {alarms:?}"
        );
        assert_eq!(alarms.len(), 1, "false alarms: {alarms:?}");
        // The heave offset has been learnt.
        let c = detector.coefficients()[2][2];
        assert!((c - after.e[6]).abs() < 0.01, "{c} vs {}", after.e[6]);
    }

    #[test]
    fn parameter_names_say_what_they_are() {
        let s = ParameterStructure::new(ParameterCoupling::Full, ConstantInputEntries::Heave);
        assert_eq!(s.len(), 33);
        assert_eq!(s.name(10), "ident_a_zdot_zdot");
        assert_eq!(s.name(16 + 10), "ident_b_zdot_Z");
        assert_eq!(s.name(32), "ident_e_zdot");
        assert_eq!(
            ParameterStructure::new(ParameterCoupling::Diagonal, ConstantInputEntries::AllFour)
                .len(),
            12
        );
    }
}
