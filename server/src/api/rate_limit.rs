//! Requests per client: `burst` at once, then `rate` per second, by `governor`'s GCRA (a token
//! bucket without a timer).
//!
//! Clients are told apart by their API token when they give a valid one, by their IP address
//! otherwise (failed authentication included, so guessing tokens is limited too). Over the limit
//! a request gets 429 with `Retry-After` (gRPC RESOURCE_EXHAUSTED with `retry-after`) before any
//! work is done for it.

use std::net::IpAddr;
use std::num::NonZeroU32;
use std::time::Duration;

use governor::clock::{Clock, DefaultClock};
use governor::middleware::NoOpMiddleware;
use governor::state::keyed::DashMapStateStore;
use governor::{Quota, RateLimiter as Governor};

use crate::service::ServiceError;

/// Whose allowance a request draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClientKey {
    /// The SHA-256 of a valid token.
    Token([u8; 32]),
    /// The peer's address (None when the connection's address is unknown).
    Address(Option<IpAddr>),
}

/// Beyond this many clients, those whose allowance has refilled are forgotten.
const MAX_TRACKED_CLIENTS: usize = 10_000;

pub struct RateLimiter<C: Clock = DefaultClock> {
    governor: Governor<ClientKey, DashMapStateStore<ClientKey>, C, NoOpMiddleware<C::Instant>>,
    clock: C,
}

/// The quota of `rate_per_second` (more than 0; [`crate::config::Config::validate`] bounds it)
/// with bursts of `burst`.
fn quota(rate_per_second: f64, burst: u32) -> Quota {
    let period = Duration::from_secs_f64(1.0 / rate_per_second).max(Duration::from_nanos(1));
    Quota::with_period(period)
        .expect("a period of at least 1 ns")
        .allow_burst(NonZeroU32::new(burst.max(1)).expect("at least 1"))
}

impl RateLimiter {
    pub fn new(rate_per_second: f64, burst: u32) -> Self {
        Self::with_clock(rate_per_second, burst, DefaultClock::default())
    }
}

impl<C: Clock + Clone> RateLimiter<C> {
    fn with_clock(rate_per_second: f64, burst: u32, clock: C) -> Self {
        RateLimiter {
            governor: Governor::dashmap_with_clock(quota(rate_per_second, burst), clock.clone()),
            clock,
        }
    }

    /// Takes one request from the client's allowance, or says how long until one is there.
    pub fn check(&self, key: ClientKey) -> Result<(), ServiceError> {
        if self.governor.len() >= MAX_TRACKED_CLIENTS {
            self.governor.retain_recent();
        }
        self.governor.check_key(&key).map_err(|not_until| {
            let wait = not_until.wait_time_from(self.clock.now());
            ServiceError::RateLimited {
                retry_after_s: wait.as_secs_f64().ceil().max(1.0) as u64,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use governor::clock::FakeRelativeClock;

    const ALICE: ClientKey = ClientKey::Address(Some(IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)));
    const BOB: ClientKey = ClientKey::Token([7; 32]);

    #[test]
    fn a_burst_passes_then_the_rate_holds_per_client() {
        let clock = FakeRelativeClock::default();
        let limiter = RateLimiter::with_clock(2.0, 3, clock.clone());
        for _ in 0..3 {
            assert!(limiter.check(ALICE).is_ok());
        }
        let refused = limiter.check(ALICE).unwrap_err();
        assert_eq!(refused, ServiceError::RateLimited { retry_after_s: 1 });
        // Bob has his own allowance.
        assert!(limiter.check(BOB).is_ok());
        // Half a second brings back one request at 2/s.
        clock.advance(Duration::from_millis(500));
        assert!(limiter.check(ALICE).is_ok());
        assert!(limiter.check(ALICE).is_err());
    }

    #[test]
    fn retry_after_covers_the_wait_for_one_request() {
        let limiter = RateLimiter::with_clock(0.1, 1, FakeRelativeClock::default());
        assert!(limiter.check(ALICE).is_ok());
        assert_eq!(
            limiter.check(ALICE).unwrap_err(),
            ServiceError::RateLimited { retry_after_s: 10 }
        );
    }
}
