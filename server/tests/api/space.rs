//! A database that stays its size (issue 14): deleting runs and experiments removes their trace
//! files and returns their rows' pages to the filesystem (incremental vacuum), so repeated
//! submit/delete cycles do not grow what is stored (database, WAL and trace files). The WAL's bound under sustained load is `examples/wal_load.rs` (tests/load).

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app};

const CYCLES: usize = 5;
const RUNS_PER_CYCLE: usize = 6;

fn bytes(path: &std::path::Path) -> u64 {
    std::fs::metadata(path).map_or(0, |m| m.len())
}

/// Bytes stored: the database file, its WAL, and the trace files (`<database>.traces`).
fn stored_bytes(app: &TestApp) -> u64 {
    bytes(&app.database) + bytes(&rovlab_server::store::wal_path(&app.database)) + trace_bytes(app)
}

fn trace_bytes(app: &TestApp) -> u64 {
    rovlab_server::store::directory_bytes(&rovlab_server::store::default_trace_dir(&app.database))
}

/// Bytes stored once the maintenance task has checkpointed the WAL and returned the free pages
/// (it runs every 200 ms): waits for the free list to drain and the sizes to settle.
async fn settled_size(app: &TestApp) -> u64 {
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(&app.database)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    let mut last = 0;
    for _ in 0..200 {
        tokio::time::sleep(Duration::from_millis(250)).await;
        let free: i64 = sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(&pool)
            .await
            .unwrap();
        let size = stored_bytes(app);
        if free < 256 && size == last {
            break;
        }
        last = size;
    }
    pool.close().await;
    last
}

async fn ended(app: &TestApp, ids: &[String]) {
    for id in ids {
        let run = app.wait_until_ended(id).await;
        assert_eq!(run["status"], "done", "{run}");
    }
}

async fn delete(app: &TestApp, path: &str) {
    let response = app.http.delete(app.url(path)).send().await.unwrap();
    assert!(
        response.status().is_success(),
        "DELETE {path}: {}",
        response.status()
    );
}

/// One cycle: half the runs lone and deleted one by one, half in an experiment deleted whole.
async fn cycle(app: &TestApp) -> u64 {
    let mut lone = Vec::new();
    for _ in 0..RUNS_PER_CYCLE / 2 {
        lone.push(
            app.submit(&json!({"preset": "paper", "controller": "pid"}))
                .await,
        );
    }
    let runs: Vec<Value> = (0..RUNS_PER_CYCLE / 2)
        .map(|i| {
            let kp = [500.0 + i as f64, 500.0, 500.0, 100.0];
            json!({"label": format!("r{i}"), "overrides": {"controller": {"kp": kp}}})
        })
        .collect();
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({"preset": "paper", "controller": "pid", "runs": runs}),
        )
        .await;
    assert_eq!(response.status(), 202);
    let experiment: Value = response.json().await.unwrap();
    let batch: Vec<String> = experiment["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap().to_string())
        .collect();
    ended(app, &lone).await;
    ended(app, &batch).await;
    let full = settled_size(app).await;
    for id in &lone {
        delete(app, &format!("/v1/runs/{id}")).await;
    }
    delete(
        app,
        &format!("/v1/experiments/{}", experiment["id"].as_str().unwrap()),
    )
    .await;
    for id in lone.iter().chain(&batch) {
        assert_eq!(
            app.sql_count("SELECT COUNT(*) FROM trace_chunks WHERE run_id = ?", id)
                .await,
            0,
            "the trace of {id} is deleted with it"
        );
    }
    assert_eq!(
        trace_bytes(app),
        0,
        "every trace file is removed with its run"
    );
    full
}

#[tokio::test]
async fn repeated_submit_and_delete_cycles_do_not_grow_the_database_file() {
    if crate::helpers::sqlite_only(
        "repeated_submit_and_delete_cycles_do_not_grow_the_database_file",
    ) {
        return;
    }
    let app = spawn_app().await;
    let empty = settled_size(&app).await;
    let mut with_runs = Vec::new();
    let mut after_delete = Vec::new();
    for _ in 0..CYCLES {
        with_runs.push(cycle(&app).await);
        after_delete.push(settled_size(&app).await);
    }
    eprintln!(
        "database + WAL + trace file bytes: empty {empty}, with runs {with_runs:?}, after deleting {after_delete:?}"
    );
    // Six paper-PID traces are about 2.6 MB: the trace files hold them, then are removed, and
    // the database gives back the pages of their rows.
    let traces = with_runs[0] - empty;
    assert!(traces > 2_000_000, "{with_runs:?} over {empty}");
    for (cycle, (&full, &emptied)) in with_runs.iter().zip(&after_delete).enumerate() {
        assert!(
            emptied < empty + traces / 2,
            "cycle {cycle}: {emptied} bytes after deleting everything (empty {empty}, with runs {full})"
        );
        assert!(
            full < with_runs[0] + traces / 4,
            "cycle {cycle}: the file grew to {full} bytes (first cycle {})",
            with_runs[0]
        );
    }
}
