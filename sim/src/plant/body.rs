//! The rigid body the dynamics integrate: the vehicle alone or combined with the objects it holds,
//! eqs. (6)-(7) and (12)-(16).

use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector6};

use crate::math::skew;
use crate::plant::payload::{InertiaTransfer, PayloadContribution, transfer_inertia};
use crate::plant::vehicle::{Environment, VehicleParams};

/// Mass, hydrostatic and damping data of one rigid body, about the body-frame origin.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBody {
    /// Total mass m (kg), eq. (12b).
    pub mass: f64,
    /// Total displaced volume ∇ (m³), eq. (12a).
    pub volume: f64,
    /// Centre of gravity r_g^b (m), eq. (12d).
    pub center_of_gravity: Vector3<f64>,
    /// Centre of buoyancy r_b^b (m), eq. (12c).
    pub center_of_buoyancy: Vector3<f64>,
    /// Weight W = m·g (N).
    pub weight: f64,
    /// Buoyancy B = ρ·∇·g (N).
    pub buoyancy: f64,
    /// Inertia about the body origin I^b, eqs. (6b), (13)-(14).
    pub inertia_origin: Matrix3<f64>,
    /// Rigid-body mass matrix M_B, eq. (6a).
    pub rigid_body_mass: Matrix6<f64>,
    /// Added-mass matrix M_A, eqs. (7), (16a).
    pub added_mass: Matrix6<f64>,
    /// Linear damping D_l, eqs. (10), (16b).
    pub linear_damping: Matrix6<f64>,
    /// Diagonal of the quadratic damping D_q, eq. (10).
    pub quadratic_damping: Vector6<f64>,
    /// (M_B + M_A)⁻¹, factored once: the dynamics need it at every evaluation.
    pub mass_matrix_inverse: Matrix6<f64>,
}

impl RigidBody {
    /// The bare vehicle.
    pub fn vehicle(params: &VehicleParams, environment: &Environment) -> Self {
        let r_g = Vector3::from(params.center_of_gravity_m);
        // (6b): I^b = I_g − m·S²(r_g), the parallel-axis theorem.
        let inertia_origin = transfer_inertia(
            &Matrix3::from_diagonal(&Vector3::from(params.inertia_kg_m2)),
            params.mass_kg,
            &r_g,
            InertiaTransfer::ParallelAxis,
        );
        Self::assemble(
            params.mass_kg,
            params.displaced_volume_m3,
            r_g,
            Vector3::from(params.center_of_buoyancy_m),
            inertia_origin,
            Matrix6::from_diagonal(&Vector6::from(params.added_mass)),
            Matrix6::from_diagonal(&Vector6::from(params.linear_damping)),
            Vector6::from(params.quadratic_damping),
            environment,
        )
    }

    /// This body holding `payload` rigidly: eqs. (12a)-(12d), (14) and the superposition of (16).
    pub fn with_payload(&self, payload: &PayloadContribution, environment: &Environment) -> Self {
        let mass = self.mass + payload.mass_kg;
        let volume = self.volume + payload.volume_m3;
        let center_of_gravity =
            (self.mass * self.center_of_gravity + payload.mass_kg * payload.position) / mass;
        let center_of_buoyancy = if volume > 0.0 {
            (self.volume * self.center_of_buoyancy + payload.volume_m3 * payload.position) / volume
        } else {
            self.center_of_buoyancy
        };
        Self::assemble(
            mass,
            volume,
            center_of_gravity,
            center_of_buoyancy,
            self.inertia_origin + payload.inertia_origin,
            self.added_mass + payload.added_mass,
            self.linear_damping + payload.linear_damping,
            self.quadratic_damping,
            environment,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        mass: f64,
        volume: f64,
        center_of_gravity: Vector3<f64>,
        center_of_buoyancy: Vector3<f64>,
        inertia_origin: Matrix3<f64>,
        added_mass: Matrix6<f64>,
        linear_damping: Matrix6<f64>,
        quadratic_damping: Vector6<f64>,
        environment: &Environment,
    ) -> Self {
        let rigid_body_mass = rigid_body_mass_matrix(mass, &center_of_gravity, &inertia_origin);
        // A physically meaningful M is symmetric positive definite, hence invertible; validation keeps
        // masses and inertias positive. Fall back to a pseudo-inverse rather than panic on a corner case.
        let total = rigid_body_mass + added_mass;
        let mass_matrix_inverse = total.try_inverse().unwrap_or_else(|| {
            total
                .pseudo_inverse(1e-12)
                .unwrap_or_else(|_| Matrix6::zeros())
        });
        Self {
            mass,
            volume,
            center_of_gravity,
            center_of_buoyancy,
            weight: mass * environment.gravity_m_s2,
            buoyancy: environment.water_density_kg_m3 * volume * environment.gravity_m_s2,
            inertia_origin,
            rigid_body_mass,
            added_mass,
            linear_damping,
            quadratic_damping,
            mass_matrix_inverse,
        }
    }

    /// M = M_B + M_A, eq. (5).
    pub fn mass_matrix(&self) -> Matrix6<f64> {
        self.rigid_body_mass + self.added_mass
    }

    /// Net downward force W − B (N): positive sinks.
    pub fn net_weight(&self) -> f64 {
        self.weight - self.buoyancy
    }

    /// Rows and columns {x, y, z, ψ} of a 6×6 matrix: the 4 DOF of the controller (Section 2.3).
    pub fn four_dof(matrix: &Matrix6<f64>) -> Matrix4<f64> {
        const DOF: [usize; 4] = [0, 1, 2, 5];
        Matrix4::from_fn(|i, j| matrix[(DOF[i], DOF[j])])
    }
}

/// Rigid-body mass matrix, eq. (6a).
pub fn rigid_body_mass_matrix(
    mass: f64,
    r_g: &Vector3<f64>,
    inertia_origin: &Matrix3<f64>,
) -> Matrix6<f64> {
    let s = skew(r_g);
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(Matrix3::identity() * mass));
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-mass * s));
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(mass * s));
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(inertia_origin);
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::payload::PayloadParams;

    fn kaxan() -> RigidBody {
        let env = Environment::default();
        RigidBody::vehicle(&VehicleParams::kaxan(&env), &env)
    }

    #[test]
    fn the_bare_kaxan_is_neutrally_buoyant() {
        let b = kaxan();
        assert!(b.net_weight().abs() < 1e-9);
        assert!((b.mass_matrix()[(0, 0)] - 127.5).abs() < 1e-12);
    }

    #[test]
    fn picking_up_the_sphere_combines_mass_volume_and_centres_eq_12() {
        let env = Environment::default();
        let sphere = PayloadParams::paper_sphere().contribution(&env);
        let b = kaxan().with_payload(&sphere, &env);
        assert!((b.mass - (98.5 + sphere.mass_kg)).abs() < 1e-12);
        // z_g = m₂·0.5 / m
        assert!((b.center_of_gravity[2] - sphere.mass_kg * 0.5 / b.mass).abs() < 1e-12);
        // Net weight of the sphere: (20.004 − 14.476) kg · g ≈ 54.2 N.
        assert!((b.net_weight() - 54.23).abs() < 0.05, "{}", b.net_weight());
        let m = b.mass_matrix();
        assert!((m - m.transpose()).norm() < 1e-9, "M stays symmetric");
        assert!(
            m.symmetric_eigenvalues().iter().all(|&l| l > 0.0),
            "M stays positive definite"
        );
    }
}
