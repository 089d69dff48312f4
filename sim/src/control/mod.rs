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
pub mod linear_model;
pub mod mpc;
pub mod open_loop;
pub mod pid;
pub mod qp;
pub mod schedule;
pub mod sliding_mode;
pub mod system_id;

use nalgebra::{Vector4, Vector6};

use crate::plant::body::RigidBody;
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
}
