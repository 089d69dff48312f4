//! Time-varying ocean current: first-order Gauss–Markov speed and direction, after Fossen (2011),
//! Handbook of Marine Craft Hydrodynamics and Motion Control, Section 8.3 ("Ocean currents"):
//! V̇_c + μ·V_c = w with white w, bounded by V_min ≤ V_c ≤ V_max; the direction likewise. The
//! current enters the plant through the relative velocity of eq. (4), held over each RK4 step
//! (eq. (4) assumes a steady current: the current's own acceleration is neglected, as Fossen does
//! for slowly varying currents).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};
use crate::random::{CURRENT_STREAM, RandomStream};

/// `environment.current`: the time-varying part added to `environment.current_m_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum CurrentModel {
    /// Only the steady `current_m_s` (the paper).
    #[default]
    Steady,
    /// Horizontal current of Gauss–Markov speed and direction.
    GaussMarkov(GaussMarkovCurrent),
}

impl CurrentModel {
    pub fn is_steady(&self) -> bool {
        matches!(self, CurrentModel::Steady)
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        match self {
            CurrentModel::Steady => Ok(()),
            CurrentModel::GaussMarkov(g) => g.validate(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaussMarkovCurrent {
    /// Mean speed (m/s), the process's attractor.
    pub mean_speed_m_s: f64,
    /// Stationary standard deviation of the speed (m/s).
    pub speed_std_m_s: f64,
    /// Correlation time 1/μ of the speed (s).
    pub speed_time_constant_s: f64,
    /// Bounds [V_min, V_max] (m/s) the speed is clipped to.
    pub speed_bounds_m_s: [f64; 2],
    /// Mean direction the current flows towards (rad from North, clockwise).
    pub mean_direction_rad: f64,
    /// Stationary standard deviation of the direction (rad).
    pub direction_std_rad: f64,
    /// Correlation time of the direction (s).
    pub direction_time_constant_s: f64,
    /// Largest deviation of the direction from its mean (rad).
    pub max_direction_deviation_rad: f64,
}

impl GaussMarkovCurrent {
    /// A slow, weak tidal-scale current: 0.2 ± 0.05 m/s, 60 s correlation, direction ±0.2 rad.
    pub fn example() -> Self {
        Self {
            mean_speed_m_s: 0.2,
            speed_std_m_s: 0.05,
            speed_time_constant_s: 60.0,
            speed_bounds_m_s: [0.0, 0.5],
            mean_direction_rad: 0.0,
            direction_std_rad: 0.2,
            direction_time_constant_s: 120.0,
            max_direction_deviation_rad: 0.6,
        }
    }

    pub fn validate(&self) -> Result<(), SpecError> {
        check::in_range("mean_speed_m_s", self.mean_speed_m_s, 0.0, 10.0)?;
        check::in_range("speed_std_m_s", self.speed_std_m_s, 0.0, 10.0)?;
        check::in_range(
            "speed_time_constant_s",
            self.speed_time_constant_s,
            1e-3,
            1e6,
        )?;
        let [lo, hi] = self.speed_bounds_m_s;
        check::in_range("speed_bounds_m_s[0]", lo, 0.0, 10.0)?;
        check::in_range("speed_bounds_m_s[1]", hi, 0.0, 10.0)?;
        if !(lo <= self.mean_speed_m_s && self.mean_speed_m_s <= hi) {
            return Err(SpecError::new(
                "speed_bounds_m_s",
                "must contain mean_speed_m_s (min ≤ mean ≤ max)",
            ));
        }
        check::in_range("mean_direction_rad", self.mean_direction_rad, -10.0, 10.0)?;
        check::in_range("direction_std_rad", self.direction_std_rad, 0.0, 10.0)?;
        check::in_range(
            "direction_time_constant_s",
            self.direction_time_constant_s,
            1e-3,
            1e6,
        )?;
        check::in_range(
            "max_direction_deviation_rad",
            self.max_direction_deviation_rad,
            0.0,
            10.0,
        )
    }
}

/// One first-order Gauss–Markov process, discretised exactly: x' = m + a·(x − m) + σ√(1 − a²)·n,
/// a = e^(−Δt/T), so its stationary standard deviation is σ whatever the step.
#[derive(Debug, Clone, Copy)]
struct GaussMarkovProcess {
    mean: f64,
    decay: f64,
    innovation_std: f64,
    bounds: [f64; 2],
    value: f64,
}

impl GaussMarkovProcess {
    fn new(mean: f64, std: f64, time_constant: f64, step: f64, bounds: [f64; 2]) -> Self {
        let decay = (-step / time_constant).exp();
        Self {
            mean,
            decay,
            innovation_std: std * (1.0 - decay * decay).sqrt(),
            bounds,
            value: mean,
        }
    }

    fn advance(&mut self, n: f64) {
        let next = self.mean + self.decay * (self.value - self.mean) + self.innovation_std * n;
        self.value = next.clamp(self.bounds[0], self.bounds[1]);
    }
}

/// The running current of a scenario.
#[derive(Debug, Clone)]
pub struct CurrentProcess {
    steady: Vector3<f64>,
    varying: Option<(GaussMarkovProcess, GaussMarkovProcess, RandomStream)>,
}

impl CurrentProcess {
    pub fn new(steady: [f64; 3], model: &CurrentModel, seed: u64, step_s: f64) -> Self {
        let varying = match model {
            CurrentModel::Steady => None,
            CurrentModel::GaussMarkov(g) => {
                let speed = GaussMarkovProcess::new(
                    g.mean_speed_m_s,
                    g.speed_std_m_s,
                    g.speed_time_constant_s,
                    step_s,
                    g.speed_bounds_m_s,
                );
                let d = g.max_direction_deviation_rad;
                let direction = GaussMarkovProcess::new(
                    g.mean_direction_rad,
                    g.direction_std_rad,
                    g.direction_time_constant_s,
                    step_s,
                    [g.mean_direction_rad - d, g.mean_direction_rad + d],
                );
                Some((speed, direction, RandomStream::new(seed, CURRENT_STREAM)))
            }
        };
        Self {
            steady: Vector3::from(steady),
            varying,
        }
    }

    /// η̇_c (m/s, inertial NED) over the coming step.
    pub fn velocity(&self) -> Vector3<f64> {
        match &self.varying {
            None => self.steady,
            Some((speed, direction, _)) => {
                let (s, c) = direction.value.sin_cos();
                self.steady + Vector3::new(speed.value * c, speed.value * s, 0.0)
            }
        }
    }

    pub fn speed(&self) -> Option<f64> {
        self.varying.as_ref().map(|v| v.0.value)
    }

    /// Advance by one plant step.
    pub fn advance(&mut self) {
        if let Some((speed, direction, stream)) = &mut self.varying {
            let (a, b) = (stream.normal(), stream.normal());
            speed.advance(a);
            direction.advance(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stationary_speed_variance_matches_the_analytic_value() {
        let mut g = GaussMarkovCurrent::example();
        g.speed_bounds_m_s = [0.0, 10.0]; // bounds far away: the unclipped process
        g.speed_time_constant_s = 5.0;
        let dt = 0.01;
        let mut c = CurrentProcess::new([0.0; 3], &CurrentModel::GaussMarkov(g), 3, dt);
        // Burn in 10 time constants, then 2000 time constants (≈ 1000 independent samples).
        for _ in 0..5000 {
            c.advance();
        }
        let n = 1_000_000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for _ in 0..n {
            c.advance();
            let v = c.speed().unwrap() - g.mean_speed_m_s;
            sum += v;
            sum2 += v * v;
        }
        let var = sum2 / n as f64 - (sum / n as f64).powi(2);
        let expected = g.speed_std_m_s.powi(2);
        // An AR(1) with a ≈ 1 − Δt/T: the variance estimate's relative std is ≈ √(2T/(nΔt)) = 0.032.
        let rel_std = (2.0 * g.speed_time_constant_s / (n as f64 * dt)).sqrt();
        assert!(
            (var - expected).abs() < 3.29 * rel_std * expected,
            "{var} vs {expected}"
        );
    }

    #[test]
    fn the_current_stays_inside_its_bounds() {
        let mut g = GaussMarkovCurrent::example();
        g.speed_std_m_s = 1.0;
        g.speed_bounds_m_s = [0.1, 0.3];
        let mut c = CurrentProcess::new([0.0; 3], &CurrentModel::GaussMarkov(g), 4, 0.01);
        for _ in 0..100_000 {
            c.advance();
            let v = c.velocity();
            let speed = v.norm();
            assert!((0.1 - 1e-12..=0.3 + 1e-12).contains(&speed), "{speed}");
            assert!(v[1].atan2(v[0]).abs() <= g.max_direction_deviation_rad + 1e-12);
        }
    }

    #[test]
    fn a_steady_current_never_changes() {
        let mut c = CurrentProcess::new([0.1, 0.0, 0.0], &CurrentModel::Steady, 4, 0.01);
        c.advance();
        assert_eq!(c.velocity(), Vector3::new(0.1, 0.0, 0.0));
    }
}
