//! Minimum snap through timed waypoints: the closed form of [`MinimumSnapSpec::build`] and the
//! septic Hermite segments it is made of.

use std::ops::{Add, Mul, Sub};

use nalgebra::Vector4;

use super::piecewise::{MinimumSnapTrajectory, PiecewisePolynomial};
use super::{MAX_CONDITION_NUMBER, MAX_WAYPOINTS, MinimumSnapSpec, validate_timed_points};
use crate::error::SpecError;
use crate::linalg::banded::{SolveFailure, solve_banded_spd};

/// Half-bandwidth of the minimum-snap system: 3 unknowns per waypoint, coupled to the next one's.
const BAND: usize = 5;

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
        let knots: Vec<f64> = self.waypoints.iter().map(|w| w.time_s).collect();
        let durations = segment_durations(&knots)?;
        // Derivatives 0..=3 at every waypoint; the free ones are filled in by the solve.
        let mut states: Vec<[Vector4<f64>; 4]> = self
            .waypoints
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
        let free = FreeDerivatives::of(self);
        if free.count > 0 {
            let (matrix, rhs) = snap_system(&durations, &states, &free);
            let solution =
                solve_banded_spd(matrix, rhs, MAX_CONDITION_NUMBER).map_err(|failure| {
                    let (variable, rule) = describe(failure);
                    SpecError::new(
                        format!("waypoints[{}].time_s", free.knot_of(variable)),
                        rule,
                    )
                })?;
            free.write_back(&solution, &mut states);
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

/// The segments' durations, each finite and positive.
fn segment_durations(knots: &[f64]) -> Result<Vec<f64>, SpecError> {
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
    Ok(durations)
}

/// The unknowns of the solve: velocity, acceleration and jerk of each pass-through waypoint.
struct FreeDerivatives {
    /// Index of the first of the three free derivatives of each pass-through waypoint.
    first_free: Vec<Option<usize>>,
    count: usize,
}

impl FreeDerivatives {
    fn of(spec: &MinimumSnapSpec) -> Self {
        let last = spec.waypoints.len() - 1;
        let mut first_free = vec![None; spec.waypoints.len()];
        let mut count = 0;
        for (i, w) in spec.waypoints.iter().enumerate() {
            if i != 0 && i != last && !w.stop {
                first_free[i] = Some(count);
                count += 3;
            }
        }
        Self { first_free, count }
    }

    /// The unknown holding derivative `order` of waypoint `knot`, if it is free.
    fn unknown(&self, knot: usize, order: usize) -> Option<usize> {
        if order == 0 {
            None
        } else {
            self.first_free[knot].map(|first| first + order - 1)
        }
    }

    /// The waypoint an unknown belongs to.
    fn knot_of(&self, variable: usize) -> usize {
        self.first_free
            .iter()
            .position(|f| f.is_some_and(|first| (first..first + 3).contains(&variable)))
            .unwrap_or(0)
    }

    fn write_back(&self, solution: &[Vector4<f64>], states: &mut [[Vector4<f64>; 4]]) {
        for (knot, first) in self.first_free.iter().enumerate() {
            if let Some(first) = *first {
                for order in 1..4 {
                    states[knot][order] = solution[first + order - 1];
                }
            }
        }
    }
}

/// `H_ff` (lower band) and `−H_fp x_p` of the optimality conditions, summed segment by segment.
fn snap_system(
    durations: &[f64],
    states: &[[Vector4<f64>; 4]],
    free: &FreeDerivatives,
) -> (Vec<[f64; BAND + 1]>, Vec<Vector4<f64>>) {
    let gram = segment_snap_gram();
    let mut matrix = vec![[0.0; BAND + 1]; free.count];
    let mut rhs = vec![Vector4::zeros(); free.count];
    for (segment, &duration) in durations.iter().enumerate() {
        for a in 0..8 {
            let (knot_a, order_a) = (segment + a / 4, a % 4);
            let Some(row) = free.unknown(knot_a, order_a) else {
                continue;
            };
            for b in 0..8 {
                let (knot_b, order_b) = (segment + b / 4, b % 4);
                // ∂²J/∂x_a∂x_b in physical units: x̂ = T^order · x.
                let h = gram[a][b] * duration.powi((order_a + order_b) as i32 - 7);
                match free.unknown(knot_b, order_b) {
                    Some(column) if column <= row => matrix[row][row - column] += h,
                    Some(_) => {}
                    None => rhs[row] -= states[knot_b][order_b] * h,
                }
            }
        }
    }
    (matrix, rhs)
}

/// Segments of 7th-order polynomials from the derivatives 0..=3 at every waypoint; `Err` holds
/// the index of a segment whose derivatives overflow.
pub(super) fn minimum_snap_from_states(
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

/// The unknown where a band solve failed (its waypoint is the one to blame) and the rule broken.
fn describe(failure: SolveFailure) -> (usize, String) {
    const ADVICE: &str = "space the waypoints further apart or make them stops";
    match failure {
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
