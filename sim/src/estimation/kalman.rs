//! State and disturbance estimation for offset-free MPC (ours; MATLAB's MPC does it by default, the
//! paper mentions a Kalman filter only for a real vehicle at the end of Section 3.3.1).
//!
//! The prediction model (30) is augmented with four integrating disturbances d, d(k+1) = d(k) + ω_d,
//! estimated with the plant state x from the measured state y = x + v by a time-varying Kalman
//! filter (predict with the MPC's own previous move, then update):
//!
//! - `InputForce`: d is a constant force [X Y Z N] added to the input, x(k+1) = A_d·x + B_d·(u + d) +
//!   E_d. It is observable with C = I, and at steady state the estimate equals the unmodelled force
//!   (the payload's net weight, thruster-fit errors), so the MPC removes the offset it causes.
//! - `OutputPosition`: d is added to the measured positions [x y z ψ], y = x + [d; 0], the output
//!   disturbance MATLAB adds by default. With all 8 states measured the pair (x_pos + δ, d − δ) is
//!   unobservable (the positions are integrators), and a constant force still leaves an offset
//!   because the model's steady state cannot balance it; kept to reproduce that behaviour.

use nalgebra::{DMatrix, DVector, SMatrix, SVector, Vector4};
use serde::{Deserialize, Serialize};

use crate::control::linear_model::{DiscreteModel, INPUTS, STATES, StateVector};
use crate::error::{SpecError, check};

const AUGMENTED_STATES: usize = STATES + INPUTS;
type AugmentedVector = SVector<f64, AUGMENTED_STATES>;
type AugmentedMatrix = SMatrix<f64, AUGMENTED_STATES, AUGMENTED_STATES>;
type OutputMatrix = SMatrix<f64, STATES, AUGMENTED_STATES>;

/// Where the integrating disturbances act.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceModel {
    /// A constant force on the inputs [X Y Z N] (N, N·m).
    InputForce,
    /// A constant offset on the measured positions [x y z ψ] (m, rad), MATLAB's default.
    OutputPosition,
}

/// Noise levels of the filter (standard deviations per MPC sample).
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorNoise {
    /// Measurement noise on y = [x y z ψ ẋ ẏ ż ψ̇].
    pub measurement: [f64; STATES],
    /// Process noise on the plant state.
    pub state: f64,
    /// Increment of each disturbance integrator per sample.
    pub disturbance: [f64; INPUTS],
}

/// The Kalman filter on the augmented model.
#[derive(Debug, Clone)]
pub struct DisturbanceEstimator {
    kind: DisturbanceModel,
    noise: EstimatorNoise,
    transition: AugmentedMatrix,
    input: SMatrix<f64, AUGMENTED_STATES, INPUTS>,
    constant: AugmentedVector,
    output: OutputMatrix,
    process: AugmentedMatrix,
    measurement: SMatrix<f64, STATES, STATES>,
    estimate: AugmentedVector,
    covariance: AugmentedMatrix,
    started: bool,
}

impl DisturbanceEstimator {
    pub fn new(model: &DiscreteModel, kind: DisturbanceModel, noise: &EstimatorNoise) -> Self {
        let mut output = OutputMatrix::zeros();
        output
            .fixed_view_mut::<STATES, STATES>(0, 0)
            .fill_with_identity();
        if kind == DisturbanceModel::OutputPosition {
            output
                .fixed_view_mut::<INPUTS, INPUTS>(0, STATES)
                .fill_with_identity();
        }
        let mut process = AugmentedMatrix::zeros();
        for i in 0..STATES {
            process[(i, i)] = noise.state.powi(2);
        }
        for i in 0..INPUTS {
            process[(STATES + i, STATES + i)] = noise.disturbance[i].powi(2);
        }
        let measurement =
            SMatrix::<f64, STATES, STATES>::from_diagonal(&SVector::from_fn(|i, _| {
                noise.measurement[i].powi(2)
            }));
        let mut this = Self {
            kind,
            noise: noise.clone(),
            transition: AugmentedMatrix::identity(),
            input: SMatrix::zeros(),
            constant: AugmentedVector::zeros(),
            output,
            process,
            measurement,
            estimate: AugmentedVector::zeros(),
            covariance: AugmentedMatrix::zeros(),
            started: false,
        };
        this.set_model(model);
        this.reset();
        this
    }

    /// A new prediction model (after a model switch or an identification); estimates are kept.
    pub fn set_model(&mut self, model: &DiscreteModel) {
        self.transition = AugmentedMatrix::identity();
        self.transition
            .fixed_view_mut::<STATES, STATES>(0, 0)
            .copy_from(&model.a);
        self.input = SMatrix::zeros();
        self.input
            .fixed_view_mut::<STATES, INPUTS>(0, 0)
            .copy_from(&model.b);
        if self.kind == DisturbanceModel::InputForce {
            self.transition
                .fixed_view_mut::<STATES, INPUTS>(0, STATES)
                .copy_from(&model.b);
        }
        self.constant = AugmentedVector::zeros();
        self.constant
            .fixed_rows_mut::<STATES>(0)
            .copy_from(&model.e);
    }

    pub fn reset(&mut self) {
        self.estimate = AugmentedVector::zeros();
        self.covariance = AugmentedMatrix::zeros();
        for i in 0..STATES {
            self.covariance[(i, i)] = self.noise.measurement[i].powi(2);
        }
        // A wide prior on the disturbances: they are unknown at the start.
        for i in 0..INPUTS {
            self.covariance[(STATES + i, STATES + i)] = (10.0 * self.noise.disturbance[i]).powi(2);
        }
        self.started = false;
    }

    /// One filter step at an MPC sample: predict from the previous sample with the move held since
    /// (`last_input`), then correct with the measured state. Returns (x̂, d̂).
    pub fn update(
        &mut self,
        measured: &StateVector,
        last_input: &Vector4<f64>,
    ) -> (StateVector, Vector4<f64>) {
        if !self.started {
            self.estimate
                .fixed_rows_mut::<STATES>(0)
                .copy_from(measured);
            self.started = true;
        } else {
            self.estimate =
                self.transition * self.estimate + self.input * last_input + self.constant;
            self.covariance =
                self.transition * self.covariance * self.transition.transpose() + self.process;
        }
        let innovation = measured - self.output * self.estimate;
        let pct = self.covariance * self.output.transpose();
        let innovation_covariance = self.output * pct + self.measurement;
        let Some(s_inverse) = innovation_covariance.cholesky().map(|c| c.inverse()) else {
            return self.current();
        };
        let gain = pct * s_inverse;
        self.estimate += gain * innovation;
        // Joseph form keeps P symmetric positive semi-definite.
        let i_kc = AugmentedMatrix::identity() - gain * self.output;
        self.covariance =
            i_kc * self.covariance * i_kc.transpose() + gain * self.measurement * gain.transpose();
        self.current()
    }

    /// (x̂, d̂) without a new measurement.
    pub fn current(&self) -> (StateVector, Vector4<f64>) {
        (
            self.estimate.fixed_rows::<STATES>(0).into_owned(),
            self.estimate.fixed_rows::<INPUTS>(STATES).into_owned(),
        )
    }

    pub fn kind(&self) -> DisturbanceModel {
        self.kind
    }
}

/// Settings of MATLAB's default MPC state estimator (the MPC Toolbox's `mpc` object without
/// `setEstimator`): a steady-state Kalman filter on the plant augmented with integrating output
/// disturbances, designed for unit-variance white noise on each manipulated variable (entering
/// through B) and on each measured output, the integrators driven by unit noise through a gain T_s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatlabEstimatorSettings {
    /// Outputs [x y z ψ ẋ ẏ ż ψ̇] that carry an integrating output disturbance. Default `auto`:
    /// MATLAB's rule (outputs in order, each kept only if the augmented model stays observable).
    pub output_integrators: OutputIntegrators,
    /// Std of the white noise on each manipulated variable [X Y Z N] for the filter design
    /// (N, N·m). Default 1 (MATLAB's).
    pub input_noise_std: [f64; INPUTS],
    /// Std of the white noise on each measured output (m, rad, m/s, rad/s). Default 1 (MATLAB's).
    pub measurement_noise_std: [f64; STATES],
    /// Gain from each integrator's unit white noise to its increment per sample, in units of the
    /// sample time. Default 1 (MATLAB's integrators T_s/(z − 1)).
    pub integrator_gain_per_sample_time: f64,
    /// The estimate a (re)started controller begins from. Default `nominal`: x[0|−1] = 0, MATLAB's
    /// nominal operating point (a new `mpc` object knows nothing of the plant's state).
    pub initial_state: InitialEstimate,
}

/// Which outputs get an integrating disturbance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputIntegrators {
    /// MATLAB's default: try the outputs in order and keep an integrator only when the augmented
    /// model stays observable.
    Auto,
    /// The positions [x y z ψ], whether or not the augmented model is observable (with exactly
    /// integrating positions it is not; the filter's gain still has a limit, see
    /// [`steady_state_gain`]).
    Positions,
    /// The rates [ẋ ẏ ż ψ̇].
    Rates,
    /// No integrators: a plain Kalman filter on the plant.
    None,
}

/// Where a (re)started estimator starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialEstimate {
    /// x̂ = 0 and d̂ = 0: the nominal operating point.
    Nominal,
    /// x̂ = the first measurement, d̂ = 0.
    FirstMeasurement,
}

impl MatlabEstimatorSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        for (i, v) in self.input_noise_std.iter().enumerate() {
            check::in_range(&format!("input_noise_std[{i}]"), *v, 0.0, 1e6)?;
        }
        for (i, v) in self.measurement_noise_std.iter().enumerate() {
            check::in_range(&format!("measurement_noise_std[{i}]"), *v, 1e-9, 1e6)?;
        }
        check::in_range(
            "integrator_gain_per_sample_time",
            self.integrator_gain_per_sample_time,
            1e-9,
            1e6,
        )
    }
}

impl Default for MatlabEstimatorSettings {
    fn default() -> Self {
        Self {
            output_integrators: OutputIntegrators::Auto,
            input_noise_std: [1.0; INPUTS],
            measurement_noise_std: [1.0; STATES],
            integrator_gain_per_sample_time: 1.0,
            initial_state: InitialEstimate::Nominal,
        }
    }
}

/// The channels of `which` for this model.
pub fn integrator_channels(which: OutputIntegrators, model: &DiscreteModel) -> Vec<usize> {
    match which {
        OutputIntegrators::Positions => (0..4).collect(),
        OutputIntegrators::Rates => (4..8).collect(),
        OutputIntegrators::None => Vec::new(),
        OutputIntegrators::Auto => {
            let mut channels = Vec::new();
            for channel in 0..STATES {
                channels.push(channel);
                if !augmented_observable(model, &channels) {
                    channels.pop();
                }
            }
            channels
        }
    }
}

/// Whether the plant with output integrators on `channels` is observable: the plant itself is
/// (C = I), so only the integrators' mode at z = 1 can be lost; Hautus test
/// rank [A − I, 0; I, S] = 8 + n_d, by the singular values relative to the largest.
fn augmented_observable(model: &DiscreteModel, channels: &[usize]) -> bool {
    let nd = channels.len();
    let n = STATES + nd;
    let mut m = DMatrix::<f64>::zeros(2 * STATES, n);
    for i in 0..STATES {
        for j in 0..STATES {
            m[(i, j)] = model.a[(i, j)] - if i == j { 1.0 } else { 0.0 };
        }
        m[(STATES + i, i)] = 1.0;
    }
    for (k, c) in channels.iter().enumerate() {
        m[(STATES + c, STATES + k)] = 1.0;
    }
    let sv = m.singular_values();
    let largest = sv.max();
    let tolerance = (2 * STATES).max(n) as f64 * f64::EPSILON * largest;
    sv.iter().filter(|s| **s > tolerance).count() == n
}

/// Steady-state filter gain M of x̂[k|k] = x̂[k|k−1] + M·(y − C·x̂[k|k−1]) for
/// x(k+1) = A·x + w, y = C·x + v, E[wwᵀ] = Q, E[vvᵀ] = R, by the doubling algorithm on the
/// Riccati difference equation P ← A(P − PCᵀ(CPCᵀ + R)⁻¹CP)Aᵀ + Q from P = 0. Returns (M, P) with P
/// the a-priori covariance after the last doubling.
///
/// When (A, C) is detectable P converges to the stabilising solution of the DARE. When a mode on
/// the unit circle is unobservable (output integrators on exactly integrating positions) P grows
/// without bound along that mode only, which C does not see; the gain still converges, and the
/// iteration stops when M has (before the growth reaches the round-off of CPCᵀ).
pub fn steady_state_gain(
    a: &DMatrix<f64>,
    c: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let n = a.nrows();
    let identity = DMatrix::<f64>::identity(n, n);
    let r_inverse = r.clone().cholesky()?.inverse();
    // SDA for the dual (control) DARE with A → Aᵀ, B → Cᵀ: H_k is P after 2^k Riccati steps.
    let mut ak = a.transpose();
    let mut gk = c.transpose() * &r_inverse * c;
    let mut hk = q.clone();
    let gain = |p: &DMatrix<f64>| -> Option<DMatrix<f64>> {
        let s = c * p * c.transpose() + r;
        let s_inverse = s.cholesky()?.inverse();
        Some(p * c.transpose() * s_inverse)
    };
    let mut previous = gain(&hk)?;
    for _ in 0..60 {
        let w = (&identity + &gk * &hk).lu();
        let w_ak = w.solve(&ak)?;
        let w_gk = w.solve(&gk)?;
        let next_h = &hk + ak.transpose() * &hk * &w_ak;
        let next_g = &gk + &ak * &w_gk * ak.transpose();
        ak = &ak * w_ak;
        gk = (&next_g + next_g.transpose()) * 0.5;
        hk = (&next_h + next_h.transpose()) * 0.5;
        let m = gain(&hk)?;
        let change = (&m - &previous).abs().max();
        let scale = m.abs().max().max(1e-300);
        previous = m;
        if change <= 1e-13 * scale {
            break;
        }
    }
    previous
        .iter()
        .all(|v| v.is_finite())
        .then_some((previous, hk))
}

/// MATLAB's default MPC estimator: the steady-state Kalman filter on the plant and its output
/// integrators. Per MPC sample (MATLAB's `mpcmove`): e = y − C·x̂[k|k−1], x̂[k|k] = x̂[k|k−1] + M·e,
/// the optimisation with x̂[k|k], then x̂[k+1|k] = A·x̂[k|k] + B·u(k) + B_v·w(k) (L = A·M: the
/// noises are uncorrelated).
#[derive(Debug, Clone)]
pub struct MatlabEstimator {
    settings: MatlabEstimatorSettings,
    channels: Vec<usize>,
    transition: DMatrix<f64>,
    input: DMatrix<f64>,
    constant: DVector<f64>,
    output: DMatrix<f64>,
    gain: DMatrix<f64>,
    predicted: DVector<f64>,
    filtered: DVector<f64>,
    started: bool,
}

impl MatlabEstimator {
    pub fn new(model: &DiscreteModel, settings: &MatlabEstimatorSettings) -> Self {
        let mut this = Self {
            settings: settings.clone(),
            channels: Vec::new(),
            transition: DMatrix::zeros(0, 0),
            input: DMatrix::zeros(0, 0),
            constant: DVector::zeros(0),
            output: DMatrix::zeros(0, 0),
            gain: DMatrix::zeros(0, 0),
            predicted: DVector::zeros(STATES),
            filtered: DVector::zeros(STATES),
            started: false,
        };
        this.set_model(model);
        this.reset();
        this
    }

    /// The output channels carrying an integrator.
    pub fn channels(&self) -> &[usize] {
        &self.channels
    }

    /// The steady-state gain M ((8 + n_d) × 8).
    pub fn gain(&self) -> &DMatrix<f64> {
        &self.gain
    }

    /// A new model: new augmented matrices and gain; the estimate is kept where the sizes agree.
    pub fn set_model(&mut self, model: &DiscreteModel) {
        let channels = integrator_channels(self.settings.output_integrators, model);
        let nd = channels.len();
        let n = STATES + nd;
        let mut a = DMatrix::<f64>::identity(n, n);
        a.view_mut((0, 0), (STATES, STATES)).copy_from(&model.a);
        let mut b = DMatrix::<f64>::zeros(n, INPUTS);
        b.view_mut((0, 0), (STATES, INPUTS)).copy_from(&model.b);
        let mut constant = DVector::<f64>::zeros(n);
        constant.rows_mut(0, STATES).copy_from(&model.e);
        let mut c = DMatrix::<f64>::zeros(STATES, n);
        c.view_mut((0, 0), (STATES, STATES)).fill_with_identity();
        for (k, ch) in channels.iter().enumerate() {
            c[(*ch, STATES + k)] = 1.0;
        }
        // Noise: G·w with w unit white noise on the MVs (through B) and on the integrators.
        let mut g = DMatrix::<f64>::zeros(n, INPUTS + nd);
        for j in 0..INPUTS {
            for i in 0..STATES {
                g[(i, j)] = model.b[(i, j)] * self.settings.input_noise_std[j];
            }
        }
        let integrator_gain = self.settings.integrator_gain_per_sample_time * model.sample_time;
        for k in 0..nd {
            g[(STATES + k, INPUTS + k)] = integrator_gain;
        }
        let q = &g * g.transpose();
        let r = DMatrix::from_diagonal(&DVector::from_fn(STATES, |i, _| {
            self.settings.measurement_noise_std[i].powi(2)
        }));
        let gain = steady_state_gain(&a, &c, &q, &r)
            .map(|(m, _)| m)
            .unwrap_or_else(|| DMatrix::zeros(n, STATES));
        let resize =
            |v: &DVector<f64>| DVector::from_fn(n, |i, _| if i < v.len() { v[i] } else { 0.0 });
        if self.channels != channels {
            self.predicted = resize(&self.predicted);
            self.filtered = resize(&self.filtered);
        }
        self.channels = channels;
        self.transition = a;
        self.input = b;
        self.constant = constant;
        self.output = c;
        self.gain = gain;
    }

    pub fn reset(&mut self) {
        let n = STATES + self.channels.len();
        self.predicted = DVector::zeros(n);
        self.filtered = DVector::zeros(n);
        self.started = false;
    }

    /// The measurement update at an MPC sample: x̂[k|k] from x̂[k|k−1] and y(k). Returns the plant
    /// state estimate and the output disturbance on all 8 outputs (zero where no integrator).
    pub fn correct(&mut self, measured: &StateVector) -> (StateVector, StateVector) {
        if !self.started {
            self.started = true;
            if self.settings.initial_state == InitialEstimate::FirstMeasurement {
                self.predicted.rows_mut(0, STATES).copy_from(measured);
            }
        }
        let innovation =
            DVector::from_column_slice(measured.as_slice()) - &self.output * &self.predicted;
        self.filtered = &self.predicted + &self.gain * innovation;
        self.current()
    }

    /// The time update after the move: x̂[k+1|k] = A·x̂[k|k] + B·u(k) + B_v·w(k).
    pub fn predict(&mut self, input: &Vector4<f64>, constant_input: f64) {
        self.predicted = &self.transition * &self.filtered
            + &self.input * DVector::from_column_slice(input.as_slice())
            + &self.constant * constant_input;
    }

    /// (x̂[k|k], output disturbance on [x y z ψ ẋ ẏ ż ψ̇]).
    pub fn current(&self) -> (StateVector, StateVector) {
        let x = StateVector::from_fn(|i, _| self.filtered[i]);
        let mut d = StateVector::zeros();
        for (k, ch) in self.channels.iter().enumerate() {
            d[*ch] = self.filtered[STATES + k];
        }
        (x, d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::linear_model::LinearModel;
    use crate::plant::vehicle::{Environment, VehicleParams};

    fn model() -> DiscreteModel {
        let env = Environment::default();
        let body = crate::plant::body::RigidBody::vehicle(&VehicleParams::kaxan(&env), &env);
        LinearModel::from_body(&body).discretise(0.1)
    }

    #[test]
    fn the_input_force_estimate_converges_to_an_unmodelled_constant_force() {
        let m = model();
        let noise = EstimatorNoise {
            measurement: [0.01; 8],
            state: 0.0,
            disturbance: [5.0; 4],
        };
        let mut filter = DisturbanceEstimator::new(&m, DisturbanceModel::InputForce, &noise);
        let force = Vector4::new(3.0, -8.0, 54.2, 1.5);
        let u = Vector4::new(10.0, 0.0, -20.0, 0.0);
        let mut x = StateVector::zeros();
        let mut estimate = Vector4::zeros();
        for _ in 0..100 {
            let (_, d) = filter.update(&x, &u);
            estimate = d;
            x = m.step(&x, &(u + force));
        }
        assert!((estimate - force).abs().max() < 1e-3, "{estimate}");
    }

    fn authors_discrete(which: crate::control::linear_model::AuthorsModel) -> DiscreteModel {
        LinearModel::authors(which).discretise(0.1)
    }

    /// The MATLAB-default design's matrices (A, C, Q, R) for a model and channels.
    fn design(model: &DiscreteModel, channels: &[usize]) -> [DMatrix<f64>; 4] {
        let n = STATES + channels.len();
        let mut a = DMatrix::<f64>::identity(n, n);
        a.view_mut((0, 0), (STATES, STATES)).copy_from(&model.a);
        let mut c = DMatrix::<f64>::zeros(STATES, n);
        c.view_mut((0, 0), (STATES, STATES)).fill_with_identity();
        let mut g = DMatrix::<f64>::zeros(n, INPUTS + channels.len());
        g.view_mut((0, 0), (STATES, INPUTS)).copy_from(&model.b);
        for (k, ch) in channels.iter().enumerate() {
            c[(*ch, STATES + k)] = 1.0;
            g[(STATES + k, INPUTS + k)] = model.sample_time;
        }
        let q = &g * g.transpose();
        [a, c, q, DMatrix::identity(STATES, STATES)]
    }

    fn riccati_step(p: &DMatrix<f64>, [a, c, q, r]: &[DMatrix<f64>; 4]) -> DMatrix<f64> {
        let s = c * p * c.transpose() + r;
        let k = a * p * c.transpose() * s.try_inverse().unwrap();
        a * p * a.transpose() - &k * c * p * a.transpose() + q
    }

    #[test]
    fn matlabs_rule_puts_integrators_on_the_rates_of_ss_rov_and_on_every_output_of_ss_rov_sphere() {
        use crate::control::linear_model::AuthorsModel;
        // ss_rov's positions integrate exactly: an output integrator on one is indistinguishable
        // from the position itself, so MATLAB skips them and takes the rates.
        let rov = authors_discrete(AuthorsModel::Rov);
        assert_eq!(
            integrator_channels(OutputIntegrators::Auto, &rov),
            vec![4, 5, 6, 7]
        );
        // The identified ss_rov_sphere feeds the positions back (A[4.., ..4] ~ 1e-4): the
        // positions are slow stable modes, and all 8 integrators are observable.
        let sphere = authors_discrete(AuthorsModel::RovSphere);
        assert_eq!(
            integrator_channels(OutputIntegrators::Auto, &sphere),
            (0..8).collect::<Vec<_>>()
        );
    }

    #[test]
    fn the_steady_state_covariance_solves_the_riccati_equation() {
        use crate::control::linear_model::AuthorsModel;
        for (which, channels) in [
            (AuthorsModel::Rov, vec![4, 5, 6, 7]),
            (AuthorsModel::RovSphere, (0..8).collect()),
        ] {
            let model = authors_discrete(which);
            let system = design(&model, &channels);
            let (gain, p) =
                steady_state_gain(&system[0], &system[1], &system[2], &system[3]).expect("a gain");
            let residual = (riccati_step(&p, &system) - &p).abs().max();
            assert!(
                residual <= 1e-9 * p.abs().max(),
                "{which:?}: residual {residual:e}, |P| {:e}",
                p.abs().max()
            );
            // M = P·Cᵀ·(C·P·Cᵀ + R)⁻¹.
            let [_, c, _, r] = &system;
            let s = c * &p * c.transpose() + r;
            let expected = &p * c.transpose() * s.try_inverse().unwrap();
            assert!((gain - expected).abs().max() < 1e-12);
        }
    }

    #[test]
    fn with_an_unobservable_integrator_the_gain_is_the_limit_of_the_riccati_iteration() {
        use crate::control::linear_model::AuthorsModel;
        // Integrators on ss_rov's exactly integrating positions: (x + δ, d − δ) is unobservable at
        // z = 1, P grows without bound along it, the gain converges.
        let model = authors_discrete(AuthorsModel::Rov);
        let system = design(&model, &[0, 1, 2, 3]);
        let (gain, _) =
            steady_state_gain(&system[0], &system[1], &system[2], &system[3]).expect("a gain");
        let [_, c, _, r] = &system;
        let mut p = DMatrix::zeros(12, 12);
        for _ in 0..20_000 {
            p = riccati_step(&p, &system);
        }
        let s = c * &p * c.transpose() + r;
        let iterated = &p * c.transpose() * s.try_inverse().unwrap();
        assert!(
            (&gain - &iterated).abs().max() < 1e-9,
            "{:e}",
            (&gain - &iterated).abs().max()
        );
        // The innovation is shared between a position and its integrator: the unobservable sum
        // (gain on x plus gain on d_x) is what the filter corrects.
        assert!(gain[(0, 0)] > 0.0 && gain[(8, 0)] > 0.0);
    }

    #[test]
    fn the_matlab_estimator_removes_an_output_offset_and_starts_from_the_nominal_state() {
        use crate::control::linear_model::AuthorsModel;
        let model = authors_discrete(AuthorsModel::Rov);
        let mut filter = MatlabEstimator::new(&model, &MatlabEstimatorSettings::default());
        // A plant at rest off the origin with a constant velocity-sensor offset: the nominal start
        // sees it all as innovation, then the integrators take the offset.
        let mut measured = StateVector::zeros();
        measured[0] = 2.0;
        measured[4] = 0.3;
        let (first, _) = filter.correct(&measured);
        assert!(
            first[0] < 0.01,
            "starts near the nominal state: {}",
            first[0]
        );
        let mut estimate = (first, StateVector::zeros());
        for _ in 0..5000 {
            filter.predict(&Vector4::zeros(), 1.0);
            estimate = filter.correct(&measured);
        }
        let (x, d) = estimate;
        assert!((d[4] - 0.3).abs() < 1e-3, "{d}");
        assert!((x[0] - 2.0).abs() < 1e-2 && x[4].abs() < 1e-3, "{x}");
    }
}
