//! Peak memory of one full-resolution trace read (issue 10, item 6): the streamed REST body
//! against the buffered one it replaced.
//!
//! ```sh
//! cargo run -p rovlab-server --example trace_memory -- --seconds 40 --step 1e-4
//! ```
//!
//! It starts the application in this process on a free loopback port with a temporary database,
//! runs one paper PID run of `--seconds` at `--step` (every step kept: 40 s at 1e-4 s is 400 001
//! rows × 46 channels), then measures the growth of the process's peak resident set (VmHWM,
//! reset through `/proc/self/clear_refs` before each read) while
//! 1. `GET /v1/runs/{id}/trace` streams the whole trace as JSON, read and dropped a piece at a time;
//! 2. the same answer is built buffered: `Service::trace`, then `buffered_trace_body`.
//!
//! Linux only (it reads `/proc/self/status`). It prints a Markdown table.

use std::time::{Duration, Instant};

use rovlab_server::api::rest::buffered_trace_body;
use rovlab_server::app::Application;
use rovlab_server::config::Config;
use rovlab_server::service::{Service, TraceRequest};
use rovlab_server::store::Store;
use serde_json::{Value, json};

fn status_kib(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    status
        .lines()
        .find_map(|line| line.strip_prefix(field))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|kib| kib.parse().ok())
        .unwrap_or(0)
}

/// Resets the peak resident set to the current one; returns the current one (MiB).
fn reset_peak() -> f64 {
    std::fs::write("/proc/self/clear_refs", "5").expect("resetting VmHWM");
    status_kib("VmRSS:") as f64 / 1024.0
}

fn peak() -> f64 {
    status_kib("VmHWM:") as f64 / 1024.0
}

fn argument(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map_or(default, |v| v.parse().expect("a number"))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let (seconds, step) = (argument("--seconds", 40.0), argument("--step", 1e-4));
    let dir = tempfile::tempdir()?;
    let database = dir.path().join("rovlab.db");
    let mut config = Config::with_database(&database);
    config.listen = "127.0.0.1:0".parse()?;
    config.workers = 1;
    config.max_trace_points = 100_000_000;
    let application = Application::build(config.clone()).await?;
    let base = format!("http://{}", application.local_addr());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(application.run(async move {
        let _ = stopped.await;
    }));
    let http = reqwest::Client::new();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let submitted: Value = http
        .post(format!("{base}/v1/runs"))
        .json(&json!({"preset": "paper", "controller": "pid",
            "overrides": {"simulation": {"duration_s": seconds, "step_s": step}}}))
        .send()
        .await?
        .json()
        .await?;
    let id = submitted["id"].as_str().expect("a run id").to_string();
    loop {
        let run: Value = http
            .get(format!("{base}/v1/runs/{id}"))
            .send()
            .await?
            .json()
            .await?;
        match run["status"].as_str() {
            Some("done") => break,
            Some("failed" | "cancelled") => anyhow::bail!("the run ended {run}"),
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }

    let before = reset_peak();
    let started = Instant::now();
    let mut response = http
        .get(format!("{base}/v1/runs/{id}/trace"))
        .send()
        .await?;
    let mut streamed_bytes = 0usize;
    while let Some(piece) = response.chunk().await? {
        streamed_bytes += piece.len();
    }
    let streamed = (peak() - before, started.elapsed());

    let store = Store::open(&database, 1).await?;
    let service = Service::new(store, config);
    let before = reset_peak();
    let started = Instant::now();
    let data = service.trace(&id, TraceRequest::default()).await?;
    let buffered_bytes = buffered_trace_body(data, false).len();
    let buffered = (peak() - before, started.elapsed());
    anyhow::ensure!(
        streamed_bytes == buffered_bytes,
        "the two answers differ in length"
    );

    println!(
        "| full trace as JSON, {seconds} s at {step} s ({streamed_bytes} bytes) | peak RSS growth | time |"
    );
    println!("|---|---|---|");
    println!(
        "| streamed (`GET /v1/runs/{{id}}/trace`) | {:.0} MiB | {:.1} s |",
        streamed.0,
        streamed.1.as_secs_f64()
    );
    println!(
        "| buffered (`Service::trace` + serialise) | {:.0} MiB | {:.1} s |",
        buffered.0,
        buffered.1.as_secs_f64()
    );
    let _ = stop.send(());
    server.await??;
    Ok(())
}
