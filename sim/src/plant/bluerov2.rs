//! The BlueROV2 Heavy (von Benzon et al. 2022, "An Open-Source Benchmark Simulator: Control of a
//! BlueROV2 Underwater Robot", J. Mar. Sci. Eng. 10(12) 1898), loaded from the compiled-in data
//! file `sim/data/bluerov2-heavy.json` (the parameters with their sources and known conflicts).
//!
//! The file keeps Fossen's signs (X_u̇ = −6.36 means M_A = +6.36); rovlab stores magnitudes. Where
//! sources conflict, the choice is a named constant here, with its reason in docs/MODEL.md.

use serde_json::Value;

use crate::plant::thruster_dynamics::ThrusterDynamics;
use crate::plant::thrusters::{ForceCurve, InverseMode, ThrusterParams, ThrusterPlacement};
use crate::plant::vehicle::{Environment, VehicleParams};

/// The data file, embedded at build time (the core reads no files).
pub const DATA: &str = include_str!("../../data/bluerov2-heavy.json");

/// Water density (kg/m³): the file leaves it unresolved (ports use 1000-1028). The drag was
/// identified in a pool: fresh water, where the Table A1 pair is 0.98 N heavy.
pub const WATER_DENSITY_KG_M3: f64 = 1000.0;
/// The benchmark's input bound: the T200 curve (eq. 18) is defined on u ∈ [−1, 1].
pub const INPUT_LIMIT: f64 = 1.0;

fn data() -> Value {
    serde_json::from_str(DATA).expect("the embedded data file is valid JSON")
}

fn number(v: &Value, name: &str) -> f64 {
    v["parameters"][name]["value"]
        .as_f64()
        .unwrap_or_else(|| panic!("{name} in the data file"))
}

fn triple(v: &Value) -> [f64; 3] {
    let a = v.as_array().expect("a 3-vector");
    std::array::from_fn(|i| a[i].as_f64().expect("a number"))
}

/// Magnitudes of six Fossen derivatives (stored negative).
fn magnitudes(v: &Value, names: [&str; 6]) -> [f64; 6] {
    names.map(|n| -number(v, n))
}

/// The environment of the benchmark: g of its ports (9.82), fresh water.
pub fn environment() -> Environment {
    let v = data();
    Environment {
        water_density_kg_m3: WATER_DENSITY_KG_M3,
        gravity_m_s2: number(&v, "g"),
        ..Environment::default()
    }
}

/// The Heavy of Table A1: m = 13.5 kg, ∇ = 0.0134 m³, CG at the origin, CB 1 cm above it,
/// diagonal added mass and damping, eight T200 thrusters on the benchmark's layout and curve.
pub fn vehicle() -> VehicleParams {
    let v = data();
    let p = &v["parameters"];
    VehicleParams {
        mass_kg: number(&v, "mass"),
        displaced_volume_m3: number(&v, "displaced_volume"),
        center_of_gravity_m: triple(&p["r_g"]["value"]),
        center_of_buoyancy_m: triple(&p["r_b"]["value"]),
        inertia_kg_m2: [number(&v, "Ix"), number(&v, "Iy"), number(&v, "Iz")],
        added_mass: magnitudes(
            &v,
            ["X_udot", "Y_vdot", "Z_wdot", "K_pdot", "M_qdot", "N_rdot"],
        ),
        linear_damping: magnitudes(&v, ["X_u", "Y_v", "Z_w", "K_p", "M_q", "N_r"]),
        quadratic_damping: magnitudes(
            &v,
            [
                "X_uabsu", "Y_vabsv", "Z_wabsw", "K_pabsp", "M_qabsq", "N_rabsr",
            ],
        ),
        thrusters: thrusters(&v),
    }
}

/// Layout of the file's `thrusters` (β₃ = 3π/2, verticals pushing up) and the T200 curve (18).
fn thrusters(v: &Value) -> ThrusterParams {
    let layout: Vec<ThrusterPlacement> = v["thrusters"]
        .as_array()
        .expect("a thruster list")
        .iter()
        .map(|t| ThrusterPlacement {
            position_m: triple(&t["position_m"]),
            direction: triple(&t["direction"]),
        })
        .collect();
    let c = &v["thrust_model"]["benchmark_static_curve"]["coefficients"];
    let odd = |k: &str| c[k].as_f64().expect("a coefficient");
    let coefficients = vec![
        0.0,
        odd("u^1"),
        0.0,
        odd("u^3"),
        0.0,
        odd("u^5"),
        0.0,
        odd("u^7"),
        0.0,
        odd("u^9"),
    ];
    let curve = ForceCurve::Polynomial { coefficients };
    ThrusterParams {
        allocation: None,
        force_curve: vec![curve; layout.len()],
        layout,
        thrust_fit: Vec::new(),
        voltage_fit: Vec::new(),
        voltage_limit_v: INPUT_LIMIT,
        dead_band_v: 0.0,
        inverse: InverseMode::Exact,
        dynamics: ThrusterDynamics::None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::body::RigidBody;
    use crate::plant::thrusters::Thrusters;

    #[test]
    fn the_loaded_parameters_equal_the_data_file() {
        let file: Value = serde_json::from_str(
            &std::fs::read_to_string(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../../shared/data/bluerov2-heavy.json"
            ))
            .unwrap_or_else(|_| DATA.to_string()),
        )
        .unwrap();
        assert_eq!(file, data(), "the embedded copy is the shared data file");
        let h = vehicle();
        h.validate().unwrap();
        assert_eq!(h.mass_kg, 13.5);
        assert_eq!(h.displaced_volume_m3, 0.0134);
        assert_eq!(h.center_of_buoyancy_m, [0.0, 0.0, -0.01]);
        assert_eq!(h.inertia_kg_m2, [0.26, 0.23, 0.37]);
        assert_eq!(h.added_mass, [6.36, 7.12, 18.68, 0.189, 0.135, 0.222]);
        assert_eq!(h.linear_damping, [13.7, 0.0, 33.0, 0.0, 0.8, 0.0]);
        assert_eq!(h.quadratic_damping, [141.0, 217.0, 190.0, 1.19, 0.47, 1.5]);
        // The allocation computed from positions and directions is the file's 6×8 matrix (4 digits).
        let t = h.thrusters.allocation_matrix();
        let given = file["allocation_6x8"].as_array().unwrap();
        for (r, row) in given.iter().enumerate() {
            for (c, x) in row.as_array().unwrap().iter().enumerate() {
                let x = x.as_f64().unwrap();
                assert!(
                    (t[(r, c)] - x).abs() < 1e-4,
                    "T[{r}][{c}] {} vs {x}",
                    t[(r, c)]
                );
            }
        }
        let thrusters = Thrusters::new(&h.thrusters);
        assert!((thrusters.thrust_at(0, 1.0) - 30.4).abs() < 1e-9);
        let env = environment();
        assert_eq!(env.gravity_m_s2, 9.82);
        let body = RigidBody::vehicle(&h, &env);
        // W − B = 132.57 − 131.59 N at ρ = 1000 (the file's cross-check).
        assert!(
            (body.net_weight() - 0.98).abs() < 0.01,
            "{}",
            body.net_weight()
        );
    }
}
