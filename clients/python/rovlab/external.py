"""External controllers: your controller in Python, the plant on the rovlab server (issue 17).

    import rovlab

    KP, KI, KD = [500, 500, 500, 100], [5] * 4, [10] * 4

    def pid(o):  # eq. (23) of the paper, from the observation
        return [KP[i] * o.error[i] + KI[i] * o.error_integral[i] + KD[i] * o.error_rate[i]
                for i in range(4)]

    run = rovlab.run_external("paper", pid, name="PID (Python)")
    print(run.status, run.metrics["rmse_x"])

The server sends an observation at every control step over the gRPC stream
`rovlab.v1.Cosim/Control` and waits for the action; the payload events, sensors, estimator,
metrics and storage stay on the server, so the run is stored like any other and appears in
tables and figures beside the built-in controllers.
"""

from __future__ import annotations

import asyncio
import json
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence, Union
from urllib.parse import urlparse

import grpc

from .v1 import cosim_pb2 as pb
from .v1 import cosim_pb2_grpc as pb_grpc
from .v1 import rovlab_pb2

#: What an action holds: τ_η,d (the force of eq. (21)), thrust per thruster, or voltages.
ACTION_KINDS = {
    "force": pb.ACTION_KIND_FORCE,
    "thrust": pb.ACTION_KIND_THRUST,
    "voltage": pb.ACTION_KIND_VOLTAGE,
}

#: The observation's values before the thrusts, in order (the server's `observation_names`).
STATE_NAMES = (
    "time", "x", "y", "z", "roll", "pitch", "yaw", "u", "v", "w", "p", "q", "r",
    "ref_x", "ref_y", "ref_z", "ref_psi", "ref_rate_x", "ref_rate_y", "ref_rate_z", "ref_rate_psi",
    "ref_accel_x", "ref_accel_y", "ref_accel_z", "ref_accel_psi",
    "error_x", "error_y", "error_z", "error_psi", "error_rate_x", "error_rate_y", "error_rate_z",
    "error_rate_psi", "error_integral_x", "error_integral_y", "error_integral_z", "error_integral_psi",
    "payloads_held",
)


def observation_names(thrusters: int) -> tuple[str, ...]:
    """The server's observation layout for a vehicle with `thrusters` thrusters: the 38 state
    values, then `thrust_1` … `thrust_N` (42 values on the Kaxan, 46 on the BlueROV2 Heavy)."""
    return STATE_NAMES + tuple(f"thrust_{i}" for i in range(1, thrusters + 1))


#: The Kaxan's layout (four thrusters).
OBSERVATION_NAMES = observation_names(4)


def _view(start: int, length: int, doc: str) -> property:
    return property(lambda self: self.values[start:start + length], doc=doc)


class Observation:
    """One control step as the server sends it: `values` (a list of floats in
    `observation_names(N)` order for the vehicle's N thrusters) and named views: `time`, `pose`
    (η = x y z φ θ ψ), `velocity` (ν), `reference`, `reference_rate`, `reference_accel` (over
    x y z ψ), `error` (η̃, eq. (20a)), `error_rate` (eq. (20b)), `error_integral` (∫η̃ dt,
    integrated with the plant), `payloads_held`, `thrust` (N values: what the thrusters gave over
    the previous step). `o["error_x"]` or `o["thrust_8"]` reads one value by name. The pose,
    velocity and errors are the EKF's estimate when one runs."""

    __slots__ = ("values",)
    #: The Kaxan's layout; `observation_names(N)` gives any vehicle's.
    names = OBSERVATION_NAMES

    def __init__(self, values: Sequence[float]):
        self.values = values

    @property
    def thrusters(self) -> int:
        """N, the vehicle's thruster count."""
        return len(self.values) - len(STATE_NAMES)

    pose = _view(1, 6, "η = [x y z φ θ ψ] (m, rad)")
    velocity = _view(7, 6, "ν = [u v w p q r] (m/s, rad/s)")
    reference = _view(13, 4, "η_t over x y z ψ")
    reference_rate = _view(17, 4, "η̇_t")
    reference_accel = _view(21, 4, "η̈_t")
    error = _view(25, 4, "η̃ = η_t − η, eq. (20a)")
    error_rate = _view(29, 4, "η̃̇, eq. (20b)")
    error_integral = _view(33, 4, "∫η̃ dt")

    @property
    def thrust(self) -> Sequence[float]:
        """Thrust per thruster over the previous step (N), one per thruster of the vehicle."""
        return self.values[len(STATE_NAMES):]

    @property
    def time(self) -> float:
        return self.values[0]

    @property
    def payloads_held(self) -> int:
        return int(self.values[37])

    def __getitem__(self, key: Union[int, str]) -> float:
        return self.values[_index(key) if isinstance(key, str) else key]

    def __len__(self) -> int:
        return len(self.values)

    def __repr__(self) -> str:
        return f"Observation(time={self.time}, error={self.error})"


_STATE_INDEX = {name: i for i, name in enumerate(STATE_NAMES)}


def _index(name: str) -> int:
    """Where a named value sits: a state value, or `thrust_k` (1-based) after them."""
    if name in _STATE_INDEX:
        return _STATE_INDEX[name]
    prefix, _, number = name.partition("_")
    if prefix == "thrust" and number.isdigit() and int(number) >= 1:
        return len(STATE_NAMES) + int(number) - 1
    raise KeyError(name)


def _check_layout(names: Sequence[str]) -> int:
    """The thruster count of the layout the server announced in `Started.observation_names`;
    an error if it is not the 38 state values then `thrust_1` … `thrust_N` (N ≥ 1)."""
    thrusters = len(names) - len(STATE_NAMES)
    if thrusters < 1 or tuple(names) != observation_names(thrusters):
        raise RovlabExternalError("the server's observations are laid out differently: upgrade the rovlab package")
    return thrusters


class RovlabExternalError(Exception):
    """The server refused the stream, or it broke; `code` is the gRPC status name if any."""

    def __init__(self, detail: str, code: Optional[str] = None, field: Optional[str] = None):
        super().__init__(f"{code}: {detail}" if code else detail)
        self.detail = detail
        self.code = code
        self.field = field


@dataclass
class ExternalRun:
    """How an external run ended, as stored: `status` (done, failed, cancelled), `outcome`
    (completed, unstable or None), `error`, SI `metrics`, and `steps` (actions sent)."""

    run_id: str
    status: str
    outcome: Optional[str]
    error: Optional[str]
    metrics: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    scenario: dict[str, Any] = field(default_factory=dict)


def _request(scenario: Union[str, Mapping[str, Any]], run_name: Optional[str], tags: Sequence[str]) -> dict:
    """A preset name, a run request (`{"preset": ...}` / `{"scenario": ...}`) or a scenario."""
    if isinstance(scenario, str):
        request: dict = {"preset": scenario}
    elif "preset" in scenario or "scenario" in scenario:
        request = dict(scenario)
    else:
        request = {"scenario": dict(scenario)}
    if run_name is not None:
        request["name"] = run_name
    if tags:
        request["tags"] = list(tags)
    return request


def _target(url: str) -> tuple[str, bool]:
    parsed = urlparse(url if "://" in url else f"http://{url}")
    if parsed.scheme not in ("http", "https"):
        raise ValueError(f"url: must be http:// or https://, not {url!r}")
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    return f"{parsed.hostname}:{port}", parsed.scheme == "https"


def _start_message(request: dict, name: str, version: str, action: str, action_timeout_s: Optional[float]):
    if action not in ACTION_KINDS:
        raise ValueError(f"action: must be one of {sorted(ACTION_KINDS)}, not {action!r}")
    return pb.ControlRequest(start=pb.Start(
        request_json=json.dumps(request),
        controller_name=name,
        controller_version=version,
        action=ACTION_KINDS[action],
        action_timeout_s=action_timeout_s or 0.0,
    ))


def _status_name(status: int) -> str:
    return rovlab_pb2.RunStatus.Name(status).removeprefix("RUN_STATUS_").lower()


def _outcome_name(outcome: int) -> Optional[str]:
    if outcome == 0:
        return None
    return rovlab_pb2.RunOutcome.Name(outcome).removeprefix("RUN_OUTCOME_").lower()


def _finished(message, steps: int, scenario: dict) -> ExternalRun:
    return ExternalRun(
        run_id=message.run_id,
        status=_status_name(message.status),
        outcome=_outcome_name(message.outcome),
        error=message.error or None,
        metrics=json.loads(message.metrics_json or "{}"),
        steps=steps,
        scenario=scenario,
    )


def _action_message(action) -> Any:
    """The controller's answer as an Action; TypeError/ValueError if it is not numbers."""
    if isinstance(action, (str, bytes)):
        raise TypeError(f"the controller returned {type(action).__name__} {action!r:.60}, not a sequence of numbers")
    return pb.ControlRequest(action=pb.Action(values=action))


class _Stream:
    """One `Cosim.Control` call on an asyncio channel: start, then observation/action pairs."""

    def __init__(self, url: str, token: Optional[str]):
        target, tls = _target(url)
        options = [("grpc.max_receive_message_length", 64 * 1024 * 1024)]
        self.channel = (grpc.aio.secure_channel(target, grpc.ssl_channel_credentials(), options=options)
                        if tls else grpc.aio.insecure_channel(target, options=options))
        metadata = [("authorization", f"Bearer {token}")] if token else None
        self.call = pb_grpc.CosimStub(self.channel).Control(metadata=metadata)
        self.started = None

    async def open(self, start) -> None:
        try:
            await self.call.write(start)
            message = await self.call.read()
        except grpc.RpcError as error:
            raise _rpc_error(error) from None
        if message is grpc.aio.EOF:
            raise RovlabExternalError(await self._status_text())
        if message.WhichOneof("message") != "started":
            raise RovlabExternalError("the server did not start the run")
        self.started = message.started
        _check_layout(message.started.observation_names)

    async def _status_text(self) -> str:
        code = await self.call.code()
        return f"{code.name}: {await self.call.details()}"

    async def read(self):
        """The next observation (an `Observation`) or the `Finished` message."""
        try:
            message = await self.call.read()
        except grpc.RpcError as error:
            raise _rpc_error(error) from None
        if message is grpc.aio.EOF:
            raise RovlabExternalError(f"the stream ended without a result ({await self._status_text()})")
        if message.WhichOneof("message") == "observation":
            return Observation(list(message.observation.values))
        return message.finished

    async def write(self, request) -> None:
        """Sends a message; if the server has ended the call already (it failed the run: a late
        action), the next `read` returns its `Finished` instead."""
        try:
            await self.call.write(request)
        except (grpc.RpcError, asyncio.InvalidStateError):
            pass

    async def close(self) -> None:
        try:
            await self.call.done_writing()
        except (grpc.RpcError, asyncio.InvalidStateError):
            pass
        self.call.cancel()
        await self.channel.close()


def _rpc_error(error: grpc.RpcError) -> RovlabExternalError:
    field = None
    for key, value in (error.trailing_metadata() or ()):
        if key == "rovlab-field":
            field = value
    return RovlabExternalError(error.details() or "", error.code().name, field)


async def _run(url: str, token: Optional[str], start, controller: Callable) -> ExternalRun:
    stream = _Stream(url, token)
    await stream.open(start)
    scenario = json.loads(stream.started.scenario_json)
    steps = 0
    try:
        while True:
            item = await stream.read()
            if not isinstance(item, Observation):
                return _finished(item, steps, scenario)
            try:
                request = _action_message(controller(item))
            except BaseException as error:
                reason = f"{type(error).__name__}: {error}"
                await stream.write(pb.ControlRequest(fail=pb.Fail(reason=reason)))
                finished = await stream.read()
                if isinstance(finished, Observation):
                    raise RovlabExternalError("the server went on after a Fail") from error
                error.rovlab_run = _finished(finished, steps, scenario)
                raise
            await stream.write(request)
            steps += 1
    finally:
        await stream.close()


_LOOP: Optional[asyncio.AbstractEventLoop] = None
_LOOP_LOCK = threading.Lock()


def _loop() -> asyncio.AbstractEventLoop:
    """The package's one event loop, on a daemon thread: grpc.aio binds to the first loop it
    runs on, and callers may be inside an event loop of their own (Jupyter)."""
    global _LOOP
    with _LOOP_LOCK:
        if _LOOP is None:
            loop = asyncio.new_event_loop()
            threading.Thread(target=loop.run_forever, name="rovlab-external", daemon=True).start()
            _LOOP = loop
        return _LOOP


def _wait(coroutine):
    """Runs a coroutine on the package's loop and waits for its result."""
    return asyncio.run_coroutine_threadsafe(coroutine, _loop()).result()


def run_external(
    scenario: Union[str, Mapping[str, Any]],
    controller: Callable[[Observation], Sequence[float]],
    *,
    url: str = "http://127.0.0.1:8080",
    token: Optional[str] = None,
    name: Optional[str] = None,
    version: Optional[str] = None,
    action: str = "force",
    action_timeout_s: Optional[float] = None,
    run_name: Optional[str] = None,
    tags: Sequence[str] = (),
) -> ExternalRun:
    """Runs `scenario` on the server with `controller(observation) -> action` as its controller.

    `scenario`: a preset name (`"paper"`), a run request (`{"preset": "paper", "overrides": ...}`)
    or a whole scenario; its controller is replaced by this one (`{"preset": "paper", "vehicle":
    "bluerov2_heavy"}` runs it on the Heavy: 46-value observations, 8 thrusts). `action`: `"force"`
    (τ_η,d = [X Y Z N], inertial frame, through eqs. (21)-(22) and the vehicle's allocation),
    `"thrust"` (N per thruster) or `"voltage"` (V per thruster). `name` (default: the callable's `name` attribute or `__name__`) labels the
    run in tables; `version` (default: its `version` attribute) is stored with it.

    Returns how the run ended (a refused action, NaN or a wrong length, ends it `failed` with the
    reason). An exception in the controller fails the run with its text and is re-raised, with
    the stored run as its `rovlab_run` attribute.
    """
    name = name or getattr(controller, "name", None) or getattr(controller, "__name__", "external")
    version = version if version is not None else str(getattr(controller, "version", ""))
    start = _start_message(_request(scenario, run_name, tags), name, version, action, action_timeout_s)
    return _wait(_run(url, token, start, controller))

