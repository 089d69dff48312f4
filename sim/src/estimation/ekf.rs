//! Extended Kalman filter on the paper's 6-DOF model, eq. (5): the "additional Kalman filter" an
//! actual ROV requires (Section 3.3.1). State x = [η ν] (12), input the thrust the controller
//! commanded, through the filter's own copy of the vehicle parameters and thruster layout.
//! Measurements arrive asynchronously from any set of sensors, at their own rates and late by their
//! latencies: a late sample is applied at the step it was taken and the filter replays the steps
//! since through the stored transition matrices (covariance exactly, the mean's correction to first
//! order), re-applying the samples fused meanwhile. Covariance
//! updates are in Joseph form, one scalar channel at a time (the sensor noise is diagonal), and the
//! covariance is re-symmetrised, so it stays symmetric positive definite.

use std::collections::VecDeque;

use nalgebra::{SMatrix, SVector, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::estimation::sensors::Measurement;
use crate::math::wrap_angle;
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
    /// covariance (the mean is always integrated by RK4 on the full model).
    pub linearisation_period_s: f64,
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
        )
    }
}

/// The filter's model: body, thruster layout, current.
#[derive(Debug, Clone)]
pub struct EkfModel {
    pub body: RigidBody,
    pub thrusters: Thrusters,
    pub current: Vector3<f64>,
}

/// What the filter remembers of one step, to replay it when a late sample arrives.
#[derive(Debug, Clone)]
struct StepRecord {
    step: usize,
    prior_x: State,
    prior_p: Covariance,
    /// The estimate after this step's samples, from which the next prior was integrated.
    posterior_x: State,
    measurements: Vec<Measurement>,
    /// Id of the transition matrix Φ this step was propagated with (see `Ekf::transitions`).
    transition: usize,
    body: usize,
}

#[derive(Debug, Clone)]
pub struct Ekf {
    bodies: Vec<RigidBody>,
    thrusters: Thrusters,
    current: Vector3<f64>,
    thruster_tau: Option<f64>,
    /// The filter's lagged thrust (when it models a lag).
    lagged_thrust: ThrustVector,
    process: SVector<f64, 12>,
    step_s: f64,
    x: State,
    p: Covariance,
    history: VecDeque<StepRecord>,
    history_len: usize,
    /// Re-linearise every this many predictions; the last Φ and the predictions since it.
    linearise_every: usize,
    last_transition: Option<(Covariance, usize)>,
    /// Transition matrices still referenced by the history, the first with id `first_transition`.
    transitions: VecDeque<Covariance>,
    first_transition: usize,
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
        let mut ekf = Self {
            bodies: vec![model.body],
            thrusters: model.thrusters,
            current: model.current,
            thruster_tau: settings.thruster_time_constant_s,
            lagged_thrust: ThrustVector::zeros(),
            process: SVector::from(settings.process_noise),
            step_s,
            x: initial,
            p,
            history: VecDeque::new(),
            history_len: max_delay_steps + 2,
            linearise_every: (settings.linearisation_period_s / step_s).round().max(1.0) as usize,
            last_transition: None,
            transitions: VecDeque::new(),
            first_transition: 0,
            dropped_late: 0,
        };
        ekf.open_step(0);
        ekf
    }

    pub fn estimate(&self) -> &State {
        &self.x
    }

    pub fn covariance(&self) -> &Covariance {
        &self.p
    }

    /// The filter's model changes (a payload event it knows of), from the current step on.
    pub fn set_body(&mut self, body: RigidBody) {
        self.bodies.push(body);
        self.last_transition = None;
        if let Some(last) = self.history.back_mut() {
            last.body = self.bodies.len() - 1;
        }
    }

    fn open_step(&mut self, step: usize) {
        self.history.push_back(StepRecord {
            step,
            prior_x: self.x,
            prior_p: self.p,
            posterior_x: self.x,
            measurements: Vec::new(),
            transition: usize::MAX,
            body: self.bodies.len() - 1,
        });
        while self.history.len() > self.history_len {
            self.history.pop_front();
        }
        let oldest = self.history.front().map_or(usize::MAX, |r| r.transition);
        while self.first_transition < oldest && !self.transitions.is_empty() {
            self.transitions.pop_front();
            self.first_transition += 1;
        }
    }

    /// Fuse the samples delivered at the current step (any sampled since the oldest remembered step).
    pub fn correct(&mut self, measurements: &[Measurement]) {
        let Some(first_step) = self.history.front().map(|r| r.step) else {
            return;
        };
        let mut replay_from = None::<usize>;
        for m in measurements {
            if m.sampled_step < first_step {
                self.dropped_late += 1;
                continue;
            }
            let i = m.sampled_step - first_step;
            let Some(record) = self.history.get_mut(i) else {
                self.dropped_late += 1;
                continue;
            };
            record.measurements.push(*m);
            replay_from = Some(replay_from.map_or(i, |r: usize| r.min(i)));
        }
        if let Some(from) = replay_from {
            self.replay(from);
        }
    }

    /// Re-run the steps from history index `from` to now with their (possibly new) samples.
    fn replay(&mut self, from: usize) {
        let (mut x, mut p) = (self.history[from].prior_x, self.history[from].prior_p);
        let last = self.history.len() - 1;
        let process = self.process_noise_step();
        for i in from..=last {
            let record = &mut self.history[i];
            record.prior_x = x;
            record.prior_p = p;
            for m in &record.measurements {
                update(&mut x, &mut p, m);
            }
            if i < last {
                // The correction of this step's posterior carries to the next prior through Φ
                // (first order, as the covariance does).
                let correction = x - record.posterior_x;
                record.posterior_x = x;
                let phi = &self.transitions[record.transition - self.first_transition];
                x = self.history[i + 1].prior_x + phi * correction;
                p = propagate_covariance(&p, phi, &process);
                symmetrise(&mut p);
            }
        }
        self.x = x;
        self.p = p;
    }

    /// Predict to the next step under the commanded thrust held over the step.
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
        let phi = match self.last_transition {
            Some((phi, age)) if age < self.linearise_every => {
                self.last_transition = Some((phi, age + 1));
                phi
            }
            _ => {
                let phi = self.transition(&self.x, &force, body);
                self.last_transition = Some((phi, 1));
                self.transitions.push_back(phi);
                phi
            }
        };
        let transition_id = self.first_transition + self.transitions.len() - 1;
        let x = self.propagate_mean(&self.x, &force, body);
        let mut p = propagate_covariance(&self.p, &phi, &self.process_noise_step());
        symmetrise(&mut p);
        let posterior = self.x;
        let step = if let Some(record) = self.history.back_mut() {
            record.posterior_x = posterior;
            record.transition = transition_id;
            record.step + 1
        } else {
            0
        };
        self.x = x;
        self.p = p;
        self.open_step(step);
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

    /// Φ ≈ I + FΔt + (FΔt)²/2, F = ∂f/∂x by forward differences at x.
    fn transition(&self, x: &State, force: &Vector6<f64>, body: &RigidBody) -> Covariance {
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
        let a = jac * self.step_s;
        Covariance::identity() + a + a * a * 0.5
    }

    fn process_noise_step(&self) -> Covariance {
        Covariance::from_diagonal(&(self.process * self.step_s))
    }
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
        let column: SVector<f64, 12> = p.column(s).into_owned();
        let gain = column / innovation_var;
        *x += gain * innovation;
        // Joseph form (I − K·e_sᵀ)·P·(I − K·e_sᵀ)ᵀ + r·K·Kᵀ, expanded for a scalar channel:
        // P − K·P_sᵀ − P_s·Kᵀ + (P_ss + r)·K·Kᵀ, in O(n²) and symmetric term by term.
        for j in 0..12 {
            for i in 0..12 {
                p[(i, j)] +=
                    innovation_var * gain[i] * gain[j] - gain[i] * column[j] - column[i] * gain[j];
            }
        }
    }
}

/// P' = P + G·P + (G·P)ᵀ + Q_d with G = Φ − I: ΦPΦᵀ + Q_d without its O(Δt²) term G·P·Gᵀ, one
/// matrix product instead of two (the covariance integrated by Euler at the plant rate, with the
/// second-order Φ; |λΔt| < 0.1 for the Kaxan, far inside its stability bound).
fn propagate_covariance(p: &Covariance, phi: &Covariance, process: &Covariance) -> Covariance {
    let gp = (phi - Covariance::identity()) * p;
    p + gp + gp.transpose() + process
}

fn symmetrise(p: &mut Covariance) {
    *p = (*p + p.transpose()) * 0.5;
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
