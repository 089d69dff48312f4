//! Vehicle and environment parameters: data, with the Kaxan preset of Section 4.1.

use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::plant::current::CurrentModel;
use crate::plant::thrusters::ThrusterParams;

/// Physical parameters of the bare vehicle (label 1 in Section 2.2), body frame NED.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleParams {
    /// Mass m₁ (kg), eq. (38c).
    pub mass_kg: f64,
    /// Displaced volume ∇₁ (m³). The Kaxan is neutrally buoyant (Section 4.1): ∇₁ = m₁/ρ.
    pub displaced_volume_m3: f64,
    /// Centre of gravity r_g (m, body frame), eq. (38b).
    pub center_of_gravity_m: [f64; 3],
    /// Centre of buoyancy r_b (m, body frame), eq. (38a).
    pub center_of_buoyancy_m: [f64; 3],
    /// Principal moments of inertia about the centre of gravity, diag(I_g) (kg·m²), eq. (38d).
    pub inertia_kg_m2: [f64; 3],
    /// Diagonal of the added-mass matrix M_A (kg, kg·m²), eq. (38e).
    pub added_mass: [f64; 6],
    /// Diagonal of the linear damping matrix D_l, eq. (38f).
    pub linear_damping: [f64; 6],
    /// Diagonal of the quadratic damping matrix D_q, eq. (38g) (zero for the Kaxan).
    pub quadratic_damping: [f64; 6],
    /// Thruster layout and voltage-thrust fits, eqs. (38h)-(38k).
    pub thrusters: ThrusterParams,
}

impl VehicleParams {
    /// The Kaxan ROV of García-Valdovinos et al. (2014), as listed in eqs. (38a)-(38k).
    pub fn kaxan(environment: &Environment) -> Self {
        let mass_kg = 98.5;
        Self {
            mass_kg,
            displaced_volume_m3: mass_kg / environment.water_density_kg_m3,
            center_of_gravity_m: [0.0, 0.0, 0.0],
            center_of_buoyancy_m: [0.0, 0.0, -0.1],
            inertia_kg_m2: [1.32, 2.08, 2.32],
            added_mass: [29.0, 30.0, 90.0, 5.2, 7.2, 3.3],
            linear_damping: [72.0, 77.0, 95.0, 40.0, 30.0, 30.0],
            quadratic_damping: [0.0; 6],
            thrusters: ThrusterParams::kaxan(),
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        check::positive("mass_kg", self.mass_kg)?;
        check::non_negative("displaced_volume_m3", self.displaced_volume_m3)?;
        check::all_finite("center_of_gravity_m", &self.center_of_gravity_m)?;
        check::all_finite("center_of_buoyancy_m", &self.center_of_buoyancy_m)?;
        for (i, v) in self.inertia_kg_m2.iter().enumerate() {
            check::positive(&format!("inertia_kg_m2[{i}]"), *v)?;
        }
        // Added-mass entries may be negative as long as M_B + M_A stays positive definite.
        check::all_finite("added_mass", &self.added_mass)?;
        check::all_non_negative("linear_damping", &self.linear_damping)?;
        check::all_non_negative("quadratic_damping", &self.quadratic_damping)?;
        self.check_mass_matrix()?;
        self.thrusters.validate().map_err(|e| e.within("thrusters"))
    }

    /// M = M_B + M_A of eq. (5) must be symmetric positive definite: (M_B + M_A)⁻¹ drives ν̇.
    fn check_mass_matrix(&self) -> Result<(), SpecError> {
        let env = Environment::default();
        let body = crate::plant::body::RigidBody::vehicle(self, &env);
        let m = body.mass_matrix();
        let smallest = m.symmetric_eigen().eigenvalues.min();
        if !(smallest > 0.0) {
            return Err(SpecError::new(
                "added_mass",
                format!("M_B + M_A must be positive definite (smallest eigenvalue {smallest})"),
            ));
        }
        Ok(())
    }
}

/// The water around the vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Environment {
    /// Sea-water density ρ (kg/m³), eq. (38c).
    pub water_density_kg_m3: f64,
    /// Gravitational acceleration g (m/s²), eq. (38c).
    pub gravity_m_s2: f64,
    /// Steady irrotational current η̇_c (m/s, inertial NED), eq. (4). The paper runs without one.
    pub current_m_s: [f64; 3],
    /// A time-varying current added to `current_m_s`: `steady` (none, the paper) or `gauss_markov`.
    #[serde(default, skip_serializing_if = "CurrentModel::is_steady")]
    pub current: CurrentModel,
}

impl Default for Environment {
    fn default() -> Self {
        Self {
            water_density_kg_m3: 1024.0,
            gravity_m_s2: 9.81,
            current_m_s: [0.0; 3],
            current: CurrentModel::Steady,
        }
    }
}

impl Environment {
    pub fn validate(&self) -> Result<(), SpecError> {
        check::positive("water_density_kg_m3", self.water_density_kg_m3)?;
        check::non_negative("gravity_m_s2", self.gravity_m_s2)?;
        check::all_finite("current_m_s", &self.current_m_s)?;
        self.current.validate().map_err(|e| e.within("current"))
    }
}
