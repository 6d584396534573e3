"""Recordings: the writer the simulator uses and the readers the pipeline, tests and benchmarks use.

A recording holds measurements (camera images, calibration, static transforms, IMU) and, apart,
truth (``/truth/*`` and the body's ``/tf``) for evaluation; the rig file and the scenario are
attached. Topic names and schemas: :mod:`uavtrack.logformat.topics`. Truth is kept apart from
measurements: the pipeline stages take :class:`ImageMsg` and :class:`ImuSample` and never see
:class:`Truth`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator, Mapping

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import NDArray

from uavtrack.adapters import foxglove as fg
from uavtrack.adapters.mcaplog import LogMessage, McapLogWriter, ReadReport, read_attachments, read_messages
from uavtrack.errors import LogError
from uavtrack.logformat import topics as tp
from uavtrack.rig import Rig, rig_from_text

if TYPE_CHECKING:
    from google.protobuf.message import Message

    from uavtrack.core.camera import CameraModel
    from uavtrack.framesets import FrameSet


# -- writing -----------------------------------------------------------------------------------------
class RecordingWriter:
    """Writes the recording topics into an open :class:`McapLogWriter` (times in ns)."""

    def __init__(self, writer: McapLogWriter):
        self.w = writer

    def header(self, rig: Rig, scenario_text: str, meta: Mapping[str, str]) -> None:
        """The attached rig and scenario and the ``uavtrack`` metadata record."""
        self.w.attach(tp.RIG_ATTACHMENT, rig.text.encode(), "application/toml")
        self.w.attach(tp.SCENARIO_ATTACHMENT, scenario_text.encode(), "application/toml")
        self.w.metadata(tp.META, dict(meta))

    def static_tf(self, rig: Rig, t_ns: int) -> None:
        """Static transforms (world -> each external camera, body -> onboard camera), repeated
        every second so a viewer that seeks still has them."""
        for cam in rig.cameras:
            self.w.write_proto(tp.TF, fg.frame_transform(t_ns, "world", cam.name, cam.T_parent_cam), t_ns)
        self.w.write_proto(tp.TF, fg.frame_transform(t_ns, "body", rig.onboard.name, rig.onboard.T_parent_cam), t_ns)

    def body_tf(self, t_ns: int, T_world_body: NDArray) -> None:
        """The body's true pose as a transform (truth, for viewers)."""
        self.w.write_proto(tp.TF, fg.frame_transform(t_ns, "world", "body", T_world_body), t_ns)

    def imu(self, t_ns: int, gyro: NDArray, accel: NDArray) -> None:
        """One IMU sample, body FLU: gyro (3,) rad/s, specific force (3,) m/s^2."""
        self.w.write_json(tp.IMU, None, int(t_ns), tp.IMU_SCHEMA_NAME, tp.IMU_SCHEMA, encode_imu(t_ns, gyro, accel))

    def truth_pose(self, t_ns: int, T_world_body: NDArray) -> None:
        self.w.write_proto(tp.TRUTH_POSE, fg.pose_in_frame(int(t_ns), "world", T_world_body), int(t_ns))

    def truth_target(self, t_ns: int, T_world_pad: NDArray) -> None:
        """The landing board's true pose (a car's roof: sim/car.py)."""
        self.w.write_proto(tp.TRUTH_TARGET_POSE, fg.pose_in_frame(int(t_ns), "world", T_world_pad), int(t_ns))

    def truth_state(self, t_ns: int, v_world: NDArray, a_world: NDArray, w_body: NDArray, phase: str,
                    air_world: NDArray | None = None) -> None:
        """``air_world``: the air's velocity at the vehicle [m/s, world] in a closed loop with weather."""
        rec = {"timestamp_ns": int(t_ns), "velocity": np.asarray(v_world, float).tolist(),
               "acceleration": np.asarray(a_world, float).tolist(),
               "angular_velocity_body": np.asarray(w_body, float).tolist(), "phase": phase}
        if air_world is not None:
            rec["air_velocity"] = np.asarray(air_world, float).tolist()
        self.w.write_json(tp.TRUTH_STATE, rec, int(t_ns), tp.TRUTH_STATE_SCHEMA_NAME, tp.TRUTH_STATE_SCHEMA)

    def image(self, camera: str, t_ns: int, jpeg: bytes) -> None:
        self.w.write_proto(tp.cam_image(camera), fg.compressed_image(t_ns, camera, jpeg), t_ns)

    def calibration(self, camera: str, t_ns: int, model: "CameraModel") -> None:
        self.w.write_proto(tp.cam_calibration(camera), fg.camera_calibration(t_ns, camera, model), t_ns)

    def marker_truth(self, camera: str, t_ns: int, markers: Iterable[tuple[str, float, bool]]) -> None:
        """(name, visible fraction, fully in frame) per marker of one external image."""
        self.w.write_json(tp.truth_markers(camera), {
            "timestamp_ns": int(t_ns), "camera": camera,
            "markers": [{"name": n, "visible_fraction": v, "in_frame": f} for n, v, f in markers]},
            int(t_ns), tp.MARKERS_SCHEMA_NAME, tp.MARKERS_SCHEMA)


def encode_imu(t_ns: int, gyro: NDArray, accel: NDArray) -> bytes:
    """The ``/imu`` JSON of one sample (body FLU: gyro (3,) rad/s, specific force (3,) m/s^2)."""
    return json.dumps({"timestamp_ns": int(t_ns), "frame_id": "body",
                       "angular_velocity": dict(zip("xyz", map(float, gyro))),
                       "linear_acceleration": dict(zip("xyz", map(float, accel)))}, separators=(",", ":")).encode()


_FDS: dict[str, bytes] = {}


def proto_message(topic: str, msg: "Message", log_time_ns: int) -> LogMessage:
    """A protobuf message as a :class:`LogMessage` with its schema (as a reader would have given it),
    for a stream converted from another format."""
    from mcap_protobuf.schema import build_file_descriptor_set

    name = msg.DESCRIPTOR.full_name
    if name not in _FDS:
        _FDS[name] = build_file_descriptor_set(type(msg)).SerializeToString()
    return LogMessage(topic, name, "protobuf", int(log_time_ns), msg.SerializeToString(), "protobuf", _FDS[name])


# -- reading -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImageMsg:
    camera: str
    t_ns: int
    jpeg: bytes


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample: body FLU angular velocity (3,) [rad/s] and specific force (3,) [m/s^2]."""

    t_ns: int
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64]


@dataclass
class Truth:
    """Truth track: t_ns (N,), T_world_body (N, 4, 4), velocity (N, 3), phase labels (N,)."""

    t_ns: NDArray[np.int64]
    T_world_body: NDArray[np.float64]
    velocity: NDArray[np.float64]
    phase: list[str] = field(default_factory=list)

    def index_at(self, t_ns: int) -> int:
        """Index of the truth sample nearest to t_ns."""
        i = int(np.searchsorted(self.t_ns, t_ns))
        if i >= len(self.t_ns):
            return len(self.t_ns) - 1
        if i > 0 and abs(self.t_ns[i - 1] - t_ns) <= abs(self.t_ns[i] - t_ns):
            return i - 1
        return i

    def position_at(self, t_ns: float) -> NDArray[np.float64]:
        """The body position (3,) [m, world] at ``t_ns``, linearly interpolated."""
        return np.array([np.interp(t_ns, self.t_ns, self.T_world_body[:, k, 3]) for k in range(3)])


def rig_from_attachments(att: Mapping[str, bytes], source: str) -> Rig:
    """The rig embedded in a log's attachments (raises LogError when there is none; RigError
    when it is invalid)."""
    if tp.RIG_ATTACHMENT not in att:
        raise LogError(f"{source}: no embedded rig (attachment {tp.RIG_ATTACHMENT}): not a uavtrack recording")
    return rig_from_text(att[tp.RIG_ATTACHMENT].decode(errors="replace"), f"{source}:{tp.RIG_ATTACHMENT}")


def load_rig_from_log(path: str | Path) -> Rig:
    return rig_from_attachments(read_attachments(path), str(path))


def is_imu(m: LogMessage) -> bool:
    return m.topic == tp.IMU


def _json_stamp(j: dict, m: LogMessage) -> int:
    t = j.get("timestamp_ns")
    return int(t) if isinstance(t, int) and not isinstance(t, bool) and t >= 0 else m.log_time_ns


def imu_from_message(m: LogMessage) -> ImuSample:
    """The sample in an ``/imu`` message, at its own stamp (``timestamp_ns``; the log time when it
    has none). Raises ValueError, KeyError or TypeError for a malformed one."""
    j = json.loads(m.data)
    w, a = j["angular_velocity"], j["linear_acceleration"]
    return ImuSample(_json_stamp(j, m), np.array([w["x"], w["y"], w["z"]], float),
                     np.array([a["x"], a["y"], a["z"]], float))


def image_from_message(m: LogMessage) -> ImageMsg | None:
    """The image in a ``/cam/<camera>/image`` message; an undecodable message gives an empty payload
    (the decoder then reports a corrupt frame); other topics give None."""
    camera = tp.camera_of_image_topic(m.topic)
    if camera is None:
        return None
    ci = CompressedImage()
    try:
        ci.ParseFromString(m.data)
    except DecodeError:
        return ImageMsg(camera, m.log_time_ns, b"")
    return ImageMsg(camera, _proto_stamp(ci, m), ci.data)


def _proto_stamp(msg, m: LogMessage) -> int:  # noqa: ANN001 - a Foxglove message with a timestamp
    """The message's ``timestamp`` when it has one (0 is a stamp too), else the log time."""
    if not msg.HasField("timestamp"):
        return m.log_time_ns
    ts = msg.timestamp
    return ts.seconds * 1_000_000_000 + ts.nanos


def _image_stamp(m: LogMessage) -> int:
    """A CompressedImage's stamp without parsing (and copying) its image: protobuf writes field 1,
    the timestamp, first; any other layout is parsed whole."""
    d = m.data
    if len(d) > 2 and d[0] == 0x0A and d[1] < 0x80:  # field 1, length-delimited, a one-byte length
        ts = Timestamp()
        try:
            ts.ParseFromString(d[2:2 + d[1]])
        except DecodeError:
            return m.log_time_ns
        return ts.seconds * 1_000_000_000 + ts.nanos
    ci = CompressedImage()
    try:
        ci.ParseFromString(d)
    except DecodeError:
        return m.log_time_ns
    return _proto_stamp(ci, m)


def message_stamp(m: LogMessage) -> int:
    """A message's own time: a camera image's or an IMU sample's stamp (the exposure, the sample),
    which a recorder that logs on receipt puts apart from its ``log_time``; the log time for every
    other message, and for one whose stamp is missing or unreadable."""
    if tp.camera_of_image_topic(m.topic) is not None:
        return _image_stamp(m)
    if m.topic == tp.IMU:
        try:
            return _json_stamp(json.loads(m.data), m)
        except (ValueError, TypeError, AttributeError):
            return m.log_time_ns
    return m.log_time_ns


REORDER_WINDOW_NS = 50_000_000  # how late (by log time) a message may arrive after its stamp


STAMP_JUMP_NS = 1_000_000_000  # a topic's stamp running ahead of its log time by more than this: a jump
JUMP_CONFIRM = 3  # messages in a row on the jumped clock before it is taken as the topic's new clock


def in_stamp_order(messages: Iterable[LogMessage], counts: dict | None = None,
                   window_ns: int = REORDER_WINDOW_NS) -> Iterator[LogMessage]:
    """``messages`` (in file order: for a recorder that logs on receipt, receive order) in the order
    of their own stamps (:func:`message_stamp`): a message is held until one logged ``window_ns``
    after its stamp has been read, so receive latency up to the window is undone; ties keep the
    file's order, so a log whose stamps are its log times comes out as it is.

    What the reordering cannot undo is skipped and counted in ``counts``, for the cameras and the
    IMU: a message whose stamp goes backwards on its topic (``stamps_backwards``); one whose stamp
    jumps ahead of its topic's last by more than a second beyond what the log times advanced
    (``stamps_jumped``) unless ``JUMP_CONFIRM`` messages in a row agree on the new clock, which is
    then the topic's (``clock_jumps``). Also counted: stamps more than a second from their log time
    (``stamps_far_from_log_time``; a recorder's clock unlike the sensors', not skipped)."""
    import heapq

    def count(key: str) -> None:
        if counts is not None:
            counts[key] = counts.get(key, 0) + 1

    heap: list[tuple[int, int, LogMessage]] = []
    last: dict[str, tuple[int, int]] = {}  # topic -> (stamp, log time) of its last message passed on
    pending_jump: dict[str, list[tuple[int, int]]] = {}

    def judged(st: int, m: LogMessage) -> bool:
        """Whether ``m`` (stamp ``st``) is on its topic's clock (at the input, in file order)."""
        if not (m.topic == tp.IMU or tp.camera_of_image_topic(m.topic)):
            return True
        prev = last.get(m.topic)
        if prev is not None and st - prev[0] > STAMP_JUMP_NS + max(m.log_time_ns - prev[1], 0):
            run = pending_jump.setdefault(m.topic, [])
            if run and abs((st - run[-1][0]) - (m.log_time_ns - run[-1][1])) > STAMP_JUMP_NS:
                run.clear()
            run.append((st, m.log_time_ns))
            if len(run) < JUMP_CONFIRM:
                count("stamps_jumped")
                return False
            count("clock_jumps")
            run.clear()
        else:
            pending_jump.pop(m.topic, None)
        last[m.topic] = (st, m.log_time_ns)
        return True

    out_last: dict[str, int] = {}

    def ordered(t: int, m: LogMessage) -> bool:
        """Whether ``m`` keeps its topic's stamps going forward (at the output)."""
        if (m.topic == tp.IMU or tp.camera_of_image_topic(m.topic)) and t < out_last.get(m.topic, t):
            count("stamps_backwards")
            return False
        out_last[m.topic] = max(t, out_last.get(m.topic, t))
        return True

    for seq, m in enumerate(messages):
        st = message_stamp(m)
        if abs(st - m.log_time_ns) > STAMP_JUMP_NS:
            count("stamps_far_from_log_time")
        if not judged(st, m):
            continue
        heapq.heappush(heap, (st, seq, m))
        while heap and heap[0][0] + window_ns <= m.log_time_ns:
            t, _, m0 = heapq.heappop(heap)
            if ordered(t, m0):
                yield m0
    while heap:
        t, _, m0 = heapq.heappop(heap)
        if ordered(t, m0):
            yield m0


def image_topics(rig: Rig) -> set[str]:
    """The image topics of every camera of ``rig`` (external and onboard)."""
    return {tp.cam_image(c.name) for c in (*rig.cameras, rig.onboard)}


def iter_images(path: str | Path, cameras: set[str] | None = None,
                report: ReadReport | None = None) -> Iterator[ImageMsg]:
    """Camera images in file order (which is exposure-time order for our recordings)."""
    want = None if cameras is None else {tp.cam_image(c) for c in cameras}
    for m in in_stamp_order(read_messages(path, want, report)):
        msg = image_from_message(m)
        if msg is not None:
            yield msg


def load_truth(path: str | Path, report: ReadReport | None = None) -> Truth:
    """Truth pose and state of a recording (raises LogError when the log has none)."""
    t, T, vel, ph = [], [], {}, {}
    for m in read_messages(path, {tp.TRUTH_POSE, tp.TRUTH_STATE}, report):
        if m.topic == tp.TRUTH_POSE:
            p = PoseInFrame()
            p.ParseFromString(m.data)
            t.append(m.log_time_ns)
            T.append(fg.T_from_pose_in_frame(p))
        else:
            j = json.loads(m.data)
            vel[m.log_time_ns] = j["velocity"]
            ph[m.log_time_ns] = j.get("phase", "")
    if not t:
        raise LogError(f"{path}: no {tp.TRUTH_POSE} messages")
    order = np.argsort(np.asarray(t), kind="stable")
    t_arr = np.asarray(t, dtype=np.int64)[order]
    return Truth(
        t_arr, np.asarray(T)[order],
        np.array([vel.get(int(x), [np.nan] * 3) for x in t_arr], float),
        [ph.get(int(x), "") for x in t_arr])


def load_marker_truth(path: str | Path) -> dict[tuple[str, int], list[dict]]:
    """{(camera, t_ns): [{name, visible_fraction, in_frame}, ...]} from /truth/markers/*."""
    out = {}
    for m in read_messages(path):
        if m.topic.startswith(tp.TRUTH_MARKERS_PREFIX):
            j = json.loads(m.data)
            out[(j["camera"], int(j["timestamp_ns"]))] = j["markers"]
    return out


def is_truth_or_static(m: LogMessage) -> bool:
    """Truth, transforms and calibration: what a replay copies into its output unchanged."""
    return m.topic.startswith((tp.TRUTH_PREFIX, tp.TF)) or tp.is_calibration_topic(m.topic)


def frame_sets_of(path: str | Path, rig: Rig, report: ReadReport | None = None) -> Iterator["FrameSet[bytes]"]:
    """The external frame sets of a recording, (t_ns, {camera: jpeg}), cut by the pipeline's own
    rule (:func:`uavtrack.framesets.group_frame_sets`, onboard images included in the cut)."""
    from uavtrack.framesets import grouper_for

    g = grouper_for(rig.cameras)
    for im in iter_images(path, None, report):
        if im.camera in g.names:
            yield from g.add(im.camera, im.t_ns, im.jpeg)
        elif im.camera == rig.onboard.name:
            yield from g.before_onboard(im.t_ns)
    yield from g.flush()
