//! Two API replicas and three worker processes (each its own OS process) on one PostgreSQL
//! store: 300 runs submitted alternately to both replicas; one worker killed with SIGKILL
//! mid-batch, another stopped with SIGTERM; every run done exactly once, at least two workers ran
//! runs, a run watched over SSE on the replica that did not receive it is seen to the end, and a
//! worker started afterwards picks up new work. PostgreSQL only (SQLite is one host).
//!
//! Each worker runs in a network namespace of its own and reaches PostgreSQL over TCP through a
//! veth pair on the bridge `scripts/with-postgres` makes as root; without one (not root, no
//! iproute2, a database elsewhere) the workers use loopback, and the test says so on stderr.

use std::collections::HashSet;
use std::io::Write;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::helpers::{test_database, test_postgres};

const SERVER: &str = env!("CARGO_BIN_EXE_rovlab-server");
/// Short leases so a killed worker's run comes back within a few seconds (not 1 s: on a loaded
/// 2-core machine a live worker then missed three renewals in a row and its run failed).
const NODE_FLAGS: [&str; 6] = [
    "--lease-seconds",
    "3",
    "--reap-interval-seconds",
    "0.2",
    "--shutdown-grace-seconds",
    "20",
];

struct Node(Child);

impl Drop for Node {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A network namespace with a veth pair into with-postgres's bridge; deleted when dropped (the
/// veth pair goes with it), also when the test fails.
struct Namespace {
    name: String,
}

impl Drop for Namespace {
    fn drop(&mut self) {
        let _ = ip(&["netns", "delete", &self.name]);
    }
}

/// Runs `ip ARGS`, an error with its stderr if it fails.
fn ip(arguments: &[&str]) -> Result<(), String> {
    let output = Command::new("ip")
        .args(arguments)
        .output()
        .map_err(|error| format!("ip {}: {error}", arguments.join(" ")))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            arguments.join(" "),
            String::from_utf8_lossy(&output.stderr).trim()
        ))
    }
}

/// Where the worker processes run.
enum Placement {
    /// Each in its own namespace, `subnet.(10 + i)/24` on the bridge, PostgreSQL at `subnet.1`.
    Namespaces {
        bridge: String,
        subnet: String,
        database: String,
    },
    Loopback,
}

impl Placement {
    /// Namespaces when with-postgres made a bridge and `ip netns` works here, else loopback;
    /// either way one line on stderr (past the test harness's capture) says which and why.
    fn choose(database: &str) -> Placement {
        let placement = Self::namespaces(database);
        let line = match &placement {
            Ok(Placement::Namespaces { bridge, subnet, .. }) => format!(
                "multinode: each worker in its own network namespace, PostgreSQL at {subnet}.1 \
                 over a veth pair on bridge {bridge}\n"
            ),
            Ok(Placement::Loopback) => unreachable!(),
            Err(reason) => {
                format!("multinode: FALLING BACK to loopback for the workers: {reason}\n")
            }
        };
        let _ = std::io::stderr().write_all(line.as_bytes());
        placement.unwrap_or(Placement::Loopback)
    }

    fn namespaces(database: &str) -> Result<Placement, String> {
        let (Ok(bridge), Ok(address)) = (
            std::env::var("ROVLAB_TEST_PG_BRIDGE"),
            std::env::var("ROVLAB_TEST_PG_BRIDGE_ADDRESS"),
        ) else {
            return Err(
                "no ROVLAB_TEST_PG_BRIDGE (scripts/with-postgres makes one as root \
                        with iproute2)"
                    .into(),
            );
        };
        let host = address.split('/').next().unwrap_or_default();
        let subnet = host
            .rsplit_once('.')
            .map(|(subnet, _)| subnet.to_owned())
            .ok_or(format!(
                "ROVLAB_TEST_PG_BRIDGE_ADDRESS {address:?} is not IPv4"
            ))?;
        if !database.contains("@127.0.0.1:") {
            return Err(format!("the test database {database} is not on 127.0.0.1"));
        }
        let probe = format!("{bridge}-{}-probe", std::process::id());
        ip(&["netns", "add", &probe])?;
        drop(Namespace { name: probe });
        Ok(Placement::Namespaces {
            database: database.replace("@127.0.0.1:", &format!("@{host}:")),
            bridge,
            subnet,
        })
    }

    /// The namespace of worker `index` with its veth pair up and addressed.
    fn namespace(&self, index: usize) -> Option<Namespace> {
        let Placement::Namespaces { bridge, subnet, .. } = self else {
            return None;
        };
        let pid = std::process::id();
        let namespace = Namespace {
            name: format!("{bridge}-{pid}-{index}"),
        };
        let host_end = format!("rv{pid}h{index}");
        let name = namespace.name.as_str();
        let address = format!("{subnet}.{}/24", 10 + index);
        ip(&["netns", "add", name]).expect("a network namespace");
        for command in [
            &[
                "link", "add", &host_end, "type", "veth", "peer", "name", "eth0", "netns", name,
            ][..],
            &["link", "set", &host_end, "master", bridge, "up"],
            &["-n", name, "addr", "add", &address, "dev", "eth0"],
            &["-n", name, "link", "set", "eth0", "up"],
            &["-n", name, "link", "set", "lo", "up"],
        ] {
            ip(command).expect("the namespace's veth pair");
        }
        Some(namespace)
    }
}

/// A worker process and the namespace it runs in (dropped after the process: fields drop in
/// order).
struct Worker {
    node: Node,
    _namespace: Option<Namespace>,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn api_node(database: &str, port: u16) -> Node {
    let child = Command::new(SERVER)
        .args(NODE_FLAGS)
        .args(["--workers", "0", "--database", database])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .expect("an API replica starts");
    Node(child)
}

/// Worker `index` named `name`, in its namespace when `placement` has them.
fn worker_node(placement: &Placement, database: &str, name: &str, index: usize) -> Worker {
    let namespace = placement.namespace(index);
    let (mut command, database) = match (&namespace, placement) {
        (Some(namespace), Placement::Namespaces { database, .. }) => {
            let mut command = Command::new("ip");
            command.args(["netns", "exec", &namespace.name, SERVER]);
            (command, database.as_str())
        }
        _ => (Command::new(SERVER), database),
    };
    let child = command
        .args(NODE_FLAGS)
        .args([
            "worker",
            "--database",
            database,
            "--workers",
            "1",
            "--name",
            name,
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .expect("a worker starts");
    Worker {
        node: Node(child),
        _namespace: namespace,
    }
}

async fn wait_ready(http: &reqwest::Client, base: &str) {
    for _ in 0..300 {
        if let Ok(response) = http.get(format!("{base}/readyz")).send().await
            && response.status() == 200
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{base} did not become ready");
}

/// A paper PID run shortened to 5 simulated seconds (tens of milliseconds of work).
fn short_run(index: usize) -> Value {
    json!({"preset": "paper", "controller": "pid", "name": format!("multi {index}"),
           "overrides": {"simulation": {"duration_s": 5.0}, "payload_events": []}})
}

async fn count(pool: &sqlx::PgPool, sql: &str) -> i64 {
    sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_string()))
        .fetch_one(pool)
        .await
        .unwrap()
}

async fn wait_done(pool: &sqlx::PgPool, total: i64, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    loop {
        let done = count(pool, "SELECT COUNT(*) FROM runs WHERE status = 'done'").await;
        if done >= total {
            return;
        }
        if Instant::now() >= deadline {
            let others: Vec<(String, i64, Option<String>)> = sqlx::query_as(
                "SELECT status, COUNT(*), MIN(error) FROM runs WHERE status <> 'done' GROUP BY status",
            )
            .fetch_all(pool)
            .await
            .unwrap();
            panic!(
                "{done} of {total} runs done in {timeout:?}; the others (status, count, an error): {others:?}"
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// With namespaces: waits until the workers of `indices` (`workers`, in that order) hold
/// connections to PostgreSQL from their namespaces' addresses (they reach it through their veth
/// pairs, not loopback). On a timeout it says which worker processes are still alive.
async fn wait_connected_from_namespaces(
    pool: &sqlx::PgPool,
    placement: &Placement,
    indices: std::ops::Range<usize>,
    workers: &mut [&mut Worker],
) {
    let Placement::Namespaces { subnet, .. } = placement else {
        return;
    };
    let addresses: Vec<String> = indices
        .clone()
        .map(|index| format!("'{subnet}.{}'", 10 + index))
        .collect();
    let sql = format!(
        "SELECT COUNT(DISTINCT client_addr) FROM pg_stat_activity \
         WHERE client_addr IN ({})",
        addresses.join(", ")
    );
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let connected = count(pool, &sql).await;
        if connected == indices.len() as i64 {
            return;
        }
        if Instant::now() >= deadline {
            let alive: Vec<String> = workers
                .iter_mut()
                .map(|worker| match worker.node.0.try_wait() {
                    Ok(None) => "running".to_string(),
                    Ok(Some(status)) => format!("exited ({status})"),
                    Err(error) => format!("unknown ({error})"),
                })
                .collect();
            panic!(
                "{connected} of the workers {indices:?} reached PostgreSQL from {} (processes: {})",
                addresses.join(", "),
                alive.join(", ")
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_replicas_and_three_workers_run_300_runs_exactly_once_through_kills() {
    if test_postgres().is_none() {
        eprintln!("SKIPPED on SQLite: the multi-node test needs a shared PostgreSQL store");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let database = test_database(dir.path(), "multinode").await;
    let url = database.to_string_lossy().into_owned();
    // Migrated once before the nodes start at once (they would migrate under the lock anyway).
    rovlab_server::store::Store::open(&database, 1)
        .await
        .unwrap()
        .close()
        .await;
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let http = reqwest::Client::new();
    let ports = [free_port(), free_port()];
    let _apis: Vec<Node> = ports.iter().map(|port| api_node(&url, *port)).collect();
    let bases: Vec<String> = ports
        .iter()
        .map(|p| format!("http://127.0.0.1:{p}"))
        .collect();
    for base in &bases {
        wait_ready(&http, base).await;
    }
    let placement = Placement::choose(&url);
    let mut workers: Vec<Option<Worker>> = ["w1", "w2", "w3"]
        .iter()
        .enumerate()
        .map(|(index, name)| Some(worker_node(&placement, &url, name, index)))
        .collect();
    let mut started: Vec<&mut Worker> = workers.iter_mut().flatten().collect();
    wait_connected_from_namespaces(&pool, &placement, 0..3, &mut started).await;

    // 300 runs, alternately to replica 0 and 1; run 151 (to replica 0) is watched on replica 1.
    let mut ids = Vec::new();
    let mut watcher = None;
    for index in 0..300 {
        let base = &bases[index % 2];
        let response = http
            .post(format!("{base}/v1/runs"))
            .json(&short_run(index))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 202, "{}", response.text().await.unwrap());
        let id = response.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        if index == 150 {
            let events = format!("{}/v1/runs/{id}/events", bases[1]);
            let http = http.clone();
            watcher = Some(tokio::spawn(async move {
                let mut response = http.get(events).send().await.unwrap();
                let mut text = String::new();
                while let Some(chunk) = response.chunk().await.unwrap() {
                    text.push_str(&String::from_utf8_lossy(&chunk));
                }
                text
            }));
        }
        ids.push(id);
    }

    // Mid-batch: w1 dies (SIGKILL), then w2 is asked to stop (SIGTERM) and drains.
    wait_done(&pool, 60, Duration::from_secs(120)).await;
    let mut killed = workers[0].take().unwrap();
    killed.node.0.kill().unwrap();
    killed.node.0.wait().unwrap();
    wait_done(&pool, 150, Duration::from_secs(120)).await;
    let mut stopped = workers[1].take().unwrap();
    // SAFETY: a plain signal to a child process this test started.
    unsafe { libc::kill(stopped.node.0.id() as i32, libc::SIGTERM) };
    let status = stopped.node.0.wait().unwrap();
    assert!(
        status.success(),
        "a SIGTERM'd worker drains and exits 0: {status}"
    );
    wait_done(&pool, 300, Duration::from_secs(240)).await;

    // Exactly once: every run done, one trace each, the same number of metric rows each.
    assert_eq!(
        count(&pool, "SELECT COUNT(*) FROM runs WHERE status <> 'done'").await,
        0
    );
    assert_eq!(count(&pool, "SELECT COUNT(*) FROM traces").await, 300);
    assert_eq!(
        count(&pool, "SELECT COUNT(DISTINCT n) FROM (SELECT COUNT(*) AS n FROM metrics GROUP BY run_id) AS per_run").await,
        1,
        "every run stored its metrics once"
    );
    let workers_used: Vec<String> =
        sqlx::query_scalar("SELECT DISTINCT worker FROM runs ORDER BY worker")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert!(
        workers_used.len() >= 2,
        "runs spread over workers: {workers_used:?}"
    );
    let submitted: HashSet<&String> = ids.iter().collect();
    assert_eq!(submitted.len(), 300);

    // The watched run's stream on the other replica ran to its end.
    let text = tokio::time::timeout(Duration::from_secs(30), watcher.unwrap())
        .await
        .expect("the SSE stream ends")
        .unwrap();
    let last = text
        .split("\n\n")
        .filter_map(|block| block.lines().find_map(|l| l.strip_prefix("data: ")))
        .last()
        .map(|data| serde_json::from_str::<Value>(data).unwrap())
        .expect("events");
    assert_eq!(last["status"], "done", "{text}");
    assert_eq!(last["progress"], 1.0);

    // With w3 stopped too, a worker started afterwards takes the new work.
    let mut third = workers[2].take().unwrap();
    unsafe { libc::kill(third.node.0.id() as i32, libc::SIGTERM) };
    assert!(third.node.0.wait().unwrap().success());
    let mut late = worker_node(&placement, &url, "w4", 3);
    wait_connected_from_namespaces(&pool, &placement, 3..4, &mut [&mut late]).await;
    for index in 0..6 {
        let response = http
            .post(format!("{}/v1/runs", bases[index % 2]))
            .json(&short_run(300 + index))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 202);
    }
    wait_done(&pool, 306, Duration::from_secs(60)).await;
    assert_eq!(
        count(&pool, "SELECT COUNT(*) FROM runs WHERE worker = 'w4'").await,
        6,
        "the restarted worker ran the new runs"
    );
    pool.close().await;
}
