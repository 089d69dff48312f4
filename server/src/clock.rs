//! Wall-clock time as the store keeps it (Unix milliseconds) and as the API shows it (RFC 3339,
//! rendered by `jiff`), and identifiers that sort by creation time (UUIDv7, by `uuid`).

use std::time::{SystemTime, UNIX_EPOCH};

use jiff::Timestamp;
use uuid::Uuid;

pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// `2026-12-13T09:24:05.123Z` for Unix milliseconds (UTC). Times outside jiff's range (years
/// -9999 to 9999), which no stored time reaches, render as the epoch.
pub fn rfc3339(ms: i64) -> String {
    Timestamp::from_millisecond(ms)
        .unwrap_or(Timestamp::UNIX_EPOCH)
        .strftime("%Y-%m-%dT%H:%M:%S%.3fZ")
        .to_string()
}

/// A new identifier `{prefix}_{uuid}`: a UUIDv7 as 32 lowercase hex digits, whose first 12 are
/// the milliseconds since the epoch, so identifiers sort by creation as text. Its 74 other bits
/// are random (with a per-process counter keeping ids of one millisecond in order), so API
/// replicas sharing one database do not collide.
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{}", Uuid::now_v7().simple())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_render_as_rfc3339_utc() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400_000), "2000-02-29T00:00:00.000Z");
        assert_eq!(rfc3339(1_797_153_845_123), "2026-12-13T09:24:05.123Z");
        assert_eq!(rfc3339(-1), "1969-12-31T23:59:59.999Z");
    }

    #[test]
    fn identifiers_do_not_repeat() {
        let ids: std::collections::HashSet<String> = (0..10_000).map(|_| new_id("run")).collect();
        assert_eq!(ids.len(), 10_000);
    }

    #[test]
    fn identifiers_sort_by_creation_time_and_carry_it() {
        let ids: Vec<String> = (0..1000).map(|_| new_id("run")).collect();
        assert!(ids.windows(2).all(|pair| pair[0] < pair[1]), "in order");
        let before = now_ms();
        let id = new_id("exp");
        let hex = id.strip_prefix("exp_").unwrap();
        assert_eq!(hex.len(), 32);
        let ms = i64::from_str_radix(&hex[..12], 16).unwrap();
        assert!(
            (ms - before).abs() < 1000,
            "the first 48 bits are the creation time"
        );
    }
}
