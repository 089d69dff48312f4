//! The `authors` variant reproduces Table 1 of the paper to its printed digits for PID,
//! MF-HOSMC and MF-HOSMC-AW, within 2 % for MPC, and AMPC's stability and order of errors (issue 7).

use std::sync::OnceLock;

use rovlab_sim::experiment::presets;
use rovlab_sim::{RunResult, run};

/// Table 1's rows in `paper_units`, in the table's order.
const ROWS: [&str; 12] = [
    "rmse_x",
    "rmse_y",
    "rmse_z",
    "rmse_psi",
    "rms_thrust_1",
    "rms_thrust_2",
    "rms_thrust_3",
    "rms_thrust_4",
    "rms_thrust_rate_1",
    "rms_thrust_rate_2",
    "rms_thrust_rate_3",
    "rms_thrust_rate_4",
];

/// A printed figure and its number of decimals.
type Printed = (f64, i32);

/// Table 1 as printed, except PID's RMSE x: the table rounds 3.5245 (the authors' data) to 3.525,
/// so it is pinned at four decimals.
const PID: [Printed; 12] = [
    (3.5245, 4),
    (3.630, 3),
    (11.641, 3),
    (2.256, 3),
    (1.461, 3),
    (0.699, 3),
    (0.945, 3),
    (4.390, 3),
    (18.541, 3),
    (15.015, 3),
    (7.182, 3),
    (28.167, 3),
];
const MF_HOSMC: [Printed; 12] = [
    (0.235, 3),
    (1.231, 3),
    (34.561, 3),
    (0.815, 3),
    (4.982, 3),
    (4.989, 3),
    (4.660, 3),
    (5.200, 3),
    (7575.622, 3),
    (7869.253, 3),
    (5200.265, 3),
    (3677.101, 3),
];
const MF_HOSMC_AW: [Printed; 12] = [
    (3.011, 3),
    (2.449, 3),
    (5.949, 3),
    (0.159, 3),
    (5.658, 3),
    (5.623, 3),
    (3.186, 3),
    (4.799, 3),
    (10302.365, 3),
    (10378.323, 3),
    (5442.323, 3),
    (4769.186, 3),
];

/// Table 1's MPC column as printed (every row is pinned within 2 %).
const MPC: [f64; 12] = [
    8.460, 8.037, 16.888, 2.325, 1.450, 0.558, 0.815, 4.246, 21.118, 9.726, 14.346, 48.529,
];
/// Table 1's AMPC column as printed (the authors identified with `ssest`: only its order is pinned).
const AMPC: [f64; 12] = [
    33.645, 25.176, 23.986, 8.238, 1.646, 0.903, 1.377, 4.216, 29.0315, 23.9145, 32.577, 47.212,
];

/// One run of the paper preset in the `authors` variant, shared by the tests.
fn authors_run(controller: &'static str) -> &'static RunResult {
    static PID_RUN: OnceLock<RunResult> = OnceLock::new();
    static SMC_RUN: OnceLock<RunResult> = OnceLock::new();
    static SMC_AW_RUN: OnceLock<RunResult> = OnceLock::new();
    static MPC_RUN: OnceLock<RunResult> = OnceLock::new();
    static AMPC_RUN: OnceLock<RunResult> = OnceLock::new();
    let cell = match controller {
        "pid" => &PID_RUN,
        "mf_hosmc" => &SMC_RUN,
        "mf_hosmc_aw" => &SMC_AW_RUN,
        "mpc" => &MPC_RUN,
        "ampc" => &AMPC_RUN,
        _ => unreachable!("{controller}"),
    };
    cell.get_or_init(|| {
        let scenario = presets::preset("paper", Some(controller), Some("authors")).unwrap();
        run(&scenario).unwrap()
    })
}

/// Every row of `controller`'s column rounded to the printed decimals, against the print.
fn assert_column_matches(controller: &'static str, printed: &[Printed; 12]) {
    let metrics = &authors_run(controller).metrics;
    let mismatches: Vec<String> = ROWS
        .iter()
        .zip(printed)
        .filter_map(|(row, &(value, decimals))| {
            let ours = metrics.paper_units[*row];
            let scale = 10f64.powi(decimals);
            ((ours * scale).round() != (value * scale).round())
                .then(|| format!("{row}: ours {ours:.6}, printed {value}"))
        })
        .collect();
    assert!(
        mismatches.is_empty(),
        "{controller}:\n{}",
        mismatches.join("\n")
    );
}

#[test]
fn pid_matches_table_1_in_every_printed_digit() {
    assert_column_matches("pid", &PID);
}

#[test]
fn mf_hosmc_matches_table_1_in_every_printed_digit() {
    assert_column_matches("mf_hosmc", &MF_HOSMC);
}

#[test]
fn mf_hosmc_aw_matches_table_1_in_every_printed_digit() {
    assert_column_matches("mf_hosmc_aw", &MF_HOSMC_AW);
}

#[test]
fn only_mf_hosmc_without_anti_windup_is_flagged_unstable() {
    for (controller, unstable) in [
        ("pid", false),
        ("mf_hosmc", true),
        ("mf_hosmc_aw", false),
        ("mpc", false),
        ("ampc", false),
    ] {
        let result = authors_run(controller);
        assert_eq!(
            result.metrics.unstable(),
            unstable,
            "{controller}: {:?}",
            result.outcome
        );
    }
    // The paper: unstable in heave on the way back with the sphere (t > 50 s).
    let onset = authors_run("mf_hosmc")
        .metrics
        .get("unstable_onset")
        .unwrap();
    assert!(onset > 50.0, "onset {onset}");
}

#[test]
fn pid_holds_thruster_4_at_minus_5_volts_from_57_5_to_63_4_seconds_and_not_before() {
    let trace = &authors_run("pid").trace;
    let (time, voltage) = (
        trace.column("t").unwrap(),
        trace.column("voltage_4").unwrap(),
    );
    for (t, v) in time.iter().zip(voltage) {
        if (57.5..=63.4).contains(t) {
            assert_eq!(*v, -5.0, "t = {t}");
        }
        if *t < 57.0 {
            assert!(*v > -5.0, "saturated early at t = {t}");
        }
    }
}

/// `controller`'s column against the print: the rows whose relative difference exceeds `tolerance`.
fn rows_off_by_more_than(
    controller: &'static str,
    printed: &[f64; 12],
    tolerance: f64,
) -> Vec<String> {
    let metrics = &authors_run(controller).metrics;
    ROWS.iter()
        .zip(printed)
        .filter_map(|(row, &value)| {
            let ours = metrics.paper_units[*row];
            let off = (ours - value).abs() / value;
            (off > tolerance).then(|| {
                format!(
                    "{row}: ours {ours:.4}, printed {value} ({:+.2} %)",
                    100.0 * (ours / value - 1.0)
                )
            })
        })
        .collect()
}

#[test]
fn mpc_matches_every_row_of_table_1_within_2_percent() {
    let off = rows_off_by_more_than("mpc", &MPC, 0.02);
    assert!(off.is_empty(), "mpc:\n{}", off.join("\n"));
    // Closer than that where the run is settled: x, y, ψ and the thrust RMS within 0.1 %
    // (z is 1.2 % high: it depends on the constant input's first samples after the restart).
    let close = [0, 1, 3, 4, 5, 6, 7];
    let off = rows_off_by_more_than("mpc", &MPC, 0.001);
    let unexpected: Vec<_> = off
        .iter()
        .filter(|line| {
            close
                .iter()
                .any(|i| line.starts_with(&format!("{}:", ROWS[*i])))
        })
        .collect();
    assert!(unexpected.is_empty(), "{unexpected:?}");
}

#[test]
fn ampc_has_table_1s_order_of_errors() {
    // MATLAB's `ssest` fits are not reproducible: every row within a factor of 3 of the print,
    // and AMPC tracks worse than MPC in every DOF, as printed.
    let metrics = &authors_run("ampc").metrics;
    for (row, printed) in ROWS.iter().zip(AMPC) {
        let ours = metrics.paper_units[*row];
        assert!(
            ours > printed / 3.0 && ours < printed * 3.0,
            "{row}: ours {ours:.3}, printed {printed}"
        );
    }
    let mpc = &authors_run("mpc").metrics;
    for row in &ROWS[..4] {
        assert!(metrics.paper_units[*row] > mpc.paper_units[*row], "{row}");
    }
}

/// The README's reproduced Table 1 (`ours (printed)` cells) and its onset sentence say what
/// `rovlab-sim table --variant authors --units paper` prints, and docs/MODEL.md's onset too.
#[test]
fn the_readme_table_is_what_the_table_command_prints() {
    use rovlab_sim::experiment::table::{Units, comparison_table};
    let controllers = ["pid", "mf_hosmc", "mf_hosmc_aw", "mpc", "ampc"];
    let suite = presets::suite("paper", Some("authors")).unwrap();
    assert_eq!(suite.len(), controllers.len());
    let mut columns = Vec::new();
    for ((label, scenario), controller) in suite.iter().zip(controllers) {
        let preset = presets::preset("paper", Some(controller), Some("authors")).unwrap();
        assert_eq!(*scenario, preset, "{label} is the {controller} preset");
        columns.push((label.clone(), &authors_run(controller).metrics));
    }
    let printed = markdown_rows(&comparison_table(&columns, Units::Paper).to_markdown());

    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let readme = std::fs::read_to_string(format!("{root}/README.md")).unwrap();
    let command = "`rovlab-sim table --variant authors --units paper`";
    let block: Vec<&str> = readme[readme.find(command).expect("the command in the README")..]
        .lines()
        .skip_while(|line| !line.starts_with('|'))
        .take_while(|line| line.starts_with('|'))
        .collect();
    let documented = markdown_rows(&block.join("\n"));
    assert!(documented.len() >= 13, "{block:?}");
    assert_eq!(documented[0].1, printed[0].1, "the column heads");
    for (label, cells) in &documented[1..] {
        let (_, ours) = printed
            .iter()
            .find(|(printed_label, _)| printed_label == label)
            .unwrap_or_else(|| panic!("the command prints no row {label:?}"));
        let ours_in_readme: Vec<&str> = cells
            .iter()
            .map(|cell| cell.split(" (").next().unwrap())
            .collect();
        assert_eq!(ours_in_readme, *ours, "row {label:?}");
    }

    let onset_cell = &printed
        .iter()
        .find(|(label, _)| label == "unstable onset (s)")
        .expect("an onset row")
        .1[1];
    let onset: f64 = onset_cell.parse().unwrap();
    let model = std::fs::read_to_string(format!("{root}/docs/MODEL.md")).unwrap();
    for (document, text) in [("README.md", &readme), ("docs/MODEL.md", &model)] {
        let stated = text
            .split("onset ")
            .skip(1)
            .filter_map(|rest| rest.split(" s").next()?.parse::<f64>().ok())
            .collect::<Vec<_>>();
        assert!(!stated.is_empty(), "{document} states the onset");
        for value in stated {
            assert!(
                (value - onset).abs() < 0.006,
                "{document} says onset {value} s, the command prints {onset_cell}"
            );
        }
    }
}

/// A Markdown table's rows as (label, cells), the separator row left out.
fn markdown_rows(table: &str) -> Vec<(String, Vec<String>)> {
    table
        .lines()
        .filter(|line| line.starts_with('|') && !line.starts_with("|---"))
        .map(|line| {
            // Labels such as `max \|e_x\| (m)` escape their bars.
            let line = line.replace("\\|", "\u{1}");
            let mut cells = line
                .trim()
                .trim_matches('|')
                .split('|')
                .map(|cell| cell.trim().replace('\u{1}', "|"));
            let label = cells.next().unwrap_or_default();
            (label, cells.collect())
        })
        .collect()
}
