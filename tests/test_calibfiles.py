"""Calibration files: OpenCV FileStorage, ROS camera_info and Kalibr camchain YAML read and written
(``uavtrack rig import`` / ``rig export``), against hand-written files in each tool's own layout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from uavtrack.adapters.calibfiles import read_calibration, write_opencv
from uavtrack.cli.rig import import_calibrations
from uavtrack.core.camera import CameraModel
from uavtrack.errors import RigError
from uavtrack.frames import invert_T
from uavtrack.rig import DEFAULT_RIG, load_rig

ROOT = Path(__file__).resolve().parents[1]
REALISTIC = ROOT / "rigs" / "lab_realistic.toml"

# camera_calibration_parsers' on-disk layout (what `ros2 run camera_calibration cameracalibrator` saves)
ROS_YAML = """image_width: 1280
image_height: 720
camera_name: ext2
camera_matrix:
  rows: 3
  cols: 3
  data: [912.5, 0, 640.2, 0, 911.8, 361.4, 0, 0, 1]
distortion_model: rational_polynomial
distortion_coefficients:
  rows: 1
  cols: 8
  data: [0.21, -0.05, 0.0004, -0.0002, 0.003, 0.55, -0.02, 0.01]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [912.5, 0, 640.2, 0, 0, 911.8, 361.4, 0, 0, 0, 1, 0]
"""

# Kalibr's camchain layout (kalibr_calibrate_cameras output), a fisheye pair
KALIBR_YAML = """cam0:
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [0.0034, 0.0071, -0.0049, 0.0012]
  distortion_model: equidistant
  intrinsics: [285.1, 285.9, 321.4, 242.8]
  resolution: [640, 480]
  rostopic: /ext1/image_raw
cam1:
  T_cn_cnm1:
  - [0.9999, -0.0099, 0.0093, -0.2003]
  - [0.0098, 0.9999, 0.0102, 0.0011]
  - [-0.0094, -0.0101, 0.9999, 0.0005]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [0.0031, 0.0069, -0.0045, 0.0011]
  distortion_model: equidistant
  intrinsics: [284.7, 285.3, 318.9, 239.6]
  resolution: [640, 480]
  rostopic: /ext2/image_raw
"""


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uavtrack.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


def test_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "ext2.yaml"
    p.write_text(ROS_YAML)
    (c,) = read_calibration(p)
    assert c.name == "ext2" and c.T_ref_cam is None
    m = c.model
    assert (m.width, m.height, m.distortion_model) == (1280, 720, "rational_polynomial")
    assert (m.fx, m.fy, m.cx, m.cy) == (912.5, 911.8, 640.2, 361.4)
    np.testing.assert_array_equal(m.dist, [0.21, -0.05, 0.0004, -0.0002, 0.003, 0.55, -0.02, 0.01])


def test_kalibr_chain_poses_compose_as_kalibr_defines_them(tmp_path):
    p = tmp_path / "camchain.yaml"
    p.write_text(KALIBR_YAML)
    c0, c1 = read_calibration(p)
    assert c0.model.distortion_model == c1.model.distortion_model == "equidistant"
    np.testing.assert_array_equal(c0.T_ref_cam, np.eye(4))
    # T_cn_cnm1 maps cam0 coordinates to cam1's: cam1's pose in cam0 is its inverse (orthonormalised)
    T = np.array([[0.9999, -0.0099, 0.0093, -0.2003], [0.0098, 0.9999, 0.0102, 0.0011],
                  [-0.0094, -0.0101, 0.9999, 0.0005], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(c1.T_ref_cam, invert_T(T), atol=2e-4)
    # anchored on the base rig's ext1: ext2 = ext1's pose times the chain's
    base = load_rig(DEFAULT_RIG)
    cals = import_calibrations([str(p)], base, {})
    assert set(cals) == {"ext1", "ext2"}  # named by their rostopic
    np.testing.assert_allclose(cals["ext2"].T_parent_cam, base.camera("ext1").T_parent_cam @ c1.T_ref_cam)


def test_opencv_filestorage_as_opencv_writes_it(tmp_path):
    # the layout of OpenCV's calibration sample (no name, no model: 5 coefficients are plumb_bob)
    p = tmp_path / "left.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[455.0, 0, 319.0], [0, 456.0, 241.0], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.2, 0.04, 0.001, -0.0005, 0.002]]))
    fs.write("avg_reprojection_error", 0.21)
    fs.release()
    (c,) = read_calibration(p)
    assert c.name == "left" and c.model.distortion_model == "plumb_bob" and c.T_ref_cam is None
    assert c.model.fy == 456.0
    # a 4-term file is plumb_bob (k1 k2 p1 p2) unless it is said to be cv2.fisheye's
    write_opencv(tmp_path / "fe.yml", "fe", CameraModel.from_params(640, 480, 300, 300, 320, 240, [0.1, 0, 0, 0], "equidistant"))
    assert read_calibration(tmp_path / "fe.yml")[0].model.distortion_model == "equidistant"  # it says so


@pytest.mark.parametrize("fmt", ["opencv", "ros", "kalibr"])
def test_export_then_import_gives_the_rig_back(tmp_path, fmt):
    rig_path = DEFAULT_RIG if fmt == "kalibr" else REALISTIC  # Kalibr's radtan has no k3
    r = _cli("rig", "export", str(rig_path), "--format", fmt, "--out-dir", str(tmp_path / "cal"))
    assert r.returncode == 0, r.stderr
    files = sorted(str(p) for p in (tmp_path / "cal").glob("*.yaml"))
    # into a base rig whose cameras differ (lab's intrinsics for the realistic export, and back)
    base = REALISTIC if rig_path == DEFAULT_RIG else DEFAULT_RIG
    r = _cli("rig", "import", *files, "--base", str(base), "--out", str(tmp_path / "new.toml"))
    assert r.returncode == 0, r.stderr
    want, got, b = load_rig(rig_path), load_rig(tmp_path / "new.toml"), load_rig(base)
    for cw in (*want.cameras, want.onboard) if fmt != "kalibr" else want.cameras:
        cg = got.camera(cw.name)
        np.testing.assert_allclose(cg.model.K, cw.model.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cg.model.dist, cw.model.dist, rtol=0, atol=1e-15)
        np.testing.assert_allclose(cg.T_parent_cam, cw.T_parent_cam, atol=1e-12)
        assert cg.gamma == b.camera(cw.name).gamma  # the base rig's camera settings are kept
    assert got.vehicle.marker_radius == b.vehicle.marker_radius


def test_import_renames_adds_and_orders(tmp_path):
    """Files for cameras the base rig does not have are added; another order works."""
    d = tmp_path / "cal"
    assert _cli("rig", "export", str(DEFAULT_RIG), "--format", "opencv", "--out-dir", str(d)).returncode == 0
    r = _cli("rig", "import", str(d / "ext3.yaml"), str(d / "ext1.yaml"), "--name", "ext3=ext4", "--base",
             str(DEFAULT_RIG), "--out", str(tmp_path / "four.toml"))
    assert r.returncode == 0, r.stderr
    rig = load_rig(tmp_path / "four.toml")
    assert [c.name for c in rig.cameras] == ["ext1", "ext2", "ext3", "ext4"]
    np.testing.assert_allclose(rig.camera("ext4").T_parent_cam, load_rig(DEFAULT_RIG).camera("ext3").T_parent_cam)


def test_bad_calibration_files_are_one_line(tmp_path, capsys):
    cases = {
        "unknown.yaml": "foo: 1\nbar: [1, 2]\n",
        "notyaml.yaml": "a: [1, 2\n",
        "uncal.yaml": ROS_YAML.replace("data: [912.5, 0, 640.2, 0, 911.8", "data: [0, 0, 640.2, 0, 911.8"),
        "prism.yaml": ROS_YAML.replace("rational_polynomial", "fov"),
        "omni.yaml": KALIBR_YAML.replace("camera_model: pinhole", "camera_model: omni", 1),
        "nopose.yaml": ROS_YAML.replace("camera_name: ext2", "camera_name: somewhere"),
    }
    want = {"unknown.yaml": "found a YAML mapping with keys bar, foo", "notyaml.yaml": "not valid YAML",
            "uncal.yaml": "uncalibrated", "prism.yaml": "distortion_model 'fov'", "omni.yaml": "omni",
            "nopose.yaml": "has no pose"}
    from uavtrack.cli import main

    for i, (name, text) in enumerate(cases.items()):
        (tmp_path / name).write_text(text)
        args = ("rig", "import", str(tmp_path / name), "--out", str(tmp_path / "x.toml"))
        if i == 0:  # through a shell once: one line, exit 1, no traceback
            r = _cli(*args)
            assert r.returncode == 1 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
            err = r.stderr
        else:  # the same handler in this process (the CLI's one-line error path)
            capsys.readouterr()
            assert main(list(args)) == 1
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "Traceback" not in err, err
        assert want[name] in err, (name, err)
        assert not (tmp_path / "x.toml").exists()
    with pytest.raises(RigError, match="file not found"):
        read_calibration(tmp_path / "missing.yaml")
