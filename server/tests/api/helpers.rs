//! `spawn_app()`: the real server on port 0 with a temporary database, and helpers to drive it.
//!
//! Every test runs on the backend `ROVLAB_TEST_DATABASE` selects: unset, a SQLite file in the
//! test's temporary directory; a `postgres://` URL of a server (its maintenance database, e.g.
//! `postgres://rovlab@127.0.0.1:5432/postgres`), a fresh database of the test's own on that
//! server. `scripts/test-all` runs the suite both ways.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use rovlab_server::app::Application;
use rovlab_server::config::Config;
use rovlab_server::pb;
use rovlab_server::pb::experiments_client::ExperimentsClient;
use serde_json::{Value, json};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

pub struct TestApp {
    pub address: SocketAddr,
    /// The separate gRPC port, when `grpc_listen` was set.
    pub grpc_address: Option<SocketAddr>,
    pub base: String,
    pub http: reqwest::Client,
    pub database: PathBuf,
    shutdown: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<anyhow::Result<()>>>,
    // Dropped last: the database lives in it.
    _dir: std::sync::Arc<tempfile::TempDir>,
}

/// A fresh database in a temporary directory, two workers and default settings.
pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

/// [`spawn_app`] with settings changed by `configure`.
pub async fn spawn_app_with(configure: impl FnOnce(&mut Config)) -> TestApp {
    let dir = std::sync::Arc::new(tempfile::tempdir().expect("a temporary directory"));
    spawn_app_in(dir, configure).await
}

/// Starts an app on the database of another (for restarts).
pub async fn spawn_app_in(
    dir: std::sync::Arc<tempfile::TempDir>,
    configure: impl FnOnce(&mut Config),
) -> TestApp {
    let database = test_database(dir.path(), "rovlab.db").await;
    let mut config = Config::with_database(&database);
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.workers = 2;
    configure(&mut config);
    // Over TLS the tests reach the server by name, trusting its certificate.
    let (scheme, host, http) = match &config.tls_cert {
        Some(cert) => {
            let pem = std::fs::read(cert).expect("the test certificate");
            let root = reqwest::Certificate::from_pem(&pem).expect("a PEM certificate");
            let http = reqwest::Client::builder()
                .use_rustls_tls()
                .add_root_certificate(root)
                .build()
                .unwrap();
            ("https", "localhost", http)
        }
        None => ("http", "127.0.0.1", reqwest::Client::new()),
    };
    let application = Application::build(config)
        .await
        .expect("the application builds");
    let address = application.local_addr();
    let grpc_address = application.grpc_addr();
    let (shutdown, stopped) = oneshot::channel::<()>();
    let handle = tokio::spawn(application.run(async move {
        let _ = stopped.await;
    }));
    let app = TestApp {
        address,
        grpc_address,
        base: format!("{scheme}://{host}:{}", address.port()),
        http,
        database,
        shutdown: Some(shutdown),
        handle: Some(handle),
        _dir: dir,
    };
    // Ready once the database is open and migrated.
    for _ in 0..200 {
        if let Ok(response) = app.http.get(app.url("/readyz")).send().await
            && response.status() == 200
        {
            return app;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the server did not become ready");
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn dir(&self) -> std::sync::Arc<tempfile::TempDir> {
        self._dir.clone()
    }

    pub async fn grpc(&self) -> ExperimentsClient<Channel> {
        ExperimentsClient::connect(self.base.clone())
            .await
            .expect("a gRPC connection")
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.http
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .expect("a response")
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.http
            .get(self.url(path))
            .send()
            .await
            .expect("a response")
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let response = self.get(path).await;
        assert_eq!(response.status(), 200, "GET {path}");
        response.json().await.expect("JSON")
    }

    /// Submits a run and returns its id.
    pub async fn submit(&self, body: &Value) -> String {
        let response = self.post_json("/v1/runs", body).await;
        assert_eq!(response.status(), 202, "POST /v1/runs");
        let body: Value = response.json().await.unwrap();
        body["id"].as_str().expect("an id").to_string()
    }

    pub async fn run(&self, id: &str) -> Value {
        self.get_json(&format!("/v1/runs/{id}")).await
    }

    /// Polls a run until `done(run)` holds, for at most `timeout`.
    pub async fn wait_for(
        &self,
        id: &str,
        timeout: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let run = self.run(id).await;
            if done(&run) {
                return run;
            }
            if tokio::time::Instant::now() > deadline {
                panic!("run {id} did not reach the expected state in {timeout:?}: {run}");
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    /// Polls a run until it has ended.
    pub async fn wait_until_ended(&self, id: &str) -> Value {
        self.wait_for(id, Duration::from_secs(60), |run| {
            matches!(
                run["status"].as_str(),
                Some("done" | "failed" | "cancelled")
            )
        })
        .await
    }

    /// Graceful shutdown (what SIGTERM does).
    pub async fn stop(mut self) {
        if let Some(shutdown) = self.shutdown.take() {
            let _ = shutdown.send(());
        }
        if let Some(handle) = self.handle.take() {
            handle
                .await
                .expect("the server task")
                .expect("a clean shutdown");
        }
    }

    /// The process dies: no shutdown, no hand-back. Leases stop being renewed.
    pub async fn crash(mut self) {
        if let Some(handle) = self.handle.take() {
            handle.abort();
            let _ = handle.await;
        }
    }

    /// Direct read access to the database, for checks the API does not expose: `sql` (with one
    /// `?` for `id`) gives one integer.
    pub async fn sql_count(&self, sql: &str, id: &str) -> i64 {
        if let Some(url) = postgres_url(&self.database) {
            let pool = sqlx::PgPool::connect(&url).await.unwrap();
            let sql = format!("SELECT ({})::BIGINT", sql.replace('?', "$1"));
            let count: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .fetch_one(&pool)
                .await
                .unwrap();
            pool.close().await;
            return count.unwrap_or(0);
        }
        let options = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&self.database)
            .read_only(true);
        let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
        let count: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_string()))
            .bind(id)
            .fetch_one(&pool)
            .await
            .unwrap();
        pool.close().await;
        count
    }
}

/// The PostgreSQL server the tests run on, if `ROVLAB_TEST_DATABASE` names one.
pub fn test_postgres() -> Option<String> {
    std::env::var("ROVLAB_TEST_DATABASE")
        .ok()
        .filter(|url| url.starts_with("postgres://") || url.starts_with("postgresql://"))
}

/// True (with a note on stderr) when the test is about SQLite's file and the suite runs on
/// PostgreSQL.
pub fn sqlite_only(test: &str) -> bool {
    let skip = test_postgres().is_some();
    if skip {
        eprintln!("SKIPPED on PostgreSQL: {test} is about the SQLite file");
    }
    skip
}

fn postgres_url(database: &Path) -> Option<String> {
    let text = database.to_string_lossy();
    text.starts_with("postgres").then(|| text.into_owned())
}

/// The database named `name` of a test whose files live in `dir`: `dir/name` on SQLite; on
/// PostgreSQL a database of the test server named after both (created when missing), so an app
/// restarted on the same `dir` finds its data again.
pub async fn test_database(dir: &Path, name: &str) -> PathBuf {
    let Some(server) = test_postgres() else {
        return dir.join(name);
    };
    use std::hash::{Hash, Hasher};
    let mut hasher = std::hash::DefaultHasher::new();
    (dir, name).hash(&mut hasher);
    let database = format!("rovlab_test_{:016x}", hasher.finish());
    let admin = sqlx::PgPool::connect(&server)
        .await
        .expect("ROVLAB_TEST_DATABASE: a PostgreSQL server");
    let exists: bool =
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM pg_database WHERE datname = $1)")
            .bind(&database)
            .fetch_one(&admin)
            .await
            .unwrap();
    if !exists {
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {database}")))
            .execute(&admin)
            .await
            .expect("a test database");
    }
    admin.close().await;
    let base = server
        .rsplit_once('/')
        .map_or(server.as_str(), |(base, _)| base);
    PathBuf::from(format!("{base}/{database}"))
}

/// The paper run with the PID controller, as a submission.
pub fn paper_pid() -> Value {
    json!({"preset": "paper", "controller": "pid"})
}

/// A PID run that takes about 1.8 s of wall time (2 million plant steps, the most a run may
/// take, with a sparse trace): long enough to watch, cancel or kill mid-run.
pub fn slow_run() -> Value {
    json!({
        "preset": "paper",
        "controller": "pid",
        "overrides": {"simulation": {"duration_s": 200.0, "step_s": 1e-4, "trace_decimation": 1000}}
    })
}

/// The resolved paper PID scenario (what `rovlab-sim preset paper --controller pid` prints).
pub fn paper_pid_scenario() -> Value {
    rovlab_sim::experiment::presets::preset("paper", Some("pid"), None)
        .unwrap()
        .to_value()
}

/// Asserts a problem+json answer with this status naming this field.
pub async fn assert_problem(response: reqwest::Response, status: u16, field: &str) -> Value {
    let got = response.status().as_u16();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string());
    let body: Value = response.json().await.unwrap_or(Value::Null);
    assert_eq!(got, status, "status; body {body}");
    assert_eq!(
        content_type.as_deref(),
        Some("application/problem+json"),
        "content type; body {body}"
    );
    assert_eq!(body["status"], status, "{body}");
    assert_eq!(body["field"], field, "field; body {body}");
    assert!(
        body["rule"].as_str().is_some_and(|r| !r.is_empty()),
        "a rule; body {body}"
    );
    body
}

/// Asserts a gRPC INVALID_ARGUMENT naming this field.
pub fn assert_invalid_argument<T: std::fmt::Debug>(result: Result<T, tonic::Status>, field: &str) {
    let status = result.expect_err("an error");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with(&format!("{field}:")),
        "message names {field}: {status:?}"
    );
    assert_eq!(
        status
            .metadata()
            .get("rovlab-field")
            .and_then(|v| v.to_str().ok()),
        Some(field),
        "{status:?}"
    );
}

pub fn pb_submit_paper(controller: &str) -> pb::SubmitRunRequest {
    pb::SubmitRunRequest {
        preset: "paper".into(),
        controller: controller.into(),
        ..Default::default()
    }
}
