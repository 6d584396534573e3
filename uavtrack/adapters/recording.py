"""Read a uavtrack recording: the embedded rig, truth, IMU and camera frames, in time order.

A thin layer over :mod:`uavtrack.adapters.mcaplog` that decodes the Foxglove protobuf and
our JSON messages into arrays. Truth is kept apart from measurements: the pipeline stages take
:class:`ImageMsg` and IMU samples and never see :class:`Truth`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from google.protobuf.message import DecodeError
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from numpy.typing import NDArray

from uavtrack.adapters.foxglove import T_from_pose_in_frame
from uavtrack.adapters.mcaplog import LogMessage, ReadReport, read_attachments, read_messages
from uavtrack.errors import LogError
from uavtrack.rig import Rig, rig_from_text


@dataclass(frozen=True)
class ImageMsg:
    camera: str
    t_ns: int
    jpeg: bytes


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


def load_rig_from_log(path: str | Path) -> Rig:
    att = read_attachments(path)
    if "rig.toml" not in att:
        raise LogError(f"{path}: no embedded rig (attachment rig.toml missing)")
    return rig_from_text(att["rig.toml"].decode("utf-8"), f"{path}:rig.toml")


def load_truth(path: str | Path, report: ReadReport | None = None) -> Truth:
    """Truth pose and state of a recording (raises LogError when the log has none)."""
    t, T, vel, ph = [], [], {}, {}
    for m in read_messages(path, {"/truth/pose", "/truth/state"}, report):
        if m.topic == "/truth/pose":
            p = PoseInFrame()
            p.ParseFromString(m.data)
            t.append(m.log_time_ns)
            T.append(T_from_pose_in_frame(p))
        else:
            j = json.loads(m.data)
            vel[m.log_time_ns] = j["velocity"]
            ph[m.log_time_ns] = j.get("phase", "")
    if not t:
        raise LogError(f"{path}: no /truth/pose messages")
    order = np.argsort(np.asarray(t), kind="stable")
    t_arr = np.asarray(t, dtype=np.int64)[order]
    return Truth(
        t_arr, np.asarray(T)[order],
        np.array([vel.get(int(x), [np.nan] * 3) for x in t_arr], float),
        [ph.get(int(x), "") for x in t_arr])


def iter_images(path: str | Path, cameras: set[str] | None = None,
                report: ReadReport | None = None) -> Iterator[ImageMsg]:
    """Camera images in file order (which is exposure-time order for our recordings)."""
    for m in read_messages(path, None, report):
        msg = image_from_message(m)
        if msg is not None and (cameras is None or msg.camera in cameras):
            yield msg


def image_from_message(m: LogMessage) -> ImageMsg | None:
    """The image in a ``/cam/<camera>/image`` message; an undecodable message gives an empty payload
    (the decoder then reports a corrupt frame); other topics give None."""
    if not (m.topic.startswith("/cam/") and m.topic.endswith("/image")):
        return None
    ci = CompressedImage()
    try:
        ci.ParseFromString(m.data)
    except DecodeError:
        return ImageMsg(m.topic.split("/")[2], m.log_time_ns, b"")
    return ImageMsg(m.topic.split("/")[2], m.log_time_ns, ci.data)


def load_marker_truth(path: str | Path) -> dict[tuple[str, int], list[dict]]:
    """{(camera, t_ns): [{name, visible_fraction, in_frame}, ...]} from /truth/markers/*."""
    out = {}
    for m in read_messages(path):
        if m.topic.startswith("/truth/markers/"):
            j = json.loads(m.data)
            out[(j["camera"], int(j["timestamp_ns"]))] = j["markers"]
    return out


def iter_frame_sets(path: str | Path, cameras: set[str], report: ReadReport | None = None
                    ) -> Iterator[tuple[int, dict[str, bytes]]]:
    """Group the images of synchronised cameras by exposure time: yields (t_ns, {camera: jpeg})."""
    t_cur: int | None = None
    cur: dict[str, bytes] = {}
    for im in iter_images(path, cameras, report):
        if t_cur is not None and im.t_ns != t_cur:
            yield t_cur, cur
            cur = {}
        t_cur = im.t_ns
        cur[im.camera] = im.jpeg
    if t_cur is not None:
        yield t_cur, cur
