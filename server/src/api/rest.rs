//! REST under `/v1` (axum): thin handlers over [`Service`], problem+json errors, OpenAPI by utoipa.

use std::convert::Infallible;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::{Stream, StreamExt};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tower_http::timeout::TimeoutLayer;
use utoipa::OpenApi;

use rovlab_sim::experiment::table::Units;

use super::error::{ApiError, Problem};
use super::extract::{ApiPath, Client};
use crate::domain::RunStatus;
use crate::service::export::{self, ExportFormat};
use crate::service::{
    Comparison, ComparisonRequest, ExperimentRequest, ExperimentView, ListRuns, MetricsView, Page,
    RunEvent, RunRequest, RunSummary, RunView, SeriesView, Service, ServiceError, Submitted,
    SubmittedExperiment, TraceData, TraceRequest,
};

type ApiResult<T> = Result<T, ApiError>;

/// All REST routes, with the body limit and (except for event streams) a request timeout.
pub fn router(service: Service) -> Router {
    let body_limit = service.config().max_body_bytes;
    let calls = Router::new()
        .route("/v1/runs", post(submit_run).get(list_runs))
        .route("/v1/runs/{id}", get(get_run))
        .route("/v1/runs/{id}/cancel", post(cancel_run))
        .route("/v1/runs/{id}/metrics", get(run_metrics))
        .route("/v1/runs/{id}/trace", get(run_trace))
        .route("/v1/runs/{id}/series", get(run_series))
        .route(
            "/v1/experiments",
            post(submit_experiment).get(list_experiments),
        )
        .route("/v1/experiments/{id}", get(get_experiment))
        .route("/v1/experiments/{id}/table", get(experiment_table))
        .route("/v1/compare", get(compare))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/openapi.json", get(openapi))
        .route("/metrics", get(prometheus))
        .merge(super::export::router())
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            Duration::from_secs(60),
        ));
    // Event streams are long: no request timeout (their slots are capped in `watch_run`).
    let streams = Router::new().route("/v1/runs/{id}/events", get(run_events));
    calls
        .merge(streams)
        .route_layer(axum::middleware::from_fn(
            super::extract::refuse_unknown_query,
        ))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(service)
}

#[derive(OpenApi)]
#[openapi(
    info(title = "rovlab", description = "Experiment service for the trajectory control of an ROV carrying an object."),
    paths(
        submit_run, list_runs, get_run, cancel_run, run_events, run_metrics, run_trace, run_series, submit_experiment,
        list_experiments, get_experiment, experiment_table, compare, healthz, readyz, prometheus,
        super::figures::run_figure, super::figures::experiment_figure, super::figures::compare_figure,
        super::edits::delete_run, super::edits::edit_run, super::edits::delete_experiment, super::edits::edit_experiment,
        super::export::experiment_metrics
    ),
    modifiers(&CommonResponses),
    components(schemas(
        SseRunEvent, RunRequest, ExperimentRequest, Submitted, SubmittedExperiment, RunView, ExperimentView, MetricsView,
        RunEvent, Problem, crate::service::Deleted, crate::service::EditRequest, TableJson, TraceJson, SeriesView, RunSummary, Page<RunSummary>, Page<ExperimentView>,
        super::export::MetricColumnsJson, super::export::MetricRowJson, super::export::BinaryExport
    ))
)]
pub struct ApiDoc;

/// One server-sent event of `GET /v1/runs/{id}/events`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
struct SseRunEvent {
    /// `status` (the first event, and each change of status) or `progress`.
    event: String,
    /// A RunEvent as JSON.
    data: String,
}

/// Answers every operation can give besides its own: a malformed query (400), a missing or
/// unknown API token (401, 403), the rate limit (429), shutdown (503); and the optional bearer
/// token scheme.
struct CommonResponses;

impl utoipa::Modify for CommonResponses {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
        let problem = |description: &str| {
            ResponseBuilder::new()
                .description(description)
                .content(
                    "application/problem+json",
                    ContentBuilder::new()
                        .schema(Some(Ref::from_schema_name("Problem")))
                        .build(),
                )
                .build()
        };
        let common = [
            ("400", "A malformed request or query string"),
            ("401", "An API token is needed (servers with tokens)"),
            ("403", "The API token is not one of this server's"),
            (
                "429",
                "The client is over its rate limit or its quota of queued runs, or the queue is full; see Retry-After",
            ),
            (
                "503",
                "The server is shutting down, or (trace reads) every read permit is taken; see Retry-After",
            ),
            (
                "503",
                "The server is shutting down, or its storage fails (a full disk); see Retry-After",
            ),
        ];
        for item in openapi.paths.paths.values_mut() {
            for operation in [
                &mut item.get,
                &mut item.post,
                &mut item.put,
                &mut item.delete,
                &mut item.patch,
            ]
            .into_iter()
            .flatten()
            {
                for (status, description) in common {
                    operation
                        .responses
                        .responses
                        .entry(status.to_string())
                        .or_insert_with(|| problem(description).into());
                }
            }
        }
        if let Some(components) = openapi.components.as_mut() {
            components.add_security_scheme(
                "bearer",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
        }
    }
}

/// A JSON body: malformed JSON is a 400 naming `body`, a body over the limit 413, a value of the
/// wrong shape 422 naming its JSON path.
pub struct JsonBody(pub serde_json::Value);

impl FromRequest<Service> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(request: Request, service: &Service) -> Result<Self, Self::Rejection> {
        let bytes = Bytes::from_request(request, service)
            .await
            .map_err(|rejection| {
                if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError(ServiceError::TooLarge {
                        field: "body".into(),
                        limit: service.config().max_body_bytes,
                    })
                } else {
                    ApiError(ServiceError::malformed("body", rejection.body_text()))
                }
            })?;
        serde_json::from_slice(&bytes)
            .map(JsonBody)
            .map_err(|error| {
                ApiError(ServiceError::malformed(
                    "body",
                    format!("must be valid JSON: {error}"),
                ))
            })
    }
}

/// Deserialises a JSON value into `T`; a mismatch names the JSON path.
pub(super) fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, ServiceError> {
    serde_path_to_error::deserialize(value).map_err(|error| {
        let path = error.path().to_string();
        ServiceError::invalid(
            if path == "." { "body".into() } else { path },
            error.inner().to_string(),
        )
    })
}

/// Query parameters; a malformed query string is a 400 naming `query`.
pub struct Params<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for Params<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(value)| Params(value))
            .map_err(|rejection| ApiError(ServiceError::malformed("query", rejection.body_text())))
    }
}

fn parse_number<T: std::str::FromStr>(
    field: &str,
    text: Option<&str>,
    rule: &str,
) -> Result<Option<T>, ServiceError> {
    match text {
        None | Some("") => Ok(None),
        Some(text) => text
            .parse()
            .map(Some)
            .map_err(|_| ServiceError::invalid(field, rule)),
    }
}

/// Splits a comma-separated list, dropping empty items.
fn comma_list(text: Option<&str>) -> Vec<String> {
    text.unwrap_or_default()
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect()
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Json,
    Csv,
    Markdown,
}

fn parse_format(text: Option<&str>, allowed: &[Format]) -> Result<Format, ServiceError> {
    let format = match text.unwrap_or_default() {
        "" | "json" => Some(Format::Json),
        "csv" => Some(Format::Csv),
        "md" | "markdown" => Some(Format::Markdown),
        _ => None,
    };
    match format {
        Some(format) if allowed.contains(&format) => Ok(format),
        _ => {
            let names: Vec<&str> = allowed
                .iter()
                .map(|format| match format {
                    Format::Json => "json",
                    Format::Csv => "csv",
                    Format::Markdown => "md",
                })
                .collect();
            Err(ServiceError::invalid(
                "format",
                format!("must be one of: {}", names.join(", ")),
            ))
        }
    }
}

fn text_response(content_type: &'static str, body: String) -> Response {
    (
        [(header::CONTENT_TYPE, HeaderValue::from_static(content_type))],
        body,
    )
        .into_response()
}

/// Queue one run.
///
/// The body is a whole scenario (the JSON of `rovlab-sim preset`, or a run's `scenario`), or
/// `{"preset": "paper", "controller": "pid", "overrides": {...}, "name": ..., "tags": [...]}`, or
/// `{"scenario": {...}, "overrides": ..., "name": ..., "tags": ...}`. The run is committed before
/// the answer. An `Idempotency-Key` header makes resubmission return the same run.
#[utoipa::path(
    post, path = "/v1/runs", request_body = RunRequest,
    params(("Idempotency-Key" = Option<String>, Header, description = "Resubmitting with the same key returns the same run")),
    responses(
        (status = 202, description = "Queued", body = Submitted),
        (status = 400, body = Problem, content_type = "application/problem+json"), (status = 413, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The key was used with another request", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full; see Retry-After", body = Problem, content_type = "application/problem+json"),
    )
)]
async fn submit_run(
    State(service): State<Service>,
    Client(client): Client,
    headers: HeaderMap,
    JsonBody(body): JsonBody,
) -> ApiResult<Response> {
    let envelope = body
        .as_object()
        .is_some_and(|object| object.contains_key("scenario") || object.contains_key("preset"));
    let mut request: RunRequest = if envelope {
        from_value(body)?
    } else if body.as_object().is_some_and(|object| object.is_empty()) {
        return Err(ServiceError::invalid("scenario", "give a scenario, or a preset").into());
    } else {
        RunRequest {
            scenario: Some(body),
            ..Default::default()
        }
    };
    request.idempotency_key = idempotency_key(&headers)?;
    request.client = Some(client);
    let submitted = service.submit_run(request).await?;
    let mut response = (StatusCode::ACCEPTED, Json(&submitted)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/runs/{}", submitted.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    if submitted.replayed {
        response
            .headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(response)
}

/// The `Idempotency-Key` header; errors name it `idempotency_key`, as the service and gRPC do.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ServiceError> {
    headers
        .get("idempotency-key")
        .map(|key| {
            key.to_str().map(str::to_string).map_err(|_| {
                ServiceError::invalid(
                    "idempotency_key",
                    "the Idempotency-Key header must be visible ASCII",
                )
            })
        })
        .transpose()
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct ListRunsQuery {
    /// queued | running | done | failed | cancelled
    #[param(pattern = "^(queued|running|done|failed|cancelled)$")]
    status: Option<String>,
    /// Controller label or name (PID, mf_hosmc_aw, ...).
    controller: Option<String>,
    tag: Option<String>,
    experiment: Option<String>,
    experiment_id: Option<String>,
    /// 1 to 500 (default 50).
    #[param(value_type = Option<u32>, minimum = 1, maximum = 500)]
    page_size: Option<String>,
    page_token: Option<String>,
}

/// Runs, newest first, with keyset pagination: summaries (no scenario; `GET /v1/runs/{id}` has it).
#[utoipa::path(
    get, path = "/v1/runs", params(ListRunsQuery),
    responses((status = 200, body = Page<RunSummary>), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
async fn list_runs(
    State(service): State<Service>,
    Params(query): Params<ListRunsQuery>,
) -> ApiResult<Json<Page<RunSummary>>> {
    let page_size = parse_number(
        "page_size",
        query.page_size.as_deref(),
        "must be a whole number from 1 to 500",
    )?;
    let page = service
        .list_runs(ListRuns {
            status: query.status,
            controller: query.controller,
            tag: query.tag,
            experiment_id: query.experiment_id.or(query.experiment),
            page_size,
            page_token: query.page_token,
        })
        .await?;
    Ok(Json(page))
}

/// One run, with its fully resolved scenario.
#[utoipa::path(get, path = "/v1/runs/{id}", params(("id" = String, Path)), responses((status = 200, body = RunView), (status = 404, body = Problem, content_type = "application/problem+json")))]
async fn get_run(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<RunView>> {
    Ok(Json(service.get_run(&id).await?))
}

/// Cancel a run: a queued run at once, a running one within about 100 plant steps.
#[utoipa::path(
    post, path = "/v1/runs/{id}/cancel", params(("id" = String, Path)),
    responses((status = 200, body = RunView), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 409, description = "Already ended", body = Problem, content_type = "application/problem+json"))
)]
async fn cancel_run(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<RunView>> {
    Ok(Json(service.cancel_run(&id).await?))
}

/// Server-sent events of a run until it ends: `status` events when the status changes (the first
/// event is one), `progress` events in between; each carries a RunEvent as JSON.
#[utoipa::path(
    get, path = "/v1/runs/{id}/events", params(("id" = String, Path)),
    responses((status = 200, description = "text/event-stream: each event's data is a RunEvent as JSON", content_type = "text/event-stream", body = SseRunEvent), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 503, description = "--max-event-streams streams are open; retry after Retry-After", body = Problem, content_type = "application/problem+json"))
)]
async fn run_events(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let events = service.watch_run(&id).await?;
    let mut last_status: Option<RunStatus> = None;
    let stream = events.map(move |event| {
        let kind = if last_status == Some(event.status) {
            "progress"
        } else {
            "status"
        };
        last_status = Some(event.status);
        Ok(Event::default()
            .event(kind)
            .json_data(&event)
            .unwrap_or_default())
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Metrics of a run (SI, and Table 1's units).
#[utoipa::path(
    get, path = "/v1/runs/{id}/metrics", params(("id" = String, Path)),
    responses((status = 200, body = MetricsView), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 409, description = "Not ended yet", body = Problem, content_type = "application/problem+json"))
)]
async fn run_metrics(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<MetricsView>> {
    Ok(Json(service.metrics(&id).await?))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct TraceQuery {
    /// Comma-separated channel names (t, x, ..., thrust_1, ...); default all.
    channels: Option<String>,
    /// Start time (s), inclusive.
    #[param(value_type = Option<f64>)]
    from: Option<String>,
    /// End time (s), inclusive.
    #[param(value_type = Option<f64>)]
    to: Option<String>,
    /// Min/max downsampling to at most this many points (not 1); 0 or absent is full resolution.
    #[param(value_type = Option<u32>)]
    max_points: Option<String>,
    /// json (default) | csv | arrow (Arrow IPC stream) | parquet
    #[param(pattern = "^(json|csv|arrow|parquet)$")]
    format: Option<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
struct ChannelJson {
    name: String,
    /// Samples; NaN is null.
    values: Vec<f64>,
}

/// A trace, column by column.
#[derive(Debug, Serialize, utoipa::ToSchema)]
struct TraceJson {
    run_id: String,
    total_rows: usize,
    first_row: usize,
    selected_rows: usize,
    points: usize,
    downsampled: bool,
    channels: Vec<ChannelJson>,
}

impl From<TraceData> for TraceJson {
    fn from(data: TraceData) -> Self {
        TraceJson {
            points: data.channels.first().map_or(0, |(_, v)| v.len()),
            run_id: data.run_id,
            total_rows: data.total_rows,
            first_row: data.first_row,
            selected_rows: data.selected_rows,
            downsampled: data.downsampled,
            channels: data
                .channels
                .into_iter()
                .map(|(name, values)| ChannelJson { name, values })
                .collect(),
        }
    }
}

fn trace_csv(data: &TraceData) -> String {
    use std::fmt::Write as _;
    let names: Vec<&str> = data
        .channels
        .iter()
        .map(|(name, _)| name.as_str())
        .collect();
    let rows = data.channels.first().map_or(0, |(_, v)| v.len());
    let mut out = String::with_capacity(rows * names.len() * 12 + 64);
    let _ = writeln!(out, "{}", names.join(","));
    for row in 0..rows {
        for (i, (_, values)) in data.channels.iter().enumerate() {
            if i > 0 {
                out.push(',');
            }
            let _ = write!(out, "{}", values[row]);
        }
        out.push('\n');
    }
    out
}

/// The buffered body of a trace, as the downsampled path sends it: what the streamed body of a
/// full-resolution trace equals byte for byte.
pub fn buffered_trace_body(data: TraceData, csv: bool) -> Vec<u8> {
    if csv {
        trace_csv(&data).into_bytes()
    } else {
        serde_json::to_vec(&TraceJson::from(data)).unwrap_or_default()
    }
}

/// The stored trace: full resolution by default, a time window, min/max downsampling.
#[utoipa::path(
    get, path = "/v1/runs/{id}/trace", params(("id" = String, Path), TraceQuery),
    responses((status = 200, description = "The trace (format=json), or CSV, Arrow IPC (stream) or Parquet", content((TraceJson = "application/json"), (String = "text/csv"), (super::export::BinaryExport = "application/vnd.apache.arrow.stream"), (super::export::BinaryExport = "application/vnd.apache.parquet"))), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 409, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
async fn run_trace(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
    Params(query): Params<TraceQuery>,
) -> ApiResult<Response> {
    let binary = super::export::binary_format(query.format.as_deref());
    let format = match binary {
        Some(_) => Format::Json,
        None => parse_format(query.format.as_deref(), &[Format::Json, Format::Csv])
            .map_err(with_binary_formats)?,
    };
    let request = TraceRequest {
        channels: comma_list(query.channels.as_deref()),
        from_s: parse_number("from", query.from.as_deref(), "must be a number of seconds")?,
        to_s: parse_number("to", query.to.as_deref(), "must be a number of seconds")?,
        max_points: parse_number(
            "max_points",
            query.max_points.as_deref(),
            "must be a whole number",
        )?
        .unwrap_or(0),
    };
    if binary.is_none()
        && let Some(blocks) = service.trace_blocks(&id, &request).await?
    {
        let (content_type, body) = match format {
            Format::Csv => (
                "text/csv; charset=utf-8",
                super::trace_body::csv_body(blocks),
            ),
            _ => ("application/json", super::trace_body::json_body(blocks)),
        };
        return Ok((
            [(header::CONTENT_TYPE, HeaderValue::from_static(content_type))],
            body,
        )
            .into_response());
    }
    let data = service.trace(&id, request).await?;
    if let Some(binary) = binary {
        let bytes = export::encode(&export::trace_batch(&data)?, binary)?;
        return Ok(super::export::binary_response(bytes, binary, &id));
    }
    Ok(match format {
        Format::Csv => text_response("text/csv; charset=utf-8", trace_csv(&data)),
        _ => Json(TraceJson::from(data)).into_response(),
    })
}

/// The controller's series of an ended run: MPC solve times, the adaptive MPC's identified
/// parameters; empty for controllers that report none.
#[utoipa::path(
    get, path = "/v1/runs/{id}/series", params(("id" = String, Path)),
    responses((status = 200, body = SeriesView), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 409, description = "Not ended yet", body = Problem, content_type = "application/problem+json"))
)]
async fn run_series(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<SeriesView>> {
    Ok(Json(service.series(&id).await?))
}

/// Queue a batch of runs. `{"preset": "paper"}` submits Table 1's suite; otherwise a base
/// (`base` scenario, or `preset` with `controller`) with `runs` (merge patches) or a `sweep`.
/// An `Idempotency-Key` header makes resubmission return the same experiment.
#[utoipa::path(
    post, path = "/v1/experiments", request_body = ExperimentRequest,
    params(("Idempotency-Key" = Option<String>, Header, description = "Resubmitting with the same key returns the same experiment")),
    responses(
        (status = 409, description = "The key was used with another request", body = Problem, content_type = "application/problem+json"),
        (status = 202, body = SubmittedExperiment),
        (status = 400, body = Problem, content_type = "application/problem+json"), (status = 413, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"), (status = 429, body = Problem, content_type = "application/problem+json"),
    )
)]
async fn submit_experiment(
    State(service): State<Service>,
    Client(client): Client,
    headers: HeaderMap,
    JsonBody(body): JsonBody,
) -> ApiResult<Response> {
    let mut request: ExperimentRequest = from_value(body)?;
    request.idempotency_key = idempotency_key(&headers)?;
    request.client = Some(client);
    let submitted = service.submit_experiment(request).await?;
    let mut response = (StatusCode::ACCEPTED, Json(&submitted)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/experiments/{}", submitted.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    if submitted.replayed {
        response
            .headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(response)
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct PageQuery {
    /// 1 to 500 (default 50).
    #[param(value_type = Option<u32>, minimum = 1, maximum = 500)]
    page_size: Option<String>,
    page_token: Option<String>,
}

/// Experiments, newest first.
#[utoipa::path(get, path = "/v1/experiments", params(PageQuery), responses((status = 200, body = Page<ExperimentView>), (status = 422, body = Problem, content_type = "application/problem+json")))]
async fn list_experiments(
    State(service): State<Service>,
    Params(query): Params<PageQuery>,
) -> ApiResult<Json<Page<ExperimentView>>> {
    let page_size = parse_number(
        "page_size",
        query.page_size.as_deref(),
        "must be a whole number from 1 to 500",
    )?;
    Ok(Json(
        service
            .list_experiments(page_size, query.page_token)
            .await?,
    ))
}

/// One experiment and the state of its runs.
#[utoipa::path(get, path = "/v1/experiments/{id}", params(("id" = String, Path)), responses((status = 200, body = ExperimentView), (status = 404, body = Problem, content_type = "application/problem+json")))]
async fn get_experiment(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<ExperimentView>> {
    Ok(Json(service.get_experiment(&id).await?))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct TableQuery {
    /// json (default) | csv | md | arrow (Arrow IPC stream) | parquet
    #[param(pattern = "^(json|csv|md|markdown|arrow|parquet)$")]
    format: Option<String>,
    /// si (default) | paper
    #[param(pattern = "^(si|paper)$")]
    units: Option<String>,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct CompareQuery {
    /// Comma-separated run ids.
    runs: Option<String>,
    /// A Monte Carlo experiment, for `paired`.
    experiment: Option<String>,
    /// true: the paired comparison of two columns of a Monte Carlo experiment (`experiment`,
    /// `columns`): mean difference over common samples with its 95 % interval.
    paired: Option<bool>,
    /// Comma-separated column labels, e.g. `PID,MPC` (with `paired`).
    columns: Option<String>,
    /// json (default) | csv | md | arrow (Arrow IPC stream) | parquet
    #[param(pattern = "^(json|csv|md|markdown|arrow|parquet)$")]
    format: Option<String>,
    /// si (default) | paper
    #[param(pattern = "^(si|paper)$")]
    units: Option<String>,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
struct TableRowJson {
    /// Metric key (rmse_x, ...).
    metric: String,
    /// Monte Carlo tables: mean | std | p5 | p50 | p95 | ci95 (the 95 % Student t half-width of
    /// the mean), count, fraction; paired: mean, ci95, ci95_low, ci95_high, count.
    #[serde(skip_serializing_if = "Option::is_none")]
    stat: Option<String>,
    /// Human label with units.
    label: String,
    /// One per column; null where a run lacks the metric.
    values: Vec<Option<f64>>,
}

/// Table 1 for a set of runs: one column per run, labelled with the controller, Table 1's rows first.
#[derive(Debug, Serialize, utoipa::ToSchema)]
struct TableJson {
    /// `complete` when every compared run has ended; `incomplete` while some are queued or
    /// running (their columns are empty, listed in `unfinished_run_ids`).
    #[schema(example = "complete")]
    status: String,
    units: String,
    columns: Vec<String>,
    /// One per column; for a Monte Carlo experiment every run, column by column.
    run_ids: Vec<String>,
    /// The compared runs that have not ended yet.
    unfinished_run_ids: Vec<String>,
    /// Monte Carlo experiments: samples per column.
    #[serde(skip_serializing_if = "Option::is_none")]
    samples_per_column: Option<usize>,
    rows: Vec<TableRowJson>,
}

/// A table route's format: json, csv, md, or an export (`arrow`, `parquet`).
fn table_format(text: Option<&str>) -> Result<TableFormat, ServiceError> {
    if let Some(binary) = super::export::binary_format(text) {
        return Ok(TableFormat::Binary(binary));
    }
    parse_format(text, &[Format::Json, Format::Csv, Format::Markdown])
        .map(TableFormat::Text)
        .map_err(with_binary_formats)
}

enum TableFormat {
    Text(Format),
    Binary(ExportFormat),
}

/// The rule of a bad `format`, with the export formats every such route also takes.
fn with_binary_formats(error: ServiceError) -> ServiceError {
    match error {
        ServiceError::Invalid { field, rule } if field == "format" => {
            ServiceError::invalid(field, format!("{rule}, arrow, parquet"))
        }
        error => error,
    }
}

fn table_response(comparison: Comparison, format: TableFormat) -> ApiResult<Response> {
    let format = match format {
        TableFormat::Binary(binary) => {
            let bytes = export::encode(&export::table_batch(&comparison)?, binary)?;
            return Ok(super::export::binary_response(bytes, binary, "table"));
        }
        TableFormat::Text(format) => format,
    };
    Ok(match format {
        Format::Csv => text_response("text/csv; charset=utf-8", comparison.table.to_csv()),
        Format::Markdown => text_response("text/markdown; charset=utf-8", comparison.markdown()),
        Format::Json => Json(TableJson {
            status: comparison.status().into(),
            units: if comparison.units == Units::Paper {
                "paper"
            } else {
                "si"
            }
            .into(),
            columns: comparison.table.columns,
            run_ids: comparison.run_ids,
            unfinished_run_ids: comparison.unfinished_run_ids,
            samples_per_column: comparison.samples_per_column,
            rows: comparison
                .table
                .rows
                .into_iter()
                .map(|row| TableRowJson {
                    metric: row.metric,
                    stat: row.stat,
                    label: row.label,
                    values: row
                        .values
                        .into_iter()
                        .map(|v| v.filter(|v| v.is_finite()))
                        .collect(),
                })
                .collect(),
        })
        .into_response(),
    })
}

/// Table 1 for an experiment.
#[utoipa::path(
    get, path = "/v1/experiments/{id}/table", params(("id" = String, Path), TableQuery),
    responses((status = 200, description = "The table (format=json), or CSV or Markdown", content((TableJson = "application/json"), (String = "text/csv"), (String = "text/markdown"), (super::export::BinaryExport = "application/vnd.apache.arrow.stream"), (super::export::BinaryExport = "application/vnd.apache.parquet"))), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
async fn experiment_table(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
    Params(query): Params<TableQuery>,
) -> ApiResult<Response> {
    let format = table_format(query.format.as_deref())?;
    let comparison = service
        .comparison(ComparisonRequest {
            experiment_id: Some(id),
            units: query.units,
            ..Default::default()
        })
        .await?;
    table_response(comparison, format)
}

/// Table 1 for any runs.
#[utoipa::path(
    get, path = "/v1/compare", params(CompareQuery),
    responses((status = 200, description = "The table (format=json), or CSV or Markdown", content((TableJson = "application/json"), (String = "text/csv"), (String = "text/markdown"), (super::export::BinaryExport = "application/vnd.apache.arrow.stream"), (super::export::BinaryExport = "application/vnd.apache.parquet"))), (status = 404, description = "No experiment has that id (with experiment=)", body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
async fn compare(
    State(service): State<Service>,
    Params(query): Params<CompareQuery>,
) -> ApiResult<Response> {
    let format = table_format(query.format.as_deref())?;
    let comparison = service
        .comparison(ComparisonRequest {
            experiment_id: query.experiment,
            run_ids: comma_list(query.runs.as_deref()),
            units: query.units,
            paired: query.paired.unwrap_or(false),
            columns: comma_list(query.columns.as_deref()),
        })
        .await?;
    table_response(comparison, format)
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "ok", content_type = "text/plain", body = String)))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Readiness: the database answers and takes a write, its file is the one opened, the disk has
/// room, no storage fault was seen in the last seconds, and the server is not shutting down.
#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "ready", content_type = "text/plain", body = String), (status = 503, body = Problem, content_type = "application/problem+json")))]
async fn readyz(State(service): State<Service>) -> ApiResult<&'static str> {
    service.ready().await?;
    Ok("ready\n")
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
async fn prometheus(State(service): State<Service>) -> ApiResult<Response> {
    Ok(text_response(
        "text/plain; version=0.0.4; charset=utf-8",
        service.prometheus().await?,
    ))
}

async fn openapi() -> Response {
    let json = ApiDoc::openapi().to_json().unwrap_or_default();
    text_response("application/json", json)
}

async fn method_not_allowed(request: Request) -> Response {
    let problem = Problem {
        kind: "/problems/method-not-allowed".into(),
        title: "Method Not Allowed".into(),
        status: 405,
        detail: format!(
            "{} is not allowed on {}",
            request.method(),
            request.uri().path()
        ),
        field: None,
        rule: None,
    };
    let mut response = (StatusCode::METHOD_NOT_ALLOWED, Json(problem)).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/problem+json"),
    );
    response
}

async fn not_found(request: Request) -> ApiError {
    ApiError(ServiceError::NotFound {
        what: "route",
        id: request.uri().path().to_string(),
    })
}
