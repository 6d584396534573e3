"""The landing target on a car: board geometry and rendering, PnP against truth, the target filter,
the IBVS interaction matrix, the car's path and roof, the odometry's mask, and landing on the car."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.car import CarPath, CarSpec, car_boxes
from sim.render import OnboardRenderer
from sim.world import make_ground
from uavtrack.core.target import TargetFilter, layout, pad_in_world, pose_jacobian
from uavtrack.core.target_servo import TargetServo, TargetServoConfig, TargetView
from uavtrack.frames import invert_T, make_T, rot_z, skew, so3_exp, so3_log
from uavtrack.rig import DEFAULT_RIG, load_rig
from uavtrack.target_stage import TargetStage


@pytest.fixture(scope="module")
def rig():
    return load_rig(DEFAULT_RIG)


@pytest.fixture(scope="module")
def renderer(rig):
    rng = np.random.default_rng(7)
    r = OnboardRenderer(rig, make_ground(rng, rig, size_px=2048, size_m=8.0), rng)
    r.set_car(rig.target)
    return r


def _view(rig, renderer, h: float, rng: np.random.Generator, offset=(0.0, 0.0)):
    car = CarPath(CarSpec((0.5, -0.3, 20.0), ((5.0, 1.0, 0.1),)), rig.target.carrier[2])
    Tp = car.T_world_pad(1.0)
    R = rot_z(float(rng.uniform(-np.pi, np.pi))) @ so3_exp(rng.normal(0, 0.05, 3))
    Tb = make_T(R, Tp[:3, 3] + np.array([offset[0], offset[1], h + 0.04]))
    img = renderer.render([Tb], 1.0, rng, 1.0, pads=[Tp])
    return img, Tb, Tp


@pytest.mark.parametrize("h", [3.0, 1.5, 0.3])
def test_pnp_on_rendered_boards_meets_the_accuracy_and_its_covariance_is_honest(rig, renderer, h):
    """Rendered from 3 m, 1.5 m and 0.3 m above the board (only the small centre marker and parts of
    the large ones in view at 0.3 m): position error well under 2 cm, yaw under 1 deg, and the
    covariance neither overconfident (NEES) nor uselessly wide."""
    rng = np.random.default_rng([11, int(h * 10)])
    stage = TargetStage(rig)
    errs, nees = [], []
    for _ in range(8):
        img, Tb, Tp = _view(rig, renderer, h, rng)
        obs = stage._detect(0, img)
        assert obs is not None and obs.T_cam_pad is not None
        T_true = invert_T(Tb @ rig.onboard.T_parent_cam) @ Tp
        e = np.concatenate([so3_log(T_true[:3, :3] @ obs.T_cam_pad[:3, :3].T), obs.T_cam_pad[:3, 3] - T_true[:3, 3]])
        errs.append(e)
        nees.append(float(e @ np.linalg.solve(obs.cov_cam, e)))
    E = np.array(errs)
    assert np.sqrt(np.mean(np.sum(E[:, 3:] ** 2, 1))) < 0.02 * max(h / 3.0, 0.25)
    assert np.degrees(np.sqrt(np.mean(E[:, 2] ** 2))) < 1.0
    assert 0.05 < np.mean(nees) < 18.0  # 6 expected


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6), st.floats(0.5, 4.0))
def test_the_pose_jacobian_is_the_derivative_of_the_projection(d, z):
    R = so3_exp(np.array(d[:3]))
    t = np.array([d[3], d[4], z])
    _, X = layout(load_rig(DEFAULT_RIG).target)
    X = X.reshape(-1, 3)[:12]
    uv, J = pose_jacobian(R, t, X)
    h = 1e-6
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = h
        uv2, _ = pose_jacobian(so3_exp(dx[:3]) @ R, t + dx[3:], X)
        assert np.allclose((uv2 - uv).ravel() / h, J[:, k], atol=1e-4 * max(1.0, np.abs(J[:, k]).max()))


def test_the_target_filter_tracks_a_turning_car_coasts_and_loses_it():
    car = CarPath(CarSpec((0.0, 0.0, 0.0), ((3.0, 0.0, 0.0), (6.0, 2.0, 0.2), (4.0, 2.0, 0.0))), 1.45)
    f = TargetFilter()
    rng = np.random.default_rng(3)
    cov = np.diag([1e-5, 1e-5, 1e-4, 2.5e-5, 2.5e-5, 4e-5])
    verr = []
    for k in range(int(12.0 * 30)):
        t = k / 30
        T = car.T_world_pad(t)
        Tm = make_T(so3_exp(rng.normal(0, 0.005, 3)) @ T[:3, :3], T[:3, 3] + rng.normal(0, 0.005, 3))
        assert f.update(int(t * 1e9), Tm, cov) in ("init", "ok")
        if t > 5.0:
            verr.append(np.linalg.norm(f.predict(int(t * 1e9)).v_world - car.state(t)[2]))
    assert np.sqrt(np.mean(np.square(verr))) < 0.15
    t_end = int(12.0 * 1e9)
    assert f.predict(t_end + int(0.1e9)).status == "tracking"
    st_p = f.predict(t_end + int(0.5e9))
    assert st_p.status == "predicting"
    # coasting on the velocity: where the car would be (it drives straight at 2 m/s)
    assert np.linalg.norm(st_p.p_world - car.T_world_pad(12.5)[:3, 3]) < 0.1
    assert f.predict(t_end + int(2.0e9)).status == "lost"
    # an outlier is gated out; a lasting jump (the vehicle's estimate re-anchored) is followed
    T = car.T_world_pad(12.0)
    far = T.copy()
    far[:3, 3] += [0.5, 0.0, 0.0]
    t0 = t_end + int(0.033e9)
    assert f.update(t0, far, cov) == "rejected"
    assert f.update(t0 + int(0.033e9), far, cov) == "rejected"
    assert f.update(t0 + int(0.066e9), far, cov) == "jump"
    assert np.linalg.norm(f.predict(t0 + int(0.066e9)).p_world - far[:3, 3]) < 0.02


def test_the_target_filter_estimates_a_cars_acceleration_braking_and_turning():
    """The constant-acceleration model: while the car brakes at 1.5 m/s^2 and while it turns at
    2 m/s on a 5 m radius (0.8 m/s^2 centripetal), the filter's acceleration is that of the car,
    within the noise 5 mm detections at 30 Hz leave on it (~0.4 m/s^2 RMS at jerk_sigma 10)."""
    car = CarPath(CarSpec((0.0, 0.0, 0.0), ((4.0, 3.0, 0.0), (4.0, 0.0, 0.0), (2.0, 2.0, 0.0), (6.0, 2.0, 0.2)),
                          accel_max=1.5, start_speed=3.0), 1.45)
    f = TargetFilter()
    rng = np.random.default_rng(4)
    cov = np.diag([1e-5, 1e-5, 1e-4, 2.5e-5, 2.5e-5, 4e-5])
    err_brake, err_turn = [], []
    for k in range(int(16.0 * 30)):
        t = k / 30
        T = car.T_world_pad(t)
        f.update(int(t * 1e9), make_T(T[:3, :3], T[:3, 3] + rng.normal(0, 0.005, 3)), cov)
        a_true = (car.state(t + 0.01)[2] - car.state(t - 0.01)[2]) / 0.02
        a_est = f.predict(int(t * 1e9)).a_world
        if 4.6 <= t <= 5.4:  # braking from 3 m/s (2 s at 1.5 m/s^2, from 4 s)
            err_brake.append(np.linalg.norm(a_est[:2] - a_true[:2]))
        if 13.0 <= t <= 16.0:  # the steady turn
            err_turn.append(np.linalg.norm(a_est[:2] - a_true[:2]))
    assert np.sqrt(np.mean(np.square(err_brake))) < 0.5, err_brake  # 5 mm noise at 30 Hz: ~0.4 m/s^2 of it
    assert np.sqrt(np.mean(np.square(err_turn))) < 0.5, err_turn  # (a velocity-only model: 1.5 and 0.8)


def test_pad_in_world_carries_the_vehicle_attitude_through_the_lever_arm():
    T_wb = make_T(rot_z(0.3), np.array([1.0, 2.0, 4.0]))
    T_bc = load_rig(DEFAULT_RIG).onboard.T_parent_cam
    T_cp = make_T(np.eye(3), np.array([0.1, -0.2, 2.5]))
    cov_b = np.zeros((6, 6))
    cov_b[0, 0] = 1e-4  # roll 10 mrad
    T, rel, total = pad_in_world(T_wb, cov_b, T_bc, T_cp, np.zeros((6, 6)))
    r = T[:3, 3] - T_wb[:3, 3]
    J = -skew(r)[:, 0]  # d p_pad / d roll (world x)
    assert np.allclose(rel[3:, 3:], np.outer(J, J) * 1e-4, atol=1e-12)
    assert np.allclose(total, rel)


def test_ibvs_interaction_matrix_predicts_the_feature_motion():
    """The 4-DoF point interaction matrix of the level virtual camera against finite differences of
    the projection under a camera velocity (vx, vy, vz, wz)."""
    rng = np.random.default_rng(5)
    P = np.column_stack([rng.uniform(-0.5, 0.5, (10, 2)), rng.uniform(1.5, 3.0, 10)])  # camera frame
    v = np.array([0.3, -0.2, 0.4])
    wz = 0.25
    h = 1e-6
    # the scene moves by -v and rotates by -wz in the camera frame
    P2 = (P - v * h) @ so3_exp(np.array([0.0, 0.0, -wz * h])).T
    s, s2 = P[:, :2] / P[:, 2:], P2[:, :2] / P2[:, 2:]
    x, y, Z = s[:, 0], s[:, 1], P[:, 2]
    ds = np.column_stack([-v[0] / Z + x * v[2] / Z + y * wz, -v[1] / Z + y * v[2] / Z - x * wz])
    assert np.allclose((s2 - s) / h, ds, atol=1e-5)


def test_ibvs_and_pbvs_agree_on_the_direction_to_the_goal(rig):
    """At the goal both laws command the target's velocity; off it, both command towards it."""
    from uavtrack.core.target import TargetState

    T_bc = rig.onboard.T_parent_cam
    pad = np.array([2.0, 1.0, 1.45])
    tg = TargetState(0, "tracking", pad.copy(), np.array([1.0, 0.0, 0.0]), 0.0, 0.0, np.eye(8) * 1e-4, 0.0)
    _, X = layout(rig.target)
    X = X.reshape(-1, 3)
    out = {}
    for law in ("pbvs", "ibvs"):
        for name, off in (("at", np.zeros(3)), ("off", np.array([0.4, -0.3, 0.5]))):
            ctl = TargetServo(T_bc, rig.vehicle.rest_height, "follow", TargetServoConfig(law=law))
            ctl.start_landing(0, True)
            Tb = make_T(np.eye(3), pad + np.array([-0.5, 0.0, 3.0]) + off)
            T_cp = invert_T(Tb @ T_bc) @ make_T(np.eye(3), pad)
            Pc = X @ T_cp[:3, :3].T + T_cp[:3, 3]
            ctl.observe(tg, TargetView(0, Pc[:, :2] / Pc[:, 2:], X, T_cp))
            for k in range(2):  # the second step: past the rate limit's first step
                cmd = ctl.update(k * 10**9, Tb, np.eye(6) * 1e-6, True, velocity=np.array([1.0, 0.0, 0.0]))
            out[(law, name)] = cmd.v_world
    for law in ("pbvs", "ibvs"):
        assert np.allclose(out[(law, "at")], [1.0, 0.0, 0.0], atol=0.05)
        fb = out[(law, "off")] - [1.0, 0.0, 0.0]
        assert fb @ -np.array([0.4, -0.3, 0.5]) > 0.5 * np.linalg.norm(fb) * np.linalg.norm([0.4, -0.3, 0.5])


def test_the_car_drives_its_legs_and_offers_its_roof(rig):
    car = CarPath(CarSpec((0.0, 0.0, 90.0), ((2.0, 0.0, 0.0), (20.0, 2.0, 0.25), (5.0, 0.0, 0.0))), 1.45)
    assert np.allclose(car.state(1.0)[2], 0.0)
    # on the curve: yaw rate = v kappa; the path's radius 1 / kappa
    _, _, v, w = car.state(15.0)
    assert np.linalg.norm(v) == pytest.approx(2.0, abs=1e-3) and w == pytest.approx(0.5, abs=1e-3)
    assert np.linalg.norm(car.state(26.5)[2]) < 1e-6  # stopped
    p, h, _, _ = car.state(10.0)
    hit = car.surface(10.0, p + np.array([0.0, 0.0, 3.0]), rig.target)
    assert hit is not None and hit[2] == "roof" and hit[0] == pytest.approx(1.45)
    (cab_lo, cab_hi), (body_lo, body_hi) = car_boxes(rig.target)
    front = p + rot_z(h) @ np.array([(cab_hi[0] + body_hi[0]) / 2, 0.0, 0.0])
    hit = car.surface(10.0, front, rig.target)
    assert hit is not None and hit[2] == "body" and hit[0] < 1.45
    assert car.surface(10.0, p + rot_z(h) @ np.array([0.0, 3.0, 0.0]), rig.target) is None


def test_the_odometry_mask_covers_the_car(rig, renderer):
    """The ground mask from the tracked board hides every pixel of the rendered car (the odometry
    measures only the static ground)."""
    rng = np.random.default_rng(2)
    stage = TargetStage(rig)
    img, Tb, Tp = _view(rig, renderer, 2.0, rng, offset=(0.6, 0.4))
    obs = stage.step(0, img, Tb, np.eye(6) * 1e-8)
    assert obs.detected and obs.state.status == "tracking"
    mask = stage.ground_mask(0, Tb)
    ground_only = renderer.render([Tb], 1.0, np.random.default_rng(2), 0.0)
    with_car = renderer.render([Tb], 1.0, np.random.default_rng(2), 0.0, pads=[Tp])
    car_px = np.abs(with_car.astype(int) - ground_only.astype(int)) > 20
    assert car_px.sum() > 10000
    assert np.all(mask[car_px] == 0)
    assert 0.2 < np.mean(mask == 255) < 0.95


def test_a_target_mission_needs_a_car_and_a_target(tmp_path: Path):
    r = subprocess.run([sys.executable, "-m", "uavtrack.cli", "fly", "--scenario", "landing", "--mission", "follow",
                        "--out", str(tmp_path / "f.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no [car]" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_landing_on_a_moving_car(tmp_path: Path, rig):
    """The closed loop on the onboard camera alone: acquire the board on a car driving at 1 m/s,
    follow, descend inside the cone, flare, touch down on the board."""
    from sim.fly import fly
    from sim.scenarios import load_scenario

    r = fly(load_scenario("land_on_car"), rig, 2, tmp_path / "car.mcap", mission="land_car", duration=22.0,
            progress=False)
    assert r.final_state == "done", r.events
    td = r.touchdown
    assert td is not None and td["surface"] == "roof" and td["on_board"]
    assert td["xy_error_m"] < 0.05 and abs(td["vz_m_s"]) <= 0.3 and td["v_xy_rel_m_s"] < 0.2
    # the report draws the servoing (the board in the image, the camera's path over it)
    from uavtrack.report import load_run, plots

    flown = load_run(tmp_path / "car.mcap")
    assert plots(flown)["target_servo"][:4] == b"\x89PNG"
    # a replay of the flight's log runs its target stage (the mission from the log's metadata):
    # the same detections, the car masked out of the odometry as in the flight (without the mask,
    # 289 odometry motions were gated and the fused position went metres off)
    from uavtrack.replay import ReplayOptions, replay

    res = replay(tmp_path / "car.mcap", tmp_path / "replayed.mcap", ReplayOptions(progress=False))
    assert res.mission == "land_car" and res.counts["target"]["detected"] > 400, res.counts.get("target")
    assert res.counts["odometry"]["target_fills_view"] > 100
    assert res.counts["fusion"].get("odom_gated", 0) < 20, res.counts["fusion"]
    again = load_run(tmp_path / "replayed.mcap")
    a = {j["timestamp_ns"]: j for j in flown.target["states"]}
    b = {j["timestamp_ns"]: j for j in again.target["states"]}
    assert a.keys() == b.keys()
    seen = [t for t in a if a[t]["detected"]]
    assert len(seen) > 400 and all(b[t]["detected"] for t in seen)
    assert max(float(np.abs(np.subtract(a[t]["t_cam_pad"], b[t]["t_cam_pad"])).max()) for t in seen) < 1e-9
    # in the world through the fused vehicle pose, which the replay fuses in stamp order (the
    # flight as the images arrived): 1.8 mm at most, against the board's 13 cm RMSE over the run
    assert max(float(np.abs(np.subtract(a[t]["position"], b[t]["position"])).max()) for t in seen) < 5e-3
    # the library's run over a log does the same (the mission from its metadata)
    from uavtrack.pipeline import run_log

    rl = run_log(tmp_path / "car.mcap", fusion="ekf")
    assert rl.counts["target"]["detected"] > 400 and rl.counts["fusion"].get("odom_gated", 0) < 20, rl.counts


def test_the_companion_hands_the_car_landing_to_the_autopilots_precision_landing(tmp_path: Path, rig):
    """--landing autopilot: the companion follows until over the board, streams LANDING_TARGET at
    the camera rate and hands over (NAV_LAND, precision mode required); the mock's precland takes
    the descent over the moving car. (The whole landing on a target moving at 1 m/s:
    tests/test_autopilot.py; on the car, 10 seeds: benchmarks/follow.py, land_precland.)"""
    from sim.fly import fly
    from sim.scenarios import load_scenario
    from uavtrack.adapters.mcaplog import summary_topics
    from uavtrack.logformat import topics as tp

    out = tmp_path / "pl.mcap"
    r = fly(load_scenario("land_on_car"), rig, 2, out, mission="land_car", landing="autopilot", duration=8.0,
            progress=False)
    texts = [t for _, _, t in r.events]
    assert "follow->precland" in texts and "mode precland" in texts, texts
    assert any("-> descend_above_target" in t for t in texts), texts
    assert r.touchdown is None  # still descending over the car at 8 s, nothing touched
    topics = summary_topics(out)
    assert topics[tp.mavlink_decoded("LANDING_TARGET")][1] > 150  # ~30 Hz while the board is in view
