"""Crash safety (issue 6, item 1): 200 runs survive three `kill -9`s of the server mid-batch.

At the end every run is done exactly once (one set of metrics, one trace, whose file holds its
chunks whole, and no other trace file is left), and SQLite's integrity check passes. Runs on the debug server binary (the core is optimised in dev builds),
found in cargo's target directory (`cargo metadata`: CARGO_TARGET_DIR, config, ./target) unless
ROVLAB_SERVER_BIN names one.
"""

import json
import os
import signal
import socket
import sqlite3
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def server_binary():
    explicit = os.environ.get("ROVLAB_SERVER_BIN")
    if explicit:
        return Path(explicit)
    metadata = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    )
    return Path(json.loads(metadata.stdout)["target_directory"]) / "debug" / "rovlab-server"


SERVER = server_binary()
RUNS = int(os.environ.get("ROVLAB_CRASH_RUNS", "200"))
# Long enough that the batch takes several seconds on two workers, so the kills land mid-batch.
DURATION_S = float(os.environ.get("ROVLAB_CRASH_RUN_SECONDS", "700"))
# Keep the stored traces paper-sized (7001 rows) whatever the duration.
DECIMATION = max(1, int(DURATION_S / 70))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(base, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as response:
        raw = response.read()
    try:
        return json.loads(raw)
    except ValueError:
        return raw.decode()


def start(db, port):
    process = subprocess.Popen(
        [str(SERVER), "--listen", f"127.0.0.1:{port}", "--database", db, "--workers", "2",
         "--lease-seconds", "2", "--reap-interval-seconds", "0.5",
         # A run can be running at each of the three kills; a crash is not the run's fault.
         "--max-attempts", "10"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            request(base, "GET", "/healthz")
            return process, base
        except OSError:
            time.sleep(0.1)
    process.kill()
    raise RuntimeError("server did not start")


def done_count(db):
    with sqlite3.connect(db) as c:
        return c.execute("SELECT count(*) FROM runs WHERE status = 'done'").fetchone()[0]


def ended_count(db):
    with sqlite3.connect(db) as c:
        return c.execute("SELECT count(*) FROM runs WHERE status IN ('done', 'failed', 'cancelled')").fetchone()[0]


def test_two_hundred_runs_survive_three_kill_minus_nine():
    assert SERVER.exists(), f"build the server first: {SERVER}"
    with tempfile.TemporaryDirectory() as tmp:
        db = os.path.join(tmp, "crash.db")
        port = free_port()
        process, base = start(db, port)
        ids = []
        for i in range(RUNS):
            body = {"preset": "paper", "controller": "pid", "name": f"crash-{i}",
                    "overrides": {"simulation": {"duration_s": DURATION_S, "trace_decimation": DECIMATION}}}
            ids.append(request(base, "POST", "/v1/runs", body)["id"])
        assert len(set(ids)) == RUNS

        seen = []
        for _ in range(3):
            # Let some runs finish, then kill the server while others are running.
            target = done_count(db) + max(1, RUNS // 8)
            deadline = time.time() + 120
            while done_count(db) < target and time.time() < deadline:
                time.sleep(0.05)
            process.send_signal(signal.SIGKILL)
            process.wait()
            seen.append(done_count(db))
            process, base = start(db, port)
        assert seen[-1] < RUNS, f"the kills must land mid-batch, done counts at kills: {seen}"

        deadline = time.time() + 600
        while ended_count(db) < RUNS and time.time() < deadline:
            time.sleep(0.2)
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)

        with sqlite3.connect(db) as c:
            assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            statuses = dict(c.execute("SELECT status, count(*) FROM runs GROUP BY status").fetchall())
            assert statuses == {"done": RUNS}, statuses
            metric_rows = {n for (n,) in c.execute("SELECT count(*) FROM metrics GROUP BY run_id")}
            assert len(metric_rows) == 1, f"every run has the same metrics, once: {metric_rows}"
            assert c.execute("SELECT count(DISTINCT run_id) FROM metrics").fetchone()[0] == RUNS
            assert c.execute("SELECT count(*) FROM traces").fetchone()[0] == RUNS
            rows = {n for (n,) in c.execute("SELECT row_count FROM traces")}
            assert rows == {int(round(DURATION_S / 0.01)) // DECIMATION + 1}, rows
            retried = c.execute("SELECT count(*) FROM runs WHERE attempts > 1").fetchone()[0]
            assert retried >= 1, "some run was interrupted by a kill and ran again"
            # Each trace's chunk bytes are in its file (docs/SERVICE.md, trace files), whole.
            sizes = dict(c.execute(
                "SELECT t.file, SUM(c.data_length) FROM traces t JOIN trace_chunks c ON c.run_id = t.run_id "
                "GROUP BY t.file").fetchall())
        assert len(sizes) == RUNS and None not in sizes, "every trace is in a file of its own"
        traces = Path(db + ".traces")
        on_disk = {str(f.relative_to(traces)): f.stat().st_size for f in traces.glob("*/*")}
        # The restart after the last kill swept the orphans of the kills (files whose
        # transaction never committed); none has appeared since.
        assert on_disk == sizes, f"{len(set(on_disk) - set(sizes))} orphans, {len(set(sizes) - set(on_disk))} missing"
        print(f"done counts at the three kills: {seen}; runs retried after a kill: {retried}")
