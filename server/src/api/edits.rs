//! REST routes that delete, rename and retag: `DELETE` and `PATCH` of `/v1/runs/{id}` and
//! `/v1/experiments/{id}`, beside the `GET`s of the same paths in [`super::rest`].

use std::time::Duration;

use axum::extract::{DefaultBodyLimit, State};
use axum::http::StatusCode;
use axum::routing::delete;
use axum::{Json, Router};
use tower_http::timeout::TimeoutLayer;

use super::error::{ApiError, Problem};
use super::extract::ApiPath;
use super::rest::{JsonBody, from_value};
use crate::service::{Deleted, EditRequest, ExperimentView, RunView, Service};

type ApiResult<T> = Result<T, ApiError>;

/// The routes, with the same body limit and request timeout as the rest of the API.
pub fn router(service: Service) -> Router {
    let body_limit = service.config().max_body_bytes;
    Router::new()
        .route("/v1/runs/{id}", delete(delete_run).patch(edit_run))
        .route(
            "/v1/experiments/{id}",
            delete(delete_experiment).patch(edit_experiment),
        )
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            Duration::from_secs(60),
        ))
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(service)
}

/// Delete a run with its metrics, trace and series. A queued or running run is cancelled first.
#[utoipa::path(
    delete, path = "/v1/runs/{id}", params(("id" = String, Path)),
    responses((status = 200, description = "Deleted", body = Deleted), (status = 404, body = Problem, content_type = "application/problem+json"))
)]
pub(crate) async fn delete_run(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<Deleted>> {
    Ok(Json(service.delete_run(&id).await?))
}

/// Rename or retag a run: `{"name": ..., "tags": [...]}`, either or both; `tags` replaces the set.
#[utoipa::path(
    patch, path = "/v1/runs/{id}", params(("id" = String, Path)), request_body = EditRequest,
    responses((status = 200, body = RunView), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 413, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
pub(crate) async fn edit_run(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
    JsonBody(body): JsonBody,
) -> ApiResult<Json<RunView>> {
    let edit: EditRequest = from_value(body)?;
    Ok(Json(service.edit_run(&id, edit).await?))
}

/// Delete an experiment and its runs (queued and running ones are cancelled first).
#[utoipa::path(
    delete, path = "/v1/experiments/{id}", params(("id" = String, Path)),
    responses((status = 200, description = "Deleted, with the runs deleted with it", body = Deleted), (status = 404, body = Problem, content_type = "application/problem+json"))
)]
pub(crate) async fn delete_experiment(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<Deleted>> {
    Ok(Json(service.delete_experiment(&id).await?))
}

/// Rename or retag an experiment (its runs keep their names and tags).
#[utoipa::path(
    patch, path = "/v1/experiments/{id}", params(("id" = String, Path)), request_body = EditRequest,
    responses((status = 200, body = ExperimentView), (status = 404, body = Problem, content_type = "application/problem+json"), (status = 413, body = Problem, content_type = "application/problem+json"), (status = 422, body = Problem, content_type = "application/problem+json"))
)]
pub(crate) async fn edit_experiment(
    State(service): State<Service>,
    ApiPath(id): ApiPath<String>,
    JsonBody(body): JsonBody,
) -> ApiResult<Json<ExperimentView>> {
    let edit: EditRequest = from_value(body)?;
    Ok(Json(service.edit_experiment(&id, edit).await?))
}
