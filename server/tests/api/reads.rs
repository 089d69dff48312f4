//! Bounded reads and requests (issue 10, items 6, 7, 15 and 16): the trace-point cap, summaries in
//! listings, streamed traces equal to the buffered ones, batches stored as a base and overrides,
//! the stored-byte cap, the per-client quota, and the contract of query and path parameters.

use rovlab_server::api::rest::buffered_trace_body;
use rovlab_server::config::Config;
use rovlab_server::pb;
use rovlab_server::service::{Service, TraceRequest};
use rovlab_server::store::Store;
use serde_json::{Value, json};

use crate::helpers::{assert_problem, paper_pid, spawn_app, spawn_app_with};

/// A paper PID run cut to `duration_s` (without the pickup at 35 s), so it ends quickly.
fn short_pid(duration_s: f64) -> Value {
    json!({"preset": "paper", "controller": "pid",
           "overrides": {"simulation": {"duration_s": duration_s}, "payload_events": []}})
}

#[tokio::test]
async fn a_run_whose_trace_would_be_over_the_point_cap_is_refused_naming_the_field() {
    let app = spawn_app().await;
    // 40 s at 2e-5 s: 2 million rows × every channel, over the default 10 million points.
    let huge = json!({"preset": "paper", "controller": "pid",
        "overrides": {"simulation": {"duration_s": 40.0, "step_s": 2e-5}}});
    let body = assert_problem(
        app.post_json("/v1/runs", &huge).await,
        422,
        "scenario.simulation.trace_decimation",
    )
    .await;
    assert!(body["rule"].as_str().unwrap().contains("points"), "{body}");
    // The same run decimated fits.
    let decimated = json!({"preset": "paper", "controller": "pid",
        "overrides": {"simulation": {"duration_s": 40.0, "step_s": 2e-5, "trace_decimation": 1000}}});
    assert_eq!(app.post_json("/v1/runs", &decimated).await.status(), 202);
    // In a batch, the same rule, saying which run.
    let mut base = crate::helpers::paper_pid_scenario();
    base["simulation"]["duration_s"] = json!(40.0);
    let batch = json!({"base": base,
        "sweep": {"parameters": [{"path": "/simulation/step_s", "values": [0.01, 2e-5]}]}});
    let body = assert_problem(
        app.post_json("/v1/experiments", &batch).await,
        422,
        "scenario.simulation.trace_decimation",
    )
    .await;
    assert!(body["rule"].as_str().unwrap().contains("run 1"), "{body}");
    app.stop().await;
}

#[tokio::test]
async fn listings_answer_summaries_and_the_run_itself_has_the_scenario() {
    let app = spawn_app().await;
    let id = app.submit(&short_pid(1.0)).await;
    let page = app.get_json("/v1/runs").await;
    let listed = &page["items"][0];
    assert_eq!(listed["id"], id.as_str());
    assert!(listed.get("scenario").is_none(), "a summary: {listed}");
    assert!(
        listed["scenario_hash"]
            .as_str()
            .is_some_and(|h| h.len() == 64)
    );
    assert!(app.run(&id).await["scenario"].is_object());
    let mut grpc = app.grpc().await;
    let runs = grpc
        .list_runs(pb::ListRunsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .runs;
    assert_eq!(runs[0].id, id);
    assert!(runs[0].scenario_json.is_empty());
    let run = grpc
        .get_run(pb::GetRunRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert!(run.scenario_json.starts_with('{'));
    app.stop().await;
}

/// The buffered answer to `request`, read through a second service on the app's database.
async fn buffered(
    app: &crate::helpers::TestApp,
    id: &str,
    request: TraceRequest,
    csv: bool,
) -> Vec<u8> {
    let store = Store::open(&app.database, 1).await.unwrap();
    let service = Service::new(store, Config::with_database(&app.database));
    let data = service.trace(id, request).await.unwrap();
    buffered_trace_body(data, csv)
}

#[tokio::test]
async fn a_streamed_trace_is_the_buffered_one_byte_for_byte() {
    let app = spawn_app().await;
    // Long enough for several blocks of the streamed body (1 ms step: 20 001 rows).
    let mut long = short_pid(20.0);
    long["overrides"]["simulation"]["step_s"] = json!(0.001);
    let id = app.submit(&long).await;
    assert_eq!(app.wait_until_ended(&id).await["status"], "done");
    let cases = [
        ("", TraceRequest::default()),
        (
            "&channels=t,z,thrust_2,error_z&from=3.5&to=17.25",
            TraceRequest {
                channels: vec!["t".into(), "z".into(), "thrust_2".into(), "error_z".into()],
                from_s: Some(3.5),
                to_s: Some(17.25),
                max_points: 0,
            },
        ),
    ];
    for (query, request) in cases {
        for csv in [false, true] {
            let format = if csv { "csv" } else { "json" };
            let response = app
                .get(&format!("/v1/runs/{id}/trace?format={format}{query}"))
                .await;
            assert_eq!(response.status(), 200);
            let streamed = response.bytes().await.unwrap().to_vec();
            let expected = buffered(&app, &id, request.clone(), csv).await;
            assert!(expected.len() > 100_000 || !query.is_empty());
            assert!(
                streamed == expected,
                "{format}{query}: streamed {} bytes, buffered {}",
                streamed.len(),
                expected.len()
            );
        }
    }
    // gRPC: the chunks joined are the buffered channels.
    let mut grpc = app.grpc().await;
    let mut stream = grpc
        .get_trace(pb::GetTraceRequest {
            id: id.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut joined: Vec<Vec<f64>> = Vec::new();
    let mut chunks = 0;
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.offset as usize, joined.first().map_or(0, Vec::len));
        joined.resize(chunk.channels.len(), Vec::new());
        for (all, channel) in joined.iter_mut().zip(chunk.channels) {
            all.extend(channel.values);
        }
        chunks += 1;
    }
    assert!(chunks > 1, "a long trace comes in several chunks");
    let store = Store::open(&app.database, 1).await.unwrap();
    let service = Service::new(store, Config::with_database(&app.database));
    let data = service.trace(&id, TraceRequest::default()).await.unwrap();
    for ((_, expected), got) in data.channels.iter().zip(&joined) {
        assert_eq!(
            expected.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn the_window_end_is_inclusive_of_a_sample_at_k_times_step() {
    let app = spawn_app().await;
    let id = app.submit(&paper_pid()).await;
    assert_eq!(app.wait_until_ended(&id).await["status"], "done");
    // The sample at 35.05 s is stored as 3505 × 0.01 = 35.050000000000004.
    let trace = app
        .get_json(&format!("/v1/runs/{id}/trace?channels=t&from=35&to=35.05"))
        .await;
    let t: Vec<f64> = trace["channels"][0]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(t.len(), 6, "35.00 to 35.05 inclusive: {t:?}");
    assert!((t[5] - 35.05).abs() < 1e-9);
    // And the start: from = 0.29 includes 29 × 0.01 (0.29000000000000004).
    let trace = app
        .get_json(&format!("/v1/runs/{id}/trace?channels=t&from=0.29&to=0.3"))
        .await;
    assert_eq!(trace["selected_rows"], 2, "{trace}");
    app.stop().await;
}

#[tokio::test]
async fn a_sweep_stores_its_base_once_and_each_run_as_its_override() {
    let app = spawn_app().await;
    let mut base = crate::helpers::paper_pid_scenario();
    base["simulation"]["duration_s"] = json!(1.0);
    base["payload_events"] = json!([]);
    let values: Vec<f64> = (0..20).map(|i| 1.0 + f64::from(i)).collect();
    let request = json!({"base": base, "sweep": {"parameters": [
        {"path": "/stability/max_position_error_m", "values": values}]}});
    let response = app.post_json("/v1/experiments", &request).await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let experiment = submitted["id"].as_str().unwrap();
    let base_bytes = app
        .sql_count(
            "SELECT LENGTH(base_scenario_json) FROM experiments WHERE id = ?",
            experiment,
        )
        .await;
    let run_bytes = app
        .sql_count(
            "SELECT SUM(LENGTH(scenario_json) + LENGTH(scenario_patch_json)) FROM runs WHERE experiment_id = ?",
            experiment,
        )
        .await;
    assert!(
        base_bytes > 2000,
        "the base is the whole scenario: {base_bytes}"
    );
    // Per run: `[["/stability/max_position_error_m",7.0]]`, not the base.
    assert!(run_bytes / 20 < 60, "{run_bytes} bytes for 20 runs");
    // Each run reads back (and runs) with its own value in place and its own hash.
    let ids: Vec<&str> = submitted["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let last = app.run(ids[19]).await;
    assert_eq!(last["scenario"]["stability"]["max_position_error_m"], 20.0);
    let resubmitted = app.submit(&json!({"scenario": last["scenario"]})).await;
    assert_eq!(
        app.run(&resubmitted).await["scenario_hash"],
        last["scenario_hash"]
    );
    assert_eq!(app.wait_until_ended(ids[19]).await["status"], "done");
    assert_ne!(
        app.run(ids[0]).await["scenario_hash"],
        last["scenario_hash"]
    );
    app.stop().await;
}

#[tokio::test]
async fn a_request_over_the_stored_byte_cap_is_refused_naming_the_field() {
    let app = spawn_app_with(|config| config.max_request_stored_bytes = 2048).await;
    let runs = json!({"preset": "paper", "controller": "pid",
        "runs": [{"overrides": {}}, {"overrides": {"stability": {"max_tilt_rad": 1.0}}}]});
    assert_problem(
        app.post_json("/v1/experiments", &runs).await,
        422,
        "runs[0]",
    )
    .await;
    assert_problem(
        app.post_json("/v1/runs", &paper_pid()).await,
        422,
        "scenario",
    )
    .await;
    app.stop().await;
}

#[tokio::test]
async fn a_client_over_its_quota_of_queued_runs_gets_429_with_retry_after() {
    let app = spawn_app_with(|config| config.max_queued_runs_per_client = 2).await;
    let suite = json!({"preset": "paper"});
    let response = app.post_json("/v1/experiments", &suite).await;
    let retry_after = response
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_string());
    let body = assert_problem_status(response, 429).await;
    assert_eq!(body["type"], "/problems/client-quota", "{body}");
    assert!(retry_after.is_some_and(|s| s.parse::<u64>().unwrap() >= 1));
    // Within the quota, accepted.
    assert_eq!(
        app.post_json("/v1/runs", &short_pid(1.0)).await.status(),
        202
    );
    app.stop().await;
}

async fn assert_problem_status(response: reqwest::Response, status: u16) -> Value {
    assert_eq!(response.status().as_u16(), status);
    assert_eq!(
        response.headers()["content-type"],
        "application/problem+json"
    );
    response.json().await.unwrap()
}

#[tokio::test]
async fn unknown_query_parameters_are_refused_naming_them_on_every_route() {
    let app = spawn_app().await;
    let id = app.submit(&short_pid(1.0)).await;
    for path in [
        "/v1/runs?name=pid".to_string(),
        format!("/v1/runs/{id}?name=pid"),
        format!("/v1/runs/{id}/trace?channel=t&name=pid"),
        "/v1/experiments?name=pid".to_string(),
        "/healthz?name=pid".to_string(),
        format!("/v1/runs/{id}/figures/error.svg?name=pid"),
    ] {
        let body = assert_problem_status(app.get(&path).await, 400).await;
        let field = body["field"].as_str().unwrap();
        assert!(field == "name" || field == "channel", "{path}: {body}");
    }
    // Documented parameters still pass, the dashboard's figure cache-buster `v` among them.
    assert_eq!(
        app.get("/v1/runs?status=queued&page_size=3").await.status(),
        200
    );
    app.wait_until_ended(&id).await;
    let figure = app
        .get(&format!("/v1/runs/{id}/figures/error.svg?width=600&v=3"))
        .await;
    assert_eq!(figure.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn page_size_zero_is_refused_and_one_to_500_accepted() {
    let app = spawn_app().await;
    for path in ["/v1/runs", "/v1/experiments"] {
        assert_problem(
            app.get(&format!("{path}?page_size=0")).await,
            422,
            "page_size",
        )
        .await;
        assert_problem(
            app.get(&format!("{path}?page_size=501")).await,
            422,
            "page_size",
        )
        .await;
        assert_eq!(app.get(&format!("{path}?page_size=1")).await.status(), 200);
    }
    app.stop().await;
}

#[tokio::test]
async fn an_undecodable_path_parameter_is_a_problem_naming_it() {
    let app = spawn_app().await;
    for path in ["/v1/runs/%FF", "/v1/runs/%FF/trace", "/v1/experiments/%FF"] {
        assert_problem(app.get(path).await, 400, "id").await;
    }
    app.stop().await;
}

#[tokio::test]
async fn idempotency_key_is_honoured_on_experiments_with_one_name_in_errors() {
    let app = spawn_app().await;
    let post = |body: Value, key: &'static [u8]| {
        app.http
            .post(app.url("/v1/experiments"))
            .header(
                "Idempotency-Key",
                reqwest::header::HeaderValue::from_bytes(key).unwrap(),
            )
            .json(&body)
            .send()
    };
    let suite = json!({"preset": "paper", "name": "once"});
    let first = post(suite.clone(), b"suite-1").await.unwrap();
    assert_eq!(first.status(), 202);
    let first: Value = first.json().await.unwrap();
    let second = post(suite.clone(), b"suite-1").await.unwrap();
    assert_eq!(second.status(), 202);
    assert_eq!(second.headers()["idempotent-replayed"], "true");
    let second: Value = second.json().await.unwrap();
    assert_eq!(first, second, "the same experiment and runs");
    let page = app.get_json("/v1/experiments").await;
    assert_eq!(page["items"].as_array().unwrap().len(), 1);
    let other = json!({"preset": "paper", "name": "other"});
    assert_problem(
        post(other, b"suite-1").await.unwrap(),
        409,
        "idempotency_key",
    )
    .await;
    // The header that is not ASCII is named the same way, on both routes.
    assert_problem(
        post(suite, b"\xffkey").await.unwrap(),
        422,
        "idempotency_key",
    )
    .await;
    let run = app
        .http
        .post(app.url("/v1/runs"))
        .header(
            "Idempotency-Key",
            reqwest::header::HeaderValue::from_bytes(b"\xffkey").unwrap(),
        )
        .json(&paper_pid())
        .send()
        .await
        .unwrap();
    assert_problem(run, 422, "idempotency_key").await;
    app.stop().await;
}

#[tokio::test]
async fn grpc_honours_the_idempotency_key_of_an_experiment_and_pages_of_zero_mean_the_default() {
    let app = spawn_app().await;
    let mut grpc = app.grpc().await;
    let request = pb::SubmitExperimentRequest {
        preset: "paper".into(),
        idempotency_key: "grpc-suite".into(),
        ..Default::default()
    };
    let first = grpc
        .submit_experiment(request.clone())
        .await
        .unwrap()
        .into_inner();
    let second = grpc.submit_experiment(request).await.unwrap().into_inner();
    assert_eq!(first, second);
    let listed = grpc
        .list_experiments(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.experiments.len(), 1);
    app.stop().await;
}
