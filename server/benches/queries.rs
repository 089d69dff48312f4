//! Queries at scale (issue 14): `cargo bench -p rovlab-server --bench queries`.
//!
//! Inserts 100 000 ended runs with metrics straight into a fresh database
//! ([`rovlab_server::fixtures`], no simulation), starts the real server on it, and times over REST:
//! 1. `GET /v1/runs` filtered by status / controller / tag / experiment, first pages and pages
//!    deep in the listing (following `next_page_token`), p50/p99 per page (target p99 ≤ 50 ms);
//! 2. the table of an experiment of 10 000 runs (target ≤ 1 s);
//! 3. its metric columns `?names=rmse_z,rms_thrust_rate_4`, JSON and CSV (target ≤ 200 ms).
//!
//! `ROVLAB_BENCH_RUNS` changes the number of runs (default 100 000). `ROVLAB_BENCH_DB=<path>`
//! writes the fixture database there and keeps it (for `sqlite3`, `EXPLAIN QUERY PLAN`); a file
//! already there is used as it is, without inserting the fixture again.

use std::time::{Duration, Instant};

use rovlab_server::app::Application;
use rovlab_server::config::Config;
use rovlab_server::fixtures::{FixtureSpec, insert_fixture};
use rovlab_server::store::Store;
use serde_json::Value;

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index]
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

fn summary(name: &str, mut samples: Vec<Duration>) {
    samples.sort();
    println!(
        "{name:<44} n={:<4} p50={:<9} p99={:<9} max={}",
        samples.len(),
        ms(percentile(&samples, 0.5)),
        ms(percentile(&samples, 0.99)),
        ms(*samples.last().unwrap()),
    );
}

/// The time to the whole body of a GET, and the body.
async fn timed_get(http: &reqwest::Client, url: &str) -> (Duration, String) {
    let started = Instant::now();
    let response = http.get(url).send().await.unwrap();
    assert_eq!(response.status(), 200, "GET {url}");
    let body = response.text().await.unwrap();
    (started.elapsed(), body)
}

/// Times `requests` first pages, then follows `next_page_token` through `deep_pages` pages.
async fn listing(
    http: &reqwest::Client,
    base: &str,
    query: &str,
    requests: usize,
    deep_pages: usize,
) {
    let url = format!("{base}/v1/runs?{query}&page_size=50");
    let mut first = Vec::with_capacity(requests);
    for _ in 0..requests {
        let started = Instant::now();
        let body: Value = http.get(&url).send().await.unwrap().json().await.unwrap();
        first.push(started.elapsed());
        assert!(body["items"].is_array());
    }
    summary(&format!("GET /v1/runs?{query} (first page)"), first);
    let mut deep = Vec::with_capacity(deep_pages);
    let mut token: Option<String> = None;
    for _ in 0..deep_pages {
        let page_url = match &token {
            Some(token) => format!("{url}&page_token={token}"),
            None => url.clone(),
        };
        let started = Instant::now();
        let body: Value = http
            .get(&page_url)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        deep.push(started.elapsed());
        match body["next_page_token"].as_str() {
            Some(next) => token = Some(next.to_string()),
            None => token = None,
        }
    }
    summary(
        &format!("GET /v1/runs?{query} (pages 1..{deep_pages})"),
        deep,
    );
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(bench());
}

async fn bench() {
    let runs: usize = std::env::var("ROVLAB_BENCH_RUNS")
        .ok()
        .and_then(|n| n.parse().ok())
        .unwrap_or(100_000);
    let dir = tempfile::tempdir().unwrap();
    let kept = std::env::var_os("ROVLAB_BENCH_DB").map(std::path::PathBuf::from);
    let path = kept
        .clone()
        .unwrap_or_else(|| dir.path().join("queries.db"));
    let reused = kept.is_some() && path.exists();
    let store = Store::open(&path, 1).await.unwrap();
    let started = Instant::now();
    let spec = FixtureSpec {
        runs,
        large_experiment_runs: 10_000.min(runs),
        ..FixtureSpec::default()
    };
    let fixture = if reused {
        rovlab_server::fixtures::Fixture::ids()
    } else {
        insert_fixture(&store, &spec).await.unwrap()
    };
    store.close().await;
    let size = std::fs::metadata(&path).map_or(0, |m| m.len());
    println!(
        "fixture: {runs} runs {} in {:.1} s ({:.0} MB database)",
        if reused { "reused" } else { "inserted" },
        started.elapsed().as_secs_f64(),
        size as f64 / 1e6
    );

    let mut config = Config::with_database(&path);
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.workers = 1;
    let application = Application::build(config).await.unwrap();
    let base = format!("http://{}", application.local_addr());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(application.run(async move {
        let _ = stopped.await;
    }));
    let http = reqwest::Client::new();
    while http.get(format!("{base}/readyz")).send().await.is_err() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }

    let large = &fixture.large_experiment_id;
    for query in [
        "status=failed".to_string(),
        "status=done".to_string(),
        "controller=mpc".to_string(),
        format!("tag={}", fixture.common_tag),
        format!("tag={}", fixture.rare_tag),
        format!("experiment_id={large}"),
        format!("experiment_id={}", fixture.small_experiment_id),
        "status=done&controller=pid".to_string(),
    ] {
        listing(&http, &base, &query, 50, 50).await;
    }

    let mut table = Vec::new();
    for _ in 0..5 {
        let (elapsed, body) = timed_get(
            &http,
            &format!("{base}/v1/experiments/{large}/table?format=csv"),
        )
        .await;
        table.push(elapsed);
        assert!(body.lines().count() > 20);
    }
    summary(
        &format!("table of {} runs (csv)", spec.large_experiment_runs),
        table,
    );

    for format in ["json", "csv", "parquet"] {
        let mut samples = Vec::new();
        for _ in 0..20 {
            let started = Instant::now();
            let response = http
                .get(format!(
                    "{base}/v1/experiments/{large}/metrics?names=rmse_z,rms_thrust_rate_4&format={format}"
                ))
                .send()
                .await
                .unwrap();
            assert_eq!(response.status(), 200);
            let body = response.bytes().await.unwrap();
            samples.push(started.elapsed());
            assert!(!body.is_empty());
        }
        // The first request of each format is reported on its own: it is the one that finds the
        // readers' page caches cold for this route, and p99 of 20 is the slowest of them.
        println!(
            "  metric columns ({format}): first request {:.1} ms, the other 19 at most {:.1} ms",
            samples[0].as_secs_f64() * 1e3,
            samples[1..].iter().max().unwrap().as_secs_f64() * 1e3
        );
        summary(
            &format!(
                "metric columns of {} runs ({format})",
                spec.large_experiment_runs
            ),
            samples,
        );
    }
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}
