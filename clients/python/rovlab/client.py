"""A small typed client of the rovlab service over gRPC (REST and gRPC share the server's port).

Tables, traces and metric columns come as Arrow IPC from the server (`Export*` calls) and are
returned as pandas DataFrames, with the server's float64 values unchanged.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Iterator, Mapping, Optional, Sequence, Union
from urllib.parse import urlparse

import grpc
import pandas as pd
import pyarrow as pa

from .v1 import rovlab_pb2 as pb
from .v1 import rovlab_pb2_grpc as pb_grpc

TERMINAL = ("done", "failed", "cancelled")


def _status_name(status: int) -> str:
    return pb.RunStatus.Name(status).removeprefix("RUN_STATUS_").lower()


def _outcome_name(outcome: int) -> Optional[str]:
    if outcome == pb.RUN_OUTCOME_UNSPECIFIED:
        return None
    return pb.RunOutcome.Name(outcome).removeprefix("RUN_OUTCOME_").lower()


@dataclass(frozen=True)
class Progress:
    """One event of a run being watched."""

    run_id: str
    status: str
    outcome: Optional[str]
    progress: float
    sim_time_s: float
    duration_s: float

    @property
    def ended(self) -> bool:
        return self.status in TERMINAL


@dataclass(frozen=True)
class Submitted:
    """An experiment as submitted: its id and its runs' ids, in order."""

    id: str
    run_ids: list[str]


class RovlabError(Exception):
    """A call the server refused: `code` (gRPC status name), `field` it names (if any), `detail`."""

    def __init__(self, code: str, detail: str, field: Optional[str] = None):
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.field = field


def _call(function, request, **kwargs):
    try:
        return function(request, **kwargs)
    except grpc.RpcError as error:
        raise _error(error) from None


def _error(error: grpc.RpcError) -> RovlabError:
    field = None
    for key, value in error.trailing_metadata() or ():
        if key == "rovlab-field":
            field = value
    return RovlabError(error.code().name, error.details() or "", field)


def _read_arrow(data: bytes) -> pa.Table:
    return pa.ipc.open_stream(pa.BufferReader(data)).read_all()


def _json_text(value: Union[None, str, Mapping[str, Any], Sequence[Any]]) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    return json.dumps(value)


class Client:
    """`Client("http://127.0.0.1:8080", token=None)`; `https://` speaks TLS with the system roots.

    A token is sent as `Authorization: Bearer <token>` with every call.
    """

    def __init__(self, url: str = "http://127.0.0.1:8080", token: Optional[str] = None, *, timeout: float = 60.0):
        parsed = urlparse(url if "://" in url else f"http://{url}")
        if parsed.scheme not in ("http", "https"):
            raise ValueError(f"url: must be http:// or https://, not {url!r}")
        port = parsed.port or (443 if parsed.scheme == "https" else 80)
        target = f"{parsed.hostname}:{port}"
        options = [("grpc.max_receive_message_length", 256 * 1024 * 1024)]
        if parsed.scheme == "https":
            self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(), options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.ExperimentsStub(self._channel)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self.timeout = timeout

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _unary(self, name: str, request, timeout: Optional[float] = None):
        return _call(getattr(self._stub, name), request, metadata=self._metadata, timeout=timeout or self.timeout)

    # Submitting

    def submit(
        self,
        scenario: Union[None, str, Mapping[str, Any]] = None,
        *,
        preset: Optional[str] = None,
        controller: str = "",
        variant: str = "",
        overrides: Union[None, str, Mapping[str, Any]] = None,
        name: str = "",
        tags: Sequence[str] = (),
        vehicle: str = "",
    ) -> str:
        """Queues one run, from a whole `scenario` (a dict or its JSON) or a `preset` with a
        `controller` (and a `vehicle`: "kaxan", the default, or "bluerov2_heavy"); `overrides` is a
        JSON merge patch. Returns the run id."""
        if (scenario is None) == (preset is None):
            raise ValueError("give a scenario or a preset (not both)")
        request = pb.SubmitRunRequest(
            scenario_json=_json_text(scenario),
            preset=preset or "",
            controller=controller,
            variant=variant,
            overrides_json=_json_text(overrides),
            name=name,
            tags=list(tags),
            vehicle=vehicle,
        )
        return self._unary("SubmitRun", request).id

    def submit_experiment(
        self,
        *,
        preset: str = "",
        controller: str = "",
        variant: str = "",
        base: Union[None, str, Mapping[str, Any]] = None,
        runs: Union[None, str, Sequence[Any]] = None,
        sweep: Union[None, str, Mapping[str, Any]] = None,
        monte_carlo: Union[None, str, Mapping[str, Any]] = None,
        name: str = "",
        tags: Sequence[str] = (),
        idempotency_key: str = "",
        vehicle: str = "",
    ) -> Submitted:
        """Queues a batch: a preset suite, or a base with per-run `runs` patches or a `sweep`;
        `monte_carlo` ({"runs": N, "seed": S, "vary": [...]}) makes N samples of every column;
        `vehicle` runs a preset on "bluerov2_heavy" instead of the Kaxan."""
        request = pb.SubmitExperimentRequest(
            preset=preset,
            controller=controller,
            variant=variant,
            base_scenario_json=_json_text(base),
            runs_json=_json_text(runs),
            sweep_json=_json_text(sweep),
            monte_carlo_json=_json_text(monte_carlo),
            name=name,
            tags=list(tags),
            idempotency_key=idempotency_key,
            vehicle=vehicle,
        )
        submitted = self._unary("SubmitExperiment", request)
        return Submitted(id=submitted.id, run_ids=list(submitted.run_ids))

    def paper(self, variant: str = "", name: str = "") -> Submitted:
        """Queues Table 1's suite (PID, MF-HOSMC, MF-HOSMC-AW, MPC, AMPC)."""
        return self.submit_experiment(preset="paper", variant=variant, name=name)

    # Following

    def watch(self, run_id: str, timeout: Optional[float] = None) -> Iterator[Progress]:
        """Progress events of a run until it ends (the last one has a terminal status)."""
        stream = self._stub.WatchRun(pb.WatchRunRequest(id=run_id), metadata=self._metadata, timeout=timeout)
        try:
            for event in stream:
                yield Progress(
                    run_id=event.id or run_id,
                    status=_status_name(event.status),
                    outcome=_outcome_name(event.outcome),
                    progress=event.progress,
                    sim_time_s=event.sim_time_s,
                    duration_s=event.duration_s,
                )
        except grpc.RpcError as error:
            raise _error(error) from None

    def wait(self, run_ids: Union[str, Sequence[str]], timeout: Optional[float] = None) -> list[Progress]:
        """Watches each run until it ends; returns each run's last event."""
        ids = [run_ids] if isinstance(run_ids, str) else list(run_ids)
        last = []
        for run_id in ids:
            event = None
            for event in self.watch(run_id, timeout=timeout):
                pass
            if event is None or not event.ended:
                raise RovlabError("UNAVAILABLE", f"the watch of {run_id} ended before the run did")
            last.append(event)
        return last

    def wait_experiment(self, experiment_id: str, timeout: Optional[float] = None) -> list[Progress]:
        """Waits for every run of an experiment; returns each run's last event."""
        experiment = self._unary("GetExperiment", pb.GetExperimentRequest(id=experiment_id))
        return self.wait([run.id for run in experiment.runs], timeout=timeout)

    # Reading

    def run(self, run_id: str) -> dict[str, Any]:
        """A run as a dict (status and outcome by name, the scenario parsed)."""
        run = self._unary("GetRun", pb.GetRunRequest(id=run_id))
        return {
            "id": run.id,
            "status": _status_name(run.status),
            "outcome": _outcome_name(run.outcome),
            "name": run.name,
            "tags": list(run.tags),
            "controller": run.controller,
            "label": run.label,
            "experiment_id": run.experiment_id or None,
            "scenario": json.loads(run.scenario_json) if run.scenario_json else None,
            "progress": run.progress,
            "error": run.error or None,
        }

    def table(self, experiment_id: str, units: str = "si") -> pd.DataFrame:
        """Table 1 of an experiment: one row per metric (indexed by metric key, with its `label`),
        one column per run headed by its column label; NaN where a run has no such metric.
        A Monte Carlo experiment's rows are indexed by (metric, stat), one column per column of
        samples. `attrs` holds `status` (complete/incomplete), `units` and `run_ids`."""
        data = self._unary(
            "ExportComparison", pb.GetComparisonRequest(experiment_id=experiment_id, units=units)
        )
        table = _read_arrow(data.arrow_ipc)
        index = ["metric", "stat"] if "stat" in table.schema.names else "metric"
        frame = table.to_pandas().set_index(index)
        meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        labels = {
            field.name: (field.metadata or {}).get(b"label", field.name.encode()).decode()
            for field in table.schema
        }
        frame.attrs["run_ids"] = json.loads(meta.get("run_ids", "[]"))
        frame.attrs["status"] = meta.get("status")
        frame.attrs["units"] = meta.get("units", units)
        return frame.rename(columns=labels)

    def trace(
        self,
        run_id: str,
        channels: Optional[Sequence[str]] = None,
        *,
        from_s: Optional[float] = None,
        to_s: Optional[float] = None,
        max_points: int = 0,
    ) -> pd.DataFrame:
        """A run's stored trace, one column per channel, indexed by `t` (s)."""
        wanted = list(channels or [])
        if wanted and "t" not in wanted:
            wanted = ["t"] + wanted
        request = pb.GetTraceRequest(id=run_id, channels=wanted, max_points=max_points)
        if from_s is not None:
            request.from_s = from_s
        if to_s is not None:
            request.to_s = to_s
        table = _read_arrow(self._unary("ExportTrace", request).arrow_ipc)
        return table.to_pandas().set_index("t")

    def metrics(
        self, experiment_id: str, names: Optional[Sequence[str]] = None, units: str = "si"
    ) -> pd.DataFrame:
        """The metrics of every run of an experiment, one row per run (indexed by run id) with its
        label, controller, status, tags, `seed` (uint64) and parameters when present: a sweep
        point's and a Monte Carlo sample's drawn values, one column per JSON pointer."""
        request = pb.GetMetricColumnsRequest(experiment_id=experiment_id, names=list(names or []), units=units)
        table = _read_arrow(self._unary("ExportMetricColumns", request).arrow_ipc)
        return table.to_pandas().set_index("id")
