//! A typed client for the rovlab experiment service, and the `rovlab` command line on it.
//!
//! [`Client`] speaks gRPC (`rovlab.v1.Experiments`, generated from `proto/rovlab/v1/rovlab.proto`)
//! for runs, experiments, traces and comparison tables, and REST for the SVG figures. Every
//! failure is a [`ClientError`] whose message is one line.
//!
//! ```no_run
//! # async fn example() -> Result<(), rovlab_client::ClientError> {
//! use rovlab_client::{pb, Client, Comparison, Units};
//!
//! let client = Client::connect("http://127.0.0.1:8080").await?;
//! let experiment = client
//!     .submit_experiment(pb::SubmitExperimentRequest { preset: "paper".into(), ..Default::default() })
//!     .await?;
//! for id in &experiment.run_ids {
//!     client.wait_for_run(id, |_event| {}).await?;
//! }
//! let table = client.comparison(&Comparison::Experiment(experiment.id), Units::Paper).await?;
//! println!("{}", table.markdown);
//! # Ok(())
//! # }
//! ```

mod client;
mod error;
pub mod figure;
mod table;
mod trace;

/// Code generated from `proto/rovlab/v1/rovlab.proto` (client side only).
pub mod pb {
    tonic::include_proto!("rovlab.v1");
}

pub use client::{
    Client, Comparison, ConnectOptions, DEFAULT_SERVER, FigureOf, RunEvents, RunFilter, TraceQuery,
    Units, is_terminal, normalise_server, outcome_name, status_name,
};
pub use error::ClientError;
pub use table::{TableFormat, format_table};
pub use trace::Trace;
