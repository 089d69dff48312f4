//! The linearised 4-DOF model (17) and its zero-order-hold discretisation (30).
//!
//! State x = [x y z ψ ẋ ẏ ż ψ̇] (inertial NED, m and rad), inputs u = τ_η = [X Y Z N] (inertial
//! frame, N and N·m) and the constant input w = 1 that carries the hydrostatic imbalance:
//!
//! ```text
//! ẋ = A·x + B·u + E·w,   A = [0 I; 0 −M⁻¹D_l],   B = [0; M⁻¹],   E = [0; M⁻¹·e_z·(W − B)]
//! ```
//!
//! with M and D_l the rows and columns {x, y, z, ψ} of the 6-DOF mass and linear damping matrices.
//!
//! Eq. (17d) prints "B = E = [0; M⁻¹]", which cannot be right: E multiplies the *scalar* w, so it is
//! one column (8×1) while B is 8×4; and the column must carry the force W − B, as the text under
//! (17) says ("E = [0 0 (W − B) 0]ᵀ"), which in turn is missing the factor M⁻¹ and the four zero
//! position rows of an 8-state model. E = [0; M⁻¹·e_z·(W − B)] is the only reading consistent with
//! (5) and (9) linearised at φ = θ = 0 (net weight acts along +z, down in NED); it is also what the
//! authors' identified model `ss_rov_sphere` has in its fifth input column (≈ 0.25 m/s² in heave).

use nalgebra::{SMatrix, SVector, Vector4};
use serde::{Deserialize, Serialize};

use crate::plant::body::RigidBody;

/// Number of states of (17b).
pub const STATES: usize = 8;
/// Number of inputs τ_η (surge, sway, heave, yaw).
pub const INPUTS: usize = 4;
/// States, inputs and the constant input w: the size of the augmented ZOH matrix.
pub const AUGMENTED: usize = STATES + INPUTS + 1;

pub type StateMatrix = SMatrix<f64, STATES, STATES>;
pub type InputMatrix = SMatrix<f64, STATES, INPUTS>;
pub type StateVector = SVector<f64, STATES>;
pub type AugmentedMatrix = SMatrix<f64, AUGMENTED, AUGMENTED>;

/// Names of the states, for series and errors.
pub const STATE_NAMES: [&str; STATES] = ["x", "y", "z", "psi", "xdot", "ydot", "zdot", "psidot"];
/// Names of the inputs [X Y Z N] and the constant input w.
pub const INPUT_NAMES: [&str; INPUTS + 1] = ["X", "Y", "Z", "N", "w"];

/// A continuous-time model ẋ = A·x + B·u + E·w with w = 1, eq. (17a).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearModel {
    pub a: StateMatrix,
    pub b: InputMatrix,
    /// Column of the constant input w = 1 (the hydrostatic imbalance), eq. (17a).
    pub e: StateVector,
}

/// A discrete-time model x(k+1) = A_d·x(k) + B_d·u(k) + E_d·w, eq. (30a), with C_d = I (30b).
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteModel {
    pub a: StateMatrix,
    pub b: InputMatrix,
    pub e: StateVector,
    /// Sample time T_s (s).
    pub sample_time: f64,
}

/// Continuous A (8×8) and B (8×5, inputs [X Y Z N w]) given as numbers, as MATLAB's `ss` stores them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMatrices {
    /// A, row-major, states [x y z ψ ẋ ẏ ż ψ̇].
    pub a: [[f64; STATES]; STATES],
    /// [B E], row-major, inputs [X Y Z N w] with w = 1.
    pub b: [[f64; INPUTS + 1]; STATES],
}

/// The continuous models the authors stored with their simulation (`sim/data/kaxan-authors-models.json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuthorsModel {
    /// `ss_rov`: the analytic model (17) of the bare Kaxan.
    Rov,
    /// `ss_rov_sphere`: identified by the authors (`ssest`) from simulated data of the ROV carrying the sphere.
    RovSphere,
}

#[derive(Deserialize)]
struct AuthorsFile {
    ss_rov: AuthorsMatrices,
    ss_rov_sphere: AuthorsMatrices,
}

#[derive(Deserialize)]
#[allow(non_snake_case)]
struct AuthorsMatrices {
    A: [[f64; STATES]; STATES],
    B: [[f64; INPUTS + 1]; STATES],
}

/// The authors' models as data; the core does no I/O, so the file is compiled in.
const AUTHORS_MODELS_JSON: &str = include_str!("../../data/kaxan-authors-models.json");

impl LinearModel {
    /// Eq. (17) for a rigid body (bare vehicle or vehicle with payloads): rows/columns {x, y, z, ψ}
    /// of M = M_B + M_A and D_l. M restricted to these four DOF is the 4×4 M of (17c); a
    /// non-invertible one (impossible for a validated body) gives a model without inputs.
    pub fn from_body(body: &RigidBody) -> Self {
        let mass = RigidBody::four_dof(&body.mass_matrix());
        let damping = RigidBody::four_dof(&body.linear_damping);
        let mass_inverse = mass.try_inverse().unwrap_or_else(nalgebra::Matrix4::zeros);
        let mut a = StateMatrix::zeros();
        a.fixed_view_mut::<4, 4>(0, 4)
            .copy_from(&nalgebra::Matrix4::identity());
        a.fixed_view_mut::<4, 4>(4, 4)
            .copy_from(&(-mass_inverse * damping));
        let mut b = InputMatrix::zeros();
        b.fixed_view_mut::<4, 4>(4, 0).copy_from(&mass_inverse);
        let mut e = StateVector::zeros();
        let hydrostatic = mass_inverse * Vector4::new(0.0, 0.0, body.net_weight(), 0.0);
        e.fixed_rows_mut::<4>(4).copy_from(&hydrostatic);
        Self { a, b, e }
    }

    /// A model given by its matrices.
    pub fn from_matrices(matrices: &ModelMatrices) -> Self {
        Self::from_rows(&matrices.a, &matrices.b)
    }

    fn from_rows(a: &[[f64; STATES]; STATES], b: &[[f64; INPUTS + 1]; STATES]) -> Self {
        Self {
            a: StateMatrix::from_fn(|i, j| a[i][j]),
            b: InputMatrix::from_fn(|i, j| b[i][j]),
            e: StateVector::from_fn(|i, _| b[i][INPUTS]),
        }
    }

    /// One of the authors' stored models.
    pub fn authors(model: AuthorsModel) -> Self {
        let file: AuthorsFile =
            serde_json::from_str(AUTHORS_MODELS_JSON).expect("the compiled-in model file parses");
        let m = match model {
            AuthorsModel::Rov => &file.ss_rov,
            AuthorsModel::RovSphere => &file.ss_rov_sphere,
        };
        Self::from_rows(&m.A, &m.B)
    }

    /// This model's matrices as numbers.
    pub fn matrices(&self) -> ModelMatrices {
        ModelMatrices {
            a: std::array::from_fn(|i| std::array::from_fn(|j| self.a[(i, j)])),
            b: std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    if j < INPUTS {
                        self.b[(i, j)]
                    } else {
                        self.e[i]
                    }
                })
            }),
        }
    }

    /// The augmented generator [A B E; 0 0 0] whose exponential is the ZOH map, eq. (30).
    pub fn augmented(&self) -> AugmentedMatrix {
        let mut m = AugmentedMatrix::zeros();
        m.fixed_view_mut::<STATES, STATES>(0, 0).copy_from(&self.a);
        m.fixed_view_mut::<STATES, INPUTS>(0, STATES)
            .copy_from(&self.b);
        m.fixed_view_mut::<STATES, 1>(0, STATES + INPUTS)
            .copy_from(&self.e);
        m
    }

    /// The same model from the upper rows of an augmented generator.
    pub fn from_augmented(m: &AugmentedMatrix) -> Self {
        Self {
            a: m.fixed_view::<STATES, STATES>(0, 0).into_owned(),
            b: m.fixed_view::<STATES, INPUTS>(0, STATES).into_owned(),
            e: m.fixed_view::<STATES, 1>(0, STATES + INPUTS).into_owned(),
        }
    }

    /// Exact zero-order-hold discretisation, eq. (30): exp([A B E; 0 0 0]·T_s) = [A_d B_d E_d; 0 I].
    pub fn discretise(&self, sample_time: f64) -> DiscreteModel {
        let phi = expm(&(self.augmented() * sample_time));
        DiscreteModel {
            a: phi.fixed_view::<STATES, STATES>(0, 0).into_owned(),
            b: phi.fixed_view::<STATES, INPUTS>(0, STATES).into_owned(),
            e: phi.fixed_view::<STATES, 1>(0, STATES + INPUTS).into_owned(),
            sample_time,
        }
    }

    /// ẋ at (x, u), eq. (17a) with w = 1.
    pub fn derivative(&self, state: &StateVector, input: &Vector4<f64>) -> StateVector {
        self.a * state + self.b * input + self.e
    }

    /// The largest real part of the eigenvalues of the velocity block A[4..8, 4..8] (1/s): the
    /// positions are pure integrators, so this block decides whether the model is stable.
    pub fn velocity_block_abscissa(&self) -> f64 {
        let block: nalgebra::Matrix4<f64> = self.a.fixed_view::<4, 4>(4, 4).into_owned();
        block
            .complex_eigenvalues()
            .iter()
            .map(|l| l.re)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Every entry finite.
    pub fn is_finite(&self) -> bool {
        self.a
            .iter()
            .chain(self.b.iter())
            .chain(self.e.iter())
            .all(|v| v.is_finite())
    }
}

impl DiscreteModel {
    /// One step of (30a) with w = 1.
    pub fn step(&self, state: &StateVector, input: &Vector4<f64>) -> StateVector {
        self.a * state + self.b * input + self.e
    }
}

/// Matrix exponential by scaling and squaring with diagonal Padé approximants of degree 3 to 13
/// (Higham, "The scaling and squaring method for the matrix exponential revisited", SIAM J. Matrix
/// Anal. Appl. 26(4), 2005, Algorithm 2.3). Backward error ≤ 2⁻⁵³ in exact arithmetic for every
/// degree's θ_m; the 1-norm picks the degree and the number of squarings.
///
/// Why not nalgebra's `exp()`: it implements the newer Al-Mohy-Higham variant well (the tests below
/// compare the two to 1e-13), but it works on heap-allocated copies and is generic over complex
/// fields; this one stays on the stack for the fixed 13×13 ZOH generator and is what the tests pin.
pub fn expm<const N: usize>(a: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    // θ_m of Higham (2005), Table 2.3, for m = 3, 5, 7, 9, 13.
    const THETA: [(usize, f64); 4] = [
        (3, 1.495585217958292e-2),
        (5, 2.539_398_330_063_23e-1),
        (7, 9.504178996162932e-1),
        (9, 2.097847961257068),
    ];
    const THETA_13: f64 = 5.371920351148152;
    let identity = SMatrix::<f64, N, N>::identity();
    if !a.iter().all(|v| v.is_finite()) {
        return SMatrix::from_element(f64::NAN);
    }
    let norm = one_norm(a);
    for (degree, theta) in THETA {
        if norm <= theta {
            let (u, v) = pade_low(a, degree);
            return solve_pade(&u, &v).unwrap_or_else(|| taylor_exp(a));
        }
    }
    let squarings = if norm > THETA_13 {
        (norm / THETA_13).log2().ceil() as i32
    } else {
        0
    };
    let a = a * 2f64.powi(-squarings);
    // Padé(13), Higham (2005) eq. (2.9) arranged for 6 matrix products.
    const B: [f64; 14] = [
        64764752532480000.0,
        32382376266240000.0,
        7771770303897600.0,
        1187353796428800.0,
        129060195264000.0,
        10559470521600.0,
        670442572800.0,
        33522128640.0,
        1323241920.0,
        40840800.0,
        960960.0,
        16380.0,
        182.0,
        1.0,
    ];
    let a2 = a * a;
    let a4 = a2 * a2;
    let a6 = a4 * a2;
    let u_inner = a6 * (a6 * B[13] + a4 * B[11] + a2 * B[9])
        + a6 * B[7]
        + a4 * B[5]
        + a2 * B[3]
        + identity * B[1];
    let u = a * u_inner;
    let v = a6 * (a6 * B[12] + a4 * B[10] + a2 * B[8])
        + a6 * B[6]
        + a4 * B[4]
        + a2 * B[2]
        + identity * B[0];
    let mut x = solve_pade(&u, &v).unwrap_or_else(|| taylor_exp(&a));
    for _ in 0..squarings {
        x = x * x;
    }
    x
}

/// U (odd part) and V (even part) of the Padé approximant of degree 3, 5, 7 or 9.
fn pade_low<const N: usize>(
    a: &SMatrix<f64, N, N>,
    degree: usize,
) -> (SMatrix<f64, N, N>, SMatrix<f64, N, N>) {
    let b: &[f64] = match degree {
        3 => &[120.0, 60.0, 12.0, 1.0],
        5 => &[30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0],
        7 => &[
            17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0,
        ],
        _ => &[
            17643225600.0,
            8821612800.0,
            2075673600.0,
            302702400.0,
            30270240.0,
            2162160.0,
            110880.0,
            3960.0,
            90.0,
            1.0,
        ],
    };
    let a2 = a * a;
    let mut power = SMatrix::<f64, N, N>::identity();
    let mut odd = SMatrix::<f64, N, N>::zeros();
    let mut even = SMatrix::<f64, N, N>::zeros();
    for j in 0..=degree / 2 {
        even += power * b[2 * j];
        odd += power * b[2 * j + 1];
        power *= a2;
    }
    (a * odd, even)
}

/// r = (V − U)⁻¹(V + U).
fn solve_pade<const N: usize>(
    u: &SMatrix<f64, N, N>,
    v: &SMatrix<f64, N, N>,
) -> Option<SMatrix<f64, N, N>> {
    solve_square(&(v - u), &(v + u))
}

/// X = A⁻¹·B by Gaussian elimination with partial pivoting, on the stack (nalgebra's LU needs
/// type-level dimension bounds that a const-generic caller cannot name). `None` if A is singular.
pub fn solve_square<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
) -> Option<SMatrix<f64, N, M>> {
    let mut a = *a;
    let mut x = *b;
    let scale = a.abs().max();
    if !scale.is_finite() || scale <= 0.0 {
        return None;
    }
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[(i, col)].abs().total_cmp(&a[(j, col)].abs()))?;
        if a[(pivot, col)].abs() <= f64::EPSILON * scale * 1e-3 {
            return None;
        }
        if pivot != col {
            a.swap_rows(pivot, col);
            x.swap_rows(pivot, col);
        }
        let d = a[(col, col)];
        for row in col + 1..N {
            let factor = a[(row, col)] / d;
            if factor != 0.0 {
                for k in col..N {
                    a[(row, k)] -= factor * a[(col, k)];
                }
                for k in 0..M {
                    x[(row, k)] -= factor * x[(col, k)];
                }
            }
        }
    }
    for col in (0..N).rev() {
        let d = a[(col, col)];
        for k in 0..M {
            let mut value = x[(col, k)];
            for j in col + 1..N {
                value -= a[(col, j)] * x[(j, k)];
            }
            x[(col, k)] = value / d;
        }
    }
    Some(x)
}

/// Fallback if (V − U) were singular (it is not for ‖A‖ ≤ θ_m): scaled Taylor series.
fn taylor_exp<const N: usize>(a: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    let norm = one_norm(a);
    let squarings = if norm > 0.5 {
        (norm / 0.5).log2().ceil() as i32
    } else {
        0
    };
    let x = a * 2f64.powi(-squarings);
    let mut result = SMatrix::<f64, N, N>::identity();
    let mut term = SMatrix::<f64, N, N>::identity();
    for k in 1..=20 {
        term = term * x / k as f64;
        result += term;
    }
    for _ in 0..squarings {
        result = result * result;
    }
    result
}

/// Induced 1-norm: the largest absolute column sum.
pub fn one_norm<const R: usize, const C: usize>(a: &SMatrix<f64, R, C>) -> f64 {
    a.column_iter()
        .map(|c| c.iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::payload::PayloadParams;
    use crate::plant::vehicle::{Environment, VehicleParams};
    use nalgebra::{DMatrix, Matrix2, Matrix3};

    fn kaxan() -> RigidBody {
        let env = Environment::default();
        RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
    }

    fn kaxan_with_sphere() -> RigidBody {
        let env = Environment::default();
        kaxan().with_payload(&PayloadParams::paper_sphere().contribution(&env), &env)
    }

    /// A deterministic pseudo-random matrix (no rand dependency): a linear congruential sequence.
    fn scrambled<const N: usize>(seed: u64, scale: f64) -> SMatrix<f64, N, N> {
        let mut s = seed;
        SMatrix::from_fn(|_, _| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * scale
        })
    }

    #[test]
    fn the_bare_kaxan_model_matches_the_authors_ss_rov() {
        let ours = LinearModel::from_body(&kaxan());
        let theirs = LinearModel::authors(AuthorsModel::Rov);
        assert!(
            (ours.a - theirs.a).abs().max() < 1e-12,
            "{}",
            ours.a - theirs.a
        );
        assert!((ours.b - theirs.b).abs().max() < 1e-12);
        assert_eq!(
            ours.e,
            StateVector::zeros(),
            "the Kaxan is neutrally buoyant"
        );
    }

    #[test]
    fn the_hydrostatic_column_carries_the_net_weight_through_the_inverse_mass() {
        let body = kaxan_with_sphere();
        let model = LinearModel::from_body(&body);
        let mass = RigidBody::four_dof(&body.mass_matrix());
        // M·E_lower = e_z·(W − B): the net weight, in heave only.
        let force = mass * model.e.fixed_rows::<4>(4);
        assert!(
            (force - Vector4::new(0.0, 0.0, body.net_weight(), 0.0)).norm() < 1e-9,
            "{force}"
        );
        // Close to the 0.25 m/s² the authors identified for the same payload.
        let authors = LinearModel::authors(AuthorsModel::RovSphere);
        assert!(
            (model.e[6] - authors.e[6]).abs() < 0.02,
            "{} vs {}",
            model.e[6],
            authors.e[6]
        );
    }

    #[test]
    fn model_matrices_round_trip() {
        let model = LinearModel::from_body(&kaxan_with_sphere());
        assert_eq!(LinearModel::from_matrices(&model.matrices()), model);
    }

    #[test]
    fn expm_matches_closed_forms() {
        // Rotation generator: exp([0 −ω; ω 0]t) is a rotation by ωt (norms across all degrees).
        for omega in [1e-4, 0.01, 0.2, 0.9, 2.0, 5.0, 40.0, 300.0] {
            let g = Matrix2::new(0.0, -omega, omega, 0.0);
            let r = expm(&g);
            let exact = Matrix2::new(omega.cos(), -omega.sin(), omega.sin(), omega.cos());
            assert!(
                (r - exact).abs().max() < 1e-12 * omega.max(1.0),
                "ω = {omega}: {}",
                r - exact
            );
        }
        // Nilpotent: exp(N) = I + N + N²/2.
        let n = Matrix3::new(0.0, 3.0, -7.0, 0.0, 0.0, 11.0, 0.0, 0.0, 0.0);
        let exact = Matrix3::identity() + n + n * n / 2.0;
        assert!((expm(&n) - exact).abs().max() < 1e-12);
        // Diagonal with a wide spread, and zero.
        let d = Matrix3::from_diagonal(&nalgebra::Vector3::new(-50.0, 0.0, 3.0));
        let e = expm(&d);
        assert!((e[(0, 0)] - (-50f64).exp()).abs() < 1e-30 && (e[(1, 1)] - 1.0).abs() < 1e-15);
        assert!((e[(2, 2)] / 3f64.exp() - 1.0).abs() < 1e-14);
        assert_eq!(expm(&Matrix3::zeros()), Matrix3::identity());
    }

    #[test]
    fn expm_agrees_with_nalgebra_exp_on_scrambled_matrices() {
        for (seed, scale) in [
            (1, 1e-3),
            (2, 0.05),
            (3, 0.3),
            (4, 1.0),
            (5, 3.0),
            (6, 20.0),
        ] {
            let a: SMatrix<f64, 13, 13> = scrambled(seed, scale);
            let ours = expm(&a);
            let theirs = DMatrix::from_column_slice(13, 13, a.as_slice()).exp();
            let diff = (DMatrix::from_column_slice(13, 13, ours.as_slice()) - &theirs)
                .abs()
                .max();
            assert!(
                diff <= 1e-13 * theirs.abs().max().max(1.0),
                "scale {scale}: {diff}"
            );
        }
    }

    #[test]
    fn expm_inverse_and_semigroup_properties_hold() {
        let a: SMatrix<f64, 8, 8> = scrambled(9, 2.0);
        let forward = expm(&a);
        let backward = expm(&(-a));
        assert!(
            (forward * backward - SMatrix::<f64, 8, 8>::identity())
                .abs()
                .max()
                < 1e-11
        );
        let half = expm(&(a * 0.5));
        assert!(((half * half) - forward).abs().max() < 1e-11 * forward.abs().max());
    }

    /// Fine-step RK4 of ẋ = Ax + Bu + E over one sample with u held: the ZOH must match it.
    #[test]
    fn zoh_matches_fine_step_integration_of_the_continuous_model() {
        for (body, sample_time) in [
            (kaxan(), 0.1),
            (kaxan_with_sphere(), 0.1),
            (kaxan_with_sphere(), 0.5),
        ] {
            let model = LinearModel::from_body(&body);
            let discrete = model.discretise(sample_time);
            let x0 = StateVector::from_column_slice(&[0.5, -1.0, 2.0, 0.3, 0.2, -0.1, 0.05, -0.4]);
            let u = Vector4::new(60.0, -35.0, 80.0, 9.0);
            let steps = 10_000;
            let h = sample_time / steps as f64;
            let mut x = x0;
            for _ in 0..steps {
                let k1 = model.derivative(&x, &u);
                let k2 = model.derivative(&(x + k1 * (h / 2.0)), &u);
                let k3 = model.derivative(&(x + k2 * (h / 2.0)), &u);
                let k4 = model.derivative(&(x + k3 * h), &u);
                x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
            }
            let zoh = discrete.step(&x0, &u);
            assert!(
                (zoh - x).abs().max() < 1e-12,
                "T_s {sample_time}: {}",
                zoh - x
            );
        }
    }

    #[test]
    fn the_velocity_block_of_the_kaxan_is_stable() {
        let model = LinearModel::from_body(&kaxan_with_sphere());
        let abscissa = model.velocity_block_abscissa();
        assert!(abscissa < -0.3 && abscissa > -0.6, "{abscissa}");
    }
}
