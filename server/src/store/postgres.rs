//! The PostgreSQL backend of [`super::Store`]: the same rows and guarantees as the SQLite one, for
//! API replicas and worker processes on several hosts sharing one database.
//!
//! One connection pool serves reads and writes (PostgreSQL has no single-writer limit). Where
//! SQLite's `BEGIN IMMEDIATE` serialises a check and the insert that depends on it (the queue
//! bound, the per-client quota, idempotency keys), a transaction-scoped advisory lock does here.
//! Migrations (`migrations/postgres/`) run under sqlx's migration lock, a session advisory lock,
//! so nodes starting at once migrate once.

use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, QueryBuilder, Row};

use super::rows::{
    experiment_from_row, list_runs_query, metric_from_row, run_from_row, whole_scenario,
};
use super::{
    BatchOptions, CancelOutcome, ChunkRow, DbResult, ExperimentRecord, InsertOutcome,
    MetricColumnRun, MetricRow, NewExperiment, NewRun, RUN_COLUMNS, RUN_SCENARIO_COLUMNS,
    RUN_SUMMARY_COLUMNS, RunFilter, RunRecord, RunStatus, SeriesRow, TraceInfo, controller_key,
    decode_error,
};
use crate::clock::now_ms;
use crate::storage::StorageHealth;
use crate::trace_codec::EncodedTrace;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// The advisory lock key that serialises submissions (the queue bound and idempotency checks).
const SUBMIT_LOCK: i64 = 0x726f_766c_6162_0001;
/// Connections kept beyond the read connections, for the workers' claims and renewals.
const WORKER_CONNECTIONS: u32 = 8;

/// The PostgreSQL backend.
#[derive(Clone)]
pub struct PgStore {
    pool: PgPool,
    url: Arc<str>,
    health: Arc<StorageHealth>,
}

fn tags_json(tags: &[String]) -> String {
    serde_json::to_string(tags).unwrap_or_else(|_| "[]".into())
}

impl PgStore {
    /// Connects to `url` and migrates the database (under an advisory lock).
    pub async fn open(url: &str, read_connections: u32) -> DbResult<PgStore> {
        let options: PgConnectOptions = url.parse()?;
        let pool = PgPoolOptions::new()
            .max_connections(read_connections.max(1) + WORKER_CONNECTIONS)
            .acquire_timeout(Duration::from_secs(30))
            .idle_timeout(Duration::from_secs(60))
            .connect_with(options)
            .await?;
        MIGRATOR
            .run(&pool)
            .await
            .map_err(|error| sqlx::Error::Migrate(Box::new(error)))?;
        Ok(PgStore {
            pool,
            url: url.into(),
            health: Arc::new(StorageHealth::remote()),
        })
    }

    pub(crate) fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// The URL it was opened with (for the notification listener's own connection).
    pub(crate) fn url(&self) -> &str {
        &self.url
    }

    pub fn health(&self) -> &Arc<StorageHealth> {
        &self.health
    }

    /// Nothing to flush: PostgreSQL checkpoints on its own.
    pub async fn checkpoint(&self) -> DbResult<()> {
        Ok(())
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }

    pub async fn ping(&self) -> DbResult<()> {
        sqlx::query("SELECT 1")
            .execute(&self.pool)
            .await
            .map(|_| ())
    }

    pub async fn probe_write(&self) -> DbResult<()> {
        let write = sqlx::query(
            "INSERT INTO write_probe (id, at_ms) VALUES (1, $1) \
             ON CONFLICT (id) DO UPDATE SET at_ms = excluded.at_ms",
        )
        .bind(now_ms())
        .execute(&self.pool);
        match tokio::time::timeout(Duration::from_secs(2), write).await {
            Ok(result) => result.map(|_| ()),
            Err(_) => Err(sqlx::Error::PoolTimedOut),
        }
    }

    pub async fn insert_runs(
        &self,
        experiment: Option<&NewExperiment>,
        runs: &[NewRun],
        max_queue: usize,
    ) -> DbResult<InsertOutcome> {
        let options = BatchOptions {
            max_queue,
            ..Default::default()
        };
        self.insert_batch(experiment, runs, options).await
    }

    pub async fn insert_batch(
        &self,
        experiment: Option<&NewExperiment>,
        runs: &[NewRun],
        options: BatchOptions<'_>,
    ) -> DbResult<InsertOutcome> {
        let mut tx = self.pool.begin().await?;
        // The submission lock is held until the commit; the commit does not wait for its WAL
        // flush, so the next submission need not wait for it either. The caller is answered
        // only after [`PgStore::flush_wal`], which waits for it (see there).
        sqlx::query(
            "SELECT pg_advisory_xact_lock($1), set_config('synchronous_commit', 'off', true)",
        )
        .bind(SUBMIT_LOCK)
        .execute(&mut *tx)
        .await?;
        if let Some(refused) = check_batch(&mut tx, experiment, runs, &options).await? {
            if matches!(
                refused,
                InsertOutcome::Replayed { .. } | InsertOutcome::ReplayedExperiment { .. }
            ) {
                // The replayed submission may be one still waiting for its own flush.
                tx.rollback().await?;
                self.flush_wal().await?;
            }
            return Ok(refused);
        }
        let now = now_ms();
        if let Some(experiment) = experiment {
            sqlx::query(
                "INSERT INTO experiments (id, name, tags_json, request_json, base_scenario_json, \
                 idempotency_key, request_hash, created_ms) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(&experiment.id)
            .bind(&experiment.name)
            .bind(tags_json(&experiment.tags))
            .bind(&experiment.request_json)
            .bind(&experiment.base_scenario_json)
            .bind(&experiment.idempotency_key)
            .bind(&experiment.request_hash)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        for (index, run) in runs.iter().enumerate() {
            let patch = options.scenario_patches.get(index).cloned().flatten();
            let seq: i64 = sqlx::query_scalar(
                "INSERT INTO runs (id, experiment_id, position, label, name, tags_json, controller, controller_key, \
                 scenario_json, scenario_hash, code_version, duration_s, idempotency_key, request_hash, created_ms, \
                 scenario_patch_json, client, keep_trace, trace_decimate, seed) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20) \
                 RETURNING seq",
            )
            .bind(&run.id)
            .bind(experiment.map(|e| e.id.as_str()))
            .bind(run.position)
            .bind(&run.label)
            .bind(&run.name)
            .bind(tags_json(&run.tags))
            .bind(&run.controller)
            .bind(controller_key(&run.controller))
            .bind(if patch.is_some() {
                ""
            } else {
                run.scenario_json.as_str()
            })
            .bind(&run.scenario_hash)
            .bind(&run.code_version)
            .bind(run.duration_s)
            .bind(&run.idempotency_key)
            .bind(&run.request_hash)
            .bind(now)
            .bind(patch)
            .bind(options.client)
            .bind(run.trace.stride().is_some())
            .bind(run.trace.stride().map_or(1, i64::from))
            .bind(super::seed_text(run.seed))
            .fetch_one(&mut *tx)
            .await?;
            insert_tags(&mut tx, seq, &run.tags).await?;
        }
        sqlx::query("SELECT pg_notify($1, '')")
            .bind(super::postgres_queue::QUEUED_CHANNEL)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        self.flush_wal().await?;
        Ok(InsertOutcome::Inserted)
    }

    /// Returns once the WAL written before it is on disk (as far as the server's `fsync` and
    /// `synchronous_commit` settings make any commit durable): a transaction of its own writes
    /// one WAL record (a logical-decoding message, which no table keeps) and commits durably,
    /// and PostgreSQL flushes the WAL up to that commit, so every commit that returned before it
    /// is flushed too. Submissions commit without waiting for their flush and call this after
    /// their commit, outside the submission lock: concurrent submissions then share flushes
    /// (PostgreSQL writes out every commit queued when one backend flushes), where a durable
    /// commit under the lock paid one flush per submission, in turn.
    pub(crate) async fn flush_wal(&self) -> DbResult<()> {
        sqlx::query("SELECT pg_logical_emit_message(true, 'rovlab_flush', '')")
            .execute(&self.pool)
            .await
            .map(|_| ())
    }

    pub async fn get_run(&self, id: &str) -> DbResult<Option<RunRecord>> {
        let sql = format!("SELECT {RUN_COLUMNS}, {RUN_SCENARIO_COLUMNS} FROM runs WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let mut run = run_from_row(&row)?;
        run.scenario_json = whole_scenario(&row, std::mem::take(&mut run.scenario_json))?;
        run.attempt_workers = sqlx::query_scalar(
            "SELECT worker FROM run_attempts WHERE run_id = $1 ORDER BY attempt, claimed_ms",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        Ok(Some(run))
    }

    pub async fn list_runs(
        &self,
        filter: &RunFilter,
        before_seq: Option<i64>,
        limit: u32,
    ) -> DbResult<Vec<RunRecord>> {
        let mut query = list_runs_query::<Postgres>("", filter, before_seq, limit);
        let rows = query.build().fetch_all(&self.pool).await?;
        rows.iter().map(run_from_row).collect()
    }

    pub async fn runs_of_experiment(&self, experiment_id: &str) -> DbResult<Vec<RunRecord>> {
        let sql = format!(
            "SELECT {RUN_SUMMARY_COLUMNS} FROM runs WHERE experiment_id = $1 ORDER BY position, seq"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(experiment_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(run_from_row).collect()
    }

    pub async fn get_experiment(&self, id: &str) -> DbResult<Option<ExperimentRecord>> {
        let row = sqlx::query(
            "SELECT seq, id, name, tags_json, created_ms FROM experiments WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(experiment_from_row).transpose()
    }

    pub async fn list_experiments(
        &self,
        before_seq: Option<i64>,
        limit: u32,
    ) -> DbResult<Vec<ExperimentRecord>> {
        let rows = sqlx::query(
            "SELECT seq, id, name, tags_json, created_ms FROM experiments WHERE seq < $1 ORDER BY seq DESC LIMIT $2",
        )
        .bind(before_seq.unwrap_or(i64::MAX))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(experiment_from_row).collect()
    }

    pub async fn request_cancel(&self, id: &str) -> DbResult<CancelOutcome> {
        let mut tx = self.pool.begin().await?;
        let status: Option<String> =
            sqlx::query_scalar("SELECT status FROM runs WHERE id = $1 FOR UPDATE")
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(status) = status else {
            return Ok(CancelOutcome::NotFound);
        };
        let status: RunStatus = status
            .parse()
            .map_err(|_| decode_error("status", &status))?;
        let outcome = match status {
            RunStatus::Queued => {
                sqlx::query(
                    "UPDATE runs SET status = 'cancelled', finished_ms = $1 WHERE id = $2 AND status = 'queued'",
                )
                .bind(now_ms())
                .bind(id)
                .execute(&mut *tx)
                .await?;
                CancelOutcome::Cancelled
            }
            RunStatus::Running => {
                sqlx::query(
                    "UPDATE runs SET cancel_requested = TRUE WHERE id = $1 AND status = 'running'",
                )
                .bind(id)
                .execute(&mut *tx)
                .await?;
                CancelOutcome::Requested
            }
            ended => CancelOutcome::AlreadyEnded(ended),
        };
        tx.commit().await?;
        Ok(outcome)
    }

    pub async fn metrics(&self, run_id: &str) -> DbResult<Vec<MetricRow>> {
        let rows = sqlx::query(
            "SELECT units, name, value FROM metrics WHERE run_id = $1 ORDER BY units, name",
        )
        .bind(run_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(metric_from_row).collect()
    }

    pub async fn experiment_request_json(&self, id: &str) -> DbResult<Option<String>> {
        sqlx::query_scalar("SELECT request_json FROM experiments WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
    }

    pub async fn experiment_run_labels(
        &self,
        experiment_id: &str,
    ) -> DbResult<Vec<(String, String)>> {
        let rows = sqlx::query(
            "SELECT id, label FROM runs WHERE experiment_id = $1 ORDER BY position, seq",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| Ok((row.try_get("id")?, row.try_get("label")?)))
            .collect()
    }

    pub async fn experiment_metrics(
        &self,
        experiment_id: &str,
        names: &[&str],
    ) -> DbResult<Vec<(String, MetricRow)>> {
        let names: Vec<String> = names.iter().map(|name| name.to_string()).collect();
        self.experiment_metric_values(experiment_id, &names, true)
            .await
    }

    pub async fn experiment_base_scenario(&self, id: &str) -> DbResult<Option<String>> {
        Ok(
            sqlx::query_scalar("SELECT base_scenario_json FROM experiments WHERE id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?
                .flatten(),
        )
    }

    pub async fn metric_column_runs(
        &self,
        experiment_id: &str,
        with_whole: bool,
        names: &[String],
        paper: bool,
    ) -> DbResult<Vec<MetricColumnRun>> {
        let rows = super::metric_columns_query("", experiment_id, with_whole, names, paper)
            .build()
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|row| super::metric_column_run(row, names.len()))
            .collect()
    }

    async fn experiment_metric_values(
        &self,
        experiment_id: &str,
        names: &[String],
        with_paper: bool,
    ) -> DbResult<Vec<(String, MetricRow)>> {
        let rows = sqlx::query(
            "SELECT m.run_id, m.units, m.name, m.value FROM runs r JOIN metrics m ON m.run_id = r.id \
             WHERE r.experiment_id = $1 AND m.name = ANY($2) AND (m.units = 'si' OR $3)",
        )
        .bind(experiment_id)
        .bind(names.to_vec())
        .bind(with_paper)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| Ok((row.try_get("run_id")?, metric_from_row(row)?)))
            .collect()
    }

    pub async fn metrics_of_experiment(
        &self,
        experiment_id: &str,
        names: &[String],
        with_paper: bool,
    ) -> DbResult<std::collections::HashMap<String, Vec<MetricRow>>> {
        let rows = sqlx::query(
            "SELECT m.run_id, m.units, m.name, m.value FROM runs r JOIN metrics m ON m.run_id = r.id \
             WHERE r.experiment_id = $1 AND (m.units = 'si' OR $2) AND m.name = ANY($3)",
        )
        .bind(experiment_id)
        .bind(with_paper)
        .bind(names)
        .fetch_all(&self.pool)
        .await?;
        let mut by_run: std::collections::HashMap<String, Vec<MetricRow>> =
            std::collections::HashMap::new();
        for row in &rows {
            by_run
                .entry(row.try_get("run_id")?)
                .or_default()
                .push(metric_from_row(row)?);
        }
        Ok(by_run)
    }

    pub async fn trace_info(&self, run_id: &str) -> DbResult<Option<TraceInfo>> {
        let row = sqlx::query(
            "SELECT columns_json, derived_json, row_count, chunk_rows, encoding, raw_bytes, stored_bytes \
             FROM traces WHERE run_id = $1",
        )
        .bind(run_id)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|row| {
            let columns: String = row.try_get("columns_json")?;
            let derived: String = row.try_get("derived_json")?;
            Ok(TraceInfo {
                columns: serde_json::from_str(&columns)
                    .map_err(|_| decode_error("columns_json", &columns))?,
                derived: serde_json::from_str(&derived)
                    .map_err(|_| decode_error("derived_json", &derived))?,
                row_count: row.try_get::<i64, _>("row_count")? as usize,
                chunk_rows: row.try_get::<i64, _>("chunk_rows")? as usize,
                encoding: row.try_get("encoding")?,
                raw_bytes: row.try_get("raw_bytes")?,
                stored_bytes: row.try_get("stored_bytes")?,
            })
        })
        .transpose()
    }

    pub async fn trace_chunks(
        &self,
        run_id: &str,
        channel: usize,
        first_row: usize,
        end_row: usize,
    ) -> DbResult<Vec<ChunkRow>> {
        let rows = sqlx::query(
            "SELECT channel, chunk, first_row, row_count, data FROM trace_chunks \
             WHERE run_id = $1 AND channel = $2 AND first_row < $3 AND first_row + row_count > $4 ORDER BY chunk",
        )
        .bind(run_id)
        .bind(channel as i64)
        .bind(end_row as i64)
        .bind(first_row as i64)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(ChunkRow {
                    channel: row.try_get::<i64, _>("channel")? as usize,
                    chunk: row.try_get::<i64, _>("chunk")? as usize,
                    first_row: row.try_get::<i64, _>("first_row")? as usize,
                    rows: row.try_get::<i64, _>("row_count")? as usize,
                    data: row.try_get("data")?,
                })
            })
            .collect()
    }

    pub async fn series(&self, run_id: &str) -> DbResult<Vec<SeriesRow>> {
        let rows = sqlx::query(
            "SELECT name, points, time, value FROM run_series WHERE run_id = $1 ORDER BY name",
        )
        .bind(run_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(SeriesRow {
                    name: row.try_get("name")?,
                    points: row.try_get::<i64, _>("points")? as usize,
                    time: row.try_get("time")?,
                    value: row.try_get("value")?,
                })
            })
            .collect()
    }

    pub async fn status_counts(&self) -> DbResult<Vec<(RunStatus, i64)>> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM runs GROUP BY status")
            .fetch_all(&self.pool)
            .await?;
        let mut counts = Vec::new();
        for row in rows {
            let status: String = row.try_get("status")?;
            if let Ok(status) = status.parse() {
                counts.push((status, row.try_get("n")?));
            }
        }
        Ok(counts)
    }

    pub async fn trace_bytes(&self) -> DbResult<(i64, i64)> {
        let row = sqlx::query(
            "SELECT COALESCE(SUM(raw_bytes), 0)::BIGINT AS raw, COALESCE(SUM(stored_bytes), 0)::BIGINT AS stored \
             FROM traces",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok((row.try_get("raw")?, row.try_get("stored")?))
    }
}

/// The checks of a submission, under the submission lock: a replayed or conflicting idempotency
/// key, a full queue, a client over its quota. `None` when the batch may be inserted.
async fn check_batch(
    tx: &mut sqlx::PgConnection,
    experiment: Option<&NewExperiment>,
    runs: &[NewRun],
    options: &BatchOptions<'_>,
) -> DbResult<Option<InsertOutcome>> {
    if let Some(replayed) = replayed_experiment(tx, experiment).await? {
        return Ok(Some(replayed));
    }
    for run in runs {
        let Some(key) = &run.idempotency_key else {
            continue;
        };
        let existing = sqlx::query("SELECT id, request_hash FROM runs WHERE idempotency_key = $1")
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(row) = existing {
            let hash: Option<String> = row.try_get("request_hash")?;
            return Ok(Some(if hash == run.request_hash {
                InsertOutcome::Replayed {
                    id: row.try_get("id")?,
                }
            } else {
                InsertOutcome::KeyReused
            }));
        }
    }
    let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status = 'queued'")
        .fetch_one(&mut *tx)
        .await?;
    if queued as usize + runs.len() > options.max_queue {
        return Ok(Some(InsertOutcome::QueueFull { queued }));
    }
    if let Some(client) = options.client
        && options.max_per_client > 0
    {
        let mine: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status = 'queued' AND client = $1")
                .bind(client)
                .fetch_one(&mut *tx)
                .await?;
        if mine as usize + runs.len() > options.max_per_client {
            return Ok(Some(InsertOutcome::ClientQuota { queued: mine }));
        }
    }
    Ok(None)
}

async fn replayed_experiment(
    tx: &mut sqlx::PgConnection,
    experiment: Option<&NewExperiment>,
) -> DbResult<Option<InsertOutcome>> {
    let Some((key, hash)) =
        experiment.and_then(|e| Some((e.idempotency_key.as_ref()?, &e.request_hash)))
    else {
        return Ok(None);
    };
    let Some(row) =
        sqlx::query("SELECT id, request_hash FROM experiments WHERE idempotency_key = $1")
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?
    else {
        return Ok(None);
    };
    if row.try_get::<Option<String>, _>("request_hash")? != *hash {
        return Ok(Some(InsertOutcome::KeyReused));
    }
    let id: String = row.try_get("id")?;
    let run_ids =
        sqlx::query_scalar("SELECT id FROM runs WHERE experiment_id = $1 ORDER BY position, seq")
            .bind(&id)
            .fetch_all(&mut *tx)
            .await?;
    Ok(Some(InsertOutcome::ReplayedExperiment { id, run_ids }))
}

pub(super) async fn insert_tags(
    tx: &mut sqlx::PgConnection,
    seq: i64,
    tags: &[String],
) -> DbResult<()> {
    for tag in tags {
        sqlx::query("INSERT INTO run_tags (run_seq, tag) VALUES ($1, $2) ON CONFLICT DO NOTHING")
            .bind(seq)
            .bind(tag)
            .execute(&mut *tx)
            .await?;
    }
    Ok(())
}

/// Writes a run's trace inside the caller's transaction.
pub(crate) async fn insert_trace(
    tx: &mut sqlx::PgConnection,
    run_id: &str,
    trace: &EncodedTrace,
    encoding: &str,
    decimation: u32,
) -> DbResult<()> {
    sqlx::query(
        "INSERT INTO traces (run_id, columns_json, derived_json, row_count, chunk_rows, encoding, raw_bytes, stored_bytes, decimation) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(run_id)
    .bind(serde_json::to_string(&trace.columns).unwrap_or_else(|_| "[]".into()))
    .bind(serde_json::to_string(&trace.derived).unwrap_or_else(|_| "[]".into()))
    .bind(trace.row_count as i64)
    .bind(trace.chunk_rows as i64)
    .bind(encoding)
    .bind(trace.raw_bytes() as i64)
    .bind(trace.stored_bytes() as i64)
    .bind(i64::from(decimation))
    .execute(&mut *tx)
    .await?;
    for batch in trace.chunks.chunks(100) {
        let mut insert = QueryBuilder::<Postgres>::new(
            "INSERT INTO trace_chunks (run_id, channel, chunk, first_row, row_count, data) ",
        );
        insert.push_values(batch, |mut row, chunk| {
            row.push_bind(run_id.to_string())
                .push_bind(chunk.channel as i64)
                .push_bind(chunk.chunk as i64)
                .push_bind(chunk.first_row as i64)
                .push_bind(chunk.rows as i64)
                .push_bind(chunk.data.clone());
        });
        insert.build().execute(&mut *tx).await?;
    }
    Ok(())
}
