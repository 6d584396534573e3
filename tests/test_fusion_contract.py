"""The fusion back-end contract (uavtrack/fusion/contract.py), the same cases against both back ends."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, strategies as st

from test_graph import nees, run_backend, synthetic
from uavtrack.fusion import FusionBackend, FusionPolicy, ImuBuffer, make_fusion
from uavtrack.frames import make_T, so3_exp, so3_log
from uavtrack.model import FusedEstimate

WHITE = FusionPolicy(rig_cov_inflation=1.0, rig_cov_inflation_rot=1.0)  # the synthetic noise is white
BACKENDS = ["ekf", "graph"]


@pytest.fixture(scope="module")
def data():
    return synthetic(6.0, np.random.default_rng(5))


def feed(fu, imu, meas, cov, upto: int, predict_at: list[int] | None = None):
    """Measurements[:upto] with the IMU buffered 40 ms ahead; ``predict_at``: extra predict() calls
    (ns after each measurement) made along the way."""
    j = 0
    for t, T, _ in meas[:upto]:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        fu.update_pose(t, T, cov)
        for dt in predict_at or []:
            fu.predict(t + dt)
    return fu


@pytest.mark.parametrize("name", BACKENDS)
def test_backend_satisfies_the_protocol(name: str) -> None:
    fu = make_fusion(name, WHITE)
    assert isinstance(fu, FusionBackend)
    assert not fu.initialised and fu.t_ns is None
    e = fu.predict(123)
    assert isinstance(e, FusedEstimate) and not e.valid and e.t_ns == 123


@pytest.mark.parametrize("name", BACKENDS)
def test_predict_has_no_side_effects(name: str, data) -> None:
    imu, meas, cov = data
    a = feed(make_fusion(name, WHITE), imu, meas, cov, 90)
    # the same inputs, with predictions between the IMU samples and past the measurement asked for
    b = feed(make_fusion(name, WHITE), imu, meas, cov, 90, predict_at=[1_234_567, 17_000_000, 2_500_000])
    t = meas[89][0] + 20_000_000
    ea, eb = a.predict(t), b.predict(t)
    assert np.array_equal(ea.T_world_body, eb.T_world_body)
    assert np.array_equal(ea.cov, eb.cov) and np.array_equal(ea.velocity, eb.velocity)
    assert a.t_ns == b.t_ns == meas[89][0]
    # asking twice gives the same answer
    assert np.array_equal(b.predict(t).T_world_body, eb.T_world_body)


@pytest.mark.parametrize("name", BACKENDS)
def test_measurements_at_their_own_times(name: str, data) -> None:
    """A pose stamped between IMU samples (an unsynchronised camera) is applied at its own time;
    one older than the state is refused as late and counted."""
    imu, meas, cov = data
    fu = feed(make_fusion(name, WHITE), imu, meas, cov, 60)
    t_last = meas[59][0]
    t_odd = t_last + 11_111_111  # not on the IMU's 5 ms grid
    from sim.scenarios import load_scenario

    s = load_scenario("cruise", duration=6.0).trajectory.sample(np.array([t_odd * 1e-9]))
    T = make_T(s.R_world_body[0], s.p_world_body[0])
    assert fu.update_pose(t_odd, T, cov) == "ok"
    assert fu.t_ns == t_odd
    e = fu.predict(t_odd)
    assert np.linalg.norm(e.T_world_body[:3, 3] - T[:3, 3]) < 3e-3
    assert fu.update_pose(t_last, meas[59][1], cov) == "late" and fu.counts["late"] == 1


@pytest.mark.parametrize("name", BACKENDS)
def test_covariances_are_consistent_nees(name: str) -> None:
    """On white synthetic noise the back ends' pose covariances are honest: mean NEES of rotation and
    position near 3 (3 dof each), within generous bounds for the autocorrelated errors."""
    imu, meas, cov = synthetic(12.0, np.random.default_rng(8))
    res = run_backend(make_fusion(name, WHITE), imu, meas, cov)[60:]
    nr, npos = nees(res)
    assert 1.0 < nr < 6.0 and 1.0 < npos < 6.0, (nr, npos)


@pytest.mark.parametrize("name", BACKENDS)
def test_bad_inputs_are_refused_and_counted(name: str, data) -> None:
    imu, meas, cov = data
    fu = feed(make_fusion(name, WHITE), imu, meas, cov, 10)
    t = meas[10][0]
    assert fu.update_pose(t, meas[10][1], np.full((6, 6), np.nan)) == "invalid"
    assert fu.update_pose(t, meas[10][1], -np.eye(6)) == "invalid"
    fu.add_imu(t + 1, np.array([np.nan, 0, 0]), np.zeros(3))
    fu.add_imu(0, np.zeros(3), np.zeros(3))  # out of order
    assert fu.counts["invalid"] == 2 and fu.counts["imu_nan"] == 1 and fu.counts["imu_out_of_order"] == 1


@pytest.mark.parametrize("name", BACKENDS)
def test_reanchors_on_a_consistent_precise_rig(name: str, data) -> None:
    """The same policy in both: after ``reanchor_after`` consecutive gated precise rig poses the
    state restarts on the rig (a 20 cm jump the gate refuses)."""
    imu, meas, cov = data
    pol = FusionPolicy(rig_cov_inflation=1.0, rig_cov_inflation_rot=1.0, reanchor_after=5)
    fu = make_fusion(name, pol)
    feed(fu, imu, meas, cov, 40)
    j = next(i for i, x in enumerate(imu) if x[0] > meas[39][0] + 40_000_000)
    status = []
    for t, _, Tt in meas[40:50]:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        T = Tt.copy()
        T[:3, 3] += [0.2, 0, 0]
        status.append(fu.update_pose(t, T, cov))
    assert status[:4] == ["gated"] * 4 and status[4] == "reanchored", status
    assert fu.counts["reanchored"] == 1
    e = fu.predict(meas[49][0])
    assert abs(e.T_world_body[0, 3] - meas[49][2][0, 3] - 0.2) < 0.01


@pytest.mark.parametrize("name", BACKENDS)
def test_odometry_is_not_fused_while_the_precise_rig_is_present(name: str, data) -> None:
    imu, meas, cov = data
    fu = feed(make_fusion(name, WHITE), imu, meas, cov, 30)
    t0 = meas[29][0]
    assert fu.clone_at(t0)
    t1 = t0 + 20_000_000
    assert fu.update_relative(t0, t1, np.eye(4), np.eye(6) * 1e-6) == "rig"
    assert fu.counts["odom_rig_present"] == 1
    assert fu.update_relative(t0 - 1, t1, np.eye(4), np.eye(6) * 1e-6) == "no_clone"


@pytest.mark.parametrize("name", BACKENDS)
def test_odometry_gated_again_and_again_is_fused_inflated(name: str, data) -> None:
    """With the rig gone the odometry is the only aid: motions that the gate refuses
    ``odom_inflate_after`` times in a row are then fused with an inflated covariance (a 5 cm
    disagreement is taken, and later motions agree again), never refused for ever."""
    imu, meas, cov = data
    fu = feed(make_fusion(name, WHITE), imu, meas, cov, 30)
    t0, T0 = meas[29][0], meas[29][2]
    assert fu.clone_at(t0)
    j = next(i for i, x in enumerate(imu) if x[0] > t0 + 40_000_000)
    status = []
    for t, _, Tt in meas[33:60:3]:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        T_rel = np.linalg.inv(T0) @ Tt
        T_rel[:3, 3] += [0.05, 0.0, 0.0]  # the odometry disagrees with the IMU's motion by 5 cm
        status.append(fu.update_relative(t0, t, T_rel, np.eye(6) * 1e-8))
    assert status[:3] == ["gated", "gated", "inflated"], status
    assert set(status[3:]) <= {"ok", "inflated"}, status
    assert fu.counts["odom_inflated_updates"] >= 1
    e = fu.predict(meas[57][0])
    expected = meas[57][2][:3, 3] + T0[:3, :3] @ np.array([0.05, 0.0, 0.0])
    assert np.linalg.norm(e.T_world_body[:3, 3] - expected) < 0.02


def test_both_back_ends_agree(data) -> None:
    """filterpy EKF vs gtsam smoother on the same inputs: the same track within a few sigma."""
    imu, meas, cov = data
    a = run_backend(make_fusion("ekf", WHITE), imu, meas, cov)[30:]
    b = run_backend(make_fusion("graph", WHITE), imu, meas, cov)[30:]
    d = np.array([np.linalg.norm(x.T_world_body[:3, 3] - y.T_world_body[:3, 3]) for (x, _), (y, _) in zip(a, b)])
    assert np.sqrt(np.mean(d**2)) < 1e-3 and a[-1][0].sources == b[-1][0].sources == ("imu", "rig")


# -- the one IMU integration rule ---------------------------------------------------------------------
def _buffer(ts, rates):
    b = ImuBuffer()
    c: Counter = Counter()
    for t, w in zip(ts, rates):
        b.add(int(t), np.array([w, 0.0, 0.0]), np.array([0.0, 0.0, 9.8]), c)
    return b


@given(st.lists(st.floats(-2, 2), min_size=3, max_size=30), st.integers(0, 4_999_999), st.integers(1, 200_000_000))
def test_imu_intervals_midpoint_rule(rates, start_off, span) -> None:
    """The intervals cover [t_from, t_to] exactly (up to the newest sample), use the mean of the two
    samples around each interval, and reading them without consuming leaves the buffer as it was."""
    ts = np.arange(len(rates)) * 5_000_000
    b = _buffer(ts, rates)
    b.last = (np.array([rates[0], 0.0, 0.0]), np.zeros(3))
    t_from, t_to = int(start_off), int(start_off) + span
    n_before = len(b.samples)
    steps, t_reached = b.intervals(t_from, t_to, consume=False)
    assert len(b.samples) == n_before
    assert t_reached == t_to  # the newest sample is held over a remainder
    assert sum(dt for _, _, dt in steps) == pytest.approx((t_to - t_from) * 1e-9, abs=1e-12)
    # the rule: the mean of the two samples over every part of an interval, the remainder's
    # included when the sample after t_to has come; past the newest sample it is held
    got = sum(g[0] * dt for g, _, dt in steps)
    want = 0.0
    k_last = int(np.searchsorted(ts, t_to, side="right")) - 1
    for k in range(1, k_last + 1):
        overlap = max(0, ts[k] - max(t_from, ts[k - 1]))
        want += 0.5 * (rates[k - 1] + rates[k]) * overlap * 1e-9
    held = rates[k_last] if k_last + 1 >= len(rates) else 0.5 * (rates[k_last] + rates[k_last + 1])
    want += held * (t_to - max(t_from, ts[k_last])) * 1e-9
    assert got == pytest.approx(want, abs=1e-9)
    steps2, _ = b.intervals(t_from, t_to, consume=True)
    assert [s[2] for s in steps2] == [s[2] for s in steps]
    assert all(t > t_to for t, _, _ in b.samples)


@given(st.lists(st.floats(-50, 50), min_size=4, max_size=30), st.lists(st.integers(1, 140_000_000), min_size=1,
                                                                         max_size=12))
def test_imu_integral_does_not_depend_on_where_measurements_split_it(rates, cuts) -> None:
    """Integrated in one go or in pieces split at the measurements' times (consumed each time), the
    samples' integral is the same while they cover the span: a one-sample impulse (a touchdown)
    counts once (the held earlier sample counted it up to twice)."""
    ts = np.arange(len(rates)) * 5_000_000
    t_end = int(ts[-1])
    whole, _ = _buffer(ts, rates).intervals(0, t_end, consume=True)
    b = _buffer(ts, rates)
    pieces, t = [], 0
    for c in sorted({min(c, t_end) for c in cuts} | {t_end}):
        if c > t:
            steps, t = b.intervals(t, c, consume=True)
            pieces += steps
    assert sum(g[0] * dt for g, _, dt in pieces) == pytest.approx(sum(g[0] * dt for g, _, dt in whole), abs=1e-9)


def test_rig_gate_warning_names_refused_rig_poses_and_reanchorings() -> None:
    """A run whose fusion re-anchored on the rig, or whose gate refused over 2 % (and 10) of the rig
    poses, says so in one line (uavtrack fly's landing from its own start, seed 1, while the
    simulated IMU missed the touchdown's impulse: 15 of 450 and one re-anchoring after touchdown,
    white; 95 of 750 and six with --rig-errors markov); a few refusals (a lab run's 0-8 of 600)
    say nothing."""
    from uavtrack.fusion import rig_gate_warning

    assert rig_gate_warning({"gated": 8, "updates": 592}) is None
    assert rig_gate_warning({}) is None
    w = rig_gate_warning({"gated": 15, "updates": 435, "reanchored": 1})
    assert w is not None and "15 of 450 rig poses" in w and "1 times" in w and "markov" not in w
    assert rig_gate_warning({"gated": 20, "updates": 580}) is not None  # 3.3 %, no re-anchoring
    assert "white share" in rig_gate_warning({"gated": 95, "updates": 655, "reanchored": 6}, markov=True)


def test_inflate_observed_gives_an_unobserved_motion_no_information() -> None:
    """A full-rank covariance is inflated as before; one with a null direction (a two-marker pose's
    pseudo-inverse) keeps that motion unobserved after the per-block factors, with the
    information of the other motions as the factors make it."""
    from uavtrack.fusion.contract import UNOBSERVED_VAR, inflate, inflate_observed, unobserved_motions, valid_pose_cov

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    full = A @ A.T * 1e-6 + np.diag([1e-6] * 3 + [1e-7] * 3)
    assert np.allclose(inflate_observed(full, 5.0, 100.0), inflate(full, 5.0, 100.0), rtol=1e-12, atol=0)
    v0 = np.array([0.9, 0.1, 0.0, 0.0, 0.3, -0.2])
    v0 /= np.linalg.norm(v0)
    B = rng.normal(size=(6, 5))
    B -= np.outer(v0, v0 @ B)  # information of rank 5, blind to v0
    info = B @ B.T * 1e6
    cov5 = np.linalg.pinv(info, hermitian=True)  # what the tracker reports: zero variance along v0
    assert valid_pose_cov(cov5) and unobserved_motions(cov5).shape == (6, 1)
    out = inflate_observed(cov5, 5.0, 100.0)
    assert np.all(np.linalg.eigvalsh(out) > 0)
    assert np.isclose(v0 @ out @ v0, UNOBSERVED_VAR, rtol=1e-6)
    info_out = np.linalg.inv(out)
    assert abs(v0 @ info_out @ v0) < 1.01 / UNOBSERVED_VAR  # no information about the unobserved motion
    Q = np.eye(6) - np.outer(v0, v0)
    d = 1.0 / np.sqrt(np.r_[[100.0] * 3, [5.0] * 3])
    expect = Q @ (info * np.outer(d, d)) @ Q
    assert np.allclose(Q @ info_out @ Q, expect, rtol=1e-6, atol=1e-6 * np.abs(expect).max())
    assert not valid_pose_cov(-np.eye(6)) and not valid_pose_cov(np.full((6, 6), np.nan))


@pytest.mark.parametrize("name", BACKENDS)
def test_a_pose_blind_to_a_turn_does_not_set_it(name: str, data) -> None:
    """Rig poses whose covariance has (almost) no variance along a turn about the world x axis,
    as the tracker's two-marker poses have about the line through the markers, and which are 2 deg
    off about that axis: the fused attitude keeps its own roll (the gyro's), and its roll variance
    does not collapse onto the pose's."""
    imu, meas, cov = data
    fu = feed(make_fusion(name, WHITE), imu, meas, cov, 90)
    j = next(k for k, s in enumerate(imu) if s[0] > meas[89][0] + 40_000_000)
    P0 = fu.predict(meas[89][0]).cov[0, 0]
    blind = cov.copy()
    blind[0, :] = blind[:, 0] = 0.0
    blind[0, 0] = 1e-20  # the pseudo-inverse's round-off: positive, far under the rest
    turn = so3_exp(np.array([np.radians(2.0), 0.0, 0.0]))
    for t, T, Tt in meas[90:120]:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        T_off = T.copy()
        T_off[:3, :3] = turn @ T[:3, :3]
        assert fu.update_pose(t, T_off, blind) == "ok"
        est = fu.predict(t)
        err = so3_log(Tt[:3, :3] @ est.T_world_body[:3, :3].T)
        assert abs(np.degrees(err[0])) < 0.3, np.degrees(err)
    assert est.cov[0, 0] > 0.5 * P0
