//! TLS on the one port (`--tls-cert`, `--tls-key`): REST from reqwest and curl, gRPC from the
//! `rovlab` client library (what the CLI uses for `https://`), all trusting a certificate made in
//! the test; and API tokens refused in plaintext on a non-loopback address unless
//! `--allow-plaintext-public`.

use std::path::PathBuf;

use rovlab_client::{Client, ConnectOptions};
use rovlab_server::app::Application;
use rovlab_server::config::{Config, Secret};

use crate::helpers::{TestApp, paper_pid, spawn_app_with};

const TOKEN: &str = "tls-test-token-0123456789";

/// A self-signed certificate for `localhost` and 127.0.0.1, and its key, as PEM files in `dir`.
fn certificate(dir: &std::path::Path) -> (PathBuf, PathBuf) {
    let names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    let generated = rcgen::generate_simple_self_signed(names).expect("a certificate");
    let cert = dir.join("cert.pem");
    let key = dir.join("key.pem");
    std::fs::write(&cert, generated.cert.pem()).unwrap();
    std::fs::write(&key, generated.signing_key.serialize_pem()).unwrap();
    (cert, key)
}

async fn tls_app(dir: &std::path::Path) -> (TestApp, PathBuf) {
    let (cert, key) = certificate(dir);
    let app = spawn_app_with(|config| {
        config.tls_cert = Some(cert.clone());
        config.tls_key = Some(key);
        config.api_tokens = Secret(TOKEN.into());
    })
    .await;
    (app, cert)
}

#[tokio::test]
async fn rest_and_grpc_are_served_over_tls_on_one_port() {
    let dir = tempfile::tempdir().unwrap();
    let (app, cert) = tls_app(dir.path()).await;
    assert!(app.base.starts_with("https://localhost:"));
    // REST over TLS (reqwest trusting the test certificate), with a token.
    let response = app
        .http
        .post(app.url("/v1/runs"))
        .bearer_auth(TOKEN)
        .json(&paper_pid())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    let id = response.json::<serde_json::Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // curl with the certificate as its CA; and without it, curl refuses the server. (On a
    // blocking thread: the server runs on this test's runtime.)
    let url = app.url(&format!("/v1/runs/{id}"));
    let curl = |extra: Vec<String>| {
        let url = url.clone();
        async move {
            tokio::task::spawn_blocking(move || {
                std::process::Command::new("curl")
                    .args(["-sS", "--fail", "--max-time", "20"])
                    .args(extra)
                    .arg(url)
                    .output()
            })
            .await
            .unwrap()
        }
    };
    match curl(vec!["--cacert".into(), cert.to_string_lossy().into_owned()]).await {
        Ok(output) => {
            assert!(
                output.status.success(),
                "{}",
                String::from_utf8_lossy(&output.stderr)
            );
            let run: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
            assert_eq!(run["id"], id);
            let untrusted = curl(vec![]).await.unwrap();
            assert!(!untrusted.status.success(), "an unknown CA is refused");
        }
        Err(error) => eprintln!("SKIPPED the curl half: {error}"),
    }

    // gRPC over TLS through the client library (the CLI's `--server https://...`).
    let options = ConnectOptions {
        token: Some(TOKEN.into()),
        ca_certificate_pem: Some(std::fs::read(&cert).unwrap()),
    };
    let client = Client::connect_with(&app.base, &options)
        .await
        .expect("TLS gRPC");
    let run = client.run(&id).await.expect("GetRun over TLS");
    assert_eq!(run.id, id);
    let submitted = client
        .submit_run(rovlab_client::pb::SubmitRunRequest {
            preset: "paper".into(),
            controller: "pid".into(),
            ..Default::default()
        })
        .await
        .expect("SubmitRun over TLS");
    assert!(!submitted.is_empty());
    // Plain HTTP on the TLS port gets nowhere.
    let plain = reqwest::Client::new()
        .get(format!("http://127.0.0.1:{}/healthz", app.address.port()))
        .send()
        .await;
    assert!(plain.is_err() || !plain.unwrap().status().is_success());
    app.stop().await;
}

fn public_config(dir: &std::path::Path) -> Config {
    let mut config = Config::with_database(dir.join("rovlab.db"));
    config.listen = "0.0.0.0:0".parse().unwrap();
    config.workers = 0;
    config.api_tokens = Secret(TOKEN.into());
    config
}

#[tokio::test]
async fn tokens_are_refused_in_plaintext_on_a_public_address_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let refused = Application::build(public_config(dir.path())).await;
    let message = refused.err().expect("refused").to_string();
    assert!(message.contains("plaintext"), "{message}");
    assert!(message.contains("--allow-plaintext-public"), "{message}");

    let mut behind_a_balancer = public_config(dir.path());
    behind_a_balancer.allow_plaintext_public = true;
    assert!(Application::build(behind_a_balancer).await.is_ok());

    let (cert, key) = certificate(dir.path());
    let mut over_tls = public_config(dir.path());
    over_tls.tls_cert = Some(cert);
    over_tls.tls_key = Some(key);
    assert!(Application::build(over_tls).await.is_ok());
}

#[tokio::test]
async fn a_key_that_is_not_pem_is_refused_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let (cert, _) = certificate(dir.path());
    let key = dir.path().join("bad.pem");
    std::fs::write(&key, "not a key").unwrap();
    let mut config = Config::with_database(dir.path().join("rovlab.db"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.tls_cert = Some(cert);
    config.tls_key = Some(key);
    let message = Application::build(config)
        .await
        .err()
        .expect("refused")
        .to_string();
    assert!(message.contains("--tls-key"), "{message}");
}
