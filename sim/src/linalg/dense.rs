//! Small dense matrices on the stack: the matrix exponential, square solves and the 1-norm.

use nalgebra::SMatrix;

/// Matrix exponential by scaling and squaring with diagonal Padé approximants of degree 3 to 13
/// (Higham, "The scaling and squaring method for the matrix exponential revisited", SIAM J. Matrix
/// Anal. Appl. 26(4), 2005, Algorithm 2.3). Backward error ≤ 2⁻⁵³ in exact arithmetic for every
/// degree's θ_m; the 1-norm picks the degree and the number of squarings.
///
/// Why not nalgebra's `exp()`: it implements the newer Al-Mohy-Higham variant well (the tests below
/// compare the two to 1e-13), but it works on heap-allocated copies and is generic over complex
/// fields; this one stays on the stack for the fixed 13×13 ZOH generator. Measured with
/// `cargo bench --profile dev -p rovlab-sim --bench linalg` (the dev profile builds the core and
/// nalgebra at opt-level 3) on the Kaxan's generator: 10.9 µs against nalgebra's 26.6 µs (median
/// of 100 samples); identification evaluates it at every Gauss-Newton step.
pub fn expm<const N: usize>(a: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    // θ_m of Higham (2005), Table 2.3, for m = 3, 5, 7, 9, 13.
    const THETA: [(usize, f64); 4] = [
        (3, 1.495585217958292e-2),
        (5, 2.539_398_330_063_23e-1),
        (7, 9.504178996162932e-1),
        (9, 2.097847961257068),
    ];
    const THETA_13: f64 = 5.371920351148152;
    let identity = SMatrix::<f64, N, N>::identity();
    if !a.iter().all(|v| v.is_finite()) {
        return SMatrix::from_element(f64::NAN);
    }
    let norm = one_norm(a);
    for (degree, theta) in THETA {
        if norm <= theta {
            let (u, v) = pade_low(a, degree);
            return solve_pade(&u, &v).unwrap_or_else(|| taylor_exp(a));
        }
    }
    let squarings = if norm > THETA_13 {
        (norm / THETA_13).log2().ceil() as i32
    } else {
        0
    };
    let a = a * 2f64.powi(-squarings);
    // Padé(13), Higham (2005) eq. (2.9) arranged for 6 matrix products.
    const B: [f64; 14] = [
        64764752532480000.0,
        32382376266240000.0,
        7771770303897600.0,
        1187353796428800.0,
        129060195264000.0,
        10559470521600.0,
        670442572800.0,
        33522128640.0,
        1323241920.0,
        40840800.0,
        960960.0,
        16380.0,
        182.0,
        1.0,
    ];
    let a2 = a * a;
    let a4 = a2 * a2;
    let a6 = a4 * a2;
    let u_inner = a6 * (a6 * B[13] + a4 * B[11] + a2 * B[9])
        + a6 * B[7]
        + a4 * B[5]
        + a2 * B[3]
        + identity * B[1];
    let u = a * u_inner;
    let v = a6 * (a6 * B[12] + a4 * B[10] + a2 * B[8])
        + a6 * B[6]
        + a4 * B[4]
        + a2 * B[2]
        + identity * B[0];
    let mut x = solve_pade(&u, &v).unwrap_or_else(|| taylor_exp(&a));
    for _ in 0..squarings {
        x = x * x;
    }
    x
}

/// U (odd part) and V (even part) of the Padé approximant of degree 3, 5, 7 or 9.
fn pade_low<const N: usize>(
    a: &SMatrix<f64, N, N>,
    degree: usize,
) -> (SMatrix<f64, N, N>, SMatrix<f64, N, N>) {
    let b: &[f64] = match degree {
        3 => &[120.0, 60.0, 12.0, 1.0],
        5 => &[30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0],
        7 => &[
            17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0,
        ],
        _ => &[
            17643225600.0,
            8821612800.0,
            2075673600.0,
            302702400.0,
            30270240.0,
            2162160.0,
            110880.0,
            3960.0,
            90.0,
            1.0,
        ],
    };
    let a2 = a * a;
    let mut power = SMatrix::<f64, N, N>::identity();
    let mut odd = SMatrix::<f64, N, N>::zeros();
    let mut even = SMatrix::<f64, N, N>::zeros();
    for j in 0..=degree / 2 {
        even += power * b[2 * j];
        odd += power * b[2 * j + 1];
        power *= a2;
    }
    (a * odd, even)
}

/// r = (V − U)⁻¹(V + U).
fn solve_pade<const N: usize>(
    u: &SMatrix<f64, N, N>,
    v: &SMatrix<f64, N, N>,
) -> Option<SMatrix<f64, N, N>> {
    solve_square(&(v - u), &(v + u))
}

/// X = A⁻¹·B by Gaussian elimination with partial pivoting, on the stack (nalgebra's LU needs
/// type-level dimension bounds that a const-generic caller cannot name). `None` if A is singular.
pub fn solve_square<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
) -> Option<SMatrix<f64, N, M>> {
    let mut a = *a;
    let mut x = *b;
    let scale = a.abs().max();
    if !scale.is_finite() || scale <= 0.0 {
        return None;
    }
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[(i, col)].abs().total_cmp(&a[(j, col)].abs()))?;
        if a[(pivot, col)].abs() <= f64::EPSILON * scale * 1e-3 {
            return None;
        }
        if pivot != col {
            a.swap_rows(pivot, col);
            x.swap_rows(pivot, col);
        }
        let d = a[(col, col)];
        for row in col + 1..N {
            let factor = a[(row, col)] / d;
            if factor != 0.0 {
                for k in col..N {
                    a[(row, k)] -= factor * a[(col, k)];
                }
                for k in 0..M {
                    x[(row, k)] -= factor * x[(col, k)];
                }
            }
        }
    }
    for col in (0..N).rev() {
        let d = a[(col, col)];
        for k in 0..M {
            let mut value = x[(col, k)];
            for j in col + 1..N {
                value -= a[(col, j)] * x[(j, k)];
            }
            x[(col, k)] = value / d;
        }
    }
    Some(x)
}

/// Fallback if (V − U) were singular (it is not for ‖A‖ ≤ θ_m): scaled Taylor series.
fn taylor_exp<const N: usize>(a: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    let norm = one_norm(a);
    let squarings = if norm > 0.5 {
        (norm / 0.5).log2().ceil() as i32
    } else {
        0
    };
    let x = a * 2f64.powi(-squarings);
    let mut result = SMatrix::<f64, N, N>::identity();
    let mut term = SMatrix::<f64, N, N>::identity();
    for k in 1..=20 {
        term = term * x / k as f64;
        result += term;
    }
    for _ in 0..squarings {
        result = result * result;
    }
    result
}

/// Induced 1-norm: the largest absolute column sum.
pub fn one_norm<const R: usize, const C: usize>(a: &SMatrix<f64, R, C>) -> f64 {
    a.column_iter()
        .map(|c| c.iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, Matrix2, Matrix3};

    fn scrambled<const N: usize>(seed: u64, scale: f64) -> SMatrix<f64, N, N> {
        let mut s = seed;
        SMatrix::from_fn(|_, _| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * scale
        })
    }

    #[test]
    fn expm_matches_closed_forms() {
        // Rotation generator: exp([0 −ω; ω 0]t) is a rotation by ωt (norms across all degrees).
        for omega in [1e-4, 0.01, 0.2, 0.9, 2.0, 5.0, 40.0, 300.0] {
            let g = Matrix2::new(0.0, -omega, omega, 0.0);
            let r = expm(&g);
            let exact = Matrix2::new(omega.cos(), -omega.sin(), omega.sin(), omega.cos());
            assert!(
                (r - exact).abs().max() < 1e-12 * omega.max(1.0),
                "ω = {omega}: {}",
                r - exact
            );
        }
        // Nilpotent: exp(N) = I + N + N²/2.
        let n = Matrix3::new(0.0, 3.0, -7.0, 0.0, 0.0, 11.0, 0.0, 0.0, 0.0);
        let exact = Matrix3::identity() + n + n * n / 2.0;
        assert!((expm(&n) - exact).abs().max() < 1e-12);
        // Diagonal with a wide spread, and zero.
        let d = Matrix3::from_diagonal(&nalgebra::Vector3::new(-50.0, 0.0, 3.0));
        let e = expm(&d);
        assert!((e[(0, 0)] - (-50f64).exp()).abs() < 1e-30 && (e[(1, 1)] - 1.0).abs() < 1e-15);
        assert!((e[(2, 2)] / 3f64.exp() - 1.0).abs() < 1e-14);
        assert_eq!(expm(&Matrix3::zeros()), Matrix3::identity());
    }

    #[test]
    fn expm_agrees_with_nalgebra_exp_on_scrambled_matrices() {
        for (seed, scale) in [
            (1, 1e-3),
            (2, 0.05),
            (3, 0.3),
            (4, 1.0),
            (5, 3.0),
            (6, 20.0),
        ] {
            let a: SMatrix<f64, 13, 13> = scrambled(seed, scale);
            let ours = expm(&a);
            let theirs = DMatrix::from_column_slice(13, 13, a.as_slice()).exp();
            let diff = (DMatrix::from_column_slice(13, 13, ours.as_slice()) - &theirs)
                .abs()
                .max();
            assert!(
                diff <= 1e-13 * theirs.abs().max().max(1.0),
                "scale {scale}: {diff}"
            );
        }
    }

    #[test]
    fn expm_inverse_and_semigroup_properties_hold() {
        let a: SMatrix<f64, 8, 8> = scrambled(9, 2.0);
        let forward = expm(&a);
        let backward = expm(&(-a));
        assert!(
            (forward * backward - SMatrix::<f64, 8, 8>::identity())
                .abs()
                .max()
                < 1e-11
        );
        let half = expm(&(a * 0.5));
        assert!(((half * half) - forward).abs().max() < 1e-11 * forward.abs().max());
    }
}
