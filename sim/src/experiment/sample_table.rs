//! Tables of Monte Carlo experiments: Table 1's metrics as statistics over each column's samples,
//! and the paired difference of two columns over their common samples.
//!
//! Statistics of a metric are computed over the column's stable samples (an unstable run's
//! errors measure its divergence, not its tracking); the rows `samples`, `stable_samples` (stat
//! `count`) and `unstable` (stat `fraction`) say how many that was. Definitions are in [`super::statistics`].

use crate::experiment::metrics::Metrics;
use crate::experiment::statistics::{SUMMARY_STATS, paired_difference, summarize};
use crate::experiment::table::{ComparisonTable, TableRow, Units, table_one_rows};

/// One column of a Monte Carlo table: its label and, per sample index, the run's metrics
/// (`None` while the run has none).
pub type SampleColumn<'a> = (String, Vec<Option<&'a Metrics>>);

/// A metric of one run in the table's units; `None` when absent or not finite.
fn value_of(metrics: &Metrics, metric: &str, units: Units) -> Option<f64> {
    let value = match units {
        Units::Si => metrics.values.get(metric),
        Units::Paper => metrics
            .paper_units
            .get(metric)
            .or_else(|| metrics.values.get(metric)),
    };
    value.copied().filter(|v| v.is_finite())
}

/// Table 1's metrics other than `unstable`, each `(metric, label)` in the table's units.
fn summarised_metrics(units: Units) -> Vec<(String, String)> {
    table_one_rows()
        .into_iter()
        .filter(|(metric, _, _)| metric != "unstable")
        .map(|(metric, si, paper)| (metric, if units == Units::Si { si } else { paper }))
        .collect()
}

/// The metrics a Monte Carlo table reads: Table 1's, `unstable` included.
pub fn sampled_metrics() -> Vec<String> {
    table_one_rows()
        .into_iter()
        .map(|(metric, _, _)| metric)
        .collect()
}

fn finite(value: f64) -> Option<f64> {
    value.is_finite().then_some(value)
}

fn row(metric: &str, label: &str, stat: &str, values: Vec<Option<f64>>) -> TableRow {
    TableRow {
        metric: metric.to_string(),
        label: label.to_string(),
        stat: Some(stat.to_string()),
        values,
    }
}

/// The per-column value of `metric` over the stable samples.
fn stable_values(samples: &[Option<&Metrics>], metric: &str, units: Units) -> Vec<f64> {
    samples
        .iter()
        .flatten()
        .filter(|m| !m.unstable())
        .filter_map(|m| value_of(m, metric, units))
        .collect()
}

/// For every Table-1 metric the rows mean, std, p5, p50, p95 and ci95 per column, then the
/// samples with metrics, the stable ones, and the unstable fraction.
pub fn monte_carlo_table(columns: &[SampleColumn<'_>], units: Units) -> ComparisonTable {
    let mut rows = Vec::new();
    for (metric, label) in summarised_metrics(units) {
        let summaries: Vec<_> = columns
            .iter()
            .map(|(_, samples)| summarize(&stable_values(samples, &metric, units)))
            .collect();
        for stat in SUMMARY_STATS {
            let values = summaries
                .iter()
                .map(|s| s.stat(stat).and_then(finite))
                .collect();
            rows.push(row(&metric, &label, stat, values));
        }
    }
    let done = |samples: &[Option<&Metrics>]| samples.iter().flatten().count();
    let unstable =
        |samples: &[Option<&Metrics>]| samples.iter().flatten().filter(|m| m.unstable()).count();
    rows.push(row(
        "samples",
        "samples with metrics",
        "count",
        columns.iter().map(|(_, s)| Some(done(s) as f64)).collect(),
    ));
    rows.push(row(
        "stable_samples",
        "stable samples",
        "count",
        columns
            .iter()
            .map(|(_, s)| Some((done(s) - unstable(s)) as f64))
            .collect(),
    ));
    rows.push(row(
        "unstable",
        "unstable fraction",
        "fraction",
        columns
            .iter()
            .map(|(_, s)| finite(unstable(s) as f64 / done(s) as f64))
            .collect(),
    ));
    ComparisonTable {
        columns: columns.iter().map(|(label, _)| label.clone()).collect(),
        rows,
    }
}

/// Columns `a`, `b` and `a − b`: for every Table-1 metric, the means over the samples where both
/// runs are stable and have it, the mean difference, its 95 % half-width and interval, and the
/// count of common samples.
pub fn paired_table(a: &SampleColumn<'_>, b: &SampleColumn<'_>, units: Units) -> ComparisonTable {
    let mut rows = Vec::new();
    let per_sample = |samples: &[Option<&Metrics>], metric: &str| -> Vec<Option<f64>> {
        samples
            .iter()
            .map(|m| {
                m.filter(|m| !m.unstable())
                    .and_then(|m| value_of(m, metric, units))
            })
            .collect()
    };
    for (metric, label) in summarised_metrics(units) {
        let d = paired_difference(&per_sample(&a.1, &metric), &per_sample(&b.1, &metric));
        let count = Some(d.count as f64);
        for (stat, values) in [
            ("mean", [finite(d.mean_a), finite(d.mean_b), finite(d.mean)]),
            ("ci95", [None, None, finite(d.ci95)]),
            ("ci95_low", [None, None, finite(d.low())]),
            ("ci95_high", [None, None, finite(d.high())]),
            ("count", [count, count, count]),
        ] {
            rows.push(row(&metric, &label, stat, values.to_vec()));
        }
    }
    ComparisonTable {
        columns: vec![a.0.clone(), b.0.clone(), format!("{} − {}", a.0, b.0)],
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(rmse_x: f64, unstable: bool) -> Metrics {
        let mut m = Metrics::default();
        m.values.insert("rmse_x".into(), rmse_x);
        m.paper_units.insert("rmse_x".into(), rmse_x * 10.0);
        m.values
            .insert("unstable".into(), if unstable { 1.0 } else { 0.0 });
        m
    }

    fn cell(table: &ComparisonTable, metric: &str, stat: &str, column: usize) -> Option<f64> {
        table
            .rows
            .iter()
            .find(|r| r.metric == metric && r.stat.as_deref() == Some(stat))
            .unwrap_or_else(|| panic!("no row {metric}/{stat}"))
            .values[column]
    }

    #[test]
    fn statistics_are_over_the_stable_samples_with_the_counts_shown() {
        let runs = [
            run(1.0, false),
            run(2.0, false),
            run(100.0, true),
            run(3.0, false),
        ];
        let samples: Vec<Option<&Metrics>> = runs.iter().map(Some).chain([None]).collect();
        let table = monte_carlo_table(&[("PID".into(), samples)], Units::Si);
        assert_eq!(cell(&table, "rmse_x", "mean", 0), Some(2.0));
        assert_eq!(cell(&table, "rmse_x", "std", 0), Some(1.0));
        assert_eq!(cell(&table, "rmse_x", "p50", 0), Some(2.0));
        assert_eq!(cell(&table, "samples", "count", 0), Some(4.0));
        assert_eq!(cell(&table, "stable_samples", "count", 0), Some(3.0));
        assert_eq!(cell(&table, "unstable", "fraction", 0), Some(0.25));
        assert_eq!(cell(&table, "rmse_y", "mean", 0), None, "absent metric");
        let paper = monte_carlo_table(
            &[("PID".into(), runs.iter().map(Some).collect())],
            Units::Paper,
        );
        assert_eq!(cell(&paper, "rmse_x", "mean", 0), Some(20.0));
        let md = table.to_markdown();
        assert!(md.starts_with("| | stat | PID |"), "{md}");
        assert!(md.contains("| RMSE x (m) | mean | 2.000 |"), "{md}");
        assert!(md.contains("| stable samples | count | 3 |"), "{md}");
        assert!(table.to_csv().starts_with("metric,stat,PID\n"));
        assert!(table.to_csv().contains("\nrmse_x,p95,"));
    }

    #[test]
    fn the_paired_difference_pairs_sample_indices() {
        let a = [run(3.0, false), run(5.0, false), run(9.0, true)];
        let b = [run(1.0, false), run(2.0, false), run(1.0, false)];
        let pid: SampleColumn<'_> = ("PID".into(), a.iter().map(Some).collect());
        let mpc: SampleColumn<'_> = ("MPC".into(), b.iter().map(Some).collect());
        let table = paired_table(&pid, &mpc, Units::Si);
        assert_eq!(table.columns, ["PID", "MPC", "PID − MPC"]);
        assert_eq!(cell(&table, "rmse_x", "count", 2), Some(2.0));
        assert_eq!(cell(&table, "rmse_x", "mean", 0), Some(4.0));
        assert_eq!(cell(&table, "rmse_x", "mean", 1), Some(1.5));
        assert_eq!(cell(&table, "rmse_x", "mean", 2), Some(2.5));
        let half = cell(&table, "rmse_x", "ci95", 2).unwrap();
        // Differences 2 and 3: std 1/√2, t(0.975; 1) = 12.706…, half-width t·std/√2 = t/2.
        assert!((half - 12.706_204_736_174_7 / 2.0).abs() < 1e-9, "{half}");
        assert_eq!(cell(&table, "rmse_x", "ci95_low", 2), Some(2.5 - half));
    }
}
