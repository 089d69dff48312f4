//! Objects the vehicle picks up: parameters and the per-object matrices of eqs. (15)-(16).
//!
//! The object is held rigidly, so ROV and object form one rigid body (Section 2.2); the
//! combination itself, eqs. (12)-(14), is in [`crate::plant::body`].

use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::math::skew;
use crate::plant::vehicle::Environment;

/// A named object that payload events pick up and release.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadParams {
    /// Name that payload events refer to.
    pub name: String,
    /// Position of the object's centres of gravity and buoyancy in the body frame (m), eq. (39a).
    pub position_m: [f64; 3],
    pub shape: PayloadShape,
    /// Rotational block of the object's added-mass and damping matrices, eq. (16): `z_squared`
    /// (k·z²·I, as printed) or `point_mass` (−k·S(r)², a point at r with all three offsets).
    #[serde(default, skip_serializing_if = "RotationalBlock::is_printed")]
    pub rotational_block: RotationalBlock,
}

/// The rotational 3×3 block of eq. (16)'s point-object matrices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RotationalBlock {
    /// k·z_g,2²·I, as (16a)-(16b) print it.
    #[default]
    ZSquared,
    /// −k·S(r)² = k·(|r|²I − rrᵀ): the physical point-mass block.
    PointMass,
}

impl RotationalBlock {
    pub fn is_printed(&self) -> bool {
        *self == RotationalBlock::ZSquared
    }
}

/// What the object is. Spheres follow eqs. (15)-(16); anything else is given by its numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum PayloadShape {
    Sphere(SphereParams),
    /// A point-like object given directly by its lumped parameters.
    Custom(CustomPayloadParams),
}

/// A uniform sphere, eqs. (15a)-(15d), with the fixes listed in `docs/MODEL.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SphereParams {
    /// Radius r (m), eq. (39b).
    pub radius_m: f64,
    /// Density ρ_s of the sphere's material (kg/m³), eq. (39b).
    pub density_kg_m3: f64,
    /// Mass to use instead of 4/3·π·ρ_s·r³ (kg). `null`: computed (20.004 kg for the paper's sphere);
    /// the authors' code used exactly 20 kg.
    pub mass_override_kg: Option<f64>,
    /// Drag coefficient C_D of (15d).
    pub drag_coefficient: f64,
    /// Power of r in the drag-to-linear-damping coefficient ½·ρ·C_D·π·r^k of (15d). 2 (an area, as
    /// the text writes; 18.1 N·s/m for the paper's sphere); the authors' parameter file used 3 (2.714).
    pub drag_radius_power: i32,
    /// Include the sphere's own inertia 2/5·m·r² about its centre (the text omits it).
    pub own_inertia: bool,
    /// How the sphere's inertia is carried to the body origin (eq. 13).
    pub inertia_transfer: InertiaTransfer,
    /// Density used in the sphere's added mass ½·ρ·∇ of (15c): the water's (correct, and what the
    /// authors' code does) or the solid's (as (15c) is printed).
    pub added_mass_density: AddedMassDensity,
}

impl SphereParams {
    /// The sphere of eq. (39b) with the printed equations corrected.
    pub fn paper() -> Self {
        Self {
            radius_m: 0.15,
            density_kg_m3: 1415.0,
            mass_override_kg: None,
            drag_coefficient: 0.5,
            drag_radius_power: 2,
            own_inertia: true,
            inertia_transfer: InertiaTransfer::ParallelAxis,
            added_mass_density: AddedMassDensity::Water,
        }
    }
}

/// Carrying an object's inertia from its centre of gravity to the body origin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InertiaTransfer {
    /// I^b = I_g + m·Sᵀ(r)S(r): the parallel-axis theorem, consistent with (6b). Eq. (13) as printed
    /// has the sign of the second term wrong.
    ParallelAxis,
    /// I^b = I_g + m·z²·I on all three axes, like the rotational block of (16) (the authors' code).
    ZSquaredAllAxes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AddedMassDensity {
    Water,
    Solid,
}

/// An object given by its lumped parameters about its own centre of gravity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CustomPayloadParams {
    pub mass_kg: f64,
    pub volume_m3: f64,
    /// Principal moments of inertia about its centre of gravity (kg·m²).
    pub inertia_kg_m2: [f64; 3],
    /// Translational added mass (kg), the same on all three axes (a point-like object).
    pub added_mass_kg: f64,
    /// Translational linear damping (N·s/m), the same on all three axes.
    pub linear_damping_n_s_m: f64,
    pub inertia_transfer: InertiaTransfer,
}

/// The object's own contribution to the combined body, about the body origin.
#[derive(Debug, Clone, PartialEq)]
pub struct PayloadContribution {
    pub mass_kg: f64,
    pub volume_m3: f64,
    pub position: Vector3<f64>,
    /// I_i^b about the body origin, eq. (13) corrected.
    pub inertia_origin: Matrix3<f64>,
    /// A_A,2, eq. (16a).
    pub added_mass: Matrix6<f64>,
    /// D_l,2, eq. (16b).
    pub linear_damping: Matrix6<f64>,
}

impl PayloadParams {
    /// The paper's sphere at [0, 0, 0.5] m, eq. (39).
    pub fn paper_sphere() -> Self {
        Self {
            name: "sphere".into(),
            position_m: [0.0, 0.0, 0.5],
            shape: PayloadShape::Sphere(SphereParams::paper()),
            rotational_block: RotationalBlock::ZSquared,
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        if self.name.is_empty() || self.name.len() > 64 {
            return Err(SpecError::new("name", "must be 1 to 64 characters"));
        }
        check::all_finite("position_m", &self.position_m)?;
        for (i, v) in self.position_m.iter().enumerate() {
            check::in_range(&format!("position_m[{i}]"), *v, -100.0, 100.0)?;
        }
        match &self.shape {
            PayloadShape::Sphere(s) => {
                check::positive("shape.radius_m", s.radius_m)?;
                check::positive("shape.density_kg_m3", s.density_kg_m3)?;
                if let Some(m) = s.mass_override_kg {
                    check::positive("shape.mass_override_kg", m)?;
                }
                check::non_negative("shape.drag_coefficient", s.drag_coefficient)?;
                if !(0..=4).contains(&s.drag_radius_power) {
                    return Err(SpecError::new("shape.drag_radius_power", "must be 0 to 4"));
                }
            }
            PayloadShape::Custom(c) => {
                check::positive("shape.mass_kg", c.mass_kg)?;
                check::non_negative("shape.volume_m3", c.volume_m3)?;
                check::all_non_negative("shape.inertia_kg_m2", &c.inertia_kg_m2)?;
                check::non_negative("shape.added_mass_kg", c.added_mass_kg)?;
                check::non_negative("shape.linear_damping_n_s_m", c.linear_damping_n_s_m)?;
            }
        }
        Ok(())
    }

    /// The object's mass, volume, inertia, added mass and damping about the body origin.
    pub fn contribution(&self, environment: &Environment) -> PayloadContribution {
        let rho = environment.water_density_kg_m3;
        let position = Vector3::from(self.position_m);
        let (mass, volume, inertia_cg, added, damping, transfer) = match &self.shape {
            PayloadShape::Sphere(s) => {
                let r = s.radius_m;
                // (15a) fixed: the displaced volume has no density in it.
                let volume = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
                // (15b)
                let mass = s.mass_override_kg.unwrap_or(s.density_kg_m3 * volume);
                // (15c) fixed: a sphere's added mass is half the displaced *water* mass.
                let added_density = match s.added_mass_density {
                    AddedMassDensity::Water => rho,
                    AddedMassDensity::Solid => s.density_kg_m3,
                };
                let added = 0.5 * added_density * volume;
                // (15d): ½·ρ·C_D·π·r^k (k = 2 as the text writes: 18.1, not the printed 36.2).
                let damping =
                    sphere_linear_damping(rho, s.drag_coefficient, r, s.drag_radius_power);
                let own = if s.own_inertia {
                    0.4 * mass * r * r
                } else {
                    0.0
                };
                (
                    mass,
                    volume,
                    Vector3::repeat(own),
                    added,
                    damping,
                    s.inertia_transfer,
                )
            }
            PayloadShape::Custom(c) => (
                c.mass_kg,
                c.volume_m3,
                Vector3::from(c.inertia_kg_m2),
                c.added_mass_kg,
                c.linear_damping_n_s_m,
                c.inertia_transfer,
            ),
        };
        PayloadContribution {
            mass_kg: mass,
            volume_m3: volume,
            position,
            inertia_origin: transfer_inertia(
                &Matrix3::from_diagonal(&inertia_cg),
                mass,
                &position,
                transfer,
            ),
            added_mass: point_object_matrix(added, &position, self.rotational_block),
            linear_damping: point_object_matrix(damping, &position, self.rotational_block),
        }
    }
}

/// Drag-to-linear-damping coefficient of a sphere, eq. (15d): ½·ρ·C_D·π·r^k.
pub fn sphere_linear_damping(
    water_density: f64,
    drag_coefficient: f64,
    radius: f64,
    power: i32,
) -> f64 {
    0.5 * water_density * drag_coefficient * std::f64::consts::PI * radius.powi(power)
}

/// Inertia about the body origin of a body of inertia `inertia_cg` about its centre at `r`, eq. (13)
/// with the sign fixed (parallel-axis theorem: I_g + m·SᵀS).
pub fn transfer_inertia(
    inertia_cg: &Matrix3<f64>,
    mass: f64,
    r: &Vector3<f64>,
    transfer: InertiaTransfer,
) -> Matrix3<f64> {
    match transfer {
        InertiaTransfer::ParallelAxis => {
            let s = skew(r);
            inertia_cg + mass * s.transpose() * s
        }
        InertiaTransfer::ZSquaredAllAxes => inertia_cg + Matrix3::identity() * mass * r[2] * r[2],
    }
}

/// The 6×6 matrix of a point object with scalar coefficient `k` at `r`, eqs. (16a)-(16b), keeping
/// the printed rotational block k·z²·I.
pub fn point_mass_matrix(k: f64, r: &Vector3<f64>) -> Matrix6<f64> {
    let s = skew(r);
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(Matrix3::identity() * k));
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-k * s));
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(k * s));
    m.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(Matrix3::identity() * k * r[2] * r[2]));
    m
}

/// [`point_mass_matrix`] with the chosen rotational block of eq. (16).
pub fn point_object_matrix(k: f64, r: &Vector3<f64>, block: RotationalBlock) -> Matrix6<f64> {
    let mut m = point_mass_matrix(k, r);
    if block == RotationalBlock::PointMass {
        let s = skew(r);
        m.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-k * s * s));
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_point_mass_block_equals_the_printed_one_on_the_vertical_axis_only() {
        let r = Vector3::new(0.2, -0.1, 0.5);
        let printed = point_object_matrix(3.0, &r, RotationalBlock::ZSquared);
        let point = point_object_matrix(3.0, &r, RotationalBlock::PointMass);
        // −k·S(r)² = k·(|r|²I − rrᵀ), computed independently.
        let expected = (Matrix3::identity() * r.norm_squared() - r * r.transpose()) * 3.0;
        assert!((point.fixed_view::<3, 3>(3, 3) - expected).norm() < 1e-12);
        assert_eq!(
            printed.fixed_view::<3, 3>(0, 0),
            point.fixed_view::<3, 3>(0, 0)
        );
        // For r on the z axis both blocks agree in roll and pitch (k·z²) but the point mass has no yaw term.
        let z = Vector3::new(0.0, 0.0, 0.5);
        let (a, b) = (
            point_object_matrix(2.0, &z, RotationalBlock::ZSquared),
            point_object_matrix(2.0, &z, RotationalBlock::PointMass),
        );
        assert_eq!(a[(3, 3)], b[(3, 3)]);
        assert_eq!(b[(5, 5)], 0.0);
        assert_eq!(a[(5, 5)], 0.5);
    }

    fn paper() -> PayloadContribution {
        PayloadParams::paper_sphere().contribution(&Environment::default())
    }

    #[test]
    fn the_sphere_volume_has_no_density_in_it_eq_15a() {
        let c = paper();
        assert!((c.volume_m3 - 0.014137167).abs() < 1e-8, "{}", c.volume_m3);
        assert!((c.mass_kg - 20.004).abs() < 1e-3, "{}", c.mass_kg);
    }

    #[test]
    fn the_sphere_added_mass_uses_the_water_density_eq_15c() {
        let c = paper();
        let expected = 0.5 * 1024.0 * c.volume_m3; // 7.238 kg
        assert!((c.added_mass[(0, 0)] - expected).abs() < 1e-9);
        assert!((c.added_mass[(2, 2)] - 7.238).abs() < 1e-3);
    }

    #[test]
    fn the_drag_to_damping_coefficient_is_18_1_not_36_2_eq_15d() {
        let d = sphere_linear_damping(1024.0, 0.5, 0.15, 2);
        assert!((d - 18.096).abs() < 1e-3, "{d}");
        assert!((sphere_linear_damping(1024.0, 0.5, 0.15, 3) - 2.714).abs() < 1e-3);
        assert!((paper().linear_damping[(1, 1)] - d).abs() < 1e-12);
    }

    #[test]
    fn the_parallel_axis_term_adds_inertia_eq_13() {
        let c = paper();
        let m = c.mass_kg;
        let own = 0.4 * m * 0.15 * 0.15;
        // An object 0.5 m below the origin adds m·z² about x and y, nothing extra about z.
        assert!((c.inertia_origin[(0, 0)] - (own + m * 0.25)).abs() < 1e-9);
        assert!((c.inertia_origin[(1, 1)] - (own + m * 0.25)).abs() < 1e-9);
        assert!((c.inertia_origin[(2, 2)] - own).abs() < 1e-9);
        assert!(
            c.inertia_origin
                .symmetric_eigenvalues()
                .iter()
                .all(|&l| l > 0.0)
        );
    }

    #[test]
    fn the_point_mass_matrix_is_symmetric() {
        let m = point_mass_matrix(3.0, &Vector3::new(0.1, -0.2, 0.5));
        assert!((m - m.transpose()).norm() < 1e-12);
    }
}
