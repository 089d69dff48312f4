//! The hand-written matrix exponential against nalgebra's, on the 13×13 ZOH generator of the
//! MPC model (`control::linear_model::DiscreteModel`), which identification evaluates per step.
//!
//! `cargo bench -p rovlab-sim --bench linalg`

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::SMatrix;
use rovlab_sim::control::linear_model::{AUGMENTED, LinearModel};
use rovlab_sim::plant::body::RigidBody;
use rovlab_sim::plant::vehicle::{Environment, VehicleParams};

fn generator() -> SMatrix<f64, AUGMENTED, AUGMENTED> {
    let environment = Environment::default();
    let body = RigidBody::vehicle(&VehicleParams::kaxan(&environment), &environment);
    LinearModel::from_body(&body).augmented() * 0.1
}

fn matrix_exponential(c: &mut Criterion) {
    let a = generator();
    let mut group = c.benchmark_group("expm_13x13");
    group.bench_function("rovlab_sim::linalg::expm", |b| {
        b.iter(|| rovlab_sim::linalg::expm(std::hint::black_box(&a)))
    });
    group.bench_function("nalgebra::Matrix::exp", |b| {
        b.iter(|| std::hint::black_box(&a).exp())
    });
    group.finish();
}

criterion_group!(benches, matrix_exponential);
criterion_main!(benches);
