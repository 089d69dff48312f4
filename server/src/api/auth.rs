//! Who may call what: optional API tokens and the per-client rate limit, one middleware in front
//! of REST and gRPC alike.
//!
//! Tokens are kept only as SHA-256 digests and compared in constant time; the token itself is
//! never stored, logged or echoed. Writes (REST POST, PATCH, DELETE, gRPC `SubmitRun`,
//! `CancelRun`, `SubmitExperiment`, `Delete*`, `Update*`) need a token whenever tokens are configured; reads need one with
//! `--auth-reads`. Liveness, readiness, the OpenAPI document, the dashboard page, gRPC health and
//! reflection stay open, so probes and tooling work without credentials.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use super::error::{ApiError, to_status};
use super::rate_limit::{ClientKey, RateLimiter};
use crate::config::Config;
use crate::service::ServiceError;

/// SHA-256 of a token.
type TokenDigest = [u8; 32];

/// The configured tokens, as digests.
#[derive(Clone, Default)]
pub struct Tokens {
    digests: Vec<TokenDigest>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tokens({} configured)", self.digests.len())
    }
}

fn digest(token: &str) -> TokenDigest {
    Sha256::digest(token.as_bytes()).into()
}

/// Parses `sha256:<64 hex digits>`.
fn parse_digest(text: &str) -> Option<TokenDigest> {
    let hex = text.strip_prefix("sha256:")?;
    if hex.len() != 64 || !hex.is_ascii() {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// Equal in time independent of where the first difference is.
fn constant_time_eq(a: &TokenDigest, b: &TokenDigest) -> bool {
    let difference = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(difference) == 0
}

/// A line of the token file without its comment: a line whose first non-blank is `#`, or a `#`
/// after a blank. A `#` inside a token is part of it (tokens have no blanks, so nothing is lost).
fn without_comment(line: &str) -> &str {
    let line = line.trim_start();
    if line.starts_with('#') {
        return "";
    }
    match line.find(|c: char| c.is_whitespace()) {
        Some(blank) if line[blank..].trim_start().starts_with('#') => &line[..blank],
        _ => line,
    }
}

/// Shortest token accepted: anything shorter is too easy to guess.
pub const MIN_TOKEN_CHARS: usize = 16;

impl Tokens {
    /// Tokens from `--api-token-file` and `--api-tokens` / `ROVLAB_API_TOKENS`.
    pub fn load(config: &Config) -> anyhow::Result<Tokens> {
        let mut tokens = Tokens::default();
        for item in config.api_tokens.0.split(',') {
            tokens.add(item, "--api-tokens")?;
        }
        if let Some(path) = &config.api_token_file {
            tokens.add_file(path)?;
        }
        Ok(tokens)
    }

    fn add_file(&mut self, path: &Path) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the API token file {}", path.display()))?;
        for (number, line) in text.lines().enumerate() {
            self.add(
                without_comment(line),
                &format!("{} line {}", path.display(), number + 1),
            )?;
        }
        Ok(())
    }

    fn add(&mut self, item: &str, source: &str) -> anyhow::Result<()> {
        let item = item.trim();
        if item.is_empty() {
            return Ok(());
        }
        let digest = if item.starts_with("sha256:") {
            parse_digest(item).with_context(|| {
                format!("{source}: a sha256: token must be followed by 64 hex digits")
            })?
        } else if item.chars().count() < MIN_TOKEN_CHARS || item.chars().any(char::is_whitespace) {
            anyhow::bail!(
                "{source}: a token must be at least {MIN_TOKEN_CHARS} characters without spaces"
            );
        } else {
            digest(item)
        };
        self.digests.push(digest);
        Ok(())
    }

    pub fn is_empty(&self) -> bool {
        self.digests.is_empty()
    }

    pub fn len(&self) -> usize {
        self.digests.len()
    }

    /// Whether `token` is one of ours; every digest is compared, so the time does not say which.
    pub fn accepts(&self, token: &str) -> Option<TokenDigest> {
        let presented = digest(token);
        let mut found = None;
        for known in &self.digests {
            if constant_time_eq(known, &presented) {
                found = Some(*known);
            }
        }
        found
    }
}

/// Refuses to serve a non-loopback address without tokens unless told to.
pub fn check_exposure(config: &Config, tokens: &Tokens) -> anyhow::Result<()> {
    let plaintext = config.tls_cert.is_none() && !config.allow_plaintext_public;
    if !tokens.is_empty() && plaintext {
        for address in std::iter::once(config.listen).chain(config.grpc_listen) {
            if !address.ip().is_loopback() {
                anyhow::bail!(
                    "refusing to take API tokens in plaintext on {address}: they would cross the \
                     network readable. Give --tls-cert and --tls-key, or pass \
                     --allow-plaintext-public when a TLS-terminating load balancer is in front"
                );
            }
        }
    }
    if !tokens.is_empty() || config.allow_unauthenticated_public {
        return Ok(());
    }
    for address in std::iter::once(config.listen).chain(config.grpc_listen) {
        if !address.ip().is_loopback() {
            anyhow::bail!(
                "refusing to listen on {address} without API tokens: anyone who can reach it could \
                 submit and cancel runs. Give --api-token-file (or ROVLAB_API_TOKENS), or pass \
                 --allow-unauthenticated-public"
            );
        }
    }
    Ok(())
}

/// What a request does, for the access rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Probes, the OpenAPI document, the dashboard page, gRPC health and reflection.
    Open,
    Read,
    Write,
}

/// gRPC methods of `rovlab.v1.Experiments` that change state.
const GRPC_WRITES: [&str; 7] = [
    "SubmitRun",
    "CancelRun",
    "SubmitExperiment",
    "DeleteRun",
    "DeleteExperiment",
    "UpdateRun",
    "UpdateExperiment",
];

pub fn classify(method: &Method, path: &str) -> Access {
    if let Some(call) = path.strip_prefix("/rovlab.v1.Experiments/") {
        return if GRPC_WRITES.contains(&call) {
            Access::Write
        } else {
            Access::Read
        };
    }
    // An external controller's stream stores a run: a write.
    if path.starts_with("/rovlab.v1.Cosim/") {
        return Access::Write;
    }
    if path.starts_with("/grpc.") {
        return Access::Open;
    }
    let reads = matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS);
    if path.starts_with("/v1/") || path == "/v1" || path == "/metrics" {
        return if reads { Access::Read } else { Access::Write };
    }
    if reads { Access::Open } else { Access::Write }
}

/// The state of the guard middleware.
pub struct Guard {
    tokens: Tokens,
    auth_reads: bool,
    limiter: Option<RateLimiter>,
}

impl Guard {
    pub fn new(config: &Config, tokens: Tokens) -> Arc<Guard> {
        Arc::new(Guard {
            tokens,
            auth_reads: config.auth_reads,
            limiter: (config.rate_limit_per_second > 0.0)
                .then(|| RateLimiter::new(config.rate_limit_per_second, config.rate_limit_burst)),
        })
    }

    /// Checks the token (when one is needed) and the client's rate; the key of the rate limit
    /// is the token's digest when a valid one is given, the client's IP address otherwise.
    fn admit(&self, access: Access, request: &Request) -> Result<(), ServiceError> {
        if access == Access::Open {
            return Ok(());
        }
        let bearer = request.headers().get(header::AUTHORIZATION).map(|value| {
            value
                .to_str()
                .ok()
                .and_then(|text| {
                    let (scheme, token) = text.trim().split_once(' ')?;
                    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
                })
                .filter(|token| !token.is_empty())
        });
        let valid = match bearer {
            Some(Some(token)) if !self.tokens.is_empty() => self.tokens.accepts(token),
            _ => None,
        };
        let needs_token = !self.tokens.is_empty() && (access == Access::Write || self.auth_reads);
        let key = match valid {
            Some(digest) => ClientKey::Token(digest),
            None => ClientKey::Address(
                request
                    .extensions()
                    .get::<ConnectInfo<SocketAddr>>()
                    .map(|ConnectInfo(address)| address.ip()),
            ),
        };
        // A failed attempt draws from its address's allowance too, so guessing tokens is
        // limited like any other traffic.
        if let Some(limiter) = &self.limiter {
            limiter.check(key)?;
        }
        if needs_token && valid.is_none() {
            return Err(match bearer {
                None => ServiceError::Unauthenticated {
                    rule: "this call needs an API token: send `Authorization: Bearer <token>`"
                        .into(),
                },
                Some(None) => ServiceError::Unauthenticated {
                    rule: "must be `Bearer <token>`".into(),
                },
                Some(Some(_)) => ServiceError::Forbidden {
                    rule: "the token is not one of this server's".into(),
                },
            });
        }
        Ok(())
    }
}

fn is_grpc(request: &Request) -> bool {
    request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|value| value.to_str().ok())
        .is_some_and(|text| text.starts_with("application/grpc"))
}

/// The middleware: REST answers problem+json, gRPC a status in the trailers-only form.
pub async fn guard(State(guard): State<Arc<Guard>>, request: Request, next: Next) -> Response {
    let access = classify(request.method(), request.uri().path());
    match guard.admit(access, &request) {
        Ok(()) => next.run(request).await,
        Err(error) if is_grpc(&request) => to_status(error).into_http(),
        Err(error) => ApiError(error).into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(tokens: &str) -> Config {
        let mut config = Config::with_database("unused.db");
        config.api_tokens = crate::config::Secret(tokens.into());
        config
    }

    #[test]
    fn tokens_are_kept_as_digests_and_match_only_themselves() {
        let tokens = Tokens::load(&config("correct-horse-battery, another-long-token")).unwrap();
        assert_eq!(tokens.len(), 2);
        assert!(tokens.accepts("correct-horse-battery").is_some());
        assert!(tokens.accepts("another-long-token").is_some());
        assert!(tokens.accepts("correct-horse-batterz").is_none());
        assert!(tokens.accepts("").is_none());
        assert!(!format!("{tokens:?}").contains("horse"));
    }

    #[test]
    fn a_token_may_be_given_by_its_sha256() {
        // sha256("correct-horse-battery")
        let hex: String = digest("correct-horse-battery")
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let tokens = Tokens::load(&config(&format!("sha256:{hex}"))).unwrap();
        assert!(tokens.accepts("correct-horse-battery").is_some());
        assert!(Tokens::load(&config("sha256:abc")).is_err());
    }

    #[test]
    fn a_hash_inside_a_token_is_part_of_it_and_comments_are_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("tokens");
        std::fs::write(
            &file,
            "# the lab's tokens\n  # indented comment\nabc#def-long-enough-token\n\
             ends-with-hash-token# # a comment\n\n",
        )
        .unwrap();
        let mut config = config("");
        config.api_token_file = Some(file);
        let tokens = Tokens::load(&config).unwrap();
        assert_eq!(tokens.len(), 2);
        assert!(tokens.accepts("abc#def-long-enough-token").is_some());
        assert!(tokens.accepts("ends-with-hash-token#").is_some());
        assert!(tokens.accepts("abc").is_none());
    }

    #[test]
    fn short_tokens_are_refused() {
        assert!(Tokens::load(&config("short")).is_err());
    }

    #[test]
    fn writes_reads_and_open_routes_are_told_apart() {
        assert_eq!(classify(&Method::POST, "/v1/runs"), Access::Write);
        assert_eq!(
            classify(&Method::POST, "/rovlab.v1.Cosim/Control"),
            Access::Write
        );
        assert_eq!(classify(&Method::GET, "/v1/runs"), Access::Read);
        assert_eq!(classify(&Method::GET, "/metrics"), Access::Read);
        assert_eq!(classify(&Method::GET, "/healthz"), Access::Open);
        assert_eq!(classify(&Method::GET, "/openapi.json"), Access::Open);
        assert_eq!(
            classify(&Method::POST, "/rovlab.v1.Experiments/SubmitRun"),
            Access::Write
        );
        assert_eq!(
            classify(&Method::POST, "/rovlab.v1.Experiments/GetRun"),
            Access::Read
        );
        assert_eq!(
            classify(&Method::POST, "/grpc.health.v1.Health/Check"),
            Access::Open
        );
    }

    #[test]
    fn a_public_address_without_tokens_is_refused_unless_allowed() {
        let mut public = config("");
        public.listen = "0.0.0.0:8080".parse().unwrap();
        assert!(check_exposure(&public, &Tokens::default()).is_err());
        public.allow_unauthenticated_public = true;
        assert!(check_exposure(&public, &Tokens::default()).is_ok());
        let loopback = config("");
        assert!(check_exposure(&loopback, &Tokens::default()).is_ok());
        let mut with_tokens = config("correct-horse-battery");
        with_tokens.listen = "0.0.0.0:8080".parse().unwrap();
        let tokens = Tokens::load(&with_tokens).unwrap();
        // Tokens in plaintext on a public address: only when told (or over TLS).
        assert!(check_exposure(&with_tokens, &tokens).is_err());
        with_tokens.allow_plaintext_public = true;
        assert!(check_exposure(&with_tokens, &tokens).is_ok());
    }
}
