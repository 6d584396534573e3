"""Scenarios, trajectories and IMU: truth is smooth, attitude follows acceleration, the IMU reads physics."""

import numpy as np
import pytest

from sim.imu import ImuModel
from sim.scenarios import builtin_names, load_scenario
from sim.trajectory import GRAVITY
from uavtrack.errors import ScenarioError

REQUIRED = {"takeoff", "cruise", "landing", "hover", "occlusion", "fov_exit", "lighting", "distractors", "aggressive"}


def test_all_required_scenarios_exist_and_load():
    assert REQUIRED <= set(builtin_names())
    for n in builtin_names():
        s = load_scenario(n)
        assert s.duration > 0 and s.phases


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_trajectory_is_c2_and_derivatives_are_consistent(name):
    s = load_scenario(name)
    dt = 1e-3
    t = np.arange(0.0, s.duration, dt)
    tr = s.trajectory.sample(t)
    # velocity is the derivative of position, acceleration of velocity (central differences)
    v_fd = (tr.p_world_body[2:] - tr.p_world_body[:-2]) / (2 * dt)
    a_fd = (tr.v_world[2:] - tr.v_world[:-2]) / (2 * dt)
    assert np.abs(v_fd - tr.v_world[1:-1]).max() < 1e-3
    assert np.abs(a_fd - tr.a_world[1:-1]).max() < 2e-2
    # continuity: no jumps in velocity or acceleration from one ms to the next
    assert np.abs(np.diff(tr.v_world, axis=0)).max() < 0.05
    assert np.abs(np.diff(tr.a_world, axis=0)).max() < 0.5


@pytest.mark.parametrize("name", ["cruise", "aggressive"])
def test_tilt_follows_acceleration(name):
    s = load_scenario(name)
    tr = s.trajectory.sample(np.linspace(1, s.duration - 1, 500))
    thrust = tr.a_world + [0, 0, GRAVITY]
    zb = tr.R_world_body[:, :, 2]
    cos = np.sum(zb * thrust, axis=1) / np.linalg.norm(thrust, axis=1)
    assert cos.min() > 1 - 1e-9
    if name == "aggressive":
        tilt = np.degrees(np.arccos(tr.R_world_body[:, 2, 2]))
        assert tilt.max() > 15


def test_landing_touches_down_on_the_pad_and_never_below():
    s = load_scenario("landing")
    tr = s.trajectory.sample(np.linspace(0, s.duration, 6001))
    assert tr.p_world_body[:, 2].min() >= 0.12 - 1e-9
    assert np.linalg.norm(tr.p_world_body[-1] - [0, 0, 0.12]) < 1e-9
    assert s.phase_at(30.0) == "landing"


def test_imu_at_rest_reads_gravity_up_and_zero_rate():
    s = load_scenario("takeoff")
    tr = s.trajectory.sample(np.arange(0, 2.0, 0.005))  # on the ground for the first 3 s
    gyro, accel = ImuModel(s.noise, np.random.default_rng(0)).measure(tr, 0.005)
    assert np.allclose(accel.mean(0), [0, 0, GRAVITY], atol=0.1)
    assert np.allclose(gyro.mean(0), 0, atol=0.01)
    assert 0.5 * s.noise.accel_sigma < accel.std(0).mean() < 2 * s.noise.accel_sigma


def test_unknown_and_bad_scenarios_fail_with_one_line(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        load_scenario("nope")
    p = tmp_path / "s.toml"
    p.write_text('name = "x"\nduration_s = 5\n[trajectory]\ntype = "waypoints"\nwaypoints = [[0, 0, 0, 1, 0]]\n')
    with pytest.raises(ScenarioError) as e:
        load_scenario(str(p))
    assert "trajectory.waypoints" in str(e.value) and "\n" not in str(e.value)
    p.write_text('name = "x"\nduration_s = 5\n[trajectory]\ntype = "spiral"\n')
    with pytest.raises(ScenarioError, match="trajectory.type: unknown trajectory type 'spiral'"):
        load_scenario(str(p))


def test_user_scenario_file_with_events(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("""
name = "mine"
duration_s = 4.0
[trajectory]
type = "waypoints"
waypoints = [[0, 0, 0, 1, 0], [4, 1, 0, 1.5, 90]]
[noise]
pixel_scale = 0.5
[[events]]
type = "blind"
camera = "ext2"
t0 = 1.0
t1 = 2.0
[[events]]
type = "gain_ramp"
t0 = 0.0
t1 = 4.0
start = 1.0
end = 0.5
[[phases]]
t0 = 0
t1 = 4
name = "cruise"
""")
    s = load_scenario(str(p))
    assert s.blinded("ext2", 1.5) and not s.blinded("ext2", 2.5) and not s.blinded("ext1", 1.5)
    assert s.gain(2.0) == pytest.approx(0.75)
    assert s.noise.pixel_scale == 0.5
