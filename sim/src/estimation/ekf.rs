//! Extended Kalman filter on the paper's 6-DOF model, eq. (5): the "additional Kalman filter" an
//! actual ROV requires (Section 3.3.1). State x = [η ν] (12), input the thrust the controller
//! commanded, through the filter's own copy of the vehicle parameters and thruster layout.
//! Measurements arrive asynchronously from any set of sensors, at their own rates and late by their
//! latencies: a late sample is applied at the step it was taken and the filter replays the steps
//! since through the stored linearisations (covariance exactly, the mean's correction to first
//! order), re-applying the samples fused meanwhile. The mean is integrated every plant step (Heun
//! by default, RK4 on request); the covariance only when a sample or the caller needs it, over at
//! most `covariance_period_s` at a time. Covariance updates are one scalar channel at a time (the
//! sensor noise is diagonal), the Joseph form's rank-one term P − k·kᵀ, the channels of a step in
//! one pass over P, each term bitwise symmetric in (i, j), so P stays exactly symmetric (and
//! positive definite).

use std::collections::VecDeque;

use nalgebra::{SMatrix, SVector, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::estimation::sensors::Measurement;
use crate::math::wrap_angle_in_range;
use crate::plant::body::RigidBody;
use crate::plant::dynamics::{self, Attitude, State};
use crate::plant::thrusters::{ThrustVector, Thrusters};
use crate::plant::vehicle::VehicleParams;

pub type Covariance = SMatrix<f64, 12, 12>;

/// State names in order, the stems of the trace's `<state>_est` columns.
pub const STATE_NAMES: [&str; 12] = [
    "x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r",
];

/// `estimator` of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum EstimatorSpec {
    /// Controllers get the true state (the paper).
    #[default]
    None,
    /// An extended Kalman filter; controllers get its estimate.
    Ekf(Box<EkfSettings>),
}

impl EstimatorSpec {
    pub fn is_none(&self) -> bool {
        matches!(self, EstimatorSpec::None)
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        match self {
            EstimatorSpec::None => Ok(()),
            EstimatorSpec::Ekf(s) => s.validate(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EkfSettings {
    /// The filter's own vehicle model; `null`: the scenario's vehicle.
    pub vehicle: Option<VehicleParams>,
    /// Whether the filter's model gains the payloads at their events (it knows what it picked up).
    pub payload_aware: bool,
    /// The filter's model of the thruster lag (s) on the commanded thrust; `null`: none.
    pub thruster_time_constant_s: Option<f64>,
    /// Process-noise spectral density per state, η then ν (unit²/s): the covariance grows by
    /// diag(q)·Δt per step.
    pub process_noise: [f64; 12],
    /// Initial standard deviation per state (the initial estimate is the true initial state).
    pub initial_std: [f64; 12],
    /// How often the transition matrix Φ is re-linearised (s); between, the last Φ propagates the
    /// covariance (the mean is always integrated on the full model, by `mean_integrator`).
    pub linearisation_period_s: f64,
    /// Longest interval (s) the covariance is propagated over at once; it is brought forward only
    /// when a sample or the caller needs it, and at least this often.
    #[serde(default = "default_covariance_period_s")]
    pub covariance_period_s: f64,
    /// How the mean is integrated over a plant step on the full model.
    #[serde(default)]
    pub mean_integrator: MeanIntegrator,
}

/// The integrator of the filter's mean prediction (over one plant step, thrust held).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MeanIntegrator {
    /// Heun's second-order method, two model evaluations: its local error (~10⁻⁷ of a state per
    /// 0.01 s step on the Kaxan) is far below the process noise the filter adds per step (~5·10⁻³
    /// m/s on the velocities).
    #[default]
    Heun,
    /// Classical RK4, four model evaluations: the plant's own integrator, so a filter with an exact
    /// model predicts the plant exactly.
    Rk4,
}

fn default_covariance_period_s() -> f64 {
    0.02
}

impl Default for EkfSettings {
    /// Process noise covering unmodelled accelerations of ~0.05 m/s² and ~0.05 rad/s² over a step
    /// (a 20 kg payload's net weight is ~0.8 m/s² on the vehicle: `payload_aware` keeps it in the
    /// model), tiny on the kinematics (J(η)ν is exact).
    fn default() -> Self {
        Self {
            vehicle: None,
            payload_aware: true,
            thruster_time_constant_s: None,
            process_noise: [
                1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 2.5e-3, 2.5e-3, 2.5e-3, 2.5e-3, 2.5e-3, 2.5e-3,
            ],
            initial_std: [
                0.1, 0.1, 0.1, 0.02, 0.02, 0.05, 0.05, 0.05, 0.05, 0.02, 0.02, 0.02,
            ],
            linearisation_period_s: 0.2,
            covariance_period_s: default_covariance_period_s(),
            mean_integrator: MeanIntegrator::default(),
        }
    }
}

impl EkfSettings {
    pub fn validate(&self) -> Result<(), SpecError> {
        if let Some(v) = &self.vehicle {
            v.validate().map_err(|e| e.within("vehicle"))?;
        }
        if let Some(tau) = self.thruster_time_constant_s {
            check::in_range("thruster_time_constant_s", tau, 1e-4, 100.0)?;
        }
        for (i, q) in self.process_noise.iter().enumerate() {
            check::in_range(&format!("process_noise[{i}]"), *q, 0.0, 1e6)?;
        }
        for (i, s) in self.initial_std.iter().enumerate() {
            check::in_range(&format!("initial_std[{i}]"), *s, 1e-9, 1e3)?;
        }
        check::in_range(
            "linearisation_period_s",
            self.linearisation_period_s,
            0.0,
            10.0,
        )?;
        // The Euler step of the covariance is stable for |λ·period| < 1 (λ of the Kaxan ≤ 10/s).
        check::in_range("covariance_period_s", self.covariance_period_s, 0.0, 0.1)
    }
}

/// The filter's model: body, thruster layout, current.
#[derive(Debug, Clone)]
pub struct EkfModel {
    pub body: RigidBody,
    pub thrusters: Thrusters,
    pub current: Vector3<f64>,
}

/// One linearisation of the model about the estimate: A = F·Δt (F = ∂f/∂x), A²/2, the one-step
/// transition Φ = I + A + A²/2, and the columns of A that are not identically zero (f does not
/// read the position, so the first three are; A² has zero columns where A has). Over m steps the
/// transition is Φ(mΔt) = I + mA + (mA)²/2.
#[derive(Debug, Clone)]
struct Linearisation {
    a: Covariance,
    a2_half: Covariance,
    phi: Covariance,
    active: Vec<usize>,
    /// G = Φ(mΔt) − I for m = `period_steps`, the usual propagation length.
    period_steps: usize,
    g_period: Covariance,
}

impl Linearisation {
    fn new(jacobian: &Covariance, step_s: f64, period_steps: usize) -> Self {
        let mut a = *jacobian;
        a.data.0.iter_mut().flatten().for_each(|v| *v *= step_s);
        let active: Vec<usize> = (0..12)
            .filter(|&j| a.data.0[j].iter().any(|v| *v != 0.0))
            .collect();
        // A²/2 over the active columns only: (A·A)_{·j} = Σ_k A_{·k}·A_kj, zero where A_{·j} is.
        let am = &a.data.0;
        let mut a2_half = Covariance::zeros();
        for &j in &active {
            let mut column = [0.0_f64; 12];
            for &k in &active {
                let akj = am[j][k] * 0.5;
                for (v, aik) in column.iter_mut().zip(am[k].iter()) {
                    *v += aik * akj;
                }
            }
            a2_half.data.0[j] = column;
        }
        let mut phi = Covariance::identity();
        for (j, column) in phi.data.0.iter_mut().enumerate() {
            for (i, v) in column.iter_mut().enumerate() {
                *v = (*v + am[j][i]) + a2_half.data.0[j][i];
            }
        }
        let mut lin = Self {
            a,
            a2_half,
            phi,
            active,
            period_steps,
            g_period: Covariance::zeros(),
        };
        lin.g_period = lin.transition_minus_identity(period_steps);
        lin
    }

    /// G = Φ(mΔt) − I = mA + (mA)²/2 over `m` steps (its inactive columns zero).
    fn transition_minus_identity(&self, m: usize) -> Covariance {
        let (m1, m2) = (m as f64, (m * m) as f64);
        let (am, a2m) = (&self.a.data.0, &self.a2_half.data.0);
        let mut g = Covariance::zeros();
        for &k in &self.active {
            for i in 0..12 {
                g.data.0[k][i] = am[k][i] * m1 + a2m[k][i] * m2;
            }
        }
        g
    }
}

/// The covariance before the samples of `step` were fused: where a replay can restart.
#[derive(Debug, Clone)]
struct Checkpoint {
    step: usize,
    prior_p: Covariance,
}

/// What the filter remembers of one step, to replay it when a late sample arrives.
#[derive(Debug, Clone)]
struct StepRecord {
    step: usize,
    prior_x: State,
    /// The estimate after this step's samples, from which the next prior was integrated.
    posterior_x: State,
    measurements: Vec<Measurement>,
    /// Id of the linearisation this step was predicted with (see `Ekf::linearisations`).
    linearisation: usize,
    body: usize,
}

#[derive(Debug, Clone)]
pub struct Ekf {
    bodies: Vec<RigidBody>,
    thrusters: Thrusters,
    current: Vector3<f64>,
    thruster_tau: Option<f64>,
    mean_integrator: MeanIntegrator,
    /// The filter's lagged thrust (when it models a lag).
    lagged_thrust: ThrustVector,
    process: SVector<f64, 12>,
    step_s: f64,
    x: State,
    /// The covariance at step `p_step` (with the samples fused there so far): it is propagated
    /// lazily, when a sample or a caller needs it, at most `covariance_every` steps at a time.
    p: Covariance,
    p_step: usize,
    covariance_every: usize,
    history: VecDeque<StepRecord>,
    history_len: usize,
    /// Every step at which the covariance was brought forward, oldest first (each inside the history).
    checkpoints: VecDeque<Checkpoint>,
    /// Re-linearise every this many predictions; predictions since the last linearisation
    /// (`None`: re-linearise at the next one).
    linearise_every: usize,
    linearisation_age: Option<usize>,
    /// Linearisations still referenced by the history, the first with id `first_linearisation`.
    linearisations: VecDeque<Linearisation>,
    first_linearisation: usize,
    /// Late samples older than the history (dropped).
    pub dropped_late: usize,
}

impl Ekf {
    /// A filter at step 0 with estimate `initial` and covariance diag(initial_std²). `max_delay_steps`
    /// is the longest sensor latency, which bounds the replay history.
    pub fn new(
        settings: &EkfSettings,
        model: EkfModel,
        initial: State,
        step_s: f64,
        max_delay_steps: usize,
    ) -> Self {
        let p = Covariance::from_diagonal(&SVector::from(settings.initial_std.map(|s| s * s)));
        let covariance_every = steps_in(settings.covariance_period_s, step_s);
        let mut ekf = Self {
            bodies: vec![model.body],
            thrusters: model.thrusters,
            current: model.current,
            thruster_tau: settings.thruster_time_constant_s,
            mean_integrator: settings.mean_integrator,
            lagged_thrust: ThrustVector::zeros(),
            process: SVector::from(settings.process_noise),
            step_s,
            x: initial,
            p,
            p_step: 0,
            covariance_every,
            history: VecDeque::new(),
            // A late sample restarts from the checkpoint before it, up to `covariance_every` older.
            history_len: max_delay_steps + covariance_every + 2,
            checkpoints: VecDeque::from([Checkpoint {
                step: 0,
                prior_p: p,
            }]),
            linearise_every: steps_in(settings.linearisation_period_s, step_s),
            linearisation_age: None,
            linearisations: VecDeque::new(),
            first_linearisation: 0,
            dropped_late: 0,
        };
        ekf.open_step(0);
        ekf
    }

    pub fn estimate(&self) -> &State {
        &self.x
    }

    /// The covariance at the current step, brought forward from the last step it was needed at.
    pub fn covariance(&mut self) -> &Covariance {
        self.bring_covariance_forward();
        &self.p
    }

    /// The filter's model changes (a payload event it knows of), from the current step on.
    pub fn set_body(&mut self, body: RigidBody) {
        self.bodies.push(body);
        self.linearisation_age = None;
        if let Some(last) = self.history.back_mut() {
            last.body = self.bodies.len() - 1;
        }
    }

    fn current_step(&self) -> usize {
        self.history.back().map_or(0, |r| r.step)
    }

    fn open_step(&mut self, step: usize) {
        // The record leaving the history lends its sample buffer to the new one (no allocation
        // per step once the history is full).
        let mut measurements = Vec::new();
        while self.history.len() >= self.history_len {
            if let Some(old) = self.history.pop_front() {
                measurements = old.measurements;
            }
        }
        measurements.clear();
        self.history.push_back(StepRecord {
            step,
            prior_x: self.x,
            posterior_x: self.x,
            measurements,
            linearisation: usize::MAX,
            body: self.bodies.len() - 1,
        });
        let first_step = self.history.front().map_or(0, |r| r.step);
        while self
            .checkpoints
            .front()
            .is_some_and(|c| c.step < first_step)
        {
            self.checkpoints.pop_front();
        }
        let oldest = self.history.front().map_or(usize::MAX, |r| r.linearisation);
        while self.first_linearisation < oldest && self.linearisations.len() > 1 {
            self.linearisations.pop_front();
            self.first_linearisation += 1;
        }
    }

    /// Fuse the samples delivered at the current step (any sampled since the oldest remembered
    /// step). Samples of the current step are fused directly; a late one restarts the filter at
    /// the checkpoint before it was sampled and replays the steps since.
    pub fn correct(&mut self, measurements: &[Measurement]) {
        let Some(first_step) = self.history.front().map(|r| r.step) else {
            return;
        };
        let now = self.current_step();
        let oldest_checkpoint = self.checkpoints.front().map_or(usize::MAX, |c| c.step);
        let fused_before = self.history.back().map_or(0, |r| r.measurements.len());
        let mut replay_from = None::<usize>;
        for m in measurements {
            if m.sampled_step < first_step.max(oldest_checkpoint) || m.sampled_step > now {
                self.dropped_late += 1;
                continue;
            }
            self.history[m.sampled_step - first_step]
                .measurements
                .push(*m);
            if m.sampled_step < now {
                replay_from =
                    Some(replay_from.map_or(m.sampled_step, |r: usize| r.min(m.sampled_step)));
            }
        }
        if let Some(step) = replay_from {
            self.replay(step);
            return;
        }
        let fused_now = self.history.back().map_or(0, |r| r.measurements.len());
        if fused_now > fused_before {
            self.bring_covariance_forward();
            let record = self.history.back().expect("a record per step");
            update(
                &mut self.x,
                &mut self.p,
                &record.measurements[fused_before..fused_now],
            );
        }
    }

    /// Propagate the covariance to the current step (its prior there) and remember it.
    fn bring_covariance_forward(&mut self) {
        let now = self.current_step();
        if self.p_step == now {
            return;
        }
        let mut p = self.p;
        self.propagate_between(&mut p, self.p_step, now);
        self.p = p;
        self.p_step = now;
        self.checkpoints.push_back(Checkpoint {
            step: now,
            prior_p: p,
        });
    }

    /// Bring `p` from step `from` to step `to` through the linearisations the steps between were
    /// predicted with, at most `covariance_every` steps per propagation.
    fn propagate_between(&self, p: &mut Covariance, from: usize, to: usize) {
        let first_step = self.history[0].step;
        let mut step = from;
        while step < to {
            let id = self.history[step - first_step].linearisation;
            let mut m = 1;
            while m < self.covariance_every
                && step + m < to
                && self.history[step + m - first_step].linearisation == id
            {
                m += 1;
            }
            let lin = &self.linearisations[id - self.first_linearisation];
            propagate_covariance(p, lin, m, &(self.process * (m as f64 * self.step_s)));
            step += m;
        }
    }

    /// Re-run the steps from the checkpoint at or before `sampled_step` to now, with every sample
    /// remembered (the new late ones included).
    fn replay(&mut self, sampled_step: usize) {
        let first_step = self.history[0].step;
        let c = self
            .checkpoints
            .iter()
            .rposition(|c| c.step <= sampled_step)
            .expect("a checkpoint inside the history precedes every accepted sample");
        self.checkpoints.truncate(c + 1);
        let mut p = self.checkpoints[c].prior_p;
        let mut p_step = self.checkpoints[c].step;
        let start = p_step - first_step;
        let last = self.history.len() - 1;
        let mut x = self.history[start].prior_x;
        for i in start..=last {
            let step = first_step + i;
            let has_samples = !self.history[i].measurements.is_empty();
            if step > p_step && (has_samples || i == last || step - p_step >= self.covariance_every)
            {
                self.propagate_between(&mut p, p_step, step);
                p_step = step;
                self.checkpoints.push_back(Checkpoint { step, prior_p: p });
            }
            self.history[i].prior_x = x;
            update(&mut x, &mut p, &self.history[i].measurements);
            if i < last {
                // The correction of this step's posterior carries to the next prior through Φ
                // (first order, as the covariance does).
                let record = &mut self.history[i];
                let correction = x - record.posterior_x;
                record.posterior_x = x;
                let phi = &self.linearisations[record.linearisation - self.first_linearisation].phi;
                x = self.history[i + 1].prior_x + phi * correction;
            }
        }
        self.x = x;
        self.p = p;
        self.p_step = p_step;
    }

    /// Predict the mean to the next step under the commanded thrust held over the step (the
    /// covariance follows when it is next needed).
    pub fn predict<const L: usize>(&mut self, commanded: &SVector<f64, L>) {
        let commanded_thrust =
            &ThrustVector::from_fn(|i, _| if i < L { commanded[i] } else { 0.0 });
        let thrust = match self.thruster_tau {
            None => *commanded_thrust,
            Some(tau) => {
                // Exact first-order response over the step: its mean drives the step, its end carries on.
                let decay = (-self.step_s / tau).exp();
                let gap = self.lagged_thrust - commanded_thrust;
                let mean = commanded_thrust + gap * (tau / self.step_s * (1.0 - decay));
                self.lagged_thrust = commanded_thrust + gap * decay;
                mean
            }
        };
        let force = self.thrusters.generalised_force(&thrust);
        let body_index = self.history.back().map_or(0, |r| r.body);
        let body = &self.bodies[body_index];
        // f at the estimate: the integrator's first stage and the Jacobian's base point.
        let attitude = Attitude::new(&dynamics::pose(&self.x));
        let f0 = self.derivative(&self.x, &force, body, &attitude);
        match self.linearisation_age {
            Some(age) if age < self.linearise_every => self.linearisation_age = Some(age + 1),
            _ => {
                let jacobian = self.jacobian(&self.x, &f0, &force, body, &attitude);
                let lin = Linearisation::new(&jacobian, self.step_s, self.covariance_every);
                self.linearisations.push_back(lin);
                self.linearisation_age = Some(1);
            }
        }
        let id = self.first_linearisation + self.linearisations.len() - 1;
        let x = self.propagate_mean(&self.x, &f0, &force, body);
        let posterior = self.x;
        let step = if let Some(record) = self.history.back_mut() {
            record.posterior_x = posterior;
            record.linearisation = id;
            record.step + 1
        } else {
            0
        };
        self.x = x;
        self.open_step(step);
        if step - self.p_step >= self.covariance_every {
            self.bring_covariance_forward();
        }
    }

    /// f(x) of the filter's model, eq. (5), at x with its attitude.
    fn derivative(
        &self,
        x: &State,
        force: &Vector6<f64>,
        body: &RigidBody,
        attitude: &Attitude,
    ) -> State {
        dynamics::state_derivative_at(body, &self.current, x, force, attitude)
    }

    /// The mean one plant step on, from x with f0 = f(x).
    fn propagate_mean(
        &self,
        x: &State,
        f0: &State,
        force: &Vector6<f64>,
        body: &RigidBody,
    ) -> State {
        let f = |s: &State| self.derivative(s, force, body, &Attitude::new(&dynamics::pose(s)));
        let dt = self.step_s;
        match self.mean_integrator {
            MeanIntegrator::Heun => {
                let k2 = f(&(x + f0 * dt));
                x + (f0 + k2) * (0.5 * dt)
            }
            MeanIntegrator::Rk4 => {
                dynamics::rk4_step(x, dt, |stage, _, s| if stage == 0 { *f0 } else { f(s) })
            }
        }
    }

    /// F = ∂f/∂x by forward differences at x (f0 = f(x)). f does not read the position (its
    /// columns stay zero), and a shifted velocity keeps the attitude (R, T and the restoring
    /// trigonometry are computed once for the six velocity columns).
    fn jacobian(
        &self,
        x: &State,
        f0: &State,
        force: &Vector6<f64>,
        body: &RigidBody,
        attitude: &Attitude,
    ) -> Covariance {
        let mut jac = Covariance::zeros();
        for j in 3..12 {
            let h = 1e-7 * x[j].abs().max(1.0);
            let mut shifted = *x;
            shifted[j] += h;
            let shifted_attitude = if j < 6 {
                Attitude::new(&dynamics::pose(&shifted))
            } else {
                *attitude
            };
            let fj = self.derivative(&shifted, force, body, &shifted_attitude);
            jac.set_column(j, &((fj - f0) / h));
        }
        jac
    }
}

/// Plant steps in `period_s` (at least one).
fn steps_in(period_s: f64, step_s: f64) -> usize {
    (period_s / step_s).round().max(1.0) as usize
}

/// Most scalar channels fused in one pass over P.
const BATCH_CHANNELS: usize = 12;

/// Sequential scalar updates with the samples, channel by channel. For a scalar channel s with its
/// optimal gain K = P_s/S (S = P_ss + r) the Joseph form (I − K·e_sᵀ)·P·(I − K·e_sᵀ)ᵀ + r·K·Kᵀ
/// expands to P − K·P_sᵀ − P_s·Kᵀ + S·K·Kᵀ = P − P_s·P_sᵀ/S: the same rank-one term, subtracted as
/// k·kᵀ with k = P_s/√S. The channels of a batch are applied in one pass over P: channel c's P_s is
/// P's column less the earlier channels' terms (the same subtractions in the same order, so the
/// result is bit for bit the channel-by-channel one). Each entry k_i·k_j is bitwise the same at
/// (i, j) and (j, i), so P stays exactly symmetric.
fn update(x: &mut State, p: &mut Covariance, measurements: &[Measurement]) {
    let mut ks = [[0.0_f64; 12]; BATCH_CHANNELS];
    let mut n = 0;
    for m in measurements {
        for (c, &s) in m.kind.state_indices().iter().enumerate() {
            if n == BATCH_CHANNELS {
                subtract_outer_products(p, &ks[..n]);
                n = 0;
            }
            // P is symmetric: its column s is P_s.
            let mut column = p.data.0[s];
            for k in &ks[..n] {
                let ks_s = k[s];
                for (v, ki) in column.iter_mut().zip(k.iter()) {
                    *v -= ki * ks_s;
                }
            }
            let r = m.noise_std[c] * m.noise_std[c];
            let innovation_var = column[s] + r;
            if !(innovation_var > 1e-300) {
                continue;
            }
            let mut innovation = m.values[c] - x[s];
            if m.kind.is_angle(c) {
                innovation = wrap_angle_in_range(innovation);
            }
            let root = innovation_var.sqrt();
            let k = column.map(|v| v / root);
            let step = innovation / root;
            for (xi, ki) in x.iter_mut().zip(k.iter()) {
                *xi += ki * step;
            }
            ks[n] = k;
            n += 1;
        }
    }
    subtract_outer_products(p, &ks[..n]);
}

/// P −= Σ k·kᵀ over the batch, in its order, one pass over P.
fn subtract_outer_products(p: &mut Covariance, ks: &[[f64; 12]]) {
    if ks.is_empty() {
        return;
    }
    for (j, p_column) in p.data.0.iter_mut().enumerate() {
        let mut column = *p_column;
        for k in ks {
            let kj = k[j];
            for (v, ki) in column.iter_mut().zip(k.iter()) {
                *v -= ki * kj;
            }
        }
        *p_column = column;
    }
}

/// P' = P + G·P + (G·P)ᵀ + Q_d with G = Φ(mΔt) − I = mA + (mA)²/2: ΦPΦᵀ + Q_d without its O(Δt²)
/// term G·P·Gᵀ, one matrix product instead of two (the covariance integrated by Euler over `m`
/// plant steps with the second-order Φ; |λ·mΔt| ≤ 0.2 for the Kaxan at the default period, inside
/// its stability bound). Only G's `active` (not identically zero) columns are formed and enter the
/// product, and P stays exactly symmetric.
fn propagate_covariance(
    p: &mut Covariance,
    lin: &Linearisation,
    m: usize,
    q_diagonal: &SVector<f64, 12>,
) {
    let built;
    let g = if m == lin.period_steps {
        &lin.g_period.data.0
    } else {
        built = lin.transition_minus_identity(m);
        &built.data.0
    };
    let pm = &mut p.data.0;
    let mut gp = [[0.0_f64; 12]; 12];
    for (gp_column, p_column) in gp.iter_mut().zip(pm.iter()) {
        // A local accumulator stays in registers over the k loop.
        let mut column = [0.0_f64; 12];
        for &k in &lin.active {
            let pkj = p_column[k];
            for (v, gki) in column.iter_mut().zip(g[k].iter()) {
                *v += gki * pkj;
            }
        }
        *gp_column = column;
    }
    // GP + (GP)ᵀ is bitwise symmetric (a sum commutes), so P stays exactly symmetric.
    for j in 0..12 {
        for i in 0..12 {
            pm[j][i] += gp[j][i] + gp[i][j];
        }
        pm[j][j] += q_diagonal[j];
    }
}

/// Estimation error x − x̂ with the angles wrapped.
pub fn estimation_error(truth: &State, estimate: &State) -> State {
    let mut e = truth - estimate;
    for i in 3..6 {
        e[i] = wrap_angle_in_range(e[i]);
    }
    e
}

/// Normalised estimation error squared eᵀP⁻¹e = |L⁻¹e|² with P = LLᵀ (Cholesky, row by row with
/// the forward substitution alongside); NaN when P is not positive definite.
pub fn nees(error: &State, p: &Covariance) -> f64 {
    let pm = &p.data.0;
    let mut l = [[0.0_f64; 12]; 12];
    let mut y = [0.0_f64; 12];
    for i in 0..12 {
        for j in 0..=i {
            let mut s = pm[j][i];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if j < i {
                l[i][j] = s / l[j][j];
            } else if s > 0.0 {
                l[i][i] = s.sqrt();
            } else {
                return f64::NAN;
            }
        }
        let mut s = error[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    y.iter().map(|v| v * v).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::sensors::{Sensor, SensorKind, SensorSpec};
    use crate::plant::vehicle::Environment;
    use crate::random::RandomStream;
    use nalgebra::Vector4;

    fn model() -> EkfModel {
        let env = Environment::default();
        let vehicle = VehicleParams::kaxan(&env);
        EkfModel {
            body: RigidBody::vehicle(&vehicle, &env),
            thrusters: Thrusters::new(&vehicle.thrusters),
            current: Vector3::zeros(),
        }
    }

    /// A thrust profile that moves all four controlled DOF.
    fn thrust(k: usize) -> Vector4<f64> {
        let t = k as f64 * 0.01;
        Vector4::new(
            20.0 * t.sin(),
            15.0 * (0.7 * t).cos(),
            10.0 * (0.3 * t).sin(),
            8.0,
        )
    }

    fn suite(zero_noise: bool) -> Vec<SensorSpec> {
        SensorSpec::suite()
            .into_iter()
            .map(|mut s| {
                s.bias_random_walk = vec![0.0; s.kind.channels()];
                s.dropout_probability = 0.0;
                if zero_noise {
                    s.noise_std = vec![0.0; s.kind.channels()];
                }
                s
            })
            .collect()
    }

    /// Simulate truth (with optional process noise) and the filter side by side; returns the NEES
    /// at every step and the largest estimation error.
    fn run(seed: u64, steps: usize, zero_noise: bool, specs: &[SensorSpec]) -> (Vec<f64>, f64) {
        let dt = 0.01;
        let m = model();
        let mut settings = EkfSettings::default();
        if zero_noise {
            settings.process_noise = [1e-12; 12];
            // The plant's integrator: with an exact model the filter then predicts it exactly.
            settings.mean_integrator = MeanIntegrator::Rk4;
        }
        let mut sensors = Sensor::build_all(specs, seed, dt);
        let delay = sensors.iter().map(|s| s.delay_steps()).max().unwrap_or(0);
        let mut noise = RandomStream::new(seed, 999);
        let mut truth = State::zeros();
        let initial = if zero_noise {
            truth
        } else {
            State::from_fn(|i, _| settings.initial_std[i] * noise.normal())
        };
        let mut ekf = Ekf::new(&settings, m.clone(), initial, dt, delay);
        let (mut neeses, mut worst) = (Vec::new(), 0.0_f64);
        let mut delivered = Vec::new();
        for k in 0..steps {
            delivered.clear();
            for s in &mut sensors {
                s.sample(k, &truth);
                s.deliver(k, &mut delivered);
            }
            ekf.correct(&delivered);
            let e = estimation_error(&truth, ekf.estimate());
            worst = worst.max(e.amax());
            neeses.push(nees(&e, ekf.covariance()));
            let command = thrust(k);
            ekf.predict(&command);
            let force = m.thrusters.generalised_force(&command);
            truth = dynamics::rk4_step(&truth, dt, |_, _, s| {
                dynamics::state_derivative(&m.body, &m.current, s, &force)
            });
            if !zero_noise {
                truth +=
                    State::from_fn(|i, _| (settings.process_noise[i] * dt).sqrt() * noise.normal());
            }
        }
        (neeses, worst)
    }

    #[test]
    fn with_zero_noise_and_an_exact_model_it_tracks_the_truth() {
        let (_, worst) = run(1, 3000, true, &suite(true));
        assert!(worst < 1e-9, "{worst}");
    }

    /// The default Heun mean against RK4 (the plant's integrator) over 30 s of the thrust profile,
    /// without any sample: their gap is the integration error the filter adds, and it stays far
    /// below the process noise's per-step standard deviation (√(2.5·10⁻³·0.01) = 5·10⁻³ on ν).
    #[test]
    fn the_heun_mean_stays_within_its_integration_error_of_rk4() {
        let settings = EkfSettings::default();
        assert_eq!(settings.mean_integrator, MeanIntegrator::Heun);
        let rk4 = EkfSettings {
            mean_integrator: MeanIntegrator::Rk4,
            ..settings.clone()
        };
        let mut heun = Ekf::new(&settings, model(), State::zeros(), 0.01, 0);
        let mut exact = Ekf::new(&rk4, model(), State::zeros(), 0.01, 0);
        let (mut worst_step, mut moved) = (0.0_f64, 0.0_f64);
        for k in 0..3000 {
            // One step from the same estimate: the local error.
            let mut from_exact = heun.clone();
            from_exact.x = exact.x;
            from_exact.predict(&thrust(k));
            heun.predict(&thrust(k));
            exact.predict(&thrust(k));
            worst_step = worst_step.max((from_exact.x - exact.x).amax());
            moved = moved.max(exact.x.fixed_rows::<6>(6).amax());
        }
        assert!(moved > 0.1, "the profile moves the vehicle: {moved}");
        assert!(worst_step < 1e-5, "local error {worst_step:e}");
        assert!(worst_step > 0.0, "Heun is not RK4");
    }

    /// χ² quantile by Wilson–Hilferty (accurate to < 0.1 % at hundreds of degrees of freedom).
    fn chi2_quantile(dof: f64, z: f64) -> f64 {
        let a = 2.0 / (9.0 * dof);
        dof * (1.0 - a + z * a.sqrt()).powi(3)
    }

    #[test]
    fn over_fifty_seeds_the_time_averaged_nees_lies_in_its_chi2_bounds() {
        let (runs, steps) = (50, 1000);
        let mut mean = vec![0.0; steps];
        for seed in 0..runs {
            let (n, _) = run(100 + seed, steps, false, &suite(false));
            for k in 0..steps {
                mean[k] += n[k] / runs as f64;
            }
        }
        let average = mean.iter().sum::<f64>() / steps as f64;
        let dof = 12.0 * runs as f64;
        let (lo, hi) = (
            chi2_quantile(dof, -1.96) / runs as f64,
            chi2_quantile(dof, 1.96) / runs as f64,
        );
        assert!(lo < average && average < hi, "{lo} < {average} < {hi}");
    }

    #[test]
    fn it_survives_a_ten_second_usbl_outage() {
        let mut specs = suite(false);
        for s in &mut specs {
            if s.kind == SensorKind::Usbl {
                s.outages.push(crate::estimation::sensors::Outage {
                    start_s: 5.0,
                    duration_s: 10.0,
                });
            }
        }
        let (n, worst) = run(7, 2500, false, &specs);
        assert!(
            n.iter().all(|v| v.is_finite()),
            "covariance lost positive definiteness"
        );
        assert!(worst < 2.0, "estimate diverged: {worst}");
        // After the outage the fixes pull it back: the last 5 s are consistent again.
        let tail = &n[2000..];
        assert!(tail.iter().sum::<f64>() / tail.len() as f64 <= 30.0);
    }

    /// A filter fed one USBL fix sampled at step 50, delivered at `delivered_at`; its estimate and
    /// covariance at step 90. Linearised once, at step 0, so that both see the same Φ.
    fn with_one_fix(delivered_at: usize) -> (State, Covariance) {
        let settings = EkfSettings {
            linearisation_period_s: 10.0,
            ..EkfSettings::default()
        };
        let mut ekf = Ekf::new(&settings, model(), State::zeros(), 0.01, 20);
        let fix = Measurement {
            kind: SensorKind::Usbl,
            sensor: 0,
            sampled_step: 50,
            values: [0.3, -0.2, 0.1],
            noise_std: [0.1; 3],
        };
        for k in 0..90 {
            if k == delivered_at {
                ekf.correct(&[fix]);
            }
            ekf.predict(&thrust(k));
        }
        (*ekf.estimate(), *ekf.covariance())
    }

    #[test]
    fn a_late_fix_replayed_matches_the_same_fix_fused_on_time() {
        let (on_time, p_on_time) = with_one_fix(50);
        let (late, p_late) = with_one_fix(70);
        // The replay carries the mean's correction through Φ (first order), the on-time filter
        // integrates it by RK4: they differ at second order in a ~0.1 m correction.
        assert!(
            (on_time - late).amax() < 1e-3,
            "{}",
            (on_time - late).amax()
        );
        assert!(
            (on_time - State::zeros()).amax() > 1e-2,
            "the fix moved the estimate"
        );
        // The covariance goes through the same propagations either way.
        let relative = (p_on_time - p_late).amax() / p_on_time.amax();
        assert!(relative < 1e-12, "{relative:e}");
    }

    /// The hand-written Cholesky NEES against nalgebra's factorisation and solve, and NaN for a
    /// covariance that is not positive definite.
    #[test]
    fn nees_is_the_quadratic_form_of_the_inverse_covariance() {
        let mut noise = RandomStream::new(3, 5);
        for _ in 0..20 {
            let root = Covariance::from_fn(|_, _| noise.normal());
            let p = root * root.transpose() + Covariance::identity() * 0.1;
            let e = State::from_fn(|_, _| noise.normal());
            let expected = e.dot(&p.cholesky().unwrap().solve(&e));
            let got = nees(&e, &p);
            assert!(
                (got - expected).abs() <= 1e-9 * expected,
                "{got} vs {expected}"
            );
        }
        let mut p = Covariance::identity();
        p[(4, 4)] = -1.0;
        assert!(nees(&State::repeat(1.0), &p).is_nan());
    }

    /// One batch of several samples equals the same samples fused one scalar channel at a time
    /// (P − P_s·P_sᵀ/S per channel), bit for bit, and leaves P exactly symmetric.
    #[test]
    fn a_batch_update_is_the_sequence_of_scalar_updates() {
        let mut noise = RandomStream::new(8, 2);
        let root = Covariance::from_fn(|_, _| 0.1 * noise.normal());
        let p0 = root * root.transpose() + Covariance::identity() * 0.01;
        let x0 = State::from_fn(|_, _| 0.1 * noise.normal());
        let sample = |kind, values: [f64; 3]| Measurement {
            kind,
            sensor: 0,
            sampled_step: 0,
            values,
            noise_std: [0.05, 0.02, 0.03],
        };
        let samples = [
            sample(SensorKind::Ahrs, [0.1, -0.2, 3.1]),
            sample(SensorKind::Gyro, [0.01, 0.02, -0.03]),
            sample(SensorKind::Usbl, [0.5, 0.4, -0.1]),
            sample(SensorKind::Depth, [0.2, 0.0, 0.0]),
            sample(SensorKind::Dvl, [0.3, 0.1, 0.0]),
        ];
        let (mut x, mut p) = (x0, p0);
        update(&mut x, &mut p, &samples);
        let (mut xs, mut ps) = (x0, p0);
        for m in &samples {
            for (c, &s) in m.kind.state_indices().iter().enumerate() {
                let var = ps[(s, s)] + m.noise_std[c] * m.noise_std[c];
                let mut innovation = m.values[c] - xs[s];
                if m.kind.is_angle(c) {
                    innovation = wrap_angle_in_range(innovation);
                }
                let column = ps.column(s).into_owned();
                xs += column * (innovation / var);
                ps -= column * column.transpose() / var;
            }
        }
        assert_eq!(p, p.transpose());
        assert!((x - xs).amax() < 1e-12, "{}", (x - xs).amax());
        assert!((p - ps).amax() < 1e-12 * p0.amax(), "{}", (p - ps).amax());
        // Thirteen channels: more than one batch.
        let mut many = samples.to_vec();
        many.push(samples[0]);
        let (mut x2, mut p2) = (x0, p0);
        update(&mut x2, &mut p2, &many);
        let (mut x3, mut p3) = (x0, p0);
        update(&mut x3, &mut p3, &many[..4]);
        update(&mut x3, &mut p3, &many[4..]);
        assert_eq!((x2, p2), (x3, p3));
    }

    #[test]
    fn bad_settings_name_the_field() {
        let mut s = EkfSettings::default();
        s.process_noise[3] = -1.0;
        assert_eq!(s.validate().unwrap_err().field, "process_noise[3]");
        let mut s = EkfSettings::default();
        s.initial_std[0] = 0.0;
        assert_eq!(s.validate().unwrap_err().field, "initial_std[0]");
    }
}
