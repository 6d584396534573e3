"""A simulator recording as the ROS 2 bag a real rig's recorder would make (``uavtrack sim to-bag``).

What ``ros2 bag record -s mcap`` of a camera driver, an IMU driver and a motion-capture bridge
writes: ``sensor_msgs/CompressedImage`` on ``/<camera>/image_raw/compressed`` (or
``sensor_msgs/Image`` on ``/<camera>/image_raw`` with ``raw``: bgr8, rgb8 or bayer_rggb8),
``sensor_msgs/CameraInfo`` on ``/<camera>/camera_info``, ``tf2_msgs/TFMessage`` on ``/tf_static``
(REP 103/105: ``map`` -> ``<camera>_link`` -> ``<camera>_optical_frame``, ``base_link`` ->
``down_link`` -> ``down_optical_frame``, ``base_link`` -> ``imu_link``, the IMU mounted yawed by
90 degrees), ``sensor_msgs/Imu`` on ``/imu/data`` (in ``imu_link``) and the truth as
``geometry_msgs/PoseStamped`` on ``/mocap/pose``. Headers carry the exposure / sample time; the
log time is the receive time (``latency_ns`` after the stamp). Written with mcap-ros2-support's
writer (profile ``ros2``, CDR, ``ros2msg`` schemas), optionally as a bag folder with a
``metadata.yaml`` as rosbag2 writes it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sim.ros2msgs import DEFINITIONS
from uavtrack.adapters.foxglove import T_from_pose_in_frame, model_from_calibration
from uavtrack.adapters.mcaplog import read_messages
from uavtrack.frames import invert_T, make_T, quat_xyzw_from_R
from uavtrack.logformat import image_from_message, load_rig_from_log
from uavtrack.logformat import topics as tp

# REP 103: a camera_link is x forward, y left, z up; its optical frame x right, y down, z forward
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_BODY_IMU = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # imu_link yawed +90 deg
RAW = ("bgr8", "rgb8", "bayer_rggb8")


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}, "frame_id": frame}


def _transform(t_ns: int, parent: str, child: str, T: NDArray) -> dict:
    q = quat_xyzw_from_R(T[:3, :3])
    return {"header": _header(t_ns, parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", map(float, T[:3, 3]))),
                          "rotation": dict(zip("xyzw", map(float, q)))}}


def _raw_image(jpeg: bytes, enc: str) -> tuple[bytes, int, int, int]:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    if enc == "rgb8":
        return img[:, :, ::-1].tobytes(), h, w, 3 * w
    if enc == "bgr8":
        return img.tobytes(), h, w, 3 * w
    return rggb_mosaic(img).tobytes(), h, w, w


def rggb_mosaic(img_bgr: np.ndarray) -> np.ndarray:
    """The (H, W) Bayer RGGB mosaic a colour camera's sensor records of a BGR image (H, W, 3):
    R at (even, even), G at (even, odd) and (odd, even), B at (odd, odd)."""
    h, w = img_bgr.shape[:2]
    mosaic = np.empty((h, w), np.uint8)
    mosaic[0::2, 0::2] = img_bgr[0::2, 0::2, 2]
    mosaic[0::2, 1::2] = img_bgr[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = img_bgr[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = img_bgr[1::2, 1::2, 0]
    return mosaic


def recording_to_bag(rec: str | Path, out: str | Path, raw: str | None = None, latency_ns: int = 0,
                     folder: bool = False, camera_info: bool = True) -> Path:
    """Write the bag of recording ``rec`` to ``out`` (a ``.mcap`` file, or with ``folder`` a bag folder
    holding ``metadata.yaml`` and ``<name>_0.mcap``). Returns the path to replay."""
    from mcap_ros2.writer import Writer

    if raw is not None and raw not in RAW:
        raise ValueError(f"raw: one of {', '.join(RAW)}")
    rig = load_rig_from_log(rec)
    out = Path(out)
    path = out / f"{out.name}_0.mcap" if folder else out
    if folder:
        out.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {k: w.register_msgdef(k, f"# {k} (ROS 2 Humble)\n" + v) for k, v in DEFINITIONS.items()}
        counts: dict[str, int] = {}
        t_first: int | None = None
        t_last = 0

        def write(topic: str, kind: str, msg: dict, log_ns: int) -> None:
            nonlocal t_first, t_last
            w.write_message(topic, schemas[kind], msg, log_time=log_ns, publish_time=log_ns,
                            sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1
            t_first = log_ns if t_first is None else min(t_first, log_ns)
            t_last = max(t_last, log_ns)

        wrote_static = False
        for m in read_messages(rec):
            t = m.log_time_ns
            if not wrote_static:  # latched once at the start, as a static broadcaster publishes it
                wrote_static = True
                tfs = []
                for c in rig.cameras:
                    T_world_link = c.T_parent_cam @ invert_T(make_T(R_LINK_OPTICAL, np.zeros(3)))
                    tfs.append(_transform(t, "map", f"{c.name}_link", T_world_link))
                    tfs.append(_transform(t, f"{c.name}_link", f"{c.name}_optical_frame", make_T(R_LINK_OPTICAL, np.zeros(3))))
                o = rig.onboard
                tfs.append(_transform(t, "base_link", f"{o.name}_link", o.T_parent_cam @ invert_T(make_T(R_LINK_OPTICAL, np.zeros(3)))))
                tfs.append(_transform(t, f"{o.name}_link", f"{o.name}_optical_frame", make_T(R_LINK_OPTICAL, np.zeros(3))))
                tfs.append(_transform(t, "base_link", "imu_link", make_T(R_BODY_IMU, [0.02, 0.0, 0.01])))
                write(tp.ROS_TF_STATIC, "tf2_msgs/msg/TFMessage", {"transforms": tfs}, t)
            cam = tp.camera_of_image_topic(m.topic)
            if cam is not None:
                im = image_from_message(m)
                if im is None:
                    continue
                hdr = _header(im.t_ns, f"{cam}_optical_frame")
                if raw is None:
                    write(tp.bag_image(cam), "sensor_msgs/msg/CompressedImage",
                          {"header": hdr, "format": "jpeg", "data": im.jpeg}, im.t_ns + latency_ns)
                else:
                    data, h, wd, step = _raw_image(im.jpeg, raw)
                    write(tp.bag_image(cam, compressed=False), "sensor_msgs/msg/Image",
                          {"header": hdr, "height": h, "width": wd, "encoding": raw, "is_bigendian": 0, "step": step,
                           "data": data}, im.t_ns + latency_ns)
            elif tp.is_calibration_topic(m.topic) and camera_info:
                from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

                cal = CameraCalibration()
                cal.ParseFromString(m.data)
                name = m.topic[len(tp.CAM_PREFIX):-len("/calibration")]
                model = model_from_calibration(cal)
                write(tp.bag_camera_info(name), "sensor_msgs/msg/CameraInfo", {
                    "header": _header(t, f"{name}_optical_frame"), "height": model.height, "width": model.width,
                    "distortion_model": model.distortion_model, "d": [float(x) for x in model.dist],
                    "k": [float(x) for x in model.K.ravel()], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                    "p": [float(x) for x in np.hstack([model.K, np.zeros((3, 1))]).ravel()],
                    "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t)
            elif m.topic == tp.IMU:
                j = json.loads(m.data)
                st = int(j["timestamp_ns"])
                gyro = R_BODY_IMU.T @ [j["angular_velocity"][k] for k in "xyz"]
                acc = R_BODY_IMU.T @ [j["linear_acceleration"][k] for k in "xyz"]
                cov = [0.0] * 9
                write(tp.BAG_IMU, "sensor_msgs/msg/Imu", {
                    "header": _header(st, "imu_link"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "orientation_covariance": [-1.0] + [0.0] * 8,
                    "angular_velocity": dict(zip("xyz", map(float, gyro))), "angular_velocity_covariance": cov,
                    "linear_acceleration": dict(zip("xyz", map(float, acc))), "linear_acceleration_covariance": cov},
                    st + latency_ns // 4)
            elif m.topic == tp.TRUTH_POSE:
                from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

                pf = PoseInFrame()
                pf.ParseFromString(m.data)
                T = T_from_pose_in_frame(pf)
                q = quat_xyzw_from_R(T[:3, :3])
                st = pf.timestamp.seconds * 1_000_000_000 + pf.timestamp.nanos
                write(tp.BAG_TRUTH, "geometry_msgs/msg/PoseStamped", {
                    "header": _header(st, "map"),
                    "pose": {"position": dict(zip("xyz", map(float, T[:3, 3]))), "orientation": dict(zip("xyzw", map(float, q)))}},
                    st)
        w.finish()
    if folder:
        _metadata_yaml(out, path, counts, t_first or 0, t_last)
    return out


def _metadata_yaml(folder: Path, mcap: Path, counts: dict[str, int], t0: int, t1: int) -> None:
    """rosbag2's ``metadata.yaml`` (version 5 layout) for a one-file bag."""
    import yaml

    types = {tp.ROS_TF_STATIC: "tf2_msgs/msg/TFMessage", tp.BAG_IMU: "sensor_msgs/msg/Imu",
             tp.BAG_TRUTH: "geometry_msgs/msg/PoseStamped"}
    topics = []
    for t, n in counts.items():
        ty = types.get(t) or ("sensor_msgs/msg/CompressedImage" if t.endswith("/compressed") else
                              "sensor_msgs/msg/CameraInfo" if t.endswith("camera_info") else "sensor_msgs/msg/Image")
        topics.append({"topic_metadata": {"name": t, "type": ty, "serialization_format": "cdr",
                                          "offered_qos_profiles": ""}, "message_count": n})
    info = {"rosbag2_bagfile_information": {
        "version": 5, "storage_identifier": "mcap", "relative_file_paths": [mcap.name],
        "duration": {"nanoseconds": t1 - t0}, "starting_time": {"nanoseconds_since_epoch": t0},
        "message_count": sum(counts.values()), "topics_with_message_count": topics,
        "compression_format": "", "compression_mode": ""}}
    (folder / "metadata.yaml").write_text(yaml.safe_dump(info, sort_keys=False), encoding="utf-8")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("to-bag", help="write a recording as the ROS 2 bag a real rig's recorder would make")
    p.add_argument("recording", help="a uavtrack recording (.mcap)")
    p.add_argument("--out", required=True, help="the bag: a .mcap file, or a folder with --folder")
    p.add_argument("--raw", choices=RAW, default=None, help="sensor_msgs/Image in this encoding (default: CompressedImage)")
    p.add_argument("--latency-ms", type=float, default=20.0,
                   help="receive latency: log time = stamp + this (default 20 ms)")
    p.add_argument("--folder", action="store_true", help="a rosbag2 folder (metadata.yaml + .mcap)")
    p.add_argument("--no-camera-info", action="store_true", help="leave CameraInfo out (calibration from a rig file)")
    p.set_defaults(func=run_to_bag)


def run_to_bag(args: argparse.Namespace) -> int:
    from uavtrack.errors import UavtrackError

    out = Path(args.out)
    if not args.folder and out.suffix != ".mcap":
        raise UavtrackError(f"{out}: a bag file must end in .mcap (or give --folder)")
    if out.exists():
        raise UavtrackError(f"{out}: exists (not overwritten)")
    if not 0 <= args.latency_ms < 1000:
        raise UavtrackError("--latency-ms must be in [0, 1000)")
    tmp = out.with_name(out.name + ".part")  # a finished name is always a whole bag
    if tmp.exists():
        shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    try:
        recording_to_bag(args.recording, tmp, raw=args.raw, latency_ns=int(args.latency_ms * 1e6),
                         folder=args.folder, camera_info=not args.no_camera_info)
        if args.folder:
            inner = tmp / f"{tmp.name}_0.mcap"
            inner.rename(tmp / f"{out.name}_0.mcap")
            _rename_in_metadata(tmp, inner.name, f"{out.name}_0.mcap")
        os.replace(tmp, out)
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
        raise
    print(f"wrote {out} (ROS 2 bag{', folder' if args.folder else ''}; images "
          f"{args.raw or 'CompressedImage'}, latency {args.latency_ms:g} ms)")
    return 0


def _rename_in_metadata(folder: Path, old: str, new: str) -> None:
    meta = folder / "metadata.yaml"
    meta.write_text(meta.read_text(encoding="utf-8").replace(old, new), encoding="utf-8")
