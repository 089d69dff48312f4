//! Linear MPC, Section 3.3.1: cost (27)-(29) over the condensed prediction (31)-(33) of the
//! linearised model (17) discretised by ZOH (30), solved as a QP (see [`crate::control::qp`]).
//!
//! The controller keeps its own sample clock: it recomputes the move u(k) = u(k−1) + Δu(k) when the
//! plant time reaches the next MPC sample (counted in plant steps, never by comparing floats) and
//! holds it in between; the simulator maps the held inertial force to the thrusters at the current
//! attitude every plant step.
//!
//! Timing: with `record_timing` the controller measures each MPC update with the run's
//! [`Stopwatch`] (given in the [`ControllerContext`]; it only feeds the `mpc_solve_seconds_*`
//! metrics and the per-update series `mpc_solve_seconds`, and never changes a result). Turn it off for
//! bit-identical metrics and series across runs.

use nalgebra::{DVector, Matrix4, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use crate::control::linear_model::{
    AuthorsModel, DiscreteModel, INPUTS, LinearModel, ModelMatrices, STATES, StateVector,
};
use crate::control::mpc_6dof::RollPitchWeights;
use crate::control::qp::{MpcQp, QpFailure, QpOutcome, QpSpec};
use crate::control::{
    ControlInput, Controller, ControllerContext, ControllerReport, PayloadChange,
};
use crate::error::{SpecError, check};
use crate::estimation::kalman::{
    DisturbanceEstimator, DisturbanceModel, EstimatorNoise, MatlabEstimator,
    MatlabEstimatorSettings,
};
use crate::plant::body::RigidBody;
use crate::plant::dynamics;
use crate::plant::thrusters::{THRUSTERS, Thrusters};
use crate::stopwatch::Stopwatch;

/// Longest prediction horizon accepted: the dense QP data grow as p².
pub const MAX_PREDICTION_HORIZON: usize = 200;
/// Longest control horizon accepted (4c decision variables).
pub const MAX_CONTROL_HORIZON: usize = 50;

/// Settings of the linear MPC. Defaults are the paper's (Section 4.2) unless stated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcSettings {
    /// MPC sample time T_s (s). Default 0.1 (Section 4.2). A whole multiple of the plant step.
    pub sample_time_s: f64,
    /// Prediction horizon p (samples). Default 25 (Section 4.2); at most 200.
    pub prediction_horizon: usize,
    /// Control horizon c (moves; Δu = 0 beyond it). Default 10 (Section 4.2); at most p and 50.
    pub control_horizon: usize,
    /// W^y per output [x y z ψ ẋ ẏ ż ψ̇], eq. (28). Default all 1 ("W^y is a matrix of 1",
    /// Section 4.2); the authors' code weighted positions only: [1, 1, 1, 1, 0, 0, 0, 0].
    pub output_weights: [f64; STATES],
    /// W^Δu per input [X Y Z N], eq. (29). Default 0.1 (Section 4.2).
    pub rate_weights: [f64; INPUTS],
    /// Penalise the first move Δu(k) too. Default true: MATLAB's MPC (the authors' tool) does;
    /// (29) as printed sums from i = 1 and would leave the first move unpenalised.
    pub penalise_first_move: bool,
    /// Which reference samples the cost compares y(k+i) with. Default `from_next_sample`, as (28).
    pub reference_preview: ReferencePreview,
    /// The prediction model. Default `nominal` (the bare ROV of Section 4.1 for the whole run).
    pub prediction_model: PredictionModel,
    /// Constraints (ours: the paper runs without, Section 3.3.1). Default off.
    pub constraints: MpcConstraints,
    /// Offset-free estimation of integrating disturbances (ours). Default `null`: off, as the paper.
    pub offset_free: Option<OffsetFreeSettings>,
    /// The state the MPC starts its prediction from. Default `measured`: the measured state (or
    /// the `offset_free` filter's estimate), as the paper's MPC; `matlab_default` is the MPC
    /// Toolbox's built-in estimator the authors ran.
    pub estimator: StateEstimator,
    /// Values of the constant input w at the first MPC samples after each (re)start, w = 1
    /// afterwards. Default `[]`: w = 1 throughout. The authors' measured-disturbance signal reached
    /// 1 only at the third sample of their second run (0, 0.01, then 1).
    pub constant_input_start: Vec<f64>,
    /// QP solver options (used only when a constraint binds).
    pub solver: SolverSettings,
    /// Measure the controller's computing time per MPC update (metrics only). Default true.
    pub record_timing: bool,
    /// Weights of roll and pitch, used only by the 6-DOF MPC (`control.dofs: all`).
    #[serde(skip_serializing_if = "RollPitchWeights::is_default")]
    pub roll_pitch: RollPitchWeights,
}

/// The reference the cost compares the prediction y(k+i), i = 1..p, with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferencePreview {
    /// r(t + i·T_s): the reference at the predicted sample, eq. (28).
    FromNextSample,
    /// r(t + (i−1)·T_s): what the authors' MATLAB passed to the MPC block (one sample early).
    FromCurrentTime,
}

/// The state estimate the MPC predicts from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateEstimator {
    /// The measured state (all 8 states are measured), or the `offset_free` filter when set.
    Measured,
    /// MATLAB's default MPC estimator ([`crate::estimation::kalman::MatlabEstimator`]).
    MatlabDefault(MatlabEstimatorSettings),
}

/// The model the MPC predicts with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionModel {
    /// Eq. (17) of the bare vehicle (Section 4.1) for the whole run.
    Nominal,
    /// Eq. (17) of the bare vehicle, switched to the vehicle with its payload at each payload event
    /// (as the authors' published runs did).
    PayloadAware,
    /// Identified on line: the adaptive MPC's model (type `ampc` only), starting from `nominal`.
    Identified,
    /// The authors' stored `ss_rov` (the analytic model of the bare ROV).
    AuthorsSsRov,
    /// The authors' stored `ss_rov_sphere` (identified by them with the sphere on board), for the
    /// whole run.
    AuthorsSsRovSphere,
    /// The authors' pair: `ss_rov` while no payload is held, `ss_rov_sphere` while one is (their
    /// identified model in place of our `payload_aware` switch).
    AuthorsPayloadAware,
    /// A continuous model given by its matrices: A (8×8) and B (8×5, inputs [X Y Z N w]).
    Matrices(Box<ModelMatrices>),
}

/// Constraints of the QP. With all off the QP is the unconstrained one of the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcConstraints {
    /// Keep the desired thruster forces f = T₄⁻¹·Jᵀ(η)·u within what the thrusters deliver at ±the
    /// voltage limit, over the control horizon, with the map frozen at the current attitude.
    /// Default false (paper).
    pub thrust_limits: bool,
    /// Fraction of the thrusters' range the box allows (a margin for the attitude change over the
    /// horizon and the inverse fit's error). Default 1.
    pub thrust_limit_fraction: f64,
    /// |Δu| per second for [X Y Z N] (N/s, N·m/s); `null`: no rate limit. Default `null`.
    pub max_force_rate_per_s: Option<[f64; INPUTS]>,
}

/// Offset-free MPC: a Kalman filter estimates the state and four integrating disturbances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OffsetFreeSettings {
    /// Where the disturbances act. Default `input_force`: observable with C = I and removes the
    /// offset of a constant force (the payload's net weight); `output_position` is MATLAB's default
    /// output integrators on [x y z ψ] (see [`crate::estimation::kalman`] for why it leaves an offset here).
    pub disturbance_model: DisturbanceModel,
    /// Measurement noise std per output [x y z ψ ẋ ẏ ż ψ̇] (m, rad, m/s, rad/s). Default 0.01: a
    /// well-instrumented vehicle; the simulation itself is noise-free. MATLAB assumes 1.
    pub measurement_noise_std: [f64; STATES],
    /// Process noise std on the model states per sample. Default 0: the filter trusts the model and
    /// puts every mismatch into the disturbances.
    pub state_noise_std: f64,
    /// Std of each disturbance integrator's increment per sample (N and N·m for `input_force`, m
    /// and rad for `output_position`). Default 5: the net weight of the sphere (54 N) is learnt
    /// within about 1 s of the pickup in the paper run. MATLAB's default is unit noise through a gain T_s.
    pub disturbance_noise_std: [f64; INPUTS],
}

/// clarabel options for the constrained QP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SolverSettings {
    /// Iteration limit. Default 50 (a 40-variable QP takes 8-15).
    pub max_iterations: u32,
    /// Gap and feasibility tolerance. Default 1e-8 (clarabel's).
    pub tolerance: f64,
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self {
            sample_time_s: 0.1,
            prediction_horizon: 25,
            control_horizon: 10,
            output_weights: [1.0; STATES],
            rate_weights: [0.1; INPUTS],
            penalise_first_move: true,
            reference_preview: ReferencePreview::FromNextSample,
            prediction_model: PredictionModel::Nominal,
            constraints: MpcConstraints::default(),
            offset_free: None,
            estimator: StateEstimator::Measured,
            constant_input_start: Vec::new(),
            solver: SolverSettings::default(),
            record_timing: true,
            roll_pitch: RollPitchWeights::default(),
        }
    }
}

impl Default for MpcConstraints {
    fn default() -> Self {
        Self {
            thrust_limits: false,
            thrust_limit_fraction: 1.0,
            max_force_rate_per_s: None,
        }
    }
}

impl Default for OffsetFreeSettings {
    fn default() -> Self {
        Self {
            disturbance_model: DisturbanceModel::InputForce,
            measurement_noise_std: [0.01; STATES],
            state_noise_std: 0.0,
            disturbance_noise_std: [5.0; INPUTS],
        }
    }
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            tolerance: 1e-8,
        }
    }
}

impl PredictionModel {
    /// `adaptive`: only the adaptive MPC accepts `identified`. Fields relative to the model.
    pub fn validate(&self, adaptive: bool) -> Result<(), SpecError> {
        match self {
            PredictionModel::Identified if !adaptive => Err(SpecError::new(
                "",
                "`identified` is the adaptive controller's model: use controller type `ampc`",
            )),
            PredictionModel::Matrices(m) => {
                for (r, row) in m.a.iter().enumerate() {
                    check::all_finite(&format!("matrices.a[{r}]"), row)?;
                }
                for (r, row) in m.b.iter().enumerate() {
                    check::all_finite(&format!("matrices.b[{r}]"), row)?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

impl MpcConstraints {
    pub fn validate(&self) -> Result<(), SpecError> {
        check::in_range(
            "thrust_limit_fraction",
            self.thrust_limit_fraction,
            0.01,
            1.0,
        )?;
        if let Some(rates) = &self.max_force_rate_per_s {
            for (i, r) in rates.iter().enumerate() {
                check::positive(&format!("max_force_rate_per_s[{i}]"), *r)?;
            }
        }
        Ok(())
    }
}

impl OffsetFreeSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        for (i, v) in self.measurement_noise_std.iter().enumerate() {
            check::in_range(&format!("measurement_noise_std[{i}]"), *v, 1e-9, 1e6)?;
        }
        check::in_range("state_noise_std", self.state_noise_std, 0.0, 1e6)?;
        for (i, v) in self.disturbance_noise_std.iter().enumerate() {
            check::in_range(&format!("disturbance_noise_std[{i}]"), *v, 1e-9, 1e6)?;
        }
        Ok(())
    }
}

impl SolverSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.max_iterations == 0 || self.max_iterations > 1000 {
            return Err(SpecError::new("max_iterations", "must be 1 to 1000"));
        }
        check::in_range("tolerance", self.tolerance, 1e-12, 1e-3)
    }
}

impl MpcSettings {
    /// The authors' weights: positions only (their MATLAB script), everything else the paper's.
    /// The authors' MPC (their `uuvSimRun_mpc_fr.m` and the MPC Toolbox's defaults): positions-only
    /// weights, the reference previewed from the current time, `ss_rov` then `ss_rov_sphere`,
    /// MATLAB's default estimator, and their measured-disturbance signal w.
    pub fn authors() -> Self {
        Self {
            output_weights: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            reference_preview: ReferencePreview::FromCurrentTime,
            prediction_model: PredictionModel::AuthorsPayloadAware,
            estimator: StateEstimator::MatlabDefault(MatlabEstimatorSettings::default()),
            constant_input_start: vec![0.0, 0.01],
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        self.check(false)
    }

    /// `adaptive`: validated as part of the adaptive MPC, which alone accepts `identified`.
    pub(crate) fn check(&self, adaptive: bool) -> Result<(), SpecError> {
        check::in_range("sample_time_s", self.sample_time_s, 1e-4, 10.0)?;
        self.validate_horizons()?;
        self.validate_weights()?;
        self.prediction_model
            .validate(adaptive)
            .map_err(|e| e.within("prediction_model"))?;
        self.constraints
            .validate()
            .map_err(|e| e.within("constraints"))?;
        if let Some(o) = &self.offset_free {
            o.validate().map_err(|e| e.within("offset_free"))?;
        }
        if let StateEstimator::MatlabDefault(e) = &self.estimator {
            if self.offset_free.is_some() {
                return Err(SpecError::new(
                    "estimator",
                    "`matlab_default` has its own disturbance model: leave `offset_free` null",
                ));
            }
            e.validate().map_err(|e| e.within("estimator"))?;
        }
        if self.constant_input_start.len() > 1000 {
            return Err(SpecError::new(
                "constant_input_start",
                "at most 1000 values",
            ));
        }
        check::all_finite("constant_input_start", &self.constant_input_start)?;
        self.roll_pitch
            .validate()
            .map_err(|e| e.within("roll_pitch"))?;
        self.solver.validate().map_err(|e| e.within("solver"))
    }

    fn validate_horizons(&self) -> Result<(), SpecError> {
        if self.prediction_horizon == 0 || self.prediction_horizon > MAX_PREDICTION_HORIZON {
            return Err(SpecError::new(
                "prediction_horizon",
                format!("must be 1 to {MAX_PREDICTION_HORIZON}"),
            ));
        }
        if self.control_horizon == 0 {
            return Err(SpecError::new("control_horizon", "must be at least 1"));
        }
        if self.control_horizon > self.prediction_horizon {
            return Err(SpecError::new(
                "control_horizon",
                "must not exceed prediction_horizon",
            ));
        }
        if self.control_horizon > MAX_CONTROL_HORIZON {
            return Err(SpecError::new(
                "control_horizon",
                format!("must be at most {MAX_CONTROL_HORIZON}"),
            ));
        }
        Ok(())
    }

    fn validate_weights(&self) -> Result<(), SpecError> {
        for (i, w) in self.output_weights.iter().enumerate() {
            check::in_range(&format!("output_weights[{i}]"), *w, 0.0, 1e6)?;
        }
        if self.output_weights[..4].iter().all(|w| *w == 0.0) {
            return Err(SpecError::new(
                "output_weights",
                "must weight at least one position [x y z psi]",
            ));
        }
        for (i, w) in self.rate_weights.iter().enumerate() {
            check::in_range(&format!("rate_weights[{i}]"), *w, 0.0, 1e6)?;
        }
        Ok(())
    }

    /// The model the run starts with (`identified` starts from the nominal model).
    pub fn initial_model(&self, nominal_body: &RigidBody) -> LinearModel {
        match &self.prediction_model {
            PredictionModel::Nominal
            | PredictionModel::PayloadAware
            | PredictionModel::Identified => LinearModel::from_body(nominal_body),
            PredictionModel::AuthorsSsRov | PredictionModel::AuthorsPayloadAware => {
                LinearModel::authors(AuthorsModel::Rov)
            }
            PredictionModel::AuthorsSsRovSphere => LinearModel::authors(AuthorsModel::RovSphere),
            PredictionModel::Matrices(m) => LinearModel::from_matrices(m),
        }
    }

    fn qp_spec(&self, thrust_box: Option<(Vector4<f64>, Vector4<f64>)>) -> QpSpec {
        QpSpec {
            horizon: self.prediction_horizon,
            moves: self.control_horizon,
            output_weights: self.output_weights,
            rate_weights: self.rate_weights,
            penalise_first_move: self.penalise_first_move,
            thrust_box,
            rate_limit: self
                .constraints
                .max_force_rate_per_s
                .map(|r| Vector4::from(r) * self.sample_time_s),
            max_iterations: self.solver.max_iterations,
            tolerance: self.solver.tolerance,
        }
    }
}

/// Plant steps per MPC sample, or the error naming `sample_time_s`.
pub(crate) fn steps_per_sample(sample_time: f64, plant_step: f64) -> Result<i64, SpecError> {
    let ratio = sample_time / plant_step;
    let steps = ratio.round();
    if steps.is_nan() || steps < 1.0 || (ratio - steps).abs() > 1e-6 * steps {
        return Err(SpecError::new(
            "sample_time_s",
            format!("must be a whole multiple of the plant step ({plant_step} s)"),
        ));
    }
    Ok(steps as i64)
}

/// The MPC state x = [x y z ψ ẋ ẏ ż ψ̇] of (17b) from the plant: ψ unwrapped next to the reference
/// (ψ = ψ_ref − wrap(ψ_ref − ψ)) so that the prediction and the previewed reference agree.
pub fn measured_state(input: &ControlInput) -> StateVector {
    let p = input.pose;
    let rate = &input.pose_rate;
    let yaw = input.reference.position[3] - input.error[3];
    StateVector::from_column_slice(&[p[0], p[1], p[2], yaw, rate[0], rate[1], rate[2], rate[5]])
}

/// f = T₄⁻¹·Jᵀ(η)|_{X,Y,Z,N}·τ_η: desired thruster forces for an inertial force at this attitude,
/// the map the simulator applies with its default `transpose` force transform (eqs. (21)-(22)).
pub fn thrust_map(allocation_inverse: &Matrix4<f64>, pose: &Vector6<f64>) -> Matrix4<f64> {
    let jt = dynamics::jacobian(pose).transpose();
    const DOF: [usize; 4] = [0, 1, 2, 5];
    allocation_inverse * Matrix4::from_fn(|i, j| jt[(DOF[i], DOF[j])])
}

/// The thrust each thruster delivers at ∓ the voltage limit (N): the box of `thrust_limits`.
pub fn thrust_range(thrusters: &Thrusters, fraction: f64) -> (Vector4<f64>, Vector4<f64>) {
    let limit = thrusters.params.voltage_limit_v;
    let low = Vector4::from_fn(|i, _| thrusters.thrust_at(i, -limit).min(0.0) * fraction);
    let high = Vector4::from_fn(|i, _| thrusters.thrust_at(i, limit).max(0.0) * fraction);
    (low, high)
}

/// Counters and timings of the MPC updates.
#[derive(Debug, Clone, Default)]
pub(crate) struct MpcStats {
    pub updates: u64,
    pub solve_seconds: Vec<f64>,
    /// The time (s) of each entry of `solve_seconds`.
    pub solve_times: Vec<f64>,
    pub solver_calls: u64,
    pub solver_iterations: u64,
    pub skipped: u64,
    /// Solves that gave no plan, for any reason; of them, `infeasible` proved infeasible and
    /// `limited` stopped at the iteration limit.
    pub failed: u64,
    pub infeasible: u64,
    pub limited: u64,
    pub model_rebuilds: u64,
    pub model_rejections: u64,
    pub disturbance: Vec<(f64, Vector4<f64>)>,
}

impl MpcStats {
    /// The `mpc_*` metrics and series of a run.
    pub fn report(&self, report: &mut ControllerReport) {
        let s = self;
        let metrics = &mut report.metrics;
        metrics.push(("mpc_updates".into(), s.updates as f64));
        if !s.solve_seconds.is_empty() {
            let mut sorted = s.solve_seconds.clone();
            sorted.sort_by(f64::total_cmp);
            let mean = sorted.iter().sum::<f64>() / sorted.len() as f64;
            metrics.push(("mpc_solve_seconds_mean".into(), mean));
            metrics.push(("mpc_solve_seconds_median".into(), percentile(&sorted, 0.5)));
            metrics.push(("mpc_solve_seconds_p99".into(), percentile(&sorted, 0.99)));
            metrics.push((
                "mpc_solve_seconds_max".into(),
                *sorted.last().unwrap_or(&0.0),
            ));
        }
        let iterations = if s.solver_calls > 0 {
            s.solver_iterations as f64 / s.solver_calls as f64
        } else {
            0.0
        };
        metrics.push(("mpc_iterations_mean".into(), iterations));
        metrics.push(("mpc_qp_solved".into(), (s.solver_calls - s.failed) as f64));
        metrics.push(("mpc_qp_failed".into(), s.failed as f64));
        metrics.push(("mpc_qp_iteration_limit".into(), s.limited as f64));
        metrics.push(("mpc_qp_skipped".into(), s.skipped as f64));
        metrics.push(("mpc_infeasible".into(), s.infeasible as f64));
        if !s.solve_seconds.is_empty() {
            // Per MPC update: (time, controller computing time in s), for the solver figure.
            report.series.push((
                "mpc_solve_seconds".into(),
                s.solve_times
                    .iter()
                    .copied()
                    .zip(s.solve_seconds.iter().copied())
                    .collect(),
            ));
        }
        if !s.disturbance.is_empty() {
            for (j, name) in ["X", "Y", "Z", "N"].iter().enumerate() {
                report.series.push((
                    format!("mpc_disturbance_{name}"),
                    s.disturbance.iter().map(|(t, d)| (*t, d[j])).collect(),
                ));
            }
        }
    }
}

/// Where the state the MPC predicts from comes from (the settings allow one at a time).
enum Estimator {
    /// The measured state, as the paper's MPC.
    Measured,
    /// The `offset_free` Kalman filter with its disturbance model. (Both filters are boxed: they
    /// hold fixed-size covariances of several hundred bytes.)
    OffsetFree(Box<DisturbanceEstimator>),
    /// The observer MATLAB's MPC object uses by default (`estimator: matlab_default`).
    Matlab(Box<MatlabEstimator>),
}

impl Estimator {
    fn new(settings: &MpcSettings, discrete: &DiscreteModel) -> Self {
        match (&settings.estimator, &settings.offset_free) {
            (StateEstimator::MatlabDefault(e), _) => {
                Estimator::Matlab(Box::new(MatlabEstimator::new(discrete, e)))
            }
            (StateEstimator::Measured, Some(o)) => {
                let noise = EstimatorNoise {
                    measurement: o.measurement_noise_std,
                    state: o.state_noise_std,
                    disturbance: o.disturbance_noise_std,
                };
                Estimator::OffsetFree(Box::new(DisturbanceEstimator::new(
                    discrete,
                    o.disturbance_model,
                    &noise,
                )))
            }
            (StateEstimator::Measured, None) => Estimator::Measured,
        }
    }

    fn set_model(&mut self, discrete: &DiscreteModel) {
        match self {
            Estimator::Measured => {}
            Estimator::OffsetFree(estimator) => estimator.set_model(discrete),
            Estimator::Matlab(estimator) => estimator.set_model(discrete),
        }
    }

    fn reset(&mut self) {
        match self {
            Estimator::Measured => {}
            Estimator::OffsetFree(estimator) => estimator.reset(),
            Estimator::Matlab(estimator) => estimator.reset(),
        }
    }
}

/// The receding-horizon machinery shared by the MPC and the adaptive MPC.
pub(crate) struct MpcCore {
    pub settings: MpcSettings,
    allocation_inverse: Matrix4<f64>,
    thrust_box: Option<(Vector4<f64>, Vector4<f64>)>,
    steps_per_sample: i64,
    plant_step: f64,
    pub model: LinearModel,
    pub discrete: DiscreteModel,
    qp: MpcQp,
    estimator: Estimator,
    /// MPC samples since the last (re)start.
    samples_since_start: usize,
    next_sample_step: Option<i64>,
    /// u(k−1): the move held now.
    last_input: Vector4<f64>,
    /// The last successful plan u(k..k+c−1) and how many samples ago it was made.
    plan: Vec<Vector4<f64>>,
    plan_age: usize,
    reference: DVector<f64>,
    free: DVector<f64>,
    moves: DVector<f64>,
    pub stats: MpcStats,
    pub stopwatch: Stopwatch,
}

impl MpcCore {
    pub fn new(
        settings: &MpcSettings,
        context: &ControllerContext,
        model: LinearModel,
    ) -> Result<Self, SpecError> {
        let steps_per_sample = steps_per_sample(settings.sample_time_s, context.plant_step)?;
        let thrusters = context.thrusters;
        let allocation_inverse = thrusters
            .params
            .allocation_4dof()
            .try_inverse()
            .unwrap_or_else(Matrix4::zeros);
        let thrust_box = settings
            .constraints
            .thrust_limits
            .then(|| thrust_range(thrusters, settings.constraints.thrust_limit_fraction));
        let discrete = model.discretise(settings.sample_time_s);
        let qp = MpcQp::new(&discrete, &settings.qp_spec(thrust_box))
            .map_err(|e| SpecError::new("prediction_model", e.to_string()))?;
        let estimator = Estimator::new(settings, &discrete);
        let (p, c) = (settings.prediction_horizon, settings.control_horizon);
        let samples = (context.duration / settings.sample_time_s).ceil().max(0.0) as usize + 2;
        let stats = MpcStats {
            solve_seconds: Vec::with_capacity(if settings.record_timing {
                samples.min(1 << 20)
            } else {
                0
            }),
            solve_times: Vec::with_capacity(if settings.record_timing {
                samples.min(1 << 20)
            } else {
                0
            }),
            disturbance: Vec::with_capacity(if matches!(estimator, Estimator::OffsetFree(_)) {
                samples.min(1 << 20)
            } else {
                0
            }),
            ..MpcStats::default()
        };
        Ok(Self {
            settings: settings.clone(),
            allocation_inverse,
            thrust_box,
            steps_per_sample,
            plant_step: context.plant_step,
            model,
            discrete,
            qp,
            estimator,
            samples_since_start: 0,
            next_sample_step: None,
            last_input: Vector4::zeros(),
            plan: vec![Vector4::zeros(); c],
            plan_age: usize::MAX,
            reference: DVector::zeros(STATES * p),
            free: DVector::zeros(STATES * p),
            moves: DVector::zeros(INPUTS * c),
            stats,
            stopwatch: context.stopwatch,
        })
    }

    /// Predict with another model from the next sample on: re-discretise and rebuild the QP data.
    /// On failure (a model the QP cannot use) the current model stays.
    pub fn set_model(&mut self, model: LinearModel) -> Result<(), String> {
        if !model.is_finite() {
            return Err("the model is not finite".into());
        }
        let discrete = model.discretise(self.settings.sample_time_s);
        let qp = MpcQp::new(&discrete, &self.settings.qp_spec(self.thrust_box)).map_err(|e| e.0)?;
        self.estimator.set_model(&discrete);
        self.qp = qp;
        self.model = model;
        self.discrete = discrete;
        self.stats.model_rebuilds += 1;
        Ok(())
    }

    /// The held move, recomputed when an MPC sample is due.
    pub fn evaluate(&mut self, input: &ControlInput) -> Vector4<f64> {
        if input.stage != 0 {
            return self.last_input;
        }
        let step = (input.time / self.plant_step).round() as i64;
        if self.next_sample_step.is_none_or(|next| step >= next) {
            self.update(input);
            self.next_sample_step = Some(step + self.steps_per_sample);
        }
        self.last_input
    }

    /// One MPC sample: estimate the state, preview the reference, solve, follow the plan.
    fn update(&mut self, input: &ControlInput) {
        let started = self
            .settings
            .record_timing
            .then(|| self.stopwatch.seconds());
        let constant_input = self
            .settings
            .constant_input_start
            .get(self.samples_since_start)
            .copied()
            .unwrap_or(1.0);
        self.samples_since_start = self.samples_since_start.saturating_add(1);
        let (state, held, output_offset) = self.estimate(input.time, &measured_state(input));
        self.preview_reference(input);
        self.qp.free_response_with(
            &state,
            &held,
            constant_input,
            output_offset.as_ref(),
            &self.reference,
            &mut self.free,
        );
        let outcome = self.solve(input.pose);
        self.count(outcome);
        self.follow_plan(outcome);
        if let Estimator::Matlab(estimator) = &mut self.estimator {
            estimator.predict(&self.last_input, constant_input);
        }
        self.stats.updates += 1;
        if let Some(started) = started {
            self.stats
                .solve_seconds
                .push(self.stopwatch.seconds_since(started));
            self.stats.solve_times.push(input.time);
        }
    }

    /// The state to predict from, the input held over the prediction (u(k−1), plus an input
    /// disturbance) and an output offset, from the estimator in use.
    fn estimate(
        &mut self,
        time: f64,
        measured: &StateVector,
    ) -> (StateVector, Vector4<f64>, Option<StateVector>) {
        match &mut self.estimator {
            Estimator::Matlab(estimator) => {
                let (x, d) = estimator.correct(measured);
                (x, self.last_input, Some(d))
            }
            Estimator::OffsetFree(estimator) => {
                let (x, d) = estimator.update(measured, &self.last_input);
                self.stats.disturbance.push((time, d));
                match estimator.kind() {
                    DisturbanceModel::InputForce => (x, self.last_input + d, None),
                    DisturbanceModel::OutputPosition => {
                        let mut offset = StateVector::zeros();
                        offset.fixed_rows_mut::<4>(0).copy_from(&d);
                        (x, self.last_input, Some(offset))
                    }
                }
            }
            Estimator::Measured => (*measured, self.last_input, None),
        }
    }

    /// The reference over the prediction horizon, stacked as the outputs [x y z ψ ẋ ẏ ż ψ̇].
    fn preview_reference(&mut self, input: &ControlInput) {
        let ts = self.settings.sample_time_s;
        let first = match self.settings.reference_preview {
            ReferencePreview::FromNextSample => 1.0,
            ReferencePreview::FromCurrentTime => 0.0,
        };
        for i in 0..self.settings.prediction_horizon {
            let sample = input
                .trajectory
                .sample(input.time + (i as f64 + first) * ts);
            let row = STATES * i;
            for j in 0..4 {
                self.reference[row + j] = sample.position[j];
                self.reference[row + 4 + j] = sample.velocity[j];
            }
        }
    }

    /// The QP at this attitude (the thrust box turns with it).
    fn solve(&mut self, pose: &Vector6<f64>) -> QpOutcome {
        let map = if self.qp.has_constraints() {
            thrust_map(&self.allocation_inverse, pose)
        } else {
            Matrix4::identity()
        };
        self.qp
            .solve(&self.free, &self.last_input, &map, &mut self.moves)
    }

    fn count(&mut self, outcome: QpOutcome) {
        match outcome {
            QpOutcome::Unconstrained => {}
            QpOutcome::Skipped => self.stats.skipped += 1,
            QpOutcome::Solved { iterations } => {
                self.stats.solver_calls += 1;
                self.stats.solver_iterations += iterations as u64;
            }
            QpOutcome::Failed { iterations, reason } => {
                self.stats.solver_calls += 1;
                self.stats.solver_iterations += iterations as u64;
                self.stats.failed += 1;
                match reason {
                    QpFailure::Infeasible => self.stats.infeasible += 1,
                    QpFailure::Limit => self.stats.limited += 1,
                    QpFailure::Numerical => {}
                }
            }
        }
    }

    /// A new plan when the solve gave finite moves; otherwise the last plan, shifted.
    fn follow_plan(&mut self, outcome: QpOutcome) {
        let solved = !matches!(outcome, QpOutcome::Failed { .. })
            && self.moves.iter().all(|v| v.is_finite());
        if solved {
            let mut u = self.last_input;
            for (k, planned) in self.plan.iter_mut().enumerate() {
                u += self.moves.fixed_rows::<INPUTS>(INPUTS * k);
                *planned = u;
            }
            self.plan_age = 0;
            self.last_input = self.plan[0];
        } else if self.plan_age != usize::MAX {
            // Shift the last feasible plan: its next move, then its last one held.
            self.plan_age = self.plan_age.saturating_add(1);
            self.last_input = self.plan[self.plan_age.min(self.plan.len() - 1)];
        }
    }

    pub fn reset(&mut self) {
        self.next_sample_step = None;
        self.last_input = Vector4::zeros();
        self.plan_age = usize::MAX;
        self.samples_since_start = 0;
        self.estimator.reset();
    }

    pub fn report(&self, report: &mut ControllerReport) {
        self.stats.report(report);
    }
}

/// The model a payload-switching prediction model switches to at a payload event, if any.
pub(crate) fn payload_model(
    model: &PredictionModel,
    change: &PayloadChange,
) -> Option<LinearModel> {
    match model {
        PredictionModel::PayloadAware => Some(LinearModel::from_body(change.body)),
        PredictionModel::AuthorsPayloadAware => {
            let loaded = change.body.mass != change.nominal_body.mass
                || change.body.volume != change.nominal_body.volume;
            Some(LinearModel::authors(if loaded {
                AuthorsModel::RovSphere
            } else {
                AuthorsModel::Rov
            }))
        }
        _ => None,
    }
}

/// Nearest-rank percentile of sorted values.
pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// The linear MPC of Section 3.3.1 as a controller.
pub struct MpcController {
    core: MpcCore,
}

impl MpcController {
    pub fn new(settings: &MpcSettings, context: &ControllerContext) -> Result<Self, SpecError> {
        settings.validate()?;
        let model = settings.initial_model(context.nominal_body);
        Ok(Self {
            core: MpcCore::new(settings, context, model)?,
        })
    }

    /// The continuous model the MPC predicts with now.
    pub fn model(&self) -> &LinearModel {
        &self.core.model
    }
}

impl Controller for MpcController {
    fn evaluate(&mut self, input: &ControlInput, _state: &[f64]) -> Vector4<f64> {
        self.core.evaluate(input)
    }

    fn reset(&mut self) {
        self.core.reset();
    }

    fn on_payload_change(&mut self, change: &PayloadChange) {
        if let Some(model) = payload_model(&self.core.settings.prediction_model, change) {
            // A validated body always gives a usable model; if not, keep predicting with the old one.
            if self.core.set_model(model).is_err() {
                self.core.stats.model_rejections += 1;
            }
        }
    }

    fn report(&self) -> ControllerReport {
        let mut report = ControllerReport::default();
        self.core.report(&mut report);
        report
    }
}

// Keep the thruster count and the MPC's input count in step: the thrust box is per thruster.
const _: () = assert!(THRUSTERS == INPUTS);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_the_papers_and_valid() {
        let s = MpcSettings::default();
        assert_eq!(
            (s.sample_time_s, s.prediction_horizon, s.control_horizon),
            (0.1, 25, 10)
        );
        assert_eq!(s.output_weights, [1.0; 8]);
        assert_eq!(s.rate_weights, [0.1; 4]);
        s.validate().unwrap();
        MpcSettings::authors().validate().unwrap();
    }

    #[test]
    fn a_control_horizon_longer_than_the_prediction_horizon_is_rejected() {
        let s = MpcSettings {
            control_horizon: 30,
            ..MpcSettings::default()
        };
        let e = s.validate().unwrap_err();
        assert_eq!(e.field, "control_horizon");
        assert!(
            e.rule.contains("must not exceed prediction_horizon"),
            "{}",
            e.rule
        );
    }

    #[test]
    fn a_horizon_beyond_the_cap_is_rejected() {
        let s = MpcSettings {
            prediction_horizon: 201,
            ..MpcSettings::default()
        };
        assert_eq!(s.validate().unwrap_err().field, "prediction_horizon");
    }

    #[test]
    fn the_identified_model_needs_the_adaptive_controller() {
        let s = MpcSettings {
            prediction_model: PredictionModel::Identified,
            ..MpcSettings::default()
        };
        assert_eq!(s.validate().unwrap_err().field, "prediction_model");
    }

    #[test]
    fn a_sample_time_off_the_plant_grid_is_rejected() {
        assert_eq!(steps_per_sample(0.1, 0.01).unwrap(), 10);
        assert_eq!(steps_per_sample(0.3, 0.1).unwrap(), 3);
        let e = steps_per_sample(0.105, 0.01).unwrap_err();
        assert_eq!(e.field, "sample_time_s");
        assert!(steps_per_sample(0.005, 0.01).is_err());
    }

    #[test]
    fn settings_round_trip_through_json_and_reject_unknown_fields() {
        let s = MpcSettings {
            prediction_model: PredictionModel::Matrices(Box::new(
                LinearModel::authors(AuthorsModel::RovSphere).matrices(),
            )),
            offset_free: Some(OffsetFreeSettings::default()),
            constraints: MpcConstraints {
                max_force_rate_per_s: Some([100.0; 4]),
                ..MpcConstraints::default()
            },
            ..MpcSettings::default()
        };
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<MpcSettings>(&json).unwrap(), s);
        let named: MpcSettings =
            serde_json::from_str(r#"{"prediction_model": "authors_ss_rov_sphere"}"#).unwrap();
        assert_eq!(named.prediction_model, PredictionModel::AuthorsSsRovSphere);
        assert!(serde_json::from_str::<MpcSettings>(r#"{"horizon": 3}"#).is_err());
    }

    #[test]
    fn the_thrust_box_is_what_the_thrusters_deliver_at_the_voltage_limit() {
        let thrusters = Thrusters::new(&crate::plant::thrusters::ThrusterParams::kaxan());
        let (low, high) = thrust_range(&thrusters, 1.0);
        assert!(
            (high[0] - 99.92).abs() < 0.05 && (low[0] + 64.57).abs() < 0.05,
            "{low} {high}"
        );
        assert!((high[2] - 103.2).abs() < 0.1, "{high}");
    }
}
