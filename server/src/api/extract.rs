//! Extractors shared by the REST routes: path parameters whose rejection is problem+json naming
//! the parameter, the submitting client's identity, and the guard that refuses query parameters
//! a route does not document.

use std::collections::{BTreeSet, HashMap};
use std::net::SocketAddr;
use std::sync::OnceLock;

use axum::extract::rejection::PathRejection;
use axum::extract::{ConnectInfo, FromRequestParts, MatchedPath, Path, Query, Request};
use axum::http::HeaderMap;
use axum::http::request::Parts;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use utoipa::OpenApi;

use super::error::ApiError;
use crate::config::Config;
use crate::service::ServiceError;

/// Path parameters; one that does not decode (`/v1/runs/%FF`) is a 400 problem naming it.
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(value)| ApiPath(value))
            .map_err(|rejection| ApiError(path_error(&rejection)))
    }
}

fn path_error(rejection: &PathRejection) -> ServiceError {
    use axum::extract::path::ErrorKind;
    let key = match rejection {
        PathRejection::FailedToDeserializePathParams(error) => match error.kind() {
            ErrorKind::InvalidUtf8InPathParam { key }
            | ErrorKind::ParseErrorAtKey { key, .. }
            | ErrorKind::DeserializeError { key, .. } => Some(key.clone()),
            _ => None,
        },
        _ => None,
    };
    let rule = match rejection {
        PathRejection::FailedToDeserializePathParams(error) => match error.kind() {
            ErrorKind::InvalidUtf8InPathParam { .. } => {
                "must be valid UTF-8 once percent-decoded".to_string()
            }
            other => other.to_string(),
        },
        other => other.body_text(),
    };
    ServiceError::malformed(key.unwrap_or_else(|| "path".into()), rule)
}

/// Who is submitting, for the per-client quota: the SHA-256 of the bearer token on a server with
/// tokens (the guard has checked it), the peer's IP address otherwise.
pub fn client_identity(config: &Config, headers: &HeaderMap, peer: Option<SocketAddr>) -> String {
    let has_tokens = config.api_token_file.is_some() || !config.api_tokens.0.trim().is_empty();
    let bearer = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|value| value.to_str().ok())
        .and_then(|text| text.trim().split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, token)| token.trim());
    match bearer {
        Some(token) if has_tokens && !token.is_empty() => {
            let digest = crate::service::request::sha256_hex(token.as_bytes());
            format!("token:{}", &digest[..16])
        }
        _ => match peer {
            Some(address) => format!("address:{}", address.ip()),
            None => "address:unknown".into(),
        },
    }
}

/// The submitting client of a REST request (see [`client_identity`]).
pub struct Client(pub String);

impl FromRequestParts<crate::service::Service> for Client {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        service: &crate::service::Service,
    ) -> Result<Self, Self::Rejection> {
        let peer = parts
            .extensions
            .get::<ConnectInfo<SocketAddr>>()
            .map(|ConnectInfo(address)| *address);
        Ok(Client(client_identity(
            service.config(),
            &parts.headers,
            peer,
        )))
    }
}

/// The query parameters each documented path takes (any method), from the OpenAPI document, so
/// what is refused and what is documented cannot drift apart.
fn documented_parameters() -> &'static HashMap<String, BTreeSet<String>> {
    static PARAMETERS: OnceLock<HashMap<String, BTreeSet<String>>> = OnceLock::new();
    PARAMETERS.get_or_init(|| {
        use utoipa::openapi::path::ParameterIn;
        let document = super::rest::ApiDoc::openapi();
        let mut map = HashMap::new();
        for (path, item) in document.paths.paths {
            let names: &mut BTreeSet<String> = map.entry(path).or_default();
            let operations = [&item.get, &item.post, &item.put, &item.delete, &item.patch];
            for operation in operations.into_iter().flatten() {
                for parameter in operation.parameters.iter().flatten() {
                    if let utoipa::openapi::RefOr::T(parameter) = parameter
                        && parameter.parameter_in == ParameterIn::Query
                    {
                        names.insert(parameter.name.clone());
                    }
                }
            }
        }
        map
    })
}

/// Middleware (a route layer, so the matched route is known): a query parameter the route does
/// not document is a 400 naming it, rather than silently ignored.
pub async fn refuse_unknown_query(request: Request, next: Next) -> Response {
    if let Some(query) = request.uri().query().filter(|q| !q.is_empty()) {
        let template = request
            .extensions()
            .get::<MatchedPath>()
            .map(|path| path.as_str().to_string())
            .unwrap_or_default();
        let empty = BTreeSet::new();
        let known = documented_parameters().get(&template).unwrap_or(&empty);
        if let Err(error) = check_query(query, known) {
            return ApiError(error).into_response();
        }
    }
    next.run(request).await
}

fn check_query(query: &str, known: &BTreeSet<String>) -> Result<(), ServiceError> {
    let Ok(Query(pairs)) = Query::<Vec<(String, String)>>::try_from_uri(
        &format!("/?{query}")
            .parse()
            .map_err(|_| ServiceError::malformed("query", "must be a valid query string"))?,
    ) else {
        return Err(ServiceError::malformed(
            "query",
            "must be a valid query string",
        ));
    };
    for (name, _) in pairs {
        if !known.contains(&name) {
            let rule = if known.is_empty() {
                "is not a parameter of this route (it takes none)".to_string()
            } else {
                let names: Vec<&str> = known.iter().map(String::as_str).collect();
                format!(
                    "is not a parameter of this route; known: {}",
                    names.join(", ")
                )
            };
            return Err(ServiceError::malformed(name, rule));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_parameter_is_named_and_known_ones_pass() {
        let known: BTreeSet<String> = ["status".to_string(), "page_size".to_string()].into();
        assert!(check_query("status=done&page_size=3", &known).is_ok());
        let error = check_query("status=done&name=pid", &known).unwrap_err();
        assert_eq!(error.field(), Some("name"));
        let none = BTreeSet::new();
        assert_eq!(check_query("x=1", &none).unwrap_err().field(), Some("x"));
    }

    #[test]
    fn every_list_route_documents_its_parameters() {
        let parameters = documented_parameters();
        assert!(parameters["/v1/runs"].contains("page_size"));
        assert!(parameters["/v1/runs/{id}/trace"].contains("to"));
        assert!(parameters["/v1/runs/{id}"].is_empty());
    }
}
