use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_problem, spawn_app};

const TABLE_ONE_ROWS: [&str; 14] = [
    "compute_seconds",
    "rmse_x",
    "rmse_y",
    "rmse_z",
    "rmse_psi",
    "rms_thrust_1",
    "rms_thrust_2",
    "rms_thrust_3",
    "rms_thrust_4",
    "rms_thrust_rate_1",
    "rms_thrust_rate_2",
    "rms_thrust_rate_3",
    "rms_thrust_rate_4",
    "unstable",
];

async fn wait_for_experiment(app: &TestApp, id: &str) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    loop {
        let experiment = app.get_json(&format!("/v1/experiments/{id}")).await;
        if experiment["status"] == "done" {
            return experiment;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "experiment {id} did not finish: {experiment}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The end-to-end path the README shows: submit the paper suite over REST, wait, fetch Table 1.
#[tokio::test]
async fn the_paper_experiment_runs_end_to_end_and_yields_table_1() {
    let app = spawn_app().await;
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({"preset": "paper", "name": "table 1"}),
        )
        .await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let id = submitted["id"].as_str().unwrap().to_string();
    assert_eq!(submitted["run_ids"].as_array().unwrap().len(), 5);

    let experiment = wait_for_experiment(&app, &id).await;
    let labels: Vec<&str> = experiment["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]);
    for run in experiment["runs"].as_array().unwrap() {
        assert_eq!(run["status"], "done", "{run}");
        assert!(
            matches!(run["outcome"].as_str(), Some("completed" | "unstable")),
            "{run}"
        );
    }

    let table = app.get_json(&format!("/v1/experiments/{id}/table")).await;
    assert_eq!(
        table["columns"],
        json!(["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"])
    );
    assert_eq!(table["run_ids"], submitted["run_ids"]);
    let rows = table["rows"].as_array().unwrap();
    let names: Vec<&str> = rows
        .iter()
        .take(14)
        .map(|r| r["metric"].as_str().unwrap())
        .collect();
    assert_eq!(names, TABLE_ONE_ROWS, "Table 1's rows first, in its order");
    for row in rows.iter().take(14) {
        let values = row["values"].as_array().unwrap();
        assert_eq!(values.len(), 5, "{row}");
        assert!(
            values
                .iter()
                .all(|v| v.as_f64().is_some_and(f64::is_finite)),
            "every run has {row}"
        );
    }
    let unstable = &rows[13]["values"];
    for (i, run) in experiment["runs"].as_array().unwrap().iter().enumerate() {
        assert_eq!(
            unstable[i] == 1.0,
            run["outcome"] == "unstable",
            "the unstable row matches the outcome"
        );
    }

    let markdown = app
        .get(&format!("/v1/experiments/{id}/table?format=md&units=paper"))
        .await;
    assert!(
        markdown.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/markdown")
    );
    let markdown = markdown.text().await.unwrap();
    assert!(
        markdown.starts_with("| | PID | MF-HOSMC | MF-HOSMC-AW | MPC | AMPC |"),
        "{markdown}"
    );
    assert!(markdown.contains("(kN)"), "paper units: {markdown}");
    let csv = app
        .get(&format!("/v1/experiments/{id}/table?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        csv.starts_with("metric,PID,MF-HOSMC,MF-HOSMC-AW,MPC,AMPC\ncompute_seconds,"),
        "{csv}"
    );

    // The same table for any runs.
    let ids: Vec<&str> = submitted["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let compared = app
        .get_json(&format!("/v1/compare?runs={},{}", ids[4], ids[0]))
        .await;
    // Any runs are headed by their name (the experiment's name and the column label).
    assert_eq!(
        compared["columns"],
        json!(["table 1: AMPC", "table 1: PID"])
    );
    assert_eq!(compared["status"], "complete");
    assert_eq!(
        compared["rows"][1]["values"][1],
        table["rows"][1]["values"][0]
    );

    let runs = app.get_json(&format!("/v1/runs?experiment={id}")).await;
    assert_eq!(runs["items"].as_array().unwrap().len(), 5);
    let listed = app.get_json("/v1/experiments").await;
    assert_eq!(listed["items"][0]["id"], id.as_str());
    app.stop().await;
}

#[tokio::test]
async fn an_experiment_of_overrides_and_a_sweep_make_one_run_each() {
    let app = spawn_app().await;
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "preset": "paper", "controller": "pid",
                "runs": [
                    {"label": "soft", "overrides": {"controller": {"kp": [100.0, 100.0, 100.0, 20.0]}}},
                    {"label": "stiff", "overrides": {"controller": {"kp": [900.0, 900.0, 900.0, 200.0]}}}
                ]
            }),
        )
        .await;
    assert_eq!(response.status(), 202);
    let overrides: Value = response.json().await.unwrap();
    let experiment = wait_for_experiment(&app, overrides["id"].as_str().unwrap()).await;
    let labels: Vec<&str> = experiment["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["soft", "stiff"]);
    let stiff = app.run(experiment["runs"][1]["id"].as_str().unwrap()).await;
    assert_eq!(
        stiff["scenario"]["controller"]["kp"],
        json!([900.0, 900.0, 900.0, 200.0])
    );

    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "base": crate::helpers::paper_pid_scenario(),
                "sweep": {"parameters": [
                    {"path": "/controller/kp/0", "values": [200.0, 400.0]},
                    {"path": "/controller/kd/0", "values": [5.0, 10.0, 20.0]}
                ]}
            }),
        )
        .await;
    assert_eq!(response.status(), 202);
    let sweep: Value = response.json().await.unwrap();
    assert_eq!(sweep["run_ids"].as_array().unwrap().len(), 6);
    let last = app.run(sweep["run_ids"][5].as_str().unwrap()).await;
    assert_eq!(last["scenario"]["controller"]["kp"][0], 400.0);
    assert_eq!(last["scenario"]["controller"]["kd"][0], 20.0);
    assert_eq!(last["label"], "/controller/kp/0=400 /controller/kd/0=20");
    let table = {
        wait_for_experiment(&app, sweep["id"].as_str().unwrap()).await;
        app.get_json(&format!(
            "/v1/experiments/{}/table",
            sweep["id"].as_str().unwrap()
        ))
        .await
    };
    assert_eq!(table["columns"].as_array().unwrap().len(), 6);
    assert_eq!(
        table["columns"][5], "/controller/kp/0=400 /controller/kd/0=20 (PID)",
        "a sweep's columns are headed by their label and controller"
    );
    let compared = app
        .get_json(&format!(
            "/v1/compare?runs={},{}",
            experiment["runs"][0]["id"].as_str().unwrap(),
            experiment["runs"][1]["id"].as_str().unwrap()
        ))
        .await;
    assert_eq!(compared["columns"], json!(["soft (PID)", "stiff (PID)"]));

    let bad = app
        .post_json("/v1/experiments", &json!({"preset": "paper", "controller": "pid", "runs": [{"overrides": {"simulation": {"step_s": -1}}}]}))
        .await;
    assert_problem(bad, 422, "scenario.simulation.step_s").await;
    let bad = app
        .post_json("/v1/experiments", &json!({"preset": "paper", "controller": "pid", "sweep": {"parameters": [{"path": "/vehicle", "values": [1]}]}}))
        .await;
    assert_problem(bad, 422, "sweep.parameters[0].path").await;
    app.stop().await;
}

#[tokio::test]
async fn a_missing_experiment_is_a_404() {
    let app = spawn_app().await;
    assert_eq!(app.get("/v1/experiments/exp_nope").await.status(), 404);
    assert_eq!(
        app.get("/v1/experiments/exp_nope/table").await.status(),
        404
    );
    app.stop().await;
}

/// A table read before every run has ended says so: a status in JSON, a note under Markdown.
#[tokio::test]
async fn the_table_of_an_unfinished_experiment_says_it_is_incomplete() {
    let app = crate::helpers::spawn_app_with(|config| config.workers = 1).await;
    let slow = crate::helpers::slow_run();
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "preset": "paper", "controller": "pid",
                "runs": [
                    {"label": "first", "overrides": slow["overrides"]},
                    {"label": "second", "overrides": slow["overrides"]}
                ]
            }),
        )
        .await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let id = submitted["id"].as_str().unwrap();
    // One worker and two runs of about two seconds each: the second is still queued.
    let table = app.get_json(&format!("/v1/experiments/{id}/table")).await;
    assert_eq!(table["status"], "incomplete", "{table}");
    let unfinished = table["unfinished_run_ids"].as_array().unwrap();
    assert!(unfinished.contains(&submitted["run_ids"][1]), "{table}");
    let markdown = app
        .get(&format!("/v1/experiments/{id}/table?format=md"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        markdown.contains("_Incomplete: ") && markdown.contains(" of 2 runs have not finished"),
        "{markdown}"
    );

    wait_for_experiment(&app, id).await;
    let table = app.get_json(&format!("/v1/experiments/{id}/table")).await;
    assert_eq!(table["status"], "complete");
    assert_eq!(table["unfinished_run_ids"], json!([]));
    let markdown = app
        .get(&format!("/v1/experiments/{id}/table?format=md"))
        .await
        .text()
        .await
        .unwrap();
    assert!(!markdown.contains("Incomplete"), "{markdown}");
    app.stop().await;
}
