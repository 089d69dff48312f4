//! The queue's transitions on PostgreSQL, with the guarantees of [`crate::queue`] across hosts:
//! a claim is one `UPDATE ... WHERE seq = (SELECT ... FOR UPDATE SKIP LOCKED)` (oldest first; two
//! workers never take the same row, and neither waits for the other's lock); every later write
//! names the claim token (fencing), so a worker whose lease expired stores nothing; the reaper is
//! one `UPDATE` that any node may run at any time (a row another reaper already returned no longer
//! matches its `WHERE`).

use std::time::Duration;

use sqlx::{Postgres, QueryBuilder, Row};

use super::postgres::{PgStore, insert_trace};
use super::{DbResult, NewRun, controller_key};
use crate::clock::{new_id, now_ms};
use crate::domain::RunOutcome;
use crate::queue::{Claim, FinishedRun, Reaped, Renewal};
use crate::trace_codec;

/// The `NOTIFY` channel told when runs are queued (new, handed back or reaped).
pub const QUEUED_CHANNEL: &str = "rovlab_queued";

/// A CTE that makes its statement's own transaction commit without waiting for the WAL flush
/// (`synchronous_commit = off`, local to it), for claims and lease renewals only: losing one in a
/// crash of PostgreSQL is harmless. Every later write names the claim token, so a worker whose
/// claim was lost stores nothing, and its run, queued again after recovery, runs once more; a lost
/// renewal only brings a lease's end closer. Submissions and results keep PostgreSQL's durable
/// commit (a client was told 202, a run was shown done). The flush is most of a claim's latency
/// on a durable server, and one of the three a run needed.
macro_rules! sync_off {
    () => {
        "sync_off AS (SELECT set_config('synchronous_commit', 'off', true))"
    };
}

fn lease_end(lease: Duration) -> i64 {
    now_ms() + lease.as_millis() as i64
}

impl PgStore {
    /// Inserts a run already claimed by its client (see [`crate::queue::insert_running`]).
    pub async fn insert_running(
        &self,
        run: &NewRun,
        client: Option<&str>,
        lease: Duration,
        worker: &str,
    ) -> DbResult<Claim> {
        let token = new_id("claim");
        let now = now_ms();
        let mut tx = self.pool().begin().await?;
        let seq: i64 = sqlx::query_scalar(
            "INSERT INTO runs (id, label, name, tags_json, controller, controller_key, scenario_json, \
             scenario_hash, code_version, duration_s, created_ms, client, keep_trace, trace_decimate, status, \
             claim_token, lease_expires_ms, attempts, started_ms, progress, worker, seed) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, 'running', $15, $16, 1, $11, 0, $17, $18) \
             RETURNING seq",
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
        .bind(worker)
        .bind(crate::store::seed_text(run.seed))
        .fetch_one(&mut *tx)
        .await?;
        for tag in &run.tags {
            sqlx::query(
                "INSERT INTO run_tags (run_seq, tag) VALUES ($1, $2) ON CONFLICT DO NOTHING",
            )
            .bind(seq)
            .bind(tag)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            "INSERT INTO run_attempts (run_id, attempt, worker, claimed_ms) VALUES ($1, 1, $2, $3)",
        )
        .bind(&run.id)
        .bind(worker)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(crate::queue::running_claim(run, token))
    }

    /// Claims the oldest queued run when more than `keep_queued` are queued (see
    /// [`crate::queue::claim_beyond`]).
    pub async fn claim(
        &self,
        lease: Duration,
        keep_queued: usize,
        worker: &str,
    ) -> DbResult<Option<Claim>> {
        let token = new_id("claim");
        // The attempt's row is written by the same statement (a data-modifying CTE), which
        // commits without waiting for its WAL flush ([`sync_off`]).
        let row = sqlx::query(concat!(
            "WITH ",
            sync_off!(),
            ", claimed AS (UPDATE runs SET status = 'running', claim_token = $1, lease_expires_ms = $2, \
             attempts = attempts + 1, started_ms = $3, progress = 0, worker = $4 \
             WHERE seq = (SELECT seq FROM runs WHERE status = 'queued' ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED) \
             AND (SELECT COUNT(*) FROM (SELECT 1 FROM runs WHERE status = 'queued' LIMIT $5) AS queued) > $6 \
             RETURNING id, attempts, scenario_json, scenario_patch_json, duration_s, keep_trace, trace_decimate, \
             (SELECT base_scenario_json FROM experiments WHERE experiments.id = runs.experiment_id) AS base_scenario_json), \
             attempt AS (INSERT INTO run_attempts (run_id, attempt, worker, claimed_ms) \
             SELECT id, attempts, $4, $3 FROM claimed) \
             SELECT claimed.* FROM claimed CROSS JOIN sync_off"
        ))
        .bind(&token)
        .bind(lease_end(lease))
        .bind(now_ms())
        .bind(worker)
        .bind(keep_queued as i64 + 1)
        .bind(keep_queued as i64)
        .fetch_optional(self.pool())
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let scenario_json = super::rows::whole_scenario(&row, row.try_get("scenario_json")?)?;
        Ok(Some(Claim {
            run_id: row.try_get("id")?,
            token,
            attempt: row.try_get("attempts")?,
            scenario_json,
            duration_s: row.try_get("duration_s")?,
            trace: crate::store::trace_retention(
                row.try_get("keep_trace")?,
                row.try_get("trace_decimate")?,
            ),
        }))
    }

    pub async fn renew(&self, claim: &Claim, lease: Duration, progress: f64) -> DbResult<Renewal> {
        // Without waiting for the WAL flush, as a claim ([`sync_off`]).
        let cancel: Option<bool> = sqlx::query_scalar(concat!(
            "WITH ",
            sync_off!(),
            ", renewed AS (UPDATE runs SET lease_expires_ms = $1, progress = $2 \
             WHERE id = $3 AND claim_token = $4 AND status = 'running' RETURNING cancel_requested) \
             SELECT renewed.cancel_requested FROM renewed CROSS JOIN sync_off"
        ))
        .bind(lease_end(lease))
        .bind(progress)
        .bind(&claim.run_id)
        .bind(&claim.token)
        .fetch_optional(self.pool())
        .await?;
        Ok(match cancel {
            Some(cancel_requested) => Renewal::Renewed { cancel_requested },
            None => Renewal::Lost,
        })
    }

    /// Ends several claimed runs in one transaction (see [`crate::queue::finish_many`]).
    pub async fn finish_many(&self, results: &[(&Claim, &FinishedRun)]) -> DbResult<Vec<bool>> {
        let mut tx = self.pool().begin().await?;
        let mut stored = Vec::with_capacity(results.len());
        for (claim, finished) in results {
            stored.push(write_finished(&mut tx, claim, finished).await?);
        }
        tx.commit().await?;
        Ok(stored)
    }

    pub async fn release(&self, claim: &Claim) -> DbResult<bool> {
        let mut tx = self.pool().begin().await?;
        let updated = sqlx::query(
            "UPDATE runs SET status = CASE WHEN cancel_requested THEN 'cancelled' ELSE 'queued' END, \
             finished_ms = CASE WHEN cancel_requested THEN $1 ELSE NULL END, \
             attempts = GREATEST(attempts - 1, 0), progress = 0, claim_token = NULL, lease_expires_ms = NULL \
             WHERE id = $2 AND claim_token = $3 AND status = 'running'",
        )
        .bind(now_ms())
        .bind(&claim.run_id)
        .bind(&claim.token)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        notify_queued(&mut tx).await?;
        tx.commit().await?;
        Ok(updated == 1)
    }

    pub async fn refund_attempts(&self, tokens: &[String], cause: &str) -> DbResult<Vec<String>> {
        let now = now_ms();
        let error = format!("its worker could not write to the database ({cause}); queued again");
        let mut later = Vec::new();
        for token in tokens {
            let refunded = sqlx::query(
                "UPDATE runs SET attempts = GREATEST(attempts - 1, 0), error = $1 \
                 WHERE claim_token = $2 AND status = 'running' AND lease_expires_ms < $3",
            )
            .bind(&error)
            .bind(token)
            .bind(now)
            .execute(self.pool())
            .await?
            .rows_affected();
            if refunded == 0 {
                let held: i64 = sqlx::query_scalar(
                    "SELECT COUNT(*) FROM runs WHERE claim_token = $1 AND status = 'running'",
                )
                .bind(token)
                .fetch_one(self.pool())
                .await?;
                if held > 0 {
                    later.push(token.clone());
                }
            }
        }
        Ok(later)
    }

    pub async fn reap_expired_noting(
        &self,
        max_attempts: u32,
        note: Option<&str>,
    ) -> DbResult<Reaped> {
        let mut tx = self.pool().begin().await?;
        let rows = sqlx::query(
            "UPDATE runs SET \
               status = CASE WHEN cancel_requested THEN 'cancelled' WHEN attempts >= $1 THEN 'failed' ELSE 'queued' END, \
               error = CASE WHEN NOT cancel_requested AND attempts >= $1 \
                       THEN 'its worker stopped renewing its lease ' || attempts || ' times' || COALESCE($3::TEXT, '') \
                       ELSE error END, \
               finished_ms = CASE WHEN cancel_requested OR attempts >= $1 THEN $2 ELSE NULL END, \
               progress = 0, claim_token = NULL, lease_expires_ms = NULL \
             WHERE status = 'running' AND lease_expires_ms < $2 \
             RETURNING id, status",
        )
        .bind(i64::from(max_attempts))
        .bind(now_ms())
        .bind(note)
        .fetch_all(&mut *tx)
        .await?;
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
        if !reaped.requeued.is_empty() {
            notify_queued(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(reaped)
    }

    pub async fn depth(&self) -> DbResult<i64> {
        sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status = 'queued'")
            .fetch_one(self.pool())
            .await
    }
}

/// Ends one run inside the caller's transaction, when `claim` still holds it.
async fn write_finished(
    tx: &mut sqlx::PgConnection,
    claim: &Claim,
    finished: &FinishedRun,
) -> DbResult<bool> {
    let updated = sqlx::query(
        "UPDATE runs SET status = $1, outcome = $2, outcome_time_s = $3, error = $4, wall_time_s = $5, progress = $6, \
         finished_ms = $7, claim_token = NULL, lease_expires_ms = NULL \
         WHERE id = $8 AND claim_token = $9 AND status = 'running'",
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
    for batch in finished.metrics.chunks(200) {
        let mut insert =
            QueryBuilder::<Postgres>::new("INSERT INTO metrics (run_id, units, name, value) ");
        insert.push_values(batch, |mut row, metric| {
            row.push_bind(claim.run_id.clone())
                .push_bind(if metric.paper { "paper" } else { "si" })
                .push_bind(metric.name.clone())
                // A NaN is stored as NULL, as SQLite does.
                .push_bind(metric.value.filter(|value| !value.is_nan()));
        });
        insert.build().execute(&mut *tx).await?;
    }
    if let Some(trace) = &finished.trace {
        let decimation = finished.trace_decimation;
        insert_trace(tx, &claim.run_id, trace, trace_codec::ENCODING, decimation).await?;
    }
    for series in &finished.series {
        sqlx::query(
            "INSERT INTO run_series (run_id, name, points, time, value) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&claim.run_id)
        .bind(&series.name)
        .bind(series.points as i64)
        .bind(&series.time)
        .bind(&series.value)
        .execute(&mut *tx)
        .await?;
    }
    Ok(true)
}

/// Wakes workers listening on [`QUEUED_CHANNEL`] when the transaction commits.
async fn notify_queued(tx: &mut sqlx::PgConnection) -> DbResult<()> {
    sqlx::query("SELECT pg_notify($1, '')")
        .bind(QUEUED_CHANNEL)
        .execute(&mut *tx)
        .await
        .map(|_| ())
}
