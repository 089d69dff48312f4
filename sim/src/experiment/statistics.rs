//! Statistics over Monte Carlo samples: a metric's summary, and the paired difference of two
//! controllers over common samples.
//!
//! Definitions (stated, so results can be checked independently):
//! - `mean` = Σx/n; `std` = √(Σ(x − mean)²/(n − 1)), the sample standard deviation.
//! - Percentile p (0 ≤ p ≤ 1) by linear interpolation between order statistics (Hyndman & Fan
//!   type 7, the default of numpy and R): with x sorted and 0-based, h = (n − 1)·p,
//!   q = x[⌊h⌋] + (h − ⌊h⌋)·(x[⌊h⌋ + 1] − x[⌊h⌋]).
//! - `ci95`: half-width of the 95 % confidence interval of the mean, Student t:
//!   t(0.975; n − 1)·std/√n.
//!
//! With n = 1, `std` and `ci95` are NaN (undefined); with n = 0 every figure is NaN.

use statrs::distribution::{Continuous as _, ContinuousCDF as _, StudentsT};

/// The names of a summary's figures, in table order.
pub const SUMMARY_STATS: [&str; 6] = ["mean", "std", "p5", "p50", "p95", "ci95"];

/// A metric summarised over samples (finite values only).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub count: usize,
    pub mean: f64,
    pub std: f64,
    pub p5: f64,
    pub p50: f64,
    pub p95: f64,
    pub ci95: f64,
}

impl Summary {
    /// The figure named as in [`SUMMARY_STATS`].
    pub fn stat(&self, name: &str) -> Option<f64> {
        Some(match name {
            "mean" => self.mean,
            "std" => self.std,
            "p5" => self.p5,
            "p50" => self.p50,
            "p95" => self.p95,
            "ci95" => self.ci95,
            _ => return None,
        })
    }
}

/// Summarises the finite entries of `values`; NaN and infinities are left out of every figure
/// and of `count`.
pub fn summarize(values: &[f64]) -> Summary {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let mean = if n == 0 {
        f64::NAN
    } else {
        sorted.iter().sum::<f64>() / n as f64
    };
    let std = sample_std(&sorted, mean);
    Summary {
        count: n,
        mean,
        std,
        p5: percentile(&sorted, 0.05),
        p50: percentile(&sorted, 0.50),
        p95: percentile(&sorted, 0.95),
        ci95: ci95_half_width(std, n),
    }
}

/// √(Σ(x − mean)²/(n − 1)); NaN below two values.
fn sample_std(values: &[f64], mean: f64) -> f64 {
    if values.len() < 2 {
        return f64::NAN;
    }
    let squares: f64 = values.iter().map(|v| (v - mean) * (v - mean)).sum();
    (squares / (values.len() - 1) as f64).sqrt()
}

/// Type-7 percentile of ascending `sorted` at `p` in [0, 1]; NaN when empty.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let Some(last) = sorted.len().checked_sub(1) else {
        return f64::NAN;
    };
    let h = last as f64 * p.clamp(0.0, 1.0);
    let below = h.floor() as usize;
    let above = (below + 1).min(last);
    sorted[below] + (h - below as f64) * (sorted[above] - sorted[below])
}

/// t(0.975; n − 1), the two-sided 95 % Student t quantile; NaN below two samples. statrs's
/// inverse (good to ~1e-10) is polished with Newton steps on its CDF, to full precision.
pub fn t_975(samples: usize) -> f64 {
    if samples < 2 {
        return f64::NAN;
    }
    let t = StudentsT::new(0.0, 1.0, (samples - 1) as f64).expect("freedom >= 1");
    let mut x = t.inverse_cdf(0.975);
    for _ in 0..3 {
        let step = (t.cdf(x) - 0.975) / t.pdf(x);
        if !step.is_finite() {
            break;
        }
        x -= step;
    }
    x
}

/// Half-width of the 95 % Student t interval of a mean of `n` samples with sample std `std`.
pub fn ci95_half_width(std: f64, n: usize) -> f64 {
    t_975(n) * std / (n as f64).sqrt()
}

/// The mean of a − b over the samples where both are finite, with its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedDifference {
    /// Common samples.
    pub count: usize,
    pub mean_a: f64,
    pub mean_b: f64,
    /// Mean of a − b.
    pub mean: f64,
    /// Half-width of the 95 % Student t interval of `mean`.
    pub ci95: f64,
}

impl PairedDifference {
    pub fn low(&self) -> f64 {
        self.mean - self.ci95
    }

    pub fn high(&self) -> f64 {
        self.mean + self.ci95
    }
}

/// Pairs `a[i]` with `b[i]` (the same sample index) and summarises the differences over the
/// indices where both are present and finite.
pub fn paired_difference(a: &[Option<f64>], b: &[Option<f64>]) -> PairedDifference {
    let pairs: Vec<(f64, f64)> = a
        .iter()
        .zip(b)
        .filter_map(|(a, b)| Some((a.filter(|v| v.is_finite())?, b.filter(|v| v.is_finite())?)))
        .collect();
    let n = pairs.len() as f64;
    let differences: Vec<f64> = pairs.iter().map(|(a, b)| a - b).collect();
    let summary = summarize(&differences);
    PairedDifference {
        count: pairs.len(),
        mean_a: pairs.iter().map(|(a, _)| a).sum::<f64>() / n,
        mean_b: pairs.iter().map(|(_, b)| b).sum::<f64>() / n,
        mean: summary.mean,
        ci95: summary.ci95,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Type 7 computed differently: the piecewise-linear curve through (k/(n − 1), x_k),
    /// evaluated by finding the segment that holds p.
    fn percentile_by_segments(values: &[f64], p: f64) -> f64 {
        let mut x = values.to_vec();
        x.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let n = x.len();
        if n == 1 {
            return x[0];
        }
        for k in 0..n - 1 {
            let (p0, p1) = (k as f64 / (n - 1) as f64, (k + 1) as f64 / (n - 1) as f64);
            if p >= p0 && p <= p1 {
                let w = (p - p0) / (p1 - p0);
                return x[k] * (1.0 - w) + x[k + 1] * w;
            }
        }
        unreachable!()
    }

    fn pseudo_random(n: usize) -> Vec<f64> {
        // A fixed, irregular sample: fractional parts of k·φ scaled, plus a trend.
        (0..n)
            .map(|k| ((k as f64 * 0.618_033_988_749_895).fract() - 0.3) * 7.0 + k as f64 * 1e-3)
            .collect()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + b.abs())
    }

    #[test]
    fn the_summary_matches_an_independent_computation() {
        for n in [2, 3, 7, 20, 101, 1000] {
            let values = pseudo_random(n);
            let s = summarize(&values);
            // Mean and variance via the shifted one-pass formula, a different algorithm.
            let shift = values[0];
            let (sum, sum_sq) = values.iter().fold((0.0, 0.0), |(a, b), v| {
                (a + (v - shift), b + (v - shift) * (v - shift))
            });
            let mean = shift + sum / n as f64;
            let variance = (sum_sq - sum * sum / n as f64) / (n - 1) as f64;
            assert_eq!(s.count, n);
            assert!(close(s.mean, mean), "n={n}: {} vs {mean}", s.mean);
            assert!(close(s.std, variance.sqrt()), "n={n}");
            for (p, got) in [(0.05, s.p5), (0.5, s.p50), (0.95, s.p95)] {
                let want = percentile_by_segments(&values, p);
                assert!(close(got, want), "n={n} p={p}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn percentiles_of_one_to_101_are_exact() {
        let values: Vec<f64> = (1..=101).rev().map(f64::from).collect();
        let s = summarize(&values);
        assert_eq!((s.p5, s.p50, s.p95), (6.0, 51.0, 96.0));
    }

    #[test]
    fn the_ci_uses_student_t() {
        // Closed forms: ν = 1: tan(π(p − ½)); ν = 2: (2p − 1)/√(2p(1 − p)).
        let p = 0.975f64;
        assert!(close(t_975(2), (std::f64::consts::PI * (p - 0.5)).tan()));
        assert!(close(
            t_975(3),
            (2.0 * p - 1.0) / (2.0 * p * (1.0 - p)).sqrt()
        ));
        // ν = 4: 2√(cos(θ/3)/√α − 1) with α = 4p(1 − p), θ = arccos(√α).
        let alpha = 4.0 * p * (1.0 - p);
        let theta = alpha.sqrt().acos();
        let nu4 = 2.0 * ((theta / 3.0).cos() / alpha.sqrt() - 1.0).sqrt();
        assert!(close(t_975(5), nu4), "{} vs {nu4}", t_975(5));
        // t(0.975; 9) = 2.262157163... (tables).
        assert!((t_975(10) - 2.262_157_162_8).abs() < 1e-8);
        // Large n tends to the normal quantile 1.959964.
        assert!((t_975(100_000) - 1.959_964).abs() < 1e-4);
        let s = summarize(&[1.0, 2.0, 3.0, 4.0]);
        let want = 3.182_446_305_284_263 * (5.0f64 / 3.0).sqrt() / 2.0;
        assert!(close(s.ci95, want), "{} vs {want}", s.ci95);
    }

    #[test]
    fn non_finite_values_are_left_out_and_small_samples_are_nan() {
        let s = summarize(&[f64::NAN, 2.0, f64::INFINITY]);
        assert_eq!(s.count, 1);
        assert_eq!(s.mean, 2.0);
        assert!(s.std.is_nan() && s.ci95.is_nan());
        assert!(summarize(&[]).mean.is_nan());
    }

    #[test]
    fn the_paired_difference_uses_common_samples_only() {
        let a = [Some(3.0), Some(5.0), None, Some(10.0), Some(f64::NAN)];
        let b = [Some(1.0), Some(2.0), Some(4.0), Some(6.0), Some(1.0)];
        let d = paired_difference(&a, &b);
        assert_eq!(d.count, 3);
        // Differences 2, 3, 4: mean 3, std 1, half-width t(0.975; 2)/√3.
        assert!(close(d.mean, 3.0));
        // t(0.975; 2) = 0.95/√(2·0.975·0.025) (closed form).
        let want = 0.95 / (2.0f64 * 0.975 * 0.025).sqrt() / 3f64.sqrt();
        assert!(close(d.ci95, want), "{} vs {want}", d.ci95);
        assert!(close(d.mean_a, 6.0) && close(d.mean_b, 3.0));
        assert!(d.low() < 3.0 && d.high() > 3.0);
    }
}
