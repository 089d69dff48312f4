//! REST for analysis: the metric columns of an experiment (`/v1/experiments/{id}/metrics`) as
//! JSON, CSV, Arrow IPC or Parquet, and the binary answers the trace and table routes give for
//! `format=arrow|parquet`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use axum::{Router, routing::get};
use serde::{Deserialize, Serialize};

use rovlab_sim::experiment::table::Units;

use super::error::{ApiError, Problem};
use super::extract::ApiPath;
use super::rest::Params;
use crate::domain::RunStatus;
use crate::service::export::{self, ExportFormat};
use crate::service::{MetricColumns, MetricColumnsRequest, Service, ServiceError};

/// `format=arrow` or `format=parquet`; any other value is for the route's own formats.
pub fn binary_format(text: Option<&str>) -> Option<ExportFormat> {
    match text? {
        "arrow" => Some(ExportFormat::ArrowIpc),
        "parquet" => Some(ExportFormat::Parquet),
        _ => None,
    }
}

/// An encoded export with its media type and a file name to save it under.
pub fn binary_response(bytes: Vec<u8>, format: ExportFormat, stem: &str) -> Response {
    let mut response = (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(format.content_type()),
        )],
        bytes,
    )
        .into_response();
    let disposition = format!("attachment; filename=\"{stem}.{}\"", format.extension());
    if let Ok(value) = HeaderValue::from_str(&disposition) {
        response
            .headers_mut()
            .insert(header::CONTENT_DISPOSITION, value);
    }
    response
}

/// The bytes of an export (an Arrow IPC stream or a Parquet file): `string`, format `binary`.
pub struct BinaryExport;

impl utoipa::PartialSchema for BinaryExport {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, SchemaFormat, Type};
        ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
            .into()
    }
}

impl utoipa::ToSchema for BinaryExport {}

pub fn router() -> Router<Service> {
    Router::new().route("/v1/experiments/{id}/metrics", get(experiment_metrics))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MetricsQuery {
    /// Comma-separated metric names (rmse_z, rms_thrust_rate_4, ...); default all.
    names: Option<String>,
    /// si (default) | paper
    #[param(pattern = "^(si|paper)$")]
    units: Option<String>,
    /// json (default) | csv | arrow (Arrow IPC stream) | parquet
    #[param(pattern = "^(json|csv|arrow|parquet)$")]
    format: Option<String>,
}

/// One run's row of metric columns.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct MetricRowJson {
    id: String,
    label: String,
    controller: String,
    status: RunStatus,
    tags: Vec<String>,
    /// The scenario's seed; null when it has none.
    seed: Option<u64>,
    /// The numeric `name=value` words of the label (sweep points, drawn parameters).
    parameters: BTreeMap<String, f64>,
    /// The named metrics; null where the run has none (not ended, or not finite).
    metrics: BTreeMap<String, Option<f64>>,
}

/// The named metrics of every run of an experiment, one row per run in the experiment's order.
/// The answer's schema; [`super::metric_json`] writes the same bytes straight from the columns.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct MetricColumnsJson {
    experiment_id: String,
    units: String,
    names: Vec<String>,
    rows: Vec<MetricRowJson>,
}

impl From<MetricColumns> for MetricColumnsJson {
    fn from(columns: MetricColumns) -> Self {
        let names = columns.names;
        MetricColumnsJson {
            experiment_id: columns.experiment_id,
            units: if columns.units == Units::Paper {
                "paper"
            } else {
                "si"
            }
            .into(),
            rows: columns
                .rows
                .into_iter()
                .map(|row| MetricRowJson {
                    parameters: row.parameters().into_iter().collect(),
                    metrics: names.iter().cloned().zip(row.values).collect(),
                    id: row.id,
                    label: row.label,
                    controller: row.controller,
                    status: row.status,
                    tags: row.tags,
                    seed: row.seed,
                })
                .collect(),
            names,
        }
    }
}

/// Appends `text` as a CSV field: quoted (quotes doubled) when it holds a separator or a quote.
fn push_csv_field(out: &mut String, text: &str) {
    if text.contains([',', '"', '\n', '\r']) {
        out.push('"');
        out.push_str(&text.replace('"', "\"\""));
        out.push('"');
    } else {
        out.push_str(text);
    }
}

/// Appends a cell: the value's shortest round-trip decimal, nothing for a null.
fn push_cell(out: &mut String, value: Option<impl std::fmt::Display>) {
    if let Some(value) = value {
        let _ = write!(out, "{value}");
    }
}

/// CSV with full precision (shortest round-trip decimal): `id,label,controller,status,tags`,
/// then `seed` and the label's parameters when present, then the metrics. Tags are joined by
/// `;`; empty cells are nulls. Written cell by cell into one buffer.
pub fn metrics_csv(columns: &MetricColumns) -> String {
    let parameters = columns.parameter_columns();
    let seed = columns.has_seed();
    let mut header = vec!["id", "label", "controller", "status", "tags"];
    if seed {
        header.push("seed");
    }
    header.extend(parameters.iter().map(|(name, _)| name.as_str()));
    header.extend(columns.names.iter().map(String::as_str));
    let mut out = String::with_capacity(64 + columns.rows.len() * 128);
    for (i, name) in header.into_iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        push_csv_field(&mut out, name);
    }
    out.push('\n');
    let mut tags = String::new();
    for (i, row) in columns.rows.iter().enumerate() {
        push_csv_field(&mut out, &row.id);
        out.push(',');
        push_csv_field(&mut out, &row.label);
        out.push(',');
        push_csv_field(&mut out, &row.controller);
        out.push(',');
        out.push_str(row.status.as_str());
        out.push(',');
        tags.clear();
        for (k, tag) in row.tags.iter().enumerate() {
            if k > 0 {
                tags.push(';');
            }
            tags.push_str(tag);
        }
        push_csv_field(&mut out, &tags);
        if seed {
            out.push(',');
            push_cell(&mut out, row.seed);
        }
        for (_, values) in &parameters {
            out.push(',');
            push_cell(&mut out, values[i]);
        }
        for &value in &row.values {
            out.push(',');
            push_cell(&mut out, value);
        }
        out.push('\n');
    }
    out
}

/// The named metrics of every run of an experiment (for plots and analysis): one row per run
/// with its id, label, controller, status, tags, seed and label parameters.
#[utoipa::path(
    get, path = "/v1/experiments/{id}/metrics", params(("id" = String, Path), MetricsQuery),
    responses(
        (status = 200, description = "The rows (format=json), or CSV, Arrow IPC (stream) or Parquet", content((MetricColumnsJson = "application/json"), (String = "text/csv"), (BinaryExport = "application/vnd.apache.arrow.stream"), (BinaryExport = "application/vnd.apache.parquet"))),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "An unknown metric name, units or format", body = Problem, content_type = "application/problem+json")
    )
)]
pub async fn experiment_metrics(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
    Params(query): Params<MetricsQuery>,
) -> Result<Response, ApiError> {
    let format = query.format.as_deref().unwrap_or_default();
    if !matches!(format, "" | "json" | "csv" | "arrow" | "parquet") {
        return Err(
            ServiceError::invalid("format", "must be one of: json, csv, arrow, parquet").into(),
        );
    }
    let names = query
        .names
        .as_deref()
        .unwrap_or_default()
        .split(',')
        .map(str::trim)
        .filter(|name| !name.is_empty())
        .map(str::to_string)
        .collect();
    let columns = service
        .metric_columns(MetricColumnsRequest {
            experiment_id: id.clone(),
            names,
            units: query.units,
        })
        .await?;
    Ok(match format {
        "csv" => (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/csv; charset=utf-8"),
            )],
            metrics_csv(&columns),
        )
            .into_response(),
        "arrow" | "parquet" => {
            let format = binary_format(Some(format)).unwrap_or(ExportFormat::ArrowIpc);
            let bytes = export::encode(&export::metrics_batch(&columns)?, format)?;
            binary_response(bytes, format, &format!("{id}-metrics"))
        }
        _ => (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            )],
            super::metric_json::metrics_json(&columns),
        )
            .into_response(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::metric_columns::MetricRunRow;

    #[test]
    fn csv_cells_are_quoted_where_needed_and_empty_for_nulls() {
        let row = |id: &str, label: &str, seed, values| MetricRunRow {
            id: id.into(),
            label: label.into(),
            controller: "PID".into(),
            status: RunStatus::Failed,
            tags: vec!["a,b".into(), "c".into()],
            seed,
            drawn: vec![],
            values,
        };
        let columns = MetricColumns {
            experiment_id: "e".into(),
            units: Units::Si,
            names: vec!["rmse_z".into(), "iae\"x".into()],
            rows: vec![
                row("r1", "k=0.1 m=2", Some(u64::MAX), vec![Some(1e-7), None]),
                row(
                    "r\"2",
                    "m=2.5e3 plain",
                    None,
                    vec![Some(0.1 + 0.2), Some(-2.0)],
                ),
            ],
        };
        assert_eq!(
            metrics_csv(&columns),
            "id,label,controller,status,tags,seed,k,m,rmse_z,\"iae\"\"x\"\n\
             r1,k=0.1 m=2,PID,failed,\"a,b;c\",18446744073709551615,0.1,2,0.0000001,\n\
             \"r\"\"2\",m=2.5e3 plain,PID,failed,\"a,b;c\",,,2500,0.30000000000000004,-2\n"
        );
    }
}
