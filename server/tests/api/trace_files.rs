//! SQLite's trace files (`store/trace_files.rs`): one file per stored trace beside the database,
//! durable before its run is stored done, named by the attempt, removed with its run, swept when
//! orphaned, a storage fault when it cannot be written; and traces stored in rows before all this
//! still read back.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rovlab_server::queue::{self, FinishedRun};
use rovlab_server::store::{Store, default_trace_dir, directory_bytes, file_name};
use rovlab_server::trace_codec::{EncodedTrace, encode_trace};

use crate::durability::{finished, new_run, queued_store};
use crate::helpers::{TestApp, paper_pid, spawn_app_in, spawn_app_with, sqlite_only};

/// A small trace of two channels whose values depend on `seed`, in chunks of 4 rows.
fn small_trace(seed: f64) -> EncodedTrace {
    let columns: Vec<String> = ["t", "x"].map(String::from).to_vec();
    let t: Vec<f64> = (0..11).map(|i| f64::from(i) * 0.1).collect();
    let x: Vec<f64> = t.iter().map(|t| (seed * t).sin()).collect();
    encode_trace(&columns, &[t, x], 4, &[])
}

fn with_trace(trace: EncodedTrace) -> FinishedRun {
    FinishedRun {
        trace: Some(trace),
        ..finished()
    }
}

/// Every chunk's bytes as the store reads them back, channel by channel.
async fn stored_chunks(store: &Store, run_id: &str) -> Vec<Vec<u8>> {
    let mut chunks = Vec::new();
    for channel in 0..2 {
        for chunk in store.trace_chunks(run_id, channel, 0, 11).await.unwrap() {
            chunks.push(chunk.data);
        }
    }
    chunks
}

fn bytes_of(trace: &EncodedTrace) -> Vec<Vec<u8>> {
    trace.chunks.iter().map(|c| c.data.clone()).collect()
}

async fn count(store: &Store, sql: &str) -> i64 {
    let Store::Sqlite(_) = store else {
        unreachable!("SQLite only")
    };
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(store.health().database())
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    let n = sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_string()))
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    n
}

#[tokio::test]
async fn a_stale_attempt_neither_overwrites_the_stored_trace_file_nor_leaves_its_own() {
    if sqlite_only("a_stale_attempt_neither_overwrites_the_stored_trace_file") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let database = dir.path().join("q.db");
    let store = queued_store(&database, &["run_a"]).await;
    let lease = Duration::from_millis(50);
    let stale = queue::claim(&store, lease).await.unwrap().expect("a claim");
    tokio::time::sleep(Duration::from_millis(80)).await;
    assert_eq!(
        queue::reap_expired(&store, 3).await.unwrap().requeued,
        ["run_a"]
    );
    let current = queue::claim(&store, Duration::from_secs(30))
        .await
        .unwrap()
        .expect("claimed again");

    let (kept, late) = (small_trace(1.0), small_trace(2.0));
    assert!(
        queue::finish(&store, &current, &with_trace(kept.clone()))
            .await
            .unwrap()
    );
    assert!(
        !queue::finish(&store, &stale, &with_trace(late))
            .await
            .unwrap(),
        "the stale attempt stores nothing"
    );
    let traces = default_trace_dir(&database);
    assert!(traces.join(file_name("run_a", &current.token)).is_file());
    assert!(
        !traces.join(file_name("run_a", &stale.token)).exists(),
        "the stale attempt's file is removed"
    );
    assert_eq!(stored_chunks(&store, "run_a").await, bytes_of(&kept));
    assert_eq!(
        count(
            &store,
            "SELECT COUNT(*) FROM trace_chunks WHERE data IS NOT NULL"
        )
        .await,
        0,
        "the chunks' bytes are in the file, not the rows"
    );
    assert_eq!(
        directory_bytes(&traces),
        kept.stored_bytes() as u64,
        "one file, the stored trace's bytes"
    );

    // Deleting the run unlinks its file once the deletion has committed.
    store.delete_run("run_a").await.unwrap().expect("deleted");
    assert_eq!(directory_bytes(&traces), 0);
    store.close().await;
}

#[tokio::test]
async fn the_reaper_removes_the_file_of_an_attempt_whose_lease_it_ends() {
    if sqlite_only("the_reaper_removes_the_file_of_an_attempt_whose_lease_it_ends") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let database = dir.path().join("q.db");
    let store = queued_store(&database, &["run_r"]).await;
    // A worker that wrote its trace file and died before its transaction.
    let claim = queue::claim(&store, Duration::from_millis(50))
        .await
        .unwrap()
        .expect("a claim");
    let result = std::sync::Arc::new(with_trace(small_trace(5.0)));
    queue::write_trace_file(&store, &std::sync::Arc::new(claim.clone()), &result)
        .await
        .unwrap();
    let file = default_trace_dir(&database).join(file_name("run_r", &claim.token));
    assert!(file.is_file());
    assert_eq!(
        store.sweep_trace_files().await.unwrap(),
        0,
        "a claim still held keeps its file"
    );
    tokio::time::sleep(Duration::from_millis(80)).await;
    assert_eq!(
        queue::reap_expired(&store, 3).await.unwrap().requeued,
        ["run_r"]
    );
    assert!(!file.exists(), "the reaper removed it");
    store.close().await;
}

/// The schema before trace files: every migration older than `20261217070000_trace_files`.
async fn database_before_trace_files(dir: &Path) -> PathBuf {
    let migrations = dir.join("migrations");
    std::fs::create_dir(&migrations).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations/sqlite");
    for entry in std::fs::read_dir(source).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.as_str() < "20261217070000" {
            std::fs::copy(&path, migrations.join(&name)).unwrap();
        }
    }
    let database = dir.join("old.db");
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(&database)
        .create_if_missing(true)
        .foreign_keys(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    sqlx::migrate::Migrator::new(migrations.as_path())
        .await
        .unwrap()
        .run(&pool)
        .await
        .unwrap();
    pool.close().await;
    database
}

/// Stores a done run with `trace` the way the versions before trace files did: chunk bytes in
/// the rows.
async fn store_in_rows(database: &Path, run_id: &str, trace: &EncodedTrace) {
    let options = sqlx::sqlite::SqliteConnectOptions::new().filename(database);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    sqlx::query(
        "INSERT INTO runs (id, label, name, controller, controller_key, scenario_json, scenario_hash, \
         code_version, duration_s, created_ms, status) VALUES (?, 'PID', '', 'PID', 'pid', '{}', '', 'old', 1.0, 0, 'done')",
    )
    .bind(run_id)
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query(
        "INSERT INTO traces (run_id, columns_json, row_count, chunk_rows, encoding, raw_bytes, stored_bytes) \
         VALUES (?, '[\"t\",\"x\"]', ?, ?, ?, ?, ?)",
    )
    .bind(run_id)
    .bind(trace.row_count as i64)
    .bind(trace.chunk_rows as i64)
    .bind(rovlab_server::trace_codec::ENCODING)
    .bind(trace.raw_bytes() as i64)
    .bind(trace.stored_bytes() as i64)
    .execute(&pool)
    .await
    .unwrap();
    for chunk in &trace.chunks {
        sqlx::query(
            "INSERT INTO trace_chunks (run_id, channel, chunk, first_row, row_count, data) VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(run_id)
        .bind(chunk.channel as i64)
        .bind(chunk.chunk as i64)
        .bind(chunk.first_row as i64)
        .bind(chunk.rows as i64)
        .bind(&chunk.data)
        .execute(&pool)
        .await
        .unwrap();
    }
    pool.close().await;
}

#[tokio::test]
async fn traces_stored_in_rows_before_trace_files_read_back_after_the_migration() {
    if sqlite_only("traces_stored_in_rows_before_trace_files_read_back") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let database = database_before_trace_files(dir.path()).await;
    let old = small_trace(3.0);
    store_in_rows(&database, "run_old", &old).await;

    // Opening migrates (the chunk table is rebuilt), and the old rows read as they were, beside
    // a trace stored in a file.
    let store = Store::open(&database, 2).await.unwrap();
    assert_eq!(stored_chunks(&store, "run_old").await, bytes_of(&old));
    let info = store
        .trace_info("run_old")
        .await
        .unwrap()
        .expect("its trace");
    assert_eq!(info.row_count, 11);
    store
        .insert_runs(None, &[new_run("run_new")], 10)
        .await
        .unwrap();
    let claim = queue::claim(&store, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    let new = small_trace(4.0);
    assert!(
        queue::finish(&store, &claim, &with_trace(new.clone()))
            .await
            .unwrap()
    );
    assert_eq!(stored_chunks(&store, "run_new").await, bytes_of(&new));
    assert_eq!(stored_chunks(&store, "run_old").await, bytes_of(&old));
    // The sweep has nothing to take from either; deleting the old run needs no file.
    assert_eq!(store.sweep_trace_files().await.unwrap(), 0);
    assert_eq!(stored_chunks(&store, "run_new").await, bytes_of(&new));
    store.delete_run("run_old").await.unwrap().expect("deleted");
    assert!(store.trace_info("run_old").await.unwrap().is_none());
    store.close().await;
}

fn trace_dir(app: &TestApp) -> PathBuf {
    default_trace_dir(&app.database)
}

/// The names of the files under the trace directory, `fan/name` each.
fn trace_file_names(dir: &Path) -> Vec<String> {
    let mut names = Vec::new();
    for fan in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        for file in std::fs::read_dir(fan.path())
            .into_iter()
            .flatten()
            .flatten()
        {
            names.push(format!(
                "{}/{}",
                fan.file_name().to_string_lossy(),
                file.file_name().to_string_lossy()
            ));
        }
    }
    names
}

#[tokio::test]
async fn orphaned_trace_files_are_removed_at_start_up_and_stored_ones_kept() {
    if sqlite_only("orphaned_trace_files_are_removed_at_start_up") {
        return;
    }
    let app = spawn_app_with(|_| {}).await;
    let id = app.submit(&paper_pid()).await;
    assert_eq!(app.wait_until_ended(&id).await["status"], "done");
    let traces = trace_dir(&app);
    let stored = trace_file_names(&traces);
    assert_eq!(
        stored.len(),
        1,
        "one file for the one stored trace: {stored:?}"
    );
    assert!(stored[0].contains(&id), "named after its run: {stored:?}");
    let before = app.get(&format!("/v1/runs/{id}/trace?channels=z")).await;
    assert_eq!(before.status(), 200);
    let before = before.bytes().await.unwrap();
    let dir = app.dir();
    app.stop().await;

    // What a crash leaves: a file whose transaction never committed, and one half written (of a
    // run since deleted).
    let orphan = traces.join(file_name(&id, "claim_never_committed"));
    std::fs::create_dir_all(orphan.parent().unwrap()).unwrap();
    std::fs::write(&orphan, b"bytes no row names").unwrap();
    let partial = traces.join(file_name("run_gone", "claim_x"));
    std::fs::create_dir_all(partial.parent().unwrap()).unwrap();
    std::fs::write(&partial, b"half").unwrap();

    let app = spawn_app_in(dir, |_| {}).await;
    assert!(!orphan.exists(), "the orphan is removed");
    assert!(!partial.exists(), "the half-written file is removed");
    assert_eq!(
        trace_file_names(&traces),
        stored,
        "the stored trace's file is kept"
    );
    let after = app.get(&format!("/v1/runs/{id}/trace?channels=z")).await;
    assert_eq!(after.status(), 200);
    assert_eq!(after.bytes().await.unwrap(), before, "and reads the same");
    app.stop().await;
}

#[tokio::test]
async fn a_trace_directory_that_cannot_be_written_delays_the_result_until_it_can() {
    if sqlite_only("a_trace_directory_that_cannot_be_written") {
        return;
    }
    let app = spawn_app_with(|config| config.workers = 1).await;
    // A file where the trace directory should be: no trace file can be created under it.
    let traces = trace_dir(&app);
    std::fs::write(&traces, b"in the way").unwrap();
    let id = app.submit(&paper_pid()).await;
    let waiting = app
        .wait_for(&id, Duration::from_secs(30), |run| {
            run["error"]
                .as_str()
                .is_some_and(|error| error.contains("not stored yet"))
        })
        .await;
    assert_eq!(waiting["status"], "running", "held, not failed: {waiting}");
    let error = waiting["error"].as_str().unwrap();
    assert!(error.contains("trace file"), "the cause is named: {error}");
    let ready = app.get("/readyz").await;
    assert_eq!(
        ready.status(),
        503,
        "a storage fault makes the server not ready"
    );

    std::fs::remove_file(&traces).unwrap();
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["attempts"], 1, "no attempt spent on the fault: {run}");
    assert!(run["error"].is_null(), "the fault's note is gone: {run}");
    let trace = app.get(&format!("/v1/runs/{id}/trace?channels=z")).await;
    assert_eq!(trace.status(), 200, "with its trace");
    assert_eq!(trace_file_names(&traces).len(), 1);
    app.stop().await;
}
