//! A hash of every preset's trace, metrics and controller series, one line per run: run it before
//! and after a change that must not move a single bit (`diff` the outputs). Timing metrics and
//! series (`*seconds*`, and `controller_calls_timed`, how many calls were timed) are left out.
//!
//! `cargo run --release -p rovlab-sim --example trace_hashes [FILTER]`

use std::collections::hash_map::DefaultHasher;
use std::hash::Hasher;

use rovlab_sim::experiment::presets;

fn main() {
    let filter = std::env::args().nth(1).unwrap_or_default();
    let mut controllers = presets::PAPER_CONTROLLERS.to_vec();
    controllers.push("open_loop");
    for vehicle in presets::VEHICLES {
        for name in presets::PRESETS {
            for controller in &controllers {
                for variant in presets::VARIANTS {
                    if vehicle != "kaxan" && variant == "authors" {
                        continue;
                    }
                    let label = format!("{vehicle}/{name}/{controller}/{variant}");
                    if !label.contains(&filter) {
                        continue;
                    }
                    let scenario =
                        presets::preset_on(name, Some(controller), Some(variant), Some(vehicle))
                            .unwrap();
                    let result = rovlab_sim::run(&scenario).unwrap();
                    println!("{label} {}", fingerprint(&result));
                }
            }
        }
    }
}

fn fingerprint(result: &rovlab_sim::experiment::simulation::RunResult) -> String {
    let mut trace = DefaultHasher::new();
    for (name, column) in result.trace.columns.iter().zip(&result.trace.data) {
        trace.write(name.as_bytes());
        column.iter().for_each(|v| trace.write_u64(v.to_bits()));
    }
    let mut metrics = DefaultHasher::new();
    let values = result
        .metrics
        .values
        .iter()
        .chain(&result.metrics.paper_units);
    for (name, value) in
        values.filter(|(name, _)| !name.contains("seconds") && !name.contains("timed"))
    {
        metrics.write(name.as_bytes());
        metrics.write_u64(value.to_bits());
    }
    for series in result.series.iter().filter(|s| !s.name.contains("seconds")) {
        metrics.write(series.name.as_bytes());
        let points = series.time.iter().chain(&series.values);
        points.for_each(|v| metrics.write_u64(v.to_bits()));
    }
    format!(
        "{:?} rows={} trace={:016x} metrics={:016x}",
        result.outcome,
        result.trace.data.first().map_or(0, Vec::len),
        trace.finish(),
        metrics.finish()
    )
}
