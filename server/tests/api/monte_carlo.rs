//! Monte Carlo experiments end to end: expansion, common random numbers, the statistics table
//! checked against an independent computation over the stored per-run metrics, reproducibility,
//! the paired comparison, trace retention and validation.

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_problem, spawn_app};

const SAMPLES: usize = 5;

/// Two PID columns (paper gains and softer heave gains) over 40 s, with the sphere's density and
/// the mass of the ROV drawn per sample.
fn experiment(seed: u64) -> Value {
    json!({
        "preset": "paper",
        "controller": "pid",
        "runs": [
            {"label": "PID", "overrides": {"simulation": {"duration_s": 40.0}}},
            {"label": "PID-soft", "overrides": {"simulation": {"duration_s": 40.0},
                                                 "controller": {"kp": [250.0, 250.0, 250.0, 50.0]}}}
        ],
        "monte_carlo": {
            "runs": SAMPLES,
            "seed": seed,
            "keep_traces": 2,
            "vary": [
                {"path": "/payloads/0/shape/density_kg_m3", "distribution": "normal",
                 "mean": 1415.0, "std": 100.0},
                {"path": "/vehicle/mass_kg", "distribution": "uniform", "low": 97.5, "high": 99.5}
            ]
        }
    })
}

async fn submit(app: &TestApp, body: &Value) -> (String, Vec<String>) {
    let response = app.post_json("/v1/experiments", body).await;
    assert_eq!(response.status(), 202);
    let submitted: Value = response.json().await.unwrap();
    let ids = submitted["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap().to_string())
        .collect();
    (submitted["id"].as_str().unwrap().to_string(), ids)
}

async fn wait_done(app: &TestApp, id: &str) -> Value {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(180);
    loop {
        let experiment = app.get_json(&format!("/v1/experiments/{id}")).await;
        if experiment["status"] == "done" {
            return experiment;
        }
        assert!(tokio::time::Instant::now() < deadline, "{experiment}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn row<'a>(table: &'a Value, metric: &str, stat: &str) -> &'a Vec<Value> {
    table["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["metric"] == metric && r["stat"] == stat)
        .unwrap_or_else(|| panic!("no row {metric}/{stat}"))["values"]
        .as_array()
        .unwrap()
}

/// Type-7 percentile, written from its definition: x_(k) + (h − k)(x_(k+1) − x_(k)), h = (n−1)p.
fn type_7(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let k = h.floor() as usize;
    let next = sorted[(k + 1).min(sorted.len() - 1)];
    sorted[k] + (h - k as f64) * (next - sorted[k])
}

/// t(0.975; 4) in closed form: 2√(cos(θ/3)/√α − 1), α = 4p(1 − p), θ = arccos √α.
fn t_975_four_freedoms() -> f64 {
    let p = 0.975f64;
    let alpha = 4.0 * p * (1.0 - p);
    2.0 * ((alpha.sqrt().acos() / 3.0).cos() / alpha.sqrt() - 1.0).sqrt()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + b.abs())
}

#[tokio::test]
async fn a_monte_carlo_experiment_tabulates_statistics_over_common_samples() {
    let app = spawn_app().await;
    let (id, run_ids) = submit(&app, &experiment(1)).await;
    assert_eq!(run_ids.len(), 2 * SAMPLES);
    let experiment_view = wait_done(&app, &id).await;
    let labels: Vec<&str> = experiment_view["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels[0], "PID #0");
    assert_eq!(labels[SAMPLES + 4], "PID-soft #4");

    // Common random numbers: sample i of both columns has the same draws (and seed, if any).
    let mut scenarios = Vec::new();
    for run_id in &run_ids {
        scenarios.push(app.run(run_id).await["scenario"].clone());
    }
    for i in 0..SAMPLES {
        let (a, b) = (&scenarios[i], &scenarios[SAMPLES + i]);
        assert_eq!(a["vehicle"]["mass_kg"], b["vehicle"]["mass_kg"]);
        assert_eq!(
            a["payloads"][0]["shape"]["density_kg_m3"],
            b["payloads"][0]["shape"]["density_kg_m3"]
        );
        assert_eq!(a.get("seed"), b.get("seed"));
        assert_ne!(a["controller"]["kp"], b["controller"]["kp"]);
    }
    assert_ne!(
        scenarios[0]["vehicle"]["mass_kg"],
        scenarios[1]["vehicle"]["mass_kg"]
    );

    // The table, against the stored per-run metrics.
    let table = app.get_json(&format!("/v1/experiments/{id}/table")).await;
    assert_eq!(table["columns"], json!(["PID", "PID-soft"]));
    assert_eq!(table["samples_per_column"], SAMPLES);
    let mut per_run = Vec::new();
    for run_id in &run_ids {
        per_run.push(app.get_json(&format!("/v1/runs/{run_id}/metrics")).await);
    }
    for metric in ["rmse_x", "rmse_z", "rms_thrust_rate_3"] {
        for column in 0..2 {
            let stable: Vec<&Value> = per_run[column * SAMPLES..(column + 1) * SAMPLES]
                .iter()
                .filter(|m| m["values"]["unstable"] == 0.0)
                .collect();
            let mut x: Vec<f64> = stable
                .iter()
                .map(|m| m["values"][metric].as_f64().unwrap())
                .collect();
            assert_eq!(
                x.len(),
                SAMPLES,
                "these samples stay stable: {:?}",
                per_run[column * SAMPLES]
            );
            x.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let n = x.len() as f64;
            let mean = x.iter().sum::<f64>() / n;
            let std = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let want = [
                ("mean", mean),
                ("std", std),
                ("p5", type_7(&x, 0.05)),
                ("p50", type_7(&x, 0.5)),
                ("p95", type_7(&x, 0.95)),
                ("ci95", t_975_four_freedoms() * std / n.sqrt()),
            ];
            for (stat, want) in want {
                let got = row(&table, metric, stat)[column].as_f64().unwrap();
                assert!(
                    close(got, want),
                    "{metric} {stat} column {column}: {got} vs {want}"
                );
            }
        }
    }
    assert_eq!(row(&table, "samples", "count")[0], SAMPLES as f64);
    assert_eq!(row(&table, "stable_samples", "count")[1], SAMPLES as f64);
    assert_eq!(row(&table, "unstable", "fraction")[0], 0.0);

    let markdown = app
        .get(&format!("/v1/experiments/{id}/table?format=md"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        markdown.starts_with("| | stat | PID | PID-soft |"),
        "{markdown}"
    );
    assert!(markdown.contains("| RMSE x (m) | p95 |"), "{markdown}");
    let csv = app
        .get(&format!("/v1/experiments/{id}/table?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert!(csv.starts_with("metric,stat,PID,PID-soft\n"), "{csv}");

    // The paired comparison: mean difference over the common samples.
    let paired = app
        .get_json(&format!(
            "/v1/compare?experiment={id}&paired=true&columns=PID,PID-soft"
        ))
        .await;
    assert_eq!(
        paired["columns"],
        json!(["PID", "PID-soft", "PID − PID-soft"])
    );
    let differences: Vec<f64> = (0..SAMPLES)
        .map(|i| {
            per_run[i]["values"]["rmse_z"].as_f64().unwrap()
                - per_run[SAMPLES + i]["values"]["rmse_z"].as_f64().unwrap()
        })
        .collect();
    let mean = differences.iter().sum::<f64>() / SAMPLES as f64;
    let got = row(&paired, "rmse_z", "mean")[2].as_f64().unwrap();
    assert!(close(got, mean), "{got} vs {mean}");
    let low = row(&paired, "rmse_z", "ci95_low")[2].as_f64().unwrap();
    let high = row(&paired, "rmse_z", "ci95_high")[2].as_f64().unwrap();
    assert!(low < mean && mean < high);

    // Figures: bands over the samples with traces, a box per metric, the trade-off scatter.
    for figure in ["displacement", "error"] {
        let response = app
            .get(&format!("/v1/experiments/{id}/figures/{figure}.svg"))
            .await;
        assert_eq!(response.status(), 200, "{figure}");
        let svg = response.text().await.unwrap();
        assert!(svg.contains("(Monte Carlo)"), "{figure}");
        assert!(
            svg.contains("over ≥ 2 samples"),
            "keep_traces = 2: {figure}"
        );
    }
    let response = app
        .get(&format!(
            "/v1/experiments/{id}/figures/distribution/rmse_z.svg"
        ))
        .await;
    assert_eq!(response.status(), 200);
    let svg = response.text().await.unwrap();
    assert_eq!(
        svg.matches("<circle").count(),
        2 * SAMPLES,
        "a dot per sample"
    );
    let response = app
        .get(&format!("/v1/experiments/{id}/figures/tradeoff.svg"))
        .await;
    assert_eq!(response.status(), 200);
    let svg = response.text().await.unwrap();
    assert_eq!(
        svg.matches("<circle").count(),
        2 * SAMPLES,
        "a dot per sample"
    );
    let response = app
        .get(&format!(
            "/v1/experiments/{id}/figures/distribution/speed.svg"
        ))
        .await;
    assert_problem(response, 422, "metric").await;

    // Traces are kept for the first two samples of each column only; metrics for all.
    let kept = app
        .get(&format!("/v1/runs/{}/trace?channels=t,z", run_ids[1]))
        .await;
    assert_eq!(kept.status(), 200);
    let dropped = app
        .get(&format!("/v1/runs/{}/trace?channels=t,z", run_ids[2]))
        .await;
    assert_eq!(dropped.status(), 409, "done, without a trace");
    assert!(per_run[2]["values"]["rmse_z"].is_number());
}

/// The table without its wall-time rows (`compute_seconds` is measured, not simulated).
fn simulated_rows(table: &Value) -> Vec<Value> {
    table["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["metric"] != "compute_seconds")
        .cloned()
        .collect()
}

#[tokio::test]
async fn the_same_monte_carlo_experiment_reproduces_its_table_and_another_seed_changes_it() {
    let app = spawn_app().await;
    let (first, _) = submit(&app, &experiment(7)).await;
    let (again, _) = submit(&app, &experiment(7)).await;
    let (other, _) = submit(&app, &experiment(8)).await;
    let mut tables = Vec::new();
    for id in [&first, &again, &other] {
        wait_done(&app, id).await;
        tables.push(app.get_json(&format!("/v1/experiments/{id}/table")).await);
    }
    let bits = |table: &Value| -> Vec<Vec<Option<u64>>> {
        simulated_rows(table)
            .iter()
            .map(|r| {
                r["values"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().map(f64::to_bits))
                    .collect()
            })
            .collect()
    };
    assert_eq!(bits(&tables[0]), bits(&tables[1]), "bit-identical");
    assert_ne!(
        row(&tables[0], "rmse_z", "mean"),
        row(&tables[2], "rmse_z", "mean"),
        "another seed, other samples"
    );
}

#[tokio::test]
async fn every_monte_carlo_field_is_validated_by_name() {
    let app = spawn_app().await;
    let with = |patch: Value| {
        let mut body = experiment(1);
        for (key, value) in patch.as_object().unwrap() {
            body["monte_carlo"][key] = value.clone();
        }
        body
    };
    let cases = [
        (with(json!({"runs": 1001})), "monte_carlo.runs"),
        (with(json!({"runs": 0})), "monte_carlo.runs"),
        (with(json!({"runs": 600})), "monte_carlo.runs"),
        (
            with(json!({"vary": [{"path": "/vehicle/mass_kg", "distribution": "gamma"}]})),
            "monte_carlo.vary[0].distribution",
        ),
        (
            with(
                json!({"vary": [{"path": "/vehicle/mass_kg", "distribution": "normal",
                                  "mean": 40.0, "std": -1.0}]}),
            ),
            "monte_carlo.vary[0].std",
        ),
        (
            with(
                json!({"vary": [{"path": "/vehicle/mass_kg", "distribution": "uniform",
                                  "low": 41.0, "high": 39.0}]}),
            ),
            "monte_carlo.vary[0].high",
        ),
        (
            with(
                json!({"vary": [{"path": "/controller/type", "distribution": "choice",
                                  "values": [1.0]}]}),
            ),
            "monte_carlo.vary[0].path",
        ),
        (
            with(
                json!({"vary": [{"path": "/vehicle/nope", "distribution": "choice",
                                  "values": [1.0]}]}),
            ),
            "monte_carlo.vary[0].path",
        ),
        (
            with(json!({"vary": [
                {"path": "/vehicle/mass_kg", "distribution": "choice", "values": [40.0]},
                {"path": "/vehicle/mass_kg", "distribution": "choice", "values": [41.0]}]})),
            "monte_carlo.vary[1].path",
        ),
        (with(json!({"samples": 3})), "monte_carlo.samples"),
    ];
    for (body, field) in cases {
        let response = app.post_json("/v1/experiments", &body).await;
        let problem = assert_problem(response, 422, field).await;
        assert!(!problem["detail"].as_str().unwrap_or("").is_empty());
    }
    // A drawn value the scenario's own rules refuse names the scenario field and the sample.
    let body = with(
        json!({"vary": [{"path": "/simulation/step_s", "distribution": "uniform",
                                     "low": -1.0, "high": -0.5}]}),
    );
    let problem = assert_problem(
        app.post_json("/v1/experiments", &body).await,
        422,
        "scenario.simulation.step_s",
    )
    .await;
    assert!(
        problem["rule"]
            .as_str()
            .unwrap()
            .contains("Monte Carlo sample PID #0")
    );
    // paired=true and the sample figures need a Monte Carlo experiment.
    let (id, _) = submit(&app, &json!({"preset": "paper"})).await;
    let response = app
        .get(&format!("/v1/experiments/{id}/figures/tradeoff.svg"))
        .await;
    assert_problem(response, 422, "id").await;
    let response = app
        .get(&format!(
            "/v1/compare?experiment={id}&paired=true&columns=PID,MPC"
        ))
        .await;
    assert_problem(response, 422, "paired").await;
    let (mc, _) = submit(&app, &experiment(1)).await;
    let response = app
        .get(&format!(
            "/v1/compare?experiment={mc}&paired=true&columns=PID,LQR"
        ))
        .await;
    assert_problem(response, 422, "columns[1]").await;
    let response = app
        .get(&format!(
            "/v1/compare?experiment={mc}&paired=true&columns=PID"
        ))
        .await;
    assert_problem(response, 422, "columns").await;
}

#[tokio::test]
async fn grpc_submits_a_monte_carlo_experiment_and_reads_its_statistics() {
    use rovlab_server::pb;

    let app = spawn_app().await;
    let mut grpc = app.grpc().await;
    let body = experiment(3);
    let submitted = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            controller: "pid".into(),
            runs_json: body["runs"].to_string(),
            monte_carlo_json: body["monte_carlo"].to_string(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(submitted.run_ids.len(), 2 * SAMPLES);
    wait_done(&app, &submitted.id).await;
    let table = grpc
        .get_comparison(pb::GetComparisonRequest {
            experiment_id: submitted.id.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(table.samples_per_column, SAMPLES as u32);
    let stats: Vec<&str> = table
        .rows
        .iter()
        .filter(|r| r.metric == "rmse_x")
        .map(|r| r.stat.as_str())
        .collect();
    assert_eq!(stats, ["mean", "std", "p5", "p50", "p95", "ci95"]);
    let rest = app
        .get_json(&format!("/v1/experiments/{}/table", submitted.id))
        .await;
    assert_eq!(
        row(&rest, "rmse_x", "p50")[1].as_f64().unwrap(),
        table
            .rows
            .iter()
            .find(|r| r.metric == "rmse_x" && r.stat == "p50")
            .unwrap()
            .values[1]
    );
    let paired = grpc
        .get_comparison(pb::GetComparisonRequest {
            experiment_id: submitted.id,
            paired: true,
            columns: vec!["PID".into(), "PID-soft".into()],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(paired.columns.len(), 3);
    let bad = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            monte_carlo_json: r#"{"runs": 2, "seed": 1, "vary": [{"path": "/x", "distribution": "beta"}]}"#.into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
    assert!(
        bad.message().contains("monte_carlo.vary[0].path"),
        "{}",
        bad.message()
    );
}
