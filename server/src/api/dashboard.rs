//! The dashboard at `GET /`: one self-contained HTML page (inline CSS and JavaScript, nothing
//! from a CDN, no build step) over the REST API: runs and experiments with live status, the
//! paper suite and scenario submission, the Table-1 comparison and the figures.

use axum::Router;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

/// The page, embedded in the binary so the server needs no files at run time.
const DASHBOARD_HTML: &str = include_str!("../../assets/dashboard.html");

/// `GET /` (and `/dashboard`) serves the page.
pub fn router() -> Router {
    Router::new()
        .route("/", get(dashboard))
        .route("/dashboard", get(dashboard))
        .route_layer(axum::middleware::from_fn(
            super::extract::refuse_unknown_query,
        ))
}

async fn dashboard() -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/html; charset=utf-8"),
            ),
            // Everything the page needs is inline or on this origin.
            (
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(
                    "default-src 'self'; img-src 'self' data:; style-src 'unsafe-inline'; \
                     script-src 'unsafe-inline'; connect-src 'self'",
                ),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        DASHBOARD_HTML,
    )
        .into_response()
}
