//! Trace retention (issue 14): `"trace": "full" | {"decimate": k} | "none"` per run and per
//! experiment, Monte Carlo's default of a few traces per column, the answers of trace routes on
//! a run without one, and validation.

use serde_json::{Value, json};

use crate::helpers::{assert_invalid_argument, assert_problem, pb_submit_paper, spawn_app};

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn channel(trace: &Value, name: &str) -> Vec<f64> {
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

#[tokio::test]
async fn a_decimated_trace_is_every_kth_row_of_the_cores_to_the_bit() {
    let app = spawn_app().await;
    let id = app
        .submit(&json!({"preset": "paper", "controller": "pid", "trace": {"decimate": 10}}))
        .await;
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["trace"], json!({"decimate": 10}), "stored with the run");
    let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None).unwrap();
    let core = rovlab_sim::run(&scenario).unwrap();
    let trace = app.get_json(&format!("/v1/runs/{id}/trace")).await;
    // Stored channels and derived ones (rebuilt on read from the kept rows) alike.
    for name in &core.trace.columns {
        let every_tenth: Vec<f64> = core
            .trace
            .column(name)
            .unwrap()
            .iter()
            .step_by(10)
            .copied()
            .collect();
        assert!(
            same_bits(&channel(&trace, name), &every_tenth),
            "{name}: rows 0, 10, 20, ... bit for bit"
        );
    }
    // Metrics come from the whole simulation, not from the kept rows.
    let metrics = app.get_json(&format!("/v1/runs/{id}/metrics")).await;
    let rmse_z = core.metrics.values["rmse_z"];
    assert_eq!(
        metrics["values"]["rmse_z"].as_f64().map(f64::to_bits),
        Some(rmse_z.to_bits())
    );
    // A time window still selects by the stored times.
    let window = app
        .get_json(&format!("/v1/runs/{id}/trace?channels=t&from=10&to=20"))
        .await;
    let t = channel(&window, "t");
    assert_eq!(t.len(), 101, "10.0, 10.1, ..., 20.0");
    assert!((t[0] - 10.0).abs() < 1e-9 && (t[100] - 20.0).abs() < 1e-9);
}

#[tokio::test]
async fn a_run_without_a_trace_keeps_its_metrics_and_its_trace_routes_say_why() {
    let app = spawn_app().await;
    let id = app
        .submit(&json!({"preset": "paper", "controller": "pid", "trace": "none"}))
        .await;
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    assert_eq!(run["trace"], "none");
    let metrics = app.get_json(&format!("/v1/runs/{id}/metrics")).await;
    assert!(metrics["values"]["rmse_z"].as_f64().is_some(), "{metrics}");
    assert_eq!(
        app.sql_count("SELECT COUNT(*) FROM trace_chunks WHERE run_id = ?", &id)
            .await,
        0
    );
    let problem = assert_problem(app.get(&format!("/v1/runs/{id}/trace")).await, 409, "id").await;
    assert!(
        problem["rule"].as_str().unwrap().contains("\"none\""),
        "{problem}"
    );
    let figure = app
        .get(&format!("/v1/runs/{id}/figures/displacement.svg"))
        .await;
    assert!(
        figure.status().is_client_error(),
        "a figure of a run without a trace is refused, not a 5xx: {}",
        figure.status()
    );
    // gRPC: the same answer, not INTERNAL.
    let mut grpc = app.grpc().await;
    let status = grpc
        .get_trace(rovlab_server::pb::GetTraceRequest {
            id: id.clone(),
            ..Default::default()
        })
        .await
        .expect_err("refused");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition, "{status:?}");
}

#[tokio::test]
async fn retention_is_validated_naming_the_field() {
    let app = spawn_app().await;
    for bad in [
        json!("some"),
        json!({"decimate": 0}),
        json!({"decimate": 1.5}),
        json!({"decimate": 100000}),
        json!({"every": 2}),
        json!(true),
    ] {
        let run = json!({"preset": "paper", "controller": "pid", "trace": bad});
        let problem = assert_problem(app.post_json("/v1/runs", &run).await, 422, "trace").await;
        assert!(
            problem["rule"]
                .as_str()
                .unwrap()
                .contains("\"full\", \"none\""),
            "{problem}"
        );
        let experiment = json!({"preset": "paper", "trace": bad});
        assert_problem(
            app.post_json("/v1/experiments", &experiment).await,
            422,
            "trace",
        )
        .await;
    }
    let mut grpc = app.grpc().await;
    let mut request = pb_submit_paper("pid");
    request.trace_json = r#"{"decimate": -3}"#.into();
    assert_invalid_argument(grpc.submit_run(request).await, "trace_json");
    let mut request = pb_submit_paper("pid");
    request.trace_json = r#""none""#.into();
    let id = grpc.submit_run(request).await.unwrap().into_inner().id;
    assert_eq!(app.run(&id).await["trace"], "none");
}

#[tokio::test]
async fn an_experiments_retention_reaches_its_runs_and_monte_carlo_keeps_five_traces_per_column() {
    let app = spawn_app().await;
    let short = json!({"simulation": {"duration_s": 40.0}});
    let body = json!({
        "preset": "paper", "controller": "pid",
        "runs": [{"label": "a", "overrides": short}, {"label": "b", "overrides": short}],
        "trace": {"decimate": 4}
    });
    let response = app.post_json("/v1/experiments", &body).await;
    assert_eq!(response.status(), 202, "{}", response.text().await.unwrap());
    let submitted: Value = response.json().await.unwrap();
    for id in submitted["run_ids"].as_array().unwrap() {
        let run = app.run(id.as_str().unwrap()).await;
        assert_eq!(run["trace"], json!({"decimate": 4}), "{run}");
    }

    let monte_carlo = json!({
        "preset": "paper", "controller": "pid",
        "runs": [{"label": "PID", "overrides": short}],
        "monte_carlo": {"runs": 7, "seed": 3, "vary": [
            {"path": "/vehicle/mass_kg", "distribution": "uniform", "low": 97.5, "high": 99.5}
        ]}
    });
    let response = app.post_json("/v1/experiments", &monte_carlo).await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let mut retained = Vec::new();
    for id in submitted["run_ids"].as_array().unwrap() {
        retained.push(app.run(id.as_str().unwrap()).await["trace"].clone());
    }
    let expected: Vec<Value> = (0..7)
        .map(|i| if i < 5 { json!("full") } else { json!("none") })
        .collect();
    assert_eq!(retained, expected, "the first 5 samples keep their traces");
}
