use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{
    assert_problem, paper_pid, paper_pid_scenario, slow_run, spawn_app, spawn_app_with,
};

#[tokio::test]
async fn a_submitted_run_completes_with_its_resolved_scenario_and_metrics() {
    let app = spawn_app().await;
    let response = app
        .post_json(
            "/v1/runs",
            &json!({"preset": "paper", "controller": "pid", "name": "first", "tags": ["smoke"]}),
        )
        .await;
    assert_eq!(response.status(), 202);
    assert!(
        response.headers()["location"]
            .to_str()
            .unwrap()
            .starts_with("/v1/runs/run_")
    );
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["outcome"], "completed");
    assert_eq!(run["controller"], "PID");
    assert_eq!(run["name"], "first");
    assert_eq!(run["tags"], json!(["smoke"]));
    assert_eq!(run["attempts"], 1);
    assert_eq!(run["progress"], 1.0);
    assert_eq!(
        run["scenario"],
        paper_pid_scenario(),
        "the fully resolved scenario"
    );
    assert_eq!(run["scenario_hash"].as_str().unwrap().len(), 64);
    assert!(run["code_version"].as_str().unwrap().starts_with("rovlab "));
    assert!(run["created_at"].as_str().unwrap().ends_with('Z'));
    assert!(run["finished_at"].as_str().is_some());

    let metrics = app.get_json(&format!("/v1/runs/{id}/metrics")).await;
    let rmse_x = metrics["values"]["rmse_x"].as_f64().expect("rmse_x");
    assert!(rmse_x.is_finite() && rmse_x >= 0.0);
    assert_eq!(metrics["values"]["unstable"], 0.0);
    assert!(metrics["paper_units"]["rms_thrust_1"].as_f64().is_some());
    app.stop().await;
}

#[tokio::test]
async fn posting_a_runs_scenario_as_is_reruns_it_exactly() {
    let app = spawn_app().await;
    let first = app.submit(&paper_pid()).await;
    let first = app.wait_until_ended(&first).await;
    let second = app.submit(&first["scenario"]).await;
    let second = app.wait_until_ended(&second).await;
    assert_eq!(second["scenario_hash"], first["scenario_hash"]);
    let a = app
        .get_json(&format!(
            "/v1/runs/{}/metrics",
            first["id"].as_str().unwrap()
        ))
        .await;
    let b = app
        .get_json(&format!(
            "/v1/runs/{}/metrics",
            second["id"].as_str().unwrap()
        ))
        .await;
    // Everything but the wall-clock figures is reproduced bit for bit.
    for (name, value) in a["values"].as_object().unwrap() {
        if !name.contains("seconds") {
            assert_eq!(&b["values"][name], value, "{name}");
        }
    }
    app.stop().await;
}

#[tokio::test]
async fn idempotent_resubmission_returns_the_same_run() {
    let app = spawn_app().await;
    let send = |key: &'static str, body: Value| {
        let request = app
            .http
            .post(app.url("/v1/runs"))
            .header("Idempotency-Key", key)
            .json(&body);
        async move { request.send().await.unwrap() }
    };
    let first = send("key-1", paper_pid()).await;
    assert_eq!(first.status(), 202);
    let first: Value = first.json().await.unwrap();
    let again = send("key-1", paper_pid()).await;
    assert_eq!(again.status(), 202);
    assert_eq!(again.headers()["idempotent-replayed"], "true");
    let again: Value = again.json().await.unwrap();
    assert_eq!(again["id"], first["id"]);
    let page = app.get_json("/v1/runs").await;
    assert_eq!(page["items"].as_array().unwrap().len(), 1, "one run stored");

    let other = send(
        "key-1",
        json!({"preset": "paper", "controller": "mf_hosmc"}),
    )
    .await;
    assert_problem(other, 409, "idempotency_key").await;
    app.stop().await;
}

#[tokio::test]
async fn pagination_covers_every_run_exactly_once() {
    let app = spawn_app_with(|config| config.workers = 1).await;
    let mut submitted = Vec::new();
    for i in 0..23 {
        let controller = if i % 2 == 0 { "pid" } else { "mf_hosmc_aw" };
        submitted.push(app.submit(&json!({"preset": "paper", "controller": controller, "tags": [format!("batch{}", i % 3)]})).await);
    }
    let mut seen = Vec::new();
    let mut token: Option<String> = None;
    let mut pages = 0;
    loop {
        let path = match &token {
            Some(token) => format!("/v1/runs?page_size=5&page_token={token}"),
            None => "/v1/runs?page_size=5".to_string(),
        };
        // Inserting while paging must not shift the pages (keyset, not offset).
        if pages == 2 {
            app.submit(&paper_pid()).await;
        }
        let page = app.get_json(&path).await;
        pages += 1;
        seen.extend(
            page["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|run| run["id"].as_str().unwrap().to_string()),
        );
        match page["next_page_token"].as_str() {
            Some(next) => token = Some(next.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 5);
    let mut expected = submitted.clone();
    expected.reverse();
    assert_eq!(seen, expected, "newest first, each once");

    let pids = app.get_json("/v1/runs?controller=PID&page_size=100").await;
    assert_eq!(pids["items"].as_array().unwrap().len(), 13);
    let aw = app
        .get_json("/v1/runs?controller=mf_hosmc_aw&page_size=100")
        .await;
    assert!(
        aw["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|run| run["controller"] == "MF-HOSMC-AW")
    );
    assert_eq!(aw["items"].as_array().unwrap().len(), 11);
    let tagged = app.get_json("/v1/runs?tag=batch1&page_size=100").await;
    assert_eq!(tagged["items"].as_array().unwrap().len(), 8);
    let queued_or_done = app.get_json("/v1/runs?status=queued&page_size=100").await;
    assert!(
        queued_or_done["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|run| run["status"] == "queued")
    );
    app.stop().await;
}

#[tokio::test]
async fn a_queued_run_is_cancelled_at_once_and_a_running_one_stops() {
    let app = spawn_app_with(|config| config.workers = 1).await;
    let running = app.submit(&slow_run()).await;
    let queued = app.submit(&paper_pid()).await;
    app.wait_for(&running, Duration::from_secs(20), |run| {
        run["status"] == "running" && run["progress"].as_f64().unwrap() > 0.0
    })
    .await;

    let response = app
        .http
        .post(app.url(&format!("/v1/runs/{queued}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.json::<Value>().await.unwrap()["status"],
        "cancelled"
    );

    let response = app
        .http
        .post(app.url(&format!("/v1/runs/{running}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let run = app.wait_until_ended(&running).await;
    assert_eq!(run["status"], "cancelled", "{run}");
    let stopped_at = run["outcome_time_s"].as_f64().unwrap();
    assert!(
        stopped_at > 0.0 && stopped_at < 200.0,
        "stopped mid-run at {stopped_at}"
    );

    // Cancelling again is harmless; cancelling a done run is a conflict.
    let again = app
        .http
        .post(app.url(&format!("/v1/runs/{running}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 200);
    let done = app.submit(&paper_pid()).await;
    app.wait_until_ended(&done).await;
    let response = app
        .http
        .post(app.url(&format!("/v1/runs/{done}/cancel")))
        .send()
        .await
        .unwrap();
    assert_problem(response, 409, "id").await;
    app.stop().await;
}

#[tokio::test]
async fn a_run_over_its_wall_time_limit_is_stopped_and_failed() {
    let app = spawn_app_with(|config| config.run_timeout_seconds = 0.2).await;
    let id = app.submit(&slow_run()).await;
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "failed", "{run}");
    assert!(
        run["error"].as_str().unwrap().contains("wall-time limit"),
        "{run}"
    );
    assert!(
        run["wall_time_s"].as_f64().unwrap() < 1.5,
        "stopped early: {run}"
    );
    app.stop().await;
}

#[tokio::test]
async fn server_sent_events_report_progress_until_the_run_ends() {
    let app = spawn_app().await;
    let id = app.submit(&slow_run()).await;
    let response = app.get(&format!("/v1/runs/{id}/events")).await;
    assert_eq!(response.status(), 200);
    assert!(
        response.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let mut response = response;
    let mut text = String::new();
    let ended = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(chunk) = response.chunk().await.unwrap() {
            text.push_str(&String::from_utf8_lossy(&chunk));
        }
    })
    .await;
    assert!(ended.is_ok(), "the stream ends when the run ends");
    let events: Vec<(String, Value)> = text
        .split("\n\n")
        .filter_map(|block| {
            let kind = block.lines().find_map(|l| l.strip_prefix("event: "))?;
            let data = block.lines().find_map(|l| l.strip_prefix("data: "))?;
            Some((kind.to_string(), serde_json::from_str(data).unwrap()))
        })
        .collect();
    assert_eq!(events.first().unwrap().0, "status");
    let progress: Vec<f64> = events
        .iter()
        .filter(|(k, _)| k == "progress")
        .map(|(_, e)| e["progress"].as_f64().unwrap())
        .collect();
    assert!(progress.len() >= 3, "progress events: {events:?}");
    assert!(
        progress.windows(2).all(|w| w[0] <= w[1]),
        "progress only moves forward"
    );
    let (kind, last) = events.last().unwrap();
    assert_eq!(kind, "status");
    assert_eq!(last["status"], "done");
    assert_eq!(last["outcome"], "completed");
    assert_eq!(last["progress"], 1.0);
    app.stop().await;
}

#[tokio::test]
async fn the_trace_is_served_at_full_resolution_in_a_window_downsampled_and_as_csv() {
    let app = spawn_app().await;
    let id = app.submit(&paper_pid()).await;
    app.wait_until_ended(&id).await;

    let full = app.get_json(&format!("/v1/runs/{id}/trace")).await;
    assert_eq!(full["total_rows"], 7001);
    let channels = full["channels"].as_array().unwrap();
    assert_eq!(channels[0]["name"], "t");
    assert!(channels.iter().any(|c| c["name"] == "thrust_4"));
    assert!(
        channels
            .iter()
            .all(|c| c["values"].as_array().unwrap().len() == 7001)
    );
    let t = channels[0]["values"].as_array().unwrap();
    assert_eq!(t[0], 0.0);
    assert_eq!(t[7000], 70.0);

    // The stored samples are exactly the core's (lossless codec).
    let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None).unwrap();
    let result = rovlab_sim::run(&scenario).unwrap();
    let x = result.trace.column("x").unwrap();
    let one = app
        .get_json(&format!("/v1/runs/{id}/trace?channels=x"))
        .await;
    let served: Vec<f64> = one["channels"][0]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(served, x, "bit-exact x channel");

    let window = app
        .get_json(&format!("/v1/runs/{id}/trace?channels=t,z&from=10&to=20"))
        .await;
    let t: Vec<f64> = window["channels"][0]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(t.len(), 1001);
    assert!((t[0] - 10.0).abs() < 1e-9 && (t[1000] - 20.0).abs() < 1e-9);
    assert_eq!(window["first_row"], 1000);

    let small = app
        .get_json(&format!(
            "/v1/runs/{id}/trace?channels=t,thrust_4&max_points=200"
        ))
        .await;
    assert_eq!(small["downsampled"], true);
    let thrust: Vec<f64> = small["channels"][1]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(thrust.len() <= 200);
    let full_max = result
        .trace
        .column("thrust_4")
        .unwrap()
        .iter()
        .cloned()
        .fold(f64::MIN, f64::max);
    assert_eq!(
        thrust.iter().cloned().fold(f64::MIN, f64::max),
        full_max,
        "min/max keeps the peak"
    );

    let csv = app
        .get(&format!("/v1/runs/{id}/trace?channels=t,x&format=csv"))
        .await;
    assert!(
        csv.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/csv")
    );
    let csv = csv.text().await.unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "t,x");
    assert_eq!(lines.len(), 7002);
    assert_eq!(
        lines[1].split(',').nth(1).unwrap().parse::<f64>().unwrap(),
        x[0]
    );
    app.stop().await;
}

/// The channel `name` of a trace response, as f64.
fn served_channel(trace: &Value, name: &str) -> Vec<f64> {
    trace["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no channel {name}"))["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[tokio::test]
async fn every_served_channel_stored_or_derived_is_the_cores_to_the_bit() {
    let app = spawn_app().await;
    // Sliding mode chatters (its thrusts change every sample); PID is smooth; both drop the
    // derived channels from the store and rebuild them on read.
    let stored_bytes = async || {
        let metrics = app.get("/metrics").await.text().await.unwrap();
        metrics
            .lines()
            .find_map(|l| l.strip_prefix("rovlab_trace_bytes{form=\"stored\"} "))
            .unwrap()
            .parse::<u64>()
            .unwrap()
    };
    for controller in ["mf_hosmc", "pid"] {
        let before = stored_bytes().await;
        let id = app
            .submit(&json!({"preset": "paper", "controller": controller}))
            .await;
        app.wait_until_ended(&id).await;
        let stored = stored_bytes().await - before;
        assert!(stored <= 1_000_000, "{controller}: {stored} bytes stored");
        let scenario =
            rovlab_sim::experiment::presets::preset("paper", Some(controller), None).unwrap();
        let core = rovlab_sim::run(&scenario).unwrap().trace;

        let full = app.get_json(&format!("/v1/runs/{id}/trace")).await;
        let names: Vec<&str> = full["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            names, core.columns,
            "{controller}: all 42 channels, in order"
        );
        for name in &core.columns {
            assert!(
                same_bits(&served_channel(&full, name), core.column(name).unwrap()),
                "{controller} {name}: bit-exact at full resolution"
            );
        }

        // A derived channel alone, in a time window: the same rows of the core's.
        let window = app
            .get_json(&format!(
                "/v1/runs/{id}/trace?channels=thrust_4,error_psi,desired_thrust_2&from=10&to=20"
            ))
            .await;
        for name in ["thrust_4", "error_psi", "desired_thrust_2"] {
            assert!(
                same_bits(
                    &served_channel(&window, name),
                    &core.column(name).unwrap()[1000..=2000]
                ),
                "{controller} {name} in [10, 20] s"
            );
        }

        // Downsampled after derivation: min/max of the full-resolution derived channel.
        let small = app
            .get_json(&format!(
                "/v1/runs/{id}/trace?channels=desired_thrust_1&max_points=100"
            ))
            .await;
        let served = served_channel(&small, "desired_thrust_1");
        let original = core.column("desired_thrust_1").unwrap();
        let fold = |values: &[f64], f: fn(f64, f64) -> f64, start: f64| {
            values.iter().copied().fold(start, f)
        };
        assert_eq!(
            fold(&served, f64::max, f64::MIN),
            fold(original, f64::max, f64::MIN)
        );
        assert_eq!(
            fold(&served, f64::min, f64::MAX),
            fold(original, f64::min, f64::MAX)
        );
    }

    // An unknown channel is named with all 42 known ones, derived ones included.
    let id = app.submit(&paper_pid()).await;
    app.wait_until_ended(&id).await;
    let response = app.get(&format!("/v1/runs/{id}/trace?channels=nope")).await;
    assert_eq!(response.status(), 422);
    let problem = response.text().await.unwrap();
    let known: Vec<&str> = problem
        .split("known: ")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .unwrap_or_else(|| panic!("no list of known channels in {problem}"))
        .split(", ")
        .collect();
    assert_eq!(
        known,
        rovlab_sim::experiment::trace::trace_columns(),
        "{problem}"
    );
    app.stop().await;
}

#[tokio::test]
async fn reading_a_missing_run_is_a_404_naming_it() {
    let app = spawn_app().await;
    for path in [
        "/v1/runs/run_nope",
        "/v1/runs/run_nope/metrics",
        "/v1/runs/run_nope/trace",
        "/v1/runs/run_nope/events",
    ] {
        let response = app.get(path).await;
        assert_eq!(response.status(), 404, "{path}");
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json"
        );
    }
    let response = app
        .http
        .post(app.url("/v1/runs/run_nope/cancel"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 404);
    app.stop().await;
}

#[tokio::test]
async fn metrics_and_trace_of_an_unfinished_run_are_a_conflict() {
    let app = spawn_app_with(|config| config.workers = 1).await;
    let blocker = app.submit(&slow_run()).await;
    let queued = app.submit(&paper_pid()).await;
    assert_problem(
        app.get(&format!("/v1/runs/{queued}/metrics")).await,
        409,
        "id",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{queued}/trace")).await,
        409,
        "id",
    )
    .await;
    app.http
        .post(app.url(&format!("/v1/runs/{blocker}/cancel")))
        .send()
        .await
        .unwrap();
    app.stop().await;
}

#[tokio::test]
async fn a_full_queue_answers_429_with_retry_after() {
    let app = spawn_app_with(|config| {
        config.workers = 1;
        config.max_queue = 2;
    })
    .await;
    let blocker = app.submit(&slow_run()).await;
    app.wait_for(&blocker, Duration::from_secs(20), |run| {
        run["status"] == "running"
    })
    .await;
    app.submit(&paper_pid()).await;
    app.submit(&paper_pid()).await;
    let mut response = app.post_json("/v1/runs", &paper_pid()).await;
    if response.status() == 202 {
        // The worker took one of the two ahead while the blocker runs (a claim made once per run,
        // whenever its query lands): that run is no longer queued, so one more fits, and no more.
        let running = app.get_json("/v1/runs?status=running&page_size=10").await;
        assert_eq!(running["items"].as_array().unwrap().len(), 2, "{running}");
        response = app.post_json("/v1/runs", &paper_pid()).await;
    }
    assert_eq!(response.status(), 429);
    assert!(
        response.headers()["retry-after"]
            .to_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            >= 1
    );
    assert_eq!(
        response.headers()["content-type"],
        "application/problem+json"
    );
    let experiment = app
        .post_json("/v1/experiments", &json!({"preset": "paper"}))
        .await;
    assert_eq!(
        experiment.status(),
        429,
        "a batch that does not fit is refused whole"
    );
    app.http
        .post(app.url(&format!("/v1/runs/{blocker}/cancel")))
        .send()
        .await
        .unwrap();
    app.stop().await;
}

/// Issue 10 item 1: a downsampled trace is made of stored rows (a time with its own values),
/// close to `max_points` of them and never more, the first and last row kept.
#[tokio::test]
async fn a_downsampled_trace_is_made_of_stored_rows_close_to_max_points() {
    let app = spawn_app().await;
    let id = app.submit(&paper_pid()).await;
    app.wait_until_ended(&id).await;
    let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None).unwrap();
    let result = rovlab_sim::run(&scenario).unwrap();
    let (t, z) = (
        result.trace.column("t").unwrap(),
        result.trace.column("z").unwrap(),
    );
    let stored: std::collections::HashSet<(u64, u64)> = t
        .iter()
        .zip(z)
        .map(|(t, z)| (t.to_bits(), z.to_bits()))
        .collect();
    for max_points in [5usize, 500, 1000, 7000] {
        let body = app
            .get_json(&format!(
                "/v1/runs/{id}/trace?channels=t,z&max_points={max_points}"
            ))
            .await;
        let column = |index: usize| -> Vec<f64> {
            body["channels"][index]["values"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect()
        };
        let (served_t, served_z) = (column(0), column(1));
        assert_eq!(served_t.len(), served_z.len());
        let rows = served_t.len();
        assert!(
            rows <= max_points && rows * 10 >= max_points * 9,
            "{rows} rows for max_points={max_points}"
        );
        for (time, value) in served_t.iter().zip(&served_z) {
            assert!(
                stored.contains(&(time.to_bits(), value.to_bits())),
                "max_points={max_points}: ({time}, {value}) is not a stored row"
            );
        }
        assert_eq!(served_t[0], t[0], "max_points={max_points}: first row");
        assert_eq!(served_z[0], z[0], "max_points={max_points}: first row");
        assert_eq!(
            served_t[rows - 1],
            t[t.len() - 1],
            "max_points={max_points}: last row"
        );
        assert!(served_t.windows(2).all(|w| w[0] < w[1]), "in time order");
    }
    app.stop().await;
}
