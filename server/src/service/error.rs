//! What can go wrong in a service call. Both APIs map these the same way (see `api::error`).

use rovlab_sim::SpecError;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The request is not well-formed (not JSON, wrong type...). REST 400, gRPC INVALID_ARGUMENT.
    #[error("{field}: {rule}")]
    Malformed { field: String, rule: String },
    /// A value breaks a rule. REST 422, gRPC INVALID_ARGUMENT.
    #[error("{field}: {rule}")]
    Invalid { field: String, rule: String },
    /// The request body is over the limit. REST 413, gRPC INVALID_ARGUMENT.
    #[error("{field}: must be at most {limit} bytes")]
    TooLarge { field: String, limit: usize },
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    /// The request conflicts with the state of a resource. REST 409, gRPC FAILED_PRECONDITION.
    #[error("{field}: {rule}")]
    Conflict { field: String, rule: String },
    /// The queue is full. REST 429 with Retry-After, gRPC RESOURCE_EXHAUSTED.
    #[error("the queue is full ({queued} runs waiting); retry in {retry_after_s} s")]
    QueueFull { queued: i64, retry_after_s: u64 },
    /// A call that needs a token came without one. REST 401, gRPC UNAUTHENTICATED.
    #[error("authorization: {rule}")]
    Unauthenticated { rule: String },
    /// The token given is not one of the server's. REST 403, gRPC PERMISSION_DENIED.
    #[error("authorization: {rule}")]
    Forbidden { rule: String },
    /// The client is over its request rate. REST 429 with Retry-After, gRPC RESOURCE_EXHAUSTED.
    #[error("too many requests from this client; retry in {retry_after_s} s")]
    RateLimited { retry_after_s: u64 },
    /// The client has this many runs queued, its quota. REST 429 with Retry-After, gRPC
    /// RESOURCE_EXHAUSTED.
    #[error(
        "this client has {queued} runs queued, its quota is {limit}; retry in {retry_after_s} s"
    )]
    ClientQuota {
        queued: i64,
        limit: usize,
        retry_after_s: u64,
    },
    /// Too many heavy reads (traces) at once. REST 503 with Retry-After, gRPC UNAVAILABLE.
    #[error("too many trace reads at once; retry in {retry_after_s} s")]
    Busy { retry_after_s: u64 },
    /// Every watch stream slot (`--max-event-streams`, SSE and gRPC WatchRun together) is taken.
    /// REST 503 with Retry-After, gRPC RESOURCE_EXHAUSTED.
    #[error("{limit} event streams are open, the most this server serves; retry later")]
    TooManyStreams { limit: usize },
    /// Every external-controller slot (`--max-external-runs`) is taken. gRPC RESOURCE_EXHAUSTED.
    #[error("{limit} external-controller runs are running, the most this server runs; retry later")]
    TooManyExternalRuns { limit: usize },
    /// Shutting down. REST 503, gRPC UNAVAILABLE.
    #[error("the server is shutting down")]
    Unavailable,
    /// The storage fails (a full disk, an I/O error, the database file gone). REST 503 with
    /// Retry-After, gRPC UNAVAILABLE with `retry-after`.
    #[error("storage unavailable: {cause}; retry in {retry_after_s} s")]
    StorageUnavailable { cause: String, retry_after_s: u64 },
    /// A bug or a database failure. REST 500, gRPC INTERNAL. The message is logged, not shown.
    #[error("internal error")]
    Internal(String),
}

impl ServiceError {
    pub fn invalid(field: impl Into<String>, rule: impl Into<String>) -> Self {
        ServiceError::Invalid {
            field: field.into(),
            rule: rule.into(),
        }
    }

    pub fn malformed(field: impl Into<String>, rule: impl Into<String>) -> Self {
        ServiceError::Malformed {
            field: field.into(),
            rule: rule.into(),
        }
    }

    /// A core validation error, its field path put under `prefix` (e.g. `scenario`).
    pub fn spec(error: SpecError, prefix: &str) -> Self {
        let error = if prefix.is_empty() {
            error
        } else {
            error.within(prefix)
        };
        ServiceError::Invalid {
            field: error.field,
            rule: error.rule,
        }
    }

    /// The offending field, when the error names one.
    pub fn field(&self) -> Option<&str> {
        match self {
            ServiceError::Malformed { field, .. }
            | ServiceError::Invalid { field, .. }
            | ServiceError::TooLarge { field, .. }
            | ServiceError::Conflict { field, .. } => Some(field),
            ServiceError::Unauthenticated { .. } | ServiceError::Forbidden { .. } => {
                Some("authorization")
            }
            _ => None,
        }
    }

    /// Seconds a client should wait before retrying, for errors that have one.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            ServiceError::QueueFull { retry_after_s, .. }
            | ServiceError::ClientQuota { retry_after_s, .. }
            | ServiceError::Busy { retry_after_s }
            | ServiceError::RateLimited { retry_after_s }
            | ServiceError::StorageUnavailable { retry_after_s, .. } => Some(*retry_after_s),
            ServiceError::TooManyStreams { .. } => Some(1),
            _ => None,
        }
    }

    /// The rule the field breaks, when the error names one.
    pub fn rule(&self) -> Option<String> {
        match self {
            ServiceError::Malformed { rule, .. }
            | ServiceError::Invalid { rule, .. }
            | ServiceError::Conflict { rule, .. }
            | ServiceError::Unauthenticated { rule }
            | ServiceError::Forbidden { rule } => Some(rule.clone()),
            ServiceError::TooLarge { limit, .. } => Some(format!("must be at most {limit} bytes")),
            _ => None,
        }
    }
}

impl ServiceError {
    pub fn storage(cause: impl Into<String>) -> Self {
        ServiceError::StorageUnavailable {
            cause: cause.into(),
            retry_after_s: crate::storage::STORAGE_RETRY_AFTER_S,
        }
    }
}

/// A storage fault (full disk, I/O error, busy database) is worth retrying: 503; anything else
/// is a bug: 500.
impl From<sqlx::Error> for ServiceError {
    fn from(error: sqlx::Error) -> Self {
        match crate::storage::fault_cause(&error) {
            Some(cause) => ServiceError::storage(cause),
            None => ServiceError::Internal(format!("database: {error}")),
        }
    }
}

impl From<crate::trace_codec::CodecError> for ServiceError {
    fn from(error: crate::trace_codec::CodecError) -> Self {
        ServiceError::Internal(format!("stored trace: {error}"))
    }
}
