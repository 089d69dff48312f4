"""The rovlab gRPC API from Python: stubs generated from proto/ at test time, the real server binary.

Needs: `pip install -r tests/python/requirements.txt`, and the server built
(`cargo build -p rovlab-server`; set ROVLAB_SERVER_BIN to use another binary). Run with
`python -m pytest tests/python`.
"""

import importlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parents[2]
PROTO_DIR = REPO / "proto"
PROTO_FILE = PROTO_DIR / "rovlab" / "v1" / "rovlab.proto"

TABLE_ONE_ROWS = [
    "compute_seconds",
    "rmse_x", "rmse_y", "rmse_z", "rmse_psi",
    "rms_thrust_1", "rms_thrust_2", "rms_thrust_3", "rms_thrust_4",
    "rms_thrust_rate_1", "rms_thrust_rate_2", "rms_thrust_rate_3", "rms_thrust_rate_4",
    "unstable",
]
PAPER_COLUMNS = ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]


@pytest.fixture(scope="session")
def stubs(tmp_path_factory):
    """Generates the Python stubs into a temporary directory and imports them."""
    out = tmp_path_factory.mktemp("gen")
    from grpc_tools import protoc

    code = protoc.main([
        "grpc_tools.protoc",
        f"-I{PROTO_DIR}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        str(PROTO_FILE),
    ])
    assert code == 0, "protoc failed"
    # Regular packages, so that these stubs win over any `rovlab` installed in site-packages (a
    # namespace package loses to a regular one wherever it is on the path).
    for package in (out / "rovlab", out / "rovlab" / "v1"):
        (package / "__init__.py").touch()
    for name in [name for name in sys.modules if name == "rovlab" or name.startswith("rovlab.")]:
        del sys.modules[name]
    sys.path.insert(0, str(out))
    pb = importlib.import_module("rovlab.v1.rovlab_pb2")
    pb_grpc = importlib.import_module("rovlab.v1.rovlab_pb2_grpc")
    return pb, pb_grpc


def cargo_target_dir() -> Path:
    """Cargo's target directory as `cargo metadata` resolves it (CARGO_TARGET_DIR, config, ./target)."""
    metadata = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps"],
        cwd=REPO, check=True, capture_output=True, text=True,
    )
    return Path(json.loads(metadata.stdout)["target_directory"])


def server_binary() -> Path:
    explicit = os.environ.get("ROVLAB_SERVER_BIN")
    if explicit:
        return Path(explicit)
    target = cargo_target_dir()
    for profile in ("debug", "release"):
        candidate = target / profile / "rovlab-server"
        if candidate.exists():
            return candidate
    subprocess.run(["cargo", "build", "-p", "rovlab-server"], cwd=REPO, check=True)
    return target / "debug" / "rovlab-server"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """The built server on a free port with a temporary database; SIGTERM at the end."""
    directory = tmp_path_factory.mktemp("server")
    port = free_port()
    log = open(directory / "server.log", "w")
    process = subprocess.Popen(
        [str(server_binary()), "--listen", f"127.0.0.1:{port}", "--database", str(directory / "rovlab.db")],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    address = f"127.0.0.1:{port}"
    deadline = time.time() + 30
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                break
        except OSError:
            if process.poll() is not None or time.time() > deadline:
                log.close()
                raise RuntimeError("the server did not start:\n" + (directory / "server.log").read_text())
            time.sleep(0.05)
    yield address
    process.send_signal(signal.SIGTERM)
    try:
        assert process.wait(timeout=30) == 0, "the server stops cleanly on SIGTERM"
    finally:
        if process.poll() is None:
            process.kill()
        log.close()


@pytest.fixture()
def client(stubs, server):
    pb, pb_grpc = stubs
    channel = grpc.insecure_channel(server)
    grpc.channel_ready_future(channel).result(timeout=30)
    yield pb, pb_grpc.ExperimentsStub(channel)
    channel.close()


def test_the_paper_experiment_over_grpc(client):
    pb, stub = client
    submitted = stub.SubmitExperiment(pb.SubmitExperimentRequest(preset="paper", name="python"))
    assert len(submitted.run_ids) == 5

    # Watch the first run (PID) until it ends: progress only moves forward, the last event is terminal.
    events = list(stub.WatchRun(pb.WatchRunRequest(id=submitted.run_ids[0]), timeout=120))
    assert events, "at least one event"
    progress = [e.progress for e in events]
    assert progress == sorted(progress), progress
    assert events[-1].status == pb.RUN_STATUS_DONE
    assert events[-1].outcome in (pb.RUN_OUTCOME_COMPLETED, pb.RUN_OUTCOME_UNSTABLE)
    assert events[-1].progress == 1.0

    deadline = time.time() + 120
    while True:
        experiment = stub.GetExperiment(pb.GetExperimentRequest(id=submitted.id))
        if experiment.status == "done":
            break
        assert time.time() < deadline, experiment
        time.sleep(0.1)
    assert [run.label for run in experiment.runs] == PAPER_COLUMNS
    assert all(run.status == pb.RUN_STATUS_DONE for run in experiment.runs)

    table = stub.GetComparison(pb.GetComparisonRequest(experiment_id=submitted.id))
    assert list(table.columns) == PAPER_COLUMNS
    assert list(table.run_ids) == list(submitted.run_ids)
    assert [row.metric for row in table.rows[: len(TABLE_ONE_ROWS)]] == TABLE_ONE_ROWS
    for row in table.rows[: len(TABLE_ONE_ROWS)]:
        assert len(row.values) == 5
        assert all(math.isfinite(v) for v in row.values), row
    unstable = {run.label: run.outcome == pb.RUN_OUTCOME_UNSTABLE for run in experiment.runs}
    unstable_row = table.rows[len(TABLE_ONE_ROWS) - 1]
    assert [v == 1.0 for v in unstable_row.values] == [unstable[c] for c in PAPER_COLUMNS]
    assert table.markdown.startswith("| | PID | MF-HOSMC | MF-HOSMC-AW | MPC | AMPC |")
    assert table.status == "complete" and not table.unfinished_run_ids

    paper = stub.GetComparison(pb.GetComparisonRequest(experiment_id=submitted.id, units="paper"))
    assert "(kN)" in paper.markdown


def readme_example() -> str:
    """The README's `table1.py`, the Python block that starts with that comment."""
    readme = (REPO / "README.md").read_text()
    start = readme.index("# table1.py")
    return readme[start: readme.index("```", start)]


def test_the_readme_example_prints_the_whole_table(stubs, server, tmp_path):
    """table1.py waits for every run: its table is complete, every Table-1 cell a number."""
    source = readme_example().replace("127.0.0.1:8080", server)
    script = tmp_path / "table1.py"
    script.write_text(source)
    generated = Path(sys.modules["rovlab.v1.rovlab_pb2"].__file__).parents[2]
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(generated)},
    )
    assert result.returncode == 0, result.stderr
    table = result.stdout[result.stdout.index("| | PID |"):]
    assert table.startswith("| | PID | MF-HOSMC | MF-HOSMC-AW | MPC | AMPC |"), table
    table_one = table.splitlines()[2: 2 + len(TABLE_ONE_ROWS)]
    assert len(table_one) == len(TABLE_ONE_ROWS)
    for line in table_one:
        assert "–" not in line, f"a dash in a Table-1 row: {line}"
    assert "Incomplete" not in table


def test_a_table_read_before_the_runs_end_says_it_is_incomplete(client):
    pb, stub = client
    slow = {"simulation": {"duration_s": 200.0, "step_s": 1e-4, "trace_decimation": 1000}}
    runs = [{"label": f"slow {i}", "overrides": slow} for i in range(3)]
    submitted = stub.SubmitExperiment(pb.SubmitExperimentRequest(
        preset="paper", controller="pid", runs_json=json.dumps(runs)))
    table = stub.GetComparison(pb.GetComparisonRequest(experiment_id=submitted.id))
    assert table.status == "incomplete"
    assert set(table.unfinished_run_ids) <= set(submitted.run_ids)
    assert submitted.run_ids[2] in table.unfinished_run_ids
    assert "_Incomplete: " in table.markdown
    assert list(table.columns) == ["slow 0 (PID)", "slow 1 (PID)", "slow 2 (PID)"]
    for run_id in submitted.run_ids:
        try:
            stub.CancelRun(pb.CancelRunRequest(id=run_id))
        except grpc.RpcError as error:  # it ended in the meantime
            assert error.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_bad_input_is_invalid_argument_naming_the_field(client):
    pb, stub = client
    with pytest.raises(grpc.RpcError) as error:
        stub.SubmitRun(pb.SubmitRunRequest(preset="paper", controller="lqr"))
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert error.value.details().startswith("controller:")

    with pytest.raises(grpc.RpcError) as error:
        stub.GetRun(pb.GetRunRequest(id="run_nope"))
    assert error.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_single_run_and_its_trace(client):
    pb, stub = client
    run_id = stub.SubmitRun(pb.SubmitRunRequest(preset="paper", controller="pid", tags=["python"])).id
    for _ in stub.WatchRun(pb.WatchRunRequest(id=run_id), timeout=120):
        pass
    run = stub.GetRun(pb.GetRunRequest(id=run_id))
    assert run.status == pb.RUN_STATUS_DONE and run.controller == "PID"
    chunks = list(stub.GetTrace(pb.GetTraceRequest(id=run_id, channels=["t", "x"])))
    t = [v for chunk in chunks for v in chunk.channels[0].values]
    assert len(t) == 7001 and t[0] == 0.0 and t[-1] == 70.0
    metrics = stub.GetMetrics(pb.GetMetricsRequest(id=run_id))
    assert math.isfinite(metrics.values["rmse_x"])


def test_grpc_over_tls_with_the_servers_root_certificate(stubs, tmp_path):
    """A server with --tls-cert/--tls-key (a certificate made here with openssl) answers a
    secure channel that trusts that certificate, on the same port as REST."""
    pb, pb_grpc = stubs
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )
    port = free_port()
    log = open(tmp_path / "server.log", "w")
    process = subprocess.Popen(
        [str(server_binary()), "--listen", f"127.0.0.1:{port}", "--database", str(tmp_path / "tls.db"),
         "--tls-cert", str(cert), "--tls-key", str(key)],
        stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        credentials = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        channel = grpc.secure_channel(f"localhost:{port}", credentials)
        grpc.channel_ready_future(channel).result(timeout=30)
        stub = pb_grpc.ExperimentsStub(channel)
        run_id = stub.SubmitRun(pb.SubmitRunRequest(preset="paper", controller="pid")).id
        events = list(stub.WatchRun(pb.WatchRunRequest(id=run_id), timeout=120))
        assert events[-1].status == pb.RUN_STATUS_DONE, events[-1]
        assert stub.GetRun(pb.GetRunRequest(id=run_id)).worker, "the run names its worker"
        channel.close()
        # A channel that does not trust the certificate is refused.
        untrusted = grpc.secure_channel(f"localhost:{port}", grpc.ssl_channel_credentials())
        with pytest.raises(grpc.FutureTimeoutError):
            grpc.channel_ready_future(untrusted).result(timeout=3)
        untrusted.close()
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
        log.close()
