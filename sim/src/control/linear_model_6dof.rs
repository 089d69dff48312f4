//! The linear model (17) generalised to all six DOFs: the 12-state form the MPC and the adaptive
//! MPC predict with when a scenario controls `dofs: all`.
//!
//! State x = [η; η̇] = [x y z φ θ ψ ẋ ẏ ż φ̇ θ̇ ψ̇] (inertial NED, m and rad), inputs
//! u = τ_η = [X Y Z K M N] and the constant input w = 1:
//!
//! ```text
//! ẋ = A·x + B·u + E·w,   A = [0 I; −M⁻¹G  −M⁻¹D_l],   B = [0; M⁻¹],   E = [0; −M⁻¹·g(0)]
//! ```
//!
//! with M = M_B + M_A and D_l the full 6×6 matrices, g(η) the hydrostatic vector of (9) and
//! G = ∂g/∂η at η = 0 its linearisation. Over {x, y, z, ψ} this is (17) exactly (there g(0) is the
//! net weight in heave and G vanishes); roll and pitch add what (17) had no need for: the
//! restoring stiffness of the metacentric heights (G's φ and θ columns) and any constant moment of
//! a horizontally offset centre of gravity (g(0)'s K and M entries). Like (17) it is linearised at
//! φ = θ = 0 and ignores the yaw rotation of M (J(η) ≈ diag(R(ψ), I) with M taken in the body).

use nalgebra::{SMatrix, SVector, Vector6};

use crate::linalg::expm;
use crate::plant::body::RigidBody;
use crate::plant::dynamics::hydrostatic_force_trig;

/// States [η; η̇].
pub const STATES: usize = 12;
/// Inputs τ_η = [X Y Z K M N].
pub const INPUTS: usize = 6;
/// States, inputs and the constant input w: the size of the augmented ZOH generator.
pub const AUGMENTED: usize = STATES + INPUTS + 1;

pub type StateMatrix = SMatrix<f64, STATES, STATES>;
pub type InputMatrix = SMatrix<f64, STATES, INPUTS>;
pub type StateVector = SVector<f64, STATES>;
pub type InputVector = Vector6<f64>;
pub type AugmentedMatrix = SMatrix<f64, AUGMENTED, AUGMENTED>;

/// Names of the states, for series and errors.
pub const STATE_NAMES: [&str; STATES] = [
    "x", "y", "z", "phi", "theta", "psi", "xdot", "ydot", "zdot", "phidot", "thetadot", "psidot",
];
/// Names of the inputs [X Y Z K M N] and the constant input w.
pub const INPUT_NAMES: [&str; INPUTS + 1] = ["X", "Y", "Z", "K", "M", "N", "w"];

/// The continuous 12-state model ẋ = A·x + B·u + E·w with w = 1.
#[derive(Debug, Clone, PartialEq)]
pub struct FullModel {
    pub a: StateMatrix,
    pub b: InputMatrix,
    /// Column of the constant input w = 1 (the hydrostatic imbalance at level).
    pub e: StateVector,
}

/// Its zero-order-hold discretisation, eq. (30) generalised: x(k+1) = A_d·x(k) + B_d·u(k) + E_d.
#[derive(Debug, Clone, PartialEq)]
pub struct FullDiscreteModel {
    pub a: StateMatrix,
    pub b: InputMatrix,
    pub e: StateVector,
    /// Sample time T_s (s).
    pub sample_time: f64,
}

/// g(0) and G = ∂g/∂η at η = 0 of the hydrostatic vector (9). g's entries are linear in
/// sin θ, cos θ·sin φ and cos θ·cos φ, whose derivatives at level are (0, 1, 0) in φ and
/// (1, 0, 0) in θ: evaluating (9) at those "trigonometric values" gives the columns exactly.
pub fn hydrostatic_linearisation(body: &RigidBody) -> (Vector6<f64>, SMatrix<f64, 6, 6>) {
    let at_level = hydrostatic_force_trig(body, [0.0, 1.0, 0.0, 1.0]);
    let roll_column = hydrostatic_force_trig(body, [1.0, 0.0, 0.0, 1.0]);
    let pitch_column = hydrostatic_force_trig(body, [0.0, 0.0, 1.0, 1.0]);
    let mut stiffness = SMatrix::<f64, 6, 6>::zeros();
    stiffness.set_column(3, &roll_column);
    stiffness.set_column(4, &pitch_column);
    (at_level, stiffness)
}

impl FullModel {
    /// The 12-state (17) of a rigid body (bare vehicle or vehicle with payloads).
    pub fn from_body(body: &RigidBody) -> Self {
        let mass_inverse = body.mass_matrix_inverse;
        let (at_level, stiffness) = hydrostatic_linearisation(body);
        let mut a = StateMatrix::zeros();
        a.fixed_view_mut::<6, 6>(0, 6)
            .copy_from(&SMatrix::<f64, 6, 6>::identity());
        a.fixed_view_mut::<6, 6>(6, 0)
            .copy_from(&(-mass_inverse * stiffness));
        a.fixed_view_mut::<6, 6>(6, 6)
            .copy_from(&(-mass_inverse * body.linear_damping));
        let mut b = InputMatrix::zeros();
        b.fixed_view_mut::<6, 6>(6, 0).copy_from(&mass_inverse);
        let mut e = StateVector::zeros();
        e.fixed_rows_mut::<6>(6)
            .copy_from(&(-mass_inverse * at_level));
        Self { a, b, e }
    }

    /// The augmented generator [A B E; 0 0 0] whose exponential is the ZOH map.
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

    /// Exact ZOH discretisation: exp([A B E; 0 0 0]·T_s) = [A_d B_d E_d; 0 I], eq. (30).
    pub fn discretise(&self, sample_time: f64) -> FullDiscreteModel {
        let phi = expm(&(self.augmented() * sample_time));
        FullDiscreteModel {
            a: phi.fixed_view::<STATES, STATES>(0, 0).into_owned(),
            b: phi.fixed_view::<STATES, INPUTS>(0, STATES).into_owned(),
            e: phi.fixed_view::<STATES, 1>(0, STATES + INPUTS).into_owned(),
            sample_time,
        }
    }

    /// ẋ at (x, u) with w = 1.
    pub fn derivative(&self, state: &StateVector, input: &InputVector) -> StateVector {
        self.a * state + self.b * input + self.e
    }

    /// The largest real part of the eigenvalues of A without the four integrators x, y, z, ψ
    /// (1/s): the block of the six rates and the two restored angles φ, θ, which decides whether
    /// the model is stable (the analogue of (17)'s velocity block).
    pub fn damped_abscissa(&self) -> f64 {
        const ROWS: [usize; 8] = [3, 4, 6, 7, 8, 9, 10, 11];
        let block = SMatrix::<f64, 8, 8>::from_fn(|i, j| self.a[(ROWS[i], ROWS[j])]);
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

impl FullDiscreteModel {
    /// One step with w = 1.
    pub fn step(&self, state: &StateVector, input: &InputVector) -> StateVector {
        self.a * state + self.b * input + self.e
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::linear_model::LinearModel;
    use crate::experiment::presets;
    use crate::plant::dynamics::hydrostatic_force;

    fn heavy() -> RigidBody {
        let (vehicle, environment) = presets::vehicle("bluerov2_heavy").unwrap();
        RigidBody::vehicle(&vehicle, &environment)
    }

    fn heavy_with_sphere() -> RigidBody {
        let (_, environment) = presets::vehicle("bluerov2_heavy").unwrap();
        let sphere = presets::heavy_sphere(&environment);
        heavy().with_payload(&sphere.contribution(&environment), &environment)
    }

    #[test]
    fn the_hydrostatic_linearisation_matches_central_differences_of_eq_9() {
        let body = heavy_with_sphere();
        let (at_level, stiffness) = hydrostatic_linearisation(&body);
        assert_eq!(at_level, hydrostatic_force(&body, &Vector6::zeros()));
        let h = 1e-6;
        for dof in 0..6 {
            let mut plus = Vector6::zeros();
            plus[dof] = h;
            let difference =
                (hydrostatic_force(&body, &plus) - hydrostatic_force(&body, &-plus)) / (2.0 * h);
            assert!(
                (difference - stiffness.column(dof)).norm() < 1e-7,
                "dof {dof}: {difference} vs {}",
                stiffness.column(dof)
            );
        }
        // A centre of buoyancy above the centre of gravity makes roll and pitch restoring.
        assert!(
            stiffness[(3, 3)] > 0.0 && stiffness[(4, 4)] > 0.0,
            "{stiffness}"
        );
    }

    /// M·ẍ-rows = −G·η − D_l·η̇ + τ_η − g(0): the lower half of (A, B, E) times M.
    #[test]
    fn the_lower_half_times_m_is_the_linearised_equation_of_motion() {
        for body in [heavy(), heavy_with_sphere()] {
            let model = FullModel::from_body(&body);
            let mass = body.mass_matrix();
            let (at_level, stiffness) = hydrostatic_linearisation(&body);
            let lower_a = model.a.fixed_view::<6, 12>(6, 0).into_owned();
            let positions = mass * lower_a.fixed_view::<6, 6>(0, 0);
            let rates = mass * lower_a.fixed_view::<6, 6>(0, 6);
            assert!((positions + stiffness).abs().max() < 1e-9, "{positions}");
            assert!((rates + body.linear_damping).abs().max() < 1e-9, "{rates}");
            let inputs = mass * model.b.fixed_view::<6, 6>(6, 0);
            assert!((inputs - SMatrix::<f64, 6, 6>::identity()).abs().max() < 1e-9);
            let constant = mass * model.e.fixed_rows::<6>(6);
            assert!((constant + at_level).norm() < 1e-9, "{constant}");
            // The upper half is η̇ = η̇.
            assert_eq!(
                model.a.fixed_view::<6, 6>(0, 6),
                SMatrix::<f64, 6, 6>::identity()
            );
        }
    }

    /// With a payload the heave entry of E is the net weight through M⁻¹, as in (17).
    #[test]
    fn over_x_y_z_psi_it_carries_the_4dof_models_hydrostatic_column() {
        let body = heavy_with_sphere();
        let full = FullModel::from_body(&body);
        let four = LinearModel::from_body(&body);
        assert!(four.e[6] > 0.0, "the Heavy with the sphere sinks");
        let relative = (full.e[8] - four.e[6]).abs() / four.e[6];
        // Equal up to the coupling of heave with roll/pitch through M's off-diagonal terms.
        assert!(relative < 0.05, "{} vs {}", full.e[8], four.e[6]);
    }

    /// Fine-step RK4 of ẋ = Ax + Bu + E over one sample with u held: the ZOH must match it.
    #[test]
    fn zoh_matches_fine_step_integration_of_the_continuous_12_state_model() {
        for (body, sample_time) in [
            (heavy(), 0.1),
            (heavy_with_sphere(), 0.1),
            (heavy_with_sphere(), 0.5),
        ] {
            let model = FullModel::from_body(&body);
            let discrete = model.discretise(sample_time);
            let x0 = StateVector::from_column_slice(&[
                0.5, -1.0, 2.0, 0.1, -0.05, 0.3, 0.2, -0.1, 0.05, 0.3, -0.2, -0.4,
            ]);
            let u = InputVector::new(20.0, -15.0, 30.0, 1.5, -2.0, 3.0);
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
                (zoh - x).abs().max() < 1e-11,
                "T_s {sample_time}: {}",
                zoh - x
            );
        }
    }

    #[test]
    fn the_heavys_roll_and_pitch_modes_are_damped_oscillators() {
        let model = FullModel::from_body(&heavy_with_sphere());
        let abscissa = model.damped_abscissa();
        assert!(abscissa < 0.0, "{abscissa}");
        // Roll: φ̈ = −(G₄₄/M₄₄)·φ − …: a positive stiffness on the φ̇ row.
        assert!(
            model.a[(9, 3)] < 0.0 && model.a[(10, 4)] < 0.0,
            "{}",
            model.a
        );
    }
}
