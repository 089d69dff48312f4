//! The durable run queue: claims with leases, renewals, results stored exactly once, and the
//! return of expired leases to the queue.
//!
//! Life of a run: `queued` → (claim) `running` → `done` | `failed` | `cancelled`. A claim is one
//! `UPDATE ... RETURNING` (a write transaction of its own); it sets a fresh claim token and a lease and
//! counts an attempt. Every later transition of that run names the token in its `WHERE`, so a
//! worker whose lease expired (and whose run was claimed again) can neither renew nor store
//! results: a run's results are written once, by the holder of its current claim, in the same
//! transaction that ends it (and the primary keys of `metrics` and `traces` forbid a second copy).

use std::sync::Arc;
use std::time::Duration;

use sqlx::Row;

use crate::clock::{new_id, now_ms};
use crate::domain::{RunOutcome, RunStatus, TraceRetention};
use crate::store::{
    DbResult, MetricRow, NewRun, Store, TraceFiles, controller_key, file_bytes, file_name,
    push_trace, trace_retention,
};
use crate::trace_codec::{self, EncodedTrace};

/// The SQLite store behind `$store`, or else the same call on the PostgreSQL one
/// (`store/postgres_queue.rs`).
macro_rules! sqlite_or {
    ($store:ident, $pg:ident => $call:expr) => {
        let $store = match $store {
            Store::Sqlite(store) => store,
            Store::Postgres($pg) => return $call.await,
        };
    };
}

/// A run held by a worker.
#[derive(Debug, Clone, PartialEq)]
pub struct Claim {
    pub run_id: String,
    pub token: String,
    pub attempt: i64,
    pub scenario_json: String,
    pub duration_s: f64,
    /// How much of the trace to store with the result.
    pub trace: TraceRetention,
}

/// A series reported with a run, encoded like trace chunks.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedSeries {
    pub name: String,
    pub points: usize,
    pub time: Vec<u8>,
    pub value: Vec<u8>,
}

/// How a claimed run ended, with everything to store about it.
#[derive(Debug, Clone)]
pub struct FinishedRun {
    pub status: RunStatus,
    pub outcome: Option<RunOutcome>,
    pub outcome_time_s: Option<f64>,
    pub error: Option<String>,
    pub wall_time_s: f64,
    pub progress: f64,
    pub metrics: Vec<MetricRow>,
    pub trace: Option<EncodedTrace>,
    /// Every how many rows of the simulation one was kept in `trace` (1: all).
    pub trace_decimation: u32,
    pub series: Vec<EncodedSeries>,
}

/// Result of a lease renewal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Renewal {
    Renewed {
        cancel_requested: bool,
    },
    /// The claim is no longer ours (the lease expired and the run was re-queued or ended).
    Lost,
}

/// What [`reap_expired`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reaped {
    pub requeued: Vec<String>,
    pub failed: Vec<String>,
    pub cancelled: Vec<String>,
}

impl Reaped {
    pub fn is_empty(&self) -> bool {
        self.requeued.is_empty() && self.failed.is_empty() && self.cancelled.is_empty()
    }
}

fn lease_end(lease: Duration) -> i64 {
    now_ms() + lease.as_millis() as i64
}

/// Claims the oldest queued run, if any, as [`default_worker_name`].
pub async fn claim(store: &Store, lease: Duration) -> DbResult<Option<Claim>> {
    claim_beyond(store, lease, 0).await
}

/// `hostname:pid`: what a worker is called unless `--name` says otherwise.
pub fn default_worker_name() -> String {
    let mut buffer = [0u8; 256];
    // SAFETY: the buffer is writable for its whole length; the name is NUL-terminated within it.
    let named = unsafe { libc::gethostname(buffer.as_mut_ptr().cast(), buffer.len()) } == 0;
    let end = buffer.iter().position(|&b| b == 0).unwrap_or(0);
    let host = match named {
        true if end > 0 => String::from_utf8_lossy(&buffer[..end]).into_owned(),
        _ => "localhost".to_string(),
    };
    format!("{host}:{}", std::process::id())
}

/// Claims the oldest queued run when more than `keep_queued` runs are queued (so a busy worker
/// taking its next run ahead leaves the last ones to idle workers), as [`default_worker_name`].
pub async fn claim_beyond(
    store: &Store,
    lease: Duration,
    keep_queued: usize,
) -> DbResult<Option<Claim>> {
    claim_beyond_as(store, lease, keep_queued, &default_worker_name()).await
}

/// [`claim_beyond`], recording `worker` as the one that runs this attempt.
pub async fn claim_beyond_as(
    store: &Store,
    lease: Duration,
    keep_queued: usize,
    worker: &str,
) -> DbResult<Option<Claim>> {
    sqlite_or!(store, pg => pg.claim(lease, keep_queued, worker));
    let token = new_id("claim");
    // One statement, so one trip to the writer's thread and one implicit write transaction (a
    // writing statement takes the write lock before it reads, as `BEGIN IMMEDIATE` does). The
    // attempt's `run_attempts` row is written by the trigger `run_attempts_on_claim`.
    let row = sqlx::query(
        "UPDATE runs SET status = 'running', claim_token = ?, lease_expires_ms = ?, attempts = attempts + 1, \
         started_ms = ?, progress = 0, worker = ? \
         WHERE seq = (SELECT seq FROM runs WHERE status = 'queued' ORDER BY seq LIMIT 1) \
         AND (SELECT COUNT(*) FROM (SELECT 1 FROM runs WHERE status = 'queued' LIMIT ?)) > ? \
         RETURNING id, attempts, scenario_json, scenario_patch_json, duration_s, keep_trace, trace_decimate, \
         (SELECT base_scenario_json FROM experiments WHERE experiments.id = runs.experiment_id) AS base_scenario_json",
    )
    .bind(&token)
    .bind(lease_end(lease))
    .bind(now_ms())
    .bind(worker)
    .bind(keep_queued as i64 + 1)
    .bind(keep_queued as i64)
    .fetch_optional(store.writer())
    .await?;
    let Some(row) = row else {
        return Ok(None);
    };
    let patch: Option<String> = row.try_get("scenario_patch_json")?;
    let base: Option<String> = row.try_get("base_scenario_json")?;
    let scenario_json = match (patch, base) {
        (Some(patch), Some(base)) => crate::scenario_patch::rebuild(&base, &patch)
            .map_err(|error| sqlx::Error::Decode(error.into()))?,
        (Some(_), None) => {
            return Err(sqlx::Error::Decode(
                "a run stored as a patch has no base scenario".into(),
            ));
        }
        (None, _) => row.try_get("scenario_json")?,
    };
    Ok(Some(Claim {
        run_id: row.try_get("id")?,
        token,
        attempt: row.try_get("attempts")?,
        scenario_json,
        duration_s: row.try_get("duration_s")?,
        trace: trace_retention(row.try_get("keep_trace")?, row.try_get("trace_decimate")?),
    }))
}

/// Inserts a run already claimed, for a controller that is not in a worker's hands but in a
/// client's (an external run over `Cosim.Control`): it starts `running` with a fresh claim and
/// lease, attempt 1, so no worker takes it; from then on it is renewed and finished like any
/// claim ([`renew`], [`finish`]). Should its server die, the lease expires and a worker fails it.
pub async fn insert_running(
    store: &Store,
    run: &NewRun,
    client: Option<&str>,
    lease: Duration,
    worker: &str,
) -> DbResult<Claim> {
    sqlite_or!(store, pg => pg.insert_running(run, client, lease, worker));
    let token = new_id("claim");
    let now = now_ms();
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let seq: i64 = sqlx::query_scalar(
        "INSERT INTO runs (id, label, name, tags_json, controller, controller_key, scenario_json, \
         scenario_hash, code_version, duration_s, created_ms, client, keep_trace, trace_decimate, status, \
         claim_token, lease_expires_ms, attempts, started_ms, progress, worker, seed) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, 1, ?, 0, ?, ?) RETURNING seq",
    )
    .bind(&run.id)
    .bind(&run.label)
    .bind(&run.name)
    .bind(serde_json::to_string(&run.tags).unwrap_or_else(|_| "[]".into()))
    .bind(&run.controller)
    .bind(controller_key(&run.controller))
    .bind(&run.scenario_json)
    .bind(&run.scenario_hash)
    .bind(&run.code_version)
    .bind(run.duration_s)
    .bind(now)
    .bind(client)
    .bind(run.trace.stride().is_some())
    .bind(i64::from(run.trace.stride().unwrap_or(1)))
    .bind(&token)
    .bind(lease_end(lease))
    .bind(now)
    .bind(worker)
    .bind(crate::store::seed_text(run.seed))
    .fetch_one(&mut *tx)
    .await?;
    for tag in &run.tags {
        sqlx::query("INSERT OR IGNORE INTO run_tags (run_seq, tag) VALUES (?, ?)")
            .bind(seq)
            .bind(tag)
            .execute(&mut *tx)
            .await?;
    }
    sqlx::query(
        "INSERT INTO run_attempts (run_id, attempt, worker, claimed_ms) VALUES (?, 1, ?, ?)",
    )
    .bind(&run.id)
    .bind(worker)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(running_claim(run, token))
}

/// The claim of a run inserted already running (attempt 1).
pub(crate) fn running_claim(run: &NewRun, token: String) -> Claim {
    Claim {
        run_id: run.id.clone(),
        token,
        attempt: 1,
        scenario_json: run.scenario_json.clone(),
        duration_s: run.duration_s,
        trace: run.trace,
    }
}

/// Extends the lease of a claim and records its progress; tells whether cancellation was asked.
pub async fn renew(
    store: &Store,
    claim: &Claim,
    lease: Duration,
    progress: f64,
) -> DbResult<Renewal> {
    sqlite_or!(store, pg => pg.renew(claim, lease, progress));
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let cancel: Option<i64> = sqlx::query_scalar(
        "UPDATE runs SET lease_expires_ms = ?, progress = ? WHERE id = ? AND claim_token = ? AND status = 'running' \
         RETURNING cancel_requested",
    )
    .bind(lease_end(lease))
    .bind(progress)
    .bind(&claim.run_id)
    .bind(&claim.token)
    .fetch_optional(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(match cancel {
        Some(flag) => Renewal::Renewed {
            cancel_requested: flag != 0,
        },
        None => Renewal::Lost,
    })
}

/// Ends a claimed run and stores its results, all in one transaction. Returns false (storing
/// nothing) when the claim is no longer current.
pub async fn finish(store: &Store, claim: &Claim, finished: &FinishedRun) -> DbResult<bool> {
    Ok(finish_many(store, &[(claim, finished)]).await?[0])
}

/// Ends several claimed runs and stores their results in one transaction (a group commit: one
/// `BEGIN IMMEDIATE` and one WAL commit for all). Per run, true when stored; false (nothing
/// written for it) when its claim is no longer current. An error stores none of them.
///
/// On SQLite each trace's chunks are in a file of its own ([`write_trace_file`]), durable before
/// the transaction that names it commits: one a caller has not written yet is written here (on
/// this thread); the file of a result whose claim is no longer current is removed.
pub async fn finish_many(store: &Store, results: &[(&Claim, &FinishedRun)]) -> DbResult<Vec<bool>> {
    sqlite_or!(store, pg => pg.finish_many(results));
    for (claim, finished) in results {
        if let Some(trace) = &finished.trace {
            ensure_trace_file(store.trace_files(), claim, trace)?;
        }
    }
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let mut stored = Vec::with_capacity(results.len());
    for (claim, finished) in results {
        stored.push(write_finished(&mut tx, claim, finished).await?);
    }
    tx.commit().await?;
    let discarded: Vec<String> = results
        .iter()
        .zip(&stored)
        .filter(|((_, finished), stored)| !**stored && finished.trace.is_some())
        .map(|((claim, _), _)| trace_file_of(claim))
        .collect();
    store.remove_trace_files(discarded).await;
    Ok(stored)
}

/// The file of the trace `claim`'s attempt stores.
fn trace_file_of(claim: &Claim) -> String {
    file_name(&claim.run_id, &claim.token)
}

/// Writes `trace`'s file unless it is already written whole.
fn ensure_trace_file(files: &TraceFiles, claim: &Claim, trace: &EncodedTrace) -> DbResult<()> {
    let file = trace_file_of(claim);
    if !files.is_written(&file, file_bytes(trace)) {
        files.write(&file, trace)?;
    }
    Ok(())
}

/// Removes the trace file an attempt wrote for a result it will not store (its claim was lost).
pub async fn remove_trace_file(store: &Store, claim: &Claim) {
    if let Store::Sqlite(store) = store {
        store.remove_trace_files(vec![trace_file_of(claim)]).await;
    }
}

/// Writes the file of a finished run's trace durably (SQLite; nothing to do on PostgreSQL or
/// without a trace), on a blocking thread: workers call it before handing the result to the
/// group commit, so neither the file's writing nor its fsync is the writer's. A failure is an
/// I/O error, a storage fault like a refused SQL write (the result is kept and retried).
pub async fn write_trace_file(
    store: &Store,
    claim: &Arc<Claim>,
    finished: &Arc<FinishedRun>,
) -> DbResult<()> {
    let (Store::Sqlite(store), Some(_)) = (store, &finished.trace) else {
        return Ok(());
    };
    let files = store.trace_files().clone();
    let (claim, finished) = (claim.clone(), finished.clone());
    tokio::task::spawn_blocking(move || {
        let trace = finished.trace.as_ref().expect("checked above");
        ensure_trace_file(&files, &claim, trace)
    })
    .await
    .map_err(|error| sqlx::Error::Io(std::io::Error::other(error)))?
}

/// Ends one run inside the caller's transaction, when `claim` still holds it.
async fn write_finished(
    tx: &mut sqlx::SqliteConnection,
    claim: &Claim,
    finished: &FinishedRun,
) -> DbResult<bool> {
    let updated = sqlx::query(
        "UPDATE runs SET status = ?, outcome = ?, outcome_time_s = ?, error = ?, wall_time_s = ?, progress = ?, \
         finished_ms = ?, claim_token = NULL, lease_expires_ms = NULL \
         WHERE id = ? AND claim_token = ? AND status = 'running'",
    )
    .bind(finished.status.as_str())
    .bind(finished.outcome.map(RunOutcome::as_str))
    .bind(finished.outcome_time_s)
    .bind(&finished.error)
    .bind(finished.wall_time_s)
    .bind(finished.progress)
    .bind(now_ms())
    .bind(&claim.run_id)
    .bind(&claim.token)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    if updated != 1 {
        return Ok(false);
    }
    if let Some(mut rows) = result_rows(claim, finished) {
        rows.build().execute(&mut *tx).await?;
    }
    Ok(true)
}

/// The statements that store a run's metrics, trace and series, as one script (one trip to the
/// writer connection's thread, where a statement each was one trip each); `None` when there is
/// nothing to store. Multi-row INSERTs: 200 metrics and 100 chunks a statement.
fn result_rows(claim: &Claim, finished: &FinishedRun) -> Option<sqlx::QueryBuilder<sqlx::Sqlite>> {
    let run_id = claim.run_id.as_str();
    if finished.metrics.is_empty() && finished.trace.is_none() && finished.series.is_empty() {
        return None;
    }
    let mut sql = sqlx::QueryBuilder::<sqlx::Sqlite>::new("");
    for batch in finished.metrics.chunks(200) {
        sql.push("INSERT INTO metrics (run_id, units, name, value) ");
        sql.push_values(batch, |mut row, metric| {
            row.push_bind(run_id.to_string())
                .push_bind(if metric.paper { "paper" } else { "si" })
                .push_bind(metric.name.clone())
                .push_bind(metric.value);
        });
        sql.push(";\n");
    }
    if let Some(trace) = &finished.trace {
        push_trace(
            &mut sql,
            run_id,
            trace,
            trace_codec::ENCODING,
            finished.trace_decimation,
            &trace_file_of(claim),
        );
    }
    if !finished.series.is_empty() {
        sql.push("INSERT INTO run_series (run_id, name, points, time, value) ");
        sql.push_values(&finished.series, |mut row, series| {
            row.push_bind(run_id.to_string())
                .push_bind(series.name.clone())
                .push_bind(series.points as i64)
                .push_bind(series.time.clone())
                .push_bind(series.value.clone());
        });
        sql.push(";\n");
    }
    Some(sql)
}

/// Hands a claimed run back to the queue (graceful shutdown): the attempt is not counted, and a
/// run whose cancellation was asked ends cancelled instead.
pub async fn release(store: &Store, claim: &Claim) -> DbResult<bool> {
    sqlite_or!(store, pg => pg.release(claim));
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let updated = sqlx::query(
        "UPDATE runs SET status = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'queued' END, \
         finished_ms = CASE WHEN cancel_requested = 1 THEN ? ELSE NULL END, \
         attempts = MAX(attempts - 1, 0), progress = 0, claim_token = NULL, lease_expires_ms = NULL \
         WHERE id = ? AND claim_token = ? AND status = 'running'",
    )
    .bind(now_ms())
    .bind(&claim.run_id)
    .bind(&claim.token)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    Ok(updated == 1)
}

/// Returns runs whose lease expired (their worker died or hung) to the queue; a run claimed
/// `max_attempts` times is marked failed instead, and one whose cancellation was asked, cancelled.
pub async fn reap_expired(store: &Store, max_attempts: u32) -> DbResult<Reaped> {
    reap_expired_noting(store, max_attempts, None).await
}

/// Takes back the attempt of claims that lapsed because the storage refused their writes (their
/// worker could not renew, or could not store the result before the lease ended): the storage
/// failed, not the run. Only claims whose lease has expired are changed (the reaper re-queues
/// them next), with `cause` as their error until they run again. Returns the claim tokens to
/// look at again later: those still held under a live lease.
pub async fn refund_attempts(
    store: &Store,
    tokens: &[String],
    cause: &str,
) -> DbResult<Vec<String>> {
    sqlite_or!(store, pg => pg.refund_attempts(tokens, cause));
    let now = now_ms();
    let error = format!("its worker could not write to the database ({cause}); queued again");
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    let mut later = Vec::new();
    for token in tokens {
        let refunded = sqlx::query(
            "UPDATE runs SET attempts = MAX(attempts - 1, 0), error = ? \
             WHERE claim_token = ? AND status = 'running' AND lease_expires_ms < ?",
        )
        .bind(&error)
        .bind(token)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if refunded == 0 {
            let held: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM runs WHERE claim_token = ? AND status = 'running'",
            )
            .bind(token)
            .fetch_one(&mut *tx)
            .await?;
            if held > 0 {
                later.push(token.clone());
            }
        }
    }
    tx.commit().await?;
    Ok(later)
}

/// [`reap_expired`], with `note` appended to the error of runs marked failed (the last storage
/// fault, which may be why their workers stopped renewing).
pub async fn reap_expired_noting(
    store: &Store,
    max_attempts: u32,
    note: Option<&str>,
) -> DbResult<Reaped> {
    sqlite_or!(store, pg => pg.reap_expired_noting(max_attempts, note));
    let now = now_ms();
    let mut tx = store.writer().begin_with("BEGIN IMMEDIATE").await?;
    // The trace files the expired attempts may have written: their claims end here, so no row
    // will ever name those files (a worker still holding one finds its claim gone and removes
    // its file itself).
    let expired: Vec<(String, String)> = sqlx::query_as(
        "SELECT id, claim_token FROM runs WHERE status = 'running' AND lease_expires_ms < ?",
    )
    .bind(now)
    .fetch_all(&mut *tx)
    .await?;
    let rows = sqlx::query(
        "UPDATE runs SET \
           status = CASE WHEN cancel_requested = 1 THEN 'cancelled' WHEN attempts >= ?1 THEN 'failed' ELSE 'queued' END, \
           error = CASE WHEN cancel_requested = 0 AND attempts >= ?1 \
                   THEN 'its worker stopped renewing its lease ' || attempts || ' times' || COALESCE(?3, '') ELSE error END, \
           finished_ms = CASE WHEN cancel_requested = 1 OR attempts >= ?1 THEN ?2 ELSE NULL END, \
           progress = 0, claim_token = NULL, lease_expires_ms = NULL \
         WHERE status = 'running' AND lease_expires_ms < ?2 \
         RETURNING id, status",
    )
    .bind(i64::from(max_attempts))
    .bind(now)
    .bind(note)
    .fetch_all(&mut *tx)
    .await?;
    tx.commit().await?;
    let files = expired
        .iter()
        .map(|(run_id, token)| file_name(run_id, token))
        .collect();
    store.remove_trace_files(files).await;
    let mut reaped = Reaped::default();
    for row in rows {
        let id: String = row.try_get("id")?;
        let status: String = row.try_get("status")?;
        match status.as_str() {
            "queued" => reaped.requeued.push(id),
            "failed" => reaped.failed.push(id),
            _ => reaped.cancelled.push(id),
        }
    }
    Ok(reaped)
}

/// Runs waiting in the queue.
pub async fn depth(store: &Store) -> DbResult<i64> {
    sqlite_or!(store, pg => pg.depth());
    let mut connection = store.writer().acquire().await?;
    crate::store::queued_runs(&mut connection).await
}
