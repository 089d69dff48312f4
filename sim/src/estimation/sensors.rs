//! Sensors of a small ROV: depth (pressure), AHRS (roll, pitch, yaw), gyro (p, q, r), DVL (u, v, w)
//! and USBL (x, y, z). Each samples the true plant state on the simulation clock at its own rate,
//! adds a constant bias, a bias random walk and white noise, may drop a sample, and delivers it late
//! by its latency. Defaults are from datasheets of small-ROV-class instruments (docs/MODEL.md).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::math::wrap_angle_in_range;
use crate::plant::dynamics::State;
use crate::random::{RandomStream, sensor_stream};

/// Most sensors in one scenario.
pub const MAX_SENSORS: usize = 32;
/// Longest accepted latency (s).
pub const MAX_LATENCY_S: f64 = 5.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorKind {
    /// Pressure depth sensor: z.
    Depth,
    /// Attitude and heading reference system: φ, θ, ψ.
    Ahrs,
    /// Rate gyro: p, q, r.
    Gyro,
    /// Doppler velocity log: body velocity over ground u, v, w.
    Dvl,
    /// Ultra-short baseline acoustic positioning: x, y, z.
    Usbl,
}

impl SensorKind {
    /// The plant-state indices (η, ν order of eq. (1)) the sensor measures.
    pub fn state_indices(self) -> &'static [usize] {
        match self {
            SensorKind::Depth => &[2],
            SensorKind::Ahrs => &[3, 4, 5],
            SensorKind::Gyro => &[9, 10, 11],
            SensorKind::Dvl => &[6, 7, 8],
            SensorKind::Usbl => &[0, 1, 2],
        }
    }

    pub fn channels(self) -> usize {
        self.state_indices().len()
    }

    /// Whether channel `i` is an angle (innovations are wrapped).
    pub fn is_angle(self, _channel: usize) -> bool {
        self == SensorKind::Ahrs
    }

    fn code(self) -> u64 {
        self as u64
    }
}

/// A window (s) in which a sensor delivers nothing (e.g. a USBL losing its acoustic link).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outage {
    pub start_s: f64,
    pub duration_s: f64,
}

/// One sensor of the scenario's `sensors` list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub kind: SensorKind,
    /// Sample rate (Hz); 1/(rate·step) must be a whole number of plant steps.
    pub rate_hz: f64,
    /// Delay from sampling to delivery (s), a whole number of plant steps.
    pub latency_s: f64,
    /// White-noise standard deviation per channel (m, rad, m/s or rad/s).
    pub noise_std: Vec<f64>,
    /// Constant bias per channel.
    pub bias: Vec<f64>,
    /// Bias random walk per channel (unit/√s): the bias drifts by N(0, σ²·Δt) per sample.
    pub bias_random_walk: Vec<f64>,
    /// Probability that a sample is lost.
    pub dropout_probability: f64,
    /// Windows without any sample.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outages: Vec<Outage>,
}

impl SensorSpec {
    /// The default instrument of a kind (sources in docs/MODEL.md, "Sensors").
    pub fn default_for(kind: SensorKind) -> Self {
        let (rate_hz, latency_s, noise, walk, dropout) = match kind {
            // Blue Robotics Bar30 (TE MS5837-30BA): 0.2 mbar resolution ≈ 2 mm of water; 1 cm σ.
            SensorKind::Depth => (10.0, 0.0, vec![0.01], vec![0.0], 0.0),
            // VectorNav VN-100: 0.5° RMS roll/pitch, 2.0° RMS magnetic heading.
            SensorKind::Ahrs => (
                50.0,
                0.0,
                vec![
                    0.5_f64.to_radians(),
                    0.5_f64.to_radians(),
                    2.0_f64.to_radians(),
                ],
                vec![0.0; 3],
                0.0,
            ),
            // VN-100 gyro: 0.0035 °/s/√Hz noise density over a 25 Hz band; 10 °/h bias stability.
            SensorKind::Gyro => (
                50.0,
                0.0,
                vec![(0.0035_f64 * 5.0).to_radians(); 3],
                vec![1.0e-5; 3],
                0.0,
            ),
            // Water Linked DVL A50: 4-15 Hz, ±1.01 % long-term accuracy; bottom-lock losses.
            SensorKind::Dvl => (5.0, 0.0, vec![0.01; 3], vec![0.0; 3], 0.02),
            // Water Linked Underwater GPS G2 class USBL: ~1 % of a 10 m slant range, fixes late.
            SensorKind::Usbl => (2.0, 0.2, vec![0.1; 3], vec![0.0; 3], 0.05),
        };
        Self {
            kind,
            rate_hz,
            latency_s,
            noise_std: noise,
            bias: vec![0.0; kind.channels()],
            bias_random_walk: walk,
            dropout_probability: dropout,
            outages: Vec::new(),
        }
    }

    /// The realistic suite of the `paper-noise` preset: one of each kind.
    pub fn suite() -> Vec<Self> {
        use SensorKind::*;
        [Depth, Ahrs, Gyro, Dvl, Usbl]
            .into_iter()
            .map(Self::default_for)
            .collect()
    }

    pub fn validate(&self, step_s: f64, duration_s: f64) -> Result<(), SpecError> {
        let n = self.kind.channels();
        check::positive("rate_hz", self.rate_hz)?;
        let period = 1.0 / (self.rate_hz * step_s);
        if !(period >= 1.0 - 1e-9) || (period - period.round()).abs() > 1e-6 {
            return Err(SpecError::new(
                "rate_hz",
                "1/(rate_hz·simulation.step_s) must be a whole number of plant steps (at least 1)",
            ));
        }
        check::in_range("latency_s", self.latency_s, 0.0, MAX_LATENCY_S)?;
        let delay = self.latency_s / step_s;
        if (delay - delay.round()).abs() > 1e-6 {
            return Err(SpecError::new(
                "latency_s",
                "must be a whole multiple of simulation.step_s",
            ));
        }
        for (name, values) in [
            ("noise_std", &self.noise_std),
            ("bias", &self.bias),
            ("bias_random_walk", &self.bias_random_walk),
        ] {
            if values.len() != n {
                return Err(SpecError::new(
                    name,
                    format!("must have {n} entries for a {:?} sensor", self.kind),
                ));
            }
            check::all_finite(name, values)?;
        }
        check::all_non_negative("noise_std", &self.noise_std)?;
        check::all_non_negative("bias_random_walk", &self.bias_random_walk)?;
        check::in_range("dropout_probability", self.dropout_probability, 0.0, 1.0)?;
        if self.outages.len() > 100 {
            return Err(SpecError::new("outages", "at most 100 outages"));
        }
        for (i, o) in self.outages.iter().enumerate() {
            check::in_range(&format!("outages[{i}].start_s"), o.start_s, 0.0, duration_s)?;
            check::positive(&format!("outages[{i}].duration_s"), o.duration_s)?;
        }
        Ok(())
    }
}

/// Validate a `sensors` list; errors name `sensors[i].field`.
pub fn validate_sensors(
    sensors: &[SensorSpec],
    step_s: f64,
    duration_s: f64,
) -> Result<(), SpecError> {
    if sensors.len() > MAX_SENSORS {
        return Err(SpecError::new(
            "sensors",
            format!("at most {MAX_SENSORS} sensors"),
        ));
    }
    for (i, s) in sensors.iter().enumerate() {
        s.validate(step_s, duration_s)
            .map_err(|e| e.within(&format!("sensors[{i}]")))?;
    }
    Ok(())
}

/// One delivered sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub kind: SensorKind,
    /// Index of the sensor in the scenario's list.
    pub sensor: usize,
    /// Plant step at which it was sampled (it is delivered `latency` later).
    pub sampled_step: usize,
    pub values: [f64; 3],
    /// White-noise σ per channel (what an estimator should assume).
    pub noise_std: [f64; 3],
}

impl Measurement {
    pub fn channels(&self) -> usize {
        self.kind.channels()
    }
}

/// A running sensor: its random stream, its drifting bias and the samples in flight.
#[derive(Debug, Clone)]
pub struct Sensor {
    pub spec: SensorSpec,
    index: usize,
    stream: RandomStream,
    period_steps: usize,
    delay_steps: usize,
    step_s: f64,
    walk: [f64; 3],
    in_flight: VecDeque<(usize, Measurement)>,
}

impl Sensor {
    /// The `index`-th sensor of the list, the `occurrence`-th of its kind: its stream depends on
    /// (seed, kind, occurrence) only.
    pub fn new(spec: &SensorSpec, index: usize, occurrence: usize, seed: u64, step_s: f64) -> Self {
        Self {
            spec: spec.clone(),
            index,
            stream: RandomStream::new(seed, sensor_stream(spec.kind.code(), occurrence as u64)),
            period_steps: (1.0 / (spec.rate_hz * step_s)).round().max(1.0) as usize,
            delay_steps: (spec.latency_s / step_s).round() as usize,
            step_s,
            walk: [0.0; 3],
            in_flight: VecDeque::new(),
        }
    }

    /// Build every sensor of a list, counting occurrences per kind.
    pub fn build_all(specs: &[SensorSpec], seed: u64, step_s: f64) -> Vec<Sensor> {
        specs
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let occurrence = specs[..i].iter().filter(|o| o.kind == s.kind).count();
                Sensor::new(s, i, occurrence, seed, step_s)
            })
            .collect()
    }

    /// Sample the true state at plant step `k` if a sample is due. Every due sample consumes the
    /// same draws (walk, dropout, noise) whether or not it is lost, so streams stay aligned.
    pub fn sample(&mut self, k: usize, truth: &State) {
        if !k.is_multiple_of(self.period_steps) {
            return;
        }
        let kind = self.spec.kind;
        let n = kind.channels();
        let dt = self.period_steps as f64 * self.step_s;
        if k > 0 {
            for i in 0..n {
                self.walk[i] += self.spec.bias_random_walk[i] * dt.sqrt() * self.stream.normal();
            }
        }
        let lost = self.stream.uniform() < self.spec.dropout_probability;
        let mut values = [0.0; 3];
        let mut noise_std = [0.0; 3];
        for (i, &s) in kind.state_indices().iter().enumerate() {
            let noise = self.spec.noise_std[i] * self.stream.normal();
            values[i] = truth[s] + self.spec.bias[i] + self.walk[i] + noise;
            if kind.is_angle(i) {
                values[i] = wrap_angle_in_range(values[i]);
            }
            noise_std[i] = self.spec.noise_std[i];
        }
        let time = k as f64 * self.step_s;
        let in_outage = self
            .spec
            .outages
            .iter()
            .any(|o| time >= o.start_s && time < o.start_s + o.duration_s);
        if lost || in_outage {
            return;
        }
        let m = Measurement {
            kind,
            sensor: self.index,
            sampled_step: k,
            values,
            noise_std,
        };
        self.in_flight.push_back((k + self.delay_steps, m));
    }

    /// Samples whose delivery step has come by step `k`, oldest first.
    pub fn deliver(&mut self, k: usize, out: &mut Vec<Measurement>) {
        while let Some((due, m)) = self.in_flight.front() {
            if *due > k {
                break;
            }
            out.push(*m);
            self.in_flight.pop_front();
        }
    }

    /// The current drifting part of the bias.
    pub fn bias_walk(&self) -> [f64; 3] {
        self.walk
    }

    pub fn delay_steps(&self) -> usize {
        self.delay_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::wrap_angle;

    const Z: f64 = 3.29; // two-sided 99.9 % normal quantile

    fn truth() -> State {
        State::from_fn(|i, _| 0.05 * i as f64 - 0.2)
    }

    /// n samples of one sensor sampling at every plant step.
    fn samples(spec: &SensorSpec, seed: u64, n: usize) -> Vec<Measurement> {
        let step = 1.0 / spec.rate_hz;
        let mut sensor = Sensor::new(spec, 0, 0, seed, step);
        let x = truth();
        let mut out = Vec::with_capacity(n);
        for k in 0..n + sensor.delay_steps() {
            sensor.sample(k, &x);
            sensor.deliver(k, &mut out);
        }
        out
    }

    #[test]
    fn every_kind_has_its_configured_mean_and_variance() {
        let n = 100_000;
        for (code, kind) in [
            SensorKind::Depth,
            SensorKind::Ahrs,
            SensorKind::Gyro,
            SensorKind::Dvl,
            SensorKind::Usbl,
        ]
        .into_iter()
        .enumerate()
        {
            let mut spec = SensorSpec::default_for(kind);
            spec.dropout_probability = 0.0;
            spec.bias_random_walk = vec![0.0; kind.channels()];
            spec.bias = (0..kind.channels())
                .map(|i| 0.01 * (i + 1) as f64)
                .collect();
            let got = samples(&spec, 11 + code as u64, n);
            assert_eq!(got.len(), n, "{kind:?}");
            for (c, &s) in kind.state_indices().iter().enumerate() {
                let errors: Vec<f64> = got
                    .iter()
                    .map(|m| wrap_angle(m.values[c] - truth()[s]) - spec.bias[c])
                    .collect();
                let mean = errors.iter().sum::<f64>() / n as f64;
                let var = errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
                let sigma = spec.noise_std[c];
                assert!(
                    mean.abs() < Z * sigma / (n as f64).sqrt(),
                    "{kind:?} {c}: mean {mean}"
                );
                let var_bound = Z * sigma * sigma * (2.0 / (n - 1) as f64).sqrt();
                assert!(
                    (var - sigma * sigma).abs() < var_bound,
                    "{kind:?} {c}: var {var}"
                );
            }
        }
    }

    #[test]
    fn the_bias_random_walk_variance_grows_linearly_in_time() {
        let mut spec = SensorSpec::default_for(SensorKind::Depth);
        spec.noise_std = vec![0.0];
        spec.bias_random_walk = vec![0.2];
        let (step, runs, steps) = (0.1, 4000, 200);
        let checkpoints = [50, 100, 200];
        let mut sums = [0.0; 3];
        for seed in 0..runs {
            let mut sensor = Sensor::new(&spec, 0, 0, seed, step);
            for k in 0..=steps {
                sensor.sample(k, &truth());
                if let Some(j) = checkpoints.iter().position(|&c| c == k) {
                    sums[j] += sensor.bias_walk()[0].powi(2);
                }
            }
        }
        for (j, &c) in checkpoints.iter().enumerate() {
            let expected = 0.04 * c as f64 * step;
            let var = sums[j] / runs as f64;
            // Mean of `runs` squared normals: relative std √(2/runs).
            let bound = Z * expected * (2.0 / runs as f64).sqrt();
            assert!(
                (var - expected).abs() < bound,
                "t = {}: {var} vs {expected}",
                c as f64 * step
            );
        }
    }

    #[test]
    fn the_dropout_fraction_is_as_configured() {
        let mut spec = SensorSpec::default_for(SensorKind::Dvl);
        spec.dropout_probability = 0.3;
        let n = 100_000;
        let got = samples(&spec, 5, n).len();
        let lost = 1.0 - got as f64 / n as f64;
        let bound = Z * (0.3 * 0.7 / n as f64).sqrt();
        assert!((lost - 0.3).abs() < bound, "{lost}");
    }

    #[test]
    fn samples_come_at_the_rate_and_late_by_the_latency() {
        let spec = SensorSpec::default_for(SensorKind::Usbl); // 2 Hz, 0.2 s
        let mut spec = spec;
        spec.dropout_probability = 0.0;
        let mut sensor = Sensor::new(&spec, 0, 0, 1, 0.01);
        let mut out = Vec::new();
        let mut delivered_at = Vec::new();
        for k in 0..=200 {
            sensor.sample(k, &truth());
            let before = out.len();
            sensor.deliver(k, &mut out);
            if out.len() > before {
                delivered_at.push(k);
            }
        }
        assert_eq!(delivered_at, vec![20, 70, 120, 170]);
        assert_eq!(out[1].sampled_step, 50);
    }

    #[test]
    fn a_sensor_keeps_its_stream_when_another_kind_is_added() {
        let depth = SensorSpec::default_for(SensorKind::Depth);
        let alone = Sensor::build_all(std::slice::from_ref(&depth), 9, 0.01);
        let both = Sensor::build_all(&[SensorSpec::default_for(SensorKind::Dvl), depth], 9, 0.01);
        let run = |mut s: Sensor| {
            let mut out = Vec::new();
            for k in 0..1000 {
                s.sample(k, &truth());
                s.deliver(k, &mut out);
            }
            out.iter()
                .map(|m| m.values[0].to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(run(alone[0].clone()), run(both[1].clone()));
    }

    #[test]
    fn outages_and_bad_fields_are_rejected_by_name() {
        let mut spec = SensorSpec::default_for(SensorKind::Ahrs);
        spec.noise_std = vec![0.1];
        let e = validate_sensors(&[spec], 0.01, 70.0).unwrap_err();
        assert_eq!(e.field, "sensors[0].noise_std");
        let mut spec = SensorSpec::default_for(SensorKind::Depth);
        spec.rate_hz = 30.0;
        assert_eq!(
            validate_sensors(&[spec], 0.01, 70.0).unwrap_err().field,
            "sensors[0].rate_hz"
        );
        let mut spec = SensorSpec::default_for(SensorKind::Depth);
        spec.latency_s = 0.005;
        assert_eq!(
            validate_sensors(&[spec], 0.01, 70.0).unwrap_err().field,
            "sensors[0].latency_s"
        );
        let mut spec = SensorSpec::default_for(SensorKind::Depth);
        spec.dropout_probability = f64::NAN;
        assert_eq!(
            validate_sensors(&[spec], 0.01, 70.0).unwrap_err().field,
            "sensors[0].dropout_probability"
        );
    }
}
