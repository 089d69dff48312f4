//! Piecewise polynomials in normalised time: what every built reference is, sampled by a binary
//! search and Horner sums.

use nalgebra::Vector4;

use super::{Reference, ReferenceSample};

/// A minimum-snap trajectory: 7th-order segments.
pub type MinimumSnapTrajectory = PiecewisePolynomial<8>;

/// A piecewise polynomial over {x, y, z, ψ} with `COEFFICIENTS` coefficients per segment, held
/// constant before the first knot and after the last.
#[derive(Debug, Clone, PartialEq)]
pub struct PiecewisePolynomial<const COEFFICIENTS: usize> {
    /// Knot times t₀ < … < tₙ (s).
    pub(super) knots: Vec<f64>,
    /// 1/(tᵢ₊₁ − tᵢ) (1/s).
    pub(super) inverse_durations: Vec<f64>,
    /// Coefficients of each segment in τ = (t − tᵢ)/(tᵢ₊₁ − tᵢ), lowest order first.
    pub(super) segments: Vec<[Vector4<f64>; COEFFICIENTS]>,
    /// The value held after the last knot, exactly as given.
    pub(super) final_position: Vector4<f64>,
}

impl<const COEFFICIENTS: usize> PiecewisePolynomial<COEFFICIENTS> {
    /// `segments[i]` spans `knots[i]..knots[i + 1]`; `final_position` is held from the last knot
    /// on (the last segment's value at τ = 1, given exactly rather than summed in floating point).
    /// `Err` holds the index of a segment whose value, velocity or acceleration is not finite.
    pub(super) fn new(
        knots: Vec<f64>,
        segments: Vec<[Vector4<f64>; COEFFICIENTS]>,
        final_position: Vector4<f64>,
    ) -> Result<Self, usize> {
        debug_assert_eq!(knots.len(), segments.len() + 1);
        let inverse_durations: Vec<f64> = knots
            .windows(2)
            .map(|pair| 1.0 / (pair[1] - pair[0]))
            .collect();
        // Σ_k k^(r)|c_k|/T^r bounds the r-th derivative over the segment.
        for (i, coefficients) in segments.iter().enumerate() {
            let inverse = inverse_durations[i];
            for order in 0..3 {
                let mut bound = 0.0;
                for (k, c) in coefficients.iter().enumerate().skip(order) {
                    bound += falling_factorial(k, order) * c.abs().sum();
                }
                if !(bound * inverse.powi(order as i32)).is_finite() || !inverse.is_finite() {
                    return Err(i);
                }
            }
        }
        if segments.is_empty() {
            return Err(0);
        }
        Ok(Self {
            knots,
            inverse_durations,
            segments,
            final_position,
        })
    }

    /// Knot (waypoint or sample) times (s).
    pub fn knot_times(&self) -> &[f64] {
        &self.knots
    }

    /// The segment containing `time` (the one starting at a knot that is hit exactly) and τ;
    /// `None` before the first knot (or for NaN) and from the last knot on.
    fn locate(&self, time: f64) -> Option<(usize, f64)> {
        let first = self.knots[0];
        let last = self.knots[self.knots.len() - 1];
        if !(time >= first) || time >= last {
            return None;
        }
        let segment = self.knots.partition_point(|&knot| knot <= time) - 1;
        Some((
            segment,
            (time - self.knots[segment]) * self.inverse_durations[segment],
        ))
    }

    /// [`Self::locate`], trying segment `hint` first (and setting it to the segment found).
    fn locate_near(&self, time: f64, hint: &mut usize) -> Option<(usize, f64)> {
        let segment = *hint;
        if segment + 1 < self.knots.len()
            && self.knots[segment] <= time
            && time < self.knots[segment + 1]
        {
            // The one segment `locate`'s search would find: knots[segment] ≤ time < knots[segment + 1].
            return Some((
                segment,
                (time - self.knots[segment]) * self.inverse_durations[segment],
            ));
        }
        let found = self.locate(time);
        if let Some((segment, _)) = found {
            *hint = segment;
        }
        found
    }

    /// The `order`-th time derivative at `time` (order 0 is the position). Derivatives above the
    /// second are not checked for overflow in `build`, so may be ∞ for extreme specs.
    pub fn derivative(&self, time: f64, order: usize) -> Vector4<f64> {
        match self.locate(time) {
            Some((segment, tau)) => self.segment_derivative(segment, tau, order),
            None if order > 0 => Vector4::zeros(),
            None if time >= self.knots[self.knots.len() - 1] => self.final_position,
            None => self.segments[0][0],
        }
    }

    /// d^order/dt^order of segment `segment` at τ (Horner).
    pub(super) fn segment_derivative(
        &self,
        segment: usize,
        tau: f64,
        order: usize,
    ) -> Vector4<f64> {
        let coefficients = &self.segments[segment];
        let mut sum = Vector4::zeros();
        for k in (order..COEFFICIENTS).rev() {
            sum = sum * tau + coefficients[k] * falling_factorial(k, order);
        }
        sum * self.inverse_durations[segment].powi(order as i32)
    }
}

/// k!/(k − r)!.
fn falling_factorial(k: usize, r: usize) -> f64 {
    (0..r).map(|i| (k - i) as f64).product()
}

impl<const COEFFICIENTS: usize> Reference for PiecewisePolynomial<COEFFICIENTS> {
    fn sample(&self, time: f64) -> ReferenceSample {
        self.sample_at(time, self.locate(time))
    }

    fn sample_near(&self, time: f64, hint: &mut usize) -> ReferenceSample {
        self.sample_at(time, self.locate_near(time, hint))
    }
}

impl<const COEFFICIENTS: usize> PiecewisePolynomial<COEFFICIENTS> {
    /// The sample at `time`, located (segment and τ) or outside the knots.
    fn sample_at(&self, time: f64, located: Option<(usize, f64)>) -> ReferenceSample {
        let Some((segment, tau)) = located else {
            return ReferenceSample {
                position: self.derivative(time, 0),
                ..ReferenceSample::default()
            };
        };
        let coefficients = &self.segments[segment];
        let inverse = self.inverse_durations[segment];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX, checked just above.
            return unsafe { horner_avx(coefficients, tau, inverse) };
        }
        horner(coefficients, tau, inverse)
    }
}

/// [`horner`] compiled for AVX: an axis quadruple is one register, the same operations in the same
/// order (no fused multiply-add), so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
pub(super) fn horner_avx<const COEFFICIENTS: usize>(
    coefficients: &[Vector4<f64>; COEFFICIENTS],
    tau: f64,
    inverse: f64,
) -> ReferenceSample {
    horner(coefficients, tau, inverse)
}

/// q, q′ and q″ of one segment at τ (`inverse` = 1/duration): Horner for q, q′ and q″/2 together.
#[inline(always)]
pub(super) fn horner<const COEFFICIENTS: usize>(
    coefficients: &[Vector4<f64>; COEFFICIENTS],
    tau: f64,
    inverse: f64,
) -> ReferenceSample {
    {
        let mut position = coefficients[COEFFICIENTS - 1];
        let mut velocity = Vector4::zeros();
        let mut half_acceleration = Vector4::zeros();
        for c in coefficients[..COEFFICIENTS - 1].iter().rev() {
            half_acceleration = half_acceleration * tau + velocity;
            velocity = velocity * tau + position;
            position = position * tau + c;
        }
        ReferenceSample {
            position,
            velocity: velocity * inverse,
            acceleration: half_acceleration * (2.0 * inverse * inverse),
        }
    }
}
