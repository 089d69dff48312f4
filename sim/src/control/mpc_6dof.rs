//! The linear MPC of Section 3.3.1 over all six DOFs (`control.dofs: all`): cost (27)-(29) over the
//! condensed prediction (31)-(33) of the 12-state model (17) generalised
//! ([`crate::control::linear_model_6dof`]), with roll and pitch references 0.
//!
//! It is the paper's MPC with the state and input sets widened: the same sample clock, horizons,
//! weights on [x y z ψ ẋ ẏ ż ψ̇] and [X Y Z N] (from [`MpcSettings`]) plus the named roll/pitch
//! weights [`RollPitchWeights`], the same penalised first move and reference preview. The force it
//! returns is τ_η = [X Y Z K M N]: [X Y Z N] through [`Controller::evaluate`], [K M] through
//! [`Controller::roll_pitch_force`] in place of `control.roll_pitch_hold`; the simulator maps the
//! six through eq. (21) and the vehicle's allocation (the QP on the Heavy), which owns the thrust
//! limits. The QP is therefore unconstrained, as the paper's: its gain is built once per model
//! (one Cholesky factorisation) and reused at every sample until the model changes.

use nalgebra::{DMatrix, DVector, Vector4};
use serde::{Deserialize, Serialize};

use crate::control::linear_model_6dof::{
    FullDiscreteModel, FullModel, INPUTS, InputVector, STATES, StateVector,
};
use crate::control::mpc::{
    MpcSettings, MpcStats, PredictionModel, ReferencePreview, StateEstimator, steps_per_sample,
};
use crate::control::qp::condensed_prediction;
use crate::control::{
    ControlInput, Controller, ControllerContext, ControllerReport, PayloadChange,
};
use crate::error::{SpecError, check};
use crate::stopwatch::Stopwatch;

/// Weights of roll and pitch in the 6-DOF MPC (`mpc.roll_pitch`; unused with the paper's 4 DOFs).
/// The paper is silent (its MPC has no roll or pitch).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RollPitchWeights {
    /// W^y for [φ θ φ̇ θ̇], eq. (28). Default [10, 10, 1, 1]: with the paper's 1 (its weight of ψ)
    /// the Heavy pitches 0.13 rad RMS on the paper run; 10 on the angles holds it to 0.03, as
    /// level as the PD `roll_pitch_hold` does, without changing the x, y, z, ψ errors.
    pub output_weights: [f64; 4],
    /// W^Δu for [K M], eq. (29). Default 0.1 each, as the paper's for N.
    pub rate_weights: [f64; 2],
}

impl Default for RollPitchWeights {
    fn default() -> Self {
        Self {
            output_weights: [10.0, 10.0, 1.0, 1.0],
            rate_weights: [0.1; 2],
        }
    }
}

impl RollPitchWeights {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        for (i, w) in self.output_weights.iter().enumerate() {
            check::in_range(&format!("output_weights[{i}]"), *w, 0.0, 1e6)?;
        }
        for (i, w) in self.rate_weights.iter().enumerate() {
            check::in_range(&format!("rate_weights[{i}]"), *w, 0.0, 1e6)?;
        }
        Ok(())
    }
}

/// What the 6-DOF MPC does not have (fields relative to the MPC settings): the 8-state models and
/// filters of the paper's MPC, and thrust constraints (the allocation QP enforces the limits).
pub fn validate_for_all_dofs(settings: &MpcSettings) -> Result<(), SpecError> {
    let refuse = |field: &str, rule: &str| Err(SpecError::new(field, rule));
    match settings.prediction_model {
        PredictionModel::Nominal | PredictionModel::PayloadAware | PredictionModel::Identified => {}
        _ => {
            return refuse(
                "prediction_model",
                "with control.dofs all must be nominal, payload_aware or identified (the others are 8-state Kaxan models)",
            );
        }
    }
    if settings.constraints != Default::default() {
        return refuse(
            "constraints",
            "are not available with control.dofs all: the thrust allocation enforces the thrust limits",
        );
    }
    if settings.offset_free.is_some() {
        return refuse(
            "offset_free",
            "is not available with control.dofs all (its filter is 8-state); leave it null",
        );
    }
    if settings.estimator != StateEstimator::Measured {
        return refuse(
            "estimator",
            "must be measured with control.dofs all (matlab_default is 8-state)",
        );
    }
    Ok(())
}

/// W^y over the 12 outputs [x y z φ θ ψ ẋ ẏ ż φ̇ θ̇ ψ̇] and W^Δu over [X Y Z K M N].
fn weights(settings: &MpcSettings) -> ([f64; STATES], [f64; INPUTS]) {
    let (y, u) = (&settings.output_weights, &settings.rate_weights);
    let (rp_y, rp_u) = (
        &settings.roll_pitch.output_weights,
        &settings.roll_pitch.rate_weights,
    );
    (
        [
            y[0], y[1], y[2], rp_y[0], rp_y[1], y[3], y[4], y[5], y[6], rp_y[2], rp_y[3], y[7],
        ],
        [u[0], u[1], u[2], rp_u[0], rp_u[1], u[3]],
    )
}

/// The condensed prediction (32)-(33) of the 12-state model and the unconstrained optimum's gain
/// for the first move: Δu(k) = −K₁·e with e = S_x·x + S_u,1·u(k−1) + H_w·1 − r.
pub struct FullQp {
    /// S_x (12p×12).
    state: DMatrix<f64>,
    /// S_u,1 (12p×6).
    last_input: DMatrix<f64>,
    /// S_u (12p×6c): the first c block columns of (33b).
    pub moves_matrix: DMatrix<f64>,
    /// H_w·[1 … 1]ᵀ (12p).
    constant: DVector<f64>,
    /// H = S_uᵀ·Q·S_u + R_Δ (6c×6c).
    pub hessian: DMatrix<f64>,
    /// The first 6 rows of K = H⁻¹·S_uᵀ·Q: only the first move is applied.
    first_gain: DMatrix<f64>,
    output_weights: [f64; STATES],
}

impl FullQp {
    pub fn new(model: &FullDiscreteModel, settings: &MpcSettings) -> Result<Self, String> {
        let (p, c) = (settings.prediction_horizon, settings.control_horizon);
        let (n, m) = (STATES, INPUTS);
        let (output_weights, rate_weights) = weights(settings);
        let (state, last_input, moves_matrix, constant) =
            condensed_prediction(&model.a, &model.b, &model.e, p, c);
        let gradient_map = DMatrix::from_fn(m * c, n * p, |j, i| {
            output_weights[i % n].powi(2) * moves_matrix[(i, j)]
        });
        let mut hessian = &gradient_map * &moves_matrix;
        for j in 0..m * c {
            if j >= m || settings.penalise_first_move {
                hessian[(j, j)] += rate_weights[j % m].powi(2);
            }
        }
        hessian = (&hessian + hessian.transpose()) * 0.5;
        let cholesky = hessian.clone().cholesky().ok_or_else(|| {
            "the prediction model gives the moves no effect on the weighted outputs (H is singular)"
                .to_string()
        })?;
        let first_gain = cholesky.solve(&gradient_map).rows(0, m).into_owned();
        if !first_gain.iter().all(|v| v.is_finite()) {
            return Err("the QP gain is not finite".into());
        }
        Ok(Self {
            state,
            last_input,
            moves_matrix,
            constant,
            hessian,
            first_gain,
            output_weights,
        })
    }

    /// e = S_x·x + S_u,1·u(k−1) + w·H_w·1 − r into `free`.
    pub fn free_response(
        &self,
        state: &StateVector,
        held: &InputVector,
        constant_input: f64,
        reference: &DVector<f64>,
        free: &mut DVector<f64>,
    ) {
        free.gemv(1.0, &self.state, state, 0.0);
        free.gemv(1.0, &self.last_input, held, 1.0);
        free.axpy(constant_input, &self.constant, 1.0);
        *free -= reference;
    }

    /// The unconstrained optimum's first move Δu(k) = −K₁·e.
    pub fn first_move(&self, free: &DVector<f64>) -> InputVector {
        let mut moves = DVector::zeros(INPUTS);
        moves.gemv(-1.0, &self.first_gain, free, 0.0);
        InputVector::from_column_slice(moves.as_slice())
    }

    /// J(z) = ‖W_y(S_u·z + e)‖² + ‖W_Δu·z‖² (the rate part through H − S_uᵀQS_u).
    pub fn cost(&self, free: &DVector<f64>, moves: &DVector<f64>) -> f64 {
        let outputs = &self.moves_matrix * moves + free;
        let weighted: f64 = outputs
            .iter()
            .enumerate()
            .map(|(i, v)| (self.output_weights[i % STATES] * v).powi(2))
            .sum();
        let gradient_map = DMatrix::from_fn(moves.len(), outputs.len(), |j, i| {
            self.output_weights[i % STATES].powi(2) * self.moves_matrix[(i, j)]
        });
        let rate = &self.hessian - &gradient_map * &self.moves_matrix;
        weighted + moves.dot(&(&rate * moves))
    }
}

/// The 12-state x = [η; η̇] from the plant: ψ unwrapped next to the reference, as in the 4-DOF MPC.
pub fn measured_full_state(input: &ControlInput) -> StateVector {
    let (p, rate) = (input.pose, &input.pose_rate);
    let yaw = input.reference.position[3] - input.error[3];
    StateVector::from_column_slice(&[
        p[0], p[1], p[2], p[3], p[4], yaw, rate[0], rate[1], rate[2], rate[3], rate[4], rate[5],
    ])
}

/// The receding-horizon machinery of the 6-DOF MPC and adaptive MPC.
pub(crate) struct FullMpcCore {
    pub settings: MpcSettings,
    steps_per_sample: i64,
    plant_step: f64,
    pub model: FullModel,
    qp: FullQp,
    samples_since_start: usize,
    next_sample_step: Option<i64>,
    /// u(k−1) = τ_η held now.
    last_input: InputVector,
    reference: DVector<f64>,
    free: DVector<f64>,
    pub stats: MpcStats,
    pub stopwatch: Stopwatch,
}

impl FullMpcCore {
    pub fn new(
        settings: &MpcSettings,
        context: &ControllerContext,
        model: FullModel,
    ) -> Result<Self, SpecError> {
        validate_for_all_dofs(settings)?;
        let steps_per_sample = steps_per_sample(settings.sample_time_s, context.plant_step)?;
        let qp = FullQp::new(&model.discretise(settings.sample_time_s), settings)
            .map_err(|e| SpecError::new("prediction_model", e))?;
        let p = settings.prediction_horizon;
        let samples = (context.duration / settings.sample_time_s).ceil().max(0.0) as usize + 2;
        let timing = if settings.record_timing {
            samples.min(1 << 20)
        } else {
            0
        };
        Ok(Self {
            settings: settings.clone(),
            steps_per_sample,
            plant_step: context.plant_step,
            model,
            qp,
            samples_since_start: 0,
            next_sample_step: None,
            last_input: InputVector::zeros(),
            reference: DVector::zeros(STATES * p),
            free: DVector::zeros(STATES * p),
            stats: MpcStats {
                solve_seconds: Vec::with_capacity(timing),
                solve_times: Vec::with_capacity(timing),
                ..MpcStats::default()
            },
            stopwatch: context.stopwatch,
        })
    }

    /// Predict with another model from the next sample on (the QP data rebuilt once, here).
    pub fn set_model(&mut self, model: FullModel) -> Result<(), String> {
        if !model.is_finite() {
            return Err("the model is not finite".into());
        }
        self.qp = FullQp::new(
            &model.discretise(self.settings.sample_time_s),
            &self.settings,
        )?;
        self.model = model;
        self.stats.model_rebuilds += 1;
        Ok(())
    }

    /// The held τ_η, recomputed when an MPC sample is due.
    pub fn evaluate(&mut self, input: &ControlInput) -> InputVector {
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

    pub fn held(&self) -> InputVector {
        self.last_input
    }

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
        self.preview_reference(input);
        self.qp.free_response(
            &measured_full_state(input),
            &self.last_input,
            constant_input,
            &self.reference,
            &mut self.free,
        );
        let step = self.qp.first_move(&self.free);
        if step.iter().all(|v| v.is_finite()) {
            self.last_input += step;
        } else {
            self.stats.failed += 1;
        }
        self.stats.updates += 1;
        if let Some(started) = started {
            self.stats
                .solve_seconds
                .push(self.stopwatch.seconds_since(started));
            self.stats.solve_times.push(input.time);
        }
    }

    /// The reference over the horizon as the 12 outputs, roll and pitch (and their rates) 0.
    fn preview_reference(&mut self, input: &ControlInput) {
        let ts = self.settings.sample_time_s;
        let first = match self.settings.reference_preview {
            ReferencePreview::FromNextSample => 1.0,
            ReferencePreview::FromCurrentTime => 0.0,
        };
        const DOF: [usize; 4] = [0, 1, 2, 5];
        self.reference.fill(0.0);
        for i in 0..self.settings.prediction_horizon {
            let sample = input
                .trajectory
                .sample(input.time + (i as f64 + first) * ts);
            let row = STATES * i;
            for (j, dof) in DOF.iter().enumerate() {
                self.reference[row + dof] = sample.position[j];
                self.reference[row + 6 + dof] = sample.velocity[j];
            }
        }
    }

    pub fn reset(&mut self) {
        self.next_sample_step = None;
        self.last_input = InputVector::zeros();
        self.samples_since_start = 0;
    }
}

/// [X Y Z N] of τ_η = [X Y Z K M N].
fn four_of(force: &InputVector) -> Vector4<f64> {
    Vector4::new(force[0], force[1], force[2], force[5])
}

/// The model a payload-switching prediction model switches to at a payload event, if any.
pub(crate) fn full_payload_model(
    model: &PredictionModel,
    change: &PayloadChange,
) -> Option<FullModel> {
    (*model == PredictionModel::PayloadAware).then(|| FullModel::from_body(change.body))
}

/// The 6-DOF linear MPC as a controller.
pub struct FullMpcController {
    core: FullMpcCore,
}

impl FullMpcController {
    pub fn new(settings: &MpcSettings, context: &ControllerContext) -> Result<Self, SpecError> {
        settings.validate()?;
        let model = FullModel::from_body(context.nominal_body);
        Ok(Self {
            core: FullMpcCore::new(settings, context, model)?,
        })
    }

    /// The continuous model the MPC predicts with now.
    pub fn model(&self) -> &FullModel {
        &self.core.model
    }
}

impl Controller for FullMpcController {
    fn evaluate(&mut self, input: &ControlInput, _state: &[f64]) -> Vector4<f64> {
        four_of(&self.core.evaluate(input))
    }

    fn roll_pitch_force(&self) -> Option<[f64; 2]> {
        let held = self.core.held();
        Some([held[3], held[4]])
    }

    fn reset(&mut self) {
        self.core.reset();
    }

    fn on_payload_change(&mut self, change: &PayloadChange) {
        if let Some(model) = full_payload_model(&self.core.settings.prediction_model, change)
            && self.core.set_model(model).is_err()
        {
            self.core.stats.model_rejections += 1;
        }
    }

    fn report(&self) -> ControllerReport {
        let mut report = ControllerReport::default();
        self.core.stats.report(&mut report);
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::presets;
    use crate::plant::body::RigidBody;

    fn heavy_model() -> FullModel {
        let (vehicle, environment) = presets::vehicle("bluerov2_heavy").unwrap();
        FullModel::from_body(&RigidBody::vehicle(&vehicle, &environment))
    }

    #[test]
    fn the_first_move_is_the_first_block_of_the_minimiser_of_the_cost() {
        let settings = MpcSettings::default();
        let qp = FullQp::new(&heavy_model().discretise(0.1), &settings).unwrap();
        let p = settings.prediction_horizon;
        let x0 = StateVector::from_column_slice(&[
            0.3, -0.2, 0.5, 0.05, -0.04, 0.2, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0,
        ]);
        let reference =
            DVector::from_fn(STATES * p, |i, _| if i % STATES == 0 { 1.0 } else { 0.0 });
        let mut free = DVector::zeros(STATES * p);
        qp.free_response(&x0, &InputVector::repeat(1.0), 1.0, &reference, &mut free);
        // The full minimiser from the normal equations H·z = −S_uᵀQ·e.
        let gradient = DMatrix::from_fn(qp.hessian.nrows(), STATES * p, |j, i| {
            qp.output_weights[i % STATES].powi(2) * qp.moves_matrix[(i, j)]
        }) * &free;
        let optimum = -qp.hessian.clone().cholesky().unwrap().solve(&gradient);
        let first = qp.first_move(&free);
        assert!((first - optimum.rows(0, INPUTS)).norm() < 1e-9 * optimum.norm().max(1.0));
        let best = qp.cost(&free, &optimum);
        for i in 0..optimum.len() {
            let mut nudged = optimum.clone();
            nudged[i] += 1e-3;
            assert!(qp.cost(&free, &nudged) > best, "move {i}");
        }
    }

    #[test]
    fn the_8_state_filters_and_thrust_constraints_are_refused_by_name() {
        use crate::control::mpc::{MpcConstraints, OffsetFreeSettings};
        let cases = [
            (
                MpcSettings {
                    offset_free: Some(OffsetFreeSettings::default()),
                    ..MpcSettings::default()
                },
                "offset_free",
            ),
            (
                MpcSettings {
                    constraints: MpcConstraints {
                        max_force_rate_per_s: Some([10.0; 4]),
                        ..MpcConstraints::default()
                    },
                    ..MpcSettings::default()
                },
                "constraints",
            ),
            (
                MpcSettings {
                    prediction_model: PredictionModel::AuthorsSsRov,
                    ..MpcSettings::default()
                },
                "prediction_model",
            ),
            (MpcSettings::authors(), "prediction_model"),
        ];
        for (settings, field) in cases {
            assert_eq!(validate_for_all_dofs(&settings).unwrap_err().field, field);
        }
        validate_for_all_dofs(&MpcSettings::default()).unwrap();
        let bad = MpcSettings {
            roll_pitch: RollPitchWeights {
                output_weights: [1.0, -1.0, 0.0, 0.0],
                ..RollPitchWeights::default()
            },
            ..MpcSettings::default()
        };
        assert_eq!(
            bad.validate().unwrap_err().field,
            "roll_pitch.output_weights[1]"
        );
    }
}
