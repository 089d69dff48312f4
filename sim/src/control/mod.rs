//! The control framework of Section 3 (Figure 3): what every controller sees and returns.
//!
//! A controller maps the tracking state to the desired generalised force τ_η,d in the inertial
//! frame over the 4 controlled DOF {x, y, z, ψ}. The simulator turns it into thruster voltages
//! (see [`crate::plant::thrusters`]) and integrates the plant.
//!
//! Controllers may own *continuous* states (a PID integral, a derivative filter, a sign integral)
//! that the simulator integrates with the plant by the same RK4 step: the controller only gives
//! their derivative. Discrete states (a per-call accumulator, an MPC plan) live in the controller.

pub mod adaptive_mpc;
pub mod adaptive_mpc_6dof;
pub mod allocation;
pub mod external;
pub mod linear_model;
pub mod linear_model_6dof;
pub mod mpc;
pub mod mpc_6dof;
pub mod open_loop;
pub mod pid;
pub mod qp;
pub mod schedule;
pub mod sliding_mode;
pub mod system_id;
pub mod system_id_6dof;

use nalgebra::{Vector3, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::math::wrap_angle;
use crate::plant::body::RigidBody;
use crate::plant::dynamics::Attitude;
use crate::reference::{Reference, ReferenceSample};

/// Everything a controller may use at one evaluation.
pub struct ControlInput<'a> {
    /// Simulated time (s).
    pub time: f64,
    /// Pose η = [x y z φ θ ψ] (inertial NED; m, rad), eq. (1a).
    pub pose: &'a Vector6<f64>,
    /// Body velocity ν = [u v w p q r], eq. (1b).
    pub velocity: &'a Vector6<f64>,
    /// η̇ = J(η)ν, eq. (2).
    pub pose_rate: Vector6<f64>,
    /// Reference η_t at `time` over {x, y, z, ψ}, with its derivatives.
    pub reference: ReferenceSample,
    /// Tracking error η̃ = η_t − η over {x, y, z, ψ}, eq. (20a); the yaw error wrapped to (−π, π].
    pub error: Vector4<f64>,
    /// Its derivative η̃̇ = η̇_t − η̇, eq. (20b).
    pub error_rate: Vector4<f64>,
    /// The whole reference, for controllers that preview it (MPC).
    pub trajectory: &'a dyn Reference,
    /// Generalised force actually applied over the previous plant step (after saturation and the
    /// thrusters' forward fit), mapped to the inertial frame over {X, Y, Z, N} (for identification).
    pub applied_force_inertial: Vector4<f64>,
    /// The same force in the body frame over all six DOFs, τ = [X Y Z K M N] (for the 6-DOF
    /// identification, which maps it to the inertial frame itself).
    pub applied_body_force: Vector6<f64>,
    /// Plant integration step (s).
    pub plant_step: f64,
    /// 0 at the start of a plant step (a major step: discrete controllers update only here); 1-3 at
    /// the intermediate RK4 stages when the scenario evaluates controllers per stage.
    pub stage: usize,
}

/// A change of the plant's payload, announced to controllers at the event time.
pub struct PayloadChange<'a> {
    pub time: f64,
    /// The rigid body after the change (for model-switching controllers).
    pub body: &'a RigidBody,
    /// The bare vehicle (the nominal model of Section 4.1).
    pub nominal_body: &'a RigidBody,
    /// True when the event adds an object, false when it releases one.
    pub pickup: bool,
}

/// Figures a controller reports at the end of a run (merged into the run's metrics) and series
/// (e.g. identified parameters over time) stored with the run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControllerReport {
    /// Flat metrics, e.g. `("mpc_solve_seconds_p99", 1.2e-4)`.
    pub metrics: Vec<(String, f64)>,
    /// Named time series `(name, [(time, value)])`.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// One trajectory-tracking controller (the "control scheme" block of Figure 3).
pub trait Controller: Send {
    /// Number of continuous states the simulator integrates for this controller.
    fn continuous_state_len(&self) -> usize {
        0
    }

    /// Derivative of the continuous states at this input.
    fn state_derivative(&self, _input: &ControlInput, _state: &[f64], _derivative: &mut [f64]) {}

    /// Project the continuous states back onto their admissible set after each step (e.g. an
    /// anti-wind-up clamp).
    fn limit_state(&self, _state: &mut [f64]) {}

    /// The desired inertial force τ_η,d = [X Y Z N] (N, N·m). May advance discrete states.
    fn evaluate(&mut self, input: &ControlInput, state: &[f64]) -> Vector4<f64>;

    /// Forget discrete internal state (the simulator zeroes the continuous states itself).
    fn reset(&mut self) {}

    /// The plant's payload changed.
    fn on_payload_change(&mut self, _change: &PayloadChange) {}

    /// [K_η, M_η] of τ_η,d for controllers that control roll and pitch themselves (the 6-DOF MPC
    /// and adaptive MPC with `control.dofs: all`), held since the last `evaluate`; `None` leaves
    /// them to `control.roll_pitch_hold`.
    fn roll_pitch_force(&self) -> Option<[f64; 2]> {
        None
    }

    /// End-of-run figures.
    fn report(&self) -> ControllerReport {
        ControllerReport::default()
    }
}

/// What a controller is built from (besides its own settings).
pub struct ControllerContext<'a> {
    /// The bare vehicle: the nominal model of Section 4.1.
    pub nominal_body: &'a RigidBody,
    /// Plant integration step (s).
    pub plant_step: f64,
    /// Scenario duration (s).
    pub duration: f64,
    /// The thruster chain (for controllers that constrain thrust).
    pub thrusters: &'a crate::plant::thrusters::Thrusters,
    /// The run's clock, for controllers that report their compute time.
    pub stopwatch: crate::stopwatch::Stopwatch,
    /// The controlled DOFs (`control.dofs`): `all` selects the 6-DOF MPC and adaptive MPC.
    pub dofs: allocation::ControlledDofs,
    /// The scenario's eq. (21) map (`control.force_transform`).
    pub force_transform: ForceTransform,
}

/// Inertial → body force map of eq. (21) (a scenario's `control.force_transform`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForceTransform {
    Transpose,
    Inverse,
}

/// τ_η over all six DOFs from an applied body force: the inverse of [`body_force_6dof`]
/// (J⁻ᵀ after Jᵀ, J after J⁻¹).
pub fn inertial_force_6dof(
    transform: ForceTransform,
    attitude: &Attitude,
    body_force: &Vector6<f64>,
) -> Vector6<f64> {
    let j = attitude.jacobian();
    match transform {
        ForceTransform::Transpose => j
            .transpose()
            .try_inverse()
            .map_or_else(Vector6::zeros, |inverse| inverse * body_force),
        ForceTransform::Inverse => j * body_force,
    }
}

/// Tracking error (20a)-(20b) over {x, y, z, ψ}; the yaw error wrapped to (−π, π].
pub fn tracking_error(
    reference: &ReferenceSample,
    pose: &Vector6<f64>,
    pose_rate: &Vector6<f64>,
) -> (Vector4<f64>, Vector4<f64>) {
    let error = Vector4::new(
        reference.position[0] - pose[0],
        reference.position[1] - pose[1],
        reference.position[2] - pose[2],
        wrap_angle(reference.position[3] - pose[5]),
    );
    let rate = Vector4::new(
        reference.velocity[0] - pose_rate[0],
        reference.velocity[1] - pose_rate[1],
        reference.velocity[2] - pose_rate[2],
        reference.velocity[3] - pose_rate[5],
    );
    (error, rate)
}

/// τ_d over {X, Y, Z, N} from τ_η,d: Jᵀ (default) or J⁻¹ as eq. (21) prints. With τ_η,d
/// zero in roll and pitch only the last column of each angular block matters:
/// (Tᵀ)₃₃ = cφ/cθ and (T⁻¹)₃₃ = cθ·cφ.
pub fn body_force_4dof(
    transform: ForceTransform,
    attitude: &Attitude,
    force_inertial: &Vector4<f64>,
) -> Vector4<f64> {
    let linear = attitude.rotation.transpose()
        * Vector3::new(force_inertial[0], force_inertial[1], force_inertial[2]);
    let [_, cos_roll, _, cos_pitch] = attitude.roll_pitch_trig;
    let yaw_gain = match transform {
        ForceTransform::Transpose => attitude.angular[(2, 2)],
        ForceTransform::Inverse => cos_pitch * cos_roll,
    };
    Vector4::new(
        linear[0],
        linear[1],
        linear[2],
        yaw_gain * force_inertial[3],
    )
}

/// The applied body force seen in the inertial frame over {X, Y, Z, N}: the inverse of the
/// force transform in use (J⁻ᵀ = diag(R, T⁻ᵀ), with T⁻¹'s last column (−sθ, sφcθ, cφcθ), or J).
pub fn inertial_force(
    transform: ForceTransform,
    attitude: &Attitude,
    body_force: &Vector6<f64>,
) -> Vector4<f64> {
    let linear = attitude.rotation * Vector3::new(body_force[0], body_force[1], body_force[2]);
    let [sin_roll, cos_roll, sin_pitch, cos_pitch] = attitude.roll_pitch_trig;
    let yaw_row = match transform {
        ForceTransform::Transpose => {
            Vector3::new(-sin_pitch, sin_roll * cos_pitch, cos_roll * cos_pitch)
        }
        ForceTransform::Inverse => attitude.angular.row(2).transpose(),
    };
    let yaw = yaw_row.dot(&Vector3::new(body_force[3], body_force[4], body_force[5]));
    Vector4::new(linear[0], linear[1], linear[2], yaw)
}

/// Roll and pitch held at zero when all six DOFs are controlled (`control.roll_pitch_hold`):
/// K_η = k_p,φ·(0 − φ) − k_d,φ·φ̇ and M_η likewise in θ, generalised forces on the Euler angles
/// that eq. (21) maps to the body like the other four.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RollPitchHold {
    /// [k_p,φ, k_p,θ] (N·m/rad).
    pub kp: [f64; 2],
    /// [k_d,φ, k_d,θ] (N·m·s/rad).
    pub kd: [f64; 2],
}

impl RollPitchHold {
    pub fn validate(&self) -> Result<(), SpecError> {
        for (name, gains) in [("kp", &self.kp), ("kd", &self.kd)] {
            for (i, g) in gains.iter().enumerate() {
                check::in_range(&format!("{name}[{i}]"), *g, 0.0, 1e9)?;
            }
        }
        Ok(())
    }

    /// [K_η, M_η] at pose η with rate η̇.
    pub fn force(&self, pose: &Vector6<f64>, pose_rate: &Vector6<f64>) -> [f64; 2] {
        [
            -self.kp[0] * pose[3] - self.kd[0] * pose_rate[3],
            -self.kp[1] * pose[4] - self.kd[1] * pose_rate[4],
        ]
    }
}

/// τ_d over all six DOFs from τ_η,d = [X Y Z K M N], eq. (21): Jᵀ (default) or J⁻¹.
pub fn body_force_6dof(
    transform: ForceTransform,
    attitude: &Attitude,
    force_inertial: &Vector6<f64>,
) -> Vector6<f64> {
    let j = attitude.jacobian();
    match transform {
        ForceTransform::Transpose => j.transpose() * force_inertial,
        ForceTransform::Inverse => j
            .try_inverse()
            .map_or_else(Vector6::zeros, |inverse| inverse * force_inertial),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::dynamics;

    fn attitude() -> (Vector6<f64>, Attitude) {
        let pose = Vector6::new(1.0, -2.0, 0.5, 0.2, -0.15, 0.9);
        (pose, Attitude::new(&pose))
    }

    #[test]
    fn the_closed_form_force_transforms_equal_the_jacobian_products() {
        let (pose, a) = attitude();
        let j = dynamics::jacobian(&pose);
        let j_inverse = j.try_inverse().unwrap();
        let f = Vector4::new(30.0, -12.0, 7.0, 4.0);
        let tau_eta = Vector6::new(f[0], f[1], f[2], 0.0, 0.0, f[3]);
        for (transform, matrix) in [
            (ForceTransform::Transpose, j.transpose()),
            (ForceTransform::Inverse, j_inverse),
        ] {
            let full = matrix * tau_eta;
            let expected = Vector4::new(full[0], full[1], full[2], full[5]);
            assert!(
                (body_force_4dof(transform, &a, &f) - expected).norm() < 1e-12,
                "{transform:?}"
            );
        }
        let body = Vector6::new(10.0, 5.0, -3.0, 0.4, -0.7, 2.0);
        for (transform, matrix) in [
            (ForceTransform::Transpose, j_inverse.transpose()),
            (ForceTransform::Inverse, j),
        ] {
            let full = matrix * body;
            let expected = Vector4::new(full[0], full[1], full[2], full[5]);
            assert!(
                (inertial_force(transform, &a, &body) - expected).norm() < 1e-12,
                "{transform:?}"
            );
        }
    }

    #[test]
    fn force_transforms_agree_when_level_and_differ_when_tilted() {
        let level = Attitude::new(&Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.7));
        let f = Vector4::new(1.0, 2.0, 3.0, 4.0);
        let (t, i) = (ForceTransform::Transpose, ForceTransform::Inverse);
        assert!((body_force_4dof(t, &level, &f) - body_force_4dof(i, &level, &f)).norm() < 1e-15);
        let (_, tilted) = attitude();
        assert!(
            (body_force_4dof(t, &tilted, &f)[3] - body_force_4dof(i, &tilted, &f)[3]).abs() > 1e-3
        );
    }
}
