//! Figures of stored runs as SVG, drawn by `rovlab-plots`: Figure 6 (displacement), Figure 7
//! (tracking error), Figure 8 (thrust, with the saturation limits), and for MPC/AMPC runs the
//! solve time per step and the identified parameters, for one run, an experiment or any runs.
//!
//! `GET /v1/runs/{id}/figures/{name}.svg`, `GET /v1/experiments/{id}/figures/{name}.svg` and
//! `GET /v1/compare/figures/{name}.svg?runs=ID,ID`, with `name` one of `displacement`, `error`,
//! `thrust`, `solver`, `identification` and an optional `width` in pixels. The pickup time and
//! the saturation limits come from the run's resolved scenario, read by
//! [`rovlab_plots::scenario_marks`] (as the client reads them).
//!
//! Drawing is CPU work, so it runs on a blocking thread. Errors are problem+json like the rest of
//! the REST API.

use std::str::FromStr;

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;

use rovlab_plots::{
    Figure, FigureOptions, NamedSeries, PlotError, RunSeries, SeriesKind, TIME_COLUMN, ThrustLimits,
};

use super::error::ApiError;
use super::extract::ApiPath;
use super::rest::Params;
use crate::service::{MAX_COMPARED_RUNS, RunView, Service, ServiceError, TraceRequest};

/// Traces longer than this are reduced (min/max, every peak kept) before drawing, so a figure
/// of a very long run does not hold every row of every channel in memory at once.
const MAX_TRACE_ROWS: usize = 100_000;

/// The figure routes.
pub fn router(service: Service) -> Router {
    let state = FigureState { service };
    Router::new()
        .route("/v1/runs/{id}/figures/{file}", get(run_figure))
        .route(
            "/v1/experiments/{id}/figures/{file}",
            get(experiment_figure),
        )
        .route("/v1/compare/figures/{file}", get(compare_figure))
        .route_layer(axum::middleware::from_fn(
            super::extract::refuse_unknown_query,
        ))
        .with_state(state)
}

#[derive(Clone)]
pub(crate) struct FigureState {
    service: Service,
}

/// An error of a figure route: a service error, or a figure that does not exist (for this
/// name, or for these runs), which names the `figure` path segment.
pub(crate) enum FigureError {
    Service(ServiceError),
    NoFigure { status: StatusCode, rule: String },
}

impl From<ServiceError> for FigureError {
    fn from(error: ServiceError) -> Self {
        FigureError::Service(error)
    }
}

impl From<PlotError> for FigureError {
    fn from(error: PlotError) -> Self {
        match error {
            PlotError::InvalidOption { field, rule } => {
                let field = if field == "width_px" { "width" } else { field };
                FigureError::Service(ServiceError::invalid(field, rule))
            }
            PlotError::Drawing(message) => FigureError::Service(ServiceError::Internal(format!(
                "drawing a figure: {message}"
            ))),
            // The stored runs lack what the figure needs (a PID run has no solve times): there is
            // no such figure for them.
            other => FigureError::NoFigure {
                status: StatusCode::NOT_FOUND,
                rule: other.to_string(),
            },
        }
    }
}

impl IntoResponse for FigureError {
    fn into_response(self) -> Response {
        match self {
            FigureError::Service(error) => ApiError(error).into_response(),
            FigureError::NoFigure { status, rule } => {
                let mut problem = ApiError(ServiceError::NotFound {
                    what: "figure",
                    id: String::new(),
                })
                .problem();
                problem.status = status.as_u16();
                problem.title = status.canonical_reason().unwrap_or("Error").to_string();
                problem.detail = format!("figure: {rule}");
                problem.field = Some("figure".into());
                problem.rule = Some(rule);
                let body = serde_json::to_vec(&problem).unwrap_or_default();
                (
                    status,
                    [(
                        header::CONTENT_TYPE,
                        HeaderValue::from_static("application/problem+json"),
                    )],
                    body,
                )
                    .into_response()
            }
        }
    }
}

pub(crate) type FigureResult = Result<Response, FigureError>;

/// The figure named by the last path segment, `displacement.svg` and so on.
fn parse_figure(file: &str) -> Result<Figure, FigureError> {
    let unknown = || FigureError::NoFigure {
        status: StatusCode::NOT_FOUND,
        rule: format!(
            "unknown figure {file:?}; known: {}",
            Figure::ALL
                .iter()
                .map(|figure| format!("{figure}.svg"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let name = file.strip_suffix(".svg").ok_or_else(unknown)?;
    Figure::from_str(name).map_err(|_| unknown())
}

#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct FigureQuery {
    /// Width of the figure in pixels, 300 to 8000 (default 1200).
    #[param(value_type = Option<u32>, minimum = 300, maximum = 8000)]
    width: Option<String>,
    /// Comma-separated run ids (the compare route only).
    runs: Option<String>,
    /// Ignored: a version a client adds so caches fetch the figure again (the dashboard's `v`).
    #[allow(dead_code)]
    v: Option<String>,
}

impl FigureQuery {
    fn options(&self) -> Result<FigureOptions, ServiceError> {
        let mut options = FigureOptions::default();
        if let Some(width) = self.width.as_deref().filter(|w| !w.is_empty()) {
            options.width_px = width
                .parse()
                .map_err(|_| ServiceError::invalid("width", "must be a whole number of pixels"))?;
        }
        Ok(options)
    }
}

/// Figure of one run, as SVG.
#[utoipa::path(
    get, path = "/v1/runs/{id}/figures/{file}", params(("id" = String, Path), ("file" = String, Path, description = "displacement.svg | error.svg | thrust.svg | solver.svg | identification.svg", example = "displacement.svg"), FigureQuery),
    responses(
        (status = 200, description = "The figure", content_type = "image/svg+xml", body = String),
        (status = 404, description = "No such run, experiment or figure (for these runs)", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 409, description = "No trace yet", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 422, body = super::error::Problem, content_type = "application/problem+json"),
    )
)]
pub(crate) async fn run_figure(
    State(state): State<FigureState>,
    ApiPath((id, file)): ApiPath<(String, String)>,
    Params(params): Params<FigureQuery>,
) -> FigureResult {
    let figure = parse_figure(&file)?;
    let options = params.options()?;
    let run = state.service.get_run(&id).await?;
    let label = run.label.clone();
    let loaded = state.load(figure, run, label).await?;
    render(figure, vec![loaded], options).await
}

/// The runs of an experiment that have a trace, overlaid, as SVG.
#[utoipa::path(
    get, path = "/v1/experiments/{id}/figures/{file}", params(("id" = String, Path), ("file" = String, Path, description = "displacement.svg | error.svg | thrust.svg | solver.svg | identification.svg", example = "displacement.svg"), FigureQuery),
    responses(
        (status = 200, description = "The figure", content_type = "image/svg+xml", body = String),
        (status = 404, description = "No such run, experiment or figure (for these runs)", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 409, description = "No trace yet", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 422, body = super::error::Problem, content_type = "application/problem+json"),
    )
)]
pub(crate) async fn experiment_figure(
    State(state): State<FigureState>,
    ApiPath((id, file)): ApiPath<(String, String)>,
    Params(params): Params<FigureQuery>,
) -> FigureResult {
    let figure = parse_figure(&file)?;
    let options = params.options()?;
    let experiment = state.service.get_experiment(&id).await?;
    let mut loaded = Vec::with_capacity(experiment.runs.len());
    for member in &experiment.runs {
        if state.service.trace_shape(&member.id).await?.is_none() {
            continue;
        }
        let run = state.service.get_run(&member.id).await?;
        loaded.push(state.load(figure, run, member.label.clone()).await?);
    }
    if loaded.is_empty() {
        return Err(ServiceError::Conflict {
            field: "id".into(),
            rule: format!(
                "no run of the experiment has a trace yet (the experiment is {})",
                experiment.status
            ),
        }
        .into());
    }
    render(figure, loaded, options).await
}

/// Any runs, overlaid, labelled by controller (and by run id where two share a controller).
#[utoipa::path(
    get, path = "/v1/compare/figures/{file}", params(("file" = String, Path, description = "displacement.svg | error.svg | thrust.svg | solver.svg | identification.svg", example = "displacement.svg"), FigureQuery),
    responses(
        (status = 200, description = "The figure", content_type = "image/svg+xml", body = String),
        (status = 404, description = "No such run, experiment or figure (for these runs)", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 409, description = "No trace yet", body = super::error::Problem, content_type = "application/problem+json"),
        (status = 422, body = super::error::Problem, content_type = "application/problem+json"),
    )
)]
pub(crate) async fn compare_figure(
    State(state): State<FigureState>,
    ApiPath(file): ApiPath<String>,
    Params(params): Params<FigureQuery>,
) -> FigureResult {
    let figure = parse_figure(&file)?;
    let options = params.options()?;
    let ids: Vec<String> = params
        .runs
        .as_deref()
        .unwrap_or_default()
        .split(',')
        .map(str::trim)
        .filter(|id| !id.is_empty())
        .map(str::to_string)
        .collect();
    if ids.is_empty() {
        return Err(ServiceError::invalid("runs", "give at least one run id").into());
    }
    if ids.len() > MAX_COMPARED_RUNS {
        return Err(
            ServiceError::invalid("runs", format!("at most {MAX_COMPARED_RUNS} runs")).into(),
        );
    }
    let mut runs = Vec::with_capacity(ids.len());
    for (index, id) in ids.iter().enumerate() {
        let run = match state.service.get_run(id).await {
            Ok(run) => run,
            Err(ServiceError::NotFound { .. }) => {
                return Err(ServiceError::invalid(
                    format!("runs[{index}]"),
                    format!("no run has id {id:?}"),
                )
                .into());
            }
            Err(error) => return Err(error.into()),
        };
        if state.service.trace_shape(id).await?.is_none() {
            return Err(ServiceError::Conflict {
                field: format!("runs[{index}]"),
                rule: format!("the run is {} and has no trace", run.status.as_str()),
            }
            .into());
        }
        runs.push(run);
    }
    let labels = distinct_labels(&runs);
    let mut loaded = Vec::with_capacity(runs.len());
    for (run, label) in runs.into_iter().zip(labels) {
        loaded.push(state.load(figure, run, label).await?);
    }
    render(figure, loaded, options).await
}

/// The controller label of each run, with the run id added where two runs share a controller
/// (the plots give one legend entry per label).
fn distinct_labels(runs: &[RunView]) -> Vec<String> {
    runs.iter()
        .map(|run| {
            let shared = runs
                .iter()
                .filter(|other| other.controller == run.controller)
                .count()
                > 1;
            if shared {
                format!("{} ({})", run.controller, run.id)
            } else {
                run.controller.clone()
            }
        })
        .collect()
}

/// A run ready to draw, with what its scenario says about the figure.
struct LoadedRun {
    series: RunSeries,
    pickup_time_s: Option<f64>,
    thrust_limits: Vec<ThrustLimits>,
}

/// The trace channels a figure reads (those a trace lacks are left out; the plots name any
/// missing one that the figure cannot do without).
fn wanted_channel(figure: Figure, channel: &str) -> bool {
    const POSE: [&str; 6] = ["x", "y", "z", "phi", "theta", "psi"];
    let pose = POSE.contains(&channel);
    let reference = channel
        .strip_suffix("_ref")
        .is_some_and(|dof| POSE.contains(&dof));
    let error = ["e_", "error_"]
        .iter()
        .filter_map(|prefix| channel.strip_prefix(prefix))
        .chain(channel.strip_suffix("_error"))
        .any(|dof| POSE.contains(&dof));
    let thrust = channel
        .strip_prefix("thrust_")
        .is_some_and(|number| !number.is_empty() && number.bytes().all(|b| b.is_ascii_digit()));
    channel == TIME_COLUMN
        || channel == "payload_attached"
        || match figure {
            Figure::Displacement => pose || reference,
            Figure::Error => pose || reference || error,
            Figure::Thrust => thrust,
            Figure::Solver | Figure::Identification => false,
        }
}

/// How a stored series is drawn: by the solver figure (solve times, in ms) or the
/// identification figure (the AMPC's `ident_*` parameters and its fit residual).
fn series_kind(name: &str) -> Option<(SeriesKind, String, &'static str, f64)> {
    let solve = name.contains("solve_time") || name.contains("solve_seconds");
    if solve {
        let seconds = name.ends_with("_s") || name.contains("seconds");
        let scale = if seconds { 1e3 } else { 1.0 };
        return Some((SeriesKind::SolveTime, "solve time".into(), "ms", scale));
    }
    let parameter = ["ident_a_", "ident_b_", "ident_e_"]
        .iter()
        .any(|prefix| name.starts_with(prefix));
    if parameter || name == "ident_fit_rms" {
        return Some((SeriesKind::IdentifiedParameter, name.to_string(), "", 1.0));
    }
    None
}

impl FigureState {
    /// Reads what `figure` needs of `run` from the store.
    async fn load(
        &self,
        figure: Figure,
        run: RunView,
        label: String,
    ) -> Result<LoadedRun, ServiceError> {
        let marks = rovlab_plots::scenario_marks(&run.scenario);
        let Some(shape) = self.service.trace_shape(&run.id).await? else {
            return Err(ServiceError::Conflict {
                field: "id".into(),
                rule: format!("the run is {} and has no trace", run.status.as_str()),
            });
        };
        let mut series = RunSeries::new(label);
        match figure {
            Figure::Solver | Figure::Identification => {
                let wanted = match figure {
                    Figure::Solver => SeriesKind::SolveTime,
                    _ => SeriesKind::IdentifiedParameter,
                };
                for stored in self.service.decoded_series(&run.id).await? {
                    if let Some((kind, name, unit, scale)) = series_kind(&stored.name)
                        && kind == wanted
                    {
                        series = series.with_series(NamedSeries {
                            kind,
                            name,
                            unit: unit.into(),
                            time_s: stored.time_s,
                            values: stored
                                .values
                                .into_iter()
                                .map(|value| value * scale)
                                .collect(),
                        });
                    }
                }
            }
            _ => {
                let channels: Vec<String> = shape
                    .columns
                    .iter()
                    .filter(|channel| wanted_channel(figure, channel))
                    .cloned()
                    .collect();
                let max_points = if shape.rows > MAX_TRACE_ROWS {
                    MAX_TRACE_ROWS as u32
                } else {
                    0
                };
                let data = self
                    .service
                    .trace(
                        &run.id,
                        TraceRequest {
                            channels,
                            from_s: None,
                            to_s: None,
                            max_points,
                        },
                    )
                    .await?;
                series.columns = data.channels;
            }
        }
        let pickup_time_s = marks
            .pickup_time_s
            .or_else(|| rovlab_plots::pickup_time_s(&series));
        Ok(LoadedRun {
            series,
            pickup_time_s,
            thrust_limits: marks.thrust_limits,
        })
    }
}

/// Draws on a blocking thread and answers `image/svg+xml`.
async fn render(figure: Figure, runs: Vec<LoadedRun>, mut options: FigureOptions) -> FigureResult {
    options.pickup_time_s = runs.iter().find_map(|run| run.pickup_time_s);
    if figure == Figure::Thrust {
        options.thrust_limits = runs
            .iter()
            .map(|run| run.thrust_limits.clone())
            .find(|limits| !limits.is_empty())
            .unwrap_or_default();
    }
    let series: Vec<RunSeries> = runs.into_iter().map(|run| run.series).collect();
    let svg = tokio::task::spawn_blocking(move || rovlab_plots::render(figure, &series, &options))
        .await
        .map_err(|error| ServiceError::Internal(format!("drawing task: {error}")))??;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("image/svg+xml"),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        svg,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figure_names_need_the_svg_suffix_and_a_known_name() {
        assert!(matches!(parse_figure("thrust.svg"), Ok(Figure::Thrust)));
        assert!(parse_figure("thrust").is_err());
        assert!(parse_figure("bogus.svg").is_err());
    }

    #[test]
    fn each_figure_reads_only_its_channels() {
        assert!(wanted_channel(Figure::Thrust, "thrust_4"));
        assert!(!wanted_channel(Figure::Thrust, "desired_thrust_4"));
        assert!(!wanted_channel(Figure::Thrust, "x"));
        assert!(wanted_channel(Figure::Error, "error_psi"));
        assert!(wanted_channel(Figure::Displacement, "psi_ref"));
        assert!(!wanted_channel(Figure::Displacement, "psi_ref_dot"));
        assert!(wanted_channel(Figure::Identification, "t"));
    }

    #[test]
    fn the_paper_scenario_marks_the_pickup_and_the_thrust_at_five_volts() {
        let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None)
            .expect("the paper preset")
            .to_value();
        let marks = rovlab_plots::scenario_marks(&scenario);
        let (pickup, limits) = (marks.pickup_time_s, marks.thrust_limits);
        assert_eq!(pickup, Some(35.0));
        assert_eq!(limits.len(), 4);
        // f(±5 V) with the cubics of eq. (38i): thrusters 1-2 [0.6738, 0.7566, -0.3969, -1.2410],
        // thrusters 3-4 [0.7696, 0.03518, 1.256, -0.1574].
        let expected = [
            (-64.5665, 99.9145),
            (-64.5665, 99.9145),
            (-101.7579, 103.2021),
            (-101.7579, 103.2021),
        ];
        for (limit, (min, max)) in limits.iter().zip(expected) {
            assert!((limit.min_newtons - min).abs() < 1e-9, "{limit:?}");
            assert!((limit.max_newtons - max).abs() < 1e-9, "{limit:?}");
        }
    }

    #[test]
    fn a_scenario_that_no_longer_parses_draws_no_marks() {
        let marks = rovlab_plots::scenario_marks(&serde_json::json!({"vehicle": 1}));
        assert_eq!((marks.pickup_time_s, marks.thrust_limits.len()), (None, 0));
    }

    #[test]
    fn solve_times_in_seconds_are_drawn_in_milliseconds() {
        let (kind, _, unit, scale) = series_kind("mpc_solve_seconds").unwrap();
        assert_eq!((kind, unit, scale), (SeriesKind::SolveTime, "ms", 1e3));
        assert_eq!(
            series_kind("ident_a_w_w").map(|s| s.0),
            Some(SeriesKind::IdentifiedParameter)
        );
        assert!(series_kind("rls_alarm").is_none());
        assert!(series_kind("ident_rejected").is_none());
    }
}
