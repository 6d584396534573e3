"""What the replay reads: a uavtrack recording or a ROS 2 bag, with the rig resolved, as messages of
the uavtrack recording format (docs/log-format.md).

:func:`open_log` decides where the rig and the cameras come from, and says so (``rig_source``):

- a uavtrack recording without ``--rig``: the rig embedded in the log;
- ``--rig FILE`` whose cameras are all calibrated: that file, as it is;
- ``--rig FILE`` with cameras lacking their calibration, or without ``[[cameras]]`` / ``[onboard]``:
  the vehicle (markers, colours, pad) and camera settings from the file, the cameras' intrinsics
  from the log's calibration (``/cam/*/calibration``, foxglove.CameraCalibration; a bag's
  ``sensor_msgs/CameraInfo``) and their poses from its static transforms (``/tf``; a bag's
  ``/tf_static``). A camera the file calibrates keeps the file's calibration.

A ROS 2 bag (rosbag2 MCAP: profile ``ros2``, CDR) is converted message by message as it is read:
``sensor_msgs/CompressedImage`` and ``sensor_msgs/Image`` (bgr8, rgb8, bayer_rggb8; raw images are
stored as PNG) to ``/cam/<camera>/image``, ``CameraInfo`` to ``/cam/<camera>/calibration`` (one a
second per camera: drivers publish one per image),
``sensor_msgs/Imu`` to ``/imu`` (rotated into the body frame by the static transforms), a
``geometry_msgs/PoseStamped`` topic given as truth to ``/truth/pose``. Times are the messages'
header stamps; the log time is the recorder's receive time. Cameras are matched to the rig's by
``header.frame_id`` (``ext1``, ``ext1_optical_frame``, ``ext1_link`` ... all match ``ext1``) or
by an explicit ``camera_topics`` map. TF: REP 105's ``base_link`` (or ``body``) is the body
frame; a camera's pose is its image frame's, or, where that frame has an ``*_optical_frame``
child, the child's (REP 103: the optical frame is the camera's OpenCV frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Iterator, Mapping

import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters import foxglove as fg
from uavtrack.adapters.mcaplog import (LogMessage, ReadReport, is_complete, read_attachments, read_messages,
                                       log_time_span, read_messages_fast, read_metadata)
from uavtrack.core.camera import CameraModel
from uavtrack.errors import LogError, RigError
from uavtrack.frames import R_from_quat_xyzw, make_T
from uavtrack.logformat import topics as tp
from uavtrack.logformat.recording import encode_imu, image_from_message, proto_message, rig_from_attachments
from uavtrack.rig import Rig, load_rig
from uavtrack.rigfiles import (CameraCalibration, has_all_cameras, load_rig_table, merge_calibrations,
                               rig_from_table, uncalibrated_cameras)

Array = NDArray[np.float64]
BODY_FRAMES = ("base_link", "body")
FRAME_SUFFIXES = ("_optical_frame", "_optical", "_link", "_frame")
SCAN_NS = 3_000_000_000  # how much of the log the scan reads for calibrations, transforms and rates
CALIBRATION_PERIOD_NS = 1_000_000_000  # a bag's CameraInfo reach the output's calibration topics at most this often
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
RAW_ENCODINGS = ("bgr8", "rgb8", "bayer_rggb8")


@dataclass
class LogSource:
    """An input log, its rig resolved. ``messages(report)`` yields its messages in the uavtrack
    recording format, in file order."""

    path: Path
    kind: str  # "uavtrack" or "ros2"
    rig: Rig
    rig_source: str  # one line: where the rig and its cameras came from
    meta: dict[str, str]
    attachments: dict[str, bytes]
    missing: list[str]
    notes: list[str] = field(default_factory=list)
    # what the conversion of a bag could not use, filled as it reads: undecodable (CDR that does
    # not parse), malformed (decoded but unusable); an image among them becomes an empty frame
    counts: dict[str, int] = field(default_factory=dict)
    _messages: Callable[[ReadReport], Iterator[LogMessage]] | None = field(default=None, repr=False)

    def messages(self, report: ReadReport) -> Iterator[LogMessage]:
        assert self._messages is not None
        return self._messages(report)

    @property
    def name(self) -> str:
        return self.path.name

    def duration_s(self) -> float | None:
        """The log's length [s] from its files' summaries (None when a file has none)."""
        spans = [log_time_span(f) for f in _files(self)]
        if not spans or any(s is None for s in spans):
            return None
        return (max(s[1] for s in spans if s) - min(s[0] for s in spans if s)) * 1e-9


def _files(src: LogSource) -> list[Path]:
    if src.kind == "ros2":
        from uavtrack.adapters.ros2bag import bag_files

        return bag_files(src.path)
    return [src.path]


def open_log(path: str | Path, rig: str | Path | None = None, camera_topics: Mapping[str, str] | None = None,
             truth_topic: str | None = None) -> LogSource:
    """The log at ``path`` (a uavtrack recording, a rosbag2 MCAP file or bag folder) with its rig
    (see the module docstring). Raises :class:`LogError` / :class:`RigError` (one line) for an
    unusable log or rig."""
    from uavtrack.adapters.ros2bag import is_ros2_bag

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: file not found")
    if is_ros2_bag(p):
        return _open_ros2(p, rig, dict(camera_topics or {}), truth_topic)
    if camera_topics or truth_topic:
        raise LogError(f"{p}: --camera-topic and --truth-topic are for ROS 2 bags; this is a uavtrack recording")
    return _open_uavtrack(p, rig)


# -- uavtrack recordings -------------------------------------------------------------------------
def _open_uavtrack(p: Path, rig_path: str | Path | None) -> LogSource:
    att = dict(read_attachments(p))  # raises LogError for a file that is not MCAP
    meta = read_metadata(p).get(tp.META, {})
    notes: list[str] = []
    if rig_path is None:
        try:
            rig = rig_from_attachments(att, str(p))
        except RigError as e:
            raise LogError(f"{p}: embedded rig is invalid: {e}") from None
        source = f"rig {rig.name!r} embedded in the log"
    else:
        table = load_rig_table(rig_path)
        if has_all_cameras(table):
            rig = load_rig(rig_path)
            source = f"rig {rig_path} (its own cameras)"
        else:
            cals, images, rates = _scan_uavtrack(p)
            rig, source = _resolve(table, str(rig_path), cals, images, rates, "the log's /cam/*/calibration and /tf",
                                   notes)
        att[tp.RIG_ATTACHMENT] = rig.text.encode()
    missing, seen = [], set()
    want = {tp.cam_image(c.name) for c in (*rig.cameras, rig.onboard)} | {tp.TRUTH_POSE, tp.IMU}
    for m in read_messages(p):  # one pass over the first seconds tells which topics exist
        seen.add(m.topic)
        if want <= seen or m.log_time_ns > 2_000_000_000:
            break
    missing = sorted(want - seen)
    images = {tp.cam_image(c.name) for c in (*rig.cameras, rig.onboard)}
    if not images & seen:
        raise LogError(f"{p}: no camera images of the rig's cameras in the first 2 s: nothing to track")
    if not is_complete(p):
        missing.append("end of file (truncated or still being written: complete messages are recovered)")
    return LogSource(p, "uavtrack", rig, source, dict(meta), att, missing, notes,
                     _messages=lambda report: read_messages_fast(p, None, report))


def _scan_uavtrack(p: Path) -> tuple[dict[str, CameraCalibration], set[str], dict[str, float]]:
    """The first seconds of a recording: each camera's calibration message and static pose
    (``/tf`` from ``world`` or ``body``), the cameras with images, their rates."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as FgCal
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    models: dict[str, CameraModel] = {}
    poses: dict[str, tuple[str, Array]] = {}
    stamps: dict[str, list[int]] = {}
    t0 = None
    for m in read_messages(p):
        t0 = m.log_time_ns if t0 is None else t0
        if m.log_time_ns - t0 > SCAN_NS:
            break
        cam = tp.camera_of_image_topic(m.topic)
        if cam is not None:
            im = image_from_message(m)
            if im is not None:
                stamps.setdefault(cam, []).append(im.t_ns)
        elif tp.is_calibration_topic(m.topic):
            name = m.topic[len(tp.CAM_PREFIX):-len("/calibration")]
            if name in models:
                continue
            c = FgCal()
            try:
                c.ParseFromString(m.data)
                models[name] = fg.model_from_calibration(c)
            except Exception as e:  # noqa: BLE001 - protobuf DecodeError or a bad calibration
                raise LogError(f"{p}: camera {name}: its calibration message is unusable: {e}") from None
        elif m.topic == tp.TF:
            ft = FrameTransform()
            try:
                ft.ParseFromString(m.data)
            except Exception:  # noqa: BLE001 - a damaged transform is skipped
                continue
            if ft.parent_frame_id in ("world", "body") and ft.child_frame_id != "body":
                poses.setdefault(ft.child_frame_id, (ft.parent_frame_id, fg.T_from_frame_transform(ft)))
    cals = {}
    for name, model in models.items():
        parent, T = poses.get(name, ("world", None))
        cals[name] = CameraCalibration(model, T, parent)
    return cals, set(stamps), _rates(stamps)


def _rates(stamps: Mapping[str, list[int]]) -> dict[str, float]:
    """Each camera's frame rate [Hz] from the median interval of its first stamps."""
    out = {}
    for cam, ts in stamps.items():
        d = np.diff(np.sort(np.asarray(ts, dtype=np.int64)))
        d = d[d > 0]
        if d.size >= 3:
            out[cam] = float(round(1e9 / float(np.median(d)), 2))
    return out


def _resolve(table: dict, rig_path: str, cals: Mapping[str, CameraCalibration], images: set[str],
             rates: Mapping[str, float], what: str, notes: list[str]) -> tuple[Rig, str]:
    """Merge a rig table lacking camera calibrations with the log's (the module docstring's rules)."""
    listed = [str(c.get("name")) for c in table.get("cameras", []) if isinstance(c, dict)]
    if isinstance(table.get("onboard"), dict):
        listed.append(str(table["onboard"].get("name")))
    need = set(uncalibrated_cameras(table))
    use: dict[str, CameraCalibration] = {}
    dropped = []
    for name in need:
        if name in cals:
            use[name] = cals[name]
        elif name in images:
            raise RigError(f"camera {name}: no calibration in {rig_path} and none in the log "
                           f"(the log calibrates: {', '.join(sorted(cals)) or 'no camera'})")
        else:
            dropped.append(name)
    table = {**table}
    if dropped:  # an uncalibrated camera the log has no images of: left out
        table["cameras"] = [c for c in table.get("cameras", []) if c.get("name") not in dropped]
        if isinstance(table.get("onboard"), dict) and table["onboard"].get("name") in dropped:
            raise RigError(f"onboard camera {table['onboard'].get('name')}: no calibration in {rig_path} and no "
                           f"images in the log (its cameras: {', '.join(sorted(images)) or 'none'})")
        notes.append(f"rig cameras not in the log, left out: {', '.join(sorted(dropped))}")
    add = not table.get("cameras") or not isinstance(table.get("onboard"), dict)
    if add:  # the file has no cameras of that kind: every camera the log calibrates
        for name, cal in cals.items():
            if name not in listed and name in images:
                if (cal.parent == "world" and table.get("cameras")) or (cal.parent == "body" and isinstance(
                        table.get("onboard"), dict)):
                    continue
                use[name] = cal
    for name, cal in use.items():
        if cal.T_parent_cam is None:
            raise RigError(f"camera {name}: its pose is neither in {rig_path} nor in the log's static transforms")
    merged = merge_calibrations(table, use)
    for c in [*merged.get("cameras", []), merged.get("onboard", {})]:
        if isinstance(c, dict) and c.get("name") in use and "rate_hz" not in c and c.get("name") in rates:
            c["rate_hz"] = rates[c["name"]]
    if not merged.get("cameras") or not isinstance(merged.get("onboard"), dict):
        raise RigError(f"{rig_path}: the rig needs external cameras and an onboard camera; with the log's "
                       f"({', '.join(sorted(cals)) or 'none calibrated'}) it has "
                       f"{len(merged.get('cameras', []))} external and "
                       f"{'an' if isinstance(merged.get('onboard'), dict) else 'no'} onboard camera")
    header = f"rig {rig_path} with the cameras {', '.join(sorted(use))} from {what}"
    rig = rig_from_table(merged, f"{rig_path} + log calibration", header)
    kept = sorted(set(listed) - set(use) - set(dropped))
    source = (f"rig {rig_path}; cameras {', '.join(sorted(use))} from {what}"
              + (f"; {', '.join(kept)} from the rig file" if kept else ""))
    return rig, source


# -- ROS 2 bags ----------------------------------------------------------------------------------
def _base_name(frame_id: str) -> str:
    f = frame_id.lstrip("/")
    for s in FRAME_SUFFIXES:
        if f.endswith(s) and len(f) > len(s):
            return f[: -len(s)]
    return f


class TfTree:
    """Static transforms (``tf2_msgs/TFMessage`` on ``/tf_static``): child -> (parent, T_parent_child)."""

    def __init__(self) -> None:
        self.edges: dict[str, tuple[str, Array]] = {}

    def add(self, parent: str, child: str, T_parent_child: Array) -> None:
        self.edges[child.lstrip("/")] = (parent.lstrip("/"), T_parent_child)

    def optical(self, frame: str) -> str:
        """``frame``, or its ``*_optical_frame`` child where it has one (REP 103)."""
        kids = [c for c, (par, _) in self.edges.items() if par == frame and c.endswith("_optical_frame")]
        return kids[0] if len(kids) == 1 and not frame.endswith("_optical_frame") else frame

    def pose(self, frame: str) -> tuple[str, str, Array] | None:
        """(kind, anchor, T_anchor_frame): ``kind`` "body" with the body frame as anchor when the
        chain up from ``frame`` passes one of :data:`BODY_FRAMES`, else "world" with the tree's root;
        None for a frame not in the tree."""
        f = frame.lstrip("/")
        if f not in self.edges and f not in BODY_FRAMES:
            return None
        T = np.eye(4)
        seen = set()
        while f not in BODY_FRAMES and f in self.edges:
            if f in seen:
                raise LogError(f"{tp.ROS_TF_STATIC}: a loop through frame {f}")
            seen.add(f)
            parent, T_pc = self.edges[f]
            T = T_pc @ T
            f = parent
        return ("body" if f in BODY_FRAMES else "world", f, T)


def _ros_pose(msg: SimpleNamespace) -> Array:
    t, q = msg.translation, msg.rotation
    return make_T(R_from_quat_xyzw([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z])


@dataclass
class _BagScan:
    types: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    frame_of_topic: dict[str, str] = field(default_factory=dict)  # image / info / imu topic -> frame_id
    encodings: dict[str, str] = field(default_factory=dict)  # raw image topic -> encoding
    infos: dict[str, tuple[str, SimpleNamespace]] = field(default_factory=dict)  # frame base name -> (topic, CameraInfo)
    stamps: dict[str, list[int]] = field(default_factory=dict)  # image topic -> stamps
    tf: TfTree = field(default_factory=TfTree)


def _scan_bag(files: list[Path]) -> _BagScan:
    from uavtrack.adapters.ros2bag import Ros2Decoder, stamp_ns

    dec, sc = Ros2Decoder(), _BagScan()
    t0 = None
    for f in files:  # a bag split by size or duration: the scan goes on into the next file
        past = False
        for m in read_messages(f):
            t0 = m.log_time_ns if t0 is None else t0
            sc.types.setdefault(m.topic, m.schema_name)
            if m.log_time_ns - t0 > SCAN_NS:
                past = True
                break
            if m.schema_name in IMAGE_TYPES or m.schema_name in ("sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/Imu",
                                                                 "tf2_msgs/msg/TFMessage"):
                try:
                    msg = dec.decode(m)
                except ValueError:
                    continue
            else:
                continue
            if m.schema_name == "tf2_msgs/msg/TFMessage":
                if m.topic == tp.ROS_TF_STATIC:  # /tf is motion: cameras and IMU are mounted statically
                    for ts in msg.transforms:
                        sc.tf.add(ts.header.frame_id, ts.child_frame_id, _ros_pose(ts.transform))
                continue
            sc.frame_of_topic.setdefault(m.topic, msg.header.frame_id.lstrip("/"))
            if m.schema_name in IMAGE_TYPES:
                sc.stamps.setdefault(m.topic, []).append(stamp_ns(msg.header))
                if m.schema_name == "sensor_msgs/msg/Image":
                    sc.encodings.setdefault(m.topic, msg.encoding)
            elif m.schema_name == "sensor_msgs/msg/CameraInfo":
                sc.infos.setdefault(_base_name(msg.header.frame_id), (m.topic, msg))
        if past:
            break
    return sc


def _camera_map(sc: _BagScan, rig_names: list[str], camera_topics: Mapping[str, str], p: Path) -> dict[str, str]:
    """image topic -> camera name."""
    image_topics = [t for t, s in sc.types.items() if s in IMAGE_TYPES]
    if not image_topics:
        listing = ", ".join(f"{t} ({s})" for t, s in sorted(sc.types.items())) or "none"
        raise LogError(f"{p}: no image topic (sensor_msgs/msg/CompressedImage or Image); its topics: {listing}")
    out: dict[str, str] = {}
    for name, topic in camera_topics.items():
        if topic not in sc.types:
            raise LogError(f"{p}: --camera-topic {name}={topic}: no such topic; image topics: {', '.join(sorted(image_topics))}")
        if sc.types[topic] not in IMAGE_TYPES:
            raise LogError(f"{p}: --camera-topic {name}={topic}: a {sc.types[topic]}, not an image")
        out[topic] = name
    mapped = set(out.values())
    # compressed first: where a camera has both, the JPEG stream is the one to decode
    for t in sorted(image_topics, key=lambda t: (sc.types[t] != IMAGE_TYPES[0], t)):
        if t in out:
            continue
        fid = sc.frame_of_topic.get(t, "")
        base = _base_name(fid)
        first = next((s for s in t.split("/") if s), "")
        cand = [n for n in rig_names if n in (fid, base)] or [n for n in rig_names if n == first]
        name = cand[0] if cand else (base if not rig_names else None)
        if name is None or name in mapped:
            continue
        out[t] = name
        mapped.add(name)
    if rig_names and not set(rig_names) & mapped:
        fids = sorted({sc.frame_of_topic.get(t, "") or "(empty)" for t in image_topics})
        raise LogError(f"{p}: the rig's cameras ({', '.join(rig_names)}) match no image frame_id in the bag "
                       f"({', '.join(fids)}): rename them, or map them with --camera-topic NAME=TOPIC")
    for t in out:
        enc = sc.encodings.get(t)
        if enc is not None and enc not in RAW_ENCODINGS:
            if enc in ("mono8", "mono16"):
                raise LogError(f"{p}: {t} is {enc}: colour markers need colour images (bgr8, rgb8, bayer_rggb8 or JPEG)")
            raise LogError(f"{p}: {t}: image encoding {enc!r} is not read (uavtrack reads {', '.join(RAW_ENCODINGS)} "
                           f"and compressed images)")
    return out


def _open_ros2(p: Path, rig_path: str | Path | None, camera_topics: dict[str, str], truth_topic: str | None) -> LogSource:
    from uavtrack.adapters.ros2bag import bag_files

    if rig_path is None:
        raise LogError(f"{p}: a ROS 2 bag carries no uavtrack rig: give --rig RIG.toml (the vehicle's markers and "
                       f"colours; its cameras may come from the bag's CameraInfo and /tf_static)")
    files = bag_files(p)
    sc = _scan_bag(files)
    table = load_rig_table(rig_path)
    rig_names = [str(c.get("name")) for c in table.get("cameras", []) if isinstance(c, dict)]
    if isinstance(table.get("onboard"), dict):
        rig_names.append(str(table["onboard"].get("name")))
    cams = _camera_map(sc, rig_names, camera_topics, p)
    notes: list[str] = []
    cals: dict[str, CameraCalibration] = {}
    need = set(uncalibrated_cameras(table)) | (set(cams.values()) - set(rig_names))
    for topic, name in cams.items():
        fid = sc.frame_of_topic.get(topic, "")
        info = sc.infos.get(_base_name(fid))
        if info is None:
            info = next((v for k, v in sc.infos.items() if k == name), None)
        pose_frame = sc.tf.optical(fid) if fid else ""
        where = sc.tf.pose(pose_frame) if pose_frame else None
        if info is None:
            if name in need:
                raise LogError(f"{p}: camera {name} ({topic}): no calibration in {rig_path} and no CameraInfo "
                               f"for frame {fid or '(empty)'} in the bag's first {SCAN_NS // 10**9} s")
            continue
        ci = info[1]
        try:
            model = CameraModel.from_ros(ci.width, ci.height, ci.distortion_model, list(ci.d), list(ci.k), list(ci.p))
        except ValueError as e:
            if name in need:
                raise LogError(f"{p}: camera {name}: its CameraInfo ({info[0]}) is unusable: {e}") from None
            continue
        if ci.binning_x > 1 or ci.binning_y > 1 or ci.roi.width:
            raise LogError(f"{p}: camera {name}: CameraInfo with binning or a region of interest is not supported")
        T = None if where is None else where[2]
        cals[name] = CameraCalibration(model, T, "body" if where is not None and where[0] == "body" else "world")
    roots = {w[1] for w in (sc.tf.pose(sc.tf.optical(sc.frame_of_topic.get(t, ""))) for t in cams) if w and w[0] == "world"}
    if len(roots) > 1:
        raise LogError(f"{p}: the cameras' static transforms hang from different roots ({', '.join(sorted(roots))})")
    images = set(cams.values())
    rates = {cams[t]: r for t, r in _rates(sc.stamps).items() if t in cams}
    if has_all_cameras(table):
        rig = load_rig(rig_path)
        source = f"rig {rig_path} (its own cameras)"
    else:
        rig, source = _resolve(table, str(rig_path), cals, images, rates,
                               "the bag's CameraInfo and /tf_static", notes)
    cams = {t: n for t, n in cams.items() if any(c.name == n for c in (*rig.cameras, rig.onboard))}
    imu_topics = sorted(t for t, s in sc.types.items() if s == "sensor_msgs/msg/Imu")
    imu = imu_topics[0] if imu_topics else None
    if len(imu_topics) > 1:
        notes.append(f"IMU topics {', '.join(imu_topics)}: {imu} used")
    R_body_imu = np.eye(3)
    if imu is not None:
        fid = sc.frame_of_topic.get(imu, "")
        w = sc.tf.pose(fid) if fid else None
        if w is not None and w[0] == "body":
            R_body_imu = w[2][:3, :3]
        elif fid and fid not in BODY_FRAMES:
            notes.append(f"IMU frame {fid!r} has no static transform to the body: taken as the body frame")
    if truth_topic is not None:
        if truth_topic not in sc.types:
            raise LogError(f"{p}: --truth-topic {truth_topic}: no such topic")
        if sc.types[truth_topic] != "geometry_msgs/msg/PoseStamped":
            raise LogError(f"{p}: --truth-topic {truth_topic}: a {sc.types[truth_topic]}, not a geometry_msgs/msg/PoseStamped")
    missing = [tp.cam_image(c.name) for c in (*rig.cameras, rig.onboard) if c.name not in cams.values()]
    if imu is None:
        missing.append("an IMU topic (sensor_msgs/msg/Imu)")
    if not all(is_complete(f) for f in files):
        missing.append("end of file (truncated or still being written: complete messages are recovered)")
    meta = {"kind": "ros2 bag", "files": ",".join(f.name for f in files),
            "camera_topics": ";".join(f"{n}={t}" for t, n in sorted(cams.items(), key=lambda x: x[1])),
            "imu_topic": imu or "", "truth_topic": truth_topic or ""}
    conv = _BagConverter(rig, cams, imu, R_body_imu, truth_topic)
    att = {tp.RIG_ATTACHMENT: rig.text.encode()}

    def messages(report: ReadReport) -> Iterator[LogMessage]:
        for f in files:
            yield from conv.convert(read_messages_fast(f, None, report))

    return LogSource(p, "ros2", rig, source, meta, att, missing, notes, counts=conv.counts, _messages=messages)


class _BagConverter:
    """A bag's messages to the recording format (see the module docstring)."""

    def __init__(self, rig: Rig, cams: Mapping[str, str], imu: str | None, R_body_imu: Array,
                 truth_topic: str | None):
        from uavtrack.adapters.ros2bag import Ros2Decoder

        self.rig, self.cams, self.imu, self.R_body_imu, self.truth = rig, dict(cams), imu, R_body_imu, truth_topic
        self.dec = Ros2Decoder()
        self.counts: dict[str, int] = {}
        # camera drivers publish a CameraInfo with every image (30 Hz); the output's calibration
        # topics carry one a second, as a recording's do, and the rest are not even decoded
        self._info_cam: dict[str, str | None] = {}  # CameraInfo topic -> its camera (None: none of ours)
        self._info_last: dict[str, int] = {}  # camera -> log time of its last calibration written [ns]

    def _count(self, k: str) -> None:
        self.counts[k] = self.counts.get(k, 0) + 1

    def convert(self, msgs: Iterator[LogMessage]) -> Iterator[LogMessage]:
        from uavtrack.adapters.ros2bag import stamp_ns

        first = True
        for m in msgs:
            if first:  # the rig's static transforms, as a recording has them, for viewers of the output
                first = False
                for c in self.rig.cameras:
                    yield proto_message(tp.TF, fg.frame_transform(m.log_time_ns, "world", c.name, c.T_parent_cam),
                                        m.log_time_ns)
                o = self.rig.onboard
                yield proto_message(tp.TF, fg.frame_transform(m.log_time_ns, "body", o.name, o.T_parent_cam),
                                    m.log_time_ns)
            name = self.cams.get(m.topic)
            is_info = m.schema_name == "sensor_msgs/msg/CameraInfo"
            if name is None and m.topic != self.imu and m.topic != self.truth and not is_info:
                continue
            if is_info and m.topic in self._info_cam:
                known = self._info_cam[m.topic]
                if known is None or m.log_time_ns - self._info_last[known] < CALIBRATION_PERIOD_NS:
                    self._count("camera_info_thinned")
                    continue
            try:
                msg = self.dec.decode(m)
            except ValueError:
                self._count("undecodable")
                if name is not None:  # a damaged frame: an empty image the trackers count as corrupt
                    yield proto_message(tp.cam_image(name), fg.compressed_image(m.log_time_ns, name, b""), m.log_time_ns)
                continue
            try:
                if name is not None:
                    yield proto_message(tp.cam_image(name), self._image(msg, name), m.log_time_ns)
                elif m.topic == self.imu:
                    w, a = msg.angular_velocity, msg.linear_acceleration
                    R = self.R_body_imu
                    yield LogMessage(tp.IMU, tp.IMU_SCHEMA_NAME, "json", m.log_time_ns,
                                     encode_imu(stamp_ns(msg.header), R @ [w.x, w.y, w.z], R @ [a.x, a.y, a.z]),
                                     "jsonschema", tp.IMU_SCHEMA_BYTES)
                elif m.topic == self.truth:
                    pz, q = msg.pose.position, msg.pose.orientation
                    T = make_T(R_from_quat_xyzw([q.x, q.y, q.z, q.w]), [pz.x, pz.y, pz.z])
                    t = stamp_ns(msg.header)  # truth is read by its log time: the stamp (a bridge logs on receipt)
                    yield proto_message(tp.TRUTH_POSE, fg.pose_in_frame(t, "world", T), t)
                else:  # a CameraInfo: the calibration topic of the camera whose frame it names
                    cam = next((n for t, n in self.cams.items() if n == _base_name(msg.header.frame_id)), None)
                    self._info_cam[m.topic] = cam
                    if cam is None:
                        continue
                    self._info_last[cam] = m.log_time_ns
                    model = CameraModel.from_ros(msg.width, msg.height, msg.distortion_model, list(msg.d),
                                                 list(msg.k), list(msg.p))
                    yield proto_message(tp.cam_calibration(cam), fg.camera_calibration(stamp_ns(msg.header), cam, model),
                                        m.log_time_ns)
            except (ValueError, AttributeError, TypeError):
                self._count("malformed")
                if name is not None:
                    yield proto_message(tp.cam_image(name), fg.compressed_image(m.log_time_ns, name, b""), m.log_time_ns)

    def _image(self, msg: SimpleNamespace, name: str):  # noqa: ANN202 - a foxglove CompressedImage
        from uavtrack.adapters.ros2bag import stamp_ns

        t = stamp_ns(msg.header)
        if hasattr(msg, "format"):  # CompressedImage: JPEG or PNG as it is
            return fg.compressed_image(t, name, bytes(msg.data), "png" if "png" in msg.format.lower() else "jpeg")
        return fg.compressed_image(t, name, _raw_to_png(msg), "png")


def _raw_to_png(msg: SimpleNamespace) -> bytes:
    """A ``sensor_msgs/Image`` (bgr8, rgb8, bayer_rggb8) as PNG (lossless; compression level 1)."""
    from uavtrack.adapters.opencv import bayer_rggb_to_bgr, encode_png

    h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), msg.encoding
    ch = 1 if enc.startswith("bayer") else 3
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * ch or buf.size < step * h:
        raise ValueError(f"image data of {buf.size} bytes for {w}x{h} {enc} (step {step})")
    img = buf[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    elif enc == "bayer_rggb8":
        img = bayer_rggb_to_bgr(np.ascontiguousarray(img[:, :, 0]))
    elif enc != "bgr8":
        raise ValueError(f"encoding {enc}")
    return encode_png(img)
