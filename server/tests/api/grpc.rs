//! Every RPC through tonic's generated client, plus health and reflection.

use std::time::Duration;

use futures::StreamExt;
use tonic::Code;

use rovlab_server::pb;

use crate::helpers::{pb_submit_paper, spawn_app, spawn_app_with};

#[tokio::test]
async fn every_rpc_answers_over_the_shared_port() {
    let app = spawn_app().await;
    let mut grpc = app.grpc().await;

    let id = grpc
        .submit_run(pb_submit_paper("pid"))
        .await
        .unwrap()
        .into_inner()
        .id;
    let mut events = grpc
        .watch_run(pb::WatchRunRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut last = None;
    while let Some(event) = tokio::time::timeout(Duration::from_secs(60), events.next())
        .await
        .expect("events")
    {
        last = Some(event.unwrap());
    }
    let last = last.expect("at least one event");
    assert_eq!(last.status, pb::RunStatus::Done as i32);
    assert_eq!(last.outcome, pb::RunOutcome::Completed as i32);
    assert_eq!(last.progress, 1.0);

    let run = grpc
        .get_run(pb::GetRunRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(run.status, pb::RunStatus::Done as i32);
    assert_eq!(run.controller, "PID");
    assert_eq!(run.attempts, 1);
    let scenario: serde_json::Value = serde_json::from_str(&run.scenario_json).unwrap();
    assert_eq!(scenario, crate::helpers::paper_pid_scenario());

    // Resubmitting the stored scenario as is works over gRPC too.
    let again = grpc
        .submit_run(pb::SubmitRunRequest {
            scenario_json: run.scenario_json.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(again.id, id);

    let listed = grpc
        .list_runs(pb::ListRunsRequest {
            page_size: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.runs.len(), 1);
    assert_eq!(listed.runs[0].id, again.id, "newest first");
    let rest = grpc
        .list_runs(pb::ListRunsRequest {
            page_size: 1,
            page_token: listed.next_page_token,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rest.runs[0].id, id);
    assert!(rest.next_page_token.is_empty());

    let metrics = grpc
        .get_metrics(pb::GetMetricsRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert!(metrics.values["rmse_x"].is_finite());
    assert!(metrics.paper_units.contains_key("rms_thrust_1"));

    let mut chunks = grpc
        .get_trace(pb::GetTraceRequest {
            id: id.clone(),
            channels: vec![],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut rows = 0;
    let mut count = 0;
    while let Some(chunk) = chunks.next().await {
        let chunk = chunk.unwrap();
        assert_eq!(chunk.offset as usize, rows);
        assert!(
            prost::Message::encoded_len(&chunk) < 1 << 20,
            "chunks stay under 1 MB"
        );
        rows += chunk.channels[0].values.len();
        count += 1;
    }
    assert_eq!(rows, 7001);
    assert!(count > 1, "the full trace is split into several chunks");
    let window = grpc
        .get_trace(pb::GetTraceRequest {
            id: id.clone(),
            channels: vec!["t".into()],
            from_s: Some(1.0),
            to_s: Some(2.0),
            max_points: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .next()
        .await
        .unwrap()
        .unwrap();
    assert_eq!(window.channels[0].values.len(), 101);

    let experiment = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(experiment.run_ids.len(), 5);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    let finished = loop {
        let current = grpc
            .get_experiment(pb::GetExperimentRequest {
                id: experiment.id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if current.status == "done" {
            break current;
        }
        assert!(tokio::time::Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(finished.runs.len(), 5);
    let listed = grpc
        .list_experiments(pb::ListExperimentsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.experiments[0].id, experiment.id);

    let table = grpc
        .get_comparison(pb::GetComparisonRequest {
            experiment_id: experiment.id.clone(),
            units: "paper".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        table.columns,
        ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]
    );
    assert_eq!(table.rows[1].metric, "rmse_x");
    assert!(table.rows[1].values.iter().all(|v| v.is_finite()));
    assert!(table.markdown.contains("RMSE x"));
    assert_eq!(table.status, "complete");
    assert!(table.unfinished_run_ids.is_empty());
    let pair = grpc
        .get_comparison(pb::GetComparisonRequest {
            run_ids: vec![id.clone(), again.id.clone()],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    // Two unnamed PID runs: told apart, not `PID | PID`.
    assert_eq!(pair.columns, ["PID", "PID #2"]);

    let blocker = grpc
        .submit_run(pb_submit_paper("pid"))
        .await
        .unwrap()
        .into_inner()
        .id;
    let cancelled = grpc.cancel_run(pb::CancelRunRequest { id: blocker }).await;
    // Queued or already running or even done: the answer is the run, or a conflict if it finished.
    match cancelled {
        Ok(run) => assert!(run.into_inner().status != pb::RunStatus::Unspecified as i32),
        Err(status) => assert_eq!(status.code(), Code::FailedPrecondition),
    }
    app.stop().await;
}

#[tokio::test]
async fn missing_runs_and_experiments_are_not_found() {
    let app = spawn_app().await;
    let mut grpc = app.grpc().await;
    let id = || "run_nope".to_string();
    assert_eq!(
        grpc.get_run(pb::GetRunRequest { id: id() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.cancel_run(pb::CancelRunRequest { id: id() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.watch_run(pb::WatchRunRequest { id: id() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.get_metrics(pb::GetMetricsRequest { id: id() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.get_trace(pb::GetTraceRequest {
            id: id(),
            ..Default::default()
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.get_experiment(pb::GetExperimentRequest {
            id: "exp_nope".into()
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.get_comparison(pb::GetComparisonRequest {
            experiment_id: "exp_nope".into(),
            ..Default::default()
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    app.stop().await;
}

#[tokio::test]
async fn a_full_queue_is_resource_exhausted() {
    let app = spawn_app_with(|config| {
        config.workers = 1;
        config.max_queue = 1;
    })
    .await;
    let mut grpc = app.grpc().await;
    let blocker = app.submit(&crate::helpers::slow_run()).await;
    app.wait_for(&blocker, Duration::from_secs(20), |run| {
        run["status"] == "running"
    })
    .await;
    grpc.submit_run(pb_submit_paper("pid")).await.unwrap();
    let status = grpc.submit_run(pb_submit_paper("pid")).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.metadata().get("retry-after").is_some());
    grpc.cancel_run(pb::CancelRunRequest { id: blocker })
        .await
        .unwrap();
    app.stop().await;
}

#[tokio::test]
async fn health_and_reflection_list_the_service() {
    let app = spawn_app().await;
    let channel = tonic::transport::Channel::from_shared(app.base.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();

    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let answer = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "rovlab.v1.Experiments".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        answer.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel);
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection
        .server_reflection_info(futures::stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("{answer:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"rovlab.v1.Experiments".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    assert!(names.contains(&"rovlab.v1.Cosim".to_string()), "{names:?}");
    app.stop().await;
}

#[tokio::test]
async fn grpc_can_also_listen_on_its_own_port() {
    let app =
        spawn_app_with(|config| config.grpc_listen = Some("127.0.0.1:0".parse().unwrap())).await;
    let grpc_address = app.grpc_address.expect("a gRPC address");
    assert_ne!(grpc_address, app.address);
    let mut client =
        pb::experiments_client::ExperimentsClient::connect(format!("http://{grpc_address}"))
            .await
            .unwrap();
    let id = client
        .submit_run(pb_submit_paper("pid"))
        .await
        .unwrap()
        .into_inner()
        .id;
    assert_eq!(
        app.run(&id).await["id"],
        id.as_str(),
        "the same service behind both ports"
    );
    app.stop().await;
}

/// GetComparison of an experiment whose runs have not all ended says it is incomplete.
#[tokio::test]
async fn the_comparison_of_an_unfinished_experiment_is_incomplete() {
    let app = spawn_app_with(|config| config.workers = 1).await;
    let mut grpc = app.grpc().await;
    let slow = crate::helpers::slow_run();
    let runs = serde_json::json!([
        {"label": "first", "overrides": slow["overrides"]},
        {"label": "second", "overrides": slow["overrides"]}
    ]);
    let submitted = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            controller: "pid".into(),
            runs_json: runs.to_string(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let table = grpc
        .get_comparison(pb::GetComparisonRequest {
            experiment_id: submitted.id.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(table.status, "incomplete");
    assert!(table.unfinished_run_ids.contains(&submitted.run_ids[1]));
    assert!(
        table.markdown.contains("_Incomplete: "),
        "{}",
        table.markdown
    );
    assert_eq!(table.columns, ["first (PID)", "second (PID)"]);
    app.stop().await;
}

/// The REST preset form `{"preset": "paper", "vehicle": "bluerov2_heavy"}` over gRPC: the
/// `vehicle` field of SubmitRunRequest and SubmitExperimentRequest.
#[tokio::test]
async fn a_preset_run_on_the_heavy_is_submitted_with_its_vehicle() {
    let app = spawn_app().await;
    let mut grpc = app.grpc().await;
    let id = grpc
        .submit_run(pb::SubmitRunRequest {
            vehicle: "bluerov2_heavy".into(),
            ..pb_submit_paper("mpc")
        })
        .await
        .unwrap()
        .into_inner()
        .id;
    let run = grpc
        .get_run(pb::GetRunRequest { id })
        .await
        .unwrap()
        .into_inner();
    let scenario: serde_json::Value = serde_json::from_str(&run.scenario_json).unwrap();
    let expected = rovlab_sim::experiment::presets::preset_on(
        "paper",
        Some("mpc"),
        None,
        Some("bluerov2_heavy"),
    )
    .unwrap()
    .to_value();
    assert_eq!(scenario, expected);
    assert_eq!(scenario["control"]["dofs"], "all");
    assert_eq!(run.controller, "MPC");

    let unknown = grpc
        .submit_run(pb::SubmitRunRequest {
            vehicle: "submarine".into(),
            ..pb_submit_paper("pid")
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), Code::InvalidArgument);
    assert!(
        unknown.message().contains("vehicle"),
        "{}",
        unknown.message()
    );
    let without_preset = grpc
        .submit_run(pb::SubmitRunRequest {
            scenario_json: run.scenario_json.clone(),
            vehicle: "bluerov2_heavy".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(without_preset.code(), Code::InvalidArgument);
    assert!(without_preset.message().contains("vehicle"));

    let experiment = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            vehicle: "bluerov2_heavy".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(experiment.run_ids.len(), 5);
    let first = grpc
        .get_run(pb::GetRunRequest {
            id: experiment.run_ids[0].clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let scenario: serde_json::Value = serde_json::from_str(&first.scenario_json).unwrap();
    assert_eq!(scenario["vehicle"], expected["vehicle"]);
}
