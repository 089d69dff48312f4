//! The figure routes: Figures 6-8 (and the solver and identification figures) as SVG for a run,
//! an experiment and any runs, and their problem+json errors.

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_problem, paper_pid, slow_run, spawn_app};

const PAPER_LABELS: [&str; 5] = ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"];

/// The text of every `<text>` element of an SVG document, trimmed.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|element| {
            let start = element.find('>')? + 1;
            let end = element.find("</text>")?;
            Some(element[start..end].trim().to_string())
        })
        .collect()
}

/// GETs a figure and checks it is an SVG document; returns its texts.
async fn figure(app: &TestApp, path: &str) -> Vec<String> {
    let response = app.get(path).await;
    let status = response.status();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string());
    let body = response.text().await.unwrap();
    assert_eq!(status, 200, "GET {path}: {body}");
    assert_eq!(content_type.as_deref(), Some("image/svg+xml"), "GET {path}");
    assert!(body.starts_with("<svg"), "GET {path}: an SVG document");
    assert!(
        body.trim_end().ends_with("</svg>"),
        "GET {path}: a whole SVG document"
    );
    svg_texts(&body)
}

fn assert_has(texts: &[String], wanted: &str, what: &str) {
    assert!(
        texts.iter().any(|text| text == wanted),
        "{what}: no text {wanted:?} among {texts:?}"
    );
}

async fn finished_run(app: &TestApp, body: &Value) -> String {
    let id = app.submit(body).await;
    let run = app.wait_until_ended(&id).await;
    assert_eq!(run["status"], "done", "{run}");
    id
}

async fn finished_paper_suite(app: &TestApp) -> (String, Vec<String>) {
    let response = app
        .post_json("/v1/experiments", &json!({"preset": "paper"}))
        .await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let id = submitted["id"].as_str().unwrap().to_string();
    let run_ids: Vec<String> = submitted["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap().to_string())
        .collect();
    for run in &run_ids {
        app.wait_until_ended(run).await;
    }
    (id, run_ids)
}

#[tokio::test]
async fn every_figure_of_a_finished_run_is_svg_with_its_legend() {
    let app = spawn_app().await;
    let id = finished_run(&app, &paper_pid()).await;

    let displacement = figure(&app, &format!("/v1/runs/{id}/figures/displacement.svg")).await;
    assert_has(
        &displacement,
        "Displacement of the ROV in 6 DOF (Figure 6)",
        "title",
    );
    assert_has(&displacement, "PID", "legend");
    assert_has(&displacement, "reference", "legend");
    assert_has(&displacement, "pickup (t = 35 s)", "legend");
    assert_has(&displacement, "(c) z", "panel");

    let error = figure(&app, &format!("/v1/runs/{id}/figures/error.svg")).await;
    assert_has(&error, "PID", "legend");
    assert_has(&error, "pickup (t = 35 s)", "legend");

    let thrust = figure(&app, &format!("/v1/runs/{id}/figures/thrust.svg")).await;
    assert_has(&thrust, "Thrust in each propulsor (Figure 8)", "title");
    assert_has(&thrust, "PID", "legend");
    assert_has(&thrust, "saturation limit", "legend");
    assert_has(&thrust, "(d) thruster 4", "panel");

    let rate = figure(&app, &format!("/v1/runs/{id}/figures/thrust-rate.svg")).await;
    assert_has(
        &rate,
        "Rate of change of thrust in each propulsor (df_t/dt, as in Table 1)",
        "title",
    );
    assert_has(&rate, "df_t,1/dt (N/s)", "axis");
    assert_has(&rate, "(d) thruster 4", "panel");

    // A PID run has no QP and identifies nothing: there is no such figure for it.
    for name in ["solver", "identification"] {
        let response = app.get(&format!("/v1/runs/{id}/figures/{name}.svg")).await;
        let problem = assert_problem(response, 404, "figure").await;
        assert!(
            problem["rule"].as_str().unwrap().contains(name),
            "{problem}"
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn an_experiment_figure_overlays_every_controller_with_one_legend_entry_each() {
    let app = spawn_app().await;
    let (id, run_ids) = finished_paper_suite(&app).await;

    for name in ["displacement", "error", "thrust"] {
        let texts = figure(&app, &format!("/v1/experiments/{id}/figures/{name}.svg")).await;
        for label in PAPER_LABELS {
            assert_has(&texts, label, name);
            assert_eq!(
                texts.iter().filter(|text| *text == label).count(),
                1,
                "{name}: one legend entry for {label}"
            );
        }
        assert_has(&texts, "pickup (t = 35 s)", name);
    }

    // The AMPC identifies its model on line; the other four do not.
    let identification = figure(
        &app,
        &format!("/v1/experiments/{id}/figures/identification.svg"),
    )
    .await;
    assert_has(&identification, "AMPC", "identification legend");
    assert!(
        !identification.iter().any(|text| text == "PID"),
        "{identification:?}"
    );
    let ampc = &run_ids[4];
    let alone = figure(&app, &format!("/v1/runs/{ampc}/figures/identification.svg")).await;
    // By readable names with units (`A[ż, ż] (1/s)`), not the series keys (`ident_a_zdot_zdot`).
    assert!(
        !alone.iter().any(|text| text.contains("ident_")),
        "{alone:?}"
    );
    assert!(
        alone.iter().any(|text| {
            (text.starts_with("A[") || text.starts_with("B[") || text.starts_with("E["))
                && text.ends_with(')')
        }),
        "identified parameters are drawn with their units: {alone:?}"
    );

    // Figure 8 with a row per controller: MF-HOSMC's chattering no longer sets every scale.
    let split = figure(
        &app,
        &format!("/v1/experiments/{id}/figures/thrust.svg?per_run=true"),
    )
    .await;
    assert_has(&split, "(a) thruster 1, PID", "per-run panel");
    assert_has(&split, "(f) thruster 2, MF-HOSMC", "per-run panel");
    assert_has(&split, "(t) thruster 4, AMPC", "per-run panel");
    let overlaid = figure(&app, &format!("/v1/experiments/{id}/figures/thrust.svg")).await;
    assert!(!overlaid.iter().any(|text| text.contains(", PID")));
    let response = app
        .get(&format!(
            "/v1/experiments/{id}/figures/thrust.svg?per_run=yes"
        ))
        .await;
    assert_problem(response, 422, "per_run").await;

    // The solver figure needs a solve-time series; whether the core reports one or not, the
    // answer is a figure with the MPC runs or a 404 naming the figure, never a 5xx.
    let response = app
        .get(&format!("/v1/experiments/{id}/figures/solver.svg"))
        .await;
    if response.status() == 200 {
        let texts = svg_texts(&response.text().await.unwrap());
        assert_has(&texts, "MPC", "solver legend");
    } else {
        assert_problem(response, 404, "figure").await;
    }
    app.stop().await;
}

#[tokio::test]
async fn compared_runs_that_share_a_controller_are_told_apart_by_id() {
    let app = spawn_app().await;
    let first = finished_run(&app, &paper_pid()).await;
    let second = finished_run(&app, &paper_pid()).await;
    let texts = figure(
        &app,
        &format!("/v1/compare/figures/displacement.svg?runs={first},{second}&width=800"),
    )
    .await;
    assert_has(&texts, &format!("PID ({first})"), "legend");
    assert_has(&texts, &format!("PID ({second})"), "legend");

    let response = app
        .get(&format!(
            "/v1/compare/figures/thrust.svg?runs={first},run_nope"
        ))
        .await;
    assert_problem(response, 422, "runs[1]").await;
    let response = app.get("/v1/compare/figures/thrust.svg").await;
    assert_problem(response, 422, "runs").await;
    app.stop().await;
}

#[tokio::test]
async fn a_figure_of_an_unknown_run_or_experiment_is_a_404_problem() {
    let app = spawn_app().await;
    for path in [
        "/v1/runs/run_nope/figures/displacement.svg",
        "/v1/experiments/exp_nope/figures/thrust.svg",
    ] {
        let response = app.get(path).await;
        assert_eq!(response.status(), 404, "GET {path}");
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json",
            "GET {path}"
        );
        let problem: Value = response.json().await.unwrap();
        assert_eq!(problem["status"], 404);
        assert!(
            problem["detail"].as_str().unwrap().contains("_nope"),
            "{problem}"
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn an_unknown_figure_name_is_a_404_naming_it() {
    let app = spawn_app().await;
    let id = finished_run(&app, &paper_pid()).await;
    for name in ["bogus.svg", "displacement", "thrust.png"] {
        let response = app.get(&format!("/v1/runs/{id}/figures/{name}")).await;
        let problem = assert_problem(response, 404, "figure").await;
        let rule = problem["rule"].as_str().unwrap();
        assert!(rule.contains(name), "the rule names {name}: {problem}");
        assert!(
            rule.contains("displacement.svg"),
            "the rule lists the figures: {problem}"
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn a_width_out_of_range_is_refused_naming_width() {
    let app = spawn_app().await;
    let id = finished_run(&app, &paper_pid()).await;
    for width in ["10", "9000", "wide"] {
        let response = app
            .get(&format!("/v1/runs/{id}/figures/thrust.svg?width={width}"))
            .await;
        assert_problem(response, 422, "width").await;
    }
    figure(&app, &format!("/v1/runs/{id}/figures/thrust.svg?width=640")).await;
    app.stop().await;
}

#[tokio::test]
async fn a_run_without_a_trace_yet_has_no_figure_yet() {
    let app = spawn_app().await;
    let id = app.submit(&slow_run()).await;
    app.wait_for(&id, Duration::from_secs(30), |run| {
        run["status"] != "queued"
    })
    .await;
    let response = app
        .get(&format!("/v1/runs/{id}/figures/displacement.svg"))
        .await;
    if response.status() == 409 {
        assert_problem(response, 409, "id").await;
    } else {
        // The slow run may already have ended on a fast machine; then its figure is drawn.
        assert_eq!(response.status(), 200);
    }
    let _ = app
        .post_json(&format!("/v1/runs/{id}/cancel"), &json!({}))
        .await;
    app.wait_until_ended(&id).await;
    app.stop().await;
}

/// The figure names and the per_run option are in /openapi.json (schemathesis reads it).
#[tokio::test]
async fn the_openapi_document_names_the_new_figure_and_option() {
    let app = spawn_app().await;
    let document = app.get_json("/openapi.json").await;
    let route = &document["paths"]["/v1/experiments/{id}/figures/{file}"]["get"];
    let parameters = route["parameters"].as_array().unwrap();
    let names: Vec<&str> = parameters
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"per_run"), "{names:?}");
    let file = parameters.iter().find(|p| p["name"] == "file").unwrap();
    assert!(
        file["description"]
            .as_str()
            .unwrap()
            .contains("thrust-rate.svg"),
        "{file}"
    );
    let per_run = parameters.iter().find(|p| p["name"] == "per_run").unwrap();
    assert_eq!(per_run["schema"]["type"], "boolean", "{per_run}");
    app.stop().await;
}

#[tokio::test]
async fn a_heavy_run_has_eight_thrust_panels_and_its_thrusts_read_back() {
    // The BlueROV2 Heavy's eight thrusters: Figure 8 gets a panel each, and the stored trace
    // gives thrust_1 ... thrust_8 (which once failed: the reader derived thrusts the Kaxan's way).
    let app = spawn_app().await;
    let id = finished_run(
        &app,
        &json!({
            "preset": "paper",
            "controller": "pid",
            "vehicle": "bluerov2_heavy",
            "overrides": {"simulation": {"duration_s": 40.0}}
        }),
    )
    .await;
    let thrust = figure(&app, &format!("/v1/runs/{id}/figures/thrust.svg")).await;
    assert_has(&thrust, "(a) thruster 1", "panel");
    assert_has(&thrust, "(h) thruster 8", "panel");
    assert!(
        !thrust.iter().any(|text| text.starts_with("(i) ")),
        "eight panels, no ninth: {thrust:?}"
    );
    let response = app
        .get(&format!(
            "/v1/runs/{id}/trace?channels=t,thrust_1,thrust_8&format=csv"
        ))
        .await;
    assert_eq!(response.status(), 200);
    let csv = response.text().await.unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,thrust_1,thrust_8"));
    let rows: Vec<Vec<f64>> = lines
        .map(|line| line.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(
        rows.len(),
        4001,
        "40 s (through the pickup at 35 s) at 0.01 s, both ends"
    );
    assert!(
        rows.iter()
            .all(|row| row.len() == 3 && row.iter().all(|v| v.is_finite()))
    );
    assert!(
        rows.iter().any(|row| row[2] != 0.0),
        "thruster 8 pushes at some point"
    );
    app.stop().await;
}
