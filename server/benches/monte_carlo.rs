//! Monte Carlo benchmark (issue 13 "Speed"): `cargo bench -p rovlab-server --bench monte_carlo`.
//!
//! Starts the real server in-process on 127.0.0.1:0 with a temporary database and as many
//! workers as cores, and over REST:
//! 1. submits a 1000-sample Monte Carlo of the paper PID (sphere density drawn per sample;
//!    metrics kept for all, traces for the first 5: `keep_traces`), timed from the submission
//!    until the last run is stored done; repeated `ROVLAB_BENCH_REPEATS` times (default 3);
//! 2. serves its statistics table (JSON, and Markdown), timed over 20 requests each.
//!
//! `ROVLAB_BENCH_SAMPLES` changes the number of samples (default 1000).

use std::time::{Duration, Instant};

use rovlab_server::app::Application;
use rovlab_server::config::Config;
use serde_json::{Value, json};

struct Bench {
    base: String,
    http: reqwest::Client,
}

impl Bench {
    async fn get(&self, path: &str) -> reqwest::Response {
        let response = self
            .http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200, "{path}");
        response
    }

    async fn get_json(&self, path: &str) -> Value {
        self.get(path).await.json().await.unwrap()
    }

    /// Waits until no run is queued or running.
    async fn wait_idle(&self) {
        loop {
            let queued = self.get_json("/v1/runs?status=queued&page_size=1").await;
            let running = self.get_json("/v1/runs?status=running&page_size=1").await;
            if queued["items"].as_array().unwrap().is_empty()
                && running["items"].as_array().unwrap().is_empty()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(bench());
}

async fn bench() {
    let samples = env_usize("ROVLAB_BENCH_SAMPLES", 1000);
    let repeats = env_usize("ROVLAB_BENCH_REPEATS", 3);
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::with_database(dir.path().join("bench.db"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.max_queue = 100_000;
    config.max_experiment_runs = samples.max(1000);
    config.max_monte_carlo_runs = samples.max(1000);
    let workers = config.worker_count();
    let application = Application::build(config).await.unwrap();
    let base = format!("http://{}", application.local_addr());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(application.run(async move {
        let _ = stopped.await;
    }));
    let bench = Bench {
        base,
        http: reqwest::Client::new(),
    };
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
        "rovlab-server Monte Carlo bench: {workers} workers, {} cores, {samples} samples of the paper PID",
        std::thread::available_parallelism().map_or(1, usize::from)
    );

    let mut last = String::new();
    for repeat in 0..repeats {
        let body = json!({
            "preset": "paper",
            "controller": "pid",
            "monte_carlo": {
                "runs": samples,
                "seed": repeat,
                "keep_traces": 5,
                "vary": [{"path": "/payloads/0/shape/density_kg_m3", "distribution": "normal",
                          "mean": 1415.0, "std": 141.5}]
            }
        });
        let started = Instant::now();
        let response = bench
            .http
            .post(format!("{}/v1/experiments", bench.base))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 202);
        let acknowledged = started.elapsed();
        let id = response.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        bench.wait_idle().await;
        let end_to_end = started.elapsed();
        let table = bench.get_json(&format!("/v1/experiments/{id}/table")).await;
        let done = table["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["metric"] == "samples")
            .unwrap()["values"][0]
            .as_f64()
            .unwrap();
        assert_eq!(done as usize, samples, "every run stored its metrics");
        println!(
            "1. {samples}-sample Monte Carlo, submission to the last run stored: {:.2} s \
             (acknowledged in {}); {:.0} runs/s",
            end_to_end.as_secs_f64(),
            ms(acknowledged),
            samples as f64 / end_to_end.as_secs_f64()
        );
        last = id;
    }

    for format in ["json", "md"] {
        let mut times = Vec::new();
        for _ in 0..20 {
            let started = Instant::now();
            let body = bench
                .get(&format!("/v1/experiments/{last}/table?format={format}"))
                .await
                .bytes()
                .await
                .unwrap();
            times.push(started.elapsed());
            assert!(!body.is_empty());
        }
        times.sort();
        println!(
            "2. its table ({format}), 20 requests: p50 {} max {}",
            ms(times[times.len() / 2]),
            ms(*times.last().unwrap())
        );
    }
    let _ = stop.send(());
    let _ = server.await;
}
