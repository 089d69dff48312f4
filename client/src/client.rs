//! The typed client: gRPC for everything the `Experiments` service offers, REST for the figures.

use std::time::Duration;

use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::error::{ClientError, chain, one_line};
use crate::pb;
use crate::pb::experiments_client::ExperimentsClient;
use crate::trace::Trace;

/// The address `rovlab-server` listens on by default.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:8080";

/// How long to wait for the server to accept a connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);

/// Between two `GetRun` calls when the server cannot stream a run's progress.
const POLL_INTERVAL: Duration = Duration::from_millis(200);

/// Units of a comparison table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Units {
    /// SI: seconds, metres, radians, newtons.
    #[default]
    Si,
    /// Table 1's own units (thrust in kN, ...).
    Paper,
}

impl Units {
    pub fn as_str(self) -> &'static str {
        match self {
            Units::Si => "si",
            Units::Paper => "paper",
        }
    }
}

/// What a comparison table compares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Comparison {
    /// The runs of an experiment, in the experiment's order.
    Experiment(String),
    /// Any runs, in this order.
    Runs(Vec<String>),
}

/// Filters of [`Client::list_runs`]; `None` means any.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunFilter {
    pub status: Option<String>,
    pub controller: Option<String>,
    pub tag: Option<String>,
    pub experiment_id: Option<String>,
}

/// Which part of a trace to fetch.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceQuery {
    /// Channel names; empty means all.
    pub channels: Vec<String>,
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
    /// Min/max downsampling to about this many points; `None` is full resolution.
    pub max_points: Option<u32>,
}

/// What a figure is drawn for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FigureOf<'a> {
    Run(&'a str),
    Experiment(&'a str),
}

/// Whether a status ends a run.
pub fn is_terminal(status: pb::RunStatus) -> bool {
    matches!(
        status,
        pb::RunStatus::Done | pb::RunStatus::Failed | pb::RunStatus::Cancelled
    )
}

/// A status in the words of the REST API: `queued`, `running`, `done`, `failed`, `cancelled`.
pub fn status_name(status: pb::RunStatus) -> &'static str {
    match status {
        pb::RunStatus::Unspecified => "unknown",
        pb::RunStatus::Queued => "queued",
        pb::RunStatus::Running => "running",
        pb::RunStatus::Done => "done",
        pb::RunStatus::Failed => "failed",
        pb::RunStatus::Cancelled => "cancelled",
    }
}

/// An outcome in the words of the REST API: `completed` or `unstable`; empty before a run ends.
pub fn outcome_name(outcome: pb::RunOutcome) -> &'static str {
    match outcome {
        pb::RunOutcome::Unspecified => "",
        pb::RunOutcome::Completed => "completed",
        pb::RunOutcome::Unstable => "unstable",
    }
}

/// How to reach and authenticate to a server, beyond its address.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ConnectOptions {
    /// An API token, sent as `Authorization: Bearer <token>` with every call.
    pub token: Option<String>,
    /// PEM certificates to trust for `https://` servers, in addition to the WebPKI roots.
    pub ca_certificate_pem: Option<Vec<u8>>,
}

/// Adds `authorization: Bearer <token>` to every gRPC call when a token is given.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl std::fmt::Debug for Bearer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Bearer([redacted])"
        } else {
            "Bearer(none)"
        })
    }
}

impl Interceptor for Bearer {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

type Grpc = ExperimentsClient<InterceptedService<Channel, Bearer>>;

/// A connection to one rovlab server. Cheap to clone; clones share the connection.
#[derive(Debug, Clone)]
pub struct Client {
    server: String,
    grpc: Grpc,
    http: reqwest::Client,
}

/// The progress events of one run, as [`Client::watch_run`] streams them.
pub struct RunEvents {
    server: String,
    stream: tonic::Streaming<pb::RunEvent>,
}

impl RunEvents {
    /// The next event, or `None` when the server closed the stream.
    pub async fn next(&mut self) -> Result<Option<pb::RunEvent>, ClientError> {
        self.stream
            .message()
            .await
            .map_err(|status| ClientError::from_status(status, &self.server))
    }
}

/// `http://` is assumed when the address has no scheme; a trailing `/` is dropped.
pub fn normalise_server(address: &str) -> String {
    let address = address.trim().trim_end_matches('/');
    if address.contains("://") {
        address.to_owned()
    } else {
        format!("http://{address}")
    }
}

impl Client {
    /// Connects to the server at `address` (`http://host:port`, `https://host:port`, or
    /// `host:port`).
    pub async fn connect(address: &str) -> Result<Self, ClientError> {
        Self::connect_with(address, &ConnectOptions::default()).await
    }

    /// [`Client::connect`] with a token and trusted certificates. `https://` speaks TLS
    /// (rustls, WebPKI roots plus `ca_certificate_pem`); a server that does not answer in TLS
    /// is an error saying so, never a fallback to plaintext.
    pub async fn connect_with(
        address: &str,
        options: &ConnectOptions,
    ) -> Result<Self, ClientError> {
        let server = normalise_server(address);
        let invalid = |reason: String| ClientError::InvalidAddress {
            address: address.to_owned(),
            reason,
        };
        let tls = server.starts_with("https://");
        if !tls && !server.starts_with("http://") {
            return Err(invalid("the scheme must be http:// or https://".into()));
        }
        let bearer = bearer_header(options.token.as_deref())?;
        let mut endpoint = Endpoint::from_shared(server.clone())
            .map_err(|error| invalid(chain(&error)))?
            .connect_timeout(CONNECT_TIMEOUT);
        if tls {
            let mut config = ClientTlsConfig::new().with_webpki_roots();
            if let Some(pem) = &options.ca_certificate_pem {
                config = config.ca_certificate(Certificate::from_pem(pem));
            }
            endpoint = endpoint
                .tls_config(config)
                .map_err(|error| invalid(chain(&error)))?;
        }
        let channel = endpoint.connect().await.map_err(|error| {
            let reason = chain(&error);
            // Only a connection that was made and then failed its handshake is a TLS problem.
            if tls && !reason.contains("tcp connect") {
                ClientError::Tls {
                    server: server.clone(),
                    reason,
                }
            } else {
                ClientError::unavailable(&server, &error)
            }
        })?;
        let http = http_client(&bearer, options)?;
        let interceptor = Bearer(
            bearer
                .as_ref()
                .map(|value| MetadataValue::try_from(value.as_str()).expect("checked ASCII")),
        );
        Ok(Client {
            server,
            grpc: ExperimentsClient::with_interceptor(channel, interceptor),
            http,
        })
    }

    /// The server's base address, e.g. `http://127.0.0.1:8080`.
    pub fn server(&self) -> &str {
        &self.server
    }

    fn status(&self, status: tonic::Status) -> ClientError {
        ClientError::from_status(status, &self.server)
    }

    /// Queues one run and returns its id.
    pub async fn submit_run(&self, request: pb::SubmitRunRequest) -> Result<String, ClientError> {
        let response = self.grpc.clone().submit_run(request).await;
        Ok(response
            .map_err(|status| self.status(status))?
            .into_inner()
            .id)
    }

    pub async fn run(&self, id: &str) -> Result<pb::Run, ClientError> {
        let request = pb::GetRunRequest { id: id.to_owned() };
        let response = self.grpc.clone().get_run(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// Runs matching `filter`, newest first, following the pages until `limit` runs.
    pub async fn list_runs(
        &self,
        filter: &RunFilter,
        limit: usize,
    ) -> Result<Vec<pb::Run>, ClientError> {
        let mut runs = Vec::new();
        let mut page_token = String::new();
        while runs.len() < limit {
            let request = pb::ListRunsRequest {
                status: filter.status.clone().unwrap_or_default(),
                controller: filter.controller.clone().unwrap_or_default(),
                tag: filter.tag.clone().unwrap_or_default(),
                experiment_id: filter.experiment_id.clone().unwrap_or_default(),
                page_size: (limit - runs.len()).min(100) as u32,
                page_token: page_token.clone(),
            };
            let response = self.grpc.clone().list_runs(request).await;
            let page = response.map_err(|status| self.status(status))?.into_inner();
            let empty_page = page.runs.is_empty();
            runs.extend(page.runs);
            if page.next_page_token.is_empty() || empty_page {
                break;
            }
            page_token = page.next_page_token;
        }
        runs.truncate(limit);
        Ok(runs)
    }

    pub async fn cancel_run(&self, id: &str) -> Result<pb::Run, ClientError> {
        let request = pb::CancelRunRequest { id: id.to_owned() };
        let response = self.grpc.clone().cancel_run(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// The progress and status of a run, streamed until it ends.
    pub async fn watch_run(&self, id: &str) -> Result<RunEvents, ClientError> {
        let request = pb::WatchRunRequest { id: id.to_owned() };
        let response = self.grpc.clone().watch_run(request).await;
        Ok(RunEvents {
            server: self.server.clone(),
            stream: response.map_err(|status| self.status(status))?.into_inner(),
        })
    }

    /// Follows a run until it ends, calling `on_event` for every progress event, and returns the
    /// last event. Streams with `WatchRun`; if the server cannot stream, or the stream ends
    /// before the run does, polls `GetRun` instead.
    pub async fn wait_for_run(
        &self,
        id: &str,
        mut on_event: impl FnMut(&pb::RunEvent),
    ) -> Result<pb::RunEvent, ClientError> {
        match self.watch_run(id).await {
            Ok(mut events) => loop {
                match events.next().await {
                    Ok(Some(event)) => {
                        on_event(&event);
                        if is_terminal(event.status()) {
                            return Ok(event);
                        }
                    }
                    // Closed early (e.g. the server restarted): fall back to polling.
                    Ok(None) => break,
                    Err(error) => return Err(error),
                }
            },
            Err(ClientError::Server { code, .. }) if code == "Unimplemented" => {}
            Err(error) => return Err(error),
        }
        loop {
            let run = self.run(id).await?;
            let event = pb::RunEvent {
                id: run.id.clone(),
                status: run.status,
                outcome: run.outcome,
                progress: run.progress,
                ..pb::RunEvent::default()
            };
            on_event(&event);
            if is_terminal(run.status()) {
                return Ok(event);
            }
            tokio::time::sleep(POLL_INTERVAL).await;
        }
    }

    pub async fn metrics(&self, id: &str) -> Result<pb::Metrics, ClientError> {
        let request = pb::GetMetricsRequest { id: id.to_owned() };
        let response = self.grpc.clone().get_metrics(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// The stored trace of a run, assembled from the streamed chunks.
    pub async fn trace(&self, id: &str, query: &TraceQuery) -> Result<Trace, ClientError> {
        let request = pb::GetTraceRequest {
            id: id.to_owned(),
            channels: query.channels.clone(),
            from_s: query.from_s,
            to_s: query.to_s,
            max_points: query.max_points.unwrap_or(0),
        };
        let response = self.grpc.clone().get_trace(request).await;
        let mut stream = response.map_err(|status| self.status(status))?.into_inner();
        let mut trace = Trace::default();
        while let Some(chunk) = stream
            .message()
            .await
            .map_err(|status| self.status(status))?
        {
            trace.append_chunk(chunk)?;
        }
        Ok(trace)
    }

    /// Queues a batch of runs (the Table-1 suite with `preset: "paper"`).
    pub async fn submit_experiment(
        &self,
        request: pb::SubmitExperimentRequest,
    ) -> Result<pb::SubmitExperimentResponse, ClientError> {
        let response = self.grpc.clone().submit_experiment(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// Experiments, newest first, following the pages until `limit` experiments.
    pub async fn list_experiments(&self, limit: usize) -> Result<Vec<pb::Experiment>, ClientError> {
        let mut experiments = Vec::new();
        let mut page_token = String::new();
        while experiments.len() < limit {
            let request = pb::ListExperimentsRequest {
                page_size: (limit - experiments.len()).min(100) as u32,
                page_token: page_token.clone(),
            };
            let response = self.grpc.clone().list_experiments(request).await;
            let page = response.map_err(|status| self.status(status))?.into_inner();
            let empty_page = page.experiments.is_empty();
            experiments.extend(page.experiments);
            if page.next_page_token.is_empty() || empty_page {
                break;
            }
            page_token = page.next_page_token;
        }
        experiments.truncate(limit);
        Ok(experiments)
    }

    pub async fn experiment(&self, id: &str) -> Result<pb::Experiment, ClientError> {
        let request = pb::GetExperimentRequest { id: id.to_owned() };
        let response = self.grpc.clone().get_experiment(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// Table 1 for an experiment or any runs.
    pub async fn comparison(
        &self,
        of: &Comparison,
        units: Units,
    ) -> Result<pb::ComparisonTable, ClientError> {
        let mut request = pb::GetComparisonRequest {
            units: units.as_str().to_owned(),
            ..pb::GetComparisonRequest::default()
        };
        match of {
            Comparison::Experiment(id) => request.experiment_id = id.clone(),
            Comparison::Runs(ids) => request.run_ids = ids.clone(),
        }
        let response = self.grpc.clone().get_comparison(request).await;
        Ok(response.map_err(|status| self.status(status))?.into_inner())
    }

    /// The SVG of `figure` from `GET /v1/{runs|experiments}/{id}/figures/{figure}.svg`, or
    /// `None` if this server has no figure routes (a plain 404 or 405 without a problem
    /// document). A problem document (the run does not exist, the figure has no data) is an
    /// error with the server's words.
    pub async fn figure_svg(
        &self,
        of: FigureOf<'_>,
        figure: &str,
    ) -> Result<Option<String>, ClientError> {
        let (collection, id) = match of {
            FigureOf::Run(id) => ("runs", id),
            FigureOf::Experiment(id) => ("experiments", id),
        };
        let url = format!(
            "{}/v1/{collection}/{}/figures/{figure}.svg",
            self.server,
            encode_path_segment(id)
        );
        let response = self
            .http
            .get(&url)
            .send()
            .await
            .map_err(|error| ClientError::unavailable(&self.server, &error))?;
        let status = response.status();
        let is_problem = response
            .headers()
            .get(reqwest::header::CONTENT_TYPE)
            .and_then(|value| value.to_str().ok())
            .is_some_and(|value| value.contains("json"));
        let body = response
            .text()
            .await
            .map_err(|error| ClientError::unavailable(&self.server, &error))?;
        if status.is_success() {
            return Ok(Some(body));
        }
        if !is_problem && matches!(status.as_u16(), 404 | 405) {
            return Ok(None);
        }
        let detail = problem_detail(&body).unwrap_or_else(|| one_line(&body));
        Err(match status.as_u16() {
            404 => ClientError::NotFound(detail),
            400 | 422 => ClientError::InvalidArgument(detail),
            401 | 403 => ClientError::Unauthorized(detail),
            429 => ClientError::ResourceExhausted(detail),
            code => ClientError::Server {
                code: code.to_string(),
                message: detail,
            },
        })
    }
}

/// `Bearer <token>`, checked to be a valid header value.
fn bearer_header(token: Option<&str>) -> Result<Option<String>, ClientError> {
    let Some(token) = token.map(str::trim).filter(|token| !token.is_empty()) else {
        return Ok(None);
    };
    if !token.chars().all(|c| c.is_ascii_graphic()) {
        return Err(ClientError::InvalidToken(
            "a token is printable ASCII without spaces".into(),
        ));
    }
    Ok(Some(format!("Bearer {token}")))
}

/// The REST client (figures): the same token, TLS with the same roots, no plaintext fallback.
fn http_client(
    bearer: &Option<String>,
    options: &ConnectOptions,
) -> Result<reqwest::Client, ClientError> {
    let mut builder = reqwest::Client::builder()
        .connect_timeout(CONNECT_TIMEOUT)
        .https_only(false)
        .use_rustls_tls();
    if let Some(bearer) = bearer {
        let mut headers = reqwest::header::HeaderMap::new();
        let mut value = reqwest::header::HeaderValue::from_str(bearer)
            .map_err(|error| ClientError::InvalidToken(error.to_string()))?;
        value.set_sensitive(true);
        headers.insert(reqwest::header::AUTHORIZATION, value);
        builder = builder.default_headers(headers);
    }
    if let Some(pem) = &options.ca_certificate_pem {
        for certificate in reqwest::Certificate::from_pem_bundle(pem)
            .map_err(|error| ClientError::InvalidCertificate(chain(&error)))?
        {
            builder = builder.add_root_certificate(certificate);
        }
    }
    builder
        .build()
        .map_err(|error| ClientError::Protocol(chain(&error)))
}

/// The `detail` (or `title`) of an `application/problem+json` body.
fn problem_detail(body: &str) -> Option<String> {
    let problem: serde_json::Value = serde_json::from_str(body).ok()?;
    ["detail", "title"]
        .iter()
        .find_map(|key| problem.get(key)?.as_str().map(one_line))
}

/// Percent-encodes everything but unreserved characters, so an id cannot change the route.
fn encode_path_segment(segment: &str) -> String {
    segment
        .bytes()
        .map(|byte| match byte {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (byte as char).to_string()
            }
            _ => format!("%{byte:02X}"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_without_a_scheme_is_taken_as_http() {
        assert_eq!(normalise_server("127.0.0.1:9000/"), "http://127.0.0.1:9000");
        assert_eq!(normalise_server("http://host:1"), "http://host:1");
    }

    #[test]
    fn ids_are_percent_encoded_in_paths() {
        assert_eq!(encode_path_segment("run-1_a.b"), "run-1_a.b");
        assert_eq!(encode_path_segment("../x y"), "..%2Fx%20y");
    }

    #[test]
    fn a_problem_document_gives_its_detail() {
        let body = r#"{"type":"about:blank","title":"Not Found","detail":"run 'x' not found"}"#;
        assert_eq!(problem_detail(body).unwrap(), "run 'x' not found");
    }
}
