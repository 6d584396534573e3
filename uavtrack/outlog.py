"""Topics a run adds to a log (``uavtrack fly`` and ``uavtrack replay`` outputs; docs/log-format.md).

- ``/estimate/<source>/pose``  foxglove.PoseInFrame (frame ``world``), ``source`` in rig, odometry, fused
- ``/estimate/<source>/state`` JSON ``uavtrack.EstimateState``: validity, mode, 6x6 covariance over
  [dtheta, dp] (world axes), velocity when the source has one, which inputs contributed, diagnostics
- ``/control/command``         JSON ``uavtrack.ControlCommand``: PBVS state, world velocity setpoint, yaw rate, error
- ``/timing``                  JSON ``uavtrack.StageTiming``: per frame set, milliseconds per stage
- ``/events``                  JSON ``uavtrack.Event``: controller transitions, autopilot STATUSTEXT, failsafes
- ``/mavlink/in``, ``/mavlink/out``  raw MAVLink 2 packets (message encoding ``mavlink2``, no schema)
- ``/mavlink/<TYPE>``          JSON, every decoded message of that type with its direction, for plots
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from uavtrack.adapters import foxglove as fg
from uavtrack.adapters.mcaplog import McapLogWriter
from uavtrack.core.servo import ServoCommand
from uavtrack.model import PoseEstimate

ESTIMATE_SCHEMA = {
    "type": "object", "title": "uavtrack.EstimateState",
    "description": "A pose estimate's validity, covariance (6x6 row-major over [dtheta, dp], world axes, rad and m) "
                   "and diagnostics.",
    "properties": {
        "timestamp_ns": {"type": "integer"}, "source": {"type": "string"}, "valid": {"type": "boolean"},
        "mode": {"type": "string"}, "covariance": {"type": "array", "items": {"type": "number"}},
        "velocity": {"type": ["array", "null"], "items": {"type": "number"}},
        "sources": {"type": "array", "items": {"type": "string"}}, "diag": {"type": "object"},
    },
}
COMMAND_SCHEMA = {
    "type": "object", "title": "uavtrack.ControlCommand",
    "description": "PBVS controller output: state, world-frame velocity setpoint [m/s], yaw rate about world z [rad/s], "
                   "task error (x, y, z [m], yaw [rad]).",
    "properties": {
        "timestamp_ns": {"type": "integer"}, "state": {"type": "string"},
        "velocity": {"type": "array", "items": {"type": "number"}}, "yaw_rate": {"type": "number"},
        "error": {"type": "array", "items": {"type": ["number", "null"]}}, "request": {"type": ["string", "null"]},
    },
}
TIMING_SCHEMA = {"type": "object", "title": "uavtrack.StageTiming",
                 "description": "Milliseconds per pipeline stage for one frame set; latency_ms from image stamp to setpoint.",
                 "additionalProperties": {"type": ["number", "integer", "null"]}}
EVENT_SCHEMA = {"type": "object", "title": "uavtrack.Event",
                "properties": {"timestamp_ns": {"type": "integer"}, "kind": {"type": "string"}, "text": {"type": "string"}}}
MAVLINK_JSON_SCHEMA = {"type": "object", "title": "uavtrack.MavlinkMessage",
                       "description": "A decoded MAVLink message (pymavlink to_dict) with its direction (in/out)."}


def _clean(x: Any) -> Any:
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return _clean(x.item())
    if isinstance(x, np.ndarray):
        if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
            return [_clean(v) for v in x.tolist()]
        return x.tolist()  # plain Python numbers, nested as the array is
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (bytes, bytearray)):
        return x.decode(errors="replace").rstrip("\x00")
    return x


def _plain(x: Any) -> Any:
    """json.dumps' ``default``: numpy arrays and scalars, bytes (as :func:`_clean` has them)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (bytes, bytearray)):
        return x.decode(errors="replace").rstrip("\x00")
    raise TypeError(type(x).__name__)


def encode_json(obj: Any) -> bytes:
    """Compact JSON of a run-topic object, non-finite numbers as null: the C encoder directly when
    every number is finite (the usual case, ~3x faster), else through :func:`_clean`."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_plain).encode()
    except (ValueError, TypeError):
        return json.dumps(_clean(obj), separators=(",", ":")).encode()


class RunLogWriter:
    """Writes the run topics into an open :class:`McapLogWriter`."""

    def __init__(self, writer: McapLogWriter):
        self.w = writer

    def estimate(self, est: PoseEstimate, velocity: np.ndarray | None = None, sources: list[str] | None = None) -> None:
        src = est.source
        if est.valid:
            self.w.write_proto(f"/estimate/{src}/pose", fg.pose_in_frame(est.t_ns, "world", est.T_world_body), est.t_ns)
        self._json(f"/estimate/{src}/state", {
            "timestamp_ns": est.t_ns, "source": src, "valid": bool(est.valid), "mode": est.mode,
            "covariance": np.asarray(est.cov, float).ravel(), "velocity": velocity,
            "sources": sources or [src], "diag": est.diag,
        }, est.t_ns, "uavtrack.EstimateState", ESTIMATE_SCHEMA)

    def _json(self, topic: str, obj: Any, t_ns: int, schema_name: str, schema: dict[str, Any]) -> None:
        self.w.write_json(topic, None, t_ns, schema_name, schema, encoded=encode_json(obj))

    def command(self, cmd: ServoCommand) -> None:
        self._json("/control/command", {
            "timestamp_ns": cmd.t_ns, "state": cmd.state, "velocity": cmd.v_world, "yaw_rate": cmd.yaw_rate,
            "error": cmd.error, "request": cmd.request}, cmd.t_ns, "uavtrack.ControlCommand", COMMAND_SCHEMA)

    def timing(self, t_ns: int, stages: dict[str, float | None]) -> None:
        self._json("/timing", {"timestamp_ns": t_ns, **stages}, t_ns, "uavtrack.StageTiming", TIMING_SCHEMA)

    def event(self, t_ns: int, kind: str, text: str) -> None:
        self.w.write_json("/events", {"timestamp_ns": int(t_ns), "kind": kind, "text": text}, int(t_ns),
                          "uavtrack.Event", EVENT_SCHEMA)

    def mavlink(self, t_ns: int, direction: str, data: bytes, msgs: list[Any]) -> None:
        self.w.write_raw(f"/mavlink/{direction}", data, t_ns, "mavlink2")
        for m in msgs:
            d = m.to_dict()
            d["direction"] = direction
            self._json(f"/mavlink/{m.get_type()}", d, t_ns, "uavtrack.MavlinkMessage", MAVLINK_JSON_SCHEMA)
