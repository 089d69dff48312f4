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

use std::ops::{Add, Mul, Sub};

use nalgebra::Vector4;
use serde::{Deserialize, Serialize};

use crate::error::{SpecError, check};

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
fn validate_timed_points<'a>(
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

fn bounded_values(field: &str, values: &[f64; 4]) -> Result<(), SpecError> {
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

impl MinimumSnapSpec {
    pub fn validate(&self) -> Result<(), SpecError> {
        validate_timed_points(
            "waypoints",
            MAX_WAYPOINTS,
            self.waypoints.iter().map(|w| (w.time_s, &w.position)),
        )
    }

    /// Solve for the free derivatives and precompute the segments.
    ///
    /// Richter et al.'s closed form: with the cost of one segment written as a quadratic form in
    /// its end derivatives, the total cost is `xᵀHx` over the derivatives of every waypoint; split
    /// into fixed (positions, rests) and free (velocity, acceleration, jerk at pass-through
    /// waypoints) parts, the optimum solves `H_ff x_f = −H_fp x_p`. `H` depends only on the times,
    /// so one factorisation serves all four axes. It is block tridiagonal (a waypoint couples only
    /// to its neighbours), so it is factorised as a band (half-bandwidth 5) in O(n) rather than
    /// densely in O(n³): with 1000 pass-through waypoints the dense system would be 3000 × 3000.
    pub fn build(&self) -> Result<MinimumSnapTrajectory, SpecError> {
        self.validate()?;
        let waypoints = &self.waypoints;
        let last = waypoints.len() - 1;
        let knots: Vec<f64> = waypoints.iter().map(|w| w.time_s).collect();
        let durations: Vec<f64> = knots.windows(2).map(|pair| pair[1] - pair[0]).collect();
        for (segment, &duration) in durations.iter().enumerate() {
            // Times are finite and increasing, but their difference can still overflow.
            if !(duration.is_finite() && duration > 0.0) {
                return Err(SpecError::new(
                    format!("waypoints[{}].time_s", segment + 1),
                    "must differ from the previous waypoint's time by a finite positive amount",
                ));
            }
        }

        // Derivatives 0..=3 at every waypoint; the free ones are filled in by the solve.
        let mut states: Vec<[Vector4<f64>; 4]> = waypoints
            .iter()
            .map(|w| {
                [
                    Vector4::from(w.position),
                    Vector4::zeros(),
                    Vector4::zeros(),
                    Vector4::zeros(),
                ]
            })
            .collect();
        // Index of the first of the three free derivatives of each pass-through waypoint.
        let mut first_free = vec![None; waypoints.len()];
        let mut free_count = 0;
        for (i, w) in waypoints.iter().enumerate() {
            if i != 0 && i != last && !w.stop {
                first_free[i] = Some(free_count);
                free_count += 3;
            }
        }
        let unknown = |knot: usize, order: usize| {
            if order == 0 {
                None
            } else {
                first_free[knot].map(|first| first + order - 1)
            }
        };

        if free_count > 0 {
            let gram = segment_snap_gram();
            let mut matrix = vec![[0.0; BAND + 1]; free_count];
            let mut rhs = vec![Vector4::zeros(); free_count];
            for (segment, &duration) in durations.iter().enumerate() {
                for a in 0..8 {
                    let (knot_a, order_a) = (segment + a / 4, a % 4);
                    let Some(row) = unknown(knot_a, order_a) else {
                        continue;
                    };
                    for b in 0..8 {
                        let (knot_b, order_b) = (segment + b / 4, b % 4);
                        // ∂²J/∂x_a∂x_b in physical units: x̂ = T^order · x.
                        let h = gram[a][b] * duration.powi((order_a + order_b) as i32 - 7);
                        match unknown(knot_b, order_b) {
                            Some(column) if column <= row => matrix[row][row - column] += h,
                            Some(_) => {}
                            None => rhs[row] -= states[knot_b][order_b] * h,
                        }
                    }
                }
            }
            let knot_of = |variable: usize| {
                first_free
                    .iter()
                    .position(|f| f.is_some_and(|first| (first..first + 3).contains(&variable)))
                    .unwrap_or(0)
            };
            let solution = solve_banded_spd(matrix, rhs).map_err(|failure| {
                let (variable, rule) = failure.describe();
                SpecError::new(format!("waypoints[{}].time_s", knot_of(variable)), rule)
            })?;
            for (knot, first) in first_free.iter().enumerate() {
                if let Some(first) = *first {
                    for order in 1..4 {
                        states[knot][order] = solution[first + order - 1];
                    }
                }
            }
        }

        minimum_snap_from_states(knots, &states).map_err(|segment| {
            SpecError::new(
                format!("waypoints[{}].time_s", segment + 1),
                format!(
                    "is too close to waypoints[{segment}].time_s: the trajectory's derivatives \
                     overflow"
                ),
            )
        })
    }
}

/// Segments of 7th-order polynomials from the derivatives 0..=3 at every waypoint; `Err` holds
/// the index of a segment whose derivatives overflow.
fn minimum_snap_from_states(
    knots: Vec<f64>,
    states: &[[Vector4<f64>; 4]],
) -> Result<MinimumSnapTrajectory, usize> {
    let segments = states
        .windows(2)
        .zip(knots.windows(2))
        .map(|(ends, times)| septic_hermite(ends[0], ends[1], times[1] - times[0]))
        .collect();
    let final_position = states[states.len() - 1][0];
    PiecewisePolynomial::new(knots, segments, final_position)
}

/// Coefficients in τ of the 7th-order polynomial with the given position, velocity, acceleration
/// and jerk (`[p, ṗ, p̈, p⃛]`, physical units) at τ = 0 and τ = 1, for a segment of `duration` s.
///
/// The first four coefficients follow from the start; the last four from the end through the
/// exact inverse of the end-condition matrix of τ⁴…τ⁷. A rest-to-rest move of Δ gives
/// Δ·(35, −84, 70, −20), and equal rests give an exact constant.
fn septic_hermite<V>(start: [V; 4], end: [V; 4], duration: f64) -> [V; 8]
where
    V: Copy + Add<Output = V> + Sub<Output = V> + Mul<f64, Output = V>,
{
    let (t, t2, t3) = (
        duration,
        duration * duration,
        duration * duration * duration,
    );
    let c0 = start[0];
    let c1 = start[1] * t;
    let c2 = start[2] * (t2 / 2.0);
    let c3 = start[3] * (t3 / 6.0);
    let r0 = end[0] - (c0 + c1 + c2 + c3);
    let r1 = end[1] * t - (c1 + c2 * 2.0 + c3 * 3.0);
    let r2 = end[2] * t2 - (c2 * 2.0 + c3 * 6.0);
    let r3 = end[3] * t3 - c3 * 6.0;
    let c4 = r0 * 35.0 - r1 * 15.0 + r2 * 2.5 - r3 * (1.0 / 6.0);
    let c5 = r1 * 39.0 + r3 * 0.5 - r0 * 84.0 - r2 * 7.0;
    let c6 = r0 * 70.0 - r1 * 34.0 + r2 * 6.5 - r3 * 0.5;
    let c7 = r1 * 10.0 + r3 * (1.0 / 6.0) - r0 * 20.0 - r2 * 2.0;
    [c0, c1, c2, c3, c4, c5, c6, c7]
}

/// The snap cost ∫₀¹ (d⁴q/dτ⁴)² dτ of [`septic_hermite`] with unit duration as a quadratic form
/// in its 8 end values `[p₀, v₀, a₀, j₀, p₁, v₁, a₁, j₁]`: `Bᵀ Q B` with `B` the Hermite map and
/// `Q_kl = k!/(k−4)! · l!/(l−4)! / (k + l − 7)` for k, l ≥ 4. Over a segment of duration T the
/// cost ∫ (d⁴p/dt⁴)² dt is `T⁻⁷ x̂ᵀ(BᵀQB)x̂` with x̂ the end derivatives scaled by T^order.
fn segment_snap_gram() -> [[f64; 8]; 8] {
    let falling4 = |k: usize| (k * (k - 1) * (k - 2) * (k - 3)) as f64;
    let mut hermite = [[0.0; 8]; 8]; // hermite[value][coefficient]
    for (value, row) in hermite.iter_mut().enumerate() {
        let mut ends = [[0.0; 4]; 2];
        ends[value / 4][value % 4] = 1.0;
        *row = septic_hermite(ends[0], ends[1], 1.0);
    }
    let mut gram = [[0.0; 8]; 8];
    for a in 0..8 {
        for b in 0..8 {
            let mut sum = 0.0;
            for k in 4..8 {
                for l in 4..8 {
                    let q = falling4(k) * falling4(l) / (k + l - 7) as f64;
                    sum += hermite[a][k] * q * hermite[b][l];
                }
            }
            gram[a][b] = sum;
        }
    }
    gram
}

/// Half-bandwidth of the minimum-snap system: 3 unknowns per waypoint, coupled to the next one's.
const BAND: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq)]
enum SolveFailure {
    NotFinite(usize),
    Singular(usize),
    IllConditioned { variable: usize, condition: f64 },
}

impl SolveFailure {
    /// The unknown where the failure showed (its waypoint is the one to blame) and the rule.
    fn describe(self) -> (usize, String) {
        const ADVICE: &str = "space the waypoints further apart or make them stops";
        match self {
            SolveFailure::NotFinite(variable) => (
                variable,
                format!(
                    "is so close to a neighbouring waypoint (or so far) that the minimum-snap \
                     system overflows; {ADVICE}"
                ),
            ),
            SolveFailure::Singular(variable) => (
                variable,
                format!(
                    "is so close to a neighbouring waypoint that the minimum-snap system is \
                     singular to working precision; {ADVICE}"
                ),
            ),
            SolveFailure::IllConditioned {
                variable,
                condition,
            } => (
                variable,
                format!(
                    "is so close to a neighbouring waypoint that the minimum-snap system is \
                     ill-conditioned (estimated condition number {condition:.1e} > \
                     {MAX_CONDITION_NUMBER:.0e}); {ADVICE}"
                ),
            ),
        }
    }
}

/// Solve `A x = b` for a symmetric positive-definite band matrix given by its lower band
/// (`lower[i][d] = A[i][i − d]`), four right-hand sides at once.
///
/// The matrix is first equilibrated (`D A D` with unit diagonal, which Cholesky's accuracy depends
/// on rather than on the raw scaling, van der Sluis 1969): its entries scale as T^(i+j−7) with the
/// segment durations T, so raw magnitudes say nothing. The equilibrated condition number is
/// estimated with Hager's 1-norm estimator (Higham, "Accuracy and Stability of Numerical
/// Algorithms", Alg. 15.4) and by the smallest pivot; above [`MAX_CONDITION_NUMBER`] the solve is
/// refused rather than returning digits that are noise.
fn solve_banded_spd(
    mut lower: Vec<[f64; BAND + 1]>,
    rhs: Vec<Vector4<f64>>,
) -> Result<Vec<Vector4<f64>>, SolveFailure> {
    let n = lower.len();
    for (i, row) in lower.iter().enumerate() {
        if row.iter().any(|v| !v.is_finite()) || rhs[i].iter().any(|v| !v.is_finite()) {
            return Err(SolveFailure::NotFinite(i));
        }
        if row[0] <= 0.0 {
            return Err(SolveFailure::Singular(i));
        }
    }
    let scale: Vec<f64> = lower.iter().map(|row| 1.0 / row[0].sqrt()).collect();
    if let Some(i) = scale.iter().position(|s| !s.is_finite()) {
        return Err(SolveFailure::NotFinite(i));
    }
    for i in 0..n {
        for d in 0..=BAND.min(i) {
            lower[i][d] *= scale[i] * scale[i - d];
        }
    }
    let norm1 = (0..n)
        .map(|i| {
            let left: f64 = (0..=BAND.min(i)).map(|d| lower[i][d].abs()).sum();
            let right: f64 = (1..=BAND)
                .filter(|d| i + d < n)
                .map(|d| lower[i + d][d].abs())
                .sum();
            left + right
        })
        .fold(0.0, f64::max);

    let factor = BandedCholesky::factor(lower)?;
    let (smallest_pivot, pivot_index) = factor.smallest_pivot();
    let condition = (norm1 * factor.inverse_norm1_estimate()).max(1.0 / smallest_pivot);
    if !(condition <= MAX_CONDITION_NUMBER) {
        return Err(SolveFailure::IllConditioned {
            variable: pivot_index,
            condition,
        });
    }
    let scaled_rhs: Vec<Vector4<f64>> = rhs.iter().zip(&scale).map(|(b, s)| b * *s).collect();
    let solution: Vec<Vector4<f64>> = factor
        .solve(scaled_rhs)
        .into_iter()
        .zip(&scale)
        .map(|(y, s)| y * *s)
        .collect();
    match solution
        .iter()
        .position(|x| x.iter().any(|v| !v.is_finite()))
    {
        Some(i) => Err(SolveFailure::NotFinite(i)),
        None => Ok(solution),
    }
}

/// `A = L Lᵀ` for a band matrix; `lower[i][d] = L[i][i − d]`.
struct BandedCholesky {
    lower: Vec<[f64; BAND + 1]>,
}

impl BandedCholesky {
    /// Row-by-row (Cholesky–Banachiewicz) factorisation within the band.
    fn factor(matrix: Vec<[f64; BAND + 1]>) -> Result<Self, SolveFailure> {
        let n = matrix.len();
        let mut lower = vec![[0.0; BAND + 1]; n];
        for i in 0..n {
            for d in (0..=BAND.min(i)).rev() {
                let j = i - d;
                let mut sum = matrix[i][d];
                for k in i.saturating_sub(BAND)..j {
                    sum -= lower[i][i - k] * lower[j][j - k];
                }
                if d == 0 {
                    if !sum.is_finite() {
                        return Err(SolveFailure::NotFinite(i));
                    }
                    if sum <= 0.0 {
                        return Err(SolveFailure::Singular(i));
                    }
                    lower[i][0] = sum.sqrt();
                } else {
                    lower[i][d] = sum / lower[j][0];
                }
            }
        }
        Ok(Self { lower })
    }

    /// The smallest pivot L_ii² and its row. With a unit diagonal λ_max ≥ 1 and λ_min ≤ L_ii², so
    /// its inverse bounds the 2-norm condition number from below.
    fn smallest_pivot(&self) -> (f64, usize) {
        self.lower
            .iter()
            .enumerate()
            .map(|(i, row)| (row[0] * row[0], i))
            .fold((f64::INFINITY, 0), |best, next| {
                if next.0 < best.0 { next } else { best }
            })
    }

    fn solve<V>(&self, mut x: Vec<V>) -> Vec<V>
    where
        V: Copy + Sub<Output = V> + Mul<f64, Output = V>,
    {
        let n = self.lower.len();
        for i in 0..n {
            let mut sum = x[i];
            for k in i.saturating_sub(BAND)..i {
                sum = sum - x[k] * self.lower[i][i - k];
            }
            x[i] = sum * (1.0 / self.lower[i][0]);
        }
        for i in (0..n).rev() {
            let mut sum = x[i];
            for k in i + 1..n.min(i + BAND + 1) {
                sum = sum - x[k] * self.lower[k][k - i];
            }
            x[i] = sum * (1.0 / self.lower[i][0]);
        }
        x
    }

    /// Hager's estimate of ‖A⁻¹‖₁ (a lower bound, usually within a factor of 3), with Higham's
    /// extra alternating-sign probe. A is symmetric, so A⁻ᵀ = A⁻¹.
    fn inverse_norm1_estimate(&self) -> f64 {
        let n = self.lower.len();
        let norm1 = |v: &[f64]| v.iter().map(|x| x.abs()).sum::<f64>();
        let mut probe = vec![1.0 / n as f64; n];
        let mut estimate = 0.0_f64;
        let mut previous = usize::MAX;
        for _ in 0..5 {
            let image = self.solve(probe.clone());
            estimate = estimate.max(norm1(&image));
            let signs: Vec<f64> = image
                .iter()
                .map(|&v| if v >= 0.0 { 1.0 } else { -1.0 })
                .collect();
            let gradient = self.solve(signs);
            let (best, largest) = gradient
                .iter()
                .enumerate()
                .map(|(j, g)| (j, g.abs()))
                .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
            let current: f64 = gradient.iter().zip(&probe).map(|(g, p)| g * p).sum();
            if largest <= current || best == previous {
                break;
            }
            probe = vec![0.0; n];
            probe[best] = 1.0;
            previous = best;
        }
        let alternating: Vec<f64> = (0..n)
            .map(|i| {
                let magnitude = 1.0 + i as f64 / (n.max(2) - 1) as f64;
                if i % 2 == 0 { magnitude } else { -magnitude }
            })
            .collect();
        let image = self.solve(alternating);
        estimate.max(2.0 * norm1(&image) / (3.0 * n as f64))
    }
}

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

/// A minimum-snap trajectory: 7th-order segments.
pub type MinimumSnapTrajectory = PiecewisePolynomial<8>;

/// A piecewise polynomial over {x, y, z, ψ} with `COEFFICIENTS` coefficients per segment, held
/// constant before the first knot and after the last.
#[derive(Debug, Clone, PartialEq)]
pub struct PiecewisePolynomial<const COEFFICIENTS: usize> {
    /// Knot times t₀ < … < tₙ (s).
    knots: Vec<f64>,
    /// 1/(tᵢ₊₁ − tᵢ) (1/s).
    inverse_durations: Vec<f64>,
    /// Coefficients of each segment in τ = (t − tᵢ)/(tᵢ₊₁ − tᵢ), lowest order first.
    segments: Vec<[Vector4<f64>; COEFFICIENTS]>,
    /// The value held after the last knot, exactly as given.
    final_position: Vector4<f64>,
}

impl<const COEFFICIENTS: usize> PiecewisePolynomial<COEFFICIENTS> {
    /// `segments[i]` spans `knots[i]..knots[i + 1]`; `final_position` is held from the last knot
    /// on (the last segment's value at τ = 1, given exactly rather than summed in floating point).
    /// `Err` holds the index of a segment whose value, velocity or acceleration is not finite.
    fn new(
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
    fn segment_derivative(&self, segment: usize, tau: f64, order: usize) -> Vector4<f64> {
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
        let Some((segment, tau)) = self.locate(time) else {
            return ReferenceSample {
                position: self.derivative(time, 0),
                ..ReferenceSample::default()
            };
        };
        // Horner for q, q′ and q″/2 together.
        let coefficients = &self.segments[segment];
        let mut position = coefficients[COEFFICIENTS - 1];
        let mut velocity = Vector4::zeros();
        let mut half_acceleration = Vector4::zeros();
        for c in coefficients[..COEFFICIENTS - 1].iter().rev() {
            half_acceleration = half_acceleration * tau + velocity;
            velocity = velocity * tau + position;
            position = position * tau + c;
        }
        let inverse = self.inverse_durations[segment];
        ReferenceSample {
            position,
            velocity: velocity * inverse,
            acceleration: half_acceleration * (2.0 * inverse * inverse),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER_TARGET: [f64; 4] = [2.0, 2.0, 2.0, 1.0];

    fn waypoint(time_s: f64, position: [f64; 4], stop: bool) -> Waypoint {
        Waypoint {
            time_s,
            position,
            stop,
        }
    }

    /// Uneven times, a rest in the middle and pass-through waypoints on both sides of it.
    fn mixed_waypoints() -> MinimumSnapSpec {
        MinimumSnapSpec {
            waypoints: vec![
                waypoint(0.5, [0.0, 0.0, 0.0, 0.0], true),
                waypoint(1.8, [1.0, -0.5, 0.3, 0.4], false),
                waypoint(2.5, [1.5, 0.5, 0.6, -0.2], false),
                waypoint(5.0, [3.0, 1.0, 0.2, 0.8], true),
                waypoint(5.4, [3.1, 1.2, 0.1, 1.0], false),
                waypoint(8.0, [2.0, 2.0, -1.0, 1.5], false),
                waypoint(9.0, [2.0, 2.5, -1.0, 1.2], false),
                waypoint(11.0, [0.0, 3.0, 0.0, 0.0], true),
            ],
        }
    }

    fn all_stops(spec: &MinimumSnapSpec) -> MinimumSnapSpec {
        MinimumSnapSpec {
            waypoints: spec
                .waypoints
                .iter()
                .map(|w| Waypoint {
                    stop: true,
                    ..w.clone()
                })
                .collect(),
        }
    }

    fn paper_trajectory() -> MinimumSnapTrajectory {
        let TrajectorySpec::MinimumSnap(spec) = TrajectorySpec::paper() else {
            unreachable!()
        };
        spec.build().unwrap()
    }

    /// s(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷ and its first two derivatives, written out by hand.
    fn rest_to_rest(tau: f64) -> (f64, f64, f64) {
        let s = 35.0 * tau.powi(4) - 84.0 * tau.powi(5) + 70.0 * tau.powi(6) - 20.0 * tau.powi(7);
        let ds = 140.0 * tau.powi(3) * (1.0 - tau).powi(3);
        let dds = 420.0 * tau.powi(2) * (1.0 - tau).powi(2) * (1.0 - 2.0 * tau);
        (s, ds, dds)
    }

    fn close(a: &Vector4<f64>, b: &Vector4<f64>, tolerance: f64) -> bool {
        (a - b).abs().max() <= tolerance
    }

    /// Σ_segments ∫ (d⁴p/dt⁴)² dt per axis by 4-point Gauss–Legendre quadrature of the sampled
    /// snap (exact for the degree-6 integrand), independent of the Gram matrix used by `build`.
    fn snap_integral(trajectory: &MinimumSnapTrajectory) -> Vector4<f64> {
        let nodes = [
            -0.861_136_311_594_052_6,
            -0.339_981_043_584_856_3,
            0.339_981_043_584_856_3,
            0.861_136_311_594_052_6,
        ];
        let weights = [
            0.347_854_845_137_453_8,
            0.652_145_154_862_546_1,
            0.652_145_154_862_546_1,
            0.347_854_845_137_453_8,
        ];
        let mut total = Vector4::zeros();
        for pair in trajectory.knot_times().windows(2) {
            let (start, duration) = (pair[0], pair[1] - pair[0]);
            for (node, weight) in nodes.iter().zip(weights) {
                let snap = trajectory.derivative(start + duration * (node + 1.0) / 2.0, 4);
                total += snap.component_mul(&snap) * (weight * duration / 2.0);
            }
        }
        total
    }

    /// Derivatives 0..=3 at each knot, read back from the trajectory.
    fn knot_states(trajectory: &MinimumSnapTrajectory) -> Vec<[Vector4<f64>; 4]> {
        let segments = trajectory.segments.len();
        (0..=segments)
            .map(|knot| {
                let (segment, tau) = if knot < segments {
                    (knot, 0.0)
                } else {
                    (segments - 1, 1.0)
                };
                std::array::from_fn(|order| trajectory.segment_derivative(segment, tau, order))
            })
            .collect()
    }

    #[test]
    fn the_paper_trajectory_is_halfway_at_ten_seconds() {
        let sample = paper_trajectory().sample(10.0);
        assert!(
            close(&sample.position, &Vector4::new(1.0, 1.0, 1.0, 0.5), 1e-12),
            "{sample:?}"
        );
        assert!(sample.acceleration.abs().max() < 1e-12);
    }

    #[test]
    fn the_paper_trajectory_holds_between_its_moves() {
        let trajectory = paper_trajectory();
        let target = Vector4::from(PAPER_TARGET);
        let holds = [
            (-3.0, 5.0, Vector4::zeros()),
            (15.0, 20.0, target),
            (30.0, 40.0, Vector4::zeros()),
            (50.0, 55.0, target),
            (65.0, 80.0, Vector4::zeros()),
        ];
        for (start, end, position) in holds {
            for step in 0..=100 {
                let time = start + (end - start) * step as f64 / 100.0;
                let sample = trajectory.sample(time);
                assert_eq!(sample.position, position, "t = {time}");
                assert_eq!(sample.velocity, Vector4::zeros(), "t = {time}");
                assert_eq!(sample.acceleration, Vector4::zeros(), "t = {time}");
            }
        }
    }

    #[test]
    fn each_paper_move_is_the_rest_to_rest_septic() {
        let trajectory = paper_trajectory();
        let target = Vector4::from(PAPER_TARGET);
        for (start, from, to) in [
            (5.0, 0.0, 1.0),
            (20.0, 1.0, 0.0),
            (40.0, 0.0, 1.0),
            (55.0, 1.0, 0.0),
        ] {
            for step in 0..=50 {
                let tau = step as f64 / 50.0;
                let (s, ds, dds) = rest_to_rest(tau);
                let sample = trajectory.sample(start + 10.0 * tau);
                let expected = target * (from + (to - from) * s);
                assert!(
                    close(&sample.position, &expected, 1e-12),
                    "t = {}",
                    start + 10.0 * tau
                );
                assert!(close(
                    &sample.velocity,
                    &(target * ((to - from) * ds / 10.0)),
                    1e-12
                ));
                assert!(close(
                    &sample.acceleration,
                    &(target * ((to - from) * dds / 100.0)),
                    1e-12
                ));
            }
        }
    }

    #[test]
    fn the_paper_peak_speed_is_the_analytic_maximum_at_mid_move() {
        // max s′(τ) = 140τ³(1 − τ)³ at τ = ½ is 140/64; over 2 m (1 rad) in 10 s.
        let peak = 140.0 / 64.0 / 10.0;
        let expected = Vector4::from(PAPER_TARGET) * peak;
        let trajectory = paper_trajectory();
        assert!(close(&trajectory.sample(10.0).velocity, &expected, 1e-12));
        let fastest = (0..=70_000)
            .map(|step| trajectory.sample(step as f64 * 1e-3).velocity.abs())
            .fold(Vector4::zeros(), |a: Vector4<f64>, b| a.sup(&b));
        assert!(close(&fastest, &expected, 1e-12), "{fastest:?}");
        assert!((fastest.x - 0.4375).abs() < 1e-12);
    }

    #[test]
    fn rests_and_ends_have_zero_velocity_acceleration_and_jerk() {
        let trajectory = mixed_waypoints().build().unwrap();
        let segments = trajectory.segments.len();
        for (knot, w) in mixed_waypoints().waypoints.iter().enumerate() {
            if !w.stop {
                continue;
            }
            for order in 1..=3 {
                if knot > 0 {
                    assert!(
                        trajectory
                            .segment_derivative(knot - 1, 1.0, order)
                            .abs()
                            .max()
                            < 1e-9
                    );
                }
                if knot < segments {
                    assert!(trajectory.segment_derivative(knot, 0.0, order).abs().max() < 1e-12);
                }
            }
        }
        for time in [0.0, 0.5, 11.0, 12.0] {
            let sample = trajectory.sample(time);
            assert!(sample.velocity.abs().max() < 1e-12 && sample.acceleration.abs().max() < 1e-12);
        }
    }

    #[test]
    fn a_first_or_last_waypoint_marked_pass_through_is_still_a_rest() {
        let mut spec = mixed_waypoints();
        spec.waypoints[0].stop = false;
        spec.waypoints[7].stop = false;
        assert_eq!(spec.build().unwrap(), mixed_waypoints().build().unwrap());
    }

    #[test]
    fn every_waypoint_is_hit_exactly() {
        let spec = mixed_waypoints();
        let trajectory = spec.build().unwrap();
        for (knot, w) in spec.waypoints.iter().enumerate() {
            let position = Vector4::from(w.position);
            assert_eq!(
                trajectory.sample(w.time_s).position,
                position,
                "waypoint {knot}"
            );
            if knot > 0 {
                let left = trajectory.segment_derivative(knot - 1, 1.0, 0);
                assert!(
                    close(&left, &position, 1e-12),
                    "waypoint {knot} from the left"
                );
            }
        }
    }

    #[test]
    fn derivatives_up_to_the_sixth_are_continuous_through_pass_through_waypoints() {
        let spec = mixed_waypoints();
        let trajectory = spec.build().unwrap();
        let mut seventh_jumps = 0;
        for (knot, w) in spec
            .waypoints
            .iter()
            .enumerate()
            .skip(1)
            .take(spec.waypoints.len() - 2)
        {
            if w.stop {
                continue;
            }
            for order in 0..=7 {
                let left = trajectory.segment_derivative(knot - 1, 1.0, order);
                let right = trajectory.segment_derivative(knot, 0.0, order);
                let scale = 1.0 + left.abs().max().max(right.abs().max());
                if order <= 6 {
                    assert!(
                        close(&left, &right, 1e-9 * scale),
                        "waypoint {knot}, order {order}: {left:?} vs {right:?}"
                    );
                } else if !close(&left, &right, 1e-6 * scale) {
                    seventh_jumps += 1;
                }
            }
        }
        // The position constraints act through the 7th derivative: a single polynomial it is not.
        assert!(seventh_jumps > 0);
    }

    #[test]
    fn passing_through_costs_less_snap_than_stopping_at_every_waypoint() {
        let spec = mixed_waypoints();
        let passing = snap_integral(&spec.build().unwrap());
        let stopping = snap_integral(&all_stops(&spec).build().unwrap());
        for axis in 0..4 {
            assert!(
                passing[axis] < stopping[axis],
                "axis {axis}: {passing:?} vs {stopping:?}"
            );
        }
    }

    #[test]
    fn perturbing_any_free_derivative_increases_the_snap_cost() {
        let spec = mixed_waypoints();
        let optimum = spec.build().unwrap();
        let optimal_cost = snap_integral(&optimum);
        let states = knot_states(&optimum);
        for (knot, w) in spec
            .waypoints
            .iter()
            .enumerate()
            .skip(1)
            .take(spec.waypoints.len() - 2)
        {
            if w.stop {
                continue;
            }
            for order in 1..=3 {
                let step = 1e-3 * (1.0 + states[knot][order].abs().max());
                let mut costs = [Vector4::zeros(); 2];
                for (cost, sign) in costs.iter_mut().zip([1.0, -1.0]) {
                    let mut perturbed = states.clone();
                    perturbed[knot][order] += Vector4::repeat(sign * step);
                    *cost = snap_integral(
                        &minimum_snap_from_states(optimum.knots.clone(), &perturbed).unwrap(),
                    );
                }
                for axis in 0..4 {
                    let (up, down, best) = (costs[0][axis], costs[1][axis], optimal_cost[axis]);
                    assert!(
                        up > best && down > best,
                        "waypoint {knot}, order {order}, axis {axis}"
                    );
                    // Stationary: the first-order change is negligible next to the second-order.
                    assert!(
                        (up - down).abs() < 1e-4 * (up + down - 2.0 * best),
                        "waypoint {knot}, order {order}, axis {axis}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_segment_between_equal_rests_is_a_constant_hold() {
        let spec = MinimumSnapSpec {
            waypoints: vec![
                waypoint(0.0, [0.0; 4], true),
                waypoint(1.0, [1.0, 2.0, 3.0, 0.5], false),
                waypoint(2.0, [0.3, -1.2, 0.7, 0.1], true),
                waypoint(4.0, [0.3, -1.2, 0.7, 0.1], true),
                waypoint(6.0, [2.0, 0.0, 1.0, 0.0], false),
                waypoint(7.0, [0.0; 4], true),
            ],
        };
        let trajectory = spec.build().unwrap();
        for step in 0..=200 {
            let sample = trajectory.sample(2.0 + 2.0 * step as f64 / 200.0);
            assert_eq!(sample.position, Vector4::new(0.3, -1.2, 0.7, 0.1));
            assert_eq!(sample.velocity, Vector4::zeros());
            assert_eq!(sample.acceleration, Vector4::zeros());
        }
    }

    #[test]
    fn sample_agrees_with_the_derivatives() {
        let trajectory = mixed_waypoints().build().unwrap();
        for step in 0..=1200 {
            let time = step as f64 * 0.01;
            let sample = trajectory.sample(time);
            let scale = 1.0 + sample.acceleration.abs().max();
            assert!(close(
                &sample.position,
                &trajectory.derivative(time, 0),
                1e-12 * scale
            ));
            assert!(close(
                &sample.velocity,
                &trajectory.derivative(time, 1),
                1e-12 * scale
            ));
            assert!(close(
                &sample.acceleration,
                &trajectory.derivative(time, 2),
                1e-12 * scale
            ));
            // And the velocity is the derivative of the position (central difference).
            let h = 1e-6;
            let difference = (trajectory.derivative(time + h, 0)
                - trajectory.derivative(time - h, 0))
                / (2.0 * h);
            assert!(
                close(&sample.velocity, &difference, 1e-6 * scale),
                "t = {time}"
            );
        }
    }

    #[test]
    fn the_band_solver_agrees_with_a_dense_cholesky() {
        // A random-ish SPD band matrix: B Bᵀ + I with B lower banded.
        let n = 23;
        let mut seed = 7_u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut factor = nalgebra::DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in i.saturating_sub(2)..=i {
                factor[(i, j)] = next() * 10f64.powi((i % 4) as i32);
            }
        }
        let dense = &factor * factor.transpose() + nalgebra::DMatrix::<f64>::identity(n, n);
        let mut band = vec![[0.0; BAND + 1]; n];
        for i in 0..n {
            for d in 0..=BAND.min(i) {
                band[i][d] = dense[(i, i - d)];
            }
        }
        let rhs: Vec<Vector4<f64>> = (0..n)
            .map(|_| Vector4::new(next(), next(), next(), next()))
            .collect();
        let solution = solve_banded_spd(band, rhs.clone()).unwrap();
        let cholesky = dense.clone().cholesky().unwrap();
        for axis in 0..4 {
            let b = nalgebra::DVector::from_iterator(n, rhs.iter().map(|r| r[axis]));
            let expected = cholesky.solve(&b);
            for i in 0..n {
                assert!((solution[i][axis] - expected[i]).abs() < 1e-9 * (1.0 + expected[i].abs()));
            }
        }
    }

    #[test]
    fn waypoints_too_close_together_are_rejected_not_turned_into_nan() {
        let pair_apart = |gap: f64| MinimumSnapSpec {
            waypoints: vec![
                waypoint(0.0, [0.0; 4], true),
                waypoint(2.0, [1.0; 4], false),
                waypoint(2.0 + gap, [1.5; 4], false),
                waypoint(4.0, [0.0; 4], false),
                waypoint(6.0, [0.0; 4], true),
            ],
        };
        for gap in [
            1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-7, 1e-9, 1e-12, 1e-15, 1e-300,
        ] {
            match pair_apart(gap).build() {
                Ok(trajectory) => {
                    for step in 0..=600 {
                        let sample = trajectory.sample(step as f64 * 0.01);
                        let values = [sample.position, sample.velocity, sample.acceleration];
                        assert!(
                            values.iter().all(|v| v.iter().all(|x| x.is_finite())),
                            "gap {gap}"
                        );
                    }
                }
                Err(error) => assert_eq!(error.field, "waypoints[2].time_s", "gap {gap}: {error}"),
            }
        }
        // A millisecond apart still solves (κ ≈ 3e11); a tenth of that does not.
        assert!(pair_apart(1e-3).build().is_ok());
        assert!(
            pair_apart(1e-4)
                .build()
                .unwrap_err()
                .rule
                .contains("ill-conditioned")
        );
        assert!(
            pair_apart(1e-9)
                .build()
                .unwrap_err()
                .rule
                .contains("singular")
        );
    }

    #[test]
    fn a_thousand_pass_through_waypoints_build_and_stay_finite() {
        let waypoints = (0..MAX_WAYPOINTS)
            .map(|i| {
                let t = i as f64;
                waypoint(
                    t * 0.5,
                    [t.sin(), (0.3 * t).cos(), 0.01 * t, 0.2 * t],
                    false,
                )
            })
            .collect();
        let spec = MinimumSnapSpec { waypoints };
        let trajectory = spec.build().unwrap();
        for step in 0..5000 {
            let sample = trajectory.sample(step as f64 * 0.1);
            assert!(
                sample
                    .position
                    .iter()
                    .chain(&sample.acceleration)
                    .all(|x| x.is_finite())
            );
        }
        assert_eq!(
            trajectory.sample(1.5).position,
            Vector4::from(spec.waypoints[3].position)
        );
    }

    fn sampled(interpolation: Interpolation, points: &[(f64, [f64; 4])]) -> SampledSpec {
        SampledSpec {
            interpolation,
            samples: points
                .iter()
                .map(|&(time_s, position)| SamplePoint {
                    time_s,
                    position,
                    velocity: None,
                })
                .collect(),
        }
    }

    #[test]
    fn linear_interpolation_is_exact_between_samples() {
        let spec = sampled(
            Interpolation::Linear,
            &[
                (1.0, [0.0, 1.0, 2.0, 3.0]),
                (3.0, [2.0, 1.0, 0.0, -1.0]),
                (3.5, [2.5, 1.0, 0.5, 0.0]),
            ],
        );
        let reference = spec.build().unwrap();
        let at = |t: f64| reference.sample(t);
        assert_eq!(at(1.0).position, Vector4::new(0.0, 1.0, 2.0, 3.0));
        assert_eq!(at(3.0).position, Vector4::new(2.0, 1.0, 0.0, -1.0));
        assert!(close(
            &at(2.0).position,
            &Vector4::new(1.0, 1.0, 1.0, 1.0),
            1e-15
        ));
        assert!(close(
            &at(1.5).position,
            &Vector4::new(0.5, 1.0, 1.5, 2.0),
            1e-15
        ));
        assert!(close(
            &at(3.25).position,
            &Vector4::new(2.25, 1.0, 0.25, -0.5),
            1e-15
        ));
        assert!(close(
            &at(1.7).velocity,
            &Vector4::new(1.0, 0.0, -1.0, -2.0),
            1e-15
        ));
        assert!(close(
            &at(3.0).velocity,
            &Vector4::new(1.0, 0.0, 1.0, 2.0),
            1e-15
        ));
        assert_eq!(at(2.2).acceleration, Vector4::zeros());
        // Held at both ends.
        assert_eq!(
            at(0.0),
            ReferenceSample {
                position: Vector4::new(0.0, 1.0, 2.0, 3.0),
                ..Default::default()
            }
        );
        assert_eq!(
            at(9.0),
            ReferenceSample {
                position: Vector4::new(2.5, 1.0, 0.5, 0.0),
                ..Default::default()
            }
        );
        assert_eq!(at(f64::NAN).position, Vector4::new(0.0, 1.0, 2.0, 3.0));
    }

    #[test]
    fn a_natural_spline_through_collinear_samples_is_the_line() {
        let line = |t: f64| [2.0 * t - 1.0, -0.5 * t, 3.0, 0.1 * t];
        let times = [0.0, 0.3, 1.0, 1.1, 2.5, 4.0];
        let points: Vec<_> = times.iter().map(|&t| (t, line(t))).collect();
        let reference = sampled(Interpolation::Cubic, &points).build().unwrap();
        for step in 0..400 {
            let t = step as f64 * 0.01;
            let sample = reference.sample(t);
            assert!(
                close(&sample.position, &Vector4::from(line(t)), 1e-12),
                "t = {t}"
            );
            assert!(
                close(&sample.velocity, &Vector4::new(2.0, -0.5, 0.0, 0.1), 1e-11),
                "t = {t}"
            );
            assert!(sample.acceleration.abs().max() < 1e-10, "t = {t}");
        }
    }

    #[test]
    fn a_natural_spline_is_twice_continuous_with_zero_end_curvature() {
        let times = [0.0, 0.5, 1.7, 2.0, 3.2, 4.0];
        let points: Vec<_> = times
            .iter()
            .map(|&t: &f64| (t, [t.sin(), t * t, (2.0 * t).cos(), t.exp()]))
            .collect();
        let spec = sampled(Interpolation::Cubic, &points);
        let reference = spec.build().unwrap();
        for &(t, position) in &points {
            assert_eq!(reference.sample(t).position, Vector4::from(position));
        }
        let h = 1e-9;
        for &t in &times[1..times.len() - 1] {
            let (left, right) = (reference.sample(t - h), reference.sample(t));
            assert!(close(&left.velocity, &right.velocity, 1e-6), "t = {t}");
            assert!(
                close(&left.acceleration, &right.acceleration, 1e-6),
                "t = {t}"
            );
        }
        assert!(reference.sample(0.0).acceleration.abs().max() < 1e-12);
        assert!(reference.sample(4.0 - 1e-12).acceleration.abs().max() < 1e-9);
    }

    #[test]
    fn cubic_hermite_reproduces_a_cubic_from_its_velocities() {
        let cubic = |t: f64| Vector4::new(t * t * t - t, 2.0 * t * t, 1.0 - t, 0.5 * t * t * t);
        let slope = |t: f64| Vector4::new(3.0 * t * t - 1.0, 4.0 * t, -1.0, 1.5 * t * t);
        let curvature = |t: f64| Vector4::new(6.0 * t, 4.0, 0.0, 3.0 * t);
        let spec = SampledSpec {
            interpolation: Interpolation::Cubic,
            samples: [0.0, 0.7, 1.0, 2.4]
                .iter()
                .map(|&t| SamplePoint {
                    time_s: t,
                    position: cubic(t).into(),
                    velocity: Some(slope(t).into()),
                })
                .collect(),
        };
        let reference = spec.build().unwrap();
        for step in 0..240 {
            let t = step as f64 * 0.01;
            let sample = reference.sample(t);
            assert!(close(&sample.position, &cubic(t), 1e-12), "t = {t}");
            assert!(close(&sample.velocity, &slope(t), 1e-11), "t = {t}");
            assert!(close(&sample.acceleration, &curvature(t), 1e-10), "t = {t}");
        }
    }

    #[test]
    fn invalid_specs_are_rejected_with_the_offending_field() {
        let good = mixed_waypoints();
        let with = |change: &dyn Fn(&mut MinimumSnapSpec)| {
            let mut spec = good.clone();
            change(&mut spec);
            TrajectorySpec::MinimumSnap(spec)
        };
        let sampled_with = |change: &dyn Fn(&mut SampledSpec)| {
            let mut spec = sampled(
                Interpolation::Cubic,
                &[(0.0, [0.0; 4]), (1.0, [1.0; 4]), (2.0, [0.0; 4])],
            );
            change(&mut spec);
            TrajectorySpec::Sampled(spec)
        };
        let cases = [
            (with(&|s| s.waypoints.truncate(1)), "waypoints"),
            (with(&|s| s.waypoints.clear()), "waypoints"),
            (
                with(&|s| {
                    s.waypoints = (0..=MAX_WAYPOINTS)
                        .map(|i| waypoint(i as f64, [0.0; 4], true))
                        .collect()
                }),
                "waypoints",
            ),
            (
                with(&|s| s.waypoints[0].time_s = -0.1),
                "waypoints[0].time_s",
            ),
            (
                with(&|s| s.waypoints[0].time_s = f64::NAN),
                "waypoints[0].time_s",
            ),
            (
                with(&|s| s.waypoints[3].time_s = f64::INFINITY),
                "waypoints[3].time_s",
            ),
            (
                with(&|s| s.waypoints[3].time_s = s.waypoints[2].time_s),
                "waypoints[3].time_s",
            ),
            (
                with(&|s| s.waypoints[4].time_s = 1.0),
                "waypoints[4].time_s",
            ),
            (
                with(&|s| s.waypoints[2].position[1] = f64::NAN),
                "waypoints[2].position[1]",
            ),
            (
                with(&|s| s.waypoints[5].position[3] = -10_000.5),
                "waypoints[5].position[3]",
            ),
            (sampled_with(&|s| s.samples.truncate(1)), "samples"),
            (
                sampled_with(&|s| {
                    s.samples = (0..=MAX_SAMPLES)
                        .map(|i| SamplePoint {
                            time_s: i as f64,
                            position: [0.0; 4],
                            velocity: None,
                        })
                        .collect()
                }),
                "samples",
            ),
            (
                sampled_with(&|s| s.samples[1].time_s = 0.0),
                "samples[1].time_s",
            ),
            (
                sampled_with(&|s| s.samples[2].position[0] = f64::INFINITY),
                "samples[2].position[0]",
            ),
            (
                sampled_with(&|s| s.samples[1].velocity = Some([0.0; 4])),
                "samples[1].velocity",
            ),
            (
                sampled_with(&|s| {
                    s.samples
                        .iter_mut()
                        .for_each(|p| p.velocity = Some([0.0; 4]));
                    s.samples[2].velocity = Some([0.0, f64::NAN, 0.0, 0.0]);
                }),
                "samples[2].velocity[1]",
            ),
            (
                sampled_with(&|s| {
                    s.interpolation = Interpolation::Linear;
                    s.samples[0].velocity = Some([0.0; 4]);
                }),
                "samples[0].velocity",
            ),
        ];
        for (spec, field) in cases {
            let error = spec.validate().unwrap_err();
            assert_eq!(error.field, field, "{error}");
            assert_eq!(spec.build().err(), Some(error));
        }
        assert_eq!(TrajectorySpec::paper().validate(), Ok(()));
    }

    #[test]
    fn json_specs_parse_and_unknown_fields_are_rejected() {
        let minimum_snap = r#"{"type": "minimum_snap", "waypoints": [
            {"time_s": 0, "position": [0, 0, 0, 0], "stop": true},
            {"time_s": 4, "position": [1, 2, -1, 0.5], "stop": false},
            {"time_s": 9, "position": [0, 0, 0, 0], "stop": true}]}"#;
        let sampled_json = r#"{"type": "sampled", "interpolation": "cubic", "samples": [
            {"time_s": 0, "position": [0, 0, 0, 0], "velocity": [0, 0, 0, 0]},
            {"time_s": 2, "position": [1, 0, 0, 0], "velocity": [0.5, 0, 0, 0]}]}"#;
        for json in [minimum_snap, sampled_json] {
            let spec: TrajectorySpec = serde_json::from_str(json).unwrap();
            spec.build().unwrap();
            let again: TrajectorySpec =
                serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
            assert_eq!(again, spec);
        }
        let paper = TrajectorySpec::paper();
        assert_eq!(
            serde_json::from_value::<TrajectorySpec>(serde_json::to_value(&paper).unwrap())
                .unwrap(),
            paper
        );
        for bad in [
            minimum_snap.replace("\"stop\": false", "\"stop\": false, \"speed\": 1"),
            minimum_snap.replace("\"waypoints\"", "\"extra\": 1, \"waypoints\""),
            sampled_json.replace("cubic", "quintic"),
            sampled_json.replace("sampled", "spline"),
        ] {
            assert!(
                serde_json::from_str::<TrajectorySpec>(&bad).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn arbitrary_specs_never_panic_and_built_references_are_finite() {
        let mut seed = 1_u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let specials = [
            0.0,
            -0.0,
            1e-300,
            5e-324,
            1e-12,
            1e12,
            1e300,
            f64::NAN,
            f64::INFINITY,
            -1.0,
            1e4,
        ];
        let mut built = 0;
        for trial in 0..3000 {
            let count = 2 + (next() * 7.0) as usize;
            let mut time = 0.0;
            let pick = |scale: f64, next: &mut dyn FnMut() -> f64| {
                if next() < 0.1 {
                    specials[(next() * specials.len() as f64) as usize % specials.len()]
                } else {
                    scale * next()
                }
            };
            let mut waypoints = Vec::new();
            for _ in 0..count {
                time += pick(2.0, &mut next) * if next() < 0.2 { 1e-9 } else { 1.0 };
                let position = [
                    pick(5.0, &mut next),
                    pick(5.0, &mut next),
                    pick(5.0, &mut next),
                    pick(5.0, &mut next),
                ];
                waypoints.push(waypoint(time, position, next() < 0.3));
            }
            let spec = if trial % 2 == 0 {
                TrajectorySpec::MinimumSnap(MinimumSnapSpec { waypoints })
            } else {
                let cubic = next() < 0.7;
                let velocities = cubic && next() < 0.5;
                TrajectorySpec::Sampled(SampledSpec {
                    interpolation: if cubic {
                        Interpolation::Cubic
                    } else {
                        Interpolation::Linear
                    },
                    samples: waypoints
                        .iter()
                        .map(|w| SamplePoint {
                            time_s: w.time_s,
                            position: w.position,
                            velocity: velocities.then_some([next(), 0.0, -next(), 1.0]),
                        })
                        .collect(),
                })
            };
            if let Ok(reference) = spec.build() {
                built += 1;
                let end = time.min(1e6);
                for step in 0..=50 {
                    let sample = reference.sample(end * step as f64 / 50.0 - 0.1);
                    let values = [sample.position, sample.velocity, sample.acceleration];
                    assert!(
                        values.iter().all(|v| v.iter().all(|x| x.is_finite())),
                        "{spec:?}"
                    );
                }
            }
        }
        // Not vacuous: many of them were valid.
        assert!(built > 300, "only {built} of 3000 built");
    }
}
