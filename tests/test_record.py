"""Recordings: the log contract, rendering truthfulness against the truth, determinism, bad input."""

import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from sim.record import record
from sim.scenarios import load_scenario
from uavtrack.adapters.mcaplog import read_messages, summary_topics
from uavtrack.logformat import iter_images, load_marker_truth, load_rig_from_log, load_truth
from uavtrack.core.detect import ColourSpec, detect_blobs
from uavtrack.frames import transform_points
from uavtrack.rig import load_rig
from uavtrack.logformat import topics as tp


def test_log_contract(cruise_log):
    topics = summary_topics(cruise_log)
    for cam in ("ext1", "ext2", "ext3", "down"):
        assert topics[tp.cam_image(cam)][0] == "foxglove.CompressedImage"
        assert topics[tp.cam_calibration(cam)][0] == "foxglove.CameraCalibration"
        assert topics[tp.cam_image(cam)][1] >= 4 * 30
    assert topics[tp.TF][0] == "foxglove.FrameTransform"
    assert topics[tp.TRUTH_POSE][0] == "foxglove.PoseInFrame"
    assert topics[tp.IMU][1] >= 4 * 200
    with open(cruise_log, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s.chunk_indexes and all(c.compression == "zstd" for c in s.chunk_indexes)
        names = {a.name for a in s.attachment_indexes}
        assert {"rig.toml", "scenario.toml"} <= names
        md = dict(next(iter(r.iter_metadata())).metadata)
        assert md["scenario"] == "cruise" and md["seed"] == "1"
    # the shared contract checker agrees
    checker = Path(__file__).resolve().parents[2] / "shared" / "tools" / "check_log.py"
    if checker.exists():
        r = subprocess.run([sys.executable, str(checker), str(cruise_log)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout


def test_images_are_stamped_at_the_camera_rate(cruise_log):
    times = {}
    for im in iter_images(cruise_log):
        times.setdefault(im.camera, []).append(im.t_ns)
    for cam, t in times.items():
        dt = np.diff(t)
        assert np.allclose(dt, 1e9 / 30, atol=1), cam
    assert times["down"][0] == int(0.011e9)  # the onboard camera is not synchronised with the rig


def test_rendered_marker_centroids_match_projected_truth(record_log):
    """Every visible, unoccluded marker blob lies within 0.25 px RMS of the projection of its centre,
    using only the calibration embedded in the log and the truth pose."""
    log = record_log("cruise", 4.0)
    rig = load_rig_from_log(log)
    truth = load_truth(log)
    vis = load_marker_truth(log)
    cols = {n: ColourSpec(n, c.rgb[::-1].astype(float), c.hsv_min, c.hsv_max) for n, c in rig.colours.items()}
    errs = []
    for im in iter_images(log, {"ext1", "ext2", "ext3"}):
        cam = rig.camera(im.camera)
        img = cv2.imdecode(np.frombuffer(im.jpeg, np.uint8), cv2.IMREAD_COLOR)
        T = truth.T_world_body[truth.index_at(im.t_ns)]
        assert truth.t_ns[truth.index_at(im.t_ns)] == im.t_ns  # truth exists at every exposure time
        uv = cam.model.project_world(cam.T_cam_parent, transform_points(T, rig.vehicle.marker_positions_body))
        for i, mk in enumerate(rig.vehicle.markers):
            info = vis[(im.camera, im.t_ns)][i]
            if info["visible_fraction"] < 0.999 or not info["in_frame"]:
                continue
            x, y = np.round(uv[i]).astype(int)
            blobs = detect_blobs(img, [cols[mk.colour]], roi=(x - 12, y - 12, x + 13, y + 13))
            assert blobs, f"marker {mk.name} not found in {im.camera} at {im.t_ns}"
            b = min(blobs, key=lambda b: np.linalg.norm(b.uv - uv[i]))
            errs.append(b.uv - uv[i])
    errs = np.array(errs)
    assert len(errs) > 1000
    rms = np.sqrt((errs**2).sum(1).mean())
    assert rms < 0.25, rms
    assert np.abs(errs.mean(0)).max() < 0.05  # and unbiased


def _messages(path):
    return [(m.topic, m.log_time_ns, m.data) for m in read_messages(path)]


def test_same_seed_same_messages_different_seed_different(record_log):
    a = _messages(record_log("hover", 1.0, seed=7))
    b = _messages(_rerecord("hover", 1.0, 7))  # again, in one worker process instead of two
    assert a == b
    c = _messages(record_log("hover", 1.0, seed=8))
    assert [x[:2] for x in a] == [x[:2] for x in c]
    assert a != c


def _rerecord(name, duration, seed):
    out = Path(tempfile.mkdtemp()) / "again.mcap"
    record(load_scenario(name, duration=duration), load_rig(), seed, out, workers=1, progress=False)
    return out


def test_blinded_camera_is_dark_and_marker_truth_says_so(record_log):
    log = record_log("occlusion", 11.5)
    vis = load_marker_truth(log)
    dark = [im for im in iter_images(log, {"ext2"}) if im.t_ns >= 8.2e9]
    assert dark
    for im in dark:
        img = cv2.imdecode(np.frombuffer(im.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.mean() < 15
        assert all(m["visible_fraction"] == 0 for m in vis[("ext2", im.t_ns)])


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "uavtrack.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "nope"], "unknown scenario 'nope'"),
    (["--rig", "/nonexistent/rig.toml"], "file not found"),
    (["--duration", "-1"], "--duration must be > 0"),
])
def test_record_bad_input_is_one_line_exit_1(tmp_path, args, needle):
    out = tmp_path / "x.mcap"
    r = run_cli("sim", "record", *args, "--out", str(out))
    assert r.returncode == 1, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    assert not out.exists() and not list(tmp_path.iterdir())


def test_record_unwritable_output_leaves_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    out = blocker / "x.mcap"
    r = run_cli("sim", "record", "--scenario", "hover", "--duration", "0.2", "--out", str(out))
    assert r.returncode == 1 and "cannot write" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_record_cli_writes_a_log(tmp_path):
    out = tmp_path / "h.mcap"
    r = run_cli("sim", "record", "--scenario", "hover", "--duration", "0.5", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.exists() and not (tmp_path / "h.mcap.part").exists()
    counts = Counter(m.topic for m in read_messages(out))
    assert counts[tp.cam_image("ext1")] == 16
