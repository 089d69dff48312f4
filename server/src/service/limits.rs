//! Caps on what one request may make the server store or read, checked before any work is done
//! for it: the trace points of a run, the bytes a submission stores, and the number of trace
//! reads decoded at once. CPU-heavy steps run on blocking threads ([`blocking`]), never on the
//! async runtime's, so a large request cannot stall `/healthz` or lease renewals.

use rovlab_sim::Scenario;
use rovlab_sim::experiment::trace::trace_columns;
use tokio::sync::OwnedSemaphorePermit;

use super::{Service, ServiceError};

/// Seconds a client is told to wait when the heavy reads are all taken or its quota is full.
pub const RETRY_AFTER_S: u64 = 1;

/// The trace points (rows × channels) a scenario's run can store: a row every
/// `trace_decimation` steps, plus the first and last.
pub fn trace_points(scenario: &Scenario) -> usize {
    let rows = scenario.steps() / scenario.simulation.trace_decimation.max(1) + 2;
    rows.saturating_mul(trace_columns().len())
}

/// Refuses a scenario whose trace would be over `max` points, naming the decimation (the knob
/// that shrinks the trace without changing the simulation). `context` says which run of a batch.
pub fn check_trace_points(
    scenario: &Scenario,
    max: usize,
    context: &str,
) -> Result<(), ServiceError> {
    let points = trace_points(scenario);
    if points <= max {
        return Ok(());
    }
    let channels = trace_columns().len();
    Err(ServiceError::invalid(
        "scenario.simulation.trace_decimation",
        format!(
            "the trace would hold {points} points ({} rows × {channels} channels), over this \
             server's {max}: raise simulation.trace_decimation, or lengthen step_s or shorten \
             duration_s{context}",
            points / channels
        ),
    ))
}

/// Refuses a submission that would store over `max` bytes, naming the field that crossed it.
pub fn check_stored_bytes(bytes: usize, max: usize, field: &str) -> Result<(), ServiceError> {
    if bytes <= max {
        return Ok(());
    }
    Err(ServiceError::invalid(
        field,
        format!(
            "the request would store over {max} bytes (its request, scenarios and run overrides), \
             this server's cap"
        ),
    ))
}

/// Runs `work` on a blocking thread.
pub async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, ServiceError> + Send + 'static,
) -> Result<T, ServiceError> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|error| ServiceError::Internal(format!("a blocking task failed: {error}")))?
}

impl Service {
    /// One of the `--max-concurrent-trace-reads` permits, held while a trace is read and sent;
    /// when all are taken the read is refused at once (503 with Retry-After) rather than queued.
    pub(crate) fn trace_read_permit(&self) -> Result<OwnedSemaphorePermit, ServiceError> {
        self.inner
            .trace_reads
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServiceError::Busy {
                retry_after_s: RETRY_AFTER_S,
            })
    }

    pub(super) fn client_quota(&self, queued: i64) -> ServiceError {
        ServiceError::ClientQuota {
            queued,
            limit: self.inner.config.max_queued_runs_per_client,
            retry_after_s: RETRY_AFTER_S,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trace_points_follow_duration_step_and_decimation() {
        let mut scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None)
            .expect("the paper preset");
        let channels = trace_columns().len();
        assert_eq!(trace_points(&scenario), (7000 + 2) * channels);
        scenario.simulation.trace_decimation = 10;
        assert_eq!(trace_points(&scenario), (700 + 2) * channels);
        scenario.simulation.trace_decimation = 1;
        scenario.simulation.step_s = 1e-5;
        scenario.simulation.duration_s = 20.0;
        let error = check_trace_points(&scenario, 10_000_000, "").unwrap_err();
        assert_eq!(error.field(), Some("scenario.simulation.trace_decimation"));
    }

    #[tokio::test]
    async fn a_trace_read_beyond_the_permits_is_refused_at_once_with_retry_after() {
        let dir = tempfile::tempdir().unwrap();
        let database = dir.path().join("rovlab.db");
        let store = crate::store::Store::open(&database, 1).await.unwrap();
        let mut config = crate::config::Config::with_database(&database);
        config.max_concurrent_trace_reads = 1;
        let service = Service::new(store, config);
        let held = service.trace_read_permit().unwrap();
        for error in [
            service
                .trace("run_x", Default::default())
                .await
                .unwrap_err(),
            service
                .trace_blocks("run_x", &Default::default())
                .await
                .err()
                .unwrap(),
        ] {
            assert_eq!(error, ServiceError::Busy { retry_after_s: 1 });
            let response =
                axum::response::IntoResponse::into_response(crate::api::error::ApiError(error));
            assert_eq!(response.status(), 503);
            assert_eq!(response.headers()["retry-after"], "1");
        }
        drop(held);
        // With the permit back, the read goes on (to the missing run).
        let error = service
            .trace("run_x", Default::default())
            .await
            .unwrap_err();
        assert!(matches!(error, ServiceError::NotFound { .. }), "{error:?}");
    }
}
