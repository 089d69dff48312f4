//! Extended Kalman filter on the paper's 6-DOF model, eq. (5): the "additional Kalman filter" an
//! actual ROV requires (Section 3.3.1). State x = [η ν] (12), input the thrust the controller
//! commanded, through the filter's own copy of the vehicle parameters and thruster layout.
//! Measurements arrive asynchronously from any set of sensors, at their own rates and late by their
//! latencies: a late sample is applied at the step it was taken and the filter replays the steps
//! since through the stored linearisations (covariance exactly, the mean's correction to first
//! order), re-applying the samples fused meanwhile. The mean is integrated every plant step; the
//! covariance only when a sample or the caller needs it, over at most `covariance_period_s` at a
//! time. Covariance updates are in Joseph form, one scalar channel at a time (the sensor noise is
//! diagonal), each term bitwise symmetric in (i, j), so it stays exactly symmetric (and
//! positive definite).

use std::collections::VecDeque;

use nalgebra::{SMatrix, SVector, Vector3, Vector4, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::estimation::sensors::Measurement;
use crate::math::wrap_angle;
use crate::plant::body::RigidBody;
use crate::plant::dynamics::{self, Attitude, State};
use crate::plant::thrusters::Thrusters;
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
    /// covariance (the mean is always integrated by RK4 on the full model).
    pub linearisation_period_s: f64,
    /// Longest interval (s) the covariance is propagated over at once; it is brought forward only
    /// when a sample or the caller needs it, and at least this often.
    #[serde(default = "default_covariance_period_s")]
    pub covariance_period_s: f64,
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
            linearisation_period_s: 0.1,
            covariance_period_s: default_covariance_period_s(),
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
/// read the position, so the first three are; A² has zero columns where A has).
#[derive(Debug, Clone)]
struct Linearisation {
    a: Covariance,
    a2_half: Covariance,
    phi: Covariance,
    active: Vec<usize>,
}

impl Linearisation {
    fn new(jacobian: &Covariance, step_s: f64) -> Self {
        let a = jacobian * step_s;
        let a2_half = a * a * 0.5;
        let active = (0..12)
            .filter(|&j| a.column(j).iter().any(|v| *v != 0.0))
            .collect();
        Self {
            a,
            a2_half,
            phi: Covariance::identity() + a + a2_half,
            active,
        }
    }

    /// G = Φ(mΔt) − I = mA + (mA)²/2, the second-order transition over `m` steps, minus I.
    fn transition_minus_identity(&self, m: usize) -> Covariance {
        let m = m as f64;
        self.a * m + self.a2_half * (m * m)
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
    /// The filter's lagged thrust (when it models a lag).
    lagged_thrust: Vector4<f64>,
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
            lagged_thrust: Vector4::zeros(),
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
        self.history.push_back(StepRecord {
            step,
            prior_x: self.x,
            posterior_x: self.x,
            measurements: Vec::new(),
            linearisation: usize::MAX,
            body: self.bodies.len() - 1,
        });
        while self.history.len() > self.history_len {
            self.history.pop_front();
        }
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
            for i in fused_before..fused_now {
                let m = self.history.back().expect("a record per step").measurements[i];
                update(&mut self.x, &mut self.p, &m);
            }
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
            propagate_covariance(
                p,
                &lin.transition_minus_identity(m),
                &lin.active,
                &(self.process * (m as f64 * self.step_s)),
            );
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
            for j in 0..self.history[i].measurements.len() {
                let m = self.history[i].measurements[j];
                update(&mut x, &mut p, &m);
            }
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
    pub fn predict(&mut self, commanded_thrust: &Vector4<f64>) {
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
        match self.linearisation_age {
            Some(age) if age < self.linearise_every => self.linearisation_age = Some(age + 1),
            _ => {
                let lin = Linearisation::new(&self.jacobian(&self.x, &force, body), self.step_s);
                self.linearisations.push_back(lin);
                self.linearisation_age = Some(1);
            }
        }
        let id = self.first_linearisation + self.linearisations.len() - 1;
        let x = self.propagate_mean(&self.x, &force, body);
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

    fn propagate_mean(&self, x: &State, force: &Vector6<f64>, body: &RigidBody) -> State {
        dynamics::rk4_step(x, self.step_s, |_, _, s| {
            dynamics::state_derivative_at(
                body,
                &self.current,
                s,
                force,
                &Attitude::new(&dynamics::pose(s)),
            )
        })
    }

    /// F = ∂f/∂x by forward differences at x.
    fn jacobian(&self, x: &State, force: &Vector6<f64>, body: &RigidBody) -> Covariance {
        let f = |s: &State| {
            dynamics::state_derivative_at(
                body,
                &self.current,
                s,
                force,
                &Attitude::new(&dynamics::pose(s)),
            )
        };
        let f0 = f(x);
        let mut jac = Covariance::zeros();
        for j in 0..12 {
            let h = 1e-7 * x[j].abs().max(1.0);
            let mut shifted = *x;
            shifted[j] += h;
            jac.set_column(j, &((f(&shifted) - f0) / h));
        }
        jac
    }
}

/// Plant steps in `period_s` (at least one).
fn steps_in(period_s: f64, step_s: f64) -> usize {
    (period_s / step_s).round().max(1.0) as usize
}

/// Sequential scalar Joseph-form updates with one sample.
fn update(x: &mut State, p: &mut Covariance, m: &Measurement) {
    for (c, &s) in m.kind.state_indices().iter().enumerate() {
        let r = m.noise_std[c] * m.noise_std[c];
        let innovation_var = p[(s, s)] + r;
        if !(innovation_var > 1e-300) {
            continue;
        }
        let mut innovation = m.values[c] - x[s];
        if m.kind.is_angle(c) {
            innovation = wrap_angle(innovation);
        }
        let column: [f64; 12] = p.column(s).into_owned().into();
        let gain = column.map(|v| v / innovation_var);
        for (xi, gi) in x.iter_mut().zip(gain) {
            *xi += gi * innovation;
        }
        // Joseph form (I − K·e_sᵀ)·P·(I − K·e_sᵀ)ᵀ + r·K·Kᵀ, expanded for a scalar channel:
        // P − K·P_sᵀ − P_s·Kᵀ + (P_ss + r)·K·Kᵀ, in O(n²); each term is written so that it is
        // bitwise the same at (i, j) and (j, i), so P stays exactly symmetric.
        let pm = &mut p.data.0;
        for (j, p_column) in pm.iter_mut().enumerate() {
            for (i, v) in p_column.iter_mut().enumerate() {
                *v += innovation_var * (gain[i] * gain[j])
                    - (gain[i] * column[j] + column[i] * gain[j]);
            }
        }
    }
}

/// P' = P + G·P + (G·P)ᵀ + Q_d with G = Φ − I: ΦPΦᵀ + Q_d without its O(Δt²) term G·P·Gᵀ, one
/// matrix product instead of two (the covariance integrated by Euler over `m` plant steps with the
/// second-order Φ; |λ·mΔt| ≤ 0.2 for the Kaxan at the default period, inside its stability bound).
/// Only G's `active` (not identically zero) columns enter the product, and P stays exactly
/// symmetric.
fn propagate_covariance(
    p: &mut Covariance,
    g: &Covariance,
    active: &[usize],
    q_diagonal: &SVector<f64, 12>,
) {
    let gm = &g.data.0;
    let pm = &mut p.data.0;
    let mut gp = [[0.0_f64; 12]; 12];
    for (j, gp_column) in gp.iter_mut().enumerate() {
        for &k in active {
            let pkj = pm[j][k];
            for (i, v) in gp_column.iter_mut().enumerate() {
                *v += gm[k][i] * pkj;
            }
        }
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
        e[i] = wrap_angle(e[i]);
    }
    e
}

/// Normalised estimation error squared eᵀP⁻¹e (NaN when P is not positive definite).
pub fn nees(error: &State, p: &Covariance) -> f64 {
    match p.cholesky() {
        Some(c) => error.dot(&c.solve(error)),
        None => f64::NAN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::sensors::{Sensor, SensorKind, SensorSpec};
    use crate::plant::vehicle::Environment;
    use crate::random::RandomStream;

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
