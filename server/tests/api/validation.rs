//! Bad input of each kind gets a 4xx (REST) or INVALID_ARGUMENT (gRPC) naming the field, never 5xx.

use serde_json::{Value, json};

use rovlab_server::pb;

use crate::helpers::{
    assert_invalid_argument, assert_problem, paper_pid_scenario, spawn_app, spawn_app_with,
};

/// The paper PID scenario with `patch` applied (RFC 7396).
fn scenario_with(patch: Value) -> Value {
    let mut scenario = paper_pid_scenario();
    rovlab_sim::experiment::scenario::merge_patch(&mut scenario, &patch);
    scenario
}

fn mpc_scenario() -> Value {
    rovlab_sim::experiment::presets::preset("paper", Some("mpc"), None)
        .unwrap()
        .to_value()
}

fn with_mpc(patch: Value) -> Value {
    let mut scenario = mpc_scenario();
    rovlab_sim::experiment::scenario::merge_patch(&mut scenario, &patch);
    scenario
}

#[tokio::test]
async fn malformed_json_is_a_400_naming_the_body() {
    let app = spawn_app().await;
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .header("content-type", "application/json")
        .body("{\"preset\": ")
        .send()
        .await
        .unwrap();
    assert_problem(response, 400, "body").await;
    let response = app
        .http
        .post(app.url("/v1/experiments"))
        .body("not json")
        .send()
        .await
        .unwrap();
    assert_problem(response, 400, "body").await;
    app.stop().await;
}

#[tokio::test]
async fn an_oversized_body_is_a_413_naming_the_body() {
    let app = spawn_app_with(|config| config.max_body_bytes = 64 * 1024).await;
    let padding = "x".repeat(100 * 1024);
    let response = app
        .post_json("/v1/runs", &json!({"preset": "paper", "name": padding}))
        .await;
    assert_problem(response, 413, "body").await;
    let mut grpc = app.grpc().await;
    let result = grpc
        .submit_run(pb::SubmitRunRequest {
            scenario_json: format!("{{\"pad\": \"{padding}\"}}"),
            ..Default::default()
        })
        .await;
    assert_invalid_argument(result, "scenario_json");
    app.stop().await;
}

#[tokio::test]
async fn every_kind_of_bad_scenario_names_its_field() {
    let app = spawn_app().await;
    let too_many_waypoints: Vec<Value> = (0..1001)
        .map(|i| json!({"time_s": i as f64 * 0.05, "position": [0.0, 0.0, 0.0, 0.0], "stop": true}))
        .collect();
    let cases: Vec<(&str, Value, &str)> = vec![
        (
            "wrong type",
            scenario_with(json!({"simulation": {"step_s": "fast"}})),
            "scenario.simulation.step_s",
        ),
        (
            "zero dt",
            scenario_with(json!({"simulation": {"step_s": 0.0}})),
            "scenario.simulation.step_s",
        ),
        (
            "negative dt",
            scenario_with(json!({"simulation": {"step_s": -0.01}})),
            "scenario.simulation.step_s",
        ),
        (
            "duration over its cap",
            scenario_with(json!({"simulation": {"duration_s": 1e6}})),
            "scenario.simulation.duration_s",
        ),
        (
            "negative duration",
            scenario_with(json!({"simulation": {"duration_s": -5.0}})),
            "scenario.simulation.duration_s",
        ),
        (
            "unknown field",
            scenario_with(json!({"simulation": {"warp": 9}})),
            "scenario.simulation",
        ),
        (
            "unknown controller type",
            scenario_with(json!({"controller": {"type": "lqr"}})),
            "scenario.controller",
        ),
        (
            "too many waypoints",
            scenario_with(json!({"trajectory": {"waypoints": too_many_waypoints}})),
            "scenario.trajectory.waypoints",
        ),
    ];
    for (case, scenario, field) in cases {
        let body = serde_json::to_vec(&scenario).unwrap();
        let response = app
            .http
            .post(app.url("/v1/runs"))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let status = response.status().as_u16();
        let problem: Value = response.json().await.unwrap_or(Value::Null);
        assert!(
            (400..500).contains(&status),
            "{case}: status {status}, {problem}"
        );
        let got = problem["field"].as_str().unwrap_or_default();
        assert!(
            got.starts_with(field),
            "{case}: field {got:?} should start with {field:?}: {problem}"
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn nan_and_infinite_numbers_in_an_override_are_rejected_by_name() {
    let app = spawn_app().await;
    // JSON has no NaN literal; the nearest a client can send is a string or an out-of-range number.
    let response = app
        .post_json(
            "/v1/runs",
            &json!({"preset": "paper", "overrides": {"simulation": {"step_s": "NaN"}}}),
        )
        .await;
    assert_problem(response, 422, "scenario.simulation.step_s").await;
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .body(r#"{"preset": "paper", "overrides": {"controller": {"kp": [1e400, 1, 1, 1]}}}"#)
        .send()
        .await
        .unwrap();
    assert_problem(response, 400, "body").await;
    app.stop().await;
}

#[tokio::test]
async fn mpc_horizons_are_checked_control_within_prediction_and_under_the_cap() {
    let app = spawn_app().await;
    let p = mpc_scenario()["controller"]["prediction_horizon"]
        .as_u64()
        .expect("an MPC prediction horizon");
    let response = app
        .post_json(
            "/v1/runs",
            &with_mpc(json!({"controller": {"control_horizon": p + 1}})),
        )
        .await;
    let problem = assert_problem(response, 422, "scenario.controller.control_horizon").await;
    assert!(
        problem["rule"]
            .as_str()
            .unwrap()
            .contains("prediction_horizon"),
        "{problem}"
    );

    let response = app
        .post_json(
            "/v1/runs",
            &with_mpc(json!({"controller": {"prediction_horizon": 1_000_000}})),
        )
        .await;
    assert_problem(response, 422, "scenario.controller.prediction_horizon").await;
    let raw = r#"{"preset": "paper", "controller": "mpc", "overrides": {"simulation": {"duration_s": 1e999}}}"#;
    assert_problem(
        app.http
            .post(app.url("/v1/runs"))
            .body(raw)
            .send()
            .await
            .unwrap(),
        400,
        "body",
    )
    .await;
    app.stop().await;
}

#[tokio::test]
async fn unknown_presets_controllers_and_variants_are_named() {
    let app = spawn_app().await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "moon"})).await,
        422,
        "preset",
    )
    .await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "paper", "controller": "lqr"}))
            .await,
        422,
        "controller",
    )
    .await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "paper", "variant": "dream"}))
            .await,
        422,
        "variant",
    )
    .await;
    assert_problem(
        app.post_json("/v1/experiments", &json!({"preset": "moon"}))
            .await,
        422,
        "preset",
    )
    .await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "paper", "tags": [1]}))
            .await,
        422,
        "tags[0]",
    )
    .await;
    assert_problem(
        app.post_json(
            "/v1/runs",
            &json!({"preset": "paper", "tags": ["no spaces"]}),
        )
        .await,
        422,
        "tags[0]",
    )
    .await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "paper", "colour": "red"}))
            .await,
        422,
        "colour",
    )
    .await;
    assert_problem(app.post_json("/v1/runs", &json!({})).await, 422, "scenario").await;
    assert_problem(
        app.post_json("/v1/runs", &json!({"preset": "paper", "overrides": [1]}))
            .await,
        422,
        "overrides",
    )
    .await;

    let mut grpc = app.grpc().await;
    assert_invalid_argument(
        grpc.submit_run(pb::SubmitRunRequest {
            preset: "moon".into(),
            ..Default::default()
        })
        .await,
        "preset",
    );
    assert_invalid_argument(
        grpc.submit_run(pb::SubmitRunRequest {
            preset: "paper".into(),
            controller: "lqr".into(),
            ..Default::default()
        })
        .await,
        "controller",
    );
    assert_invalid_argument(
        grpc.submit_run(pb::SubmitRunRequest {
            scenario_json: "{\"a\":".into(),
            ..Default::default()
        })
        .await,
        "scenario_json",
    );
    let zero_dt =
        serde_json::to_string(&scenario_with(json!({"simulation": {"step_s": 0.0}}))).unwrap();
    assert_invalid_argument(
        grpc.submit_run(pb::SubmitRunRequest {
            scenario_json: zero_dt,
            ..Default::default()
        })
        .await,
        "scenario_json.simulation.step_s",
    );
    assert_invalid_argument(
        grpc.submit_experiment(pb::SubmitExperimentRequest {
            preset: "moon".into(),
            ..Default::default()
        })
        .await,
        "preset",
    );
    assert_invalid_argument(
        grpc.submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            controller: "pid".into(),
            sweep_json: r#"{"parameters": [{"path": "/nowhere", "values": [1]}]}"#.into(),
            ..Default::default()
        })
        .await,
        "sweep.parameters[0].path",
    );
    app.stop().await;
}

#[tokio::test]
async fn bad_query_parameters_are_named() {
    let app = spawn_app().await;
    assert_problem(app.get("/v1/runs?status=sleeping").await, 422, "status").await;
    assert_problem(app.get("/v1/runs?page_size=lots").await, 422, "page_size").await;
    assert_problem(app.get("/v1/runs?page_size=100000").await, 422, "page_size").await;
    assert_problem(
        app.get("/v1/runs?page_token=garbage").await,
        422,
        "page_token",
    )
    .await;
    assert_problem(
        app.get("/v1/experiments?page_token=zz").await,
        422,
        "page_token",
    )
    .await;
    assert_problem(app.get("/v1/compare").await, 422, "runs").await;
    assert_problem(app.get("/v1/compare?runs=run_nope").await, 422, "runs[0]").await;

    let id = app.submit(&crate::helpers::paper_pid()).await;
    app.wait_until_ended(&id).await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?channels=warp")).await,
        422,
        "channels",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?from=soon")).await,
        422,
        "from",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?from=5&to=1")).await,
        422,
        "from",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?max_points=1")).await,
        422,
        "max_points",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?max_points=-3")).await,
        422,
        "max_points",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/runs/{id}/trace?format=xml")).await,
        422,
        "format",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/compare?runs={id}&units=furlongs"))
            .await,
        422,
        "units",
    )
    .await;
    assert_problem(
        app.get(&format!("/v1/compare?runs={id}&format=pdf")).await,
        422,
        "format",
    )
    .await;

    let mut grpc = app.grpc().await;
    assert_invalid_argument(
        grpc.list_runs(pb::ListRunsRequest {
            status: "sleeping".into(),
            ..Default::default()
        })
        .await,
        "status",
    );
    assert_invalid_argument(
        grpc.get_trace(pb::GetTraceRequest {
            id: id.clone(),
            channels: vec!["warp".into()],
            ..Default::default()
        })
        .await,
        "channels",
    );
    assert_invalid_argument(
        grpc.get_comparison(pb::GetComparisonRequest::default())
            .await,
        "run_ids",
    );
    app.stop().await;
}

#[tokio::test]
async fn an_error_inside_the_controller_names_the_field_not_the_controller() {
    let app = spawn_app().await;
    for (patch, field) in [
        (
            json!({"controller": {"kp": "lots"}}),
            "scenario.controller.kp",
        ),
        (
            json!({"controller": {"kp": [1.0, 2.0, 3.0]}}),
            "scenario.controller.kp",
        ),
    ] {
        let response = app
            .post_json("/v1/runs", &json!({"scenario": scenario_with(patch)}))
            .await;
        assert_problem(response, 422, field).await;
    }
    let mut grpc = app.grpc().await;
    let result = grpc
        .submit_run(pb::SubmitRunRequest {
            scenario_json: scenario_with(json!({"controller": {"kp": "lots"}})).to_string(),
            ..Default::default()
        })
        .await;
    assert_invalid_argument(result, "scenario_json.controller.kp");
    app.stop().await;
}
