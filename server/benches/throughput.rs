//! End-to-end throughput (issue 14 "Throughput"): `cargo bench -p rovlab-server --bench throughput`.
//!
//! Starts the real server in-process on 127.0.0.1:0 with a temporary database and as many workers
//! as cores. For each retention (full lossless traces, every 10th row, then metrics only: `"trace": "none"`),
//! 8 REST clients submit paper-PID runs back to back; the clock runs from the first submission
//! until the last run is stored done. Prints runs/s end to end, the submit latency over the whole
//! window (the workers simulating meanwhile), the worker time per run split into claim, simulate,
//! encode and store (from `rovlab_run_phase_seconds_total`), the CPU time per run (user + system
//! of the whole process, the clients included, and split by thread: simulation threads, SQLite
//! connection threads, the async runtime with its blocking pool (where SQLite's trace files are
//! written and fsynced), the rest), and the bytes stored per run (database, WAL and trace files).
//! Before and after each retention, the server idle, it takes the machine's speed: the CPU time of
//! one paper-PID simulation alone (see [`simulation_cpu_ms`]).
//!
//! The clients poll `rovlab_runs{status="done"}` on `/metrics` every [`POLL`] once all runs are
//! submitted (a running total the store keeps, not a count over the runs).
//!
//! `ROVLAB_BENCH_RUNS` (default 2000) sets the runs per retention; `ROVLAB_BENCH_QUICK=1` uses 400.
//! `ROVLAB_BENCH_ONLY=full|every|metrics` runs only the retention whose name starts so (to profile one).
//!
//! On PostgreSQL when `ROVLAB_TEST_DATABASE` names a server's maintenance database (as
//! `scripts/with-postgres` sets it; `WITH_POSTGRES_DURABLE=1` for its durable defaults): the
//! same runs on a fresh database there, its durability settings printed first.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rovlab_server::app::Application;
use rovlab_server::config::Config;
use serde_json::{Value, json};

const CLIENTS: usize = 8;
/// How often the end of a retention's runs is looked for.
const POLL: Duration = Duration::from_millis(5);
const PHASES: [&str; 4] = ["claim", "simulate", "encode", "store"];

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

fn ms(d: Duration) -> String {
    format!("{:.2} ms", d.as_secs_f64() * 1e3)
}

struct Bench {
    base: String,
    http: reqwest::Client,
}

impl Bench {
    async fn submit(&self, body: &Value) {
        let response = self
            .http
            .post(format!("{}/v1/runs", self.base))
            .json(body)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 202, "{}", response.text().await.unwrap());
    }

    /// The `/metrics` samples, by name with labels (`rovlab_runs{status="done"}`).
    async fn metrics(&self) -> HashMap<String, f64> {
        let text = self
            .http
            .get(format!("{}/metrics", self.base))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        text.lines()
            .filter(|line| !line.starts_with('#'))
            .filter_map(|line| {
                let (name, value) = line.rsplit_once(' ')?;
                Some((name.to_string(), value.parse().ok()?))
            })
            .collect()
    }

    async fn done(&self) -> f64 {
        self.metrics().await["rovlab_runs{status=\"done\"}"]
    }
}

fn phase_seconds(metrics: &HashMap<String, f64>, phase: &str) -> f64 {
    metrics
        .get(&format!(
            "rovlab_run_phase_seconds_total{{phase=\"{phase}\"}}"
        ))
        .copied()
        .unwrap_or(0.0)
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(bench());
}

async fn bench() {
    let quick = std::env::var_os("ROVLAB_BENCH_QUICK").is_some();
    let total: usize = std::env::var("ROVLAB_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if quick { 400 } else { 2000 });
    let dir = tempfile::tempdir().unwrap();
    let postgres = std::env::var("ROVLAB_TEST_DATABASE").ok();
    let database = match &postgres {
        Some(server) => fresh_postgres(server).await,
        None => dir.path().join("throughput.db"),
    };
    let mut config = Config::with_database(database.clone());
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.max_queue = 1_000_000;
    let workers = config.worker_count();
    let application = Application::build(config).await.unwrap();
    let base = format!("http://{}", application.local_addr());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(application.run(async move {
        let _ = stopped.await;
    }));
    let bench = Arc::new(Bench {
        base,
        http: reqwest::Client::new(),
    });
    while bench
        .http
        .get(format!("{}/readyz", bench.base))
        .send()
        .await
        .is_err()
    {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    println!(
        "rovlab-server throughput bench: {workers} workers, {} cores, {total} paper-PID runs per retention, {CLIENTS} clients",
        std::thread::available_parallelism().map_or(1, usize::from)
    );
    let mut stored_before = 0;
    for (name, trace) in [
        ("full lossless traces", json!("full")),
        ("every 10th row", json!({"decimate": 10})),
        ("metrics only", json!("none")),
    ]
    .into_iter()
    .filter(|(name, _)| {
        std::env::var("ROVLAB_BENCH_ONLY").map_or(true, |only| name.starts_with(&only))
    }) {
        let body = json!({"preset": "paper", "controller": "pid", "trace": trace});
        let speed = tokio::task::spawn_blocking(simulation_cpu_ms)
            .await
            .unwrap();
        let before = bench.metrics().await;
        let done_before = bench.done().await;
        let cpu_before = thread_cpu();
        let started = Instant::now();
        let mut handles = Vec::new();
        for _ in 0..CLIENTS {
            let bench = bench.clone();
            let body = body.clone();
            handles.push(tokio::spawn(async move {
                let mut latencies = Vec::new();
                for _ in 0..total / CLIENTS {
                    let sent = Instant::now();
                    bench.submit(&body).await;
                    latencies.push(sent.elapsed());
                }
                latencies
            }));
        }
        let mut latencies = Vec::new();
        for handle in handles {
            latencies.extend(handle.await.unwrap());
        }
        let submitted_in = started.elapsed();
        let runs = (total / CLIENTS * CLIENTS) as f64;
        while bench.done().await < done_before + runs {
            tokio::time::sleep(POLL).await;
        }
        let elapsed = started.elapsed();
        let cpu = thread_cpu();
        let after = bench.metrics().await;
        let speed_after = tokio::task::spawn_blocking(simulation_cpu_ms)
            .await
            .unwrap();
        latencies.sort();
        println!("{name}:");
        println!(
            "  machine speed: a paper-PID simulation alone {speed:.2} ms of CPU before, {speed_after:.2} after (median of {SPEED_RUNS} each)"
        );
        println!(
            "  {:.0} runs/s end to end ({runs} runs stored done in {:.2} s; all submitted after {:.2} s)",
            runs / elapsed.as_secs_f64(),
            elapsed.as_secs_f64(),
            submitted_in.as_secs_f64()
        );
        println!(
            "  submit latency: p50 {} p99 {} max {}",
            ms(percentile(&latencies, 0.5)),
            ms(percentile(&latencies, 0.99)),
            ms(*latencies.last().unwrap())
        );
        let split: Vec<String> = PHASES
            .iter()
            .map(|phase| {
                let seconds = phase_seconds(&after, phase) - phase_seconds(&before, phase);
                format!("{phase} {:.2} ms", seconds / runs * 1e3)
            })
            .collect();
        println!(
            "  worker time per run ({workers} workers): {}",
            split.join(", ")
        );
        println!("  CPU per run: {}", cpu_split(&cpu_before, &cpu, runs));
        if postgres.is_some() {
            continue;
        }
        let stored = database_bytes(&database);
        let trace_bytes = after["rovlab_trace_bytes{form=\"stored\"}"]
            - before["rovlab_trace_bytes{form=\"stored\"}"];
        println!(
            "  database + WAL + trace files: {:.1} MB, {:.0} kB per run ({:.0} kB of it trace chunks)",
            stored as f64 / 1e6,
            (stored.saturating_sub(stored_before)) as f64 / runs / 1e3,
            trace_bytes / runs / 1e3
        );
        stored_before = stored;
    }
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// Simulations in each speed check (one before and one after each retention).
const SPEED_RUNS: usize = 30;

/// The machine's speed just now, the server idle: the CPU time of one paper-PID simulation on
/// this thread, its trace recorded as a worker records it (not encoded), median of
/// [`SPEED_RUNS`]. This VM's speed drifts (the same simulation took 4.5 to 9.9 ms of CPU within
/// minutes on 2026-12-17, with no steal time in `/proc/stat`), so each retention's figures are
/// printed with the speed they were taken at.
fn simulation_cpu_ms() -> f64 {
    let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None).unwrap();
    let mut samples: Vec<f64> = (0..SPEED_RUNS)
        .map(|_| {
            let started = thread_cpu_seconds();
            let recording = rovlab_sim::Recording::StoredChannels;
            let result = rovlab_sim::run_recording(&scenario, &mut |_| false, recording);
            std::hint::black_box(result.unwrap());
            thread_cpu_seconds() - started
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2] * 1e3
}

/// CPU seconds this thread has used.
fn thread_cpu_seconds() -> f64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid timespec to write; the clock id is a constant Linux knows.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
    now.tv_sec as f64 + now.tv_nsec as f64 * 1e-9
}

/// Seconds of CPU (user + system) per kind of thread of this process so far, by
/// [`thread_kind`]. Threads that have ended are left out: the ones counted here live as long as
/// the server.
fn thread_cpu() -> HashMap<&'static str, f64> {
    // SAFETY: sysconf has no preconditions.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let mut cpu = HashMap::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return cpu;
    };
    for task in tasks.flatten() {
        let Ok(stat) = std::fs::read_to_string(task.path().join("stat")) else {
            continue;
        };
        // `pid (comm) state ...`: utime and stime are the 12th and 13th fields after `)`.
        let Some((head, rest)) = stat.rsplit_once(')') else {
            continue;
        };
        let comm = head.split_once('(').map_or("", |(_, comm)| comm);
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let used: f64 = fields[11..13]
            .iter()
            .filter_map(|f| f.parse::<f64>().ok())
            .sum();
        *cpu.entry(thread_kind(comm)).or_insert(0.0) += used / ticks;
    }
    cpu
}

/// What a thread of the bench does, from its name.
fn thread_kind(comm: &str) -> &'static str {
    if comm.starts_with("rovlab-simulati") {
        "simulation"
    } else if comm.starts_with("sqlx-sqlite") {
        "sqlite"
    } else if comm.starts_with("tokio-runtime") || comm.starts_with("tokio-rt") {
        "runtime"
    } else {
        "other"
    }
}

/// `total X ms (simulation Y, sqlite Z, runtime W, other V)` per run between two [`thread_cpu`]s.
fn cpu_split(before: &HashMap<&str, f64>, after: &HashMap<&str, f64>, runs: f64) -> String {
    let per_run = |kind: &str| {
        (after.get(kind).copied().unwrap_or(0.0) - before.get(kind).copied().unwrap_or(0.0)) / runs
            * 1e3
    };
    let kinds = ["simulation", "sqlite", "runtime", "other"];
    let total: f64 = kinds.iter().map(|kind| per_run(kind)).sum();
    let parts: Vec<String> = kinds
        .iter()
        .map(|kind| format!("{kind} {:.2}", per_run(kind)))
        .collect();
    format!(
        "{total:.2} ms user+sys, whole process with its clients ({} ms)",
        parts.join(", ")
    )
}

/// Bytes of the database file, its WAL and its trace files (`<database>.traces`).
fn database_bytes(database: &std::path::Path) -> u64 {
    let size = |path: std::path::PathBuf| std::fs::metadata(path).map_or(0, |m| m.len());
    let traces = rovlab_server::store::default_trace_dir(database);
    size(database.to_path_buf())
        + size(rovlab_server::store::wal_path(database))
        + rovlab_server::store::directory_bytes(&traces)
}

/// A fresh database `rovlab_bench_throughput` on the PostgreSQL `server`, its settings printed.
async fn fresh_postgres(server: &str) -> std::path::PathBuf {
    let admin = sqlx::PgPool::connect(server).await.unwrap();
    for sql in [
        "DROP DATABASE IF EXISTS rovlab_bench_throughput",
        "CREATE DATABASE rovlab_bench_throughput",
    ] {
        sqlx::query(sql).execute(&admin).await.unwrap();
    }
    let settings: (String, String, String) = sqlx::query_as(
        "SELECT current_setting('server_version'), current_setting('fsync'), \
         current_setting('synchronous_commit')",
    )
    .fetch_one(&admin)
    .await
    .unwrap();
    println!(
        "on PostgreSQL {} (fsync {}, synchronous_commit {})",
        settings.0, settings.1, settings.2
    );
    let base = server.rsplit_once('/').unwrap().0;
    format!("{base}/rovlab_bench_throughput").into()
}
