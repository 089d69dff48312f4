//! Exports for analysis: traces, comparison tables and metric columns as Apache Arrow record
//! batches, written as Arrow IPC (stream format) or Parquet. Values are the ones the JSON and
//! CSV answers carry, bit for bit (a JSON `null` is an Arrow null).

use std::collections::HashMap;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow_schema::{DataType, Field, Schema};

use super::ServiceError;
use super::metric_columns::MetricColumns;
use super::views::{Comparison, TraceData};
use rovlab_sim::experiment::table::Units;

/// The binary formats of an export.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    /// Arrow IPC, stream format (`pyarrow.ipc.open_stream`).
    ArrowIpc,
    Parquet,
}

impl ExportFormat {
    pub fn content_type(self) -> &'static str {
        match self {
            ExportFormat::ArrowIpc => "application/vnd.apache.arrow.stream",
            ExportFormat::Parquet => "application/vnd.apache.parquet",
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            ExportFormat::ArrowIpc => "arrows",
            ExportFormat::Parquet => "parquet",
        }
    }
}

fn units_name(units: Units) -> &'static str {
    if units == Units::Paper { "paper" } else { "si" }
}

fn arrow_error(error: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(format!("arrow export: {error}"))
}

/// A trace: one non-null Float64 column per channel, in the order asked for. The schema's
/// metadata holds the run id and where the rows lie in the stored trace.
pub fn trace_batch(data: &TraceData) -> Result<RecordBatch, ServiceError> {
    let fields: Vec<Field> = data
        .channels
        .iter()
        .map(|(name, _)| Field::new(name, DataType::Float64, false))
        .collect();
    let metadata = HashMap::from([
        ("run_id".to_string(), data.run_id.clone()),
        ("total_rows".to_string(), data.total_rows.to_string()),
        ("first_row".to_string(), data.first_row.to_string()),
        ("selected_rows".to_string(), data.selected_rows.to_string()),
        ("downsampled".to_string(), data.downsampled.to_string()),
    ]);
    let columns: Vec<ArrayRef> = data
        .channels
        .iter()
        .map(|(_, values)| Arc::new(Float64Array::from(values.clone())) as ArrayRef)
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    RecordBatch::try_new(schema, columns).map_err(arrow_error)
}

/// A comparison table: `metric` (and `stat` in a Monte Carlo table) and `label` columns, then
/// one nullable Float64 column per table column, its heading in the field's metadata under
/// `label`. A table of single runs names its columns by run id (headings may repeat across
/// experiments); a Monte Carlo table, whose columns are each many runs, by heading. The schema's
/// metadata holds `units`, `status`, `run_ids` and `unfinished_run_ids` (JSON lists) and
/// `samples_per_column` (Monte Carlo).
pub fn table_batch(comparison: &Comparison) -> Result<RecordBatch, ServiceError> {
    let table = &comparison.table;
    let by_run =
        comparison.samples_per_column.is_none() && comparison.run_ids.len() == table.columns.len();
    let mut fields = vec![Field::new("metric", DataType::Utf8, false)];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(StringArray::from_iter_values(
        table.rows.iter().map(|row| row.metric.as_str()),
    ))];
    if table.rows.iter().any(|row| row.stat.is_some()) {
        fields.push(Field::new("stat", DataType::Utf8, true));
        columns.push(Arc::new(StringArray::from_iter(
            table.rows.iter().map(|row| row.stat.as_deref()),
        )));
    }
    fields.push(Field::new("label", DataType::Utf8, false));
    columns.push(Arc::new(StringArray::from_iter_values(
        table.rows.iter().map(|row| row.label.as_str()),
    )));
    for (i, heading) in table.columns.iter().enumerate() {
        let name = if by_run {
            &comparison.run_ids[i]
        } else {
            heading
        };
        fields.push(
            Field::new(name, DataType::Float64, true)
                .with_metadata(HashMap::from([("label".to_string(), heading.clone())])),
        );
        let values: Float64Array = table
            .rows
            .iter()
            .map(|row| row.values[i].filter(|v| v.is_finite()))
            .collect();
        columns.push(Arc::new(values));
    }
    let json_list = |ids: &[String]| serde_json::to_string(ids).unwrap_or_default();
    let mut metadata = HashMap::from([
        (
            "units".to_string(),
            units_name(comparison.units).to_string(),
        ),
        ("status".to_string(), comparison.status().to_string()),
        ("run_ids".to_string(), json_list(&comparison.run_ids)),
        (
            "unfinished_run_ids".to_string(),
            json_list(&comparison.unfinished_run_ids),
        ),
    ]);
    if let Some(samples) = comparison.samples_per_column {
        metadata.insert("samples_per_column".to_string(), samples.to_string());
    }
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    RecordBatch::try_new(schema, columns).map_err(arrow_error)
}

/// Metric columns: one row per run with `id`, `label`, `controller`, `status`, `tags` (a list),
/// `seed` (when a run has one), one Float64 column per parameter its label names, and the
/// metrics (nullable Float64, in the order asked for).
pub fn metrics_batch(columns: &MetricColumns) -> Result<RecordBatch, ServiceError> {
    let rows = &columns.rows;
    let text = |pick: fn(&super::metric_columns::MetricRunRow) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(pick)))
    };
    let mut fields = vec![
        Field::new("id", DataType::Utf8, false),
        Field::new("label", DataType::Utf8, false),
        Field::new("controller", DataType::Utf8, false),
        Field::new("status", DataType::Utf8, false),
    ];
    let mut arrays: Vec<ArrayRef> = vec![
        text(|row| &row.id),
        text(|row| &row.label),
        text(|row| &row.controller),
        text(|row| row.status.as_str()),
    ];
    let mut tags = ListBuilder::new(StringBuilder::new());
    for row in rows {
        for tag in &row.tags {
            tags.values().append_value(tag);
        }
        tags.append(true);
    }
    let tags = tags.finish();
    fields.push(Field::new("tags", tags.data_type().clone(), false));
    arrays.push(Arc::new(tags));
    if columns.has_seed() {
        fields.push(Field::new("seed", DataType::UInt64, true));
        arrays.push(Arc::new(UInt64Array::from(
            rows.iter().map(|row| row.seed).collect::<Vec<_>>(),
        )));
    }
    for (name, values) in columns.parameter_columns() {
        fields.push(Field::new(name, DataType::Float64, true));
        arrays.push(Arc::new(Float64Array::from(values)));
    }
    for (i, name) in columns.names.iter().enumerate() {
        fields.push(Field::new(name, DataType::Float64, true));
        let values: Float64Array = rows.iter().map(|row| row.values[i]).collect();
        arrays.push(Arc::new(values));
    }
    let metadata = HashMap::from([
        ("experiment_id".to_string(), columns.experiment_id.clone()),
        ("units".to_string(), units_name(columns.units).to_string()),
    ]);
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    RecordBatch::try_new(schema, arrays).map_err(arrow_error)
}

/// Writes one record batch as Arrow IPC (stream format) or Parquet.
pub fn encode(batch: &RecordBatch, format: ExportFormat) -> Result<Vec<u8>, ServiceError> {
    let mut out = Vec::new();
    match format {
        ExportFormat::ArrowIpc => {
            let mut writer = arrow_ipc::writer::StreamWriter::try_new(&mut out, &batch.schema())
                .map_err(arrow_error)?;
            writer.write(batch).map_err(arrow_error)?;
            writer.finish().map_err(arrow_error)?;
        }
        ExportFormat::Parquet => {
            let mut writer = parquet::arrow::ArrowWriter::try_new(&mut out, batch.schema(), None)
                .map_err(arrow_error)?;
            writer.write(batch).map_err(arrow_error)?;
            writer.close().map_err(arrow_error)?;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::RunStatus;
    use crate::service::metric_columns::MetricRunRow;

    fn read_ipc(bytes: &[u8]) -> RecordBatch {
        let mut reader =
            arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None).unwrap();
        reader.next().unwrap().unwrap()
    }

    #[test]
    fn a_trace_survives_arrow_ipc_bit_for_bit() {
        let values = vec![0.1, -0.0, f64::NAN, 1e-310, f64::MAX];
        let data = TraceData {
            run_id: "run-1".into(),
            total_rows: 5,
            first_row: 0,
            selected_rows: 5,
            downsampled: false,
            channels: vec![
                ("t".into(), vec![0.0, 0.01, 0.02, 0.03, 0.04]),
                ("x".into(), values.clone()),
            ],
        };
        let batch =
            read_ipc(&encode(&trace_batch(&data).unwrap(), ExportFormat::ArrowIpc).unwrap());
        assert_eq!(batch.schema().metadata()["run_id"], "run-1");
        let x = batch
            .column_by_name("x")
            .unwrap()
            .as_any()
            .downcast_ref::<Float64Array>()
            .unwrap();
        let bits: Vec<u64> = x.values().iter().map(|v| v.to_bits()).collect();
        assert_eq!(bits, values.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    }

    #[test]
    fn metric_columns_carry_seed_and_label_parameters_when_present() {
        let row = |id: &str, label: &str, seed: Option<u64>, value: Option<f64>| MetricRunRow {
            id: id.into(),
            label: label.into(),
            controller: "PID".into(),
            status: RunStatus::Done,
            tags: vec!["mc".into()],
            seed,
            drawn: Vec::new(),
            values: vec![value],
        };
        let columns = MetricColumns {
            experiment_id: "exp-1".into(),
            units: Units::Si,
            names: vec!["rmse_z".into()],
            rows: vec![
                row("a", "kp=1.5", Some(7), Some(0.25)),
                row("b", "kp=2", None, None),
            ],
        };
        let batch = metrics_batch(&columns).unwrap();
        let names: Vec<String> = batch
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        assert_eq!(
            names,
            [
                "id",
                "label",
                "controller",
                "status",
                "tags",
                "seed",
                "kp",
                "rmse_z"
            ]
        );
        let bytes = encode(&batch, ExportFormat::Parquet).unwrap();
        let mut reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            axum::body::Bytes::from(bytes),
        )
        .unwrap()
        .build()
        .unwrap();
        let read = reader.next().unwrap().unwrap();
        let rmse = read
            .column_by_name("rmse_z")
            .unwrap()
            .as_any()
            .downcast_ref::<Float64Array>()
            .unwrap();
        assert_eq!(rmse.value(0), 0.25);
        assert!(rmse.is_null(1));
        let kp = read
            .column_by_name("kp")
            .unwrap()
            .as_any()
            .downcast_ref::<Float64Array>()
            .unwrap();
        assert_eq!((kp.value(0), kp.value(1)), (1.5, 2.0));

        let without = MetricColumns {
            rows: vec![row("a", "PID", None, Some(1.0))],
            ..columns
        };
        let names: Vec<String> = metrics_batch(&without)
            .unwrap()
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        assert_eq!(
            names,
            ["id", "label", "controller", "status", "tags", "rmse_z"]
        );
    }
}
