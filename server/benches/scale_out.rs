//! Scale-out on PostgreSQL against SQLite, end to end through real processes:
//! runs/s with 1, 2 and 4 worker processes (one thread each) behind one API replica, one node
//! with a worker per core on each backend, and the latency of a claim (p50/p99) with 8 worker
//! threads contending. Needs a PostgreSQL server: run under `scripts/with-postgres`, which sets
//! ROVLAB_TEST_DATABASE (its maintenance database; the bench creates its own databases there).
//!
//!     WITH_POSTGRES_DURABLE=1 scripts/with-postgres cargo bench -p rovlab-server --bench scale_out
//!
//! (`WITH_POSTGRES_DURABLE=1`: PostgreSQL's durable defaults, not the test suite's `fsync=off`.)
//! It prints the build profile, the load average and PostgreSQL's durability settings first, so
//! a figure always says what it was measured on.
//!
//! End to end is the measure of issue 14's throughput bench: [`CLIENTS`] REST clients submit
//! back to back, timed from the first submission until the last run is stored done.
//! `ROVLAB_BENCH_RUNS` (default 600) sets the runs per setup, `ROVLAB_BENCH_ROUNDS` (default 3)
//! how often the one-node pair (SQLite, then PostgreSQL, each on a fresh database) is repeated.
//!
//! Figures are in docs/DEPLOY.md. On a 2-core machine, more worker processes than cores cannot
//! add throughput: the simulations share the two cores with PostgreSQL and the API.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rovlab_server::queue;
use rovlab_server::store::{NewRun, Store};
use serde_json::json;

const SERVER: &str = env!("CARGO_BIN_EXE_rovlab-server");
/// Concurrent REST clients submitting (as in `benches/throughput.rs`).
const CLIENTS: usize = 8;

/// A count from the environment, or its default.
fn setting(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|value| value.parse().ok())
        .unwrap_or(default)
}

struct Node(Child);

impl Drop for Node {
    fn drop(&mut self) {
        // SAFETY: a plain signal to a child this bench started.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str]) -> Node {
    Node(
        Command::new(SERVER)
            .args(args)
            .env("RUST_LOG", "error")
            .stdout(Stdio::null())
            .spawn()
            .expect("the server starts"),
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn fresh_postgres(server: &str, name: &str) -> String {
    let admin = sqlx::PgPool::connect(server).await.unwrap();
    let sql = format!("DROP DATABASE IF EXISTS {name}");
    sqlx::query(sqlx::AssertSqlSafe(sql))
        .execute(&admin)
        .await
        .unwrap();
    let sql = format!("CREATE DATABASE {name}");
    sqlx::query(sqlx::AssertSqlSafe(sql))
        .execute(&admin)
        .await
        .unwrap();
    admin.close().await;
    let base = server.rsplit_once('/').unwrap().0;
    let url = format!("{base}/{name}");
    Store::open(Path::new(&url), 1).await.unwrap().close().await;
    url
}

/// Waits until `base` answers `/readyz` (a node just started).
async fn ready(http: &reqwest::Client, base: &str) {
    for _ in 0..300 {
        if http
            .get(format!("{base}/readyz"))
            .send()
            .await
            .is_ok_and(|r| r.status() == 200)
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Submits `runs / CLIENTS` short paper runs from each of [`CLIENTS`] clients back to back: the
/// ids, in submission order per client.
async fn submit_all(http: &reqwest::Client, base: &str, runs: usize) -> Vec<String> {
    let mut clients = tokio::task::JoinSet::new();
    for client in 0..CLIENTS {
        let (http, base) = (http.clone(), base.to_string());
        clients.spawn(async move {
            let mut ids = Vec::new();
            for index in 0..runs / CLIENTS {
                let body = json!({"preset": "paper", "controller": "pid",
                    "name": format!("bench {client}-{index}"),
                    "overrides": {"simulation": {"duration_s": 10.0}, "payload_events": []}});
                let response = http
                    .post(format!("{base}/v1/runs"))
                    .json(&body)
                    .send()
                    .await
                    .unwrap();
                assert_eq!(response.status(), 202);
                let id: serde_json::Value = response.json().await.unwrap();
                ids.push(id["id"].as_str().unwrap().to_string());
            }
            ids
        });
    }
    let mut ids = Vec::new();
    while let Some(submitted) = clients.join_next().await {
        ids.extend(submitted.unwrap());
    }
    ids
}

/// Waits until the run `id` is done.
async fn until_done(http: &reqwest::Client, base: &str, id: &str) {
    loop {
        let run: serde_json::Value = http
            .get(format!("{base}/v1/runs/{id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if run["status"] == "done" {
            return;
        }
        assert!(run["status"] != "failed", "{run}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Runs/s end to end: `runs` short paper runs submitted by [`CLIENTS`] clients at once, from the
/// first submission until all are done.
async fn runs_per_second(http: &reqwest::Client, base: &str, runs: usize) -> f64 {
    ready(http, base).await;
    let started = Instant::now();
    let ids = submit_all(http, base, runs).await;
    for id in &ids {
        until_done(http, base, id).await;
    }
    ids.len() as f64 / started.elapsed().as_secs_f64()
}

fn new_run(index: usize) -> NewRun {
    NewRun {
        id: format!("claim_{index:05}"),
        position: None,
        label: "PID".into(),
        name: String::new(),
        tags: vec![],
        controller: "PID".into(),
        scenario_json: "{}".into(),
        scenario_hash: "0".repeat(64),
        code_version: "bench".into(),
        duration_s: 1.0,
        idempotency_key: None,
        request_hash: None,
        trace: rovlab_server::domain::TraceRetention::None,
        seed: None,
    }
}

/// p50 and p99 of `claim` (ms) with 8 tasks claiming and releasing-by-finishing 800 runs.
async fn claim_latency(database: &Path) -> (f64, f64) {
    let store = Store::open(database, 8).await.unwrap();
    let runs: Vec<NewRun> = (0..800).map(new_run).collect();
    store.insert_runs(None, &runs, 10_000).await.unwrap();
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..8 {
        let store = store.clone();
        tasks.spawn(async move {
            let mut latencies = Vec::new();
            loop {
                let started = Instant::now();
                let Some(claim) = queue::claim(&store, Duration::from_secs(30)).await.unwrap()
                else {
                    return latencies;
                };
                latencies.push(started.elapsed().as_secs_f64() * 1e3);
                let finished = queue::FinishedRun {
                    status: rovlab_server::store::RunStatus::Done,
                    outcome: Some(rovlab_server::store::RunOutcome::Completed),
                    outcome_time_s: None,
                    error: None,
                    wall_time_s: 0.0,
                    progress: 1.0,
                    metrics: vec![],
                    trace: None,
                    trace_decimation: 1,
                    series: vec![],
                };
                queue::finish(&store, &claim, &finished).await.unwrap();
            }
        });
    }
    let mut all = Vec::new();
    while let Some(latencies) = tasks.join_next().await {
        all.extend(latencies.unwrap());
    }
    store.close().await;
    all.sort_by(f64::total_cmp);
    let at = |q: f64| all[((all.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

/// The build profile, cores, load average and the PostgreSQL settings the figures depend on.
async fn describe_conditions(server: &str) {
    let profile = if cfg!(debug_assertions) {
        "dev"
    } else {
        "release"
    };
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load: Vec<&str> = load.split_whitespace().take(3).collect();
    println!(
        "scale_out: {profile} profile, {cores} cores, load average {}",
        load.join(" ")
    );
    let admin = sqlx::PgPool::connect(server).await.unwrap();
    let settings: (String, String, String, String) = sqlx::query_as(
        "SELECT current_setting('server_version'), current_setting('fsync'), \
         current_setting('synchronous_commit'), current_setting('commit_delay')",
    )
    .fetch_one(&admin)
    .await
    .unwrap();
    admin.close().await;
    println!(
        "scale_out: PostgreSQL {} (fsync {}, synchronous_commit {}, commit_delay {}); SQLite in \
         WAL mode, synchronous NORMAL",
        settings.0, settings.1, settings.2, settings.3
    );
}

/// One node (API and a worker per core) on `database`: runs/s end to end.
async fn one_node(http: &reqwest::Client, database: &str, runs: usize) -> f64 {
    let cores = std::thread::available_parallelism()
        .map_or(1, usize::from)
        .to_string();
    let listen = format!("127.0.0.1:{}", free_port());
    let _node = spawn(
        &[
            &COMMON[..],
            &[
                "--workers",
                &cores,
                "--database",
                database,
                "--listen",
                &listen,
            ],
        ]
        .concat(),
    );
    runs_per_second(http, &format!("http://{listen}"), runs).await
}

/// One API replica and `workers` worker processes of one thread each: runs/s end to end.
async fn replica_and_workers(
    http: &reqwest::Client,
    server: &str,
    workers: usize,
    runs: usize,
) -> f64 {
    let url = fresh_postgres(server, &format!("rovlab_bench_w{workers}")).await;
    let listen = format!("127.0.0.1:{}", free_port());
    let mut nodes = vec![spawn(
        &[
            &COMMON[..],
            &["--workers", "0", "--database", &url, "--listen", &listen],
        ]
        .concat(),
    )];
    for index in 0..workers {
        let name = format!("bench-{index}");
        let worker = [
            "worker",
            "--database",
            &url,
            "--workers",
            "1",
            "--name",
            &name,
        ];
        nodes.push(spawn(&[&COMMON[..], &worker[..]].concat()));
    }
    runs_per_second(http, &format!("http://{listen}"), runs).await
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

const COMMON: [&str; 4] = ["--lease-seconds", "10", "--max-queue", "100000"];

#[tokio::main]
async fn main() {
    let Ok(server) = std::env::var("ROVLAB_TEST_DATABASE") else {
        eprintln!("scale_out: set ROVLAB_TEST_DATABASE (run under scripts/with-postgres)");
        return;
    };
    let runs = setting("ROVLAB_BENCH_RUNS", 600).max(CLIENTS) / CLIENTS * CLIENTS;
    let rounds = setting("ROVLAB_BENCH_ROUNDS", 3).max(1);
    describe_conditions(&server).await;
    println!("scale_out: {runs} runs per setup from {CLIENTS} concurrent REST clients");
    let http = reqwest::Client::new();
    for workers in [1usize, 2, 4] {
        let rate = replica_and_workers(&http, &server, workers, runs).await;
        println!(
            "postgres, 1 API replica + {workers} worker processes x 1 thread: {rate:.1} runs/s"
        );
    }
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let dir = tempfile::tempdir().unwrap();
    let (mut sqlite, mut postgres, mut ratios) = (vec![], vec![], vec![]);
    for round in 0..rounds {
        let path = dir.path().join(format!("bench{round}.db"));
        let on_sqlite = one_node(&http, &path.to_string_lossy(), runs).await;
        let url = fresh_postgres(&server, "rovlab_bench_node").await;
        let on_postgres = one_node(&http, &url, runs).await;
        println!(
            "round {}: one node with {cores} workers: sqlite {on_sqlite:.1} runs/s, \
             postgres {on_postgres:.1} runs/s ({:.0} %)",
            round + 1,
            100.0 * on_postgres / on_sqlite
        );
        sqlite.push(on_sqlite);
        postgres.push(on_postgres);
        ratios.push(on_postgres / on_sqlite);
    }
    println!(
        "one node, median of {rounds}: sqlite {:.1} runs/s, postgres {:.1} runs/s; \
         postgres / sqlite {:.0} % (median of the rounds' ratios)",
        median(&mut sqlite),
        median(&mut postgres),
        100.0 * median(&mut ratios)
    );
    let claims = dir.path().join("claims.db");
    for (backend, database) in [
        ("sqlite", PathBuf::from(&claims)),
        (
            "postgres",
            PathBuf::from(fresh_postgres(&server, "rovlab_bench_claims").await),
        ),
    ] {
        let (p50, p99) = claim_latency(&database).await;
        println!(
            "{backend}, claim latency with 8 worker threads: p50 {p50:.2} ms, p99 {p99:.2} ms"
        );
    }
}
