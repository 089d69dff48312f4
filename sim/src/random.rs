//! Seeded random streams. Every random quantity of a run (each sensor's noise, the current) draws
//! from its own ChaCha8 stream, keyed by the scenario's top-level `seed` and a fixed stream id, so a
//! run is bit-reproducible from its stored scenario on any machine and adding a sensor does not
//! shift another's noise. Nothing here reads the OS or a thread-local generator.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_distr::{Distribution, Open01, StandardNormal};

/// Stream id of the ocean current.
pub const CURRENT_STREAM: u64 = 1;
/// Stream ids of sensors: `SENSOR_STREAM_BASE + kind·SENSOR_KIND_STRIDE + occurrence`, so a sensor
/// keeps its stream when sensors of other kinds are added or reordered.
pub const SENSOR_STREAM_BASE: u64 = 1 << 16;
pub const SENSOR_KIND_STRIDE: u64 = 1 << 8;

/// One independent stream of standard normal and uniform draws.
#[derive(Debug, Clone)]
pub struct RandomStream {
    rng: ChaCha8Rng,
}

impl RandomStream {
    /// Stream `stream` of the generator keyed by `seed` (ChaCha's 64-bit stream counter: streams of
    /// one seed never overlap).
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Self { rng }
    }

    /// A draw from N(0, 1).
    pub fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// A draw from the open interval (0, 1).
    pub fn uniform(&mut self) -> f64 {
        Open01.sample(&mut self.rng)
    }
}

/// The stream id of the `occurrence`-th sensor of kind number `kind`.
pub fn sensor_stream(kind: u64, occurrence: u64) -> u64 {
    SENSOR_STREAM_BASE + kind * SENSOR_KIND_STRIDE + occurrence
}

#[cfg(test)]
mod tests {
    use super::*;

    fn draws(seed: u64, stream: u64) -> Vec<f64> {
        let mut s = RandomStream::new(seed, stream);
        (0..64).map(|_| s.normal()).collect()
    }

    #[test]
    fn a_stream_is_a_function_of_seed_and_id() {
        assert_eq!(draws(7, 3), draws(7, 3));
        assert_ne!(draws(7, 3), draws(8, 3));
        assert_ne!(draws(7, 3), draws(7, 4));
    }

    #[test]
    fn standard_normal_draws_have_unit_variance() {
        let mut s = RandomStream::new(42, CURRENT_STREAM);
        let n = 100_000;
        let x: Vec<f64> = (0..n).map(|_| s.normal()).collect();
        let mean = x.iter().sum::<f64>() / n as f64;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        // 99.9 % bounds: mean ±3.29/√n, variance ±3.29·√(2/n).
        assert!(mean.abs() < 3.29 / (n as f64).sqrt(), "{mean}");
        assert!((var - 1.0).abs() < 3.29 * (2.0 / n as f64).sqrt(), "{var}");
    }

    #[test]
    fn sensor_streams_of_different_kinds_never_collide() {
        assert_ne!(sensor_stream(0, 1), sensor_stream(1, 0));
        assert_ne!(sensor_stream(2, 0), CURRENT_STREAM);
    }
}
