//! [`Store`]: the one interface the service, the API and the workers use, over either backend.
//! Every method does the same on both; only the SQL behind it differs (SQLite in `store.rs`,
//! PostgreSQL in `postgres.rs`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::{
    BatchOptions, CancelOutcome, ChunkRow, DbResult, DeletedRun, ExperimentRecord, InsertOutcome,
    MetricColumnRun, MetricRow, NewExperiment, NewRun, Patch, PgStore, RunFilter, RunRecord,
    SeriesRow, SqliteStore, TraceInfo,
};
use crate::storage::StorageHealth;

/// Where the data lives: `--database` is a SQLite file path, or a `postgres://` (or
/// `postgresql://`) URL, whose query string passes TLS and other options to sqlx's driver.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    Sqlite(PathBuf),
    Postgres(String),
}

impl Location {
    pub fn parse(database: &Path) -> Location {
        let text = database.to_string_lossy();
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            Location::Postgres(text.into_owned())
        } else {
            Location::Sqlite(database.to_path_buf())
        }
    }

    /// Whether several hosts can share it (SQLite is one file on one host).
    pub fn is_shared(&self) -> bool {
        matches!(self, Location::Postgres(_))
    }

    /// For logs and messages: a URL's password is replaced by `***`.
    pub fn redacted(&self) -> String {
        match self {
            Location::Sqlite(path) => path.display().to_string(),
            Location::Postgres(url) => redact_password(url),
        }
    }
}

/// `postgres://user:secret@host/db` → `postgres://user:***@host/db`.
fn redact_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let authority_end = rest.find('/').unwrap_or(rest.len());
    let authority = &rest[..authority_end];
    match (authority.rfind('@'), authority.find(':')) {
        (Some(at), Some(colon)) if colon < at => {
            format!("{scheme}://{}:***{}", &authority[..colon], &rest[at..])
        }
        _ => url.to_string(),
    }
}

/// The store of runs, experiments, metrics and traces.
#[derive(Clone)]
pub enum Store {
    Sqlite(SqliteStore),
    Postgres(PgStore),
}

/// Forwards each listed method to the backend's method of the same name.
macro_rules! forward {
    ($( $(#[$doc:meta])* fn $name:ident(&self $(, $arg:ident : $ty:ty)*) -> $ret:ty; )*) => {
        impl Store {
            $(
                $(#[$doc])*
                pub async fn $name(&self $(, $arg: $ty)*) -> $ret {
                    match self {
                        Store::Sqlite(store) => store.$name($($arg),*).await,
                        Store::Postgres(store) => store.$name($($arg),*).await,
                    }
                }
            )*
        }
    };
}

impl Store {
    /// Opens (creating a SQLite file if needed) and migrates the database `database` names (see
    /// [`Location`]).
    pub async fn open(database: &Path, read_connections: u32) -> DbResult<Store> {
        Self::open_at(&Location::parse(database), read_connections).await
    }

    pub async fn open_at(location: &Location, read_connections: u32) -> DbResult<Store> {
        Self::open_with_traces(location, read_connections, None).await
    }

    /// [`Store::open_at`], a SQLite store's trace files under `trace_dir` (by default beside the
    /// database: [`super::default_trace_dir`]). PostgreSQL keeps chunks in its rows.
    pub async fn open_with_traces(
        location: &Location,
        read_connections: u32,
        trace_dir: Option<&Path>,
    ) -> DbResult<Store> {
        Ok(match location {
            Location::Sqlite(path) => {
                let default = super::default_trace_dir(path);
                let traces = trace_dir.unwrap_or(&default);
                Store::Sqlite(SqliteStore::open_with_traces(path, read_connections, traces).await?)
            }
            Location::Postgres(url) => Store::Postgres(PgStore::open(url, read_connections).await?),
        })
    }

    /// What is known of the storage under this database (shared by every clone).
    pub fn health(&self) -> &Arc<StorageHealth> {
        match self {
            Store::Sqlite(store) => store.health(),
            Store::Postgres(store) => store.health(),
        }
    }

    /// SQLite's plan for the metrics of an experiment's runs (metric columns and tables), for
    /// the query-plan test; an error on PostgreSQL, as for [`Store::list_runs_plan`].
    pub async fn experiment_metrics_plan(
        &self,
        experiment_id: &str,
        names: &[&str],
    ) -> DbResult<Vec<String>> {
        match self {
            Store::Sqlite(store) => store.experiment_metrics_plan(experiment_id, names).await,
            Store::Postgres(_) => Err(sqlx::Error::Protocol(
                "query plans are reported for SQLite only".into(),
            )),
        }
    }

    /// SQLite's plan for the runs of an experiment's metric columns (for the query-plan test);
    /// an error on PostgreSQL.
    pub async fn metric_column_runs_plan(
        &self,
        experiment_id: &str,
        with_whole: bool,
        names: &[String],
    ) -> DbResult<Vec<String>> {
        match self {
            Store::Sqlite(store) => {
                store
                    .metric_column_runs_plan(experiment_id, with_whole, names)
                    .await
            }
            Store::Postgres(_) => Err(sqlx::Error::Protocol(
                "query plans are reported for SQLite only".into(),
            )),
        }
    }

    /// SQLite's plan for [`Store::list_runs`] with `filter` (for the query-plan test); an
    /// error on PostgreSQL, whose planner is checked by its own statistics.
    pub async fn list_runs_plan(&self, filter: &RunFilter) -> DbResult<Vec<String>> {
        match self {
            Store::Sqlite(store) => store.list_runs_plan(filter).await,
            Store::Postgres(_) => Err(sqlx::Error::Protocol(
                "query plans are reported for SQLite only".into(),
            )),
        }
    }

    /// Keeps the store its size: on SQLite checkpoints the WAL and returns freed pages
    /// (`maintenance.rs`); PostgreSQL checkpoints and autovacuums on its own.
    pub async fn maintain(&self) -> DbResult<super::Maintenance> {
        match self {
            Store::Sqlite(store) => store.maintain().await,
            Store::Postgres(_) => Ok(super::Maintenance::default()),
        }
    }

    /// Bytes of the WAL file (SQLite; 0 on PostgreSQL, whose files are the server's).
    pub fn wal_bytes(&self) -> u64 {
        match self {
            Store::Sqlite(store) => store.wal_bytes(),
            Store::Postgres(_) => 0,
        }
    }

    /// Bytes of the database file (SQLite; 0 on PostgreSQL).
    pub fn database_bytes(&self) -> u64 {
        match self {
            Store::Sqlite(store) => store.database_bytes(),
            Store::Postgres(_) => 0,
        }
    }

    /// The directory of a SQLite store's trace files (`None` on PostgreSQL).
    pub fn trace_dir(&self) -> Option<&Path> {
        match self {
            Store::Sqlite(store) => Some(store.trace_files().root()),
            Store::Postgres(_) => None,
        }
    }

    /// Removes the trace files no stored trace names (SQLite; see
    /// [`SqliteStore::sweep_trace_files`]); how many. Nothing to do on PostgreSQL.
    pub async fn sweep_trace_files(&self) -> DbResult<usize> {
        match self {
            Store::Sqlite(store) => store.sweep_trace_files().await,
            Store::Postgres(_) => Ok(0),
        }
    }

    /// The backend's name, for logs and `/metrics`.
    pub fn backend(&self) -> &'static str {
        match self {
            Store::Sqlite(_) => "sqlite",
            Store::Postgres(_) => "postgres",
        }
    }
}

forward! {
    /// Flushes what the backend buffers (SQLite: copies the WAL into the database).
    fn checkpoint(&self) -> DbResult<()>;
    fn close(&self) -> ();
    fn ping(&self) -> DbResult<()>;
    /// Rewrites the one row of `write_probe`: does the database still take writes?
    fn probe_write(&self) -> DbResult<()>;
    /// Inserts runs (and their experiment) in one transaction, unless the queue would overflow
    /// or the run's idempotency key was seen before. Committed before returning.
    fn insert_runs(&self, experiment: Option<&NewExperiment>, runs: &[NewRun], max_queue: usize) -> DbResult<InsertOutcome>;
    /// [`Store::insert_runs`] with scenario patches, a per-client quota, and the experiment's
    /// idempotency key.
    fn insert_batch(&self, experiment: Option<&NewExperiment>, runs: &[NewRun], options: BatchOptions<'_>) -> DbResult<InsertOutcome>;
    fn get_run(&self, id: &str) -> DbResult<Option<RunRecord>>;
    /// Runs newest first, strictly older than `before_seq` when given, at most `limit`.
    fn list_runs(&self, filter: &RunFilter, before_seq: Option<i64>, limit: u32) -> DbResult<Vec<RunRecord>>;
    fn runs_of_experiment(&self, experiment_id: &str) -> DbResult<Vec<RunRecord>>;
    fn get_experiment(&self, id: &str) -> DbResult<Option<ExperimentRecord>>;
    fn list_experiments(&self, before_seq: Option<i64>, limit: u32) -> DbResult<Vec<ExperimentRecord>>;
    /// Cancels a queued run at once, or flags a running one for its worker.
    fn request_cancel(&self, id: &str) -> DbResult<CancelOutcome>;
    fn metrics(&self, run_id: &str) -> DbResult<Vec<MetricRow>>;
    /// The request an experiment was submitted with (JSON, as stored).
    fn experiment_request_json(&self, id: &str) -> DbResult<Option<String>>;
    /// `(run id, label)` of an experiment's runs in position order, without their scenarios.
    fn experiment_run_labels(&self, experiment_id: &str) -> DbResult<Vec<(String, String)>>;
    /// The named metrics of every run of an experiment, in one query: `(run id, metric)`.
    fn experiment_metrics(&self, experiment_id: &str, names: &[&str]) -> DbResult<Vec<(String, MetricRow)>>;
    /// The base scenario of a batch's runs (JSON), if the experiment has one.
    fn experiment_base_scenario(&self, id: &str) -> DbResult<Option<String>>;
    /// The runs of an experiment in position order with the named metrics (SI, or paper units
    /// where a run has them with `paper`), for metric columns.
    fn metric_column_runs(&self, experiment_id: &str, with_whole: bool, names: &[String], paper: bool) -> DbResult<Vec<MetricColumnRun>>;
    /// The metrics of every run of an experiment, by run id: SI, and paper units with `with_paper`.
    fn metrics_of_experiment(&self, experiment_id: &str, names: &[String], with_paper: bool) -> DbResult<std::collections::HashMap<String, Vec<MetricRow>>>;
    fn trace_info(&self, run_id: &str) -> DbResult<Option<TraceInfo>>;
    /// The chunks of one channel overlapping rows `[first_row, end_row)`, in order.
    fn trace_chunks(&self, run_id: &str, channel: usize, first_row: usize, end_row: usize) -> DbResult<Vec<ChunkRow>>;
    /// The controller series a run reported (identified parameters, solve times), by name.
    fn series(&self, run_id: &str) -> DbResult<Vec<SeriesRow>>;
    /// Runs per status, for `/metrics`.
    fn status_counts(&self) -> DbResult<Vec<(crate::domain::RunStatus, i64)>>;
    /// Bytes stored for traces, for `/metrics`.
    fn trace_bytes(&self) -> DbResult<(i64, i64)>;
    /// Deletes a run and everything stored about it; `None` when there is no such run.
    fn delete_run(&self, id: &str) -> DbResult<Option<DeletedRun>>;
    /// Deletes an experiment and its runs; `None` when there is no such experiment.
    fn delete_experiment(&self, id: &str) -> DbResult<Option<Vec<DeletedRun>>>;
    /// Renames or retags a run; false when there is no such run.
    fn update_run(&self, id: &str, patch: &Patch) -> DbResult<bool>;
    /// Renames or retags an experiment (not its runs); false when there is no such experiment.
    fn update_experiment(&self, id: &str, patch: &Patch) -> DbResult<bool>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_selects_postgres_and_anything_else_is_a_sqlite_path() {
        assert_eq!(
            Location::parse(Path::new("postgres://u@h/db")),
            Location::Postgres("postgres://u@h/db".into())
        );
        assert!(Location::parse(Path::new("postgresql://h/db")).is_shared());
        assert_eq!(
            Location::parse(Path::new("rovlab.db")),
            Location::Sqlite("rovlab.db".into())
        );
        assert!(!Location::parse(Path::new("./postgres:/x.db")).is_shared());
    }

    #[test]
    fn a_password_never_reaches_a_log() {
        let location = Location::parse(Path::new(
            "postgres://rov:s3cret@db:5432/rovlab?sslmode=require",
        ));
        assert_eq!(
            location.redacted(),
            "postgres://rov:***@db:5432/rovlab?sslmode=require"
        );
        let plain = Location::parse(Path::new("postgres://rov@db/rovlab"));
        assert_eq!(plain.redacted(), "postgres://rov@db/rovlab");
    }
}
