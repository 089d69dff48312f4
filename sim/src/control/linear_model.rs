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

use crate::linalg::expm;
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

#[cfg(test)]
mod tests {
    use super::*;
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

    /// A deterministic pseudo-random matrix (no rand dependency): a linear congruential sequence.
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
