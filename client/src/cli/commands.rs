//! One function per command: call the client, print the answer.

use std::io::Read;
use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, bail};
use futures::future::join_all;
use indicatif::MultiProgress;
use rovlab_client::{
    Client, ClientError, Comparison, RunFilter, TraceQuery, format_table, outcome_name, pb,
    status_name,
};

use super::text::{aligned, print, print_with};
use super::{
    CancelArgs, CompareArgs, ExperimentsArgs, PaperArgs, RunsArgs, ShowArgs, SubmitArgs,
    SubmitExperimentArgs, TableArgs, TraceArgs, progress,
};

/// Reads a JSON document from `path` (`-` is standard input) and checks that it parses, so that
/// a typo is reported with its line and column before anything is sent.
fn read_json(path: &Path) -> anyhow::Result<String> {
    let text = if path == Path::new("-") {
        let mut text = String::new();
        std::io::stdin()
            .read_to_string(&mut text)
            .context("cannot read the scenario from standard input")?;
        text
    } else {
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?
    };
    check_json(&text, &path.display().to_string())?;
    Ok(text)
}

fn check_json(text: &str, source: &str) -> anyhow::Result<()> {
    serde_json::from_str::<serde_json::Value>(text)
        .map(|_| ())
        .with_context(|| format!("{source} is not valid JSON"))
}

/// `--overrides` is inline JSON, or `@FILE`.
fn overrides_json(argument: &str) -> anyhow::Result<String> {
    inline_or_file(argument, "--overrides")
}

/// A JSON argument given inline or as `@FILE`.
fn inline_or_file(argument: &str, flag: &str) -> anyhow::Result<String> {
    match argument.strip_prefix('@') {
        Some(path) => read_json(Path::new(path)),
        None => {
            check_json(argument, flag)?;
            Ok(argument.to_owned())
        }
    }
}

/// Runs beyond which an experiment is followed with one bar counting ended runs.
const MOST_BARS: usize = 12;

/// Follows many runs with one bar of ended runs, polling the experiment; true if all are done.
async fn follow_count(client: &Client, experiment_id: &str, runs: usize) -> anyhow::Result<bool> {
    let bar = indicatif::ProgressBar::new(runs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>12} [{bar:32}] {pos}/{len} runs {msg}")
            .expect("the template is valid")
            .progress_chars("=> "),
    );
    bar.set_prefix("experiment");
    loop {
        let experiment = client.experiment(experiment_id).await?;
        let status = |run: &pb::ExperimentRun| run.status();
        let ended = experiment
            .runs
            .iter()
            .filter(|run| {
                matches!(
                    status(run),
                    pb::RunStatus::Done | pb::RunStatus::Failed | pb::RunStatus::Cancelled
                )
            })
            .count();
        bar.set_position(ended as u64);
        if ended == experiment.runs.len() {
            bar.finish();
            return Ok(experiment
                .runs
                .iter()
                .all(|run| status(run) == pb::RunStatus::Done));
        }
        tokio::time::sleep(std::time::Duration::from_millis(250)).await;
    }
}

/// Follows a run with a progress bar until it ends.
async fn follow(client: &Client, id: &str, label: &str) -> Result<pb::RunEvent, ClientError> {
    let bar = progress::bar(label);
    let last = client
        .wait_for_run(id, |event| progress::update(&bar, event))
        .await;
    match &last {
        Ok(event) => progress::finish(&bar, event),
        Err(_) => bar.abandon(),
    }
    last
}

/// The end of a run as one line, with the reason when it failed.
async fn ending(client: &Client, id: &str, event: &pb::RunEvent) -> String {
    let mut line = format!("run {id}: {}", progress::describe(event));
    if event.status() == pb::RunStatus::Failed
        && let Ok(run) = client.run(id).await
        && !run.error.is_empty()
    {
        line.push_str(&format!(": {}", run.error));
    }
    line
}

pub async fn submit(client: &Client, arguments: SubmitArgs) -> anyhow::Result<ExitCode> {
    let mut request = pb::SubmitRunRequest {
        name: arguments.name.unwrap_or_default(),
        tags: arguments.tags,
        idempotency_key: arguments.idempotency_key.unwrap_or_default(),
        preset: arguments.preset.unwrap_or_default(),
        controller: arguments.controller.unwrap_or_default(),
        variant: arguments.variant.unwrap_or_default(),
        vehicle: arguments.vehicle.unwrap_or_default(),
        trace_json: arguments
            .trace
            .as_deref()
            .map(trace_json)
            .unwrap_or_default(),
        ..pb::SubmitRunRequest::default()
    };
    if let Some(path) = &arguments.scenario {
        request.scenario_json = read_json(path)?;
        refuse_experiment_file(&request.scenario_json, path)?;
    }
    if let Some(overrides) = &arguments.overrides {
        request.overrides_json = overrides_json(overrides)?;
    }
    let id = client.submit_run(request).await?;
    print(&format!("{id}\n"))?;
    if !arguments.watch {
        return Ok(ExitCode::SUCCESS);
    }
    let label = client
        .run(&id)
        .await
        .map(|run| run.controller)
        .unwrap_or_default();
    let label = if label.is_empty() {
        "run".to_owned()
    } else {
        label
    };
    let last = follow(client, &id, &label).await?;
    eprintln!("{}", ending(client, &id, &last).await);
    Ok(match last.status() {
        pb::RunStatus::Done => ExitCode::SUCCESS,
        _ => ExitCode::FAILURE,
    })
}

/// `--trace` as the request's JSON: the words "full" and "none" as JSON strings, anything else
/// as the JSON it is (the server names what is wrong with it).
fn trace_json(trace: &str) -> String {
    match trace {
        "full" | "none" => format!("\"{trace}\""),
        json => json.to_owned(),
    }
}

pub async fn paper(client: &Client, arguments: PaperArgs) -> anyhow::Result<ExitCode> {
    let response = client
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            variant: arguments.variant.unwrap_or_default(),
            name: arguments.name.unwrap_or_default(),
            tags: arguments.tags,
            monte_carlo_json: arguments
                .monte_carlo
                .as_deref()
                .map(|spec| inline_or_file(spec, "--monte-carlo"))
                .transpose()?
                .unwrap_or_default(),
            ..pb::SubmitExperimentRequest::default()
        })
        .await?;
    follow_experiment(client, &response, arguments.format, arguments.units).await
}

/// Follows every run of a submitted experiment with a progress bar each, then prints its table;
/// fails if any run did not finish.
async fn follow_experiment(
    client: &Client,
    response: &pb::SubmitExperimentResponse,
    format: rovlab_client::TableFormat,
    units: rovlab_client::Units,
) -> anyhow::Result<ExitCode> {
    eprintln!(
        "experiment {}: {} runs queued",
        response.id,
        response.run_ids.len()
    );
    if response.run_ids.len() > MOST_BARS {
        let all_done = follow_count(client, &response.id, response.run_ids.len()).await?;
        let table = client
            .comparison(&Comparison::Experiment(response.id.clone()), units)
            .await?;
        print(&format_table(&table, format))?;
        return Ok(if all_done {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        });
    }
    let experiment = client.experiment(&response.id).await?;
    let label_of = |id: &str| {
        experiment
            .runs
            .iter()
            .find(|run| run.id == id && !run.label.is_empty())
            .map_or_else(|| id.to_owned(), |run| run.label.clone())
    };

    let bars = MultiProgress::new();
    let follows = response.run_ids.iter().map(|id| {
        let bar = bars.add(progress::bar(&label_of(id)));
        async move {
            let last = client
                .wait_for_run(id, |event| progress::update(&bar, event))
                .await;
            match &last {
                Ok(event) => progress::finish(&bar, event),
                Err(_) => bar.abandon(),
            }
            last.map(|event| (id, event))
        }
    });
    let mut all_done = true;
    for ended in join_all(follows).await {
        let (id, event) = ended?;
        if event.status() != pb::RunStatus::Done {
            all_done = false;
            eprintln!("{}", ending(client, id, &event).await);
        }
    }

    let table = client
        .comparison(&Comparison::Experiment(response.id.clone()), units)
        .await?;
    print(&format_table(&table, format))?;
    Ok(if all_done {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// The keys of an experiment request (`POST /v1/experiments`).
const EXPERIMENT_KEYS: [&str; 11] = [
    "preset",
    "vehicle",
    "trace",
    "variant",
    "controller",
    "base",
    "runs",
    "sweep",
    "monte_carlo",
    "name",
    "tags",
];

/// A scenario file given to `submit` that is an experiment request is refused with the command
/// that takes it.
fn refuse_experiment_file(text: &str, path: &Path) -> anyhow::Result<()> {
    let value: serde_json::Value = serde_json::from_str(text)?;
    if let Some(key) = ["sweep", "runs", "base", "monte_carlo"]
        .iter()
        .find(|key| value.get(**key).is_some())
    {
        bail!(
            "{} is an experiment request (it has `{key}`): submit it with `rovlab submit-experiment {}`",
            path.display(),
            path.display()
        );
    }
    Ok(())
}

/// An experiment file as the gRPC request: each JSON member in its field, nested JSON as text.
fn experiment_request(text: &str, source: &str) -> anyhow::Result<pb::SubmitExperimentRequest> {
    let value: serde_json::Value = serde_json::from_str(text)?;
    let Some(object) = value.as_object() else {
        bail!("{source}: an experiment is a JSON object");
    };
    if let Some(key) = object
        .keys()
        .find(|key| !EXPERIMENT_KEYS.contains(&key.as_str()))
    {
        bail!(
            "{source}: unknown field `{key}`, expected one of {}",
            EXPERIMENT_KEYS.map(|key| format!("`{key}`")).join(", ")
        );
    }
    let text_field = |key: &str| -> anyhow::Result<String> {
        match object.get(key) {
            None | Some(serde_json::Value::Null) => Ok(String::new()),
            Some(serde_json::Value::String(text)) => Ok(text.clone()),
            Some(_) => bail!("{source}: `{key}` must be a string"),
        }
    };
    let json_field = |key: &str| match object.get(key) {
        None | Some(serde_json::Value::Null) => String::new(),
        Some(value) => value.to_string(),
    };
    let tags = match object.get("tags") {
        None | Some(serde_json::Value::Null) => Vec::new(),
        Some(value) => serde_json::from_value::<Vec<String>>(value.clone())
            .with_context(|| format!("{source}: `tags` must be an array of strings"))?,
    };
    Ok(pb::SubmitExperimentRequest {
        preset: text_field("preset")?,
        variant: text_field("variant")?,
        controller: text_field("controller")?,
        vehicle: text_field("vehicle")?,
        base_scenario_json: json_field("base"),
        runs_json: json_field("runs"),
        sweep_json: json_field("sweep"),
        monte_carlo_json: json_field("monte_carlo"),
        trace_json: json_field("trace"),
        name: text_field("name")?,
        tags,
        idempotency_key: String::new(),
    })
}

pub async fn submit_experiment(
    client: &Client,
    arguments: SubmitExperimentArgs,
) -> anyhow::Result<ExitCode> {
    let text = read_json(&arguments.file)?;
    let mut request = experiment_request(&text, &arguments.file.display().to_string())?;
    if let Some(name) = arguments.name {
        request.name = name;
    }
    request.tags.extend(arguments.tags);
    let response = client.submit_experiment(request).await?;
    if !arguments.watch {
        print(&format!("{}\n", response.id))?;
        return Ok(ExitCode::SUCCESS);
    }
    follow_experiment(client, &response, arguments.format, arguments.units).await
}

pub async fn experiments(client: &Client, arguments: ExperimentsArgs) -> anyhow::Result<ExitCode> {
    let experiments = client.list_experiments(arguments.limit).await?;
    if experiments.is_empty() {
        eprintln!("no experiments");
        return Ok(ExitCode::SUCCESS);
    }
    let mut rows = vec![
        ["ID", "STATUS", "RUNS", "CREATED", "NAME"]
            .map(str::to_owned)
            .to_vec(),
    ];
    for experiment in &experiments {
        rows.push(vec![
            experiment.id.clone(),
            experiment.status.clone(),
            experiment.runs.len().to_string(),
            experiment.created_at.clone(),
            experiment.name.clone(),
        ]);
    }
    print(&aligned(&rows))?;
    Ok(ExitCode::SUCCESS)
}

/// A run's status with its outcome: `done (unstable)`.
fn status_with_outcome(run: &pb::Run) -> String {
    let outcome = outcome_name(run.outcome());
    if outcome.is_empty() {
        status_name(run.status()).to_owned()
    } else {
        format!("{} ({outcome})", status_name(run.status()))
    }
}

pub async fn runs(client: &Client, arguments: RunsArgs) -> anyhow::Result<ExitCode> {
    let filter = RunFilter {
        status: arguments.status,
        controller: arguments.controller,
        tag: arguments.tag,
        experiment_id: arguments.experiment,
    };
    let runs = client.list_runs(&filter, arguments.limit).await?;
    let mut rows = vec![
        ["ID", "STATUS", "CONTROLLER", "PROGRESS", "CREATED", "NAME"]
            .map(str::to_owned)
            .to_vec(),
    ];
    for run in &runs {
        rows.push(vec![
            run.id.clone(),
            status_with_outcome(run),
            run.controller.clone(),
            format!("{:.0}%", run.progress * 100.0),
            run.created_at.clone(),
            run.name.clone(),
        ]);
    }
    if runs.is_empty() {
        eprintln!("no runs match");
        return Ok(ExitCode::SUCCESS);
    }
    print(&aligned(&rows))?;
    Ok(ExitCode::SUCCESS)
}

pub async fn show(client: &Client, arguments: ShowArgs) -> anyhow::Result<ExitCode> {
    let run = client.run(&arguments.run).await?;
    if arguments.scenario {
        let scenario: serde_json::Value = serde_json::from_str(&run.scenario_json)
            .context("the server sent a scenario that is not JSON")?;
        print(&format!("{}\n", serde_json::to_string_pretty(&scenario)?))?;
        return Ok(ExitCode::SUCCESS);
    }
    let mut rows: Vec<Vec<String>> = Vec::new();
    let mut field = |name: &str, value: &str| {
        if !value.is_empty() {
            rows.push(vec![format!("{name}:"), value.to_owned()]);
        }
    };
    field("id", &run.id);
    field("name", &run.name);
    field("controller", &run.controller);
    field("status", &status_with_outcome(&run));
    field("progress", &format!("{:.1}%", run.progress * 100.0));
    field("experiment", &run.experiment_id);
    field("tags", &run.tags.join(", "));
    field("created", &run.created_at);
    field("started", &run.started_at);
    field("finished", &run.finished_at);
    field("attempts", &run.attempts.to_string());
    field("scenario hash", &run.scenario_hash);
    field("code version", &run.code_version);
    field("error", &run.error);
    let mut out = aligned(&rows);

    if run.status() == pb::RunStatus::Done {
        match client.metrics(&run.id).await {
            Ok(metrics) => {
                let mut names: Vec<&String> = metrics.values.keys().collect();
                names.sort();
                let mut rows = vec![["METRIC", "SI", "PAPER UNITS"].map(str::to_owned).to_vec()];
                for name in names {
                    rows.push(vec![
                        name.clone(),
                        format!("{}", metrics.values[name]),
                        metrics
                            .paper_units
                            .get(name)
                            .map(|value| format!("{value}"))
                            .unwrap_or_default(),
                    ]);
                }
                out.push('\n');
                out.push_str(&aligned(&rows));
            }
            Err(ClientError::NotFound(_)) => {}
            Err(error) => return Err(error.into()),
        }
    }
    print(&out)?;
    Ok(ExitCode::SUCCESS)
}

pub async fn table(client: &Client, arguments: TableArgs) -> anyhow::Result<ExitCode> {
    let table = client
        .comparison(
            &Comparison::Experiment(arguments.experiment),
            arguments.units,
        )
        .await?;
    print(&format_table(&table, arguments.format))?;
    Ok(ExitCode::SUCCESS)
}

pub async fn compare(client: &Client, arguments: CompareArgs) -> anyhow::Result<ExitCode> {
    let table = client
        .comparison(&Comparison::Runs(arguments.runs), arguments.units)
        .await?;
    print(&format_table(&table, arguments.format))?;
    Ok(ExitCode::SUCCESS)
}

pub async fn trace(client: &Client, arguments: TraceArgs) -> anyhow::Result<ExitCode> {
    if let (Some(from), Some(to)) = (arguments.from, arguments.to)
        && from > to
    {
        bail!("--from ({from} s) is after --to ({to} s)");
    }
    let query = TraceQuery {
        channels: arguments
            .channels
            .into_iter()
            .map(|channel| channel.trim().to_owned())
            .filter(|channel| !channel.is_empty())
            .collect(),
        from_s: arguments.from,
        to_s: arguments.to,
        max_points: arguments.max_points,
    };
    let trace = client.trace(&arguments.run, &query).await?;
    if arguments.csv {
        print_with(|out| trace.write_csv(out))?;
    } else {
        print_with(|out| {
            serde_json::to_writer(&mut *out, &trace.to_json())?;
            writeln!(out)
        })?;
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn cancel(client: &Client, arguments: CancelArgs) -> anyhow::Result<ExitCode> {
    let run = client.cancel_run(&arguments.run).await?;
    print(&format!("{}: {}\n", run.id, status_with_outcome(&run)))?;
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_experiment_file_maps_to_the_grpc_request() {
        let request = experiment_request(
            r#"{"preset": "paper", "controller": "pid", "name": "gains", "tags": ["a"],
                "sweep": {"parameters": [{"path": "/controller/kp/2", "values": [1, 2]}]}}"#,
            "f.json",
        )
        .unwrap();
        assert_eq!(request.preset, "paper");
        assert_eq!(request.controller, "pid");
        assert_eq!(request.tags, ["a"]);
        let sweep: serde_json::Value = serde_json::from_str(&request.sweep_json).unwrap();
        assert_eq!(sweep["parameters"][0]["values"][1], 2);
        assert!(request.runs_json.is_empty() && request.base_scenario_json.is_empty());
        let error = experiment_request(r#"{"preset": "paper", "swep": {}}"#, "f.json").unwrap_err();
        assert!(
            error.to_string().contains("unknown field `swep`"),
            "{error}"
        );
    }
}
