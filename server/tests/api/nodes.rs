//! Several nodes on one store: an API-only replica (`--workers 0`) serves runs that another node
//! executes, watchers on it see their progress to the end, every attempt names its worker, and a
//! worker-only node refuses a SQLite store. On PostgreSQL, `migrate-store` keeps a SQLite lab's
//! history: Table 1 reads the same, byte for byte.

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{
    TestApp, paper_pid, slow_run, spawn_app_in, spawn_app_with, test_database, test_postgres,
};

/// The SSE events of a run until its stream ends: `(event kind, data)`.
async fn events_until_end(app: &TestApp, id: &str) -> Vec<(String, Value)> {
    let mut response = app.get(&format!("/v1/runs/{id}/events")).await;
    assert_eq!(response.status(), 200);
    let mut text = String::new();
    tokio::time::timeout(Duration::from_secs(90), async {
        while let Some(chunk) = response.chunk().await.unwrap() {
            text.push_str(&String::from_utf8_lossy(&chunk));
        }
    })
    .await
    .expect("the stream ends when the run ends");
    text.split("\n\n")
        .filter_map(|block| {
            let kind = block.lines().find_map(|l| l.strip_prefix("event: "))?;
            let data = block.lines().find_map(|l| l.strip_prefix("data: "))?;
            Some((kind.to_string(), serde_json::from_str(data).unwrap()))
        })
        .collect()
}

#[tokio::test]
async fn an_api_only_replica_serves_and_streams_a_run_another_node_executes() {
    let api = spawn_app_with(|config| {
        config.workers = 0;
        config.lease_seconds = 0.6;
    })
    .await;
    let worker = spawn_app_in(api.dir(), |config| {
        config.workers = 1;
        config.lease_seconds = 0.6;
        config.worker_name = Some("node-b".into());
    })
    .await;
    // Long enough that a replica following the stored state (once a second, on SQLite) sees
    // the run running several times: 600 000 steps on the BlueROV2 Heavy (eight thrusters and
    // their allocation, some six times the Kaxan's cost per step; ~7 s in the test profile).
    let mut run = slow_run();
    run["vehicle"] = json!("bluerov2_heavy");
    run["overrides"]["simulation"]["duration_s"] = json!(60.0);
    let id = api.submit(&run).await;
    let events = events_until_end(&api, &id).await;
    let progress: Vec<f64> = events
        .iter()
        .filter(|(kind, _)| kind == "progress")
        .map(|(_, event)| event["progress"].as_f64().unwrap())
        .collect();
    assert!(!progress.is_empty(), "progress crosses nodes: {events:?}");
    assert!(
        progress.iter().any(|p| *p > 0.0 && *p < 1.0),
        "{progress:?}"
    );
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
    let (kind, last) = events.last().unwrap();
    assert_eq!(kind, "status");
    assert_eq!(
        last["status"], "done",
        "the end of the run arrives: {events:?}"
    );
    let run = api.run(&id).await;
    assert_eq!(run["worker"], "node-b", "{run}");
    assert_eq!(run["attempt_workers"], json!(["node-b"]));
    let listed = api.get_json("/v1/runs").await;
    assert_eq!(listed["items"][0]["worker"], "node-b");
    let mut grpc = api.grpc().await;
    let got = grpc
        .get_run(rovlab_server::pb::GetRunRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.worker, "node-b");
    assert_eq!(got.attempt_workers, ["node-b"]);
    worker.stop().await;
    api.stop().await;
}

#[tokio::test]
async fn each_attempt_records_the_worker_that_took_it() {
    let first = spawn_app_with(|config| {
        config.workers = 1;
        config.lease_seconds = 0.6;
        config.worker_name = Some("first".into());
    })
    .await;
    let id = first.submit(&slow_run()).await;
    first
        .wait_for(&id, Duration::from_secs(20), |run| {
            run["status"] == "running"
        })
        .await;
    let dir = first.dir();
    first.crash().await;
    let second = spawn_app_in(dir, |config| {
        config.workers = 1;
        config.lease_seconds = 0.6;
        config.reap_interval_seconds = 0.1;
        config.worker_name = Some("second".into());
    })
    .await;
    let run = second.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["worker"], "second");
    // One attempt per claim, oldest first (under load the first node may have lost and retaken
    // its own lease before it died, which adds a "first").
    let workers: Vec<&str> = run["attempt_workers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    assert_eq!(workers.first(), Some(&"first"), "{run}");
    assert_eq!(workers.last(), Some(&"second"), "{run}");
    assert_eq!(
        workers.len() as i64,
        run["attempts"].as_i64().unwrap(),
        "{run}"
    );
    second.stop().await;
}

#[tokio::test]
async fn a_worker_only_node_refuses_a_sqlite_store_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let config = rovlab_server::config::Config::with_database(dir.path().join("rovlab.db"));
    let error = rovlab_server::app::run_worker_node(config, None, async {})
        .await
        .expect_err("refused");
    let message = error.to_string();
    assert!(message.contains("PostgreSQL"), "{message}");
    assert!(message.contains("SQLite"), "{message}");
}

async fn table_1(app: &TestApp) -> (String, Vec<u8>) {
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({"preset": "paper", "name": "table 1"}),
        )
        .await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let id = submitted["id"].as_str().unwrap().to_string();
    for run in submitted["run_ids"].as_array().unwrap() {
        app.wait_until_ended(run.as_str().unwrap()).await;
    }
    (id.clone(), table_bytes(app, &id).await)
}

async fn table_bytes(app: &TestApp, id: &str) -> Vec<u8> {
    let response = app.get(&format!("/v1/experiments/{id}/table")).await;
    assert_eq!(response.status(), 200);
    response.bytes().await.unwrap().to_vec()
}

#[tokio::test]
async fn migrate_store_moves_a_sqlite_lab_to_postgres_with_table_1_byte_for_byte() {
    if test_postgres().is_none() {
        eprintln!("SKIPPED on SQLite: migrate-store copies into PostgreSQL");
        return;
    }
    // A SQLite lab: the paper experiment and one more run, in a store of its own.
    let lab = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let sqlite = lab.path().join("lab.db");
    let app = spawn_app_in(lab.clone(), |config| config.database = sqlite.clone()).await;
    let (experiment, from_sqlite) = table_1(&app).await;
    let lone = app.submit(&paper_pid()).await;
    app.wait_until_ended(&lone).await;
    let lone_before = app.run(&lone).await;
    // Its chunks are in the SQLite store's trace files; PostgreSQL's copy has them in rows.
    let trace_path = format!("/v1/runs/{lone}/trace?format=csv");
    let trace_before = app.get(&trace_path).await.bytes().await.unwrap();
    app.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let target = test_database(dir.path(), "rovlab.db").await;
    let copied = rovlab_server::migrate_store::migrate(&sqlite, &target)
        .await
        .expect("migrate-store");
    let runs = copied.rows.iter().find(|(t, _)| t == "runs").unwrap().1;
    assert_eq!(runs, 6);
    assert_eq!(copied.traces_checked, 6);
    // A second copy into the now full store is refused, and changes nothing.
    let again = rovlab_server::migrate_store::migrate(&sqlite, &target).await;
    assert!(again.unwrap_err().to_string().contains("empty"));

    let postgres = spawn_app_in(std::sync::Arc::new(dir), |_| {}).await;
    assert_eq!(table_bytes(&postgres, &experiment).await, from_sqlite);
    assert_eq!(postgres.run(&lone).await, lone_before);
    let trace_after = postgres.get(&trace_path).await.bytes().await.unwrap();
    assert!(
        trace_before.len() > 1000,
        "a trace: {} bytes",
        trace_before.len()
    );
    assert_eq!(
        trace_after, trace_before,
        "the trace read from the copy is the same"
    );
    // Work goes on in the new store, after the old ids.
    let next = postgres.submit(&paper_pid()).await;
    assert_eq!(postgres.wait_until_ended(&next).await["status"], "done");
    let listed = postgres.get_json("/v1/runs?page_size=1").await;
    assert_eq!(listed["items"][0]["id"], next);
    postgres.stop().await;
}
