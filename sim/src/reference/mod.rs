//! Reference trajectories η_t(t) over {x, y, z, ψ} (eq. (20)): minimum-snap through timed
//! waypoints, as the paper's Section 4.3 uses, and user-given sampled references.
//!
//! Every trajectory is a piecewise polynomial in normalised time: on segment `i`,
//! τ = (t − tᵢ)/(tᵢ₊₁ − tᵢ) ∈ [0, 1] and each axis is `Σ c_k τ^k`. Keeping the coefficients in τ
//! rather than in t keeps them of the size of the positions whatever the segment durations, and
//! makes a rest-to-rest move the same integer polynomial whatever its length. Everything is
//! computed in [`TrajectorySpec::build`]; [`Reference::sample`] is a binary search and three
//! Horner sums, with no allocation.
//!
//! ψ is treated as a real number like the positions: give unwrapped angles.

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};

mod minimum_snap;
mod piecewise;
mod sampled;
#[cfg(test)]
mod tests;

pub use piecewise::{MinimumSnapTrajectory, PiecewisePolynomial};

/// The reference at one instant over {x, y, z, ψ} (m, rad) with its first two derivatives.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReferenceSample {
    pub position: Vector4<f64>,
    pub velocity: Vector4<f64>,
    pub acceleration: Vector4<f64>,
}

/// A reference trajectory η_t(t), eq. (20).
pub trait Reference: Send + Sync {
    fn sample(&self, time: f64) -> ReferenceSample;

    /// [`Self::sample`] given where the previous sample was found (`hint`, updated): a run samples
    /// times in order, so a piecewise reference mostly finds `time` in the same piece without a
    /// search. The same value as `sample(time)` whatever the hint.
    fn sample_near(&self, time: f64, hint: &mut usize) -> ReferenceSample {
        let _ = hint;
        self.sample(time)
    }
}

/// Most waypoints a minimum-snap spec may have.
pub const MAX_WAYPOINTS: usize = 1000;
/// Most samples a sampled spec may have.
pub const MAX_SAMPLES: usize = 100_000;
/// Largest |position| (m or rad) and |velocity| (m/s or rad/s) a spec may give.
pub const MAX_ABS_VALUE: f64 = 10_000.0;
/// Largest estimated condition number of the (equilibrated) minimum-snap system that
/// [`MinimumSnapSpec::build`] accepts. Beyond it the free derivatives would carry fewer than
/// about four correct digits (κ·ε ≈ 1e12 · 2.2e-16), so the spec is rejected instead.
pub const MAX_CONDITION_NUMBER: f64 = 1e12;

/// A trajectory as the scenario JSON gives it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum TrajectorySpec {
    /// `{"type": "minimum_snap", "waypoints": [...]}`
    MinimumSnap(MinimumSnapSpec),
    /// `{"type": "sampled", "interpolation": "linear" | "cubic", "samples": [...]}`
    Sampled(SampledSpec),
}

/// General minimum snap through timed waypoints (Mellinger & Kumar, "Minimum snap trajectory
/// generation and control for quadrotors", ICRA 2011), solved per axis in the unconstrained closed
/// form of Richter, Bry & Roy ("Polynomial trajectory planning for aggressive quadrotor flight in
/// dense indoor environments", ISRR 2013).
///
/// Each segment is a 7th-order polynomial, fixed by the position, velocity, acceleration and jerk
/// at its two ends. The first and last waypoints, and every waypoint with `stop: true`, are rest
/// points: those derivatives are zero there. At the other waypoints only the position is fixed;
/// their velocity, acceleration and jerk (shared by the two segments, so continuous) are chosen
/// to minimise Σ∫ (d⁴p/dt⁴)² dt. The optimality conditions then make the 4th to 6th derivatives
/// continuous too, so the result is C⁶ through pass-through waypoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MinimumSnapSpec {
    /// At least 2 and at most [`MAX_WAYPOINTS`], in strictly increasing time.
    pub waypoints: Vec<Waypoint>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    /// Time the waypoint is reached (s); the first is ≥ 0.
    pub time_s: f64,
    /// [x, y, z, ψ] (m, rad), each within ±[`MAX_ABS_VALUE`].
    pub position: [f64; 4],
    /// Rest here (zero velocity, acceleration and jerk). Ignored for the first and last
    /// waypoints, which are always rests.
    pub stop: bool,
}

/// A reference given as timed samples, interpolated between them and held before the first and
/// after the last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampledSpec {
    pub interpolation: Interpolation,
    /// At least 2 and at most [`MAX_SAMPLES`], in strictly increasing time.
    pub samples: Vec<SamplePoint>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Straight lines between samples: velocity is the slope of the segment (taken from the
    /// segment that starts at a sample), acceleration is zero.
    Linear,
    /// Without velocities: the natural cubic spline (C², zero second derivative at the first and
    /// last sample). With a velocity at every sample: the cubic Hermite interpolant (C¹).
    Cubic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplePoint {
    /// Time of the sample (s); the first is ≥ 0.
    pub time_s: f64,
    /// [x, y, z, ψ] (m, rad), each within ±[`MAX_ABS_VALUE`].
    pub position: [f64; 4],
    /// [ẋ, ẏ, ż, ψ̇] (m/s, rad/s), for `cubic` only; given at every sample or at none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity: Option<[f64; 4]>,
}

impl TrajectorySpec {
    /// The trajectory of Section 4.3 (from the authors' published script): 70 s of rest-to-rest
    /// minimum-snap moves between the origin and [2 m, 2 m, 2 m, 1 rad], with holds in between
    /// (0–5 s hold, 5–15 s out, 15–20 hold, 20–30 back, 30–40 hold, 40–50 out, 50–55 hold, 55–65
    /// back, 65–70 hold). Each move is p₀ + (p₁ − p₀)·(35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷).
    pub fn paper() -> Self {
        let o = [0.0; 4];
        let p = [2.0, 2.0, 2.0, 1.0];
        let points = [
            (0.0, o),
            (5.0, o),
            (15.0, p),
            (20.0, p),
            (30.0, o),
            (40.0, o),
            (50.0, p),
            (55.0, p),
            (65.0, o),
            (70.0, o),
        ];
        TrajectorySpec::MinimumSnap(MinimumSnapSpec {
            waypoints: points
                .iter()
                .map(|&(t, position)| Waypoint {
                    time_s: t,
                    position,
                    stop: true,
                })
                .collect(),
        })
    }

    /// Check the rules of the variant; `field`s are relative to the trajectory object.
    pub fn validate(&self) -> Result<(), SpecError> {
        match self {
            TrajectorySpec::MinimumSnap(spec) => spec.validate(),
            TrajectorySpec::Sampled(spec) => spec.validate(),
        }
    }

    /// Validate and precompute the trajectory. Besides [`Self::validate`]'s rules this rejects
    /// specs whose numbers cannot be trusted (an ill-conditioned minimum-snap system, derivatives
    /// that overflow) rather than returning NaN or ∞ later.
    pub fn build(&self) -> Result<Box<dyn Reference>, SpecError> {
        match self {
            TrajectorySpec::MinimumSnap(spec) => Ok(Box::new(spec.build()?)),
            TrajectorySpec::Sampled(spec) => spec.build(),
        }
    }
}

/// Rules shared by waypoints and samples: finite times, strictly increasing, the first ≥ 0;
/// bounded finite positions.
pub(super) fn validate_timed_points<'a>(
    list: &str,
    most: usize,
    points: impl ExactSizeIterator<Item = (f64, &'a [f64; 4])>,
) -> Result<(), SpecError> {
    let count = points.len();
    if count < 2 {
        return Err(SpecError::new(list, "must have at least 2 entries"));
    }
    if count > most {
        return Err(SpecError::new(
            list,
            format!("must have at most {most} entries"),
        ));
    }
    let mut previous = f64::NEG_INFINITY;
    for (i, (time, position)) in points.enumerate() {
        let time_field = format!("{list}[{i}].time_s");
        if i == 0 {
            check::non_negative(&time_field, time)?;
        } else {
            check::finite(&time_field, time)?;
            if time <= previous {
                return Err(SpecError::new(
                    time_field,
                    format!("must be greater than {list}[{}].time_s", i - 1),
                ));
            }
        }
        previous = time;
        bounded_values(&format!("{list}[{i}].position"), position)?;
    }
    Ok(())
}

pub(super) fn bounded_values(field: &str, values: &[f64; 4]) -> Result<(), SpecError> {
    for (j, &value) in values.iter().enumerate() {
        check::in_range(
            &format!("{field}[{j}]"),
            value,
            -MAX_ABS_VALUE,
            MAX_ABS_VALUE,
        )?;
    }
    Ok(())
}
