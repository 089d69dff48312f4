//! Wall time of the whole 70 s paper scenario (7000 RK4 steps, one core) per controller.
//!
//! `cargo bench -p rovlab-sim --bench paper_scenario`

use criterion::{Criterion, criterion_group, criterion_main};
use rovlab_sim::experiment::presets;

fn paper_scenario(c: &mut Criterion) {
    let mut group = c.benchmark_group("paper_scenario_70s");
    group.sample_size(20);
    for controller in presets::PAPER_CONTROLLERS {
        for variant in ["text", "authors"] {
            let scenario = presets::preset("paper", Some(controller), Some(variant)).unwrap();
            group.bench_function(format!("{controller}/{variant}"), |b| {
                b.iter(|| rovlab_sim::run(std::hint::black_box(&scenario)).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(benches, paper_scenario);
criterion_main!(benches);
