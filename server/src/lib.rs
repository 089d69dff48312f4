//! rovlab experiment service: a durable SQLite queue of simulation runs, a worker pool that runs
//! them with `rovlab-sim` on blocking threads, and REST and gRPC APIs over the stored runs,
//! metrics, traces and comparison tables.
//!
//! `main.rs` parses a [`config::Config`] and calls [`app::Application::run`]; tests start the same
//! application on port 0 with a temporary database.

pub mod api;
pub mod app;
pub mod clock;
pub mod config;
pub mod domain;
pub mod fixtures;
pub mod migrate_store;
pub mod queue;
pub mod relay;
pub mod result_writer;
pub mod run_control;
pub mod scenario_patch;
pub mod service;
pub mod simulation_thread;
pub mod storage;
pub mod store;
pub mod telemetry;
pub mod trace_codec;
pub mod worker;

/// Code generated from `proto/rovlab/v1/rovlab.proto`.
pub mod pb {
    tonic::include_proto!("rovlab.v1");
    /// The file descriptor set served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("rovlab_descriptor");
}
