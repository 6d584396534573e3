"""Run logs: the topics a run adds (``uavtrack replay`` and ``uavtrack fly`` outputs), written
and read here (names and schemas: :mod:`uavtrack.logformat.topics`; docs/log-format.md).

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from uavtrack.adapters import foxglove as fg
from uavtrack.adapters.mcaplog import McapLogWriter, ReadReport, read_messages_fast
from uavtrack.core.servo import ServoCommand
from uavtrack.logformat import topics as tp
from uavtrack.frames import so3_log
from uavtrack.model import FusedEstimate, PoseEstimate

if TYPE_CHECKING:
    from uavtrack.target_stage import TargetObservation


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
    every number is finite (the usual case), else through :func:`_clean`."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_plain).encode()
    except (ValueError, TypeError):
        return json.dumps(_clean(obj), separators=(",", ":")).encode()


class RunLogWriter:
    """Writes the run topics into an open :class:`McapLogWriter`."""

    def __init__(self, writer: McapLogWriter):
        self.w = writer

    def estimate(self, est: PoseEstimate) -> None:
        """A rig, odometry or fused estimate; a :class:`FusedEstimate`'s velocity and sources go
        into the state message's fields, its biases and velocity covariance into ``diag``."""
        src = est.source
        if est.valid:
            self.w.write_proto(tp.estimate_pose(src), fg.pose_in_frame(est.t_ns, "world", est.T_world_body), est.t_ns)
        velocity, sources, diag = None, [src], est.diag
        if isinstance(est, FusedEstimate):
            velocity, sources = est.velocity, list(est.sources)
            diag = {**est.diag, "velocity_cov": est.velocity_cov, "accel_bias": est.accel_bias,
                    "gyro_bias": est.gyro_bias}
        self._json(tp.estimate_state(src), {
            "timestamp_ns": est.t_ns, "source": src, "valid": bool(est.valid), "mode": est.mode,
            "covariance": np.asarray(est.cov, float).ravel(), "velocity": velocity,
            "sources": sources, "diag": diag,
        }, est.t_ns, tp.ESTIMATE_SCHEMA_NAME, tp.ESTIMATE_SCHEMA)

    def _json(self, topic: str, obj: Any, t_ns: int, schema_name: str, schema: dict[str, Any]) -> None:
        self.w.write_json(topic, None, t_ns, schema_name, schema, encoded=encode_json(obj))

    def target(self, obs: "TargetObservation") -> None:
        """The target stage's view of one onboard frame (``/estimate/target/*``)."""
        st = obs.state
        if st.usable:
            self.w.write_proto(tp.TARGET_POSE, fg.pose_in_frame(obs.t_ns, "world", st.T_world_pad()), obs.t_ns)
        rel = obs.T_cam_pad
        self._json(tp.TARGET_STATE, {
            "timestamp_ns": obs.t_ns, "status": st.status, "detected": obs.detected, "position": st.p_world,
            "velocity": st.v_world, "yaw": st.yaw, "yaw_rate": st.yaw_rate, "covariance": st.cov.ravel(),
            "since_detection_s": st.since_detection_s if np.isfinite(st.since_detection_s) else None,
            "markers": obs.n_markers, "rms_px": obs.rms_px,
            "t_cam_pad": None if rel is None else rel[:3, 3], "r_cam_pad": None if rel is None else so3_log(rel[:3, :3]),
            "cov_cam": None if obs.cov_cam is None else obs.cov_cam.ravel(), "gate": obs.gate,
        }, obs.t_ns, tp.TARGET_SCHEMA_NAME, tp.TARGET_SCHEMA)

    def command(self, cmd: ServoCommand) -> None:
        self._json(tp.CONTROL_COMMAND, {
            "timestamp_ns": cmd.t_ns, "state": cmd.state, "velocity": cmd.v_world, "yaw_rate": cmd.yaw_rate,
            "error": cmd.error, "request": cmd.request, "disturbance": cmd.disturbance,
            "acceleration": cmd.a_world}, cmd.t_ns, tp.COMMAND_SCHEMA_NAME, tp.COMMAND_SCHEMA)

    def timing(self, t_ns: int, stages: Mapping[str, float | None]) -> None:
        self._json(tp.TIMING, {"timestamp_ns": t_ns, **stages}, t_ns, tp.TIMING_SCHEMA_NAME, tp.TIMING_SCHEMA)

    def event(self, t_ns: int, kind: str, text: str) -> None:
        self.w.write_json(tp.EVENTS, {"timestamp_ns": int(t_ns), "kind": kind, "text": text}, int(t_ns),
                          tp.EVENT_SCHEMA_NAME, tp.EVENT_SCHEMA)

    def mavlink(self, t_ns: int, direction: str, data: bytes, msgs: list[Any]) -> None:
        self.w.write_raw(tp.mavlink_raw(direction), data, t_ns, tp.MAVLINK_ENCODING)
        for m in msgs:
            d = m.to_dict()
            d["direction"] = direction
            self._json(tp.mavlink_decoded(m.get_type()), d, t_ns, tp.MAVLINK_SCHEMA_NAME, tp.MAVLINK_JSON_SCHEMA)


# -- reading -------------------------------------------------------------------------------------------
PQ = tuple[float, float, float, float, float, float, float]  # x, y, z, qx, qy, qz, qw


@dataclass
class RunTopics:
    """What a run log holds, as read (the report turns it into tracks and metrics).

    ``truth``: (t_ns, pose) in file order; ``truth_state``: t_ns -> (vz, phase); ``poses``:
    source -> t_ns -> pose; ``states``: source -> [(t_ns, valid, covariance 36 floats or None)];
    ``timing``: stage -> values [ms]; ``events``: (t_ns, kind, text). Poses are PQ tuples."""

    truth: list[tuple[int, PQ]] = field(default_factory=list)
    truth_state: dict[int, tuple[float, str]] = field(default_factory=dict)
    truth_air: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # t_ns -> air velocity (world)
    poses: dict[str, dict[int, PQ]] = field(default_factory=lambda: {s: {} for s in tp.ESTIMATE_SOURCES})
    states: dict[str, list[tuple[int, bool, list | None]]] = field(
        default_factory=lambda: {s: [] for s in tp.ESTIMATE_SOURCES})
    timing: dict[str, list[float]] = field(default_factory=dict)
    events: list[tuple[int, str, str]] = field(default_factory=list)
    truth_target: dict[int, PQ] = field(default_factory=dict)  # t_ns -> the board's true pose
    target: dict[int, PQ] = field(default_factory=dict)  # t_ns -> the target filter's board pose
    target_state: list[dict] = field(default_factory=list)  # /estimate/target/state records
    # the rig tracker's extrinsic updates (replay --refine-extrinsics): (t_ns, the rig state's diag
    # "extrinsics": {"frames": n, camera: {"correction": (6,), "sigma": (6,)}})
    extrinsics: list[tuple[int, dict]] = field(default_factory=list)


def _pq(m: PoseInFrame) -> PQ:
    p, o = m.pose.position, m.pose.orientation
    return (p.x, p.y, p.z, o.x, o.y, o.z, o.w)


def read_run_topics(path: str | Path, report: ReadReport) -> RunTopics:
    """Read the truth and run topics of a run log (images are skipped: they are in chunks of their
    own). A damaged log gives what was read before the damage (``report`` says so)."""
    out = RunTopics()
    wanted = {tp.TRUTH_POSE, tp.TRUTH_STATE, tp.TIMING, tp.EVENTS, tp.TRUTH_TARGET_POSE, tp.TARGET_POSE,
              tp.TARGET_STATE} | {
        f(s) for s in tp.ESTIMATE_SOURCES for f in (tp.estimate_pose, tp.estimate_state)}
    for m in read_messages_fast(path, wanted, report):
        t = m.log_time_ns
        if m.topic == tp.TRUTH_POSE:
            out.truth.append((t, _pq(PoseInFrame.FromString(m.data))))
        elif m.topic == tp.TRUTH_STATE:
            j = json.loads(m.data)
            out.truth_state[t] = (j["velocity"][2], j.get("phase", ""))
            air = j.get("air_velocity")
            if isinstance(air, list) and len(air) == 3:
                out.truth_air[t] = (float(air[0]), float(air[1]), float(air[2]))
        elif m.topic == tp.TRUTH_TARGET_POSE:
            out.truth_target[t] = _pq(PoseInFrame.FromString(m.data))
        elif m.topic == tp.TARGET_POSE:
            out.target[t] = _pq(PoseInFrame.FromString(m.data))
        elif m.topic == tp.TARGET_STATE:
            out.target_state.append(json.loads(m.data))
        elif m.topic == tp.TIMING:
            for k, v in json.loads(m.data).items():
                if k != "timestamp_ns" and isinstance(v, (int, float)):
                    out.timing.setdefault(k, []).append(float(v))
        elif m.topic == tp.EVENTS:
            j = json.loads(m.data)
            out.events.append((t, j.get("kind", ""), j.get("text", "")))
        else:
            parts = tp.estimate_topic_parts(m.topic)
            if parts is None:
                continue
            src, kind = parts
            if kind == "pose":
                out.poses[src][t] = _pq(PoseInFrame.FromString(m.data))
            else:
                j = json.loads(m.data)
                out.states[src].append((t, bool(j.get("valid")), j.get("covariance")))
                ext = (j.get("diag") or {}).get("extrinsics") if src == "rig" else None
                if isinstance(ext, dict):
                    out.extrinsics.append((t, ext))
    return out
