//! The database stays its size under sustained load (issue 14): the `-wal` file never passes
//! `--max-wal-mb` (64) while clients write and read full traces for `--seconds` (60).
//!
//! ```sh
//! cargo build -p rovlab-server --bin rovlab-server --example wal_load
//! target/debug/examples/wal_load --seconds 60 --server target/debug/rovlab-server
//! ```
//!
//! It starts the server binary on a free port with a temporary database. `--clients` (8) clients
//! submit paper-PID runs with full lossless traces back to back and read each one back once it
//! is done (the run, then four channels of its trace at full resolution), so readers overlap the writes all the time (what
//! starved the old passive checkpoints); a 429 makes a client wait 20 ms. A monitor samples the
//! WAL's size every 20 ms. At the end it prints the largest WAL seen, the database's and the
//! trace files' sizes, the runs stored and the bytes per run (database + WAL + trace files), and fails (exit 1) if the WAL passed the limit, any request got
//! a 5xx or a transport error, or fewer than `--min-runs` (100) runs were stored.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

struct Options {
    seconds: f64,
    clients: usize,
    max_wal_mb: f64,
    min_runs: u64,
    server: PathBuf,
}

fn options() -> Options {
    let mut options = Options {
        seconds: 60.0,
        clients: 8,
        max_wal_mb: 64.0,
        min_runs: 100,
        server: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/debug/rovlab-server"),
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    for pair in args.chunks(2) {
        let value = pair.get(1).cloned().unwrap_or_default();
        match pair[0].as_str() {
            "--seconds" => options.seconds = value.parse().expect("--seconds S"),
            "--clients" => options.clients = value.parse().expect("--clients N"),
            "--max-wal-mb" => options.max_wal_mb = value.parse().expect("--max-wal-mb MB"),
            "--min-runs" => options.min_runs = value.parse().expect("--min-runs N"),
            "--server" => options.server = value.into(),
            other => panic!("unknown argument {other}"),
        }
    }
    options
}

struct Server {
    child: Child,
    base: String,
    database: PathBuf,
    _dir: tempfile::TempDir,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_server(options: &Options) -> Server {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let database = dir.path().join("wal.db");
    let child = Command::new(&options.server)
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .arg("--database")
        .arg(&database)
        .args(["--max-queue", "64"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", options.server.display()));
    Server {
        child,
        base: format!("http://127.0.0.1:{port}"),
        database,
        _dir: dir,
    }
}

fn file_bytes(path: &Path) -> u64 {
    std::fs::metadata(path).map_or(0, |m| m.len())
}

fn wal_of(database: &Path) -> PathBuf {
    let mut wal = database.as_os_str().to_owned();
    wal.push("-wal");
    wal.into()
}

/// Failures seen by the clients (the first few are kept).
#[derive(Default)]
struct Failures {
    count: AtomicU64,
    first: std::sync::Mutex<Vec<String>>,
}

impl Failures {
    fn note(&self, what: String) {
        self.count.fetch_add(1, Ordering::Relaxed);
        let mut first = self.first.lock().unwrap();
        if first.len() < 10 {
            first.push(what);
        }
    }
}

/// One client: submit, wait for the run to be done, read it and its whole trace; again.
async fn client(
    http: reqwest::Client,
    base: String,
    stop: Arc<AtomicBool>,
    failures: Arc<Failures>,
    stored: Arc<AtomicU64>,
) {
    let body = json!({"preset": "paper", "controller": "pid", "tags": ["wal"]});
    while !stop.load(Ordering::Relaxed) {
        let response = match http
            .post(format!("{base}/v1/runs"))
            .json(&body)
            .send()
            .await
        {
            Ok(response) => response,
            Err(error) => return failures.note(format!("POST /v1/runs: {error}")),
        };
        match response.status().as_u16() {
            202 => {}
            429 => {
                tokio::time::sleep(Duration::from_millis(20)).await;
                continue;
            }
            status => return failures.note(format!("POST /v1/runs: {status}")),
        }
        let id = response.json::<Value>().await.unwrap_or_default()["id"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        loop {
            let run: Value = match http.get(format!("{base}/v1/runs/{id}")).send().await {
                Ok(response) if response.status().is_success() => {
                    response.json().await.unwrap_or_default()
                }
                Ok(response) => return failures.note(format!("GET run: {}", response.status())),
                Err(error) => return failures.note(format!("GET run: {error}")),
            };
            if run["status"] == "done" {
                break;
            }
            if run["status"] != "queued" && run["status"] != "running" {
                return failures.note(format!("run ended {}", run["status"]));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let trace = format!("{base}/v1/runs/{id}/trace?channels=t,x,z,thrust_1");
        match http.get(trace).send().await {
            Ok(response) if response.status().is_success() => {
                let _ = response.bytes().await;
                stored.fetch_add(1, Ordering::Relaxed);
            }
            Ok(response) => failures.note(format!("GET trace: {}", response.status())),
            Err(error) => failures.note(format!("GET trace: {error}")),
        }
    }
}

#[tokio::main]
async fn main() {
    let options = options();
    let server = start_server(&options);
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .expect("an HTTP client");
    let ready_by = Instant::now() + Duration::from_secs(30);
    while !matches!(http.get(format!("{}/readyz", server.base)).send().await, Ok(r) if r.status() == 200)
    {
        assert!(Instant::now() < ready_by, "the server did not become ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let failures = Arc::new(Failures::default());
    let stored = Arc::new(AtomicU64::new(0));
    let wal = wal_of(&server.database);
    let largest_wal = Arc::new(AtomicU64::new(0));
    let monitor = {
        let (stop, wal, largest_wal) = (stop.clone(), wal.clone(), largest_wal.clone());
        tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                largest_wal.fetch_max(file_bytes(&wal), Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };
    let started = Instant::now();
    let clients: Vec<_> = (0..options.clients)
        .map(|_| {
            tokio::spawn(client(
                http.clone(),
                server.base.clone(),
                stop.clone(),
                failures.clone(),
                stored.clone(),
            ))
        })
        .collect();
    tokio::time::sleep(Duration::from_secs_f64(options.seconds)).await;
    stop.store(true, Ordering::Relaxed);
    for client in clients {
        let _ = client.await;
    }
    let _ = monitor.await;
    let elapsed = started.elapsed().as_secs_f64();
    let runs = stored.load(Ordering::Relaxed);
    let database = file_bytes(&server.database);
    let traces = rovlab_server::store::directory_bytes(&rovlab_server::store::default_trace_dir(
        &server.database,
    ));
    let largest = largest_wal.load(Ordering::Relaxed) as f64 / 1e6;
    println!(
        "| WAL limit | largest WAL | database | trace files | runs stored and read back | bytes per run |\n|---|---|---|---|---|---|\n\
         | {:.0} MB | {largest:.1} MB | {:.1} MB | {:.1} MB | {runs} in {elapsed:.0} s ({:.1}/s) | {:.0} kB |",
        options.max_wal_mb,
        database as f64 / 1e6,
        traces as f64 / 1e6,
        runs as f64 / elapsed,
        (database + file_bytes(&wal) + traces) as f64 / runs.max(1) as f64 / 1e3,
    );
    // The trace chunks are files of their own (SQLite trace files): only the rows go through the WAL.
    let written_mb = (database + file_bytes(&wal)) as f64 / 1e6;
    if written_mb < 2.0 * options.max_wal_mb {
        println!(
            "note: only {written_mb:.0} MB went through the WAL (the {:.0} MB of trace chunks are files), \
             under twice the limit: a light test of the bound on this machine",
            traces as f64 / 1e6
        );
    }
    let mut failed = false;
    if largest > options.max_wal_mb {
        eprintln!(
            "FAIL: the WAL reached {largest:.1} MB (limit {} MB)",
            options.max_wal_mb
        );
        failed = true;
    }
    if runs < options.min_runs {
        eprintln!(
            "FAIL: only {runs} runs stored (at least {} expected)",
            options.min_runs
        );
        failed = true;
    }
    let count = failures.count.load(Ordering::Relaxed);
    if count > 0 {
        eprintln!(
            "FAIL: {count} failed requests: {:?}",
            failures.first.lock().unwrap()
        );
        failed = true;
    }
    drop(server);
    std::process::exit(i32::from(failed));
}
