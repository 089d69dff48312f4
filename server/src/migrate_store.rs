//! `rovlab-server migrate-store --from rovlab.db --to postgres://...`: moves a lab that outgrew
//! one machine to PostgreSQL with its history. Every experiment, run (with its `seq`, so page
//! tokens stay valid), tag, metric, trace, chunk, series and attempt is copied in one PostgreSQL
//! transaction (all or nothing: a failed copy leaves the target empty, and it can be run again),
//! into a target that must hold no runs or experiments yet. Then both stores are compared: the
//! rows of every table, and a SHA-256 of every run's trace chunks. Chunks whose bytes are in the
//! SQLite store's trace files (`store/trace_files.rs`) are read from them into PostgreSQL's rows.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, bail};
use futures::TryStreamExt;
use sha2::{Digest, Sha256};
use sqlx::postgres::PgPool;
use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqliteRow};
use sqlx::{Postgres, QueryBuilder, Row};

use crate::store::{
    ChunkRow, Location, Store, StoredChunk, TraceFiles, default_trace_dir, read_chunks,
};

/// The tables copied, parents before children (foreign keys).
const TABLES: [&str; 8] = [
    "experiments",
    "runs",
    "run_tags",
    "metrics",
    "traces",
    "trace_chunks",
    "run_series",
    "run_attempts",
];
/// Rows per multi-row INSERT (PostgreSQL allows 65 535 parameters a statement).
const BATCH_ROWS: usize = 500;

/// What was copied: rows per table.
#[derive(Debug, Clone, PartialEq)]
pub struct Copied {
    pub rows: Vec<(String, i64)>,
    pub traces_checked: usize,
}

/// The chunks of the SQLite store with their bytes, in (run, channel, chunk) order.
const SQLITE_CHUNKS: &str = "SELECT c.run_id, c.channel, c.chunk, c.first_row, c.row_count, c.data, \
     c.data_offset, c.data_length, t.file FROM trace_chunks c JOIN traces t ON t.run_id = c.run_id \
     ORDER BY c.run_id, c.channel, c.chunk";

/// Runs the command: copies, verifies, and prints what it did. `from_traces` is the SQLite
/// store's trace directory when it is not the default one beside it.
pub async fn run(from: &Path, from_traces: Option<&Path>, to: &Path) -> anyhow::Result<()> {
    let default = default_trace_dir(from);
    let copied = migrate_with_traces(from, from_traces.unwrap_or(&default), to).await?;
    for (table, rows) in &copied.rows {
        println!("{table}: {rows} rows copied and counted on both sides");
    }
    println!(
        "traces: {} checksums equal on both sides",
        copied.traces_checked
    );
    Ok(())
}

/// Copies the SQLite store at `from` (its trace files in the default directory beside it) into
/// the empty PostgreSQL store at `to` and verifies it.
pub async fn migrate(from: &Path, to: &Path) -> anyhow::Result<Copied> {
    migrate_with_traces(from, &default_trace_dir(from), to).await
}

/// [`migrate`] with the SQLite store's trace files under `from_traces`.
pub async fn migrate_with_traces(
    from: &Path,
    from_traces: &Path,
    to: &Path,
) -> anyhow::Result<Copied> {
    let Location::Postgres(url) = Location::parse(to) else {
        bail!("--to must be a postgres:// URL (got {})", to.display());
    };
    if !from.is_file() {
        bail!("--from: no SQLite store at {}", from.display());
    }
    // Both stores opened as the server would: the source migrated to this version's schema.
    Store::open(from, 1)
        .await
        .context("opening the SQLite store")?
        .close()
        .await;
    Store::open(to, 1)
        .await
        .context("opening the PostgreSQL store")?
        .close()
        .await;
    let source =
        SqlitePool::connect_with(SqliteConnectOptions::new().filename(from).read_only(true))
            .await?;
    let target = PgPool::connect(&url).await?;
    let held: i64 = sqlx::query_scalar(
        "SELECT (SELECT COUNT(*) FROM runs) + (SELECT COUNT(*) FROM experiments)",
    )
    .fetch_one(&target)
    .await?;
    if held > 0 {
        bail!(
            "--to: the PostgreSQL store already holds {held} runs and experiments; migrate-store \
             copies into an empty one only"
        );
    }
    let files = TraceFiles::new(from_traces.to_path_buf());
    copy_all(&source, &files, &target).await?;
    let copied = verify(&source, &files, &target).await?;
    source.close().await;
    target.close().await;
    Ok(copied)
}

/// How a column is read from SQLite and bound for PostgreSQL, from its PostgreSQL type.
#[derive(Debug, Clone, Copy)]
enum Kind {
    Text,
    Int,
    Real,
    Bool,
    Bytes,
}

async fn columns(target: &PgPool, table: &str) -> anyhow::Result<Vec<(String, Kind)>> {
    let rows = sqlx::query(
        "SELECT column_name::TEXT AS name, data_type::TEXT AS kind FROM information_schema.columns \
         WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
    )
    .bind(table)
    .fetch_all(target)
    .await?;
    rows.iter()
        .map(|row| {
            let name: String = row.try_get("name")?;
            let kind: String = row.try_get("kind")?;
            let kind = match kind.as_str() {
                "text" => Kind::Text,
                "bigint" | "integer" => Kind::Int,
                "double precision" => Kind::Real,
                "boolean" => Kind::Bool,
                "bytea" => Kind::Bytes,
                other => bail!("{table}.{name}: no copy rule for the type {other}"),
            };
            Ok((name, kind))
        })
        .collect()
}

async fn copy_all(source: &SqlitePool, files: &TraceFiles, target: &PgPool) -> anyhow::Result<()> {
    let mut tx = target.begin().await?;
    for table in TABLES {
        if table == "trace_chunks" {
            copy_chunks(source, files, &mut tx).await?;
            continue;
        }
        let columns = columns(target, table).await?;
        let names: Vec<&str> = columns.iter().map(|(name, _)| name.as_str()).collect();
        let list = names.join(", ");
        let select = format!("SELECT {list} FROM {table}");
        let mut rows = sqlx::query(sqlx::AssertSqlSafe(select)).fetch(source);
        let mut batch: Vec<SqliteRow> = Vec::with_capacity(BATCH_ROWS);
        while let Some(row) = rows.try_next().await? {
            batch.push(row);
            if batch.len() == BATCH_ROWS {
                insert(&mut tx, table, &list, &columns, &batch).await?;
                batch.clear();
            }
        }
        if !batch.is_empty() {
            insert(&mut tx, table, &list, &columns, &batch).await?;
        }
    }
    for table in ["experiments", "runs"] {
        let sql = format!(
            "SELECT setval(pg_get_serial_sequence('{table}', 'seq'), COALESCE(MAX(seq), 0) + 1, false) FROM {table}"
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    Ok(())
}

/// Copies every chunk, its bytes read from the row or from its trace's file.
async fn copy_chunks(
    source: &SqlitePool,
    files: &TraceFiles,
    tx: &mut sqlx::PgConnection,
) -> anyhow::Result<()> {
    let mut rows = sqlx::query(SQLITE_CHUNKS).fetch(source);
    while let Some(batch) = next_chunks(&mut rows, files).await? {
        let mut insert = QueryBuilder::<Postgres>::new(
            "INSERT INTO trace_chunks (run_id, channel, chunk, first_row, row_count, data) ",
        );
        insert.push_values(batch, |mut values, (run_id, chunk)| {
            values
                .push_bind(run_id)
                .push_bind(chunk.channel as i64)
                .push_bind(chunk.chunk as i64)
                .push_bind(chunk.first_row as i64)
                .push_bind(chunk.rows as i64)
                .push_bind(chunk.data);
        });
        insert
            .build()
            .execute(&mut *tx)
            .await
            .context("copying into trace_chunks")?;
    }
    Ok(())
}

/// The next [`BATCH_ROWS`] chunks of [`SQLITE_CHUNKS`] with their bytes; `None` at the end.
async fn next_chunks(
    rows: &mut (impl futures::Stream<Item = Result<SqliteRow, sqlx::Error>> + Unpin),
    files: &TraceFiles,
) -> anyhow::Result<Option<Vec<(String, ChunkRow)>>> {
    let mut runs = Vec::with_capacity(BATCH_ROWS);
    let mut chunks = Vec::with_capacity(BATCH_ROWS);
    while let Some(row) = rows.try_next().await? {
        runs.push(row.try_get::<String, _>("run_id")?);
        chunks.push(StoredChunk::from_row(&row)?);
        if chunks.len() == BATCH_ROWS {
            break;
        }
    }
    if chunks.is_empty() {
        return Ok(None);
    }
    let chunks = read_chunks(files, chunks).context("reading the SQLite store's trace files")?;
    Ok(Some(runs.into_iter().zip(chunks).collect()))
}

async fn insert(
    tx: &mut sqlx::PgConnection,
    table: &str,
    list: &str,
    columns: &[(String, Kind)],
    rows: &[SqliteRow],
) -> anyhow::Result<()> {
    let mut insert = QueryBuilder::<Postgres>::new(format!("INSERT INTO {table} ({list}) "));
    let mut failed = None;
    insert.push_values(rows, |mut values, row| {
        for (name, kind) in columns {
            let bound = match kind {
                Kind::Text => row.try_get::<Option<String>, _>(name.as_str()).map(|v| {
                    values.push_bind(v);
                }),
                Kind::Int => row.try_get::<Option<i64>, _>(name.as_str()).map(|v| {
                    values.push_bind(v);
                }),
                // A REAL column may hold an integer (SQLite's storage classes are per value).
                Kind::Real => row
                    .try_get::<Option<f64>, _>(name.as_str())
                    .or_else(|_| {
                        row.try_get::<Option<i64>, _>(name.as_str())
                            .map(|v| v.map(|v| v as f64))
                    })
                    .map(|v| {
                        values.push_bind(v);
                    }),
                Kind::Bool => row.try_get::<Option<i64>, _>(name.as_str()).map(|v| {
                    values.push_bind(v.map(|v| v != 0));
                }),
                Kind::Bytes => row.try_get::<Option<Vec<u8>>, _>(name.as_str()).map(|v| {
                    values.push_bind(v);
                }),
            };
            if let Err(error) = bound {
                failed.get_or_insert(format!("{table}.{name}: {error}"));
            }
        }
    });
    if let Some(failed) = failed {
        bail!("reading the SQLite store: {failed}");
    }
    insert
        .build()
        .execute(&mut *tx)
        .await
        .with_context(|| format!("copying into {table}"))?;
    Ok(())
}

/// Counts every table on both sides and compares each run's trace checksum.
async fn verify(
    source: &SqlitePool,
    files: &TraceFiles,
    target: &PgPool,
) -> anyhow::Result<Copied> {
    let mut rows = Vec::new();
    for table in TABLES {
        let sql = format!("SELECT COUNT(*) FROM {table}");
        let from: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql.clone()))
            .fetch_one(source)
            .await?;
        let to: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .fetch_one(target)
            .await?;
        if from != to {
            bail!("verification failed: {table} has {from} rows in SQLite and {to} in PostgreSQL");
        }
        rows.push((table.to_string(), to));
    }
    let mut from = Checksums::default();
    let mut source_rows = sqlx::query(SQLITE_CHUNKS).fetch(source);
    while let Some(batch) = next_chunks(&mut source_rows, files).await? {
        for (run, chunk) in &batch {
            from.add(run, chunk);
        }
    }
    let mut to = Checksums::default();
    let mut target_rows = sqlx::query(
        "SELECT run_id, channel, chunk, first_row, row_count, data FROM trace_chunks \
         ORDER BY run_id, channel, chunk",
    )
    .fetch(target);
    while let Some(row) = target_rows.try_next().await? {
        let chunk = ChunkRow {
            channel: row.try_get::<i64, _>("channel")? as usize,
            chunk: row.try_get::<i64, _>("chunk")? as usize,
            first_row: row.try_get::<i64, _>("first_row")? as usize,
            rows: row.try_get::<i64, _>("row_count")? as usize,
            data: row.try_get("data")?,
        };
        to.add(&row.try_get::<String, _>("run_id")?, &chunk);
    }
    let (from, to) = (from.finish(), to.finish());
    if from != to {
        let differing = from
            .iter()
            .filter(|(run, sum)| to.get(*run) != Some(sum))
            .map(|(run, _)| run.as_str())
            .take(5)
            .collect::<Vec<_>>();
        bail!("verification failed: the traces of {differing:?} differ");
    }
    Ok(Copied {
        rows,
        traces_checked: to.len(),
    })
}

/// SHA-256 of each run's chunks (position and bytes), fed in (channel, chunk) order per run.
#[derive(Default)]
struct Checksums(BTreeMap<String, Sha256>);

impl Checksums {
    fn add(&mut self, run: &str, chunk: &ChunkRow) {
        let hasher = self.0.entry(run.to_string()).or_default();
        for value in [chunk.channel, chunk.chunk, chunk.first_row, chunk.rows] {
            hasher.update((value as i64).to_le_bytes());
        }
        hasher.update((chunk.data.len() as u64).to_le_bytes());
        hasher.update(&chunk.data);
    }

    fn finish(self) -> BTreeMap<String, Vec<u8>> {
        self.0
            .into_iter()
            .map(|(run, hasher)| (run, hasher.finalize().to_vec()))
            .collect()
    }
}
