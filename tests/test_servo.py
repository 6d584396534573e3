"""The PBVS controller's state machine (uavtrack/core/servo.py): every transition and every refusal,
as unit tests on poses given by hand (no flight)."""

from __future__ import annotations

import numpy as np
import pytest

from uavtrack.core.servo import PbvsController, ServoConfig, pbvs_velocity, rate_limit
from uavtrack.frames import R_from_rpy, make_T

PAD = np.array([0.5, -0.2, 0.0])
LANDED = 0.06
DT = 33_333_333
COV = np.eye(6) * 1e-6


def T_at(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    return make_T(R_from_rpy(0.0, 0.0, yaw), np.array([x, y, z]))


class Clock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        self.t += DT
        return self.t


def run(ctl: PbvsController, clk: Clock, T: np.ndarray, seconds: float, **kw):
    cmd = None
    for _ in range(int(round(seconds * 30))):
        cmd = ctl.update(clk(), T, kw.get("cov", COV), kw.get("valid", True), kw.get("landed", False),
                         kw.get("external", True))
    return cmd


@pytest.fixture
def ctl() -> PbvsController:
    return PbvsController(PAD, LANDED)


def above_pad(h: float, dx: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return T_at(PAD[0] + dx, PAD[1], PAD[2] + h, yaw)


def test_idle_commands_nothing(ctl) -> None:
    cmd = run(ctl, Clock(), above_pad(1.0), 0.5)
    assert ctl.state == "idle" and cmd.request is None and np.allclose(cmd.v_world, 0)


def test_takeoff_from_the_ground_then_approach(ctl) -> None:
    clk = Clock()
    ctl.start_landing(clk(), airborne=False)
    assert ctl.state == "takeoff"
    cmd = run(ctl, clk, above_pad(LANDED), 0.5)
    assert cmd.request == "fly" and cmd.v_world[2] > 0  # climbing
    run(ctl, clk, above_pad(ServoConfig().takeoff_height - 0.01), 0.1)
    assert ctl.state == "approach" and ctl.events[-1][1] == "takeoff->approach"


def test_airborne_start_goes_to_approach_and_flies_to_the_approach_point(ctl) -> None:
    clk = Clock()
    ctl.start_landing(clk(), airborne=True)
    assert ctl.state == "approach"
    cmd = run(ctl, clk, T_at(0.0, 0.0, 1.5), 2.0)
    assert ctl.state == "approach" and cmd.v_world[0] > 0 and cmd.v_world[2] < 0
    assert np.hypot(*cmd.v_world[:2]) <= ServoConfig().v_max_xy + 1e-9  # saturated
    run(ctl, clk, above_pad(1.0, dx=0.05), 0.1)
    assert ctl.state == "align"


def test_align_refuses_to_descend_until_aligned_for_its_time(ctl) -> None:
    clk = Clock()
    ctl.start_landing(clk(), airborne=True)
    run(ctl, clk, above_pad(1.0), 0.1)
    assert ctl.state == "align"
    run(ctl, clk, above_pad(1.0, yaw=np.radians(5)), 3.0)  # yaw error over the tolerance
    assert ctl.state == "align"
    run(ctl, clk, above_pad(1.0, dx=0.03), 3.0)  # lateral error over the tolerance
    assert ctl.state == "align"
    run(ctl, clk, above_pad(1.0), 0.7)  # aligned, but not yet for align_time_s (rate-limited speed settles)
    assert ctl.state == "align"
    run(ctl, clk, above_pad(1.0), 1.5)
    assert ctl.state == "descend"


def _descending(ctl: PbvsController, clk: Clock) -> None:
    ctl.start_landing(clk(), airborne=True)
    run(ctl, clk, above_pad(1.0), 3.0)
    assert ctl.state == "descend"


def test_descend_slows_with_height_and_leaves_for_align_when_drifting(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    c = ServoConfig()
    high = run(ctl, clk, above_pad(1.0), 1.0).v_world[2]
    low = run(ctl, clk, above_pad(LANDED + c.final_height + 0.05), 1.0).v_world[2]
    assert -c.v_descent - 1e-9 <= high < low < 0
    run(ctl, clk, above_pad(0.5, dx=c.descent_tol_xy + 0.01), 0.04)
    assert ctl.state == "align" and ctl.resume_state == "descend"


def test_descend_to_final_to_touchdown_to_done(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    c = ServoConfig()
    run(ctl, clk, above_pad(LANDED + c.final_height - 0.001), 0.04)
    assert ctl.state == "final"
    cmd = run(ctl, clk, above_pad(LANDED + 0.03), 1.0)
    assert ctl.state == "final" and cmd.v_world[2] < 0  # not yet within touchdown_height
    run(ctl, clk, above_pad(LANDED + 0.005), 0.2)
    assert ctl.state == "final"  # within it, but not for touchdown_time_s
    cmd = run(ctl, clk, above_pad(LANDED + 0.005), 0.3)
    assert ctl.state == "touchdown" and cmd.request == "disarm"
    ctl.disarmed(clk())
    assert ctl.state == "done"
    cmd = run(ctl, clk, above_pad(LANDED), 0.1)
    assert np.allclose(cmd.v_world, 0) and cmd.request is None


def test_the_autopilots_landed_flag_ends_the_final_descent_at_once(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    run(ctl, clk, above_pad(LANDED + 0.04), 0.04)
    run(ctl, clk, above_pad(LANDED + 0.04), 0.04, landed=True)
    assert ctl.state == "touchdown"


def test_disarmed_outside_touchdown_changes_nothing(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    ctl.disarmed(clk())
    assert ctl.state == "descend"


@pytest.mark.parametrize("how", ["invalid", "uncertain", "not_external", "nan"])
def test_lost_estimate_holds_then_resumes_at_align(ctl, how: str) -> None:
    clk = Clock()
    _descending(ctl, clk)
    bad = dict(invalid={"valid": False}, uncertain={"cov": np.eye(6) * 0.05**2},
               not_external={"external": False}, nan={})[how]
    T = above_pad(0.6)
    if how == "nan":
        T = T.copy()
        T[0, 3] = np.nan
    run(ctl, clk, T, 0.1, **bad)
    assert ctl.state == "descend"  # within lost_timeout_s: no hold yet
    run(ctl, clk, T, 0.1, **bad)
    assert ctl.state == "hold" and ctl.resume_state == "descend"
    cmd = run(ctl, clk, above_pad(0.6), 0.3)
    assert ctl.state == "hold" and cmd.request is None  # good again, but not for resume_time_s
    run(ctl, clk, above_pad(0.6), 0.4)
    assert ctl.state == "align"  # a descent resumes from align, never straight down


def test_hold_on_odometry_keeps_the_position_where_it_was_lost(ctl) -> None:
    """While the estimate is valid but not anchored by the rig (odometry + IMU), the hold flies
    back to where the hold started."""
    clk = Clock()
    ctl.start_landing(clk(), airborne=True)
    run(ctl, clk, above_pad(1.0), 0.1)
    run(ctl, clk, above_pad(1.0), 0.3, external=False)
    assert ctl.state == "hold"
    cmd = run(ctl, clk, above_pad(1.0, dx=0.2), 2.0, external=False)
    assert cmd.v_world[0] < -0.05


def test_height_mode_tracks_its_reference_and_survives_a_loss(ctl) -> None:
    clk = Clock()
    ctl.command_height(clk(), 1.5)
    assert ctl.state == "height"
    cmd = run(ctl, clk, T_at(0.0, 0.0, 1.0), 1.0)
    assert cmd.v_world[2] > 0 and cmd.request == "fly" and abs(cmd.v_world[0]) < 1e-9  # x, y held
    ctl.command_height(clk(), 0.8)
    cmd = run(ctl, clk, T_at(0.0, 0.0, 1.0), 1.0)
    assert cmd.v_world[2] < 0 and ctl.events[-1][1] != "height->height"  # same state: no event
    run(ctl, clk, T_at(0.0, 0.0, 1.0), 0.3, valid=False)
    assert ctl.state == "hold"
    run(ctl, clk, T_at(0.0, 0.0, 1.0), 0.6)
    assert ctl.state == "height"


def test_every_state_change_is_an_event(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    assert [e[1] for e in ctl.events] == ["idle->approach", "approach->align", "align->descend"]
    assert all(a[0] < b[0] for a, b in zip(ctl.events, ctl.events[1:]))


def test_pbvs_law_and_rate_limit() -> None:
    c = ServoConfig()
    v, w, e = pbvs_velocity(np.array([0.1, 0.0, 1.0]), 0.1, np.array([0.0, 0.0, 1.0]), 0.0, c)
    assert np.allclose(v, [-c.gain_xy * 0.1, 0, 0]) and w == pytest.approx(-c.gain_yaw * 0.1)
    assert np.allclose(e, [0.1, 0, 0, 0.1])
    _, w, e = pbvs_velocity(np.zeros(3), np.pi - 0.1, np.zeros(3), -np.pi + 0.1, c)  # wraps
    assert e[3] == pytest.approx(-0.2)
    v1 = rate_limit(np.zeros(3), np.array([1.0, 0, 0]), 0.1, 2.0)
    assert np.allclose(v1, [0.2, 0, 0])
