//! Metric columns and the Arrow IPC / Parquet exports: the values equal the CSV answers' bit for
//! bit (CSV is printed shortest-round-trip and parsed correctly rounded), over REST and gRPC.

use arrow_array::{Array, Float64Array, RecordBatch, StringArray};
use serde_json::{Value, json};

use crate::helpers::{TestApp, assert_invalid_argument, assert_problem, spawn_app};
use rovlab_server::pb;

/// A two-point sweep, waited for.
async fn sweep(app: &TestApp) -> (String, Vec<String>) {
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "base": crate::helpers::paper_pid_scenario(),
                "sweep": {"parameters": [{"path": "/controller/kp/0", "values": [200.0, 400.0]}]}
            }),
        )
        .await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    let ids: Vec<String> = body["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap().to_string())
        .collect();
    for id in &ids {
        app.wait_until_ended(id).await;
    }
    (body["id"].as_str().unwrap().to_string(), ids)
}

async fn bytes(app: &TestApp, path: &str, content_type: &str) -> Vec<u8> {
    let response = app.get(path).await;
    assert_eq!(response.status(), 200, "GET {path}");
    assert_eq!(
        response.headers()["content-type"].to_str().unwrap(),
        content_type,
        "GET {path}"
    );
    response.bytes().await.unwrap().to_vec()
}

fn read_arrow(bytes: &[u8]) -> RecordBatch {
    let mut reader =
        arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes.to_vec()), None)
            .unwrap();
    let batch = reader.next().expect("a batch").unwrap();
    assert!(reader.next().is_none(), "one batch");
    batch
}

fn read_parquet(bytes: Vec<u8>) -> RecordBatch {
    let mut reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        axum::body::Bytes::from(bytes),
    )
    .unwrap()
    .with_batch_size(1 << 20)
    .build()
    .unwrap();
    reader.next().expect("a batch").unwrap()
}

fn floats(batch: &RecordBatch, name: &str) -> Vec<Option<u64>> {
    let column = batch
        .column_by_name(name)
        .unwrap_or_else(|| panic!("{name}"));
    let column = column.as_any().downcast_ref::<Float64Array>().unwrap();
    (0..column.len())
        .map(|i| column.is_valid(i).then(|| column.value(i).to_bits()))
        .collect()
}

fn strings(batch: &RecordBatch, name: &str) -> Vec<String> {
    let column = batch.column_by_name(name).unwrap();
    let column = column.as_any().downcast_ref::<StringArray>().unwrap();
    (0..column.len())
        .map(|i| column.value(i).to_string())
        .collect()
}

/// A CSV's columns by header (no quoted commas in these answers).
fn csv_columns(text: &str) -> Vec<(String, Vec<String>)> {
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let mut columns: Vec<(String, Vec<String>)> =
        header.into_iter().map(|h| (h, Vec::new())).collect();
    for line in lines {
        for (cell, (_, column)) in line.split(',').zip(columns.iter_mut()) {
            column.push(cell.to_string());
        }
    }
    columns
}

fn csv_floats(cells: &[String]) -> Vec<Option<u64>> {
    cells
        .iter()
        .map(|cell| (!cell.is_empty()).then(|| cell.parse::<f64>().unwrap().to_bits()))
        .collect()
}

#[tokio::test]
async fn metric_columns_name_one_row_per_run_in_every_format() {
    let app = spawn_app().await;
    let (experiment, ids) = sweep(&app).await;
    let path = format!("/v1/experiments/{experiment}/metrics?names=rmse_z,rms_thrust_rate_4");
    let json = app.get_json(&path).await;
    assert_eq!(json["names"], json!(["rmse_z", "rms_thrust_rate_4"]));
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for (row, id) in rows.iter().zip(&ids) {
        assert_eq!(row["id"], id.as_str());
        assert_eq!(row["controller"], "PID");
        assert_eq!(row["status"], "done");
        let metrics = app.get_json(&format!("/v1/runs/{id}/metrics")).await;
        for name in ["rmse_z", "rms_thrust_rate_4"] {
            assert_eq!(row["metrics"][name], metrics["values"][name], "{name}");
        }
    }
    assert_eq!(rows[0]["parameters"], json!({"/controller/kp/0": 200.0}));
    assert_eq!(rows[1]["parameters"], json!({"/controller/kp/0": 400.0}));

    let csv = app
        .get(&format!("{path}&format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let columns = csv_columns(&csv);
    let headers: Vec<&str> = columns.iter().map(|(h, _)| h.as_str()).collect();
    assert_eq!(
        headers,
        [
            "id",
            "label",
            "controller",
            "status",
            "tags",
            "/controller/kp/0",
            "rmse_z",
            "rms_thrust_rate_4"
        ]
    );

    let arrow = read_arrow(
        &bytes(
            &app,
            &format!("{path}&format=arrow"),
            "application/vnd.apache.arrow.stream",
        )
        .await,
    );
    let parquet = read_parquet(
        bytes(
            &app,
            &format!("{path}&format=parquet"),
            "application/vnd.apache.parquet",
        )
        .await,
    );
    for batch in [&arrow, &parquet] {
        assert_eq!(strings(batch, "id"), ids);
        for (name, cells) in &columns[5..] {
            assert_eq!(floats(batch, name), csv_floats(cells), "{name}");
        }
        assert!(floats(batch, "rmse_z").iter().all(Option::is_some));
    }

    // Every known metric by default; an unknown one is named.
    let all = app
        .get_json(&format!("/v1/experiments/{experiment}/metrics"))
        .await;
    assert!(all["names"].as_array().unwrap().len() > 20);
    let bad = app
        .get(&format!(
            "/v1/experiments/{experiment}/metrics?names=rmse_z,rmse_w"
        ))
        .await;
    let problem = assert_problem(bad, 422, "names[1]").await;
    assert!(problem["rule"].as_str().unwrap().contains("rmse_w"));
    let bad = app
        .get(&format!("/v1/experiments/{experiment}/metrics?format=xlsx"))
        .await;
    assert_problem(bad, 422, "format").await;
    let missing = app.get("/v1/experiments/exp-nope/metrics").await;
    assert_eq!(missing.status(), 404);
    app.stop().await;
}

#[tokio::test]
async fn traces_and_tables_export_to_arrow_and_parquet_bit_for_bit() {
    let app = spawn_app().await;
    let (experiment, ids) = sweep(&app).await;
    let trace = format!("/v1/runs/{}/trace?channels=t,x,z,thrust_1", ids[0]);
    let csv = app
        .get(&format!("{trace}&format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let columns = csv_columns(&csv);
    let arrow = read_arrow(
        &bytes(
            &app,
            &format!("{trace}&format=arrow"),
            "application/vnd.apache.arrow.stream",
        )
        .await,
    );
    let parquet = read_parquet(
        bytes(
            &app,
            &format!("{trace}&format=parquet"),
            "application/vnd.apache.parquet",
        )
        .await,
    );
    for batch in [&arrow, &parquet] {
        assert_eq!(batch.num_columns(), 4);
        assert_eq!(batch.num_rows(), columns[0].1.len());
        for (name, cells) in &columns {
            assert_eq!(floats(batch, name), csv_floats(cells), "{name}");
        }
    }
    assert_eq!(arrow.schema().metadata()["run_id"], ids[0]);

    let table = format!("/v1/experiments/{experiment}/table");
    let csv = app
        .get(&format!("{table}?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let columns = csv_columns(&csv);
    for format in ["arrow", "parquet"] {
        let body = app
            .get(&format!("{table}?format={format}"))
            .await
            .bytes()
            .await
            .unwrap()
            .to_vec();
        let batch = if format == "arrow" {
            read_arrow(&body)
        } else {
            read_parquet(body)
        };
        assert_eq!(strings(&batch, "metric"), columns[0].1);
        for (i, id) in ids.iter().enumerate() {
            assert_eq!(floats(&batch, id), csv_floats(&columns[i + 1].1), "{id}");
        }
    }
    let bad = app.get(&format!("{table}?format=feather")).await;
    let problem = assert_problem(bad, 422, "format").await;
    assert!(problem["rule"].as_str().unwrap().contains("parquet"));
    app.stop().await;
}

#[tokio::test]
async fn grpc_gives_metric_columns_and_arrow_bytes() {
    let app = spawn_app().await;
    let (experiment, ids) = sweep(&app).await;
    let mut grpc = app.grpc().await;
    let request = pb::GetMetricColumnsRequest {
        experiment_id: experiment.clone(),
        names: vec!["rmse_z".into()],
        units: String::new(),
    };
    let columns = grpc
        .get_metric_columns(request.clone())
        .await
        .unwrap()
        .into_inner();
    let json = app
        .get_json(&format!(
            "/v1/experiments/{experiment}/metrics?names=rmse_z"
        ))
        .await;
    assert_eq!(columns.rows.len(), 2);
    for (row, expected) in columns.rows.iter().zip(json["rows"].as_array().unwrap()) {
        assert_eq!(row.id, expected["id"].as_str().unwrap());
        assert_eq!(Some(row.values[0]), expected["metrics"]["rmse_z"].as_f64());
    }
    let arrow = grpc
        .export_metric_columns(request)
        .await
        .unwrap()
        .into_inner();
    let batch = read_arrow(&arrow.arrow_ipc);
    assert_eq!(strings(&batch, "id"), ids);
    assert_eq!(
        floats(&batch, "rmse_z"),
        columns
            .rows
            .iter()
            .map(|r| Some(r.values[0].to_bits()))
            .collect::<Vec<_>>()
    );

    let trace = grpc
        .export_trace(pb::GetTraceRequest {
            id: ids[1].clone(),
            channels: vec!["t".into(), "z".into()],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let batch = read_arrow(&trace.arrow_ipc);
    assert_eq!(batch.num_columns(), 2);
    let table = grpc
        .export_comparison(pb::GetComparisonRequest {
            experiment_id: experiment.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(read_arrow(&table.arrow_ipc).num_columns(), 2 + ids.len());

    let bad = grpc
        .get_metric_columns(pb::GetMetricColumnsRequest {
            experiment_id: experiment,
            names: vec!["rmse_w".into()],
            units: String::new(),
        })
        .await;
    assert_invalid_argument(bad, "names");
    app.stop().await;
}

/// A Monte Carlo experiment (issue 13): three PID samples of the noisy preset (so each has its
/// own seed) with the ROV's mass drawn, waited for.
async fn monte_carlo(app: &TestApp) -> (String, Vec<String>) {
    let response = app
        .post_json(
            "/v1/experiments",
            &json!({
                "preset": "paper-noise",
                "controller": "pid",
                "runs": [{"label": "PID", "overrides": {"simulation": {"duration_s": 40.0}}}],
                "monte_carlo": {
                    "runs": 3,
                    "seed": 11,
                    "vary": [{"path": "/vehicle/mass_kg", "distribution": "uniform",
                              "low": 97.5, "high": 99.5}]
                }
            }),
        )
        .await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    let ids: Vec<String> = body["run_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap().to_string())
        .collect();
    for id in &ids {
        app.wait_until_ended(id).await;
    }
    (body["id"].as_str().unwrap().to_string(), ids)
}

#[tokio::test]
async fn a_monte_carlo_experiment_exports_its_seeds_draws_and_statistics() {
    let app = spawn_app().await;
    let (experiment, ids) = monte_carlo(&app).await;
    // Each row's seed and drawn mass are its scenario's.
    let mut seeds = Vec::new();
    let mut masses = Vec::new();
    for id in &ids {
        let run = app.get_json(&format!("/v1/runs/{id}")).await;
        seeds.push(run["scenario"]["seed"].as_u64().expect("a seed"));
        masses.push(run["scenario"]["vehicle"]["mass_kg"].as_f64().unwrap());
    }
    assert!(masses.windows(2).all(|w| w[0] != w[1]), "{masses:?}");
    let path = format!("/v1/experiments/{experiment}/metrics?names=rmse_z");
    let json = app.get_json(&path).await;
    let rows = json["rows"].as_array().unwrap();
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["id"], ids[i].as_str());
        assert_eq!(row["seed"].as_u64(), Some(seeds[i]));
        assert_eq!(row["parameters"], json!({"/vehicle/mass_kg": masses[i]}));
    }
    let csv = app
        .get(&format!("{path}&format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let columns = csv_columns(&csv);
    let headers: Vec<&str> = columns.iter().map(|(h, _)| h.as_str()).collect();
    assert_eq!(
        headers,
        [
            "id",
            "label",
            "controller",
            "status",
            "tags",
            "seed",
            "/vehicle/mass_kg",
            "rmse_z"
        ]
    );
    let parquet = read_parquet(
        bytes(
            &app,
            &format!("/v1/experiments/{experiment}/metrics?format=parquet"),
            "application/vnd.apache.parquet",
        )
        .await,
    );
    assert_eq!(parquet.num_rows(), ids.len());
    let seed = parquet
        .column_by_name("seed")
        .unwrap()
        .as_any()
        .downcast_ref::<arrow_array::UInt64Array>()
        .unwrap();
    assert_eq!(seed.values().to_vec(), seeds);
    assert_eq!(
        floats(&parquet, "/vehicle/mass_kg"),
        masses.iter().map(|m| Some(m.to_bits())).collect::<Vec<_>>()
    );
    assert_eq!(floats(&parquet, "rmse_z"), csv_floats(&columns[7].1));

    // The statistics table: rows by metric and stat, one column of samples.
    let table = app
        .get_json(&format!("/v1/experiments/{experiment}/table"))
        .await;
    let batch = read_arrow(
        &bytes(
            &app,
            &format!("/v1/experiments/{experiment}/table?format=arrow"),
            "application/vnd.apache.arrow.stream",
        )
        .await,
    );
    let metadata = batch.schema().metadata().clone();
    assert_eq!(metadata["samples_per_column"], "3");
    assert_eq!(metadata["status"], "complete");
    assert_eq!(
        serde_json::from_str::<Vec<String>>(&metadata["run_ids"]).unwrap(),
        ids
    );
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(batch.num_rows(), rows.len());
    let stats: Vec<String> = rows
        .iter()
        .map(|r| r["stat"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(strings(&batch, "stat"), stats);
    let expected: Vec<Option<u64>> = rows
        .iter()
        .map(|r| r["values"][0].as_f64().map(f64::to_bits))
        .collect();
    assert_eq!(floats(&batch, "PID"), expected);
    app.stop().await;
}
