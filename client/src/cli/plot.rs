//! `rovlab plot`: the server's SVG figure, or one drawn here from the trace when the server has
//! no figure routes (or with --local).

use std::process::ExitCode;

use anyhow::{Context, bail};
use rovlab_client::{Client, ClientError, FigureOf, TraceQuery, figure, pb};
use rovlab_plots::{Figure, FigureOptions, RunSeries};

use super::PlotArgs;
use super::text::print;

/// A run or an experiment, whichever the id names.
enum Target {
    Run(Box<pb::Run>),
    Experiment(pb::Experiment),
}

async fn resolve(client: &Client, id: &str) -> anyhow::Result<Target> {
    match client.run(id).await {
        Ok(run) => return Ok(Target::Run(Box::new(run))),
        Err(ClientError::NotFound(_)) => {}
        Err(error) => return Err(error.into()),
    }
    match client.experiment(id).await {
        Ok(experiment) => Ok(Target::Experiment(experiment)),
        Err(ClientError::NotFound(_)) => bail!("no run or experiment with id {id:?}"),
        Err(error) => Err(error.into()),
    }
}

pub async fn plot(client: &Client, arguments: PlotArgs) -> anyhow::Result<ExitCode> {
    let target = resolve(client, &arguments.id).await?;
    let from_server = if arguments.local {
        None
    } else {
        let of = match &target {
            Target::Run(run) => FigureOf::Run(&run.id),
            Target::Experiment(experiment) => FigureOf::Experiment(&experiment.id),
        };
        client.figure_svg(of, arguments.figure.name()).await?
    };
    let svg = match from_server {
        Some(svg) => svg,
        None => render_locally(client, &target, arguments.figure, arguments.width).await?,
    };
    match &arguments.output {
        Some(path) => {
            std::fs::write(path, &svg)
                .with_context(|| format!("cannot write {}", path.display()))?;
            eprintln!("wrote {} ({} bytes)", path.display(), svg.len());
        }
        None => print(&svg)?,
    }
    Ok(ExitCode::SUCCESS)
}

/// The label of a run in a figure: its controller, else its id.
fn label_of(run: &pb::Run, label: &str) -> String {
    [label, run.controller.as_str(), run.id.as_str()]
        .into_iter()
        .find(|candidate| !candidate.is_empty())
        .unwrap_or_default()
        .to_owned()
}

async fn render_locally(
    client: &Client,
    target: &Target,
    which: Figure,
    width_px: u32,
) -> anyhow::Result<String> {
    if matches!(which, Figure::Solver | Figure::Identification) {
        bail!(
            "this server has no figure routes, and the {which} figure needs the controller's \
             series, which the gRPC API does not carry"
        );
    }
    let runs: Vec<(pb::Run, String)> = match target {
        Target::Run(run) => vec![(run.as_ref().clone(), label_of(run, ""))],
        Target::Experiment(experiment) => {
            let mut runs = Vec::with_capacity(experiment.runs.len());
            for member in &experiment.runs {
                let run = client.run(&member.id).await?;
                let label = label_of(&run, &member.label);
                runs.push((run, label));
            }
            runs
        }
    };
    let mut series: Vec<RunSeries> = Vec::with_capacity(runs.len());
    let mut scenarios = Vec::with_capacity(runs.len());
    for (run, label) in &runs {
        if run.status() != pb::RunStatus::Done {
            eprintln!(
                "skipping run {} ({label}): it is {}, so it has no stored trace",
                run.id,
                rovlab_client::status_name(run.status())
            );
            continue;
        }
        let trace = client.trace(&run.id, &TraceQuery::default()).await?;
        series.push(figure::run_series(label, trace));
        scenarios.push(serde_json::from_str::<serde_json::Value>(&run.scenario_json).ok());
    }
    if series.is_empty() {
        bail!(
            "nothing to plot: no run of {} has finished",
            arguments_id(target)
        );
    }
    let marks = scenarios
        .iter()
        .flatten()
        .next()
        .map(rovlab_plots::scenario_marks)
        .unwrap_or_default();
    let options = FigureOptions {
        width_px,
        pickup_time_s: marks
            .pickup_time_s
            .or_else(|| rovlab_plots::pickup_time_s(&series[0])),
        thrust_limits: marks.thrust_limits,
        ..FigureOptions::default()
    };
    Ok(rovlab_plots::render(which, &series, &options)?)
}

fn arguments_id(target: &Target) -> &str {
    match target {
        Target::Run(run) => &run.id,
        Target::Experiment(experiment) => &experiment.id,
    }
}
