//! The JSON answer of the metric columns, serialised straight from [`MetricColumns`]: the same
//! bytes as serialising [`MetricColumnsJson`](super::export::MetricColumnsJson) (the schema the
//! OpenAPI document shows; a test holds the two equal), without building a map and copying every
//! string of each of 10 000 rows first.

use serde::Serialize;
use serde::ser::{SerializeMap, SerializeSeq, SerializeStruct, Serializer};

use rovlab_sim::experiment::table::Units;

use crate::service::metric_columns::{MetricColumns, MetricRunRow, label_parameter_words};

/// The metric columns as JSON bytes.
pub fn metrics_json(columns: &MetricColumns) -> Vec<u8> {
    let mut out = Vec::with_capacity(256 + columns.rows.len() * 256);
    // Writing to a Vec fails only if a Serialize impl does, and these do not.
    let _ = serde_json::to_writer(&mut out, &ColumnsView::new(columns));
    out
}

/// The columns with the order their metrics are written in (by name, as a map sorts them).
struct ColumnsView<'a> {
    columns: &'a MetricColumns,
    metric_order: Vec<usize>,
}

impl<'a> ColumnsView<'a> {
    fn new(columns: &'a MetricColumns) -> Self {
        let mut metric_order: Vec<usize> = (0..columns.names.len()).collect();
        metric_order.sort_by(|&a, &b| columns.names[a].cmp(&columns.names[b]));
        ColumnsView {
            columns,
            metric_order,
        }
    }
}

impl Serialize for ColumnsView<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let columns = self.columns;
        let mut object = serializer.serialize_struct("MetricColumnsJson", 4)?;
        object.serialize_field("experiment_id", &columns.experiment_id)?;
        let units = if columns.units == Units::Paper {
            "paper"
        } else {
            "si"
        };
        object.serialize_field("units", units)?;
        object.serialize_field("names", &columns.names)?;
        object.serialize_field("rows", &RowsView(self))?;
        object.end()
    }
}

struct RowsView<'a>(&'a ColumnsView<'a>);

impl Serialize for RowsView<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let view = self.0;
        let mut rows = serializer.serialize_seq(Some(view.columns.rows.len()))?;
        for row in &view.columns.rows {
            rows.serialize_element(&RowView { view, row })?;
        }
        rows.end()
    }
}

struct RowView<'a> {
    view: &'a ColumnsView<'a>,
    row: &'a MetricRunRow,
}

impl Serialize for RowView<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let row = self.row;
        let mut object = serializer.serialize_struct("MetricRowJson", 8)?;
        object.serialize_field("id", &row.id)?;
        object.serialize_field("label", &row.label)?;
        object.serialize_field("controller", &row.controller)?;
        object.serialize_field("status", &row.status)?;
        object.serialize_field("tags", &row.tags)?;
        object.serialize_field("seed", &row.seed)?;
        object.serialize_field("parameters", &ParametersView(sorted_parameters(row)))?;
        object.serialize_field("metrics", &MetricsView(self))?;
        object.end()
    }
}

/// A row's parameters as a map collected from [`MetricRunRow::parameters`] holds them: sorted by
/// name, the last value of a repeated name kept.
fn sorted_parameters(row: &MetricRunRow) -> Vec<(&str, f64)> {
    let mut parameters: Vec<(&str, f64)> = label_parameter_words(&row.label)
        .chain(
            row.drawn
                .iter()
                .map(|(name, value)| (name.as_str(), *value)),
        )
        .collect();
    // Stable: a repeated name's values stay in their order, so the last one is the map's.
    parameters.sort_by(|a, b| a.0.cmp(b.0));
    let mut kept: Vec<(&str, f64)> = Vec::with_capacity(parameters.len());
    for (name, value) in parameters {
        match kept.last_mut() {
            Some(last) if last.0 == name => last.1 = value,
            _ => kept.push((name, value)),
        }
    }
    kept
}

struct ParametersView<'a>(Vec<(&'a str, f64)>);

impl Serialize for ParametersView<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (name, value) in &self.0 {
            map.serialize_entry(name, value)?;
        }
        map.end()
    }
}

struct MetricsView<'a>(&'a RowView<'a>);

impl Serialize for MetricsView<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let RowView { view, row } = self.0;
        let mut map = serializer.serialize_map(Some(view.metric_order.len()))?;
        for &i in &view.metric_order {
            map.serialize_entry(&view.columns.names[i], &row.values[i])?;
        }
        map.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::export::MetricColumnsJson;
    use crate::domain::RunStatus;

    fn row(id: &str, label: &str, seed: Option<u64>, drawn: Vec<(String, f64)>) -> MetricRunRow {
        MetricRunRow {
            id: id.into(),
            label: label.into(),
            controller: "PID".into(),
            status: RunStatus::Done,
            tags: vec!["a\"b".into(), "ü\n".into()],
            seed,
            drawn,
            values: vec![Some(0.1 + 0.2), None, Some(-1.5e-300), Some(f64::MAX)],
        }
    }

    #[test]
    fn the_json_is_the_bytes_of_the_schema_struct() {
        let columns = MetricColumns {
            experiment_id: "exp-\u{1}x".into(),
            units: Units::Paper,
            // Not in name order, so the maps sort them.
            names: ["rmse_z", "iae_x", "zeta", "alpha"]
                .map(String::from)
                .to_vec(),
            rows: vec![
                row(
                    "r1",
                    "payload.mass_kg=10.5 PID b=2 a=1 b=3 c=inf",
                    Some(u64::MAX),
                    vec![],
                ),
                row(
                    "r2",
                    "MF-HOSMC",
                    None,
                    vec![("/payload/mass_kg".into(), 7.25), ("/a".into(), -0.0)],
                ),
                row("r3", "x=1e-7 x=NaN", Some(0), vec![("x".into(), 2.0)]),
            ],
        };
        let expected = serde_json::to_vec(&MetricColumnsJson::from(columns.clone())).unwrap();
        assert_eq!(
            String::from_utf8(metrics_json(&columns)).unwrap(),
            String::from_utf8(expected).unwrap()
        );
        let empty = MetricColumns {
            rows: vec![],
            units: Units::Si,
            ..columns
        };
        assert_eq!(
            metrics_json(&empty),
            serde_json::to_vec(&MetricColumnsJson::from(empty)).unwrap()
        );
    }
}
