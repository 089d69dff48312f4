//! REST for analysis: the metric columns of an experiment (`/v1/experiments/{id}/metrics`) as
//! JSON, CSV, Arrow IPC or Parquet, and the binary answers the trace and table routes give for
//! `format=arrow|parquet`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router, routing::get};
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

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// CSV with full precision (shortest round-trip decimal): `id,label,controller,status,tags`,
/// then `seed` and the label's parameters when present, then the metrics. Tags are joined by
/// `;`; empty cells are nulls.
pub fn metrics_csv(columns: &MetricColumns) -> String {
    let parameters = columns.parameter_columns();
    let seed = columns.has_seed();
    let mut header = vec!["id", "label", "controller", "status", "tags"];
    if seed {
        header.push("seed");
    }
    header.extend(parameters.iter().map(|(name, _)| name.as_str()));
    header.extend(columns.names.iter().map(String::as_str));
    let header: Vec<String> = header.into_iter().map(csv_field).collect();
    let mut out = String::with_capacity(64 + columns.rows.len() * 128);
    let _ = writeln!(out, "{}", header.join(","));
    let cell = |value: Option<f64>| value.map_or(String::new(), |v| v.to_string());
    for (i, row) in columns.rows.iter().enumerate() {
        let mut cells = vec![
            csv_field(&row.id),
            csv_field(&row.label),
            csv_field(&row.controller),
            row.status.as_str().to_string(),
            csv_field(&row.tags.join(";")),
        ];
        if seed {
            cells.push(row.seed.map_or(String::new(), |s| s.to_string()));
        }
        cells.extend(parameters.iter().map(|(_, values)| cell(values[i])));
        cells.extend(row.values.iter().map(|&v| cell(v)));
        let _ = writeln!(out, "{}", cells.join(","));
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
        _ => Json(MetricColumnsJson::from(columns)).into_response(),
    })
}
