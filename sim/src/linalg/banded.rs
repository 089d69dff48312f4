//! Symmetric positive-definite band systems: a Cholesky factorisation within the band and
//! Hager's estimate of the inverse's 1-norm, for the condition check (used by the minimum-snap
//! solve of [`crate::reference`]).
//!
//! Hand-written because nalgebra has no band storage: its dense Cholesky would be O(n³) in time and
//! O(n²) in memory for a system that is O(n) in both (3000 unknowns for 1000 waypoints).

use std::ops::{Mul, Sub};

use nalgebra::Vector4;

/// Why a band solve refused: the unknown where it showed, and what went wrong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolveFailure {
    NotFinite(usize),
    Singular(usize),
    IllConditioned { variable: usize, condition: f64 },
}

/// Solve `A x = b` for a symmetric positive-definite band matrix given by its lower band
/// (`lower[i][d] = A[i][i − d]`), four right-hand sides at once.
///
/// The matrix is first equilibrated (`D A D` with unit diagonal, which Cholesky's accuracy depends
/// on rather than on the raw scaling, van der Sluis 1969): its entries scale as T^(i+j−7) with the
/// segment durations T, so raw magnitudes say nothing. The equilibrated condition number is
/// estimated with Hager's 1-norm estimator (Higham, "Accuracy and Stability of Numerical
/// Algorithms", Alg. 15.4) and by the smallest pivot; above `max_condition` the solve is
/// refused rather than returning digits that are noise. The half-bandwidth is `WIDTH − 1`.
pub fn solve_banded_spd<const WIDTH: usize>(
    mut lower: Vec<[f64; WIDTH]>,
    rhs: Vec<Vector4<f64>>,
    max_condition: f64,
) -> Result<Vec<Vector4<f64>>, SolveFailure> {
    let band = WIDTH - 1;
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
        for d in 0..=band.min(i) {
            lower[i][d] *= scale[i] * scale[i - d];
        }
    }
    let norm1 = (0..n)
        .map(|i| {
            let left: f64 = (0..=band.min(i)).map(|d| lower[i][d].abs()).sum();
            let right: f64 = (1..=band)
                .filter(|d| i + d < n)
                .map(|d| lower[i + d][d].abs())
                .sum();
            left + right
        })
        .fold(0.0, f64::max);

    let factor = BandedCholesky::factor(lower)?;
    let (smallest_pivot, pivot_index) = factor.smallest_pivot();
    let condition = (norm1 * factor.inverse_norm1_estimate()).max(1.0 / smallest_pivot);
    if !(condition <= max_condition) {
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
struct BandedCholesky<const WIDTH: usize> {
    lower: Vec<[f64; WIDTH]>,
}

impl<const WIDTH: usize> BandedCholesky<WIDTH> {
    const BAND: usize = WIDTH - 1;

    /// Row-by-row (Cholesky–Banachiewicz) factorisation within the band.
    fn factor(matrix: Vec<[f64; WIDTH]>) -> Result<Self, SolveFailure> {
        let n = matrix.len();
        let mut lower = vec![[0.0; WIDTH]; n];
        for i in 0..n {
            for d in (0..=Self::BAND.min(i)).rev() {
                let j = i - d;
                let mut sum = matrix[i][d];
                for k in i.saturating_sub(Self::BAND)..j {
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
            for k in i.saturating_sub(Self::BAND)..i {
                sum = sum - x[k] * self.lower[i][i - k];
            }
            x[i] = sum * (1.0 / self.lower[i][0]);
        }
        for i in (0..n).rev() {
            let mut sum = x[i];
            for k in i + 1..n.min(i + Self::BAND + 1) {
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

#[cfg(test)]
mod tests {
    use super::*;

    const WIDTH: usize = 6;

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
        let mut band = vec![[0.0; WIDTH]; n];
        for i in 0..n {
            for d in 0..=(WIDTH - 1).min(i) {
                band[i][d] = dense[(i, i - d)];
            }
        }
        let rhs: Vec<Vector4<f64>> = (0..n)
            .map(|_| Vector4::new(next(), next(), next(), next()))
            .collect();
        let solution = solve_banded_spd(band, rhs.clone(), 1e12).unwrap();
        let cholesky = dense.clone().cholesky().unwrap();
        for axis in 0..4 {
            let b = nalgebra::DVector::from_iterator(n, rhs.iter().map(|r| r[axis]));
            let expected = cholesky.solve(&b);
            for i in 0..n {
                assert!((solution[i][axis] - expected[i]).abs() < 1e-9 * (1.0 + expected[i].abs()));
            }
        }
    }
}
