//! A comparison table (Table 1) as Markdown, CSV or JSON.

use crate::pb;

/// Output formats of a comparison table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum TableFormat {
    /// A Markdown table, one column per run, rows labelled with their units; a note under it
    /// while some runs have not finished.
    #[default]
    Md,
    /// `metric,<column>,...` with a header row, metrics by their key (`rmse_x`), values in SI or
    /// paper units at full precision; missing values are empty cells.
    Csv,
    /// `{"status": "complete", "columns": [...], "run_ids": [...], "unfinished_run_ids": [],
    /// "rows": [{"metric": ..., "values": [...]}]}`, missing values `null`.
    Json,
}

/// Formats `table` from its rows (not the server's pre-rendered `markdown`), so that labels with
/// a `|` such as `max |e_x| (m)` stay inside their cell.
pub fn format_table(table: &pb::ComparisonTable, format: TableFormat) -> String {
    match format {
        TableFormat::Md => markdown(table),
        TableFormat::Csv => csv(table),
        TableFormat::Json => {
            let mut json =
                serde_json::to_string_pretty(&json(table)).expect("JSON values serialise");
            json.push('\n');
            json
        }
    }
}

/// Table 1's number style, three decimals; values too small for that (a controller's time per
/// call) in scientific notation; `—` where a run has no such metric.
fn cell(value: f64) -> String {
    if value.is_nan() {
        "—".to_owned()
    } else if value != 0.0 && value.abs() < 5e-4 {
        format!("{value:.3e}")
    } else {
        format!("{value:.3}")
    }
}

/// A Monte Carlo table: its rows carry a statistic (`mean`, `p95`, ...), shown in its own column.
fn has_stats(table: &pb::ComparisonTable) -> bool {
    table.rows.iter().any(|row| !row.stat.is_empty())
}

/// A cell of `metric`: `unstable` reads `yes`/`no` as in the server's table.
fn metric_cell(metric: &str, value: f64) -> String {
    if metric == "unstable" && !value.is_nan() {
        if value != 0.0 { "yes" } else { "no" }.to_owned()
    } else {
        cell(value)
    }
}

fn markdown(table: &pb::ComparisonTable) -> String {
    let stats = has_stats(table);
    let mut out = String::new();
    out.push_str(if stats {
        "| metric | stat |"
    } else {
        "| metric |"
    });
    for column in &table.columns {
        out.push_str(&format!(" {} |", column.replace('|', "\\|")));
    }
    out.push_str(if stats { "\n|---|---|" } else { "\n|---|" });
    out.push_str(&"---:|".repeat(table.columns.len()));
    out.push('\n');
    for row in &table.rows {
        let name = if row.label.is_empty() {
            &row.metric
        } else {
            &row.label
        };
        out.push_str(&format!("| {} |", name.replace('|', "\\|")));
        if stats {
            out.push_str(&format!(" {} |", row.stat));
        }
        for value in &row.values {
            let text = if row.stat.is_empty() {
                metric_cell(&row.metric, *value)
            } else {
                cell(*value)
            };
            out.push_str(&format!(" {text} |"));
        }
        out.push('\n');
    }
    if table.status == "incomplete" {
        out.push_str(&format!(
            "\n_Incomplete: {} of {} runs have not finished; their columns are empty._\n",
            table.unfinished_run_ids.len(),
            table.run_ids.len()
        ));
    }
    out
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

fn csv(table: &pb::ComparisonTable) -> String {
    let stats = has_stats(table);
    let mut out = String::from(if stats { "metric,stat" } else { "metric" });
    for column in &table.columns {
        out.push(',');
        out.push_str(&csv_field(column));
    }
    out.push('\n');
    for row in &table.rows {
        out.push_str(&csv_field(&row.metric));
        if stats {
            out.push(',');
            out.push_str(&csv_field(&row.stat));
        }
        for value in &row.values {
            out.push(',');
            if !value.is_nan() {
                out.push_str(&value.to_string());
            }
        }
        out.push('\n');
    }
    out
}

fn json(table: &pb::ComparisonTable) -> serde_json::Value {
    let number = |value: &f64| {
        serde_json::Number::from_f64(*value)
            .map_or(serde_json::Value::Null, serde_json::Value::Number)
    };
    serde_json::json!({
        "status": table.status,
        "columns": table.columns,
        "run_ids": table.run_ids,
        "unfinished_run_ids": table.unfinished_run_ids,
        "units": table.units,
        "rows": table.rows.iter().map(|row| {
            let mut json = serde_json::json!({
                "metric": row.metric,
                "label": row.label,
                "values": row.values.iter().map(number).collect::<Vec<_>>(),
            });
            if !row.stat.is_empty() {
                json["stat"] = row.stat.clone().into();
            }
            json
        }).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_runs() -> pb::ComparisonTable {
        pb::ComparisonTable {
            columns: vec!["PID".into(), "MF-HOSMC".into()],
            run_ids: vec!["a".into(), "b".into()],
            rows: vec![
                pb::TableRow {
                    metric: "rmse_x".into(),
                    values: vec![3.525, 0.235],
                    label: "RMSE x (m)".into(),
                    stat: String::new(),
                },
                pb::TableRow {
                    metric: "mpc_solve_seconds_p99".into(),
                    values: vec![f64::NAN, 1.5e-4],
                    label: String::new(),
                    stat: String::new(),
                },
            ],
            units: "si".into(),
            ..pb::ComparisonTable::default()
        }
    }

    #[test]
    fn a_monte_carlo_table_shows_its_statistic_in_every_format() {
        let mut table = two_runs();
        table.rows.truncate(1);
        table.rows[0].stat = "p95".into();
        let md = format_table(&table, TableFormat::Md);
        assert!(
            md.starts_with("| metric | stat | PID | MF-HOSMC |\n|---|---|---:|"),
            "{md}"
        );
        assert!(md.contains("| RMSE x (m) | p95 | 3.525 |"), "{md}");
        let csv = format_table(&table, TableFormat::Csv);
        assert!(
            csv.starts_with("metric,stat,PID,MF-HOSMC\nrmse_x,p95,3.525,"),
            "{csv}"
        );
        let json = format_table(&table, TableFormat::Json);
        assert!(json.contains("\"stat\": \"p95\""), "{json}");
        assert!(!format_table(&two_runs(), TableFormat::Json).contains("\"stat\""));
    }

    #[test]
    fn markdown_has_a_column_per_run_and_a_dash_for_missing_metrics() {
        let text = format_table(&two_runs(), TableFormat::Md);
        assert!(text.starts_with("| metric | PID | MF-HOSMC |\n|---|---:|---:|\n"));
        assert!(text.contains("| RMSE x (m) | 3.525 | 0.235 |"));
        assert!(text.contains("| mpc_solve_seconds_p99 | — | 1.500e-4 |"));
    }

    #[test]
    fn the_unstable_row_reads_yes_or_no_as_on_the_server() {
        let mut table = two_runs();
        table.rows.push(pb::TableRow {
            metric: "unstable".into(),
            values: vec![0.0, 1.0],
            label: "Unstable?".into(),
            stat: String::new(),
        });
        let text = format_table(&table, TableFormat::Md);
        assert!(text.contains("| Unstable? | no | yes |"), "{text}");
        // A Monte Carlo table's unstable fraction is a number.
        table.rows.last_mut().unwrap().stat = "fraction".into();
        table.rows.last_mut().unwrap().values = vec![0.0, 0.25];
        let text = format_table(&table, TableFormat::Md);
        assert!(
            text.contains("| Unstable? | fraction | 0.000 | 0.250 |"),
            "{text}"
        );
    }

    #[test]
    fn a_bar_in_a_label_is_escaped_in_markdown() {
        let mut table = two_runs();
        table.rows[0].label = "max |e_x| (m)".into();
        table.markdown = "| stale |".into();
        let text = format_table(&table, TableFormat::Md);
        assert!(text.contains("| max \\|e_x\\| (m) | 3.525 |"), "{text}");
    }

    #[test]
    fn csv_keeps_full_precision_and_leaves_missing_values_empty() {
        let text = format_table(&two_runs(), TableFormat::Csv);
        assert_eq!(
            text,
            "metric,PID,MF-HOSMC\nrmse_x,3.525,0.235\nmpc_solve_seconds_p99,,0.00015\n"
        );
    }

    #[test]
    fn json_has_columns_and_rows_with_null_for_missing_values() {
        let value: serde_json::Value =
            serde_json::from_str(&format_table(&two_runs(), TableFormat::Json)).unwrap();
        assert_eq!(value["columns"][1], "MF-HOSMC");
        assert_eq!(value["rows"][0]["metric"], "rmse_x");
        assert!(value["rows"][1]["values"][0].is_null());
    }

    #[test]
    fn a_table_of_unfinished_runs_says_so_in_markdown_and_json() {
        let mut table = two_runs();
        table.status = "incomplete".into();
        table.unfinished_run_ids = vec!["b".into()];
        let text = format_table(&table, TableFormat::Md);
        assert!(
            text.ends_with(
                "\n_Incomplete: 1 of 2 runs have not finished; their columns are empty._\n"
            ),
            "{text}"
        );
        let value: serde_json::Value =
            serde_json::from_str(&format_table(&table, TableFormat::Json)).unwrap();
        assert_eq!(value["status"], "incomplete");
        assert_eq!(value["unfinished_run_ids"][0], "b");
        table.status = "complete".into();
        table.unfinished_run_ids.clear();
        assert!(!format_table(&table, TableFormat::Md).contains("Incomplete"));
    }
}
