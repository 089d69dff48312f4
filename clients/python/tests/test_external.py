"""External controllers and the Gymnasium environment against the real server binary (issue 17).

Needs `pip install "./clients/python[gym]" pytest` and the server built (`cargo build -p
rovlab-server`; ROVLAB_SERVER_BIN picks another binary). Run with
`python -m pytest clients/python/tests/test_external.py`.
"""

import json
import math
import signal
import subprocess
import threading
import time
import urllib.error
import urllib.request

import grpc
import numpy as np
import pytest

import rovlab
from rovlab import Client
from rovlab.v1 import cosim_pb2 as cpb
from rovlab.v1 import cosim_pb2_grpc as cpb_grpc
from rovlab.v1 import rovlab_pb2 as pb

from test_client import free_port, server_binary

ACTION_TIMEOUT_S = 1.0
MAX_EXTERNAL_RUNS = 3
TABLE_ONE_ROWS = [
    "rmse_x", "rmse_y", "rmse_z", "rmse_psi",
    "rms_thrust_1", "rms_thrust_2", "rms_thrust_3", "rms_thrust_4",
    "rms_thrust_rate_1", "rms_thrust_rate_2", "rms_thrust_rate_3", "rms_thrust_rate_4",
]
KP, KI, KD = [500.0, 500.0, 500.0, 100.0], [5.0] * 4, [10.0] * 4


def pid(o):
    """Eq. (23) with the paper's gains (40), from the observation, in float64 like the server."""
    return [KP[i] * o.error[i] + KI[i] * o.error_integral[i] + KD[i] * o.error_rate[i] for i in range(4)]


def short(duration_s=2.0):
    """The paper's run cut to `duration_s` without its pickup."""
    return {"preset": "paper", "overrides": {"simulation": {"duration_s": duration_s}, "payload_events": []}}


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    directory = tmp_path_factory.mktemp("external-server")
    port = free_port()
    log = open(directory / "server.log", "w")
    process = subprocess.Popen(
        [str(server_binary()), "--listen", f"127.0.0.1:{port}", "--database", str(directory / "rovlab.db"),
         "--external-action-timeout-seconds", str(ACTION_TIMEOUT_S),
         "--max-external-runs", str(MAX_EXTERNAL_RUNS)],
        stdout=log, stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 30
    while not ready(base):
        if process.poll() is not None or time.time() > deadline:
            raise RuntimeError("the server did not start:\n" + (directory / "server.log").read_text())
        time.sleep(0.05)
    yield base
    process.send_signal(signal.SIGTERM)
    try:
        assert process.wait(timeout=30) == 0, "the server stops cleanly on SIGTERM"
    finally:
        if process.poll() is None:
            process.kill()
        log.close()


def ready(base: str) -> bool:
    try:
        with urllib.request.urlopen(f"{base}/readyz", timeout=1) as response:
            return response.status == 200
    except (OSError, urllib.error.URLError):
        return False


@pytest.fixture(scope="module")
def client(url):
    with Client(url) as client:
        yield client


def comparison(client, run_ids):
    """Table 1 of any runs (GetComparison): {column label: {metric: value}}."""
    table = client._unary("GetComparison", pb.GetComparisonRequest(run_ids=run_ids))
    labels = list(table.columns)
    values = {label: {} for label in labels}
    for row in table.rows:
        for label, cell in zip(labels, row.values):
            values[label][row.metric] = cell
    return values


def test_a_python_pid_reproduces_the_built_in_pid_and_sits_beside_it_in_table_1(client, url):
    builtin = client.submit(preset="paper")
    external = rovlab.run_external("paper", pid, url=url, name="PID (Python)", version="1.0")
    assert external.status == "done" and external.outcome == "completed", external
    assert external.steps == 7001
    client.wait(builtin, timeout=300)
    stored = client.run(external.run_id)
    assert stored["label"] == "PID (Python)"
    assert stored["scenario"]["controller"] == {
        "type": "external", "name": "PID (Python)", "version": "1.0", "action": "force"}
    ours, theirs = client.trace(external.run_id), client.trace(builtin)
    assert len(ours) == len(theirs) == 7001
    common = [c for c in theirs.columns if c in ours.columns]
    assert len(common) > 20
    difference = np.abs(ours[common].to_numpy() - theirs[common].to_numpy()).max()
    assert difference <= 1e-9, difference
    table = comparison(client, [builtin, external.run_id])
    assert set(table) == {"PID", "PID (Python)"}
    for metric in TABLE_ONE_ROWS:
        a, b = table["PID"][metric], table["PID (Python)"][metric]
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (metric, a, b)
        assert math.isclose(external.metrics[metric], b, rel_tol=1e-12), metric


HEAVY_KP, HEAVY_KI, HEAVY_KD = [300.0, 300.0, 450.0, 30.0], [20.0, 20.0, 40.0, 3.0], [80.0, 80.0, 120.0, 5.0]


def heavy_pid(o):
    """Eq. (23) with the Heavy preset's PID gains (docs/MODEL.md), as the built-in one."""
    assert len(o) == 46 and o.thrusters == 8 and len(o.thrust) == 8, len(o)
    assert o["thrust_8"] == o.thrust[7]
    return [HEAVY_KP[i] * o.error[i] + HEAVY_KI[i] * o.error_integral[i] + HEAVY_KD[i] * o.error_rate[i]
            for i in range(4)]


def test_a_python_pid_on_the_heavy_reproduces_its_built_in_pid(client, url):
    """46-value observations (8 thrusters) on the BlueROV2 Heavy: the force goes through its QP
    allocation and roll/pitch hold on the server, so the Python PID matches the built-in one."""
    overrides = {"simulation": {"duration_s": 40.0}}  # through the pickup at 35 s
    builtin = client.submit(preset="paper", vehicle="bluerov2_heavy", overrides=overrides)
    request = {"preset": "paper", "vehicle": "bluerov2_heavy", "overrides": overrides}
    external = rovlab.run_external(request, heavy_pid, url=url, name="PID (Python, Heavy)")
    assert external.status == "done" and external.outcome == "completed", external
    assert external.steps == 4001
    assert len(external.scenario["vehicle"]["thrusters"]["layout"]) == 8
    client.wait(builtin, timeout=300)
    ours, theirs = client.trace(external.run_id), client.trace(builtin)
    assert "thrust_8" in theirs.columns and "thrust_8" in ours.columns
    common = [c for c in theirs.columns if c in ours.columns]
    difference = np.abs(ours[common].to_numpy() - theirs[common].to_numpy()).max()
    assert difference <= 1e-9, difference
    table = comparison(client, [builtin, external.run_id])
    for metric in ("rmse_x", "rmse_z", "rmse_phi", "rmse_theta", "rms_thrust_8"):
        a, b = table["PID"][metric], table["PID (Python, Heavy)"][metric]
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (metric, a, b)


def test_the_layout_check_follows_the_thruster_count():
    from rovlab.external import _check_layout, observation_names
    assert _check_layout(observation_names(4)) == 4
    assert _check_layout(observation_names(8)) == 8
    assert len(observation_names(8)) == 46
    for bad in (observation_names(0), observation_names(8)[:-2] + ("thrust_8", "thrust_7"),
                ("time", "y", "x") + observation_names(4)[3:]):
        with pytest.raises(rovlab.external.RovlabExternalError):
            _check_layout(bad)


def failed_with(client, run, words):
    assert run.status == "failed", run
    assert all(word in run.error for word in words), run.error
    stored = client.run(run.run_id)
    assert stored["status"] == "failed" and stored["error"] == run.error


def test_misbehaving_clients_fail_their_run_with_the_reason_and_nothing_else(client, url):
    bystander = client.submit(preset="paper", name="bystander")

    def slow(o):
        if o.time >= 0.1:
            time.sleep(ACTION_TIMEOUT_S * 2)
        return pid(o)

    failed_with(client, rovlab.run_external(short(), slow, url=url, name="sleepy"),
                ["no action within", "t = 0.10"])
    failed_with(client, rovlab.run_external(short(), lambda o: [1.0, 2.0], url=url, name="short"),
                ["4 values", "got 2"])
    failed_with(client, rovlab.run_external(short(), lambda o: [0.0, math.nan, 0.0, 0.0], url=url, name="nan"),
                ["force_y", "finite"])
    with pytest.raises(TypeError) as raised:
        rovlab.run_external(short(), lambda o: "full ahead", url=url, name="words")
    failed_with(client, raised.value.rovlab_run, ["str", "full ahead"])
    for run_id, words in [raw_garbage(url), disconnect(url)]:
        stored = client.run(run_id)
        assert stored["status"] == "failed", stored
        assert all(word in stored["error"] for word in words), stored["error"]
    assert ready(url)
    assert client.wait(bystander, timeout=300)[-1].status == "done"
    assert rovlab.run_external(short(), pid, url=url, name="after").status == "done"


def open_raw(url, serializer):
    channel = grpc.insecure_channel(url.removeprefix("http://"))
    call = channel.stream_stream(
        "/rovlab.v1.Cosim/Control", request_serializer=serializer,
        response_deserializer=cpb.ControlResponse.FromString)
    return channel, call


def start_message(name):
    return cpb.ControlRequest(start=cpb.Start(request_json=json.dumps(short()), controller_name=name))


def raw_garbage(url):
    """An action whose values are a string on the wire (not packed doubles)."""
    garbage = b"\x12\x05\x0a\x03abc"  # field 2 (Action) holding field 1 as 3 bytes: not doubles
    sent = threading.Event()

    def requests():
        yield start_message("garbage").SerializeToString()
        sent.wait(10)
        yield garbage
        time.sleep(1)

    channel, call = open_raw(url, lambda x: x)
    run_id = None
    for response in call(requests()):
        kind = response.WhichOneof("message")
        if kind == "started":
            run_id = response.started.run_id
        elif kind == "observation":
            sent.set()
        else:
            break
    channel.close()
    return run_id, ["stream broke"]


def disconnect(url):
    """A client that reads three observations, answers two and goes away."""
    channel = grpc.insecure_channel(url.removeprefix("http://"))
    stub = cpb_grpc.CosimStub(channel)
    answers = threading.Semaphore(0)

    def requests():
        yield start_message("vanishing")
        for _ in range(2):
            answers.acquire()
            yield cpb.ControlRequest(action=cpb.Action(values=[0.0] * 4))
        time.sleep(5)

    responses = stub.Control(requests())
    run_id, seen = None, 0
    for response in responses:
        if response.WhichOneof("message") == "started":
            run_id = response.started.run_id
        else:
            seen += 1
            answers.release()
            if seen == 3:
                break
    responses.cancel()
    channel.close()
    deadline = time.time() + 10
    with Client(url) as c:
        while c.run(run_id)["status"] == "running" and time.time() < deadline:
            time.sleep(0.05)
    return run_id, ["t = 0.02"]


def test_bad_starts_are_refused_with_the_field_and_the_cap_holds(url):
    channel = grpc.insecure_channel(url.removeprefix("http://"))
    stub = cpb_grpc.CosimStub(channel)
    cases = [
        (cpb.Start(request_json="{", controller_name="x"), "request_json"),
        (cpb.Start(request_json=json.dumps({"preset": "paper"})), "controller_name"),
        (cpb.Start(request_json=json.dumps({"preset": "paper", "variant": "authors"}), controller_name="x"),
         "scenario.control.evaluation"),
    ]
    for start, field in cases:
        with pytest.raises(grpc.RpcError) as error:
            list(stub.Control(iter([cpb.ControlRequest(start=start)])))
        assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(error.value.trailing_metadata()).get("rovlab-field") == field, error.value.details()
    # Hold every slot with runs that wait on their first action; the next stream is refused.
    held = []
    for i in range(MAX_EXTERNAL_RUNS):
        release = threading.Event()

        def requests(i=i, release=release):
            yield start_message(f"holder {i}")
            release.wait(10)
            yield cpb.ControlRequest(cancel=cpb.Cancel())

        responses = stub.Control(requests())
        assert next(responses).WhichOneof("message") == "started"
        held.append((release, responses))
    with pytest.raises(grpc.RpcError) as error:
        list(stub.Control(iter([start_message("one too many")])))
    assert error.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    for release, responses in held:
        release.set()
        finished = [r for r in responses if r.WhichOneof("message") == "finished"]
        assert finished[0].finished.status == pb.RUN_STATUS_CANCELLED
    channel.close()


def test_the_environment_passes_the_gymnasium_checker(url):
    from gymnasium.utils.env_checker import check_env
    from rovlab.env import RovlabEnv

    env = RovlabEnv(short(0.5), url=url, action="thrust")
    check_env(env, skip_render_check=True)
    env.close()


def episode(env, seed, policy):
    observation, info = env.reset(seed=seed)
    observations, rewards = [observation], []
    while True:
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        if terminated or truncated:
            return np.array(observations), np.array(rewards), truncated, info
        observations.append(observation)
        rewards.append(reward)


def test_a_seeded_episode_repeats_and_another_seed_differs(url):
    from rovlab.env import RovlabEnv

    noisy = {"preset": "paper-noise", "overrides": {"simulation": {"duration_s": 3.0}, "payload_events": []}}
    env = RovlabEnv(noisy, url=url)

    def policy(o):  # a PID on the (noisy) estimate
        return [KP[i] * o[25 + i] + KI[i] * o[33 + i] + KD[i] * o[29 + i] for i in range(4)]

    first, first_rewards, truncated, _ = episode(env, 7, policy)
    again, again_rewards, _, _ = episode(env, 7, policy)
    other, _, _, _ = episode(env, 8, policy)
    assert truncated and len(first) == 301
    assert np.array_equal(first, again) and np.array_equal(first_rewards, again_rewards)
    assert not np.array_equal(first, other)
    assert np.all(first_rewards <= 0) and np.any(first_rewards < 0)
    env.close()


def test_a_zero_action_episode_is_the_open_loop_run(client, url):
    from rovlab.env import RovlabEnv

    scenario = {"preset": "paper", "controller": "open_loop",
                "overrides": {"simulation": {"duration_s": 40.0}}}
    open_loop = client.submit(preset="paper", controller="open_loop", overrides=scenario["overrides"])
    env = RovlabEnv(scenario, url=url, action="voltage")
    _, _, truncated, info = episode(env, None, lambda o: np.zeros(4))
    assert truncated and info["status"] == "done"
    client.wait(open_loop, timeout=120)
    ours, theirs = client.trace(env.run_id), client.trace(open_loop)
    common = [c for c in theirs.columns if c in ours.columns]
    assert len(common) > 20 and len(ours) == len(theirs) == 4001
    assert np.array_equal(ours[common].to_numpy(), theirs[common].to_numpy())
    assert ours["z"].abs().max() > 0.1, "the vehicle moved (it is buoyant): the comparison is not vacuous"
    env.close()


def test_closing_the_environment_mid_episode_cancels_its_run(client, url):
    from rovlab.env import RovlabEnv

    env = RovlabEnv(short(), url=url)
    env.reset()
    for _ in range(10):
        env.step(np.zeros(4))
    run_id = env.run_id
    env.close()
    assert client.run(run_id)["status"] == "cancelled"


def test_cancelling_the_run_on_the_server_ends_the_episode(client, url):
    from rovlab.env import RovlabEnv

    env = RovlabEnv(short(), url=url)
    env.reset()
    request = urllib.request.Request(f"{url}/v1/runs/{env.run_id}/cancel", method="POST")
    with urllib.request.urlopen(request, timeout=10) as response:
        assert response.status == 200
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        if terminated or truncated:
            break
    assert terminated and info["status"] == "cancelled"
    assert client.run(env.run_id)["status"] == "cancelled"
