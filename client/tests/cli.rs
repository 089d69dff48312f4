//! The `rovlab` binary against the real `rovlab-server` binary on a free port with a fresh
//! database.

use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// How long a server may take to start, and a run or the paper suite to finish.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// The `rovlab-server` binary next to `rovlab`, built once per test run so that it is current.
fn server_binary() -> &'static Path {
    static BINARY: OnceLock<PathBuf> = OnceLock::new();
    BINARY.get_or_init(|| {
        let client = Path::new(env!("CARGO_BIN_EXE_rovlab"));
        let directory = client.parent().expect("the binary has a directory");
        let mut build = Command::new(env!("CARGO"));
        build
            .args(["build", "-p", "rovlab-server", "--bin", "rovlab-server"])
            .current_dir(env!("CARGO_MANIFEST_DIR"));
        if directory.file_name().is_some_and(|name| name == "release") {
            build.arg("--release");
        }
        let status = build.status().expect("cargo runs");
        assert!(status.success(), "cargo build -p rovlab-server failed");
        let binary = directory.join(format!("rovlab-server{}", std::env::consts::EXE_SUFFIX));
        assert!(
            binary.exists(),
            "{} missing after the build",
            binary.display()
        );
        binary
    })
}

/// A free port on 127.0.0.1 (bound and released; the server binds it right after).
fn free_address() -> SocketAddr {
    TcpListener::bind((Ipv4Addr::LOCALHOST, 0))
        .and_then(|listener| listener.local_addr())
        .expect("a free port")
}

/// A running `rovlab-server`, stopped when dropped.
struct TestServer {
    url: String,
    child: Child,
    _directory: tempfile::TempDir,
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The real server on a free port with a temporary database and two workers.
fn spawn_server() -> TestServer {
    spawn_server_with(&[])
}

/// [`spawn_server`] with more arguments.
fn spawn_server_with(extra: &[&str]) -> TestServer {
    let directory = tempfile::tempdir().expect("a temporary directory");
    let address = free_address();
    let url = format!("http://{address}");
    spawn_server_in(directory, address, url, extra, &[])
}

/// The server on `address` in `directory`, ready once `rovlab [client_arguments] runs` at `url`
/// succeeds.
fn spawn_server_in(
    directory: tempfile::TempDir,
    address: SocketAddr,
    url: String,
    extra: &[&str],
    client_arguments: &[&str],
) -> TestServer {
    let mut command = Command::new(server_binary());
    for (name, _) in std::env::vars_os() {
        if name.to_string_lossy().starts_with("ROVLAB_") {
            command.env_remove(name);
        }
    }
    let child = command
        .arg("--listen")
        .arg(address.to_string())
        .arg("--database")
        .arg(directory.path().join("rovlab.db"))
        .args(["--workers", "2"])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("rovlab-server starts");
    let mut server = TestServer {
        url,
        child,
        _directory: directory,
    };
    let mut ready = client_arguments.to_vec();
    ready.extend(["runs", "--limit", "1"]);
    let started = Instant::now();
    loop {
        if let Ok(Some(status)) = server.child.try_wait() {
            panic!("rovlab-server exited at start-up with {status}");
        }
        if TcpStream::connect_timeout(&address, Duration::from_millis(200)).is_ok()
            && rovlab(&server, &ready).status.success()
        {
            return server;
        }
        assert!(
            started.elapsed() < START_TIMEOUT,
            "rovlab-server did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Runs `rovlab ARGS` against `server`.
fn rovlab(server: &TestServer, arguments: &[&str]) -> Output {
    rovlab_at(&server.url, arguments)
}

fn rovlab_at(url: &str, arguments: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rovlab"))
        .env("ROVLAB_SERVER", url)
        .args(arguments)
        .stdin(Stdio::null())
        .output()
        .expect("rovlab runs")
}

fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Asserts success and returns standard output.
#[track_caller]
fn succeeded(output: Output) -> String {
    assert!(
        output.status.success(),
        "rovlab failed with {}:\nstdout: {}\nstderr: {}",
        output.status,
        stdout(&output),
        stderr(&output)
    );
    stdout(&output)
}

/// Asserts a non-zero exit with exactly one line on stderr, no panic, and returns that line.
#[track_caller]
fn failed_with_one_line(output: Output) -> String {
    let message = stderr(&output);
    assert!(
        !output.status.success(),
        "rovlab succeeded: {}",
        stdout(&output)
    );
    assert_eq!(output.status.code(), Some(1), "stderr: {message}");
    assert_eq!(
        message.trim_end().lines().count(),
        1,
        "not one line: {message:?}"
    );
    assert!(
        !message.contains("panicked") && !message.contains("backtrace"),
        "{message}"
    );
    message.trim_end().to_owned()
}

/// Submits a paper PID run, waits for it to end and returns its id.
fn finished_pid_run(server: &TestServer) -> String {
    let output = succeeded(rovlab(
        server,
        &[
            "submit",
            "--preset",
            "paper",
            "--controller",
            "pid",
            "--tag",
            "cli-test",
            "--watch",
        ],
    ));
    output.lines().next().expect("the run id").trim().to_owned()
}

#[test]
fn a_submitted_preset_run_is_watched_to_the_end_and_shown_with_its_metrics() {
    let server = spawn_server();
    let id = finished_pid_run(&server);
    assert!(!id.is_empty());

    let shown = succeeded(rovlab(&server, &["show", &id]));
    assert!(shown.contains(&id), "{shown}");
    assert!(shown.contains("PID"), "{shown}");
    assert!(
        shown.contains("done (completed)") || shown.contains("done (unstable)"),
        "{shown}"
    );
    assert!(shown.contains("rmse_x"), "{shown}");
}

#[test]
fn submit_runs_a_preset_on_another_vehicle_and_stores_what_trace_says() {
    let server = spawn_server();
    let scenario_of = |id: &str| -> serde_json::Value {
        serde_json::from_str(&succeeded(rovlab(&server, &["show", id, "--scenario"]))).unwrap()
    };
    let submit = |extra: &[&str]| {
        let mut arguments = vec!["submit", "--preset", "paper", "--controller", "pid"];
        arguments.extend_from_slice(extra);
        arguments.push("--watch");
        let output = succeeded(rovlab(&server, &arguments));
        output.lines().next().expect("the run id").trim().to_owned()
    };
    let heavy = submit(&["--vehicle", "bluerov2_heavy", "--trace", "none"]);
    let kaxan = submit(&["--trace", r#"{"decimate": 10}"#]);
    // The Heavy's eight thrusters are placed one by one; the Kaxan's four are its printed fits.
    let thrusters = |id: &str, list: &str| {
        scenario_of(id)["vehicle"]["thrusters"][list]
            .as_array()
            .map(Vec::len)
    };
    assert_eq!(thrusters(&heavy, "layout"), Some(8));
    assert_eq!(thrusters(&kaxan, "thrust_fit"), Some(4));

    let refused = failed_with_one_line(rovlab(&server, &["trace", &heavy]));
    assert!(refused.contains("metrics only"), "{refused}");
    let csv = succeeded(rovlab(
        &server,
        &["trace", &kaxan, "--channels", "t", "--csv"],
    ));
    let times: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|line| line.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(times.len(), 701, "every 10th of 7001 rows");
    assert!((times[1] - 0.1).abs() < 1e-9, "{:?}", &times[..2]);

    for (arguments, field) in [
        (["--vehicle", "nautilus"], "vehicle"),
        (["--trace", r#"{"decimate": 0}"#], "trace_json"),
    ] {
        let mut all = vec!["submit", "--preset", "paper"];
        all.extend_from_slice(&arguments);
        let line = failed_with_one_line(rovlab(&server, &all));
        assert!(line.contains(field), "{line}");
    }
}

#[test]
fn a_scenario_shown_and_resubmitted_from_a_file_reruns_the_same_scenario() {
    let server = spawn_server();
    let first = finished_pid_run(&server);
    let scenario = succeeded(rovlab(&server, &["show", &first, "--scenario"]));
    let directory = tempfile::tempdir().unwrap();
    let file = directory.path().join("scenario.json");
    std::fs::write(&file, &scenario).unwrap();

    let second = succeeded(rovlab(&server, &["submit", file.to_str().unwrap()]));
    let second = second.trim();
    assert_ne!(second, first);
    let rerun = succeeded(rovlab(&server, &["show", second, "--scenario"]));
    let parse = |text: &str| serde_json::from_str::<serde_json::Value>(text).unwrap();
    assert_eq!(parse(&rerun), parse(&scenario));
}

#[test]
fn runs_lists_the_submitted_runs_and_filters_them_by_tag() {
    let server = spawn_server();
    let tagged = finished_pid_run(&server);
    let untagged = succeeded(rovlab(
        &server,
        &["submit", "--preset", "paper", "--controller", "pid"],
    ));
    let untagged = untagged.trim();

    let all = succeeded(rovlab(&server, &["runs"]));
    assert!(all.starts_with("ID"), "{all}");
    assert!(all.contains(&tagged) && all.contains(untagged), "{all}");

    let filtered = succeeded(rovlab(&server, &["runs", "--tag", "cli-test"]));
    assert!(filtered.contains(&tagged), "{filtered}");
    assert!(!filtered.contains(untagged), "{filtered}");
}

#[test]
fn trace_csv_starts_with_the_core_trace_header_and_has_a_row_per_sample() {
    let server = spawn_server();
    let id = finished_pid_run(&server);
    let csv = succeeded(rovlab(&server, &["trace", &id, "--csv"]));
    let header = csv.lines().next().unwrap();
    let columns: Vec<&str> = header.split(',').collect();
    assert_eq!(columns[0], "t");
    for column in [
        "x",
        "psi",
        "x_ref",
        "thrust_1",
        "thrust_4",
        "payload_attached",
    ] {
        assert!(columns.contains(&column), "{column} missing from {header}");
    }
    assert!(csv.lines().count() > 1000, "{} lines", csv.lines().count());

    let selected = succeeded(rovlab(
        &server,
        &["trace", &id, "--csv", "--channels", "t,z"],
    ));
    assert_eq!(selected.lines().next(), Some("t,z"));
    let second_row: Vec<f64> = selected
        .lines()
        .nth(2)
        .unwrap()
        .split(',')
        .map(|cell| cell.parse().unwrap())
        .collect();
    assert_eq!(second_row.len(), 2);
}

#[test]
fn compare_prints_table_one_for_any_runs_in_every_format() {
    let server = spawn_server();
    let id = finished_pid_run(&server);

    let markdown = succeeded(rovlab(&server, &["compare", &id]));
    assert!(
        markdown.contains('|') && markdown.contains("PID"),
        "{markdown}"
    );

    let csv = succeeded(rovlab(&server, &["compare", &id, "--format", "csv"]));
    assert_eq!(csv.lines().next(), Some("metric,PID"), "{csv}");

    let json = succeeded(rovlab(
        &server,
        &["compare", &id, "--format", "json", "--units", "paper"],
    ));
    let table: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(table["columns"][0], "PID");
    assert!(
        table["rows"]
            .as_array()
            .is_some_and(|rows| !rows.is_empty())
    );
}

#[test]
fn the_paper_suite_runs_to_the_end_and_prints_table_one() {
    let server = spawn_server();
    let output = rovlab(&server, &["paper", "--format", "csv"]);
    let table = stdout(&output);
    let header = table.lines().next().unwrap_or_default();
    assert_eq!(
        header,
        "metric,PID,MF-HOSMC,MF-HOSMC-AW,MPC,AMPC",
        "{}",
        stderr(&output)
    );
    assert!(table.lines().count() > 10, "{table}");

    let experiment = stderr(&output)
        .lines()
        .find_map(|line| line.strip_prefix("experiment "))
        .and_then(|rest| rest.split(':').next())
        .map(str::to_owned)
        .expect("the experiment id on stderr");
    let again = succeeded(rovlab(&server, &["table", &experiment, "--format", "md"]));
    assert!(again.contains("MF-HOSMC-AW"), "{again}");
}

#[test]
fn plot_saves_an_svg_figure_of_a_run() {
    let server = spawn_server();
    let id = finished_pid_run(&server);
    let directory = tempfile::tempdir().unwrap();
    for figure in ["displacement", "thrust"] {
        let file = directory.path().join(format!("{figure}.svg"));
        succeeded(rovlab(
            &server,
            &[
                "plot",
                &id,
                "--figure",
                figure,
                "-o",
                file.to_str().unwrap(),
            ],
        ));
        let svg = std::fs::read_to_string(&file).unwrap();
        assert!(
            svg.contains("<svg"),
            "{figure}: {}",
            &svg[..svg.len().min(200)]
        );
        assert!(
            svg.contains("<polyline") || svg.contains("<path"),
            "{figure}"
        );
    }
    for local in [false, true] {
        let file = directory.path().join(format!("rate-{local}.svg"));
        let mut arguments = vec![
            "plot",
            &id,
            "--figure",
            "thrust-rate",
            "--per-run",
            "-o",
            file.to_str().unwrap(),
        ];
        if local {
            arguments.push("--local");
        }
        succeeded(rovlab(&server, &arguments));
        let svg = std::fs::read_to_string(&file).unwrap();
        assert!(svg.contains("df_t,4/dt (N/s)"), "local {local}");
        assert!(svg.contains("(a) thruster 1, PID"), "local {local}");
    }
    let local = directory.path().join("local.svg");
    succeeded(rovlab(
        &server,
        &[
            "plot",
            &id,
            "--figure",
            "error",
            "--local",
            "-o",
            local.to_str().unwrap(),
        ],
    ));
    assert!(std::fs::read_to_string(&local).unwrap().contains("PID"));
}

#[test]
fn an_unknown_run_gives_one_line_and_a_non_zero_exit() {
    let server = spawn_server();
    for command in [
        &["show", "no-such-run"][..],
        &["trace", "no-such-run", "--csv"],
        &["cancel", "no-such-run"],
        &["plot", "no-such-run", "--figure", "thrust"],
        &["table", "no-such-experiment"],
    ] {
        let line = failed_with_one_line(rovlab(&server, command));
        assert!(line.starts_with("rovlab: error:"), "{command:?}: {line}");
        assert!(line.contains("no-such"), "{command:?}: {line}");
    }
}

#[test]
fn a_scenario_the_server_rejects_gives_one_line_naming_the_problem() {
    let server = spawn_server();
    let directory = tempfile::tempdir().unwrap();
    let not_json = directory.path().join("broken.json");
    std::fs::write(&not_json, "{\"vehicle\": ").unwrap();
    let line = failed_with_one_line(rovlab(&server, &["submit", not_json.to_str().unwrap()]));
    assert!(line.contains("not valid JSON"), "{line}");

    let wrong = directory.path().join("wrong.json");
    std::fs::write(&wrong, r#"{"vehicle": 1}"#).unwrap();
    let line = failed_with_one_line(rovlab(&server, &["submit", wrong.to_str().unwrap()]));
    assert!(line.contains("rejected by the server"), "{line}");

    let missing = directory.path().join("missing.json");
    let line = failed_with_one_line(rovlab(&server, &["submit", missing.to_str().unwrap()]));
    assert!(line.contains("cannot read"), "{line}");
}

#[test]
fn a_server_that_is_down_gives_one_line_and_a_non_zero_exit() {
    // Nothing listens on a port that was just released.
    let url = format!("http://{}", free_address());
    for command in [&["runs"][..], &["show", "abc"], &["paper"]] {
        let line = failed_with_one_line(rovlab_at(&url, command));
        assert!(line.contains("cannot reach the rovlab server at"), "{line}");
        assert!(line.contains(&url), "{line}");
    }
}

#[test]
fn the_server_flag_overrides_the_environment() {
    let down = format!("http://{}", free_address());
    let output = Command::new(env!("CARGO_BIN_EXE_rovlab"))
        .env("ROVLAB_SERVER", "http://127.0.0.1:1")
        .args(["--server", &down, "runs"])
        .output()
        .unwrap();
    let line = failed_with_one_line(output);
    assert!(line.contains(&down), "{line}");
}

#[test]
fn a_run_is_renamed_retagged_and_deleted() {
    let server = spawn_server();
    let id = finished_pid_run(&server);
    let renamed = succeeded(rovlab(&server, &["rename", &id, "baseline"]));
    assert_eq!(renamed.trim(), format!("{id}: baseline"));
    let tagged = succeeded(rovlab(
        &server,
        &["tag", &id, "--add", "kept", "--remove", "cli-test"],
    ));
    assert_eq!(tagged.trim(), format!("{id}: kept"));
    let listed = succeeded(rovlab(&server, &["runs", "--tag", "kept"]));
    assert!(listed.contains(&id), "{listed}");
    assert!(!succeeded(rovlab(&server, &["runs", "--tag", "cli-test"])).contains(&id));

    let deleted = succeeded(rovlab(&server, &["delete", &id]));
    assert_eq!(deleted.trim(), format!("deleted run {id}"));
    let line = failed_with_one_line(rovlab(&server, &["show", &id]));
    assert!(line.contains(&id), "{line}");
    let line = failed_with_one_line(rovlab(&server, &["delete", &id]));
    assert!(line.contains("no run or experiment"), "{line}");
    assert!(line.contains(&id), "{line}");
}

#[test]
fn an_experiment_is_renamed_and_deleted_with_its_runs_while_they_run() {
    use std::io::{BufRead, BufReader};
    let server = spawn_server();
    // `rovlab paper` names its experiment on stderr, then follows the runs.
    let mut paper = Command::new(env!("CARGO_BIN_EXE_rovlab"))
        .env("ROVLAB_SERVER", &server.url)
        .arg("paper")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rovlab paper starts");
    let mut first = String::new();
    BufReader::new(paper.stderr.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let _ = paper.kill();
    let _ = paper.wait();
    let experiment = first
        .strip_prefix("experiment ")
        .and_then(|rest| rest.split(':').next())
        .unwrap_or_else(|| panic!("an experiment id in {first:?}"))
        .to_owned();

    let renamed = succeeded(rovlab(&server, &["rename", &experiment, "table one"]));
    assert_eq!(renamed.trim(), format!("{experiment}: table one"));
    let tagged = succeeded(rovlab(&server, &["tag", &experiment, "paper", "cli"]));
    assert_eq!(tagged.trim(), format!("{experiment}: paper, cli"));
    let runs = succeeded(rovlab(&server, &["runs", "--experiment", &experiment]));
    assert_eq!(runs.lines().count(), 6, "a header and five runs: {runs}");

    let deleted = succeeded(rovlab(&server, &["delete", &experiment]));
    assert_eq!(
        deleted.trim(),
        format!("deleted experiment {experiment} and its 5 runs")
    );
    let runs = succeeded(rovlab(&server, &["runs", "--experiment", &experiment]));
    assert!(runs.lines().count() <= 1, "no runs left: {runs}");
    let line = failed_with_one_line(rovlab(&server, &["table", &experiment]));
    assert!(line.contains(&experiment), "{line}");
}

const TOKEN: &str = "cli-test-token-0123456789";

#[test]
fn the_token_is_sent_from_the_flag_or_the_environment() {
    let server = spawn_server_with(&["--api-tokens", TOKEN]);
    let submit = ["submit", "--preset", "paper", "--controller", "pid"];
    let refused = failed_with_one_line(rovlab(&server, &submit));
    assert!(refused.contains("--token"), "{refused}");

    let mut with_flag = vec!["--token", TOKEN];
    with_flag.extend(submit);
    let id = succeeded(rovlab(&server, &with_flag));
    assert!(id.trim().starts_with("run"), "{id}");

    let from_environment = Command::new(env!("CARGO_BIN_EXE_rovlab"))
        .env("ROVLAB_SERVER", &server.url)
        .env("ROVLAB_TOKEN", TOKEN)
        .args(submit)
        .stdin(Stdio::null())
        .output()
        .expect("rovlab runs");
    succeeded(from_environment);

    let wrong = failed_with_one_line(rovlab(
        &server,
        &["--token", "not-the-token-at-all", "cancel", id.trim()],
    ));
    assert!(wrong.contains("not one of this server's"), "{wrong}");
}

#[test]
fn https_against_a_plaintext_server_fails_saying_tls_and_sends_nothing_in_the_clear() {
    let server = spawn_server();
    let https = server.url.replace("http://", "https://");
    let message = failed_with_one_line(rovlab_at(&https, &["runs"]));
    assert!(message.contains("TLS"), "{message}");
    assert!(message.contains("http://"), "{message}");
}

/// A self-signed certificate for `localhost` (the test's root of trust) and its key, as PEM files
/// in `directory`.
fn tls_certificate(directory: &Path) -> (PathBuf, PathBuf) {
    let generated =
        rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("a certificate");
    let cert = directory.join("ca.pem");
    let key = directory.join("key.pem");
    std::fs::write(&cert, generated.cert.pem()).unwrap();
    std::fs::write(&key, generated.signing_key.serialize_pem()).unwrap();
    (cert, key)
}

#[test]
fn over_https_the_cli_trusts_its_ca_cert_for_grpc_and_rest() {
    let certificates = tempfile::tempdir().unwrap();
    let (cert, key) = tls_certificate(certificates.path());
    let cert = cert.to_str().unwrap();
    let address = free_address();
    let url = format!("https://localhost:{}", address.port());
    let tls = [
        "--tls-cert",
        cert,
        "--tls-key",
        key.to_str().unwrap(),
        "--api-tokens",
        TOKEN,
    ];
    let trusted = ["--ca-cert", cert, "--token", TOKEN];
    let server = spawn_server_in(tempfile::tempdir().unwrap(), address, url, &tls, &trusted);
    let with = |arguments: &[&str]| {
        let mut all = trusted.to_vec();
        all.extend(arguments);
        rovlab(&server, &all)
    };

    // gRPC: a submission with the token, followed to the end over the WatchRun stream.
    let watched = succeeded(with(&[
        "submit",
        "--preset",
        "paper",
        "--controller",
        "pid",
        "--watch",
    ]));
    let id = watched
        .lines()
        .next()
        .expect("the run id")
        .trim()
        .to_owned();
    assert!(id.starts_with("run"), "{watched}");
    // The CA from the environment instead of the flag.
    let shown = Command::new(env!("CARGO_BIN_EXE_rovlab"))
        .env("ROVLAB_SERVER", &server.url)
        .env("ROVLAB_CA_CERT", cert)
        .args(["show", &id])
        .stdin(Stdio::null())
        .output()
        .expect("rovlab runs");
    let shown = succeeded(shown);
    assert!(shown.contains("done (completed)"), "{shown}");

    // REST: the server renders the figure (GET /v1/runs/{id}/figures/...) over the same TLS.
    let file = certificates.path().join("displacement.svg");
    succeeded(with(&[
        "plot",
        &id,
        "--figure",
        "displacement",
        "-o",
        file.to_str().unwrap(),
    ]));
    assert!(std::fs::read_to_string(&file).unwrap().contains("<svg"));

    // Without the CA the server's certificate is refused, in one line pointing at --ca-cert.
    let untrusted = failed_with_one_line(rovlab(&server, &["runs"]));
    assert!(untrusted.contains("TLS"), "{untrusted}");
    assert!(untrusted.contains("--ca-cert"), "{untrusted}");
    // A CA file that holds no certificate is refused naming the problem.
    let junk = certificates.path().join("junk.pem");
    std::fs::write(&junk, "not a certificate").unwrap();
    let refused = failed_with_one_line(rovlab(
        &server,
        &["--ca-cert", junk.to_str().unwrap(), "runs"],
    ));
    assert!(refused.contains("certificate"), "{refused}");
}

#[test]
fn an_error_inside_the_controller_names_the_field() {
    let server = spawn_server();
    let mut scenario: serde_json::Value = serde_json::from_str(&succeeded(rovlab(
        &server,
        &["show", &finished_pid_run(&server), "--scenario"],
    )))
    .unwrap();
    scenario["controller"]["kp"] = serde_json::json!("lots");
    let directory = tempfile::tempdir().unwrap();
    let file = directory.path().join("bad.json");
    std::fs::write(&file, scenario.to_string()).unwrap();
    let message = failed_with_one_line(rovlab(&server, &["submit", file.to_str().unwrap()]));
    assert!(message.contains("controller.kp"), "{message}");
}

#[test]
fn an_experiment_file_is_submitted_listed_and_refused_by_submit() {
    let server = spawn_server();
    let directory = tempfile::tempdir().unwrap();
    let file = directory.path().join("sweep.json");
    std::fs::write(
        &file,
        r#"{"preset": "paper", "controller": "pid", "name": "heave gains",
            "sweep": {"parameters": [{"path": "/controller/kp/2", "values": [250, 500]}]}}"#,
    )
    .unwrap();
    let path = file.to_str().unwrap();
    let refused = failed_with_one_line(rovlab(&server, &["submit", path]));
    assert!(refused.contains("submit-experiment"), "{refused}");

    let id = succeeded(rovlab(&server, &["submit-experiment", path]));
    let id = id.trim();
    assert!(id.starts_with("exp"), "{id}");
    let listed = succeeded(rovlab(&server, &["experiments"]));
    assert!(listed.starts_with("ID"), "{listed}");
    let row = listed
        .lines()
        .find(|line| line.contains(id))
        .expect("listed");
    assert!(row.contains("heave gains") && row.contains(" 2 "), "{row}");

    let table = succeeded(rovlab(
        &server,
        &["submit-experiment", path, "--watch", "--name", "again"],
    ));
    assert!(table.contains("| Unstable? | no | no |"), "{table}");
}
