//! What can go wrong talking to the server, each as one line for a person to read.

use std::error::Error as _;

/// A failed call. Every variant displays as a single line that says what to do next.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server address does not parse.
    #[error("invalid server address {address:?}: {reason}")]
    InvalidAddress { address: String, reason: String },
    /// Nothing answers at the address, or the connection broke.
    #[error(
        "cannot reach the rovlab server at {server}: {reason} (start it with `rovlab-server`, or set --server / ROVLAB_SERVER)"
    )]
    Unavailable { server: String, reason: String },
    /// An `https://` server did not complete a TLS handshake (it may speak plain HTTP).
    #[error(
        "cannot open a TLS connection to {server}: {reason} (if the server serves plain HTTP, use http://; for a private CA give --ca-cert)"
    )]
    Tls { server: String, reason: String },
    /// The API token cannot be sent.
    #[error("invalid API token: {0}")]
    InvalidToken(String),
    /// The `--ca-cert` file holds no usable certificate.
    #[error("invalid CA certificate: {0}")]
    InvalidCertificate(String),
    /// The server refused the call: no token, or a token it does not know.
    #[error("{0} (give the API token with --token or ROVLAB_TOKEN)")]
    Unauthorized(String),
    /// The run, experiment or figure does not exist.
    #[error("{0}")]
    NotFound(String),
    /// The server rejected the request; the message names the field and the rule.
    #[error("rejected by the server: {0}")]
    InvalidArgument(String),
    /// The queue is full; try again later.
    #[error("the server's queue is full, try again later: {0}")]
    ResourceExhausted(String),
    /// Any other error the server answered with.
    #[error("server error ({code}): {message}")]
    Server { code: String, message: String },
    /// The server answered with something this client does not understand.
    #[error("unexpected answer from the server: {0}")]
    Protocol(String),
}

impl ClientError {
    /// Maps a gRPC status, keeping the server's message (which names the field for
    /// INVALID_ARGUMENT).
    pub fn from_status(status: tonic::Status, server: &str) -> Self {
        let message = one_line(status.message());
        match status.code() {
            tonic::Code::NotFound => ClientError::NotFound(message),
            tonic::Code::InvalidArgument | tonic::Code::FailedPrecondition => {
                ClientError::InvalidArgument(message)
            }
            tonic::Code::ResourceExhausted => ClientError::ResourceExhausted(message),
            tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => {
                ClientError::Unauthorized(message)
            }
            tonic::Code::Unavailable => ClientError::Unavailable {
                server: server.to_owned(),
                reason: reason_of(&status, &message),
            },
            code => ClientError::Server {
                code: format!("{code:?}"),
                message,
            },
        }
    }

    /// A connection that could not be made.
    pub fn unavailable(server: &str, error: &(dyn std::error::Error + 'static)) -> Self {
        ClientError::Unavailable {
            server: server.to_owned(),
            reason: chain(error),
        }
    }
}

/// The innermost useful cause of an unavailable status ("Connection refused (os error 111)").
fn reason_of(status: &tonic::Status, message: &str) -> String {
    match status.source() {
        Some(source) => chain(source),
        None if message.is_empty() => "unavailable".to_owned(),
        None => message.to_owned(),
    }
}

/// An error and its causes on one line, repeated messages left out.
pub(crate) fn chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut current = Some(error);
    while let Some(error) = current {
        let text = one_line(&error.to_string());
        if !text.is_empty() && !parts.iter().any(|part| part.contains(&text)) {
            parts.push(text);
        }
        current = error.source();
    }
    parts.join(": ")
}

/// Collapses whitespace, so that every message stays on one line.
pub(crate) fn one_line(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}
