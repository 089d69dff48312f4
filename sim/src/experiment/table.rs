//! Comparison tables in the layout of Table 1: one column per run, Table 1's rows first.

use std::fmt::Write as _;

use crate::experiment::metrics::Metrics;

/// Which units the table is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Units {
    /// SI: true RMS values (m, rad, N, N/s).
    Si,
    /// Table 1's own: ℓ2 norms, kN, per-sample differences.
    Paper,
}

impl Units {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "" | "si" => Some(Units::Si),
            "paper" => Some(Units::Paper),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    /// Metric key (`rmse_x`), as in the metrics JSON.
    pub metric: String,
    /// Human label with units (`RMSE x (m)`).
    pub label: String,
    /// Which statistic over Monte Carlo samples (`mean`, `std`, `p5`, `p50`, `p95`, `ci95`, ...);
    /// `None` in a table of single runs.
    pub stat: Option<String>,
    /// One per column; `None` when that run lacks the metric.
    pub values: Vec<Option<f64>>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonTable {
    pub columns: Vec<String>,
    pub rows: Vec<TableRow>,
}

/// Table 1's rows: (metric key, SI label, paper label).
pub(crate) fn table_one_rows() -> Vec<(String, String, String)> {
    table_one_rows_for(4, false)
}

/// Table 1's rows for a vehicle with `thrusters` thrusters, with roll and pitch rows when
/// `roll_pitch` (all six DOFs controlled).
pub(crate) fn table_one_rows_for(
    thrusters: usize,
    roll_pitch: bool,
) -> Vec<(String, String, String)> {
    let mut rows = vec![(
        "compute_seconds".to_string(),
        "t_comp (s)".to_string(),
        "t_comp (s)".to_string(),
    )];
    let mut dofs = vec![("x", "m"), ("y", "m"), ("z", "m"), ("psi", "rad")];
    if roll_pitch {
        dofs.extend([("phi", "rad"), ("theta", "rad")]);
    }
    for (dof, unit) in dofs {
        let name = match dof {
            "psi" => "ψ",
            "phi" => "φ",
            "theta" => "θ",
            _ => dof,
        };
        rows.push((
            format!("rmse_{dof}"),
            format!("RMSE {name} ({unit})"),
            format!("RMSE {name} ({unit})"),
        ));
    }
    for i in 1..=thrusters {
        rows.push((
            format!("rms_thrust_{i}"),
            format!("RMS f_t,{i} (N)"),
            format!("RMS f_t,{i} (kN)"),
        ));
    }
    for i in 1..=thrusters {
        rows.push((
            format!("rms_thrust_rate_{i}"),
            format!("RMS df_t,{i}/dt (N/s)"),
            format!("RMS df_t,{i}/dt (N/s)"),
        ));
    }
    rows.push(("unstable".into(), "Unstable?".into(), "Unstable?".into()));
    rows
}

/// Extra rows after Table 1's (SI only).
const EXTRA_ROWS: [(&str, &str); 12] = [
    ("max_abs_error_x", "max |e_x| (m)"),
    ("max_abs_error_y", "max |e_y| (m)"),
    ("max_abs_error_z", "max |e_z| (m)"),
    ("max_abs_error_psi", "max |e_ψ| (rad)"),
    ("saturated_fraction_1", "saturated fraction 1"),
    ("saturated_fraction_2", "saturated fraction 2"),
    ("saturated_fraction_3", "saturated fraction 3"),
    ("saturated_fraction_4", "saturated fraction 4"),
    ("max_abs_roll", "max |φ| (rad)"),
    ("max_abs_pitch", "max |θ| (rad)"),
    ("unstable_onset", "unstable onset (s)"),
    ("controller_seconds_mean", "controller time per call (s)"),
];

/// The heading of a run's column: its name (or label) with its controller, `kp/2=250 (PID)`, so
/// that two runs of one controller are told apart; the controller alone when the name says no
/// more than that (`PID`), and the name alone when it already names the controller.
pub fn column_heading(name: &str, controller: &str) -> String {
    let name = name.trim();
    let controller = controller.trim();
    if name.is_empty() || name.eq_ignore_ascii_case(controller) {
        controller.to_string()
    } else if controller.is_empty() || name.contains(controller) {
        name.to_string()
    } else {
        format!("{name} ({controller})")
    }
}

/// The headings with every repeat numbered (`PID`, `PID #2`), so that no two columns read alike.
pub fn distinct_headings(headings: Vec<String>) -> Vec<String> {
    let mut seen: Vec<(String, usize)> = Vec::new();
    headings
        .into_iter()
        .map(|heading| {
            let repeats = match seen.iter_mut().find(|(other, _)| *other == heading) {
                Some((_, count)) => {
                    *count += 1;
                    *count
                }
                None => {
                    seen.push((heading.clone(), 1));
                    1
                }
            };
            if repeats == 1 {
                heading
            } else {
                format!("{heading} #{repeats}")
            }
        })
        .collect()
}

/// The comparison of any set of runs, each `(label, metrics)`; equal labels are numbered
/// ([`distinct_headings`]).
pub fn comparison_table(runs: &[(String, &Metrics)], units: Units) -> ComparisonTable {
    let columns = distinct_headings(runs.iter().map(|(label, _)| label.clone()).collect());
    let thrusters = runs
        .iter()
        .map(|(_, m)| {
            (1..)
                .take_while(|k| m.values.contains_key(&format!("rms_thrust_{k}")))
                .count()
        })
        .max()
        .unwrap_or(4)
        .max(4);
    let roll_pitch = runs.iter().any(|(_, m)| m.values.contains_key("rmse_phi"));
    let mut rows: Vec<TableRow> = table_one_rows_for(thrusters, roll_pitch)
        .into_iter()
        .map(|(metric, si_label, paper_label)| {
            let values = runs
                .iter()
                .map(|(_, m)| match units {
                    Units::Si => m.values.get(&metric).copied(),
                    Units::Paper => m
                        .paper_units
                        .get(&metric)
                        .or_else(|| m.values.get(&metric))
                        .copied(),
                })
                .collect();
            let label = if units == Units::Si {
                si_label
            } else {
                paper_label
            };
            TableRow {
                metric,
                label,
                stat: None,
                values,
            }
        })
        .collect();
    rows.extend(EXTRA_ROWS.iter().map(|(metric, label)| {
        TableRow {
            metric: metric.to_string(),
            label: label.to_string(),
            stat: None,
            values: runs
                .iter()
                .map(|(_, m)| m.values.get(*metric).copied())
                .collect(),
        }
    }));
    ComparisonTable { columns, rows }
}

fn format_value(row: &TableRow, value: Option<f64>) -> String {
    match value {
        None => "–".into(),
        Some(v) if row.metric == "unstable" && row.stat.is_none() => {
            if v != 0.0 { "yes" } else { "no" }.into()
        }
        Some(v) if row.stat.as_deref() == Some("count") => format!("{v}"),
        Some(v) if v.is_nan() => "–".into(),
        Some(v) if v != 0.0 && (v.abs() >= 1e5 || v.abs() < 1e-3) => format!("{v:.3e}"),
        Some(v) => format!("{v:.3}"),
    }
}

impl ComparisonTable {
    /// A table of statistics over samples: its rows carry a `stat`, shown in a column of its own.
    pub fn has_stats(&self) -> bool {
        self.rows.iter().any(|row| row.stat.is_some())
    }

    pub fn to_markdown(&self) -> String {
        let mut out = String::new();
        let columns: Vec<String> = self.columns.iter().map(|c| c.replace('|', "\\|")).collect();
        let stats = self.has_stats();
        let (stat_head, stat_rule) = if stats { (" stat |", "---|") } else { ("", "") };
        let _ = writeln!(out, "| |{stat_head} {} |", columns.join(" | "));
        let _ = writeln!(
            out,
            "|---|{stat_rule}{}",
            "---:|".repeat(self.columns.len())
        );
        for row in &self.rows {
            let cells: Vec<String> = row.values.iter().map(|v| format_value(row, *v)).collect();
            let stat = if stats {
                format!(" {} |", row.stat.as_deref().unwrap_or(""))
            } else {
                String::new()
            };
            let _ = writeln!(
                out,
                "| {} |{stat} {} |",
                row.label.replace('|', "\\|"),
                cells.join(" | ")
            );
        }
        out
    }

    /// CSV with full precision; empty cells where a run lacks a metric. A table of statistics
    /// has a `stat` column after `metric`.
    pub fn to_csv(&self) -> String {
        let mut out = String::new();
        let quoted: Vec<String> = self.columns.iter().map(|c| csv_field(c)).collect();
        let stats = self.has_stats();
        let stat_head = if stats { "stat," } else { "" };
        let _ = writeln!(out, "metric,{stat_head}{}", quoted.join(","));
        for row in &self.rows {
            let cells: Vec<String> = row
                .values
                .iter()
                .map(|v| v.map_or(String::new(), |v| v.to_string()))
                .collect();
            let stat = if stats {
                format!("{},", row.stat.as_deref().unwrap_or(""))
            } else {
                String::new()
            };
            let _ = writeln!(out, "{},{stat}{}", row.metric, cells.join(","));
        }
        out
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_has_one_column_per_run_and_table_one_rows_first() {
        let mut a = Metrics::default();
        a.values.insert("rmse_x".into(), 0.04);
        a.paper_units.insert("rmse_x".into(), 3.5);
        let b = Metrics::default();
        let runs = vec![("PID".to_string(), &a), ("MPC".to_string(), &b)];
        let t = comparison_table(&runs, Units::Paper);
        assert_eq!(t.columns, vec!["PID", "MPC"]);
        assert_eq!(t.rows[0].metric, "compute_seconds");
        assert_eq!(t.rows[1].metric, "rmse_x");
        assert_eq!(t.rows[1].values, vec![Some(3.5), None]);
        assert_eq!(t.rows[13].metric, "unstable");
        let md = t.to_markdown();
        assert!(md.contains("| RMSE x (m) | 3.500 | – |"), "{md}");
        assert!(t.to_csv().starts_with("metric,PID,MPC\n"));
        assert!(
            md.contains("| max \\|e_x\\| (m) |"),
            "pipes in labels are escaped: {md}"
        );
    }

    #[test]
    fn headings_name_the_run_with_its_controller() {
        assert_eq!(column_heading("PID", "PID"), "PID");
        assert_eq!(column_heading("", "MPC"), "MPC");
        assert_eq!(column_heading("kp/2=250", "PID"), "kp/2=250 (PID)");
        assert_eq!(column_heading("tuned PID", "PID"), "tuned PID");
    }

    #[test]
    fn equal_headings_are_numbered_so_no_two_columns_read_alike() {
        let a = Metrics::default();
        let runs = vec![
            ("PID".to_string(), &a),
            ("MPC".to_string(), &a),
            ("PID".to_string(), &a),
        ];
        let t = comparison_table(&runs, Units::Si);
        assert_eq!(t.columns, vec!["PID", "MPC", "PID #2"]);
        assert!(t.to_markdown().starts_with("| | PID | MPC | PID #2 |"));
    }
}
