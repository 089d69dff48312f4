//! The command line: arguments and dispatch. Each command lives in `commands`.

mod commands;
mod edit;
mod plot;
mod progress;
mod text;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use rovlab_client::{Client, ConnectOptions, DEFAULT_SERVER, TableFormat, Units};

/// rovlab: trajectory control of an underwater vehicle carrying an object, as an experiment
/// service. Submit scenarios, follow them, and compare the results as in Table 1.
#[derive(Debug, Parser)]
#[command(name = "rovlab", version, propagate_version = true)]
pub struct Cli {
    /// Address of the rovlab server (REST and gRPC on one port).
    /// `https://` speaks TLS (WebPKI roots, plus --ca-cert); `http://` plaintext.
    #[arg(long, global = true, env = "ROVLAB_SERVER", default_value = DEFAULT_SERVER)]
    pub server: String,
    /// API token, sent as `Authorization: Bearer` with every call (needed for writes when the
    /// server has tokens). Prefer ROVLAB_TOKEN: a flag's value shows in the process list.
    #[arg(long, global = true, env = "ROVLAB_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// PEM file of CA certificates to trust for an `https://` server (a private CA).
    #[arg(long, global = true, env = "ROVLAB_CA_CERT", value_name = "FILE.pem")]
    pub ca_cert: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Queue one run from a scenario file (the JSON of `rovlab-sim preset`) or a preset; prints
    /// its id.
    Submit(SubmitArgs),
    /// Queue an experiment from a file: the JSON body of `POST /v1/experiments` (a preset with
    /// `runs` or a `sweep`, or a `base` scenario); prints its id, or follows it with --watch.
    SubmitExperiment(SubmitExperimentArgs),
    /// List experiments, newest first.
    Experiments(ExperimentsArgs),
    /// Queue the Table-1 suite (PID, MF-HOSMC, MF-HOSMC-AW, MPC, AMPC), optionally as a Monte
    /// Carlo experiment, follow every run, then print the comparison table.
    Paper(PaperArgs),
    /// List runs, newest first.
    Runs(RunsArgs),
    /// Show one run: status, timing, scenario hash and metrics.
    Show(ShowArgs),
    /// Print the comparison table of an experiment.
    Table(TableArgs),
    /// Print the comparison table of any runs.
    Compare(CompareArgs),
    /// Print a run's stored trace (JSON, or CSV with --csv).
    Trace(TraceArgs),
    /// Save a figure of a run or an experiment as SVG.
    Plot(PlotArgs),
    /// Cancel a queued or running run.
    Cancel(CancelArgs),
    /// Delete runs or experiments with everything stored about them (an experiment's runs go
    /// with it; queued and running runs are cancelled first).
    Delete(DeleteArgs),
    /// Rename a run or an experiment.
    Rename(RenameArgs),
    /// Set, add or remove the tags of a run or an experiment.
    Tag(TagArgs),
}

#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    /// Scenario JSON file, or `-` for standard input. Without it, --preset is required.
    #[arg(value_name = "SCENARIO.json", required_unless_present = "preset")]
    pub scenario: Option<PathBuf>,
    /// A preset name ("paper") instead of a scenario file.
    #[arg(long, conflicts_with = "scenario")]
    pub preset: Option<String>,
    /// With --preset: pid | mf_hosmc | mf_hosmc_aw | mpc | ampc | open_loop.
    #[arg(long, requires = "preset")]
    pub controller: Option<String>,
    /// With --preset: "text" (the paper's text) or "authors" (the authors' implementation).
    #[arg(long, requires = "preset")]
    pub variant: Option<String>,
    /// With --preset: the vehicle, "kaxan" (the paper's, the default) or "bluerov2_heavy".
    #[arg(long, requires = "preset")]
    pub vehicle: Option<String>,
    /// What is stored of the trace: "full" (the default), "none" (metrics only) or every k-th
    /// row as JSON, '{"decimate": 10}'.
    #[arg(long, value_name = "full|none|JSON")]
    pub trace: Option<String>,
    /// A JSON merge patch (RFC 7396) applied to the scenario, inline or as @FILE.
    #[arg(long, value_name = "JSON|@FILE")]
    pub overrides: Option<String>,
    /// A name for the run.
    #[arg(long)]
    pub name: Option<String>,
    /// A tag; repeat for several.
    #[arg(long = "tag")]
    pub tags: Vec<String>,
    /// Resubmitting with the same key returns the same run.
    #[arg(long)]
    pub idempotency_key: Option<String>,
    /// Follow the run with a progress bar until it ends; exit 1 if it failed or was cancelled.
    #[arg(long)]
    pub watch: bool,
}

#[derive(Debug, clap::Args)]
pub struct SubmitExperimentArgs {
    /// Experiment JSON file, or `-` for standard input.
    #[arg(value_name = "EXPERIMENT.json")]
    pub file: PathBuf,
    /// A name for the experiment (replaces the file's).
    #[arg(long)]
    pub name: Option<String>,
    /// A tag; repeat for several (added to the file's).
    #[arg(long = "tag")]
    pub tags: Vec<String>,
    /// Follow every run, then print the comparison table; exit 1 if any run did not finish.
    #[arg(long)]
    pub watch: bool,
    #[arg(long, value_enum, default_value_t = TableFormat::Md)]
    pub format: TableFormat,
    #[arg(long, value_enum, default_value_t = Units::Si)]
    pub units: Units,
}

#[derive(Debug, clap::Args)]
pub struct ExperimentsArgs {
    /// At most this many experiments.
    #[arg(long, default_value_t = 50)]
    pub limit: usize,
}

#[derive(Debug, clap::Args)]
pub struct PaperArgs {
    /// "text" (the paper's text, the default) or "authors" (the authors' implementation).
    #[arg(long)]
    pub variant: Option<String>,
    /// A Monte Carlo spec, inline JSON or @FILE: `{"runs": N, "seed": S, "vary": [...]}`. Every
    /// controller runs the same N samples; the table shows mean, std, p5, p50, p95 and ci95.
    #[arg(long, value_name = "JSON|@FILE")]
    pub monte_carlo: Option<String>,
    /// A name for the experiment.
    #[arg(long)]
    pub name: Option<String>,
    /// A tag; repeat for several.
    #[arg(long = "tag")]
    pub tags: Vec<String>,
    #[arg(long, value_enum, default_value_t = TableFormat::Md)]
    pub format: TableFormat,
    #[arg(long, value_enum, default_value_t = Units::Paper)]
    pub units: Units,
}

#[derive(Debug, clap::Args)]
pub struct RunsArgs {
    /// queued | running | done | failed | cancelled.
    #[arg(long)]
    pub status: Option<String>,
    /// Controller, e.g. PID or mpc.
    #[arg(long)]
    pub controller: Option<String>,
    #[arg(long)]
    pub tag: Option<String>,
    /// Only the runs of this experiment.
    #[arg(long)]
    pub experiment: Option<String>,
    /// At most this many runs.
    #[arg(long, default_value_t = 50)]
    pub limit: usize,
}

#[derive(Debug, clap::Args)]
pub struct ShowArgs {
    pub run: String,
    /// Print only the fully resolved scenario JSON (submitting it reruns the run exactly).
    #[arg(long)]
    pub scenario: bool,
}

#[derive(Debug, clap::Args)]
pub struct TableArgs {
    pub experiment: String,
    #[arg(long, value_enum, default_value_t = TableFormat::Md)]
    pub format: TableFormat,
    #[arg(long, value_enum, default_value_t = Units::Si)]
    pub units: Units,
}

#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    #[arg(required = true, num_args = 1..)]
    pub runs: Vec<String>,
    #[arg(long, value_enum, default_value_t = TableFormat::Md)]
    pub format: TableFormat,
    #[arg(long, value_enum, default_value_t = Units::Si)]
    pub units: Units,
}

#[derive(Debug, clap::Args)]
pub struct TraceArgs {
    pub run: String,
    /// Channels, comma separated (t, x, ..., thrust_1, ...); all by default.
    #[arg(long, value_delimiter = ',')]
    pub channels: Vec<String>,
    /// From this simulated time (s).
    #[arg(long)]
    pub from: Option<f64>,
    /// To this simulated time (s).
    #[arg(long)]
    pub to: Option<f64>,
    /// At most this many stored rows, min/max of every channel kept (full resolution by default).
    #[arg(long)]
    pub max_points: Option<u32>,
    /// CSV with a header row instead of JSON.
    #[arg(long)]
    pub csv: bool,
}

#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// A run or experiment id.
    #[arg(value_name = "RUN|EXPERIMENT")]
    pub id: String,
    /// displacement (Figure 6) | error (Figure 7) | thrust (Figure 8) | thrust-rate | solver |
    /// identification.
    #[arg(long)]
    pub figure: rovlab_plots::Figure,
    /// The thrust figures with a row of panels per run, each on its own scale.
    #[arg(long)]
    pub per_run: bool,
    /// Output file; standard output without it.
    #[arg(short, long, value_name = "FILE.svg")]
    pub output: Option<PathBuf>,
    /// Draw from the trace on this machine instead of asking the server.
    #[arg(long)]
    pub local: bool,
    /// Width in pixels when drawn locally.
    #[arg(long, default_value_t = 1200)]
    pub width: u32,
}

#[derive(Debug, clap::Args)]
pub struct CancelArgs {
    pub run: String,
}

#[derive(Debug, clap::Args)]
pub struct DeleteArgs {
    /// Run or experiment ids.
    #[arg(value_name = "RUN|EXPERIMENT", required = true, num_args = 1..)]
    pub ids: Vec<String>,
}

#[derive(Debug, clap::Args)]
pub struct RenameArgs {
    /// A run or experiment id.
    #[arg(value_name = "RUN|EXPERIMENT")]
    pub id: String,
    /// The new name ("" clears it).
    pub name: String,
}

#[derive(Debug, clap::Args)]
pub struct TagArgs {
    /// A run or experiment id.
    #[arg(value_name = "RUN|EXPERIMENT")]
    pub id: String,
    /// The new tags, replacing the old ones.
    pub tags: Vec<String>,
    /// Add this tag; repeat for several.
    #[arg(long)]
    pub add: Vec<String>,
    /// Remove this tag; repeat for several.
    #[arg(long)]
    pub remove: Vec<String>,
    /// Remove every tag (then --add, if given).
    #[arg(long, conflicts_with = "tags")]
    pub clear: bool,
}

/// Runs one command against the server.
pub async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let ca_certificate_pem = match &cli.ca_cert {
        Some(path) => Some(
            std::fs::read(path)
                .with_context(|| format!("cannot read the CA certificate {}", path.display()))?,
        ),
        None => None,
    };
    let options = ConnectOptions {
        token: cli.token.clone(),
        ca_certificate_pem,
    };
    let client = Client::connect_with(&cli.server, &options).await?;
    match cli.command {
        Command::SubmitExperiment(arguments) => {
            commands::submit_experiment(&client, arguments).await
        }
        Command::Experiments(arguments) => commands::experiments(&client, arguments).await,
        Command::Submit(arguments) => commands::submit(&client, arguments).await,
        Command::Paper(arguments) => commands::paper(&client, arguments).await,
        Command::Runs(arguments) => commands::runs(&client, arguments).await,
        Command::Show(arguments) => commands::show(&client, arguments).await,
        Command::Table(arguments) => commands::table(&client, arguments).await,
        Command::Compare(arguments) => commands::compare(&client, arguments).await,
        Command::Trace(arguments) => commands::trace(&client, arguments).await,
        Command::Plot(arguments) => plot::plot(&client, arguments).await,
        Command::Cancel(arguments) => commands::cancel(&client, arguments).await,
        Command::Delete(arguments) => edit::delete(&client, arguments).await,
        Command::Rename(arguments) => edit::rename(&client, arguments).await,
        Command::Tag(arguments) => edit::tag(&client, arguments).await,
    }
}
