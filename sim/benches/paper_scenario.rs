//! Wall time of the whole 70 s paper scenario (7000 RK4 steps, one core) per controller, and of
//! `paper-noise` (sensors, EKF, lagging thrusters) against the noise-free run of the same controller.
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

/// `paper-noise` with the EKF against `paper` (noise-free), per controller: the cost of estimation.
fn paper_noise(c: &mut Criterion) {
    let mut group = c.benchmark_group("paper_noise_70s");
    group.sample_size(20);
    for controller in ["pid", "mf_hosmc_aw", "mpc"] {
        for name in ["paper", "paper-noise"] {
            let scenario = presets::preset(name, Some(controller), None).unwrap();
            group.bench_function(format!("{controller}/{name}"), |b| {
                b.iter(|| rovlab_sim::run(std::hint::black_box(&scenario)).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(benches, paper_scenario, paper_noise);
criterion_main!(benches);
