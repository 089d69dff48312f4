//! The queue survives dying workers and restarts: a run is never lost and its results are stored
//! exactly once.

use std::time::Duration;

use rovlab_server::queue::{self, FinishedRun};
use rovlab_server::store::{MetricRow, NewRun, RunStatus, Store};

use crate::helpers::{paper_pid, slow_run, spawn_app_in, spawn_app_with, test_database};

#[tokio::test]
async fn a_run_whose_worker_dies_is_requeued_and_completes_exactly_once() {
    let app = spawn_app_with(|config| {
        config.workers = 1;
        config.lease_seconds = 0.6;
    })
    .await;
    let id = app.submit(&slow_run()).await;
    app.wait_for(&id, Duration::from_secs(20), |run| {
        run["status"] == "running" && run["progress"].as_f64().unwrap() > 0.0
    })
    .await;
    let dir = app.dir();
    app.crash().await;

    // A new process on the same database: the dead worker's lease expires, the reaper re-queues
    // the run, and a worker finishes it.
    let app = spawn_app_in(dir, |config| {
        config.workers = 1;
        config.lease_seconds = 0.6;
        config.reap_interval_seconds = 0.1;
    })
    .await;
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["attempts"], 2, "claimed twice: {run}");
    let metrics = app.get_json(&format!("/v1/runs/{id}/metrics")).await;
    let names = (metrics["values"].as_object().unwrap().len()
        + metrics["paper_units"].as_object().unwrap().len()) as i64;
    let rows = app
        .sql_count("SELECT COUNT(*) FROM metrics WHERE run_id = ?", &id)
        .await;
    assert!(names > 10);
    assert_eq!(
        rows, names,
        "one row per metric and unit system, written once"
    );
    assert_eq!(
        app.sql_count("SELECT COUNT(*) FROM traces WHERE run_id = ?", &id)
            .await,
        1
    );
    app.stop().await;
}

pub(crate) fn new_run(id: &str) -> NewRun {
    NewRun {
        id: id.into(),
        position: None,
        label: "PID".into(),
        name: String::new(),
        tags: vec![],
        controller: "PID".into(),
        scenario_json: "{}".into(),
        scenario_hash: "0".repeat(64),
        code_version: "test".into(),
        duration_s: 70.0,
        idempotency_key: None,
        request_hash: None,
        trace: Default::default(),
        seed: None,
    }
}

/// A fresh store on `database` holding the queued runs `ids`.
pub(crate) async fn queued_store(database: &std::path::Path, ids: &[&str]) -> Store {
    let store = Store::open(database, 2).await.unwrap();
    let runs: Vec<NewRun> = ids.iter().map(|id| new_run(id)).collect();
    store.insert_runs(None, &runs, 10).await.unwrap();
    store
}

pub(crate) fn finished() -> FinishedRun {
    FinishedRun {
        status: RunStatus::Done,
        outcome: Some(rovlab_server::store::RunOutcome::Completed),
        outcome_time_s: None,
        error: None,
        wall_time_s: 0.1,
        progress: 1.0,
        metrics: vec![MetricRow {
            name: "rmse_x".into(),
            paper: false,
            value: Some(1.0),
        }],
        trace: None,
        trace_decimation: 1,
        series: vec![],
    }
}

#[tokio::test]
async fn a_stale_claim_can_neither_renew_nor_store_results() {
    let dir = tempfile::tempdir().unwrap();
    let store = queued_store(&test_database(dir.path(), "q.db").await, &["run_a"]).await;

    let lease = Duration::from_millis(50);
    let first = queue::claim(&store, lease).await.unwrap().expect("a claim");
    assert_eq!(first.attempt, 1);
    assert!(
        queue::claim(&store, lease).await.unwrap().is_none(),
        "a running run is not claimed twice"
    );

    tokio::time::sleep(Duration::from_millis(80)).await;
    let reaped = queue::reap_expired(&store, 3).await.unwrap();
    assert_eq!(reaped.requeued, ["run_a"]);
    let second = queue::claim(&store, Duration::from_secs(30))
        .await
        .unwrap()
        .expect("claimed again");
    assert_eq!(second.attempt, 2);
    assert_ne!(second.token, first.token);

    assert_eq!(
        queue::renew(&store, &first, lease, 0.5).await.unwrap(),
        queue::Renewal::Lost
    );
    // While the run is running under the second claim, only the token tells the two apart.
    assert!(
        !queue::finish(&store, &first, &finished()).await.unwrap(),
        "the stale claim does not store"
    );
    assert!(
        queue::finish(&store, &second, &finished()).await.unwrap(),
        "the current claim stores"
    );
    assert!(
        !queue::finish(&store, &second, &finished()).await.unwrap(),
        "nor does the same claim twice"
    );
    assert_eq!(store.metrics("run_a").await.unwrap().len(), 1);
    let run = store.get_run("run_a").await.unwrap().unwrap();
    assert_eq!(run.status, RunStatus::Done);
    assert_eq!(run.attempts, 2);
    store.close().await;
}

/// A group commit ([`queue::finish_many`]) tells its runs apart by claim: the stale and the
/// current claim of one run in the same group, with another run's result.
#[tokio::test]
async fn a_group_stores_the_current_claims_of_its_runs_and_not_a_stale_one() {
    let dir = tempfile::tempdir().unwrap();
    let store = queued_store(
        &test_database(dir.path(), "g.db").await,
        &["run_a", "run_b"],
    )
    .await;
    let lease = Duration::from_millis(50);
    let stale = queue::claim(&store, lease).await.unwrap().expect("a claim");
    tokio::time::sleep(Duration::from_millis(80)).await;
    assert_eq!(
        queue::reap_expired(&store, 3).await.unwrap().requeued.len(),
        1
    );
    let long = Duration::from_secs(30);
    let current = queue::claim(&store, long)
        .await
        .unwrap()
        .expect("claimed again");
    let other = queue::claim(&store, long)
        .await
        .unwrap()
        .expect("the other run");
    assert_eq!(current.run_id, stale.run_id);
    let result = finished();
    let stored = queue::finish_many(
        &store,
        &[(&stale, &result), (&current, &result), (&other, &result)],
    )
    .await
    .unwrap();
    assert_eq!(stored, [false, true, true]);
    for run in ["run_a", "run_b"] {
        assert_eq!(store.metrics(run).await.unwrap().len(), 1, "{run}: once");
        assert_eq!(
            store.get_run(run).await.unwrap().unwrap().status,
            RunStatus::Done
        );
    }
    store.close().await;
}

/// A group the store refuses (here a result with the same metric twice) stores none of its runs,
/// and leaves the writer as it was: the same runs then store, and their rows are committed (a
/// reader connection sees them).
#[tokio::test]
async fn a_group_the_store_refuses_stores_none_of_its_runs_and_the_writer_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let store = queued_store(
        &test_database(dir.path(), "r.db").await,
        &["run_a", "run_b"],
    )
    .await;
    let lease = Duration::from_secs(30);
    let first = queue::claim(&store, lease).await.unwrap().expect("a claim");
    let second = queue::claim(&store, lease).await.unwrap().expect("a claim");
    let good = finished();
    let mut bad = finished();
    bad.metrics.push(bad.metrics[0].clone());
    assert!(
        queue::finish_many(&store, &[(&first, &good), (&second, &bad)])
            .await
            .is_err()
    );
    for claim in [&first, &second] {
        let run = store.get_run(&claim.run_id).await.unwrap().unwrap();
        assert_eq!(
            run.status,
            RunStatus::Running,
            "{}: nothing stored",
            claim.run_id
        );
        assert!(store.metrics(&claim.run_id).await.unwrap().is_empty());
    }
    let stored = queue::finish_many(&store, &[(&first, &good), (&second, &good)])
        .await
        .unwrap();
    assert_eq!(stored, [true, true]);
    for claim in [&first, &second] {
        let run = store.get_run(&claim.run_id).await.unwrap().unwrap();
        assert_eq!(run.status, RunStatus::Done, "{}", claim.run_id);
        assert_eq!(store.metrics(&claim.run_id).await.unwrap().len(), 1);
    }
    store
        .insert_runs(None, &[new_run("run_c")], 10)
        .await
        .unwrap();
    assert!(
        store.get_run("run_c").await.unwrap().is_some(),
        "a later write commits"
    );
    store.close().await;
}

#[tokio::test]
async fn a_run_whose_workers_keep_dying_fails_after_the_attempt_limit() {
    let dir = tempfile::tempdir().unwrap();
    let store = queued_store(&test_database(dir.path(), "q.db").await, &["run_b"]).await;
    let lease = Duration::from_millis(20);
    for attempt in 1..=2 {
        let claim = queue::claim(&store, lease).await.unwrap().expect("a claim");
        assert_eq!(claim.attempt, attempt);
        tokio::time::sleep(Duration::from_millis(40)).await;
        let reaped = queue::reap_expired(&store, 2).await.unwrap();
        if attempt < 2 {
            assert_eq!(reaped.requeued, ["run_b"]);
        } else {
            assert_eq!(reaped.failed, ["run_b"]);
        }
    }
    let run = store.get_run("run_b").await.unwrap().unwrap();
    assert_eq!(run.status, RunStatus::Failed);
    assert!(run.error.unwrap().contains("2 times"));
    store.close().await;
}

#[tokio::test]
async fn graceful_shutdown_hands_unfinished_runs_back_to_the_queue() {
    let app = spawn_app_with(|config| {
        config.workers = 1;
        config.shutdown_grace_seconds = 0.1;
    })
    .await;
    let running = app.submit(&slow_run()).await;
    let queued = app.submit(&paper_pid()).await;
    app.wait_for(&running, Duration::from_secs(20), |run| {
        run["status"] == "running"
    })
    .await;
    let dir = app.dir();
    let started = std::time::Instant::now();
    app.stop().await;
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "shutdown is bounded by its deadline"
    );

    // The interrupted run went back to the queue, uncounted, and the queued one stayed queued.
    let store = Store::open(&test_database(dir.path(), "rovlab.db").await, 1)
        .await
        .unwrap();
    let interrupted = store.get_run(&running).await.unwrap().unwrap();
    assert_eq!(interrupted.status, RunStatus::Queued);
    assert_eq!(interrupted.attempts, 0);
    assert_eq!(
        store.get_run(&queued).await.unwrap().unwrap().status,
        RunStatus::Queued
    );
    store.close().await;

    let app = spawn_app_in(dir, |_| {}).await;
    let run = app.wait_until_ended(&running).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(
        run["attempts"], 1,
        "a handed-back run does not count as a failed attempt"
    );
    assert_eq!(app.wait_until_ended(&queued).await["status"], "done");
    app.stop().await;
}

#[tokio::test]
async fn a_run_taken_ahead_keeps_its_lease_while_the_run_before_it_simulates() {
    // Each run simulates for longer than the lease, and the worker takes the next run ahead while
    // one simulates: unless that claim is renewed too, it lapses, is reaped and spends attempts
    // it never ran (the run ends failed after max_attempts, or done with attempts > 1).
    let app = spawn_app_with(|config| {
        config.workers = 1;
        // Renewed every 0.2 s: a renewal delayed by load (0.3 s failed once at load ~9) has twice
        // the headroom, and a slow run (2 M steps, ~1.4 s) still outlasts the lease.
        config.lease_seconds = 0.6;
        config.reap_interval_seconds = 0.05;
    })
    .await;
    // Five: the worker takes a run ahead only while more than one is queued, so the second run
    // starts with three queued behind it and the third is taken ahead.
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(app.submit(&slow_run()).await);
    }
    for id in &ids {
        let run = app.wait_until_ended(id).await;
        assert_eq!(run["status"], "done", "{run}");
        assert_eq!(run["attempts"], 1, "claimed once, never reaped: {run}");
    }
    app.stop().await;
}

/// `/metrics` reads the runs by status and the trace bytes from running totals (on SQLite,
/// kept by triggers): they follow every way a run enters, moves and leaves, a trace included.
#[tokio::test]
async fn the_runs_by_status_and_trace_bytes_follow_submits_claims_results_and_deletes() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&test_database(dir.path(), "totals.db").await, 2)
        .await
        .unwrap();
    let count = |counts: &[(RunStatus, i64)], status: RunStatus| {
        counts.iter().find(|(s, _)| *s == status).map_or(0, |c| c.1)
    };
    let mut tagged = new_run("run_tagged");
    tagged.tags = vec!["t".into()];
    for run in [new_run("run_a"), new_run("run_b"), tagged] {
        let inserted = store.insert_runs(None, &[run], 10).await.unwrap();
        assert_eq!(inserted, rovlab_server::store::InsertOutcome::Inserted);
    }
    let counts = store.status_counts().await.unwrap();
    assert_eq!(count(&counts, RunStatus::Queued), 3);
    assert_eq!(
        store
            .insert_runs(None, &[new_run("run_over")], 3)
            .await
            .unwrap(),
        rovlab_server::store::InsertOutcome::QueueFull { queued: 3 },
        "a lone run beyond the queue's room is refused"
    );
    assert_eq!(store.trace_bytes().await.unwrap(), (0, 0));

    let lease = Duration::from_secs(30);
    let first = queue::claim(&store, lease).await.unwrap().expect("a claim");
    let second = queue::claim(&store, lease).await.unwrap().expect("a claim");
    let counts = store.status_counts().await.unwrap();
    assert_eq!(count(&counts, RunStatus::Queued), 1);
    assert_eq!(count(&counts, RunStatus::Running), 2);
    let run = store.get_run(&first.run_id).await.unwrap().unwrap();
    assert_eq!(
        run.attempt_workers.len(),
        1,
        "the claim records its attempt"
    );

    let columns: Vec<String> = ["t", "x"].map(String::from).to_vec();
    let data = vec![vec![0.0, 0.1, 0.2], vec![1.0, 2.0, 3.0]];
    let trace = rovlab_server::trace_codec::encode_trace(&columns, &data, 2, &[]);
    let (raw, stored) = (trace.raw_bytes() as i64, trace.stored_bytes() as i64);
    let with_trace = FinishedRun {
        trace: Some(trace),
        ..finished()
    };
    assert!(queue::finish(&store, &first, &with_trace).await.unwrap());
    assert!(queue::finish(&store, &second, &finished()).await.unwrap());
    let counts = store.status_counts().await.unwrap();
    assert_eq!(count(&counts, RunStatus::Running), 0);
    assert_eq!(count(&counts, RunStatus::Done), 2);
    assert_eq!(store.trace_bytes().await.unwrap(), (raw, stored));
    assert!(raw > 0 && stored > 0);
    assert_eq!(store.metrics(&first.run_id).await.unwrap().len(), 1);
    let info = store.trace_info(&first.run_id).await.unwrap().unwrap();
    assert_eq!(info.row_count, 3);

    store
        .delete_run(&first.run_id)
        .await
        .unwrap()
        .expect("deleted");
    let counts = store.status_counts().await.unwrap();
    assert_eq!(count(&counts, RunStatus::Done), 1);
    assert_eq!(count(&counts, RunStatus::Queued), 1);
    assert_eq!(
        store.trace_bytes().await.unwrap(),
        (0, 0),
        "its trace went with it"
    );
    store.close().await;
}
