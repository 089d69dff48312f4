"""A Gymnasium environment on the rovlab server: the paper's vehicle and payload, stepped over the
same `Cosim.Control` stream as `rovlab.run_external` (needs `pip install "rovlab[gym]"`).

    from rovlab.env import RovlabEnv
    env = RovlabEnv("paper", url="http://127.0.0.1:8080")
    observation, info = env.reset(seed=1)
    observation, reward, terminated, truncated, info = env.step(env.action_space.sample())

Every episode is one run, stored like any other (its id is `env.run_id`, and `reset`'s
`info["run_id"]`).

Observation: the 42 floats of `rovlab.Observation` (`env.observation_names`): time, pose, body
velocity, reference and its two rates, tracking error, its rate and integral, payloads held, the
thrust of the previous step. Action: 4 floats of the declared kind (`force`: τ_η,d of eq. (21),
`thrust`: N per thruster, `voltage`: V per thruster), in `[-action_bound, action_bound]`.

Reward of a step (to the observation it returns), a weighted sum of penalties (`RewardWeights`):

    r = −( position · (e_x² + e_y² + e_z²) + yaw · e_ψ² + thrust_rate · Σᵢ (Δfᵢ / Δt)² )

with e = η̃ the tracking error (m, rad) of eq. (20a), Δfᵢ the change of thruster i's applied
thrust (N) between the two observations and Δt their time apart (s). `info` holds the three terms.

`terminated`: the run ended before its duration (the scenario's stability rules stopped it, or it
failed); `truncated`: it reached its duration. `reset(seed=s)` sets the scenario's `seed` (sensor
noise, current), so a seeded episode repeats exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Union

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as error:  # pragma: no cover - the optional extra
    raise ImportError('rovlab.env needs gymnasium: pip install "rovlab[gym]"') from error

from .external import (
    Observation,
    RovlabExternalError,
    _finished,
    _request,
    _start_message,
    _Stream,
    _wait,
)
from .v1 import cosim_pb2 as pb

#: Default action bound per kind: |τ| ≤ 1000 N (N·m), |f| ≤ 100 N, |V| ≤ 5 V (the Kaxan's limit).
DEFAULT_ACTION_BOUND = {"force": 1000.0, "thrust": 100.0, "voltage": 5.0}
OBSERVATION_LEN = 42


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward's penalties (see the module's doc)."""

    position: float = 1.0
    yaw: float = 1.0
    thrust_rate: float = 1e-6


class RovlabEnv(gym.Env):
    """`RovlabEnv(scenario="paper", *, url, token, action="force", action_bound=None,
    reward=RewardWeights(), name="RovlabEnv", version="", action_timeout_s=None)`."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Union[str, Mapping[str, Any]] = "paper",
        *,
        url: str = "http://127.0.0.1:8080",
        token: Optional[str] = None,
        action: str = "force",
        action_bound: Optional[float] = None,
        reward: RewardWeights = RewardWeights(),
        name: str = "RovlabEnv",
        version: str = "",
        action_timeout_s: Optional[float] = None,
    ):
        if action not in DEFAULT_ACTION_BOUND:
            raise ValueError(f"action: must be one of {sorted(DEFAULT_ACTION_BOUND)}, not {action!r}")
        bound = float(action_bound if action_bound is not None else DEFAULT_ACTION_BOUND[action])
        self.scenario = scenario
        self.url, self.token = url, token
        self.action_kind, self.weights = action, reward
        self.name, self.version, self.action_timeout_s = name, version, action_timeout_s
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBSERVATION_LEN,), dtype=np.float64)
        self.action_space = spaces.Box(-bound, bound, shape=(4,), dtype=np.float64)
        self.observation_names: list[str] = []
        self.run_id: Optional[str] = None
        self.last_run = None
        self._stream: Optional[_Stream] = None
        self._observation: Optional[Observation] = None
        self._duration_s = math.inf

    # Episodes

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        self._close_stream()
        request = _request(self.scenario, None, ())
        if seed is not None:
            overrides = dict(request.get("overrides") or {})
            overrides["seed"] = int(seed)
            request["overrides"] = overrides
        start = _start_message(request, self.name, self.version, self.action_kind, self.action_timeout_s)
        self._stream = _wait(_open(self.url, self.token, start))
        self.observation_names = list(Observation.names)
        self.run_id = self._stream.started.run_id
        scenario = json.loads(self._stream.started.scenario_json)
        self._duration_s = float(scenario["simulation"]["duration_s"])
        self._observation = _wait(self._stream.read())
        return self._array(self._observation), {"run_id": self.run_id, "time": self._observation.time}

    def step(self, action):
        if self._stream is None or self._observation is None:
            raise RuntimeError("call reset() before step(), and again once an episode has ended")
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        previous = self._observation
        _wait(self._stream.write(pb.ControlRequest(action=pb.Action(values=values.tolist()))))
        item = _wait(self._stream.read())
        if isinstance(item, Observation):
            self._observation = item
            reward, terms = self._reward(previous, item)
            info = {"time": item.time, **terms}
            return self._array(item), reward, False, False, info
        # The run ended: the last observation stands, and the episode is over.
        self.last_run = _finished(item, 0, {})
        self._close_stream()
        self._observation = None
        completed = self.last_run.status == "done" and previous.time >= self._duration_s - 1e-9
        info = {"time": previous.time, "status": self.last_run.status,
                "outcome": self.last_run.outcome, "error": self.last_run.error}
        return self._array(previous), 0.0, not completed, completed, info

    def close(self):
        self._close_stream()
        super().close()

    # Helpers

    def _reward(self, previous: Observation, current: Observation):
        e = current.error
        dt = current.time - previous.time
        rates = [(a - b) / dt for a, b in zip(current.thrust, previous.thrust)] if dt > 0 else [0.0] * 4
        terms = {
            "position_penalty": self.weights.position * (e[0] ** 2 + e[1] ** 2 + e[2] ** 2),
            "yaw_penalty": self.weights.yaw * e[3] ** 2,
            "thrust_rate_penalty": self.weights.thrust_rate * sum(r * r for r in rates),
        }
        return -sum(terms.values()), terms

    @staticmethod
    def _array(observation: Observation) -> np.ndarray:
        return np.asarray(observation.values, dtype=np.float64)

    def _close_stream(self):
        if self._stream is not None:
            stream, self._stream = self._stream, None
            try:
                _wait(_cancel(stream))
            except Exception:  # the stream may be gone already
                pass


async def _open(url: str, token: Optional[str], start) -> _Stream:
    stream = _Stream(url, token)
    await stream.open(start)
    return stream


async def _cancel(stream: _Stream) -> None:
    try:
        await stream.write(pb.ControlRequest(cancel=pb.Cancel()))
        await stream.read()
    except (RovlabExternalError, Exception):  # the stream may be gone already
        pass
    finally:
        await stream.close()
