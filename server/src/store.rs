//! The store: runs, experiments, metrics and traces, behind one interface ([`Store`]) with two
//! backends, SQLite (this file, the embedded default) and PostgreSQL ([`PgStore`], for several
//! hosts); `--database` picks one ([`Location`]). The queue's state transitions live in
//! [`crate::queue`] (SQLite) and `postgres_queue` (PostgreSQL).
//!
//! The SQLite backend: WAL mode with a busy timeout; every write goes through one writer connection (SQLite allows one
//! writer at a time anyway, and a single connection turns lock contention into queueing inside the
//! pool), and write transactions start with `BEGIN IMMEDIATE` so they take the write lock up front
//! instead of failing with SQLITE_BUSY half-way. Reads use a separate pool.

use std::path::Path;
use std::time::Duration;

use sqlx::sqlite::{
    SqliteAutoVacuum, SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};
use sqlx::{QueryBuilder, Row, Sqlite};

use crate::clock::now_ms;
pub use crate::domain::{RunOutcome, RunStatus, TraceRetention};
use crate::storage::StorageHealth;
use crate::trace_codec::EncodedTrace;

mod backend;
mod edits;
mod maintenance;
mod postgres;
mod postgres_edits;
mod postgres_queue;
mod probe;
mod rows;
mod trace_files;
pub use backend::{Location, Store};
pub use edits::{DeletedRun, Patch};
pub use maintenance::{JOURNAL_SIZE_LIMIT_BYTES, Maintenance, WAL_RESTART_BYTES, wal_path};
pub use postgres::PgStore;
pub use postgres_queue::QUEUED_CHANNEL;
use rows::{experiment_from_row, list_runs_query, metric_from_row, run_from_row, whole_scenario};
pub use trace_files::{
    TraceFiles, default_trace_dir, directory_bytes, file_bytes, file_name, layout,
};

pub type DbResult<T> = Result<T, sqlx::Error>;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");

/// The SQLite backend of [`Store`].
#[derive(Clone)]
pub struct SqliteStore {
    writer: SqlitePool,
    reader: SqlitePool,
    checkpointer: SqlitePool,
    health: std::sync::Arc<StorageHealth>,
    /// Where the chunk bytes of stored traces are (`trace_files`).
    files: TraceFiles,
}

/// A stored run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRecord {
    pub seq: i64,
    pub id: String,
    pub experiment_id: Option<String>,
    pub position: Option<i64>,
    pub label: String,
    pub name: String,
    pub tags: Vec<String>,
    pub controller: String,
    /// The run's whole scenario; empty in listings ([`Store::list_runs`],
    /// [`Store::runs_of_experiment`]), which read summaries only.
    pub scenario_json: String,
    pub scenario_hash: String,
    pub code_version: String,
    pub duration_s: f64,
    pub status: RunStatus,
    pub outcome: Option<RunOutcome>,
    pub outcome_time_s: Option<f64>,
    pub attempts: i64,
    pub progress: f64,
    pub error: Option<String>,
    pub wall_time_s: Option<f64>,
    pub created_ms: i64,
    pub started_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    /// The worker that claimed the run last (`None` before its first claim).
    pub worker: Option<String>,
    /// The worker of each attempt, oldest first; empty in listings.
    pub attempt_workers: Vec<String>,
    /// How much of its trace the run stores (or stored) when it ends.
    pub trace: TraceRetention,
}

const RUN_COLUMNS: &str = "seq, id, experiment_id, position, label, name, tags_json, controller, scenario_json, \
     scenario_hash, code_version, duration_s, status, outcome, outcome_time_s, attempts, progress, error, \
     wall_time_s, created_ms, started_ms, finished_ms, keep_trace, trace_decimate, worker";

/// [`RUN_COLUMNS`] without the scenario: what listings read.
const RUN_SUMMARY_COLUMNS: &str = "seq, id, experiment_id, position, label, name, tags_json, controller, '' AS scenario_json, \
     scenario_hash, code_version, duration_s, status, outcome, outcome_time_s, attempts, progress, error, \
     wall_time_s, created_ms, started_ms, finished_ms, keep_trace, trace_decimate, worker";

/// A run's scenario, with the patch and its batch's base when it is stored as one.
const RUN_SCENARIO_COLUMNS: &str = "scenario_patch_json, \
     (SELECT base_scenario_json FROM experiments WHERE experiments.id = runs.experiment_id) AS base_scenario_json";

/// The retention stored as `keep_trace` (false: none) and `trace_decimate` (1: full).
pub(crate) fn trace_retention(keep_trace: bool, decimate: i64) -> TraceRetention {
    TraceRetention::from_stride(keep_trace.then(|| u32::try_from(decimate).unwrap_or(1)))
}

fn decode_error(column: &str, value: &str) -> sqlx::Error {
    sqlx::Error::ColumnDecode {
        index: column.to_string(),
        source: format!("unexpected value {value:?}").into(),
    }
}

/// A run to insert.
#[derive(Debug, Clone)]
pub struct NewRun {
    pub id: String,
    pub position: Option<i64>,
    pub label: String,
    pub name: String,
    pub tags: Vec<String>,
    pub controller: String,
    pub scenario_json: String,
    pub scenario_hash: String,
    pub code_version: String,
    pub duration_s: f64,
    pub idempotency_key: Option<String>,
    /// Fingerprint of the request, so a reused idempotency key with another request is caught.
    pub request_hash: Option<String>,
    /// How much of the trace to store when the run ends (metrics are always stored).
    pub trace: TraceRetention,
    /// The scenario's `seed` (none when it is 0, which the canonical JSON leaves out), stored in
    /// its own column so the metric columns never read the scenario text.
    pub seed: Option<u64>,
}

/// How `runs.seed` holds a u64: its decimal digits as TEXT (an SQL integer is an i64, a seed may
/// be up to u64::MAX). The migration `20261217000100_run_seed` writes the same form.
pub fn seed_text(seed: Option<u64>) -> Option<String> {
    seed.map(|seed| seed.to_string())
}

#[derive(Debug, Clone, Default)]
pub struct NewExperiment {
    pub id: String,
    pub name: String,
    pub tags: Vec<String>,
    pub request_json: String,
    /// The scenario its runs' patches apply to.
    pub base_scenario_json: Option<String>,
    pub idempotency_key: Option<String>,
    pub request_hash: Option<String>,
}

/// What [`Store::insert_batch`] stores beside the runs, and the limits it checks inside its
/// transaction.
#[derive(Debug, Clone, Copy, Default)]
pub struct BatchOptions<'a> {
    /// Per run (in order), when given: its scenario as replacements of the experiment's base
    /// scenario (its `scenario_json` is then not stored); see [`crate::scenario_patch`].
    pub scenario_patches: &'a [Option<String>],
    /// Who submitted the runs, for the per-client quota of queued runs.
    pub client: Option<&'a str>,
    /// Most runs queued in all.
    pub max_queue: usize,
    /// Most runs queued by `client`; 0 is no limit.
    pub max_per_client: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub enum InsertOutcome {
    Inserted,
    /// The idempotency key was seen before with the same request: this is that run.
    Replayed {
        id: String,
    },
    /// The idempotency key was seen before with another request.
    KeyReused,
    QueueFull {
        queued: i64,
    },
    /// The submitting client already has this many runs queued.
    ClientQuota {
        queued: i64,
    },
    /// The experiment's idempotency key was seen before with the same request: this is it.
    ReplayedExperiment {
        id: String,
        run_ids: Vec<String>,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentRecord {
    pub seq: i64,
    pub id: String,
    pub name: String,
    pub tags: Vec<String>,
    pub created_ms: i64,
}

/// Filters of a run listing; `None` means any.
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    pub status: Option<RunStatus>,
    pub controller_key: Option<String>,
    pub tag: Option<String>,
    pub experiment_id: Option<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum CancelOutcome {
    /// A queued run was cancelled at once.
    Cancelled,
    /// A running run was asked to stop; its worker will mark it cancelled.
    Requested,
    /// Already ended with this status.
    AlreadyEnded(RunStatus),
    NotFound,
}

/// A stored metric; `value` `None` is a NaN. `paper` marks Table 1's own units.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricRow {
    pub name: String,
    pub paper: bool,
    pub value: Option<f64>,
}

/// A run as the metric-column export reads it: its scenario as stored (a patch, or the seed and
/// when asked the whole scenario of a run stored whole).
#[derive(Debug, Clone, PartialEq)]
pub struct MetricColumnRun {
    pub id: String,
    pub label: String,
    pub controller: String,
    pub status: String,
    pub tags_json: String,
    /// Read only with drawn parameters asked of the runs.
    pub scenario_patch_json: Option<String>,
    /// `runs.seed`: the decimal digits of the scenario's u64 seed ([`seed_text`]).
    pub seed: Option<String>,
    pub whole_scenario: Option<String>,
    /// The metrics asked for, one per name (see [`metric_columns_query`]); `None` where the run
    /// has no such metric.
    pub values: Vec<Option<f64>>,
}

/// What a trace holds, without its samples.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceInfo {
    /// Every channel, in order; a chunk's `channel` is its index here.
    pub columns: Vec<String>,
    /// The channels without chunks, rebuilt on read (`rovlab_sim::experiment::trace::derive_channels`).
    pub derived: Vec<String>,
    pub row_count: usize,
    pub chunk_rows: usize,
    pub encoding: String,
    pub raw_bytes: i64,
    pub stored_bytes: i64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ChunkRow {
    pub channel: usize,
    pub chunk: usize,
    pub first_row: usize,
    pub rows: usize,
    pub data: Vec<u8>,
}

/// One stored series: its name and the encoded times and values (as trace chunks).
#[derive(Debug, Clone)]
pub struct SeriesRow {
    pub name: String,
    pub points: usize,
    pub time: Vec<u8>,
    pub value: Vec<u8>,
}

/// Lower-case without separators: "MF-HOSMC-AW", "mf_hosmc_aw" and "mf-hosmc-aw" all match.
pub fn controller_key(label: &str) -> String {
    label
        .chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect()
}

impl SqliteStore {
    /// Opens (creating if needed) and migrates the database at `path`, its trace files in the
    /// default directory beside it ([`default_trace_dir`]).
    pub async fn open(path: &Path, read_connections: u32) -> DbResult<SqliteStore> {
        Self::open_with_traces(path, read_connections, &default_trace_dir(path)).await
    }

    /// [`SqliteStore::open`] with the trace files under `trace_dir` (created when the first trace
    /// is stored).
    pub async fn open_with_traces(
        path: &Path,
        read_connections: u32,
        trace_dir: &Path,
    ) -> DbResult<SqliteStore> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(5))
            .foreign_keys(true)
            .pragma(
                "journal_size_limit",
                maintenance::JOURNAL_SIZE_LIMIT_BYTES.to_string(),
            );
        // See `maintenance`: the writer never checkpoints on commit, and freed pages are
        // returned incrementally. No pool pings a connection it hands out
        // (`test_before_acquire`, on by default): a ping is a round trip to the connection's own
        // thread before every statement on the pool, and finds nothing a statement would not (an
        // in-process connection has no peer to lose; a crashed thread fails the statement).
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(
                options
                    .clone()
                    .auto_vacuum(SqliteAutoVacuum::Incremental)
                    .pragma("wal_autocheckpoint", "0"),
            )
            .await?;
        MIGRATOR
            .run(&writer)
            .await
            .map_err(|error| sqlx::Error::Migrate(Box::new(error)))?;
        let reader = SqlitePoolOptions::new()
            .max_connections(read_connections.max(1))
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            // A page cache of 16 MiB per reader: a 10 000-run table or metric column reads its
            // rows' pages from memory rather than through a read(2) each.
            .connect_with(
                options
                    .clone()
                    .read_only(true)
                    .pragma("cache_size", "-16384"),
            )
            .await?;
        let checkpointer = SqlitePoolOptions::new()
            .max_connections(1)
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options.clone().pragma("wal_autocheckpoint", "0"))
            .await?;
        let store = SqliteStore {
            writer,
            reader,
            checkpointer,
            health: std::sync::Arc::new(StorageHealth::with_trace_dir(path, trace_dir)),
            files: TraceFiles::new(trace_dir.to_path_buf()),
        };
        store.enable_incremental_vacuum().await?;
        Ok(store)
    }

    pub(crate) fn writer(&self) -> &SqlitePool {
        &self.writer
    }

    /// The trace directory and its files.
    pub fn trace_files(&self) -> &TraceFiles {
        &self.files
    }

    pub async fn close(&self) {
        let _ = self.checkpoint().await;
        self.checkpointer.close().await;
        self.reader.close().await;
        self.writer.close().await;
    }

    pub async fn ping(&self) -> DbResult<()> {
        sqlx::query("SELECT 1")
            .execute(&self.reader)
            .await
            .map(|_| ())
    }

    /// Inserts runs (and their experiment) in one transaction, unless the queue would overflow or
    /// the run's idempotency key was seen before. Committed before returning.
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

    /// [`Store::insert_runs`] with scenario patches, a per-client quota, and the experiment's
    /// idempotency key.
    pub async fn insert_batch(
        &self,
        experiment: Option<&NewExperiment>,
        runs: &[NewRun],
        options: BatchOptions<'_>,
    ) -> DbResult<InsertOutcome> {
        if let [run] = runs
            && is_plain(experiment, run, &options)
        {
            return self
                .insert_plain_run(run, options.client, options.max_queue)
                .await;
        }
        let max_queue = options.max_queue;
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        if let Some(replayed) = replayed_experiment(&mut tx, experiment).await? {
            return Ok(replayed);
        }
        for run in runs {
            if let Some(key) = &run.idempotency_key {
                let existing =
                    sqlx::query("SELECT id, request_hash FROM runs WHERE idempotency_key = ?")
                        .bind(key)
                        .fetch_optional(&mut *tx)
                        .await?;
                if let Some(row) = existing {
                    let hash: Option<String> = row.try_get("request_hash")?;
                    return Ok(if hash == run.request_hash {
                        InsertOutcome::Replayed {
                            id: row.try_get("id")?,
                        }
                    } else {
                        InsertOutcome::KeyReused
                    });
                }
            }
        }
        let queued = queued_runs(&mut tx).await?;
        if queued as usize + runs.len() > max_queue {
            return Ok(InsertOutcome::QueueFull { queued });
        }
        if let Some(client) = options.client
            && options.max_per_client > 0
        {
            let mine: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM runs WHERE status = 'queued' AND client = ?",
            )
            .bind(client)
            .fetch_one(&mut *tx)
            .await?;
            if mine as usize + runs.len() > options.max_per_client {
                return Ok(InsertOutcome::ClientQuota { queued: mine });
            }
        }
        let now = now_ms();
        if let Some(experiment) = experiment {
            sqlx::query(
                "INSERT INTO experiments (id, name, tags_json, request_json, base_scenario_json, \
                 idempotency_key, request_hash, created_ms) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(&experiment.id)
            .bind(&experiment.name)
            .bind(serde_json::to_string(&experiment.tags).unwrap_or_else(|_| "[]".into()))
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
            let sql = format!(
                "INSERT INTO runs ({RUN_INSERT_COLUMNS}) VALUES ({RUN_INSERT_VALUES}) RETURNING seq"
            );
            let insert = sqlx::query_scalar(sqlx::AssertSqlSafe(sql));
            let seq: i64 = bind_new_run(
                insert,
                run,
                experiment.map(|e| e.id.as_str()),
                patch,
                options.client,
                now,
            )
            .fetch_one(&mut *tx)
            .await?;
            for tag in &run.tags {
                sqlx::query("INSERT OR IGNORE INTO run_tags (run_seq, tag) VALUES (?, ?)")
                    .bind(seq)
                    .bind(tag)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(InsertOutcome::Inserted)
    }

    /// A lone run without tags, idempotency key, patch or per-client quota (what most
    /// submissions are): one `INSERT ... SELECT ... WHERE` the queue has room, so one statement and
    /// one trip to the writer's thread (a writing statement is its own immediate transaction)
    /// instead of four (`BEGIN IMMEDIATE`, the count, the insert, `COMMIT`). Submissions share the
    /// writer with the workers' results: the fewer trips, the shorter they queue for it.
    async fn insert_plain_run(
        &self,
        run: &NewRun,
        client: Option<&str>,
        max_queue: usize,
    ) -> DbResult<InsertOutcome> {
        let sql = format!(
            "INSERT INTO runs ({RUN_INSERT_COLUMNS}) SELECT {RUN_INSERT_VALUES} \
             WHERE (SELECT COALESCE(SUM(runs), 0) FROM run_status_counts WHERE status = 'queued') < ?21 \
             RETURNING seq"
        );
        let insert = sqlx::query_scalar(sqlx::AssertSqlSafe(sql));
        let inserted: Option<i64> = bind_new_run(insert, run, None, None, client, now_ms())
            .bind(i64::try_from(max_queue).unwrap_or(i64::MAX))
            .fetch_optional(&self.writer)
            .await?;
        if inserted.is_some() {
            return Ok(InsertOutcome::Inserted);
        }
        let mut connection = self.writer.acquire().await?;
        Ok(InsertOutcome::QueueFull {
            queued: queued_runs(&mut connection).await?,
        })
    }

    pub async fn get_run(&self, id: &str) -> DbResult<Option<RunRecord>> {
        let sql = format!("SELECT {RUN_COLUMNS}, {RUN_SCENARIO_COLUMNS} FROM runs WHERE id = ?");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let mut run = run_from_row(&row)?;
        run.scenario_json = whole_scenario(&row, std::mem::take(&mut run.scenario_json))?;
        run.attempt_workers = sqlx::query_scalar(
            "SELECT worker FROM run_attempts WHERE run_id = ? ORDER BY attempt, claimed_ms",
        )
        .bind(id)
        .fetch_all(&self.reader)
        .await?;
        Ok(Some(run))
    }

    /// Runs newest first, strictly older than `before_seq` when given, at most `limit`.
    pub async fn list_runs(
        &self,
        filter: &RunFilter,
        before_seq: Option<i64>,
        limit: u32,
    ) -> DbResult<Vec<RunRecord>> {
        let mut query = list_runs_query("", filter, before_seq, limit);
        let rows = query.build().fetch_all(&self.reader).await?;
        rows.iter().map(run_from_row).collect()
    }

    /// SQLite's plan for [`Store::list_runs`] with `filter`: one `detail` per step (`SEARCH runs
    /// USING INDEX ...`, `SCAN runs`, ...), so tests can check every filter has an index.
    pub async fn list_runs_plan(&self, filter: &RunFilter) -> DbResult<Vec<String>> {
        let mut query = list_runs_query("EXPLAIN QUERY PLAN ", filter, Some(i64::MAX), 50);
        let rows = query.build().fetch_all(&self.reader).await?;
        rows.iter().map(|row| row.try_get("detail")).collect()
    }

    pub async fn runs_of_experiment(&self, experiment_id: &str) -> DbResult<Vec<RunRecord>> {
        let sql = format!(
            "SELECT {RUN_SUMMARY_COLUMNS} FROM runs WHERE experiment_id = ? ORDER BY position, seq"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(experiment_id)
            .fetch_all(&self.reader)
            .await?;
        rows.iter().map(run_from_row).collect()
    }

    pub async fn get_experiment(&self, id: &str) -> DbResult<Option<ExperimentRecord>> {
        let row = sqlx::query(
            "SELECT seq, id, name, tags_json, created_ms FROM experiments WHERE id = ?",
        )
        .bind(id)
        .fetch_optional(&self.reader)
        .await?;
        row.as_ref().map(experiment_from_row).transpose()
    }

    pub async fn list_experiments(
        &self,
        before_seq: Option<i64>,
        limit: u32,
    ) -> DbResult<Vec<ExperimentRecord>> {
        let rows = sqlx::query(
            "SELECT seq, id, name, tags_json, created_ms FROM experiments WHERE seq < ? ORDER BY seq DESC LIMIT ?",
        )
        .bind(before_seq.unwrap_or(i64::MAX))
        .bind(i64::from(limit))
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(experiment_from_row).collect()
    }

    /// Cancels a queued run at once, or flags a running one for its worker.
    pub async fn request_cancel(&self, id: &str) -> DbResult<CancelOutcome> {
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        let status: Option<String> = sqlx::query_scalar("SELECT status FROM runs WHERE id = ?")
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
                sqlx::query("UPDATE runs SET status = 'cancelled', finished_ms = ? WHERE id = ? AND status = 'queued'")
                    .bind(now_ms())
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                CancelOutcome::Cancelled
            }
            RunStatus::Running => {
                sqlx::query(
                    "UPDATE runs SET cancel_requested = 1 WHERE id = ? AND status = 'running'",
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
            "SELECT units, name, value FROM metrics WHERE run_id = ? ORDER BY units, name",
        )
        .bind(run_id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(metric_from_row).collect()
    }

    /// The request an experiment was submitted with (JSON, as stored).
    pub async fn experiment_request_json(&self, id: &str) -> DbResult<Option<String>> {
        sqlx::query_scalar("SELECT request_json FROM experiments WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.reader)
            .await
    }

    /// `(run id, label)` of an experiment's runs in position order, without their scenarios.
    pub async fn experiment_run_labels(
        &self,
        experiment_id: &str,
    ) -> DbResult<Vec<(String, String)>> {
        let rows = sqlx::query(
            "SELECT id, label FROM runs WHERE experiment_id = ? ORDER BY position, seq",
        )
        .bind(experiment_id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|row| Ok((row.try_get("id")?, row.try_get("label")?)))
            .collect()
    }

    /// The named metrics of every run of an experiment, in one query: `(run id, metric)`.
    pub async fn experiment_metrics(
        &self,
        experiment_id: &str,
        names: &[&str],
    ) -> DbResult<Vec<(String, MetricRow)>> {
        self.metrics_in_units(experiment_id, &["si", "paper"], names)
            .await
    }

    /// The named metrics in `units` of every run of an experiment, in one query.
    async fn metrics_in_units(
        &self,
        experiment_id: &str,
        units: &[&str],
        names: &[&str],
    ) -> DbResult<Vec<(String, MetricRow)>> {
        let rows = experiment_metrics_query("", experiment_id, units, names)
            .build()
            .fetch_all(&self.reader)
            .await?;
        rows.iter()
            .map(|row| Ok((row.try_get("run_id")?, metric_from_row(row)?)))
            .collect()
    }

    /// SQLite's plan for [`SqliteStore::experiment_metrics`], one `detail` per step (for the
    /// query-plan test).
    pub async fn experiment_metrics_plan(
        &self,
        experiment_id: &str,
        names: &[&str],
    ) -> DbResult<Vec<String>> {
        let rows = experiment_metrics_query(
            "EXPLAIN QUERY PLAN ",
            experiment_id,
            &["si", "paper"],
            names,
        )
        .build()
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(|row| row.try_get("detail")).collect()
    }

    /// The base scenario of a batch's runs (JSON), if the experiment has one.
    pub async fn experiment_base_scenario(&self, id: &str) -> DbResult<Option<String>> {
        Ok(
            sqlx::query_scalar("SELECT base_scenario_json FROM experiments WHERE id = ?")
                .bind(id)
                .fetch_optional(&self.reader)
                .await?
                .flatten(),
        )
    }

    /// The runs of an experiment in position order with the named metrics, for metric columns
    /// ([`metric_columns_query`]); `with_whole` also reads their scenarios as stored (patch, or
    /// whole), else no scenario text at all.
    pub async fn metric_column_runs(
        &self,
        experiment_id: &str,
        with_whole: bool,
        names: &[String],
        paper: bool,
    ) -> DbResult<Vec<MetricColumnRun>> {
        let rows = metric_columns_query("", experiment_id, with_whole, names, paper)
            .build()
            .fetch_all(&self.reader)
            .await?;
        rows.iter()
            .map(|row| metric_column_run(row, names.len()))
            .collect()
    }

    /// SQLite's plan for [`SqliteStore::metric_column_runs`] (for the query-plan test).
    pub async fn metric_column_runs_plan(
        &self,
        experiment_id: &str,
        with_whole: bool,
        names: &[String],
    ) -> DbResult<Vec<String>> {
        let rows = metric_columns_query(
            "EXPLAIN QUERY PLAN ",
            experiment_id,
            with_whole,
            names,
            false,
        )
        .build()
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(|row| row.try_get("detail")).collect()
    }

    /// The named metrics of every run of an experiment, by run id, in one query
    /// ([`experiment_metrics_query`]): SI values, and the paper-unit ones too with `with_paper`.
    pub async fn metrics_of_experiment(
        &self,
        experiment_id: &str,
        names: &[String],
        with_paper: bool,
    ) -> DbResult<std::collections::HashMap<String, Vec<MetricRow>>> {
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let units: &[&str] = if with_paper {
            &["si", "paper"]
        } else {
            &["si"]
        };
        let mut by_run: std::collections::HashMap<String, Vec<MetricRow>> =
            std::collections::HashMap::new();
        for (run_id, metric) in self.metrics_in_units(experiment_id, units, &names).await? {
            by_run.entry(run_id).or_default().push(metric);
        }
        Ok(by_run)
    }

    pub async fn trace_info(&self, run_id: &str) -> DbResult<Option<TraceInfo>> {
        let row = sqlx::query(
            "SELECT columns_json, derived_json, row_count, chunk_rows, encoding, raw_bytes, stored_bytes FROM traces WHERE run_id = ?",
        )
        .bind(run_id)
        .fetch_optional(&self.reader)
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

    /// The chunks of one channel overlapping rows `[first_row, end_row)`, in order: their bytes
    /// read from the trace's file, or from the rows for a trace stored before trace files.
    pub async fn trace_chunks(
        &self,
        run_id: &str,
        channel: usize,
        first_row: usize,
        end_row: usize,
    ) -> DbResult<Vec<ChunkRow>> {
        let rows = sqlx::query(
            "SELECT c.channel, c.chunk, c.first_row, c.row_count, c.data, c.data_offset, c.data_length, t.file \
             FROM trace_chunks c JOIN traces t ON t.run_id = c.run_id \
             WHERE c.run_id = ? AND c.channel = ? AND c.first_row < ? AND c.first_row + c.row_count > ? \
             ORDER BY c.chunk",
        )
        .bind(run_id)
        .bind(channel as i64)
        .bind(end_row as i64)
        .bind(first_row as i64)
        .fetch_all(&self.reader)
        .await?;
        let mut chunks = Vec::with_capacity(rows.len());
        for row in &rows {
            chunks.push(StoredChunk::from_row(row)?);
        }
        let files = self.files.clone();
        tokio::task::spawn_blocking(move || read_chunks(&files, chunks))
            .await
            .map_err(|error| sqlx::Error::Io(std::io::Error::other(error)))?
    }

    /// The controller series a run reported (identified parameters, solve times), by name.
    pub async fn series(&self, run_id: &str) -> DbResult<Vec<SeriesRow>> {
        let rows = sqlx::query(
            "SELECT name, points, time, value FROM run_series WHERE run_id = ? ORDER BY name",
        )
        .bind(run_id)
        .fetch_all(&self.reader)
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

    /// Runs per status, for `/metrics`.
    /// Read from the running totals the triggers of migration `20261217030200_running_totals`
    /// keep, not by counting `runs`: a scrape costs the same at 100 000 runs as at 10.
    pub async fn status_counts(&self) -> DbResult<Vec<(RunStatus, i64)>> {
        let rows = sqlx::query("SELECT status, runs AS n FROM run_status_counts")
            .fetch_all(&self.reader)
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

    /// Bytes stored for traces, for `/metrics`.
    /// The running totals of `trace_totals` (see [`SqliteStore::status_counts`]).
    pub async fn trace_bytes(&self) -> DbResult<(i64, i64)> {
        let row = sqlx::query(
            "SELECT raw_bytes AS raw, stored_bytes AS stored FROM trace_totals WHERE id = 1",
        )
        .fetch_one(&self.reader)
        .await?;
        Ok((row.try_get("raw")?, row.try_get("stored")?))
    }

    /// Removes the trace files no `traces` row names (orphans of a crash between a file and its
    /// commit, or between a delete's commit and its unlinks) and no running claim may still be
    /// writing; returns how many. Run at start-up, before any worker.
    pub async fn sweep_trace_files(&self) -> DbResult<usize> {
        let named: std::collections::HashSet<String> =
            sqlx::query_scalar("SELECT file FROM traces WHERE file IS NOT NULL")
                .fetch_all(&self.reader)
                .await?
                .into_iter()
                .collect();
        let held: std::collections::HashSet<String> = sqlx::query_scalar(
            "SELECT claim_token FROM runs WHERE status = 'running' AND claim_token IS NOT NULL",
        )
        .fetch_all(&self.reader)
        .await?
        .into_iter()
        .collect();
        let files = self.files.clone();
        Ok(
            tokio::task::spawn_blocking(move || files.sweep(&named, &held))
                .await
                .map_err(|error| sqlx::Error::Io(std::io::Error::other(error)))??,
        )
    }

    /// Unlinks the files of traces whose rows a committed transaction deleted, off the runtime.
    pub(crate) async fn remove_trace_files(&self, files: Vec<String>) {
        if files.is_empty() {
            return;
        }
        let traces = self.files.clone();
        let _ = tokio::task::spawn_blocking(move || traces.remove(&files)).await;
    }
}

/// Runs waiting in the queue, from the running totals (no count over the queue's index).
pub(crate) async fn queued_runs(connection: &mut sqlx::SqliteConnection) -> DbResult<i64> {
    let queued: Option<i64> =
        sqlx::query_scalar("SELECT runs FROM run_status_counts WHERE status = 'queued'")
            .fetch_optional(connection)
            .await?;
    Ok(queued.unwrap_or(0))
}

/// The columns a submission inserts into `runs`, bound by [`bind_new_run`] as `?1` to `?20`.
const RUN_INSERT_COLUMNS: &str = "id, experiment_id, position, label, name, tags_json, controller, \
     controller_key, scenario_json, scenario_hash, code_version, duration_s, idempotency_key, request_hash, \
     created_ms, scenario_patch_json, client, keep_trace, trace_decimate, seed";
const RUN_INSERT_VALUES: &str =
    "?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19, ?20";

type RunInsert<'q> =
    sqlx::query::QueryScalar<'q, Sqlite, i64, <Sqlite as sqlx::Database>::Arguments>;

/// Binds [`RUN_INSERT_COLUMNS`] of `run` (its scenario left empty when stored as `patch`).
fn bind_new_run<'q>(
    insert: RunInsert<'q>,
    run: &'q NewRun,
    experiment_id: Option<&'q str>,
    patch: Option<String>,
    client: Option<&'q str>,
    now: i64,
) -> RunInsert<'q> {
    insert
        .bind(&run.id)
        .bind(experiment_id)
        .bind(run.position)
        .bind(&run.label)
        .bind(&run.name)
        .bind(serde_json::to_string(&run.tags).unwrap_or_else(|_| "[]".into()))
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
        .bind(client)
        .bind(run.trace.stride().is_some())
        .bind(run.trace.stride().map_or(1, i64::from))
        .bind(seed_text(run.seed))
}

/// Whether `run`, submitted alone, needs none of [`SqliteStore::insert_batch`]'s checks beyond
/// the queue's room: no experiment, idempotency key, tags, patch or per-client quota.
fn is_plain(experiment: Option<&NewExperiment>, run: &NewRun, options: &BatchOptions<'_>) -> bool {
    experiment.is_none()
        && run.idempotency_key.is_none()
        && run.tags.is_empty()
        && options.scenario_patches.iter().all(Option::is_none)
        && (options.client.is_none() || options.max_per_client == 0)
}

/// A row of [`metric_columns_query`] with `names` metric columns.
pub(crate) fn metric_column_run<R: Row>(row: &R, names: usize) -> DbResult<MetricColumnRun>
where
    for<'r> String: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'r> f64: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'a> &'a str: sqlx::ColumnIndex<R>,
    usize: sqlx::ColumnIndex<R>,
{
    let first_value = row.len() - names;
    Ok(MetricColumnRun {
        id: row.try_get("id")?,
        label: row.try_get("label")?,
        controller: row.try_get("controller")?,
        status: row.try_get("status")?,
        tags_json: row.try_get("tags_json")?,
        scenario_patch_json: row.try_get("scenario_patch_json")?,
        seed: row.try_get("seed")?,
        whole_scenario: row.try_get("whole_scenario")?,
        values: (first_value..row.len())
            .map(|i| row.try_get(i))
            .collect::<Result<_, _>>()?,
    })
}

/// The experiment an idempotency key was used for, when the key is `experiment`'s: the same
/// experiment when the request matches, a conflict when it does not.
async fn replayed_experiment(
    tx: &mut sqlx::SqliteConnection,
    experiment: Option<&NewExperiment>,
) -> DbResult<Option<InsertOutcome>> {
    let Some((key, hash)) =
        experiment.and_then(|e| Some((e.idempotency_key.as_ref()?, &e.request_hash)))
    else {
        return Ok(None);
    };
    let Some(row) =
        sqlx::query("SELECT id, request_hash FROM experiments WHERE idempotency_key = ?")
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
        sqlx::query_scalar("SELECT id FROM runs WHERE experiment_id = ? ORDER BY position, seq")
            .bind(&id)
            .fetch_all(&mut *tx)
            .await?;
    Ok(Some(InsertOutcome::ReplayedExperiment { id, run_ids }))
}

/// Appends the statements that write a run's trace (its row and its chunks' rows, 100 a
/// statement) to `sql`, a script of statements sent to the writer at once. The chunks' bytes are
/// in `file` (written before, see `trace_files`); their rows say where.
pub(crate) fn push_trace(
    sql: &mut QueryBuilder<Sqlite>,
    run_id: &str,
    trace: &EncodedTrace,
    encoding: &str,
    decimation: u32,
    file: &str,
) {
    sql.push(
        "INSERT INTO traces (run_id, columns_json, derived_json, row_count, chunk_rows, encoding, \
         raw_bytes, stored_bytes, decimation, file) ",
    );
    sql.push_values([trace], |mut row, trace| {
        row.push_bind(run_id.to_string())
            .push_bind(serde_json::to_string(&trace.columns).unwrap_or_else(|_| "[]".into()))
            .push_bind(serde_json::to_string(&trace.derived).unwrap_or_else(|_| "[]".into()))
            .push_bind(trace.row_count as i64)
            .push_bind(trace.chunk_rows as i64)
            .push_bind(encoding.to_string())
            .push_bind(trace.raw_bytes() as i64)
            .push_bind(trace.stored_bytes() as i64)
            .push_bind(i64::from(decimation))
            .push_bind(file.to_string());
    });
    sql.push(";\n");
    let chunks: Vec<_> = trace.chunks.iter().zip(layout(trace)).collect();
    for batch in chunks.chunks(100) {
        sql.push(
            "INSERT INTO trace_chunks (run_id, channel, chunk, first_row, row_count, data_offset, data_length) ",
        );
        sql.push_values(batch, |mut row, (chunk, (offset, length))| {
            row.push_bind(run_id.to_string())
                .push_bind(chunk.channel as i64)
                .push_bind(chunk.chunk as i64)
                .push_bind(chunk.first_row as i64)
                .push_bind(chunk.rows as i64)
                .push_bind(*offset as i64)
                .push_bind(*length as i64);
        });
        sql.push(";\n");
    }
}

/// A chunk as its row stores it: its bytes in the row (a trace stored before trace files), or
/// where they lie in its trace's file.
pub struct StoredChunk {
    pub chunk: ChunkRow,
    /// `(file, offset, length)` when the bytes are in a file.
    pub in_file: Option<(String, u64, u64)>,
}

impl StoredChunk {
    /// From a row with the columns of `trace_chunks` and `traces.file`.
    pub fn from_row(row: &sqlx::sqlite::SqliteRow) -> DbResult<StoredChunk> {
        let data: Option<Vec<u8>> = row.try_get("data")?;
        let in_file = match data {
            Some(_) => None,
            None => {
                let file: Option<String> = row.try_get("file")?;
                let offset: Option<i64> = row.try_get("data_offset")?;
                let length: Option<i64> = row.try_get("data_length")?;
                match (file, offset, length) {
                    (Some(file), Some(offset), Some(length)) => {
                        Some((file, offset as u64, length as u64))
                    }
                    _ => return Err(decode_error("trace_chunks.data", "NULL without a file")),
                }
            }
        };
        Ok(StoredChunk {
            chunk: ChunkRow {
                channel: row.try_get::<i64, _>("channel")? as usize,
                chunk: row.try_get::<i64, _>("chunk")? as usize,
                first_row: row.try_get::<i64, _>("first_row")? as usize,
                rows: row.try_get::<i64, _>("row_count")? as usize,
                data: data.unwrap_or_default(),
            },
            in_file,
        })
    }
}

/// The chunks with their bytes, those in files read from them (each file opened once).
pub fn read_chunks(files: &TraceFiles, chunks: Vec<StoredChunk>) -> DbResult<Vec<ChunkRow>> {
    let mut open: Option<(String, std::fs::File)> = None;
    let mut read = Vec::with_capacity(chunks.len());
    for StoredChunk { mut chunk, in_file } in chunks {
        if let Some((file, offset, length)) = in_file {
            if open.as_ref().is_none_or(|(name, _)| *name != file) {
                open = Some((file.clone(), std::fs::File::open(files.path(&file))?));
            }
            let (_, handle) = open.as_ref().expect("opened above");
            chunk.data = trace_files::read_at(handle, offset, length)?;
        }
        read.push(chunk);
    }
    Ok(read)
}

/// After `prefix` (empty, or `EXPLAIN QUERY PLAN `), the runs of an experiment in position order
/// for its metric columns, each with the named metrics as its last columns (`v0`, `v1`, ...):
/// the SI value, or with `paper` the paper-unit one where the run has a paper row (SI stays the
/// fallback for metrics without a paper figure, as Table 1 does). One query and one row per run:
/// the metrics were a second query of a row per run and metric, and handing rows over (sqlx sends
/// them one at a time from SQLite's connection thread) cost more than the lookups themselves.
/// Without the scenarios every run column is in `runs_by_experiment_columns`, so no run row is
/// read (a run's whole stored scenario makes its row ~3 kB: 10 000 of them did not fit a
/// reader's page cache); each metric is one lookup of the primary key (run, units, name), where a
/// run's metrics are side by side. The same SQL serves both backends.
pub(crate) fn metric_columns_query<DB: sqlx::Database>(
    prefix: &str,
    experiment_id: &str,
    with_whole: bool,
    names: &[String],
    paper: bool,
) -> QueryBuilder<DB>
where
    for<'t> String: sqlx::Encode<'t, DB> + sqlx::Type<DB>,
{
    let mut query = QueryBuilder::<DB>::new(format!(
        "{prefix}SELECT id, label, controller, status, tags_json, seed, "
    ));
    query.push(if with_whole {
        "scenario_patch_json, \
         CASE WHEN scenario_patch_json IS NULL THEN scenario_json END AS whole_scenario"
    } else {
        "CAST(NULL AS TEXT) AS scenario_patch_json, CAST(NULL AS TEXT) AS whole_scenario"
    });
    let units = if paper { "('si', 'paper')" } else { "('si')" };
    for (i, name) in names.iter().enumerate() {
        query.push(format!(
            ", (SELECT m.value FROM metrics m WHERE m.run_id = r.id AND m.units IN {units} \
             AND m.name = "
        ));
        query.push_bind(name.clone());
        query.push(format!(" ORDER BY m.units = 'paper' DESC LIMIT 1) AS v{i}"));
    }
    query.push(" FROM runs r WHERE experiment_id = ");
    query.push_bind(experiment_id.to_owned());
    query.push(" ORDER BY position, seq");
    query
}

/// The named metrics in `units` of an experiment's runs, after `prefix` (empty, or
/// `EXPLAIN QUERY PLAN `).
///
/// `CROSS JOIN` keeps `runs` the outer loop (SQLite's documented way to fix the join order; left
/// to itself the planner had walked an index by metric name over every run in the database and
/// looked each one's experiment up: 1.7 s instead of 55 ms for 10 000 runs of an experiment among
/// 100 000). The runs come from `runs_by_experiment_columns` (their ids are in it: no run row is
/// read), then each run's metrics as one range of the primary key: `+` before the units and the
/// name keeps them out of the key's search, so a run's metrics are one seek and a read through
/// its ~40 rows, filtered, instead of a seek per unit system and name (52 for a table's 26 names
/// in both units; in `sqlite3` over the 10 000 runs of the queries bench's experiment, 0.08-0.12 s
/// instead of 0.35-0.60 s for the same 359 360 rows). Migration `20261217061000` dropped the
/// index by name and run that this read before: it cost every stored result ~42 leaf-page writes.
fn experiment_metrics_query(
    prefix: &str,
    experiment_id: &str,
    units: &[&str],
    names: &[&str],
) -> QueryBuilder<Sqlite> {
    let mut query = QueryBuilder::<Sqlite>::new(format!(
        "{prefix}SELECT m.run_id, m.units, m.name, m.value FROM runs r \
         CROSS JOIN metrics m ON m.run_id = r.id WHERE r.experiment_id = "
    ));
    query
        .push_bind(experiment_id.to_owned())
        .push(" AND +m.units IN (");
    let mut separated = query.separated(", ");
    for units in units {
        separated.push_bind((*units).to_owned());
    }
    query.push(") AND +m.name IN (");
    let mut separated = query.separated(", ");
    for name in names {
        separated.push_bind((*name).to_owned());
    }
    query.push(")");
    query
}
