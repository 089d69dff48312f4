//! The MPC's quadratic program: condensed prediction (31)-(33), cost (27)-(29) and its solution,
//! in closed form when no constraint binds and with clarabel otherwise.
//!
//! Decision variables are the c moves z = [Δu(k) … Δu(k+c−1)] (Δu = 0 beyond the control
//! horizon). With the free response e = S_x·x + S_u,1·u(k−1) + H_w·1 − r (stacked over k+1..k+p),
//!
//! ```text
//! J(z) = ‖W_y(S_u·z + e)‖² + ‖W_Δu·z‖² = zᵀ·H·z + 2·zᵀ·S_uᵀQ·e + const,
//! H = S_uᵀ·Q·S_u + R_Δ,   Q = W_y²,   R_Δ = W_Δu²
//! ```
//!
//! (the weights multiply the error before squaring, as in (28)-(29)). Everything that depends only
//! on the model is built once per model: S_x, S_u,1, S_u, H_w·1, H, the unconstrained gain
//! K = H⁻¹·S_uᵀQ (so z* = −K·e) and, when constraints are on, one clarabel solver whose P and
//! sparsity never change; per step only q, b and (if the attitude moved) the values of A change.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector, Matrix4, SMatrix, SVector, Vector4};

use crate::control::linear_model::{DiscreteModel, INPUTS, STATES, StateVector};

/// Condensed prediction over p steps with c moves, eqs. (32)-(33) with C_d = I and w ≡ 1.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// p.
    pub horizon: usize,
    /// c.
    pub moves: usize,
    /// S_x (8p×8), eq. (33a).
    pub state: DMatrix<f64>,
    /// S_u,1 (8p×4), eq. (33a).
    pub last_input: DMatrix<f64>,
    /// S_u (8p×4c): the first c block columns of (33b).
    pub moves_matrix: DMatrix<f64>,
    /// H_w·[1 … 1]ᵀ (8p), eq. (33c) for the constant w = 1.
    pub constant: DVector<f64>,
}

impl Prediction {
    /// Eqs. (31)-(33): block row i (1-based) is y(k+i); block (i, j) of S_u is Σ_{h<i−j} A^h·B.
    pub fn new(model: &DiscreteModel, horizon: usize, moves: usize) -> Self {
        let (state, last_input, moves_matrix, constant) =
            condensed_prediction(&model.a, &model.b, &model.e, horizon, moves);
        Self {
            horizon,
            moves,
            state,
            last_input,
            moves_matrix,
            constant,
        }
    }

    /// Stacked outputs y(k+1..k+p) for x(k), u(k−1) and the moves, eq. (32).
    pub fn predict(
        &self,
        state: &StateVector,
        last_input: &Vector4<f64>,
        moves: &DVector<f64>,
    ) -> DVector<f64> {
        &self.state * state
            + &self.last_input * last_input
            + &self.moves_matrix * moves
            + &self.constant
    }
}

/// The stacked matrices of the condensed prediction (32)-(33) of any model x⁺ = A·x + B·u + E
/// with C_d = I and w ≡ 1, over `horizon` steps with `moves` moves: (S_x, S_u,1, S_u, H_w·1).
/// Block row i (1-based) is x(k+i); block (i, j) of S_u is Γ_{i−j} = Σ_{h<i−j} A^h·B. Shared by
/// the 4-DOF MPC ([`Prediction`]) and the 12-state one (`mpc_6dof`).
pub fn condensed_prediction<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
    e: &SVector<f64, N>,
    horizon: usize,
    moves: usize,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DVector<f64>) {
    let (n, m) = (N, M);
    let mut state = DMatrix::zeros(n * horizon, n);
    let mut last_input = DMatrix::zeros(n * horizon, m);
    let mut moves_matrix = DMatrix::zeros(n * horizon, m * moves);
    let mut constant = DVector::zeros(n * horizon);
    // Γ_i = Σ_{h<i} A^h·B and its constant-input counterpart, built by the recursion.
    let mut gammas: Vec<SMatrix<f64, N, M>> = Vec::with_capacity(horizon + 1);
    gammas.push(SMatrix::zeros());
    let mut power = SMatrix::<f64, N, N>::identity();
    let mut gamma_w = SVector::<f64, N>::zeros();
    for i in 1..=horizon {
        let gamma = gammas[i - 1] + power * b;
        gamma_w += power * e;
        power *= a;
        gammas.push(gamma);
        let row = n * (i - 1);
        state.view_mut((row, 0), (n, n)).copy_from(&power);
        last_input.view_mut((row, 0), (n, m)).copy_from(&gamma);
        constant.rows_mut(row, n).copy_from(&gamma_w);
    }
    for i in 1..=horizon {
        for j in 0..moves.min(i) {
            moves_matrix
                .view_mut((n * (i - 1), m * j), (n, m))
                .copy_from(&gammas[i - j]);
        }
    }
    (state, last_input, moves_matrix, constant)
}

/// Weights and constraints of the QP.
#[derive(Debug, Clone, PartialEq)]
pub struct QpSpec {
    pub horizon: usize,
    pub moves: usize,
    /// W^y per output [x y z ψ ẋ ẏ ż ψ̇], eq. (28), the same at every prediction step.
    pub output_weights: [f64; STATES],
    /// W^Δu per input, eq. (29).
    pub rate_weights: [f64; INPUTS],
    /// Penalise Δu(k) too (MATLAB does; (29) as printed starts at i = 1).
    pub penalise_first_move: bool,
    /// Box on the desired thruster forces f = M(η)·u over the control horizon (N): (min, max).
    pub thrust_box: Option<(Vector4<f64>, Vector4<f64>)>,
    /// |Δu| ≤ limit per sample (N, N·m).
    pub rate_limit: Option<Vector4<f64>>,
    /// clarabel's iteration limit.
    pub max_iterations: u32,
    /// clarabel's gap and feasibility tolerances.
    pub tolerance: f64,
}

/// Why a QP could not be built for a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct QpError(pub String);

/// How one step's moves were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpOutcome {
    /// No constraints: the closed form is the optimum.
    Unconstrained,
    /// Constraints on, none violated by the closed form: it is the QP's optimum, solver skipped.
    Skipped,
    /// clarabel solved it in this many iterations.
    Solved { iterations: u32 },
    /// clarabel gave no usable plan, for `reason`.
    Failed { iterations: u32, reason: QpFailure },
}

/// Why a constrained solve gave no plan: clarabel's status, in the terms the MPC counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpFailure {
    /// The constraints admit no plan (clarabel's primal or dual infeasibility certificate).
    Infeasible,
    /// Stopped at its iteration or time limit before converging: the QP may well be feasible.
    Limit,
    /// Numerical trouble: insufficient progress, a non-finite solution, refused data updates.
    Numerical,
}

impl QpFailure {
    fn of(status: SolverStatus) -> Self {
        match status {
            SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible => QpFailure::Infeasible,
            SolverStatus::MaxIterations | SolverStatus::MaxTime => QpFailure::Limit,
            _ => QpFailure::Numerical,
        }
    }
}

/// The QP data of one prediction model.
pub struct MpcQp {
    pub spec: QpSpec,
    pub prediction: Prediction,
    /// H = S_uᵀ·Q·S_u + R_Δ.
    pub hessian: DMatrix<f64>,
    /// S_uᵀ·Q (4c×8p): the gradient is 2·S_uᵀQ·e.
    gradient_map: DMatrix<f64>,
    /// K = H⁻¹·S_uᵀ·Q (4c×8p): the unconstrained optimum is z* = −K·e.
    gain: DMatrix<f64>,
    constrained: Option<ConstrainedSolver>,
    gradient: DVector<f64>,
}

impl MpcQp {
    pub fn new(model: &DiscreteModel, spec: &QpSpec) -> Result<Self, QpError> {
        let prediction = Prediction::new(model, spec.horizon, spec.moves);
        let outputs = STATES * spec.horizon;
        let variables = INPUTS * spec.moves;
        let q_diag = DVector::from_fn(outputs, |i, _| spec.output_weights[i % STATES].powi(2));
        let weighted = DMatrix::from_fn(outputs, variables, |i, j| {
            q_diag[i] * prediction.moves_matrix[(i, j)]
        });
        let gradient_map = weighted.transpose();
        let mut hessian = &gradient_map * &prediction.moves_matrix;
        for j in 0..variables {
            let first = j < INPUTS;
            if !first || spec.penalise_first_move {
                hessian[(j, j)] += spec.rate_weights[j % INPUTS].powi(2);
            }
        }
        // Symmetrise away round-off so the Cholesky and clarabel see the same matrix.
        hessian = (&hessian + hessian.transpose()) * 0.5;
        let cholesky = hessian.clone().cholesky().ok_or_else(|| {
            QpError("the prediction model gives the moves no effect on the weighted outputs (H is singular)".into())
        })?;
        let gain = cholesky.solve(&gradient_map);
        if !gain.iter().all(|v| v.is_finite()) {
            return Err(QpError("the QP gain is not finite".into()));
        }
        let constrained = if spec.thrust_box.is_some() || spec.rate_limit.is_some() {
            Some(ConstrainedSolver::new(&hessian, spec)?)
        } else {
            None
        };
        Ok(Self {
            spec: spec.clone(),
            prediction,
            hessian,
            gradient_map,
            gain,
            constrained,
            gradient: DVector::zeros(variables),
        })
    }

    /// e = S_x·x + S_u,1·u_held + H_w·1 + offset − r into `out`; `u_held` is u(k−1) plus any input
    /// disturbance, `output_offset` an output disturbance on [x y z ψ] at every step.
    pub fn free_response(
        &self,
        state: &StateVector,
        u_held: &Vector4<f64>,
        output_offset: Option<&Vector4<f64>>,
        reference: &DVector<f64>,
        out: &mut DVector<f64>,
    ) {
        let offset = output_offset.map(|d| {
            let mut all = StateVector::zeros();
            all.fixed_rows_mut::<4>(0).copy_from(d);
            all
        });
        self.free_response_with(state, u_held, 1.0, offset.as_ref(), reference, out);
    }

    /// The free response with the constant input at `constant_input` (held over the horizon, as
    /// MATLAB holds a measured disturbance) and an output disturbance on any of the 8 outputs.
    pub fn free_response_with(
        &self,
        state: &StateVector,
        u_held: &Vector4<f64>,
        constant_input: f64,
        output_offset: Option<&StateVector>,
        reference: &DVector<f64>,
        out: &mut DVector<f64>,
    ) {
        out.copy_from(&self.prediction.constant);
        *out *= constant_input;
        *out -= reference;
        out.gemv(1.0, &self.prediction.state, state, 1.0);
        out.gemv(1.0, &self.prediction.last_input, u_held, 1.0);
        if let Some(d) = output_offset {
            for i in 0..self.spec.horizon {
                for j in 0..STATES {
                    out[STATES * i + j] += d[j];
                }
            }
        }
    }

    /// z* = −K·e: the optimum without constraints.
    pub fn unconstrained(&self, free: &DVector<f64>, moves: &mut DVector<f64>) {
        moves.gemv(-1.0, &self.gain, free, 0.0);
    }

    /// The cost J(z) for a free response e (for tests and diagnostics).
    pub fn cost(&self, free: &DVector<f64>, moves: &DVector<f64>) -> f64 {
        let y = &self.prediction.moves_matrix * moves + free;
        let mut j = 0.0;
        for (i, v) in y.iter().enumerate() {
            j += (self.spec.output_weights[i % STATES] * v).powi(2);
        }
        for (i, v) in moves.iter().enumerate() {
            if i >= INPUTS || self.spec.penalise_first_move {
                j += (self.spec.rate_weights[i % INPUTS] * v).powi(2);
            }
        }
        j
    }

    pub fn has_constraints(&self) -> bool {
        self.constrained.is_some()
    }

    /// Whether the moves respect every constraint (within `tolerance`, relative to the limits).
    pub fn feasible(
        &self,
        moves: &DVector<f64>,
        last_input: &Vector4<f64>,
        thrust_map: &Matrix4<f64>,
    ) -> bool {
        let tolerance = 1e-7;
        if let Some(limit) = &self.spec.rate_limit {
            for (i, v) in moves.iter().enumerate() {
                if v.abs() > limit[i % INPUTS] * (1.0 + tolerance) + tolerance {
                    return false;
                }
            }
        }
        if let Some((low, high)) = &self.spec.thrust_box {
            let mut input = *last_input;
            for k in 0..self.spec.moves {
                input += moves.fixed_rows::<INPUTS>(INPUTS * k);
                let thrust = thrust_map * input;
                for i in 0..INPUTS {
                    let slack = tolerance * (1.0 + low[i].abs().max(high[i].abs()));
                    if thrust[i] < low[i] - slack || thrust[i] > high[i] + slack {
                        return false;
                    }
                }
            }
        }
        true
    }

    /// The optimum for free response `free`: closed form, kept if feasible, else clarabel.
    /// `thrust_map` maps inertial forces to desired thruster forces at the current attitude.
    pub fn solve(
        &mut self,
        free: &DVector<f64>,
        last_input: &Vector4<f64>,
        thrust_map: &Matrix4<f64>,
        moves: &mut DVector<f64>,
    ) -> QpOutcome {
        self.unconstrained(free, moves);
        if self.constrained.is_none() {
            return QpOutcome::Unconstrained;
        }
        if self.feasible(moves, last_input, thrust_map) {
            return QpOutcome::Skipped;
        }
        self.solve_with_solver(free, last_input, thrust_map, moves)
    }

    /// Always through clarabel (no closed-form shortcut): the path `solve` takes when a constraint
    /// binds. Without constraints it returns the closed form.
    pub fn solve_with_solver(
        &mut self,
        free: &DVector<f64>,
        last_input: &Vector4<f64>,
        thrust_map: &Matrix4<f64>,
        moves: &mut DVector<f64>,
    ) -> QpOutcome {
        let Some(solver) = self.constrained.as_mut() else {
            self.unconstrained(free, moves);
            return QpOutcome::Unconstrained;
        };
        self.gradient.gemv(2.0, &self.gradient_map, free, 0.0);
        solver.solve(&self.gradient, last_input, thrust_map, moves)
    }
}

/// One clarabel solver per model: P and the sparsity of A fixed; q, b and A's values updated.
///
/// The solver works on the absolute inputs w = [u(k) … u(k+c−1)] rather than the moves: with
/// Δu = D·w − s (D block bidiagonal, s = [u(k−1); 0 …]) the thrust rows M·u(k+j) are block diagonal
/// and the rate rows bidiagonal, so the KKT system stays sparse around the dense 4c×4c P. (On the
/// moves the thrust rows are block lower triangular and dense: a 40-variable QP then took ~2 ms,
/// now ~0.1 ms.) The optimum is the same QP's; the moves are recovered as D·w − s.
struct ConstrainedSolver {
    solver: DefaultSolver<f64>,
    moves: usize,
    thrust_box: Option<(Vector4<f64>, Vector4<f64>)>,
    rate_limit: Option<Vector4<f64>>,
    /// Normalisation of the cost so that P has unit mean diagonal (the optimum is unchanged).
    scale: f64,
    /// 2·H[:, 0..4]: the gradient's dependence on u(k−1) through s.
    first_columns: DMatrix<f64>,
    a_values: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    work: DVector<f64>,
    /// The thrust map whose values A currently holds.
    map: Matrix4<f64>,
}

impl ConstrainedSolver {
    /// Rows: M·u ≤ max (4c), −M·u ≤ −min (4c), Δu ≤ limit (4c), −Δu ≤ limit (4c), in that order,
    /// each pair present only when its constraint is on.
    fn new(hessian: &DMatrix<f64>, spec: &QpSpec) -> Result<Self, QpError> {
        let n = hessian.nrows();
        let c = spec.moves;
        let scale = n as f64 / hessian.trace();
        // P_w = 2·Dᵀ·H·D, with (D·w)_j = w_j − w_{j−1}.
        let mut hd = hessian.clone();
        for j in 0..c - 1 {
            for l in 0..INPUTS {
                let (col, next) = (INPUTS * j + l, INPUTS * (j + 1) + l);
                for r in 0..n {
                    hd[(r, col)] -= hessian[(r, next)];
                }
            }
        }
        let mut p_w = hd.clone();
        for j in 0..c - 1 {
            for l in 0..INPUTS {
                let (row, next) = (INPUTS * j + l, INPUTS * (j + 1) + l);
                for col in 0..n {
                    p_w[(row, col)] -= hd[(next, col)];
                }
            }
        }
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        for j in 0..n {
            for i in 0..=j {
                rowval.push(i);
                nzval.push(scale * (p_w[(i, j)] + p_w[(j, i)]));
            }
            colptr.push(rowval.len());
        }
        let p = CscMatrix::new(n, n, colptr, rowval, nzval);
        let map = Matrix4::identity();
        let (a, rows) = constraint_matrix(
            c,
            spec.thrust_box.is_some(),
            spec.rate_limit.is_some(),
            &map,
        );
        let settings = DefaultSettings {
            verbose: false,
            presolve_enable: false,
            input_sparse_dropzeros: false,
            max_iter: spec.max_iterations,
            tol_gap_abs: spec.tolerance,
            tol_gap_rel: spec.tolerance,
            tol_feas: spec.tolerance,
            ..DefaultSettings::default()
        };
        let q = vec![0.0; n];
        let solver = DefaultSolver::new(
            &p,
            &q,
            &a,
            &vec![1.0; rows],
            &[SupportedConeT::NonnegativeConeT(rows)],
            settings,
        )
        .map_err(|e| QpError(format!("clarabel rejected the QP: {e}")))?;
        Ok(Self {
            solver,
            moves: c,
            thrust_box: spec.thrust_box,
            rate_limit: spec.rate_limit,
            scale,
            first_columns: hessian.columns(0, INPUTS) * 2.0,
            a_values: a.nzval.clone(),
            b: vec![0.0; rows],
            q,
            work: DVector::zeros(n),
            map,
        })
    }

    fn fill_b(&mut self, last_input: &Vector4<f64>) {
        let c = self.moves;
        let mut row = 0;
        if let Some((low, high)) = &self.thrust_box {
            for k in 0..c {
                for i in 0..INPUTS {
                    self.b[row + INPUTS * k + i] = high[i];
                    self.b[row + INPUTS * c + INPUTS * k + i] = -low[i];
                }
            }
            row += 2 * INPUTS * c;
        }
        if let Some(limit) = &self.rate_limit {
            for k in 0..c {
                for i in 0..INPUTS {
                    let s = if k == 0 { last_input[i] } else { 0.0 };
                    // Δu = D·w − s: D·w ≤ limit + s and −D·w ≤ limit − s.
                    self.b[row + INPUTS * k + i] = limit[i] + s;
                    self.b[row + INPUTS * c + INPUTS * k + i] = limit[i] - s;
                }
            }
        }
    }

    /// `gradient` is 2·S_uᵀQ·e, the gradient of J in the moves at z = 0.
    fn solve(
        &mut self,
        gradient: &DVector<f64>,
        last_input: &Vector4<f64>,
        map: &Matrix4<f64>,
        moves: &mut DVector<f64>,
    ) -> QpOutcome {
        // ∇_w = Dᵀ·(gradient − 2·H·s) with s = [u(k−1); 0 …].
        self.work.copy_from(gradient);
        self.work.gemv(-1.0, &self.first_columns, last_input, 1.0);
        let n = self.q.len();
        for i in 0..n {
            let next = if i + INPUTS < n {
                self.work[i + INPUTS]
            } else {
                0.0
            };
            self.q[i] = self.scale * (self.work[i] - next);
        }
        self.fill_b(last_input);
        let mut ok = self.solver.update_q(&self.q).is_ok() && self.solver.update_b(&self.b).is_ok();
        if self.thrust_box.is_some() && *map != self.map {
            fill_constraint_values(
                self.moves,
                true,
                self.rate_limit.is_some(),
                map,
                &mut self.a_values,
            );
            ok &= self.solver.update_A(&self.a_values).is_ok();
            self.map = *map;
        }
        if !ok {
            return QpOutcome::Failed {
                iterations: 0,
                reason: QpFailure::Numerical,
            };
        }
        self.solver.solve();
        let solution = &self.solver.solution;
        let iterations = solution.iterations;
        match solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved
                if solution.x.iter().all(|v| v.is_finite()) =>
            {
                let w = &solution.x;
                for i in 0..n {
                    let previous = if i < INPUTS {
                        last_input[i]
                    } else {
                        w[i - INPUTS]
                    };
                    moves[i] = w[i] - previous;
                }
                QpOutcome::Solved { iterations }
            }
            status => QpOutcome::Failed {
                iterations,
                reason: match status {
                    SolverStatus::Solved | SolverStatus::AlmostSolved => QpFailure::Numerical,
                    status => QpFailure::of(status),
                },
            },
        }
    }
}

/// A in compressed-column form over w, with every entry of the thrust blocks stored (zeros
/// included) so that later attitudes can overwrite the values without changing the sparsity.
fn constraint_matrix(
    moves: usize,
    thrust: bool,
    rate: bool,
    map: &Matrix4<f64>,
) -> (CscMatrix<f64>, usize) {
    let c = moves;
    let thrust_rows = if thrust { 2 * INPUTS * c } else { 0 };
    let rows = thrust_rows + if rate { 2 * INPUTS * c } else { 0 };
    let mut colptr = vec![0];
    let mut rowval = Vec::new();
    for j in 0..c {
        for l in 0..INPUTS {
            if thrust {
                for offset in [0, INPUTS * c] {
                    for r in 0..INPUTS {
                        rowval.push(offset + INPUTS * j + r);
                    }
                }
            }
            if rate {
                for offset in [thrust_rows, thrust_rows + INPUTS * c] {
                    rowval.push(offset + INPUTS * j + l);
                    if j + 1 < c {
                        rowval.push(offset + INPUTS * (j + 1) + l);
                    }
                }
            }
            colptr.push(rowval.len());
        }
    }
    let mut nzval = vec![0.0; rowval.len()];
    fill_constraint_values(c, thrust, rate, map, &mut nzval);
    (
        CscMatrix::new(rows, INPUTS * c, colptr, rowval, nzval),
        rows,
    )
}

/// The values of A in the order `constraint_matrix` lays them out.
fn fill_constraint_values(
    moves: usize,
    thrust: bool,
    rate: bool,
    map: &Matrix4<f64>,
    values: &mut [f64],
) {
    let c = moves;
    let mut n = 0;
    for j in 0..c {
        for l in 0..INPUTS {
            if thrust {
                for sign in [1.0, -1.0] {
                    for r in 0..INPUTS {
                        values[n] = sign * map[(r, l)];
                        n += 1;
                    }
                }
            }
            if rate {
                for sign in [1.0, -1.0] {
                    // w_j enters Δu_j with +1 and Δu_{j+1} with −1.
                    values[n] = sign;
                    n += 1;
                    if j + 1 < c {
                        values[n] = -sign;
                        n += 1;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::linear_model::LinearModel;
    use crate::plant::body::RigidBody;
    use crate::plant::payload::PayloadParams;
    use crate::plant::vehicle::{Environment, VehicleParams};

    fn model() -> DiscreteModel {
        let env = Environment::default();
        let body = RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
            .with_payload(&PayloadParams::paper_sphere().contribution(&env), &env);
        LinearModel::from_body(&body).discretise(0.1)
    }

    fn spec() -> QpSpec {
        QpSpec {
            horizon: 25,
            moves: 10,
            output_weights: [1.0; 8],
            rate_weights: [0.1; 4],
            penalise_first_move: true,
            thrust_box: None,
            rate_limit: None,
            max_iterations: 100,
            tolerance: 1e-9,
        }
    }

    fn ramp(p: usize, slope: f64) -> DVector<f64> {
        DVector::from_fn(8 * p, |i, _| {
            if i % 8 < 4 {
                slope * (i / 8 + 1) as f64 * (1.0 + (i % 8) as f64)
            } else {
                0.0
            }
        })
    }

    #[test]
    fn the_prediction_matrices_reproduce_the_recursion() {
        let m = model();
        let (p, c) = (25, 10);
        let prediction = Prediction::new(&m, p, c);
        let x0 = StateVector::from_column_slice(&[0.3, -0.2, 1.0, 0.1, 0.05, 0.0, -0.1, 0.02]);
        let last = Vector4::new(10.0, -5.0, 40.0, 1.0);
        let moves = DVector::from_fn(4 * c, |i, _| ((i * 7919) % 13) as f64 - 6.0);
        let stacked = prediction.predict(&x0, &last, &moves);
        let (mut x, mut u) = (x0, last);
        for i in 0..p {
            if i < c {
                u += moves.fixed_rows::<4>(4 * i);
            }
            x = m.step(&x, &u);
            let block = stacked.fixed_rows::<8>(8 * i);
            assert!(
                (block - x).abs().max() < 1e-11 * (1.0 + x.abs().max()),
                "step {}",
                i + 1
            );
        }
    }

    #[test]
    fn the_closed_form_minimises_the_cost() {
        let qp = MpcQp::new(&model(), &spec()).unwrap();
        let x0 = StateVector::zeros();
        let mut free = DVector::zeros(200);
        qp.free_response(&x0, &Vector4::zeros(), None, &ramp(25, 0.05), &mut free);
        let mut best = DVector::zeros(40);
        qp.unconstrained(&free, &mut best);
        let j0 = qp.cost(&free, &best);
        for i in 0..40 {
            let mut nudged = best.clone();
            nudged[i] += 1e-3;
            assert!(qp.cost(&free, &nudged) > j0);
        }
    }

    #[test]
    fn clarabel_equals_the_closed_form_when_no_constraint_binds() {
        let mut s = spec();
        s.thrust_box = Some((Vector4::repeat(-1e4), Vector4::repeat(1e4)));
        s.rate_limit = Some(Vector4::repeat(1e4));
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        let map = Matrix4::new(
            1.0, 0.2, 0.0, 0.0, -0.2, 1.0, 0.0, 0.3, 0.0, 0.0, 1.0, 0.0, 0.1, 0.0, 0.0, 1.0,
        );
        let mut free = DVector::zeros(200);
        qp.free_response(
            &StateVector::zeros(),
            &Vector4::new(5.0, 0.0, 3.0, 0.0),
            None,
            &ramp(25, 0.05),
            &mut free,
        );
        let mut closed = DVector::zeros(40);
        assert_eq!(
            qp.solve(&free, &Vector4::new(5.0, 0.0, 3.0, 0.0), &map, &mut closed),
            QpOutcome::Skipped
        );
        let mut solved = DVector::zeros(40);
        let outcome =
            qp.solve_with_solver(&free, &Vector4::new(5.0, 0.0, 3.0, 0.0), &map, &mut solved);
        assert!(matches!(outcome, QpOutcome::Solved { .. }), "{outcome:?}");
        let scale = closed.abs().max();
        assert!(
            (closed - solved).abs().max() < 1e-6 * scale,
            "scale {scale}"
        );
    }

    #[test]
    fn the_constrained_solution_respects_the_thrust_box() {
        let mut s = spec();
        let (low, high) = (
            Vector4::new(-60.0, -60.0, -95.0, -95.0),
            Vector4::new(95.0, 95.0, 100.0, 100.0),
        );
        s.thrust_box = Some((low, high));
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        // A yawed attitude's map: the box is not aligned with the inputs.
        let map = Matrix4::new(
            0.5, 0.4, 0.0, 2.0, 0.5, 0.4, 0.0, -2.5, -0.3, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        );
        let last = Vector4::new(20.0, 0.0, 0.0, 0.0);
        let mut free = DVector::zeros(200);
        // A far reference: the closed form asks for far more thrust than the box allows.
        qp.free_response(
            &StateVector::zeros(),
            &last,
            None,
            &ramp(25, 1.0),
            &mut free,
        );
        let mut closed = DVector::zeros(40);
        qp.unconstrained(&free, &mut closed);
        assert!(
            !qp.feasible(&closed, &last, &map),
            "the test must make a constraint bind"
        );
        let mut moves = DVector::zeros(40);
        let outcome = qp.solve(&free, &last, &map, &mut moves);
        assert!(matches!(outcome, QpOutcome::Solved { .. }), "{outcome:?}");
        let mut u = last;
        for k in 0..10 {
            u += moves.fixed_rows::<4>(4 * k);
            let f = map * u;
            for i in 0..4 {
                assert!(
                    f[i] >= low[i] - 1e-5 && f[i] <= high[i] + 1e-5,
                    "step {k} thruster {i}: {}",
                    f[i]
                );
            }
        }
        // Some thruster sits at its limit, and the cost is no better than the unconstrained one.
        let f0 = map * (last + moves.fixed_rows::<4>(0));
        assert!(
            (0..4).any(|i| (f0[i] - low[i]).abs() < 1e-3 || (f0[i] - high[i]).abs() < 1e-3),
            "{f0}"
        );
        assert!(qp.cost(&free, &moves) >= qp.cost(&free, &closed));
        // The same QP again at another attitude reuses the solver (A's values updated).
        let outcome = qp.solve(&free, &last, &Matrix4::identity(), &mut moves);
        assert!(matches!(outcome, QpOutcome::Solved { .. }));
        let f = last + moves.fixed_rows::<4>(0);
        assert!(
            (0..4).all(|i| f[i] >= low[i] - 1e-5 && f[i] <= high[i] + 1e-5),
            "{f}"
        );
    }

    #[test]
    fn rate_limits_bound_every_move() {
        let mut s = spec();
        s.rate_limit = Some(Vector4::repeat(2.0));
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        let mut free = DVector::zeros(200);
        qp.free_response(
            &StateVector::zeros(),
            &Vector4::zeros(),
            None,
            &ramp(25, 0.5),
            &mut free,
        );
        let mut moves = DVector::zeros(40);
        let outcome = qp.solve(&free, &Vector4::zeros(), &Matrix4::identity(), &mut moves);
        assert!(matches!(outcome, QpOutcome::Solved { .. }));
        assert!(
            moves.iter().all(|v| v.abs() <= 2.0 + 1e-6),
            "{}",
            moves.abs().max()
        );
    }

    #[test]
    fn infeasible_constraints_fail_without_panicking() {
        let mut s = spec();
        // u(k−1) far outside the box and moves too small to return: no feasible plan.
        s.thrust_box = Some((Vector4::repeat(-10.0), Vector4::repeat(10.0)));
        s.rate_limit = Some(Vector4::repeat(1.0));
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        let last = Vector4::new(100.0, 0.0, 0.0, 0.0);
        let mut free = DVector::zeros(200);
        qp.free_response(
            &StateVector::zeros(),
            &last,
            None,
            &ramp(25, 0.1),
            &mut free,
        );
        let mut moves = DVector::zeros(40);
        let outcome = qp.solve(&free, &last, &Matrix4::identity(), &mut moves);
        assert!(matches!(outcome, QpOutcome::Failed { .. }), "{outcome:?}");
    }

    #[test]
    fn an_iteration_limit_is_a_limit_not_infeasibility() {
        let mut s = spec();
        s.thrust_box = Some((Vector4::repeat(-60.0), Vector4::repeat(60.0)));
        s.max_iterations = 1;
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        let last = Vector4::new(20.0, 0.0, 0.0, 0.0);
        let mut free = DVector::zeros(200);
        qp.free_response(
            &StateVector::zeros(),
            &last,
            None,
            &ramp(25, 1.0),
            &mut free,
        );
        let mut moves = DVector::zeros(40);
        let outcome = qp.solve(&free, &last, &Matrix4::identity(), &mut moves);
        assert_eq!(
            outcome,
            QpOutcome::Failed {
                iterations: 1,
                reason: QpFailure::Limit
            }
        );
        // The same QP with room to converge is solved: it was never infeasible.
        s.max_iterations = 100;
        let mut qp = MpcQp::new(&model(), &s).unwrap();
        let outcome = qp.solve(&free, &last, &Matrix4::identity(), &mut moves);
        assert!(matches!(outcome, QpOutcome::Solved { .. }), "{outcome:?}");
    }

    #[test]
    fn clarabels_statuses_map_to_what_the_mpc_counts() {
        assert_eq!(
            QpFailure::of(SolverStatus::PrimalInfeasible),
            QpFailure::Infeasible
        );
        assert_eq!(
            QpFailure::of(SolverStatus::AlmostDualInfeasible),
            QpFailure::Infeasible
        );
        assert_eq!(QpFailure::of(SolverStatus::MaxIterations), QpFailure::Limit);
        assert_eq!(QpFailure::of(SolverStatus::MaxTime), QpFailure::Limit);
        assert_eq!(
            QpFailure::of(SolverStatus::InsufficientProgress),
            QpFailure::Numerical
        );
    }

    #[test]
    fn a_model_without_control_authority_is_rejected() {
        let mut m = model();
        m.b = nalgebra::SMatrix::zeros();
        let mut s = spec();
        s.rate_weights = [0.0; 4];
        assert!(MpcQp::new(&m, &s).is_err());
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::control::linear_model::LinearModel;
    use crate::plant::vehicle::{Environment, VehicleParams};

    #[test]
    #[ignore]
    fn time_the_constrained_solve() {
        let env = Environment::default();
        let body = crate::plant::body::RigidBody::vehicle(&VehicleParams::kaxan(&env), &env);
        let m = LinearModel::from_body(&body).discretise(0.1);
        let (low, high) = (
            Vector4::new(-60.0, -60.0, -95.0, -95.0),
            Vector4::new(95.0, 95.0, 100.0, 100.0),
        );
        for rate in [false, true] {
            let spec = QpSpec {
                horizon: 25,
                moves: 10,
                output_weights: [1.0; 8],
                rate_weights: [0.1; 4],
                penalise_first_move: true,
                thrust_box: Some((low, high)),
                rate_limit: rate.then(|| Vector4::repeat(50.0)),
                max_iterations: 50,
                tolerance: 1e-8,
            };
            let mut qp = MpcQp::new(&m, &spec).unwrap();
            let map = Matrix4::new(
                0.5, 0.4, 0.0, 2.0, 0.5, 0.4, 0.0, -2.5, -0.3, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            );
            let last = Vector4::new(20.0, 0.0, 0.0, 0.0);
            let reference = DVector::from_fn(200, |i, _| {
                if i % 8 < 4 {
                    0.5 * (i / 8 + 1) as f64
                } else {
                    0.0
                }
            });
            let mut free = DVector::zeros(200);
            qp.free_response(&StateVector::zeros(), &last, None, &reference, &mut free);
            let mut moves = DVector::zeros(40);
            let n = 200;
            let t = std::time::Instant::now();
            let mut iterations = 0;
            for _ in 0..n {
                if let QpOutcome::Solved { iterations: i } =
                    qp.solve_with_solver(&free, &last, &map, &mut moves)
                {
                    iterations += i;
                }
            }
            println!(
                "rate {rate}: {:.1} us per solve, {:.1} iterations",
                t.elapsed().as_secs_f64() / n as f64 * 1e6,
                iterations as f64 / n as f64
            );
        }
    }
}
