//! API tokens, the public-address refusal, the per-client rate limit and the gRPC message limit.

use rovlab_server::app::Application;
use rovlab_server::config::{Config, Secret};
use rovlab_server::pb;
use tonic::Request;

use crate::helpers::{assert_problem, paper_pid, pb_submit_paper, spawn_app_with};

const TOKEN: &str = "test-token-0123456789";

fn with_token(config: &mut Config) {
    config.api_tokens = Secret(TOKEN.into());
}

fn bearer<T>(message: T, token: &str) -> Request<T> {
    let mut request = Request::new(message);
    request.metadata_mut().insert(
        "authorization",
        format!("Bearer {token}").parse().expect("ASCII"),
    );
    request
}

#[tokio::test]
async fn with_tokens_a_write_needs_a_valid_bearer_token_and_reads_stay_open() {
    let app = spawn_app_with(with_token).await;
    let submit = || app.http.post(app.url("/v1/runs")).json(&paper_pid());

    let response = submit().send().await.unwrap();
    assert_eq!(
        response.headers()["www-authenticate"],
        "Bearer realm=\"rovlab\""
    );
    assert_problem(response, 401, "authorization").await;
    let response = submit()
        .header("authorization", "Basic abc")
        .send()
        .await
        .unwrap();
    assert_problem(response, 401, "authorization").await;
    let response = submit()
        .bearer_auth("not-the-token-at-all")
        .send()
        .await
        .unwrap();
    assert_problem(response, 403, "authorization").await;
    let response = submit().bearer_auth(TOKEN).send().await.unwrap();
    assert_eq!(response.status(), 202);
    let id = response.json::<serde_json::Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // Reads, probes and the document need nothing.
    for path in [
        format!("/v1/runs/{id}"),
        "/v1/runs".into(),
        "/healthz".into(),
        "/openapi.json".into(),
        "/metrics".into(),
    ] {
        assert_eq!(app.get(&path).await.status(), 200, "{path}");
    }
    // Cancelling is a write too.
    let response = app
        .http
        .post(app.url(&format!("/v1/runs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 401);

    let mut grpc = app.grpc().await;
    let status = grpc.submit_run(pb_submit_paper("pid")).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated, "{status:?}");
    let status = grpc
        .submit_run(bearer(pb_submit_paper("pid"), "not-the-token-at-all"))
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::PermissionDenied, "{status:?}");
    let status = grpc
        .submit_experiment(pb::SubmitExperimentRequest {
            preset: "paper".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    grpc.submit_run(bearer(pb_submit_paper("pid"), TOKEN))
        .await
        .expect("a valid token submits");
    grpc.get_run(pb::GetRunRequest { id: id.clone() })
        .await
        .expect("reads are open");
    app.stop().await;
}

#[tokio::test]
async fn auth_reads_closes_reads_but_not_the_probes() {
    let app = spawn_app_with(|config| {
        with_token(config);
        config.auth_reads = true;
    })
    .await;
    assert_problem(app.get("/v1/runs").await, 401, "authorization").await;
    assert_eq!(app.get("/metrics").await.status(), 401);
    let response = app
        .http
        .get(app.url("/v1/runs"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    for path in ["/healthz", "/readyz", "/openapi.json"] {
        assert_eq!(app.get(path).await.status(), 200, "{path}");
    }
    let mut grpc = app.grpc().await;
    let status = grpc
        .list_runs(pb::ListRunsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    grpc.list_runs(bearer(pb::ListRunsRequest::default(), TOKEN))
        .await
        .expect("a token reads");
    app.stop().await;
}

#[tokio::test]
async fn the_server_refuses_a_public_address_without_tokens_unless_told() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::with_database(dir.path().join("rovlab.db"));
    config.listen = "0.0.0.0:0".parse().unwrap();
    let error = Application::build(config.clone())
        .await
        .err()
        .expect("refused");
    assert!(
        error.to_string().contains("without API tokens"),
        "{error:#}"
    );

    let mut grpc_public = config.clone();
    grpc_public.listen = "127.0.0.1:0".parse().unwrap();
    grpc_public.grpc_listen = Some("0.0.0.0:0".parse().unwrap());
    assert!(Application::build(grpc_public).await.is_err());

    let mut allowed = config.clone();
    allowed.allow_unauthenticated_public = true;
    assert!(Application::build(allowed).await.is_ok());
    // Tokens in plaintext on a public address need --allow-plaintext-public (or TLS): see tls.rs.
    let mut with_tokens = config;
    with_token(&mut with_tokens);
    with_tokens.allow_plaintext_public = true;
    assert!(Application::build(with_tokens).await.is_ok());
}

#[tokio::test]
async fn a_token_file_holds_tokens_and_their_digests() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tokens");
    // The second line is sha256("second-token-abcdefgh").
    let digest = {
        use sha2::Digest;
        sha2::Sha256::digest(b"second-token-abcdefgh")
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    };
    std::fs::write(&file, format!("# tokens\n{TOKEN}\nsha256:{digest}  # CI\n")).unwrap();
    let app = spawn_app_with(|config| config.api_token_file = Some(file)).await;
    for token in [TOKEN, "second-token-abcdefgh"] {
        let response = app
            .http
            .post(app.url("/v1/runs"))
            .bearer_auth(token)
            .json(&paper_pid())
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 202, "{token}");
    }
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .bearer_auth(&digest)
        .json(&paper_pid())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 403, "the digest itself is not a token");
    app.stop().await;
}

#[tokio::test]
async fn a_client_over_its_rate_gets_429_with_retry_after_and_probes_are_not_limited() {
    let app = spawn_app_with(|config| {
        config.rate_limit_per_second = 0.5;
        config.rate_limit_burst = 3;
    })
    .await;
    for _ in 0..3 {
        assert_eq!(app.get("/v1/runs").await.status(), 200);
    }
    let response = app.get("/v1/runs").await;
    assert_eq!(response.headers()["retry-after"], "2");
    let body = response.json::<serde_json::Value>().await.unwrap();
    assert_eq!(body["status"], 429);
    assert_eq!(body["type"], "/problems/rate-limited");
    let mut grpc = app.grpc().await;
    let status = grpc
        .list_runs(pb::ListRunsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::ResourceExhausted);
    assert_eq!(status.metadata().get("retry-after").unwrap(), "2");
    for _ in 0..10 {
        assert_eq!(app.get("/healthz").await.status(), 200);
    }
    app.stop().await;
}

#[tokio::test]
async fn a_grpc_message_over_the_limit_is_refused_before_decoding() {
    let app = spawn_app_with(|config| config.max_grpc_message_bytes = 64 << 10).await;
    let mut grpc = app.grpc().await;
    let status = grpc
        .submit_run(pb::SubmitRunRequest {
            scenario_json: "x".repeat(100 << 10),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");
    // Under the limit, a call works as before.
    grpc.submit_run(pb_submit_paper("pid"))
        .await
        .expect("a small message");
    app.stop().await;
}

#[tokio::test]
async fn failed_authentication_is_rate_limited_per_client() {
    let app = spawn_app_with(|config| {
        with_token(config);
        config.rate_limit_per_second = 2.0;
        config.rate_limit_burst = 5;
    })
    .await;
    let mut statuses = Vec::new();
    for _ in 0..20 {
        let response = app
            .http
            .post(app.url("/v1/runs"))
            .bearer_auth("a-guessed-token-0000")
            .json(&paper_pid())
            .send()
            .await
            .unwrap();
        statuses.push(response.status().as_u16());
        if response.status() == 429 {
            assert!(response.headers().contains_key("retry-after"));
        }
    }
    assert!(
        statuses[..5].iter().all(|&status| status == 403),
        "{statuses:?}"
    );
    assert!(
        statuses.iter().filter(|&&status| status == 429).count() >= 10,
        "{statuses:?}"
    );
    // A client with a valid token has its own allowance.
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .bearer_auth(TOKEN)
        .json(&paper_pid())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    app.stop().await;
}
