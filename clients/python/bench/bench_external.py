"""Benchmark: control steps per second of an external controller over loopback (issue 17).

Starts the rovlab server (ROVLAB_SERVER_BIN, else target/release, else target/debug) on a free
port with a temporary database, then runs the paper scenario (70 s at 100 Hz: 7 001 control
steps) with a Python PID through `rovlab.run_external`, `--runs` times, and prints the wall time
per run and the control steps per second (the median run; the first run is a warm-up).

    cargo build --release -p rovlab-server
    pip install ./clients/python
    python3 clients/python/bench/bench_external.py --runs 5
"""

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import rovlab

REPO = Path(__file__).resolve().parents[3]
KP, KI, KD = [500.0, 500.0, 500.0, 100.0], [5.0] * 4, [10.0] * 4


def pid(o):
    e, i, d = o.error, o.error_integral, o.error_rate
    return [KP[k] * e[k] + KI[k] * i[k] + KD[k] * d[k] for k in range(4)]


def server_binary() -> Path:
    if os.environ.get("ROVLAB_SERVER_BIN"):
        return Path(os.environ["ROVLAB_SERVER_BIN"])
    target = Path(subprocess.run([str(REPO / "scripts" / "target-dir")], check=True,
                                 capture_output=True, text=True).stdout.strip())
    for profile in ("release", "debug"):
        if (target / profile / "rovlab-server").exists():
            return target / profile / "rovlab-server"
    sys.exit("build the server first: cargo build --release -p rovlab-server")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--url", help="an already running server (else one is started)")
    args = parser.parse_args()
    process = None
    url = args.url
    if url is None:
        directory = tempfile.mkdtemp(prefix="rovlab-bench-")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        binary = server_binary()
        print(f"server: {binary}")
        process = subprocess.Popen([str(binary), "--listen", f"127.0.0.1:{port}",
                                    "--database", f"{directory}/rovlab.db"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}"
        for _ in range(600):
            try:
                with urllib.request.urlopen(f"{url}/readyz", timeout=1):
                    break
            except OSError:
                time.sleep(0.05)
    try:
        walls = []
        for index in range(args.runs + 1):
            started = time.perf_counter()
            run = rovlab.run_external("paper", pid, url=url, name="PID (Python)")
            wall = time.perf_counter() - started
            assert run.status == "done", run
            if index > 0:
                walls.append(wall)
            print(f"run {index}{' (warm-up)' if index == 0 else ''}: {run.steps} steps in {wall:.3f} s, "
                  f"{run.steps / wall:,.0f} steps/s")
        median = statistics.median(walls)
        print(f"median of {len(walls)}: {median:.3f} s per 70 s paper run, {run.steps / median:,.0f} control steps/s")
    finally:
        if process is not None:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)


if __name__ == "__main__":
    main()
