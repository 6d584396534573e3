"""Rig files: the default validates; every kind of bad file fails with one line naming file and key."""

import re
import subprocess
import sys

import numpy as np
import pytest

from uavtrack.errors import RigError
from uavtrack.frames import is_rotation
from uavtrack.rig import DEFAULT_RIG, coverage, load_rig

TEXT = DEFAULT_RIG.read_text()


def test_default_rig_loads():
    rig = load_rig()
    assert len(rig.cameras) == 3 and len(rig.vehicle.markers) >= 4
    for c in rig.cameras:
        assert is_rotation(c.T_parent_cam[:3, :3])
        # every external camera looks at the volume centre from above
        assert c.T_parent_cam[:3, 2] @ (np.array([0, 0, 1.0]) - c.T_parent_cam[:3, 3]) > 0
    cov = coverage(rig, step=0.5)
    assert cov["ge2"] > 0.8 and cov["all"] > 0.5


@pytest.mark.parametrize("old,new,key,problem", [
    ('fx = 460.0\n', '', "cameras[0].fx", "missing"),
    ('position = [3.6373, -2.1, 3.0]', 'position = [3.6373, -2.1]', "cameras[0].position", "shape"),
    ('[0.500000000,  0.387298335, -0.774596669]', '[0.600000000,  0.387298335, -0.774596669]',
     "cameras[0].rotation", "not a rotation"),
    ('marker_radius = 0.025', 'marker_radius = nan', "vehicle.marker_radius", "finite"),
    ('colour = "yellow"', 'colour = "purple"', "vehicle.markers[3].colour", "unknown colour"),
    ('cx = 321.5', 'cx = "middle"', "cameras[0].cx", "must be a number"),
    ('name = "lab"', 'name = "lab"\nbogus = 1', "bogus", "unknown key"),
    ('name = "lab"', 'name = "lab"\nonboard_imu_offset = "fix"', "onboard_imu_offset", "correct"),
])
def test_bad_rig_names_file_key_problem(tmp_path, old, new, key, problem):
    assert old in TEXT
    p = tmp_path / "bad.toml"
    p.write_text(TEXT.replace(old, new, 1))
    with pytest.raises(RigError) as e:
        load_rig(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(str(p)) and key in msg and problem in msg, msg


def test_not_toml_and_missing_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("this is [ not toml")
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(p)
    with pytest.raises(RigError, match="file not found"):
        load_rig(tmp_path / "nope.toml")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "uavtrack.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_rig_check_ok():
    r = run_cli("rig", "check", str(DEFAULT_RIG))
    assert r.returncode == 0, r.stderr
    m = re.search(r">=2 cameras ([\d.]+)%", r.stdout)
    assert m and float(m.group(1)) > 80


def test_cli_rig_check_bad_is_one_line_exit_1(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(TEXT.replace('colour = "yellow"', 'colour = "purple"'))
    r = run_cli("rig", "check", str(p))
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and "purple" in r.stderr
