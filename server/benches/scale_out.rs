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
//! Figures are in docs/DEPLOY.md. On a 2-core machine, more worker processes than cores cannot
//! add throughput: the simulations share the two cores with PostgreSQL and the API.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rovlab_server::queue;
use rovlab_server::store::{NewRun, Store};
use serde_json::json;

const SERVER: &str = env!("CARGO_BIN_EXE_rovlab-server");
const RUNS: usize = 120;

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

/// Submits [`RUNS`] short paper runs to `base` and waits until all are done: runs/s.
async fn runs_per_second(http: &reqwest::Client, base: &str) -> f64 {
    for _ in 0..300 {
        if http
            .get(format!("{base}/readyz"))
            .send()
            .await
            .is_ok_and(|r| r.status() == 200)
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let started = Instant::now();
    let mut ids = Vec::new();
    for index in 0..RUNS {
        let body = json!({"preset": "paper", "controller": "pid", "name": format!("bench {index}"),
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
    for id in &ids {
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
                break;
            }
            assert!(run["status"] != "failed", "{run}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    RUNS as f64 / started.elapsed().as_secs_f64()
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
    let settings: (String, String, String) = sqlx::query_as(
        "SELECT current_setting('server_version'), current_setting('fsync'), \
         current_setting('synchronous_commit')",
    )
    .fetch_one(&admin)
    .await
    .unwrap();
    admin.close().await;
    println!(
        "scale_out: PostgreSQL {} (fsync {}, synchronous_commit {}); SQLite in WAL mode, \
         synchronous NORMAL",
        settings.0, settings.1, settings.2
    );
}

#[tokio::main]
async fn main() {
    let Ok(server) = std::env::var("ROVLAB_TEST_DATABASE") else {
        eprintln!("scale_out: set ROVLAB_TEST_DATABASE (run under scripts/with-postgres)");
        return;
    };
    describe_conditions(&server).await;
    let http = reqwest::Client::new();
    let common = ["--lease-seconds", "10", "--max-queue", "100000"];
    for workers in [1usize, 2, 4] {
        let url = fresh_postgres(&server, &format!("rovlab_bench_w{workers}")).await;
        let port = free_port();
        let listen = format!("127.0.0.1:{port}");
        let mut nodes = vec![spawn(
            &[
                &common[..],
                &["--workers", "0", "--database", &url, "--listen", &listen],
            ]
            .concat(),
        )];
        for index in 0..workers {
            let name = format!("bench-{index}");
            nodes.push(spawn(
                &[
                    &common[..],
                    &[
                        "worker",
                        "--database",
                        &url,
                        "--workers",
                        "1",
                        "--name",
                        &name,
                    ],
                ]
                .concat(),
            ));
        }
        let rate = runs_per_second(&http, &format!("http://{listen}")).await;
        println!(
            "postgres, 1 API replica + {workers} worker processes x 1 thread: {rate:.1} runs/s"
        );
        drop(nodes);
    }
    let cores = std::thread::available_parallelism()
        .map_or(1, usize::from)
        .to_string();
    let dir = tempfile::tempdir().unwrap();
    let sqlite = dir.path().join("bench.db");
    let mut one_node = Vec::new();
    for (backend, database) in [
        ("sqlite", sqlite.to_string_lossy().into_owned()),
        (
            "postgres",
            fresh_postgres(&server, "rovlab_bench_node").await,
        ),
    ] {
        let port = free_port();
        let listen = format!("127.0.0.1:{port}");
        let node = spawn(
            &[
                &common[..],
                &[
                    "--workers",
                    &cores,
                    "--database",
                    &database,
                    "--listen",
                    &listen,
                ],
            ]
            .concat(),
        );
        let rate = runs_per_second(&http, &format!("http://{listen}")).await;
        println!("{backend}, one node with {cores} workers: {rate:.1} runs/s");
        one_node.push(rate);
        drop(node);
    }
    println!(
        "postgres / sqlite, one node: {:.0} %",
        100.0 * one_node[1] / one_node[0]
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
