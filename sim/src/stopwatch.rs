//! The core's one clock.
//!
//! Compute time (the loop's wall time, controller calls, MPC solves, identifications) is measured
//! and reported, never fed back into a result, so every run stays a function of its inputs. Only
//! this module reads `std::time`; the simulation starts one [`Stopwatch`] per run and passes it to
//! the controllers in their [`ControllerContext`](crate::control::ControllerContext).

use std::time::Instant;

#[derive(Debug, Clone, Copy)]
pub struct Stopwatch {
    origin: Instant,
}

impl Stopwatch {
    pub fn start() -> Self {
        Self {
            origin: Instant::now(),
        }
    }

    /// Seconds since [`Self::start`].
    pub fn seconds(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }

    /// Seconds since an earlier reading `since` of this stopwatch.
    pub fn seconds_since(&self, since: f64) -> f64 {
        self.seconds() - since
    }
}

impl Default for Stopwatch {
    /// Started now.
    fn default() -> Self {
        Self::start()
    }
}
