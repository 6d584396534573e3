"""Scenarios, trajectories and IMU: truth is smooth, attitude follows acceleration, the IMU reads physics."""

import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.imu import ImuModel, interval_sample
from sim.scenarios import builtin_names, load_scenario, parse_scenario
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


@settings(max_examples=30, deadline=None)
@given(t0=st.floats(1.0, 40.0), name=st.sampled_from(["cruise", "aggressive", "landing"]))
def test_interval_imu_sample_is_the_midpoint_motion_of_a_smooth_flight(t0, name):
    """The mean motion over 5 ms (what the closed loop's IMU reports, stamped at the interval's
    middle) is the trajectory's acceleration, body rate and attitude at the middle, to O(dt^2)."""
    tr = load_scenario(name).trajectory.sample(np.array([t0, t0 + 0.0025, t0 + 0.005]))
    s = interval_sample(t0, tr.v_world[0], tr.R_world_body[0], t0 + 0.005, tr.v_world[2], tr.R_world_body[2])
    assert np.allclose(s.a_world[0], tr.a_world[1], atol=2e-3)
    assert np.allclose(s.w_body[0], tr.w_body[1], atol=2e-3)
    assert np.allclose(s.R_world_body[0], tr.R_world_body[1], atol=2e-5)


def test_interval_imu_sample_carries_a_contact_impulse():
    """A touchdown stops the vehicle within one dynamics step: the interval's mean acceleration
    integrates to the whole velocity change (an instantaneous sample would read free descent),
    and the snap to level is in the mean body rate."""
    R0 = np.array([[1.0, 0, 0], [0, np.cos(0.02), -np.sin(0.02)], [0, np.sin(0.02), np.cos(0.02)]])
    s = interval_sample(12.0, np.array([0.01, 0.0, -0.17]), R0, 12.005, np.zeros(3), np.eye(3))
    assert np.allclose(s.a_world[0] * 0.005, [-0.01, 0.0, 0.17])
    assert np.allclose(s.w_body[0] * 0.005, [-0.02, 0.0, 0.0])
    with pytest.raises(ValueError):
        interval_sample(1.0, np.zeros(3), np.eye(3), 1.0, np.zeros(3), np.eye(3))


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


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-np.pi, np.pi),
       st.floats(-1.2, 1.2), st.floats(1.5, 4.0))
def test_the_wand_rods_cylinder_is_hit_where_a_ray_march_finds_it(a, b, c, yaw, pitch, dist):
    """sim.render._cylinder_hit (a wand's rod: radius r along x from -h to h, flat caps) against
    marching each ray in 0.05 mm steps: the same rays hit, at the same depth, and the normal's world
    z is the surface's there."""
    from scipy.spatial.transform import Rotation

    from sim.render import _cylinder_hit

    h, r = 0.3, 0.02
    R_body_cam = Rotation.from_euler("zyx", [yaw, pitch, a]).as_matrix()  # the camera's axes in the body
    o_b = -R_body_cam @ np.array([b * 0.1, c * 0.1, dist])  # the camera centre in the body: the rod in view
    x, y = np.meshgrid(np.linspace(-0.04, 0.04, 41), np.linspace(-0.04, 0.04, 41))
    zr = np.array([[0.0, np.sin(a), np.cos(a)]])  # some world z of the body axes (unit)
    hit, lam, nz = _cylinder_hit(x, y, R_body_cam[None], o_b[None], h, r, zr)
    assert hit.any()
    d = np.stack([x, y, np.ones_like(x)], -1) @ R_body_cam.T  # ray directions in the body (lam per unit camera z)
    t = np.arange(0.0, dist + 1.0, 5e-5)
    for i, j in [(i, j) for i in range(0, 41, 4) for j in range(0, 41, 4)]:
        p = o_b + t[:, None] * d[i, j]
        inside = (np.abs(p[:, 0]) <= h) & (p[:, 1] ** 2 + p[:, 2] ** 2 <= r * r)
        k = int(np.argmax(inside))
        if not inside.any():
            assert not hit[i, j]
            continue
        if not hit[i, j]:  # a graze the march catches within a step
            assert inside.sum() <= 3
            continue
        assert lam[i, j] == pytest.approx(t[k], abs=2e-4)
        q = o_b + lam[i, j] * d[i, j]
        on_side = abs(np.hypot(q[1], q[2]) - r) < 1e-6
        n = np.array([0.0, q[1], q[2]]) / r if on_side else np.array([np.sign(q[0]), 0.0, 0.0])
        assert nz[i, j] == pytest.approx(float(n @ zr[0]), abs=1e-6)


def test_a_wands_rod_goes_to_its_end_markers_or_past_them_or_beside_them():
    """The wand's rod is a cylinder from the first marker's centre to the last's (the built-in
    wand: it ends inside its end markers), or ``stick_overhang`` past each (a rod through every
    marker), or ``stick_offset`` beside them with a post from each marker's centre to it; the
    recording declares it."""
    from pathlib import Path

    from sim.record import wand_rig
    from uavtrack.rig import load_rig

    root = Path(__file__).resolve().parents[1]
    lab = load_rig(root / "rigs" / "lab.toml")
    sc = load_scenario(str(root / "sim" / "scenarios" / "wand.toml"))
    text = (root / "sim" / "scenarios" / "wand.toml").read_text()
    for overhang, offset in ((0.0, 0.0), (0.06, 0.0), (0.0, 0.04)):
        extra = f"stick_overhang = {overhang}\nstick_offset = {offset}\n"
        sc = parse_scenario(tomllib.loads(text.replace("[wand]\n", "[wand]\n" + extra)), "wand.toml")
        v = wand_rig(lab, sc).vehicle
        xs = v.marker_positions_body[:, 0]
        assert (sc.wand.stick_overhang, sc.wand.stick_offset) == (overhang, offset)
        assert len(v.rods) == (1 if offset == 0 else 1 + len(xs))
        p0, p1, r = v.rods[0]
        assert r == pytest.approx(sc.wand.stick_radius)
        assert np.allclose(p0, [xs.min() - overhang, -offset, 0.0]) and np.allclose(p1, [xs.max() + overhang, -offset, 0.0])
        for (q0, q1, _), x in zip(v.rods[1:], xs):  # the posts: from the rod to each marker's centre
            assert np.allclose(q0, [x, -offset, 0.0]) and np.allclose(q1, [x, 0.0, 0.0])
        assert np.all(v.body_radii < 1e-3)  # no airframe: the rod is the only thing besides the markers
