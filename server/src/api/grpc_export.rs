//! gRPC for analysis: metric columns, and the Arrow IPC exports of traces, comparison tables and
//! metric columns (the bodies of the `Experiments` methods that [`super::grpc`] delegates here).

use tonic::Status;

use super::error::to_status;
use crate::pb;
use crate::service::export::{self, ExportFormat};
use crate::service::{
    ComparisonRequest, MetricColumns, MetricColumnsRequest, Service, ServiceError, TraceRequest,
};

fn optional(text: String) -> Option<String> {
    (!text.is_empty()).then_some(text)
}

fn columns_request(message: pb::GetMetricColumnsRequest) -> MetricColumnsRequest {
    MetricColumnsRequest {
        experiment_id: message.experiment_id,
        names: message.names,
        units: optional(message.units),
    }
}

fn columns_pb(columns: MetricColumns) -> pb::MetricColumns {
    let units = if columns.units == rovlab_sim::experiment::table::Units::Paper {
        "paper"
    } else {
        "si"
    };
    pb::MetricColumns {
        experiment_id: columns.experiment_id,
        units: units.into(),
        names: columns.names,
        rows: columns
            .rows
            .into_iter()
            .map(|row| pb::MetricRunRow {
                parameters: row.parameters().into_iter().collect(),
                status: super::grpc::status_pb(row.status),
                values: row
                    .values
                    .into_iter()
                    .map(|v| v.unwrap_or(f64::NAN))
                    .collect(),
                id: row.id,
                label: row.label,
                controller: row.controller,
                tags: row.tags,
                seed: row.seed,
            })
            .collect(),
    }
}

fn arrow_pb(bytes: Vec<u8>) -> pb::ArrowData {
    pb::ArrowData { arrow_ipc: bytes }
}

pub async fn metric_columns(
    service: &Service,
    message: pb::GetMetricColumnsRequest,
) -> Result<pb::MetricColumns, Status> {
    let columns = service
        .metric_columns(columns_request(message))
        .await
        .map_err(to_status)?;
    Ok(columns_pb(columns))
}

pub async fn export_metric_columns(
    service: &Service,
    message: pb::GetMetricColumnsRequest,
) -> Result<pb::ArrowData, Status> {
    let columns = service
        .metric_columns(columns_request(message))
        .await
        .map_err(to_status)?;
    let batch = export::metrics_batch(&columns).map_err(to_status)?;
    export::encode(&batch, ExportFormat::ArrowIpc)
        .map(arrow_pb)
        .map_err(to_status)
}

pub async fn export_trace(
    service: &Service,
    message: pb::GetTraceRequest,
) -> Result<pb::ArrowData, Status> {
    let data = service
        .trace(
            &message.id,
            TraceRequest {
                channels: message.channels,
                from_s: message.from_s,
                to_s: message.to_s,
                max_points: message.max_points,
            },
        )
        .await
        .map_err(to_status)?;
    let batch = export::trace_batch(&data).map_err(to_status)?;
    export::encode(&batch, ExportFormat::ArrowIpc)
        .map(arrow_pb)
        .map_err(to_status)
}

pub async fn export_comparison(
    service: &Service,
    message: pb::GetComparisonRequest,
) -> Result<pb::ArrowData, Status> {
    let comparison = service
        .comparison(ComparisonRequest {
            experiment_id: optional(message.experiment_id),
            run_ids: message.run_ids,
            units: optional(message.units),
            paired: message.paired,
            columns: message.columns,
        })
        .await
        .map_err(|error| match error {
            ServiceError::Invalid { field, rule } if field.starts_with("runs") => {
                to_status(ServiceError::Invalid {
                    field: field.replacen("runs", "run_ids", 1),
                    rule,
                })
            }
            error => to_status(error),
        })?;
    let batch = export::table_batch(&comparison).map_err(to_status)?;
    export::encode(&batch, ExportFormat::ArrowIpc)
        .map(arrow_pb)
        .map_err(to_status)
}
