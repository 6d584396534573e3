"""ROS 2 bags in (rosbag2 MCAP written by mcap-ros2-support's writer from sim recordings, the
ROS 2 message definitions as rosbag2 stores them) and calibration from the log: the replay of the
bag gives what the replay of the original recording gives."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim.ros2bag import recording_to_bag
from uavtrack.adapters.mcaplog import ReadReport, read_messages
from uavtrack.config import dump_toml
from uavtrack.errors import LogError, RigError
from uavtrack.logformat import load_rig_from_log, read_run_topics
from uavtrack.logformat import topics as tp
from uavtrack.logformat.source import _raw_to_png, open_log
from uavtrack.replay import ReplayOptions, replay
from uavtrack.rig import DEFAULT_RIG

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "logs" / "golden" / "hover_short.mcap"


@pytest.fixture(scope="module")
def vehicle_rig(tmp_path_factory) -> Path:
    """rigs/lab.toml without its cameras: the vehicle, colours and pad only."""
    d = tomllib.loads(DEFAULT_RIG.read_text())
    d.pop("cameras")
    d.pop("onboard")
    p = tmp_path_factory.mktemp("rig") / "vehicle.toml"
    p.write_text(dump_toml(d, "the lab's vehicle, no cameras"))
    return p


def _poses(path: Path, source: str) -> dict[int, tuple]:
    return read_run_topics(path, ReadReport()).poses[source]


def test_bag_replays_as_the_recording(cruise_log, run_log, vehicle_rig, tmp_path):
    """Images as CompressedImage received 20 ms after exposure, CameraInfo, /tf_static through
    camera_link -> optical frames, the IMU in a yawed imu_link: every rig and fused pose equals the
    original's replay (same JPEGs, same stamps, same calibration)."""
    bag = recording_to_bag(cruise_log, tmp_path / "cruise_bag.mcap", latency_ns=20_000_000)
    src = open_log(bag, vehicle_rig, truth_topic=tp.BAG_TRUTH)
    assert src.kind == "ros2" and "CameraInfo" in src.rig_source
    orig = load_rig_from_log(cruise_log)
    for c in (*orig.cameras, orig.onboard):
        got = src.rig.camera(c.name)
        np.testing.assert_allclose(got.T_parent_cam, c.T_parent_cam, atol=1e-9)
        np.testing.assert_allclose(got.model.K, c.model.K)
        assert got.rate_hz == c.rate_hz  # from the stamps
    out = tmp_path / "bag_run.mcap"
    r = replay(src, out, ReplayOptions(progress=False))
    assert r.frame_sets > 100
    for source in ("rig", "fused"):
        mine, theirs = _poses(out, source), _poses(run_log, source)
        assert mine.keys() == theirs.keys()
        diff = max(np.abs(np.subtract(mine[t][:3], theirs[t][:3])).max() for t in mine)
        assert diff < 1e-9, (source, diff)
    # the output is a run log as always: the rig it used embedded, the source in its metadata, truth
    from uavtrack.adapters.mcaplog import read_metadata

    meta = read_metadata(out)
    assert meta[tp.META]["rig_source"] == src.rig_source and meta[tp.META_INPUT]["format"] == "ros2"
    assert len(read_run_topics(out, ReadReport()).truth) == len(read_run_topics(run_log, ReadReport()).truth)


def test_imu_in_the_body_frame(cruise_log, vehicle_rig, tmp_path):
    bag = recording_to_bag(cruise_log, tmp_path / "b.mcap")
    src = open_log(bag, vehicle_rig)
    mine = [json.loads(m.data) for m in src.messages(ReadReport()) if m.topic == tp.IMU]
    theirs = [json.loads(m.data) for m in read_messages(cruise_log, {tp.IMU})]
    assert len(mine) == len(theirs) > 100
    for a, b in zip(mine[::50], theirs[::50]):
        assert a["timestamp_ns"] == b["timestamp_ns"]
        for k in ("angular_velocity", "linear_acceleration"):
            np.testing.assert_allclose([a[k][x] for x in "xyz"], [b[k][x] for x in "xyz"], atol=1e-12)


def test_raw_image_folder_bag_and_its_own_rig(vehicle_rig, tmp_path):
    """A bag folder (metadata.yaml + .mcap) of raw bgr8 images: the pixels are the JPEGs' decoded,
    so the estimates equal the recording's; the rig file's own cameras, when it has them, win."""
    bag = recording_to_bag(GOLDEN, tmp_path / "golden_bag", raw="bgr8", folder=True)
    assert (bag / "metadata.yaml").exists()
    ref = tmp_path / "ref.mcap"
    replay(GOLDEN, ref, ReplayOptions(progress=False, workers=False))
    out = tmp_path / "out.mcap"
    src = open_log(bag, DEFAULT_RIG)
    assert "its own cameras" in src.rig_source
    replay(src, out, ReplayOptions(progress=False, workers=False))
    mine, theirs = _poses(out, "rig"), _poses(ref, "rig")
    assert mine.keys() == theirs.keys() and len(mine) >= 10
    assert max(np.abs(np.subtract(mine[t][:3], theirs[t][:3])).max() for t in mine) < 1e-9


def test_bayer_rggb8_is_demosaiced_to_its_colours():
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (30, 70, 220)  # BGR: a red half and a blue half
    img[:, 32:] = (220, 70, 30)
    mosaic = np.empty((64, 64), np.uint8)
    mosaic[0::2, 0::2], mosaic[0::2, 1::2] = img[0::2, 0::2, 2], img[0::2, 1::2, 1]
    mosaic[1::2, 0::2], mosaic[1::2, 1::2] = img[1::2, 0::2, 1], img[1::2, 1::2, 0]
    from types import SimpleNamespace

    msg = SimpleNamespace(height=64, width=64, step=64, encoding="bayer_rggb8", data=mosaic.tobytes())
    out = cv2.imdecode(np.frombuffer(_raw_to_png(msg), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_allclose(out[8:56, 4:28].reshape(-1, 3).mean(0), (30, 70, 220), atol=3)
    np.testing.assert_allclose(out[8:56, 36:60].reshape(-1, 3).mean(0), (220, 70, 30), atol=3)


def test_calibration_from_our_own_log(vehicle_rig):
    src = open_log(GOLDEN, vehicle_rig)
    orig = load_rig_from_log(GOLDEN)
    assert "calibration and" in src.rig_source and "log" in src.rig_source
    for c in (*orig.cameras, orig.onboard):
        np.testing.assert_allclose(src.rig.camera(c.name).T_parent_cam, c.T_parent_cam, atol=1e-12)
        np.testing.assert_array_equal(src.rig.camera(c.name).model.dist, c.model.dist)
    assert src.attachments[tp.RIG_ATTACHMENT].decode() == src.rig.text  # the output embeds what was used


def _write_bag(path: Path, topics: list[tuple[str, str, dict]]) -> Path:
    from mcap_ros2.writer import Writer

    from sim.ros2msgs import DEFINITIONS

    with open(path, "wb") as f:
        w = Writer(f)
        sch = {k: w.register_msgdef(k, v) for k, v in DEFINITIONS.items()}
        for i, (topic, kind, msg) in enumerate(topics):
            w.write_message(topic, sch[kind], msg, log_time=i * 1_000_000, publish_time=i * 1_000_000)
        w.finish()
    return path


def _hdr(frame: str, i: int = 0) -> dict:
    return {"stamp": {"sec": 0, "nanosec": i * 1_000_000}, "frame_id": frame}


def _info(frame: str, k0: float = 400.0) -> dict:
    return {"header": _hdr(frame), "height": 480, "width": 640, "distortion_model": "plumb_bob", "d": [0.0] * 5,
            "k": [k0, 0, 320, 0, 400, 240, 0, 0, 1], "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
            "p": [k0, 0, 320, 0, 0, 400, 240, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _jpeg(frame: str, i: int) -> dict:
    ok, buf = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))
    return {"header": _hdr(frame, i), "format": "jpeg", "data": buf.tobytes()}


def test_bad_bags_are_one_line(vehicle_rig, tmp_path):
    imu = {"header": _hdr("base_link"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
           "orientation_covariance": [-1.0] + [0.0] * 8, "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.0},
           "angular_velocity_covariance": [0.0] * 9, "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.8},
           "linear_acceleration_covariance": [0.0] * 9}
    no_images = _write_bag(tmp_path / "noimg.mcap", [(tp.BAG_IMU, "sensor_msgs/msg/Imu", imu)])
    with pytest.raises(LogError, match=r"no image topic.*" + tp.BAG_IMU + r" \(sensor_msgs/msg/Imu\)"):
        open_log(no_images, vehicle_rig)
    uncal = _write_bag(tmp_path / "uncal.mcap", [("/ext1/camera_info", "sensor_msgs/msg/CameraInfo", _info("ext1", 0.0))]
                       + [("/ext1/image/compressed", "sensor_msgs/msg/CompressedImage", _jpeg("ext1", i)) for i in range(5)])
    with pytest.raises(LogError, match="camera ext1: its CameraInfo .* uncalibrated"):
        open_log(uncal, vehicle_rig)
    with pytest.raises(LogError, match=r"rig's cameras \(ext1, ext2, ext3, down\) match no image frame_id .*\(cam_a\)"):
        open_log(_write_bag(tmp_path / "names.mcap", [("/cam_a/image", "sensor_msgs/msg/CompressedImage",
                                                        _jpeg("cam_a", 0))]), DEFAULT_RIG)
    mono = {"header": _hdr("ext1"), "height": 4, "width": 4, "encoding": "mono8", "is_bigendian": 0, "step": 4,
            "data": bytes(16)}
    with pytest.raises(LogError, match="mono8: colour markers need colour images"):
        open_log(_write_bag(tmp_path / "mono.mcap", [("/ext1/image_raw", "sensor_msgs/msg/Image", mono)]), vehicle_rig)
    with pytest.raises(LogError, match="carries no uavtrack rig"):
        open_log(no_images)
    with pytest.raises(RigError, match="camera ext1: its pose is neither in .* nor in the log.s static transforms"):
        open_log(_write_bag(tmp_path / "one.mcap", [("/ext1/camera_info", "sensor_msgs/msg/CameraInfo", _info("ext1"))]
                            + [("/ext1/image/compressed", "sensor_msgs/msg/CompressedImage", _jpeg("ext1", i))
                               for i in range(5)]), vehicle_rig)
    # through the CLI: one line, exit 1, no traceback
    r = subprocess.run([sys.executable, "-m", "uavtrack.cli", "replay", str(no_images), "--rig", str(vehicle_rig),
                        "--out", str(tmp_path / "o.mcap")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr


def test_a_drivers_camera_info_per_image_reaches_the_output_once_a_second(tmp_path):
    """Camera drivers publish a CameraInfo with every image; a recording has one a second."""
    from mcap_ros2.writer import Writer

    from sim.ros2msgs import DEFINITIONS

    bag = tmp_path / "info30.mcap"
    with open(bag, "wb") as f:
        w = Writer(f)
        sch = {k: w.register_msgdef(k, v) for k, v in DEFINITIONS.items()}
        for i in range(90):  # 3 s at 30 Hz
            t = i * 33_333_333
            w.write_message("/ext1/camera_info", sch["sensor_msgs/msg/CameraInfo"], _info("ext1_optical_frame"),
                            log_time=t, publish_time=t)
            w.write_message("/ext1/image/compressed", sch["sensor_msgs/msg/CompressedImage"], _jpeg("ext1", i),
                            log_time=t, publish_time=t)
        w.finish()
    src = open_log(bag, DEFAULT_RIG)
    msgs = list(src.messages(ReadReport()))
    cal = [m.log_time_ns for m in msgs if m.topic == tp.cam_calibration("ext1")]
    assert len([m for m in msgs if m.topic == tp.cam_image("ext1")]) == 90
    assert len(cal) == 3 and np.all(np.diff(cal) >= 1_000_000_000)
    assert src.counts["camera_info_thinned"] == 87


def test_the_scan_reads_on_into_a_split_bags_next_file(tmp_path):
    """rosbag2 splits a recording by size or duration: what the scan looks for (CameraInfo,
    /tf_static) may first come in the second file."""
    import yaml

    from uavtrack.adapters.ros2bag import bag_files
    from uavtrack.logformat.source import _scan_bag

    folder = tmp_path / "split"
    folder.mkdir()
    _write_bag(folder / "split_0.mcap", [("/ext1/image/compressed", "sensor_msgs/msg/CompressedImage", _jpeg("ext1", i))
                                          for i in range(3)])
    _write_bag(folder / "split_1.mcap", [("/ext1/camera_info", "sensor_msgs/msg/CameraInfo", _info("ext1"))])
    (folder / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "version": 5, "storage_identifier": "mcap", "relative_file_paths": ["split_0.mcap", "split_1.mcap"]}}))
    sc = _scan_bag(bag_files(folder))
    assert "ext1" in sc.infos and sc.infos["ext1"][0] == "/ext1/camera_info"
