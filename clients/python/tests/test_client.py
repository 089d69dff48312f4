"""The rovlab package against the real server binary, and the Arrow/Parquet exports read back with
pyarrow and pandas: every value equals the JSON and CSV answers bit for bit.

Needs `pip install ./clients/python pytest` and the server built (`cargo build -p rovlab-server`;
ROVLAB_SERVER_BIN picks another binary). Run with `python -m pytest clients/python/tests`.
"""

import io
import json
import math
import os
import signal
import socket
import struct
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import rovlab
from rovlab import Client, RovlabError

REPO = Path(__file__).resolve().parents[3]
PAPER_COLUMNS = ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC"]
TABLE_ONE_ROWS = [
    "compute_seconds",
    "rmse_x", "rmse_y", "rmse_z", "rmse_psi",
    "rms_thrust_1", "rms_thrust_2", "rms_thrust_3", "rms_thrust_4",
    "rms_thrust_rate_1", "rms_thrust_rate_2", "rms_thrust_rate_3", "rms_thrust_rate_4",
    "unstable",
]


def server_binary() -> Path:
    explicit = os.environ.get("ROVLAB_SERVER_BIN")
    if explicit:
        return Path(explicit)
    target = Path(subprocess.run(
        [str(REPO / "scripts" / "target-dir")], check=True, capture_output=True, text=True,
    ).stdout.strip())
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
def base_url(tmp_path_factory):
    """The built server on a free port with a temporary database; SIGTERM at the end."""
    directory = tmp_path_factory.mktemp("server")
    port = free_port()
    log = open(directory / "server.log", "w")
    process = subprocess.Popen(
        [str(server_binary()), "--listen", f"127.0.0.1:{port}", "--database", str(directory / "rovlab.db")],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 30
    while True:
        try:
            with urllib.request.urlopen(f"{url}/readyz", timeout=1) as response:
                if response.status == 200:
                    break
        except (OSError, urllib.error.URLError):
            pass
        if process.poll() is not None or time.time() > deadline:
            log.close()
            raise RuntimeError("the server did not start:\n" + (directory / "server.log").read_text())
        time.sleep(0.05)
    yield url
    process.send_signal(signal.SIGTERM)
    try:
        assert process.wait(timeout=30) == 0, "the server stops cleanly on SIGTERM"
    finally:
        if process.poll() is None:
            process.kill()
        log.close()


@pytest.fixture(scope="session")
def client(base_url):
    with Client(base_url) as client:
        yield client


@pytest.fixture(scope="session")
def paper(client):
    """The paper suite, every run waited for."""
    submitted = client.paper(name="python package")
    client.wait(submitted.run_ids, timeout=300)
    return submitted


def get(base_url: str, path: str) -> bytes:
    with urllib.request.urlopen(f"{base_url}{path}", timeout=60) as response:
        assert response.status == 200, path
        return response.read()


def get_json(base_url: str, path: str):
    return json.loads(get(base_url, path))


def bits(values) -> list:
    """Each float's IEEE-754 bits (None for a missing value), so equality is bit for bit."""
    out = []
    for v in values:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            out.append(None)
        else:
            out.append(struct.unpack("<Q", struct.pack("<d", float(v)))[0])
    return out


def column(table: pa.Table, name: str) -> list:
    return table.column(name).to_pylist()


def read_arrow(data: bytes) -> pa.Table:
    return pa.ipc.open_stream(pa.BufferReader(data)).read_all()


def read_csv(data: bytes) -> pd.DataFrame:
    # Before pandas 3 the default float parser may be off by one ulp; round_trip is exact (and the
    # default from pandas 3 on, which deprecates the argument).
    exact = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
    return pd.read_csv(io.BytesIO(data), keep_default_na=False, na_values=[""], **exact)


# The package


def test_the_stubs_are_inside_the_package():
    from rovlab.v1 import rovlab_pb2, rovlab_pb2_grpc

    assert Path(rovlab_pb2.__file__).parent.parent == Path(rovlab.__file__).parent
    assert hasattr(rovlab_pb2_grpc, "ExperimentsStub")
    assert "ExportMetricColumns" in rovlab_pb2.DESCRIPTOR.services_by_name["Experiments"].methods_by_name


def test_watch_reports_progress_until_the_run_ends(client):
    run_id = client.submit(preset="paper", controller="pid", tags=["python-package"])
    events = list(client.watch(run_id, timeout=120))
    assert events and events[-1].ended
    assert events[-1].status == "done" and events[-1].outcome in ("completed", "unstable")
    progress = [event.progress for event in events]
    assert progress == sorted(progress) and progress[-1] == 1.0
    run = client.run(run_id)
    assert run["controller"] == "PID" and run["tags"] == ["python-package"]
    again = client.submit(run["scenario"])
    assert client.wait(again)[0].status == "done"


def test_bad_input_names_the_field(client):
    with pytest.raises(RovlabError) as error:
        client.submit(preset="paper", controller="lqr")
    assert error.value.code == "INVALID_ARGUMENT" and error.value.field == "controller"
    with pytest.raises(RovlabError) as error:
        client.metrics("exp_nope")
    assert error.value.code == "NOT_FOUND"
    with pytest.raises(ValueError):
        client.submit()


def test_table_is_table_one_with_one_column_per_controller(client, base_url, paper):
    table = client.table(paper.id, units="paper")
    assert list(table.columns) == ["label"] + PAPER_COLUMNS
    assert list(table.index[: len(TABLE_ONE_ROWS)]) == TABLE_ONE_ROWS
    assert table.attrs["run_ids"] == paper.run_ids
    json_table = get_json(base_url, f"/v1/experiments/{paper.id}/table?units=paper")
    for i, column_label in enumerate(PAPER_COLUMNS):
        expected = [row["values"][i] for row in json_table["rows"]]
        assert bits(table[column_label]) == bits(expected)


def test_trace_is_indexed_by_time(client, base_url, paper):
    trace = client.trace(paper.run_ids[0], channels=["x", "z"])
    assert trace.index.name == "t" and list(trace.columns) == ["x", "z"]
    assert trace.index[0] == 0.0 and trace.index[-1] == 70.0 and len(trace) == 7001
    expected = get_json(base_url, f"/v1/runs/{paper.run_ids[0]}/trace?channels=t,x,z")
    by_name = {channel["name"]: channel["values"] for channel in expected["channels"]}
    assert bits(trace.index) == bits(by_name["t"])
    assert bits(trace["z"]) == bits(by_name["z"])
    window = client.trace(paper.run_ids[0], channels=["z"], from_s=10.0, to_s=20.0)
    assert window.index[0] == 10.0 and window.index[-1] == 20.0


def test_metrics_has_one_row_per_run(client, base_url, paper):
    metrics = client.metrics(paper.id)
    assert list(metrics.index) == paper.run_ids
    assert list(metrics["label"]) == PAPER_COLUMNS
    assert set(metrics["status"]) == {"done"}
    for run_id in paper.run_ids:
        expected = get_json(base_url, f"/v1/runs/{run_id}/metrics")["values"]
        for name in ("rmse_z", "rms_thrust_rate_4", "compute_seconds"):
            assert bits([metrics.loc[run_id, name]]) == bits([expected[name]]), name


# The REST exports read back with pyarrow and pandas


def test_metric_columns_exports_equal_json_and_csv(base_url, paper):
    path = f"/v1/experiments/{paper.id}/metrics?names=rmse_z,rms_thrust_rate_4,unstable"
    rows = get_json(base_url, path)["rows"]
    csv = read_csv(get(base_url, path + "&format=csv"))
    arrow = read_arrow(get(base_url, path + "&format=arrow"))
    parquet = pq.read_table(io.BytesIO(get(base_url, path + "&format=parquet")))
    frame = pd.read_parquet(io.BytesIO(get(base_url, path + "&format=parquet")))
    assert arrow.equals(parquet)
    for table in (arrow, parquet):
        assert column(table, "id") == [row["id"] for row in rows] == list(csv["id"])
        assert column(table, "label") == PAPER_COLUMNS
        assert column(table, "tags") == [row["tags"] for row in rows]
        for name in ("rmse_z", "rms_thrust_rate_4", "unstable"):
            expected = [row["metrics"][name] for row in rows]
            assert bits(column(table, name)) == bits(expected) == bits(csv[name]), name
            assert bits(frame[name]) == bits(expected), name


def test_trace_exports_equal_json_and_csv(base_url, paper):
    run_id = paper.run_ids[3]
    path = f"/v1/runs/{run_id}/trace?channels=t,x,psi,thrust_2&from=5&to=15"
    expected = {c["name"]: c["values"] for c in get_json(base_url, path)["channels"]}
    csv = read_csv(get(base_url, path + "&format=csv"))
    arrow = read_arrow(get(base_url, path + "&format=arrow"))
    frame = pd.read_parquet(io.BytesIO(get(base_url, path + "&format=parquet")))
    assert arrow.schema.metadata[b"run_id"].decode() == run_id
    assert arrow.column_names == list(expected) == list(frame.columns)
    for name, values in expected.items():
        assert bits(column(arrow, name)) == bits(values) == bits(csv[name]) == bits(frame[name]), name
    whole = read_arrow(get(base_url, f"/v1/runs/{run_id}/trace?format=arrow"))
    assert whole.num_rows == 7001 and whole.num_columns > 20


def test_table_exports_equal_json_and_csv(base_url, paper):
    path = f"/v1/experiments/{paper.id}/table"
    rows = get_json(base_url, path)["rows"]
    csv = read_csv(get(base_url, path + "?format=csv"))
    arrow = read_arrow(get(base_url, path + "?format=arrow"))
    frame = pd.read_parquet(io.BytesIO(get(base_url, path + "?format=parquet")))
    assert column(arrow, "metric") == [row["metric"] for row in rows] == list(csv["metric"])
    for i, run_id in enumerate(paper.run_ids):
        field = arrow.schema.field(run_id)
        assert field.metadata[b"label"].decode() == PAPER_COLUMNS[i]
        expected = [row["values"][i] for row in rows]
        assert bits(column(arrow, run_id)) == bits(expected) == bits(frame[run_id]), run_id
        assert bits(csv[PAPER_COLUMNS[i]]) == bits(expected), run_id


# A Monte Carlo experiment (issue 13): one Parquet file, one row per sample, with its seed and draws

MASS = "/vehicle/mass_kg"


@pytest.fixture(scope="session")
def monte_carlo(client):
    """Four samples of the noisy PID run (each its own u64 seed) with the ROV's mass drawn."""
    submitted = client.submit_experiment(
        preset="paper-noise",
        controller="pid",
        runs=[{"label": "PID", "overrides": {"simulation": {"duration_s": 40.0}}}],
        monte_carlo={
            "runs": 4,
            "seed": 5,
            "vary": [{"path": MASS, "distribution": "uniform", "low": 97.5, "high": 99.5}],
        },
        name="python monte carlo",
    )
    client.wait_experiment(submitted.id, timeout=300)
    return submitted


def test_monte_carlo_metrics_carry_seed_and_draws_bit_for_bit(client, base_url, monte_carlo):
    scenarios = [client.run(run_id)["scenario"] for run_id in monte_carlo.run_ids]
    seeds = [s["seed"] for s in scenarios]
    masses = [s["vehicle"]["mass_kg"] for s in scenarios]
    path = f"/v1/experiments/{monte_carlo.id}/metrics"
    rows = get_json(base_url, path)["rows"]
    parquet = pq.read_table(io.BytesIO(get(base_url, path + "?format=parquet")))
    frame = pd.read_parquet(io.BytesIO(get(base_url, path + "?format=parquet")))
    csv = pd.read_csv(
        io.BytesIO(get(base_url, path + "?format=csv")),
        keep_default_na=False, na_values=[""], dtype={"seed": "uint64"},
        **({"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}),
    )
    assert parquet.schema.field("seed").type == pa.uint64()
    assert column(parquet, "id") == monte_carlo.run_ids == list(csv["id"])
    assert column(parquet, "seed") == seeds == [row["seed"] for row in rows] == [int(s) for s in csv["seed"]]
    assert bits(column(parquet, MASS)) == bits(masses) == bits(csv[MASS]) == bits(frame[MASS])
    assert [row["parameters"][MASS] for row in rows] == masses
    for name in ("rmse_z", "rms_thrust_rate_4", "compute_seconds"):
        expected = [row["metrics"][name] for row in rows]
        assert bits(column(parquet, name)) == bits(expected) == bits(csv[name]) == bits(frame[name]), name
    metrics = client.metrics(monte_carlo.id)
    assert list(metrics.index) == monte_carlo.run_ids
    assert [int(s) for s in metrics["seed"]] == seeds
    assert bits(metrics[MASS]) == bits(masses)


def test_monte_carlo_table_is_indexed_by_metric_and_stat(client, base_url, monte_carlo):
    table = client.table(monte_carlo.id)
    assert table.index.names == ["metric", "stat"]
    assert table.attrs["status"] == "complete" and table.attrs["run_ids"] == monte_carlo.run_ids
    json_table = get_json(base_url, f"/v1/experiments/{monte_carlo.id}/table")
    assert json_table["samples_per_column"] == 4
    assert list(table.index) == [(row["metric"], row["stat"]) for row in json_table["rows"]]
    assert bits(table["PID"]) == bits([row["values"][0] for row in json_table["rows"]])
    assert table.loc[("samples", "count"), "PID"] == 4
