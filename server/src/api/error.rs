//! One mapping of [`ServiceError`] for both APIs: RFC 9457 `application/problem+json` for REST and
//! tonic `Status` codes for gRPC. Both name the offending field and the rule it breaks.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use tracing::error;

use crate::service::ServiceError;

/// The body of every REST error.
#[derive(Debug, Clone, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Problem {
    /// A URI reference naming the kind of problem.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    /// The offending field (a JSON path such as `scenario.simulation.step_s`, or a parameter name).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The rule the field breaks.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rule: Option<String>,
}

/// A REST error response.
#[derive(Debug)]
pub struct ApiError(pub ServiceError);

impl From<ServiceError> for ApiError {
    fn from(error: ServiceError) -> Self {
        ApiError(error)
    }
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match &self.0 {
            ServiceError::Malformed { .. } => StatusCode::BAD_REQUEST,
            ServiceError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ServiceError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ServiceError::NotFound { .. } => StatusCode::NOT_FOUND,
            ServiceError::Conflict { .. } => StatusCode::CONFLICT,
            ServiceError::QueueFull { .. }
            | ServiceError::ClientQuota { .. }
            | ServiceError::RateLimited { .. } => StatusCode::TOO_MANY_REQUESTS,
            ServiceError::Busy { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::Unauthenticated { .. } => StatusCode::UNAUTHORIZED,
            ServiceError::Forbidden { .. } => StatusCode::FORBIDDEN,
            ServiceError::Unavailable
            | ServiceError::StorageUnavailable { .. }
            | ServiceError::TooManyStreams { .. }
            | ServiceError::TooManyExternalRuns { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn problem(&self) -> Problem {
        let status = self.status();
        let kind = match &self.0 {
            ServiceError::Malformed { .. } => "malformed-request",
            ServiceError::Invalid { .. } => "invalid-field",
            ServiceError::TooLarge { .. } => "body-too-large",
            ServiceError::NotFound { .. } => "not-found",
            ServiceError::Conflict { .. } => "conflict",
            ServiceError::QueueFull { .. } => "queue-full",
            ServiceError::ClientQuota { .. } => "client-quota",
            ServiceError::Busy { .. } => "busy",
            ServiceError::RateLimited { .. } => "rate-limited",
            ServiceError::Unauthenticated { .. } => "unauthenticated",
            ServiceError::Forbidden { .. } => "forbidden",
            ServiceError::TooManyStreams { .. } => "too-many-event-streams",
            ServiceError::TooManyExternalRuns { .. } => "too-many-external-runs",
            ServiceError::Unavailable => "shutting-down",
            ServiceError::StorageUnavailable { .. } => "storage-unavailable",
            ServiceError::Internal(_) => "internal",
        };
        Problem {
            kind: format!("/problems/{kind}"),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail: self.0.to_string(),
            field: self.0.field().map(str::to_string),
            rule: self.0.rule(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ServiceError::Internal(message) = &self.0 {
            error!(%message, "internal error");
        }
        let problem = self.problem();
        let body = serde_json::to_vec(&problem).unwrap_or_default();
        let mut response = (self.status(), body).into_response();
        response.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(retry_after_s) = self.0.retry_after_s() {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
        }
        if let ServiceError::Unauthenticated { .. } = &self.0 {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"rovlab\""),
            );
        }
        if let ServiceError::Forbidden { .. } = &self.0 {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"rovlab\", error=\"invalid_token\""),
            );
        }
        response
    }
}

/// The gRPC status of a service error; the message is `field: rule`.
pub fn to_status(error: ServiceError) -> tonic::Status {
    use tonic::Code;
    let code = match &error {
        ServiceError::Malformed { .. }
        | ServiceError::Invalid { .. }
        | ServiceError::TooLarge { .. } => Code::InvalidArgument,
        ServiceError::NotFound { .. } => Code::NotFound,
        ServiceError::Conflict { .. } => Code::FailedPrecondition,
        ServiceError::QueueFull { .. }
        | ServiceError::ClientQuota { .. }
        | ServiceError::RateLimited { .. }
        | ServiceError::TooManyStreams { .. }
        | ServiceError::TooManyExternalRuns { .. } => Code::ResourceExhausted,
        ServiceError::Busy { .. } => Code::Unavailable,
        ServiceError::Unauthenticated { .. } => Code::Unauthenticated,
        ServiceError::Forbidden { .. } => Code::PermissionDenied,
        ServiceError::Unavailable | ServiceError::StorageUnavailable { .. } => Code::Unavailable,
        ServiceError::Internal(message) => {
            error!(%message, "internal error");
            Code::Internal
        }
    };
    let mut status = tonic::Status::new(code, error.to_string());
    if let Some(field) = error.field()
        && let Ok(value) = field.parse()
    {
        status.metadata_mut().insert("rovlab-field", value);
    }
    if let Some(retry_after_s) = error.retry_after_s()
        && let Ok(value) = retry_after_s.to_string().parse()
    {
        status.metadata_mut().insert("retry-after", value);
    }
    status
}
