//! Deleting runs and experiments, renaming and retagging them, over REST and gRPC (issue 10,
//! item 17).

use std::time::Duration;

use serde_json::{Value, json};
use tonic::Code;

use rovlab_server::config::{Config, Secret};
use rovlab_server::pb;

use crate::helpers::{TestApp, assert_problem, paper_pid, slow_run, spawn_app, spawn_app_with};

/// Rows stored about a run, table by table.
async fn stored_rows(app: &TestApp, id: &str) -> Vec<(&'static str, i64)> {
    let mut counts = Vec::new();
    for (table, sql) in [
        ("runs", "SELECT count(*) FROM runs WHERE id = ?"),
        ("metrics", "SELECT count(*) FROM metrics WHERE run_id = ?"),
        ("traces", "SELECT count(*) FROM traces WHERE run_id = ?"),
        (
            "trace_chunks",
            "SELECT count(*) FROM trace_chunks WHERE run_id = ?",
        ),
        (
            "run_series",
            "SELECT count(*) FROM run_series WHERE run_id = ?",
        ),
        (
            "run_tags",
            "SELECT count(*) FROM run_tags WHERE run_seq IN (SELECT seq FROM runs WHERE id = ?)",
        ),
    ] {
        counts.push((table, app.sql_count(sql, id).await));
    }
    counts
}

/// Bytes of the SQLite store's trace files (none on PostgreSQL, whose chunks are rows).
fn trace_file_bytes(app: &TestApp) -> Option<u64> {
    crate::helpers::test_postgres().is_none().then(|| {
        let dir = rovlab_server::store::default_trace_dir(&app.database);
        rovlab_server::store::directory_bytes(&dir)
    })
}

fn nothing_stored(counts: &[(&'static str, i64)]) -> bool {
    counts.iter().all(|(_, n)| *n == 0)
}

async fn delete(app: &TestApp, path: &str) -> reqwest::Response {
    app.http.delete(app.url(path)).send().await.unwrap()
}

async fn patch(app: &TestApp, path: &str, body: &Value) -> reqwest::Response {
    app.http
        .patch(app.url(path))
        .json(body)
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn deleting_a_run_removes_it_with_its_metrics_trace_and_tags() {
    let app = spawn_app().await;
    let mut body = paper_pid();
    body["tags"] = json!(["keep-me"]);
    let id = app.submit(&body).await;
    app.wait_until_ended(&id).await;
    let before = stored_rows(&app, &id).await;
    // (PID reports no series; MPC's are deleted by the same cascade.)
    assert!(
        before
            .iter()
            .all(|(table, n)| *n > 0 || *table == "run_series"),
        "a done run has every row: {before:?}"
    );
    assert!(trace_file_bytes(&app).is_none_or(|bytes| bytes > 0));

    let response = delete(&app, &format!("/v1/runs/{id}")).await;
    assert_eq!(response.status(), 200);
    let deleted: Value = response.json().await.unwrap();
    assert_eq!(deleted, json!({"id": id, "run_ids": [id]}));
    let after = stored_rows(&app, &id).await;
    assert!(nothing_stored(&after), "{after:?}");
    assert_eq!(
        trace_file_bytes(&app).unwrap_or(0),
        0,
        "its trace file is removed"
    );
    assert_eq!(app.get(&format!("/v1/runs/{id}")).await.status(), 404);
    assert_eq!(app.get(&format!("/v1/runs/{id}/trace")).await.status(), 404);
    assert_eq!(delete(&app, &format!("/v1/runs/{id}")).await.status(), 404);
    app.stop().await;
}

#[tokio::test]
async fn deleting_a_running_or_queued_run_cancels_it_and_it_does_not_come_back() {
    let app = spawn_app_with(|config| config.workers = 1).await;
    let running = app.submit(&slow_run()).await;
    let queued = app.submit(&slow_run()).await;
    app.wait_for(&running, Duration::from_secs(30), |run| {
        run["status"] == "running"
    })
    .await;
    assert_eq!(app.run(&queued).await["status"], "queued");

    for id in [&running, &queued] {
        let response = delete(&app, &format!("/v1/runs/{id}")).await;
        assert_eq!(response.status(), 200, "{id}");
    }
    // The worker stops, finds its claim gone and stores nothing; the queued run never starts.
    let later = app.submit(&paper_pid()).await;
    let ended = app.wait_until_ended(&later).await;
    assert_eq!(ended["status"], "done");
    for id in [&running, &queued] {
        let rows = stored_rows(&app, id).await;
        assert!(nothing_stored(&rows), "{id}: {rows:?}");
    }
    app.stop().await;
}

#[tokio::test]
async fn a_run_is_renamed_and_retagged_and_listed_by_its_new_tags() {
    let app = spawn_app().await;
    let mut body = paper_pid();
    body["name"] = json!("first");
    body["tags"] = json!(["old", "shared"]);
    let id = app.submit(&body).await;

    let response = patch(&app, &format!("/v1/runs/{id}"), &json!({"name": "second"})).await;
    assert_eq!(response.status(), 200);
    let run: Value = response.json().await.unwrap();
    assert_eq!(run["name"], "second");
    assert_eq!(run["tags"], json!(["old", "shared"]), "tags left alone");

    let response = patch(
        &app,
        &format!("/v1/runs/{id}"),
        &json!({"tags": ["new", "shared"]}),
    )
    .await;
    assert_eq!(response.status(), 200);
    let run = app.run(&id).await;
    assert_eq!(run["name"], "second");
    assert_eq!(run["tags"], json!(["new", "shared"]));
    let listed = |tag: &str| format!("/v1/runs?tag={tag}");
    assert_eq!(app.get_json(&listed("new")).await["items"][0]["id"], id);
    assert!(
        app.get_json(&listed("old")).await["items"]
            .as_array()
            .unwrap()
            .is_empty()
    );

    let path = format!("/v1/runs/{id}");
    assert_problem(
        patch(&app, &path, &json!({"tags": [""]})).await,
        422,
        "tags[0]",
    )
    .await;
    assert_problem(
        patch(&app, &path, &json!({"name": "x".repeat(10_000)})).await,
        422,
        "name",
    )
    .await;
    assert_problem(
        patch(&app, &path, &json!({"tags": "new"})).await,
        422,
        "tags",
    )
    .await;
    let unknown = patch(&app, &path, &json!({"status": "done"})).await;
    assert_eq!(unknown.status(), 422);
    let problem: Value = unknown.json().await.unwrap();
    assert!(
        problem["rule"].as_str().unwrap().contains("status"),
        "{problem}"
    );
    let missing = patch(&app, "/v1/runs/run_missing", &json!({"name": "x"})).await;
    assert_eq!(missing.status(), 404);
    app.stop().await;
}

#[tokio::test]
async fn deleting_an_experiment_deletes_its_runs_and_it_can_be_renamed_first() {
    let app = spawn_app().await;
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({"preset": "paper", "controller": "pid", "name": "sweep", "tags": ["a"],
                    "sweep": {"parameters": [{"path": "/controller/kp/0", "values": [200.0, 400.0, 600.0]}]}}),
        )
        .await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let id = submitted["id"].as_str().unwrap().to_string();
    let run_ids: Vec<String> = submitted["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    app.wait_until_ended(&run_ids[0]).await;

    let path = format!("/v1/experiments/{id}");
    let response = patch(&app, &path, &json!({"name": "renamed", "tags": ["b", "c"]})).await;
    assert_eq!(response.status(), 200);
    let experiment: Value = response.json().await.unwrap();
    assert_eq!(experiment["name"], "renamed");
    assert_eq!(experiment["tags"], json!(["b", "c"]));
    assert_eq!(
        app.run(&run_ids[0]).await["tags"],
        json!(["a"]),
        "runs keep theirs"
    );

    let response = delete(&app, &path).await;
    assert_eq!(response.status(), 200);
    let deleted: Value = response.json().await.unwrap();
    assert_eq!(deleted["id"], id.as_str());
    assert_eq!(deleted["run_ids"], json!(run_ids));
    assert_eq!(app.get(&path).await.status(), 404);
    for run in &run_ids {
        assert_eq!(app.get(&format!("/v1/runs/{run}")).await.status(), 404);
    }
    // Whatever was running or queued stays gone.
    tokio::time::sleep(Duration::from_millis(500)).await;
    for run in &run_ids {
        let rows = stored_rows(&app, run).await;
        assert!(nothing_stored(&rows), "{run}: {rows:?}");
    }
    assert_eq!(
        trace_file_bytes(&app).unwrap_or(0),
        0,
        "the trace files of stored and of still running runs are removed"
    );
    assert_eq!(
        app.sql_count("SELECT count(*) FROM experiments WHERE id = ?", &id)
            .await,
        0
    );
    assert_eq!(delete(&app, &path).await.status(), 404);
    assert_eq!(
        patch(&app, &path, &json!({"name": "x"})).await.status(),
        404
    );
    app.stop().await;
}

#[tokio::test]
async fn grpc_deletes_renames_and_retags() {
    let app = spawn_app().await;
    let mut grpc = app.grpc().await;
    let id = grpc
        .submit_run(pb::SubmitRunRequest {
            tags: vec!["one".into()],
            ..crate::helpers::pb_submit_paper("pid")
        })
        .await
        .unwrap()
        .into_inner()
        .id;

    let run = grpc
        .update_run(pb::UpdateRunRequest {
            id: id.clone(),
            name: Some("renamed".into()),
            tags: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (run.name.as_str(), run.tags.clone()),
        ("renamed", vec!["one".to_string()])
    );
    let run = grpc
        .update_run(pb::UpdateRunRequest {
            id: id.clone(),
            name: None,
            tags: Some(pb::TagList { tags: vec![] }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(run.name, "renamed");
    assert!(run.tags.is_empty(), "an empty list clears the tags");
    let bad = grpc
        .update_run(pb::UpdateRunRequest {
            id: id.clone(),
            name: None,
            tags: Some(pb::TagList {
                tags: vec![String::new()],
            }),
        })
        .await;
    crate::helpers::assert_invalid_argument(bad, "tags[0]");

    let deleted = grpc
        .delete_run(pb::DeleteRunRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(deleted.run_ids, vec![id.clone()]);
    let gone = grpc.get_run(pb::GetRunRequest { id: id.clone() }).await;
    assert_eq!(gone.unwrap_err().code(), Code::NotFound);
    let again = grpc.delete_run(pb::DeleteRunRequest { id }).await;
    assert_eq!(again.unwrap_err().code(), Code::NotFound);

    let experiment = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let renamed = grpc
        .update_experiment(pb::UpdateExperimentRequest {
            id: experiment.id.clone(),
            name: Some("table one".into()),
            tags: Some(pb::TagList {
                tags: vec!["paper".into()],
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (renamed.name.as_str(), renamed.tags.clone()),
        ("table one", vec!["paper".to_string()])
    );
    let deleted = grpc
        .delete_experiment(pb::DeleteExperimentRequest {
            id: experiment.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(deleted.run_ids, experiment.run_ids);
    let gone = grpc
        .get_experiment(pb::GetExperimentRequest { id: experiment.id })
        .await;
    assert_eq!(gone.unwrap_err().code(), Code::NotFound);
    app.stop().await;
}

#[tokio::test]
async fn deleting_and_editing_need_a_token_like_other_writes() {
    const TOKEN: &str = "test-token-0123456789";
    let app = spawn_app_with(|config: &mut Config| config.api_tokens = Secret(TOKEN.into())).await;
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .bearer_auth(TOKEN)
        .json(&paper_pid())
        .send()
        .await
        .unwrap();
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let path = format!("/v1/runs/{id}");
    assert_problem(delete(&app, &path).await, 401, "authorization").await;
    assert_problem(
        patch(&app, &path, &json!({"name": "x"})).await,
        401,
        "authorization",
    )
    .await;
    let mut grpc = app.grpc().await;
    let status = grpc
        .delete_run(pb::DeleteRunRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = grpc
        .update_run(pb::UpdateRunRequest {
            id: id.clone(),
            name: Some("x".into()),
            tags: None,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    assert_eq!(app.run(&id).await["id"], id.as_str(), "still there");
    let response = app
        .http
        .delete(app.url(&path))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn the_openapi_document_has_the_delete_and_patch_operations() {
    let app = spawn_app().await;
    let document = app.get_json("/openapi.json").await;
    for path in ["/v1/runs/{id}", "/v1/experiments/{id}"] {
        for method in ["get", "delete", "patch"] {
            let operation = &document["paths"][path][method];
            assert!(operation.is_object(), "{method} {path}");
            assert!(operation["responses"]["404"].is_object(), "{method} {path}");
        }
        assert!(document["paths"][path]["patch"]["requestBody"].is_object());
    }
    assert!(document["components"]["schemas"]["Deleted"].is_object());
    assert!(document["components"]["schemas"]["EditRequest"].is_object());
    app.stop().await;
}
