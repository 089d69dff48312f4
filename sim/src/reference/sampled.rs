//! References given as timed samples: linear, natural-spline or cubic-Hermite interpolation.

use nalgebra::Vector4;

use super::piecewise::PiecewisePolynomial;
use super::{
    Interpolation, MAX_SAMPLES, Reference, SampledSpec, bounded_values, validate_timed_points,
};
use crate::error::SpecError;

impl SampledSpec {
    pub fn validate(&self) -> Result<(), SpecError> {
        validate_timed_points(
            "samples",
            MAX_SAMPLES,
            self.samples.iter().map(|s| (s.time_s, &s.position)),
        )?;
        let with_velocity = self.samples[0].velocity.is_some();
        for (i, sample) in self.samples.iter().enumerate() {
            let field = format!("samples[{i}].velocity");
            match (self.interpolation, sample.velocity) {
                (Interpolation::Linear, Some(_)) => {
                    return Err(SpecError::new(
                        field,
                        "is only used by cubic interpolation: remove it or use \"cubic\"",
                    ));
                }
                (Interpolation::Cubic, velocity) if velocity.is_some() != with_velocity => {
                    return Err(SpecError::new(
                        field,
                        "must be given for every sample or for none",
                    ));
                }
                (_, Some(velocity)) => bounded_values(&field, &velocity)?,
                (_, None) => {}
            }
        }
        Ok(())
    }

    /// Precompute the interpolant (see [`Interpolation`]).
    pub fn build(&self) -> Result<Box<dyn Reference>, SpecError> {
        self.validate()?;
        let knots: Vec<f64> = self.samples.iter().map(|s| s.time_s).collect();
        let positions: Vec<Vector4<f64>> = self
            .samples
            .iter()
            .map(|s| Vector4::from(s.position))
            .collect();
        let durations: Vec<f64> = knots.windows(2).map(|pair| pair[1] - pair[0]).collect();
        let overflow = |segment: usize| {
            SpecError::new(
                format!("samples[{}].time_s", segment + 1),
                format!(
                    "is too close to samples[{segment}].time_s: the interpolant's derivatives \
                     overflow"
                ),
            )
        };
        if let Some(segment) = durations.iter().position(|d| !(d.is_finite() && *d > 0.0)) {
            return Err(overflow(segment));
        }
        let final_position = positions[positions.len() - 1];
        let reference: Box<dyn Reference> = match self.interpolation {
            Interpolation::Linear => {
                let segments = positions.windows(2).map(|p| [p[0], p[1] - p[0]]).collect();
                Box::new(
                    PiecewisePolynomial::<2>::new(knots, segments, final_position)
                        .map_err(overflow)?,
                )
            }
            Interpolation::Cubic => {
                let segments = if self.samples[0].velocity.is_some() {
                    let velocities: Vec<Vector4<f64>> = self
                        .samples
                        .iter()
                        .map(|s| Vector4::from(s.velocity.unwrap_or_default()))
                        .collect();
                    cubic_hermite_segments(&positions, &velocities, &durations)
                } else {
                    natural_spline_segments(&positions, &durations)
                };
                Box::new(
                    PiecewisePolynomial::<4>::new(knots, segments, final_position)
                        .map_err(overflow)?,
                )
            }
        };
        Ok(reference)
    }
}

/// q(τ) = p₀ + v₀Tτ + (3Δ − 2v₀T − v₁T)τ² + (v₀T + v₁T − 2Δ)τ³, Δ = p₁ − p₀.
fn cubic_hermite_segments(
    positions: &[Vector4<f64>],
    velocities: &[Vector4<f64>],
    durations: &[f64],
) -> Vec<[Vector4<f64>; 4]> {
    durations
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let delta = positions[i + 1] - positions[i];
            let (v0, v1) = (velocities[i] * t, velocities[i + 1] * t);
            [
                positions[i],
                v0,
                delta * 3.0 - v0 * 2.0 - v1,
                v0 + v1 - delta * 2.0,
            ]
        })
        .collect()
}

/// The natural cubic spline (de Boor, "A Practical Guide to Splines", ch. IV): second derivatives
/// Mᵢ from the tridiagonal system hᵢ₋₁Mᵢ₋₁ + 2(hᵢ₋₁ + hᵢ)Mᵢ + hᵢMᵢ₊₁ = 6(Δᵢ/hᵢ − Δᵢ₋₁/hᵢ₋₁),
/// M₀ = Mₙ = 0. It is strictly diagonally dominant, so elimination without pivoting is stable.
fn natural_spline_segments(
    positions: &[Vector4<f64>],
    durations: &[f64],
) -> Vec<[Vector4<f64>; 4]> {
    let segments = durations.len();
    let slope = |i: usize| (positions[i + 1] - positions[i]) / durations[i];
    let mut second = vec![Vector4::zeros(); segments + 1];
    if segments > 1 {
        // Thomas algorithm over the interior samples 1..segments.
        let interior = segments - 1;
        let mut upper = vec![0.0; interior];
        let mut rhs = vec![Vector4::zeros(); interior];
        for row in 0..interior {
            let i = row + 1;
            let (h0, h1) = (durations[i - 1], durations[i]);
            let mut diagonal = 2.0 * (h0 + h1);
            let mut value = (slope(i) - slope(i - 1)) * 6.0;
            if row > 0 {
                diagonal -= h0 * upper[row - 1];
                value -= rhs[row - 1] * h0;
            }
            upper[row] = h1 / diagonal;
            rhs[row] = value / diagonal;
        }
        for row in (0..interior).rev() {
            let next = if row + 1 < interior {
                rhs[row + 1]
            } else {
                Vector4::zeros()
            };
            rhs[row] -= next * upper[row];
            second[row + 1] = rhs[row];
        }
    }
    (0..segments)
        .map(|i| {
            let t2 = durations[i] * durations[i];
            let (m0, m1) = (second[i], second[i + 1]);
            let delta = positions[i + 1] - positions[i];
            [
                positions[i],
                delta - (m0 * 2.0 + m1) * (t2 / 6.0),
                m0 * (t2 / 2.0),
                (m1 - m0) * (t2 / 6.0),
            ]
        })
        .collect()
}
