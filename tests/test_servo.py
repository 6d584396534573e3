"""The PBVS controller's state machine (uavtrack/core/servo.py): every transition and every refusal,
as unit tests on poses given by hand (no flight)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uavtrack.core.servo import PbvsController, ServoConfig, pbvs_velocity, rate_limit, servo_config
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


def test_descend_slows_with_height(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    c = ServoConfig()
    high = run(ctl, clk, above_pad(1.0), 1.0).v_world[2]
    low = run(ctl, clk, above_pad(LANDED + c.final_height + 0.05), 1.0).v_world[2]
    assert -c.v_descent - 1e-9 <= high < low < 0


def test_the_descent_slows_at_the_cone_edge_and_aborts_outside_it_then_retries(ctl) -> None:
    clk = Clock()
    _descending(ctl, clk)
    h = 0.5
    r = ctl.cone_radius(h - LANDED)
    full = run(ctl, clk, above_pad(h), 1.0).v_world[2]
    slowed = run(ctl, clk, above_pad(h, dx=0.75 * r), 1.5).v_world[2]  # inside, past half the cone
    assert ctl.state == "descend" and full < slowed < 0
    assert any(t.startswith("descent slowed") for _, t in ctl.events)
    # pushed just past the edge for less than cone_dwell_s (a gust's peak): halted, not aborted
    c = ServoConfig()
    cmd = run(ctl, clk, above_pad(h, dx=1.2 * r), 0.7 * c.cone_dwell_s)
    assert ctl.state == "descend" and abs(cmd.v_world[2]) < 1e-6 and ctl.attempts == 0
    run(ctl, clk, above_pad(h), 1.0)  # back inside: descending again
    assert ctl.state == "descend"
    run(ctl, clk, above_pad(h, dx=1.2 * r), 1.3 * c.cone_dwell_s)  # outside for longer: abort
    assert ctl.state == "abort" and ctl.attempts == 1
    assert any(t.startswith("abort 1/3: lateral error") for _, t in ctl.events)
    cmd = run(ctl, clk, above_pad(h), 0.5)
    assert cmd.v_world[2] > 0.1  # climbs back to the approach point
    run(ctl, clk, above_pad(ServoConfig().approach_height), 0.1)
    assert ctl.state == "align" and ctl.events[-1][1] == "abort->align"
    assert any(t == "retry 2/3" for _, t in ctl.events)


def test_after_max_attempts_the_landing_is_given_up_and_never_descends(ctl) -> None:
    clk = Clock()
    c = ServoConfig()
    for k in range(c.max_attempts):
        if k == 0:
            _descending(ctl, clk)
        else:
            run(ctl, clk, above_pad(c.approach_height), 2.5)
            assert ctl.state == "descend"
        run(ctl, clk, above_pad(0.5, dx=0.3), 0.5)  # far outside the cone (0.08 m at 0.44 m)
        assert ctl.state == "abort"
        run(ctl, clk, above_pad(c.approach_height), 0.1)
    assert ctl.state == "failed" and ctl.attempts == c.max_attempts
    assert "landing given up" in ctl.events[-2][1]
    for _ in range(60):
        cmd = ctl.update(clk(), above_pad(c.approach_height), COV, True)
        assert ctl.state == "failed" and cmd.v_world[2] > -1e-6 and cmd.request == "fly"


def _hover_in_wind(cfg: ServoConfig, seconds: float, offset_m_s: float = 0.2, vel=False) -> float:
    """A vehicle whose velocity is the command minus a steady wind offset (what a proportional
    velocity loop leaves against a drag force): the lateral error after ``seconds`` [m]."""
    ctl = PbvsController(PAD, LANDED, cfg=cfg)
    clk = Clock()
    p = np.array([PAD[0], PAD[1], PAD[2] + cfg.approach_height])
    ctl.start_landing(clk(), airborne=True)
    ctl._go(clk.t, "failed")  # hovers over the approach point with the lateral law, no descent
    v = np.zeros(3)
    for _ in range(int(seconds * 30)):
        cmd = ctl.update(clk(), T_at(*p), COV, True, velocity=v if vel else None)
        v = cmd.v_world - np.array([offset_m_s, 0.0, 0.0])
        p = p + v * DT * 1e-9
    return float(np.hypot(*(p[:2] - PAD[:2])))


def test_the_lateral_integral_removes_a_steady_wind_offset() -> None:
    c = ServoConfig(dob_bandwidth=0.0)
    p_only = _hover_in_wind(ServoConfig(gain_i_xy=0.0, dob_bandwidth=0.0), 30.0)
    assert p_only == pytest.approx(0.2 / c.gain_xy, rel=0.02)  # v = -lambda e leaves e = offset / lambda
    assert _hover_in_wind(c, 30.0) < 0.002
    assert _hover_in_wind(c, 30.0, vel=True) < 0.002


def _one_cosine(t: float, t0: float = 1.0, length: float = 1.5, peak: float = 1.75) -> float:
    """A 1-cosine gust's force [m/s^2] (a 5 m/s gust's rotor drag, ~0.35 / s x 5 m/s)."""
    return peak / 2 * (1 - np.cos(2 * np.pi * (t - t0) / length)) if t0 <= t <= t0 + length else 0.0


def _hover_in_force(cfg: ServoConfig, seconds: float, force=lambda t: 0.5, delay_s: float = 0.0,  # noqa: ANN001
                    kv_scale: float = 1.0, tau_tilt: float = 0.0, state: str = "failed",
                    keep: list | None = None) -> tuple[np.ndarray, float]:
    """An autopilot velocity loop as PX4's offboard runs it, a = k_v (v_cmd - v) + a_ff, reached
    through a first-order tilt lag ``tau_tilt``, under a disturbance ``force(t)`` along x [m/s^2]
    (wind drag), integrated in 1 ms steps; ``kv_scale``: the autopilot's real velocity gain over
    the controller's ``inner_gain_xy``. The estimates are ``delay_s / 2`` old (the controller told
    their age) and the commands act ``delay_s / 2`` late (its ``latency_s``). Returns the lateral
    error track (N, 2) (t [s], x error [m]) at 30 Hz and the observer's final estimate of the force.
    ``state``: the controller's (default "failed": it hovers at the approach point and never
    descends); ``keep``: a list the controller is appended to."""
    lag = int(round(delay_s / 2 / 1e-3))
    cfg = replace(cfg, latency_s=lag * 1e-3)
    ctl = PbvsController(PAD, LANDED, cfg=cfg)
    clk = Clock()
    p = np.array([PAD[0], PAD[1], PAD[2] + cfg.approach_height])
    v, a = np.zeros(3), 0.0
    ctl.start_landing(clk(), airborne=True)
    ctl._go(clk.t, state)
    if keep is not None:
        keep.append(ctl)
    past_p, past_v, cmds = [p.copy()] * (lag + 1), [v.copy()] * (lag + 1), [(0.0, 0.0)] * (lag + 1)
    t, track = 0.0, []
    for _ in range(int(seconds * 30)):
        for _ in range(33):  # 1 ms steps between the 30 Hz estimates
            v_cmd, a_ff = cmds[-lag - 1]
            a_sp = cfg.inner_gain_xy * kv_scale * (v_cmd - v[0]) + a_ff
            a = a_sp if tau_tilt == 0 else a + (a_sp - a) * 1e-3 / tau_tilt
            v[0] += (a + force(t)) * 1e-3
            p = p + v * 1e-3
            t += 1e-3
            past_p.append(p.copy())
            past_v.append(v.copy())
            cmds.append(cmds[-1])
        out = ctl.update(clk(), T_at(*past_p[-lag - 1]), COV, True, velocity=past_v[-lag - 1], age_s=lag * 1e-3)
        cmds[-1] = (float(out.v_world[0]), 0.0 if out.a_world is None else float(out.a_world[0]))
        past_p, past_v, cmds = past_p[-lag - 40:], past_v[-lag - 40:], cmds[-lag - 40:]
        track.append((t, p[0] - PAD[0]))
    return np.array(track), float(ctl.d_acc[0])


@pytest.mark.parametrize("feedforward", [True, False])
def test_the_disturbance_observer_finds_the_force_and_cancels_it_faster_than_the_integral(feedforward: bool) -> None:
    c = ServoConfig(dob_feedforward=feedforward)
    track, d_hat = _hover_in_force(c, 3.0)
    assert d_hat == pytest.approx(0.5, rel=0.1)
    assert abs(track[-1, 1]) < 0.01
    integral_only, _ = _hover_in_force(replace(c, dob_bandwidth=0.0), 3.0)
    assert abs(integral_only[-1, 1]) > 3 * abs(track[-1, 1])
    # the observer is an integral action itself: it settles the steady force exactly, no integral beside it
    track, _ = _hover_in_force(c, 20.0)
    assert abs(track[-1, 1]) < 1e-4


def test_a_descent_waits_for_a_lull_in_gusty_air_and_not_in_a_steady_wind() -> None:
    """Aligned over the pad, a steady drag (0.5 m/s^2) does not delay the descent; a gusty one
    (+-0.6 m/s^2 at 1 Hz: the observer's estimate varies by more than lull_accel) does, with an
    event, until ``lull_wait_max_s``, then it descends anyway and says so."""
    c = replace(ServoConfig(), lull_wait_max_s=4.0)
    keep: list = []
    _hover_in_force(c, 6.0, state="align", keep=keep)
    steady = keep[-1]
    assert ("align->descend" in [t for _, t in steady.events]) and not any("lull" in t for _, t in steady.events)
    keep = []
    _hover_in_force(c, 4.0, force=lambda t: 0.5 + 0.6 * np.sin(2 * np.pi * t), state="align", keep=keep)
    gusty = keep[-1]
    texts = [t for _, t in gusty.events]
    assert gusty.state == "align" and any(t.startswith("waiting for a lull") for t in texts), texts
    assert gusty.disturbance_range(gusty.t_ns) > c.lull_accel
    keep = []
    _hover_in_force(c, 9.0, force=lambda t: 0.5 + 0.6 * np.sin(2 * np.pi * t), state="align", keep=keep)
    texts = [t for _, t in keep[-1].events]
    assert any(t.startswith("no lull after") for t in texts) and "align->descend" in texts, texts


def test_the_observers_bandwidth_rejects_turbulence_and_keeps_its_margin_to_latency() -> None:
    """At 2.5 rad/s, where the cascade's disturbance sensitivity peaks, the default bandwidth
    rejects a fluctuating force clearly better than a third of it; with the loop's delays three
    times a USB camera and PX4's (0.15 s: half of it told to the controller as the estimates'
    age, half as the actuation latency) it still settles a steady force."""
    c = ServoConfig()

    def rms(track: np.ndarray) -> float:
        return float(np.sqrt(np.mean(track[len(track) // 2:, 1] ** 2)))

    def turbulence(t: float) -> float:
        return 0.2 * np.cos(2.5 * t)

    fast = rms(_hover_in_force(c, 20.0, turbulence)[0])
    slow = rms(_hover_in_force(replace(c, dob_bandwidth=c.dob_bandwidth / 3), 20.0, turbulence)[0])
    none = rms(_hover_in_force(replace(c, dob_bandwidth=0.0), 20.0, turbulence)[0])
    assert fast < 0.7 * slow < 0.7 * none
    track, d_hat = _hover_in_force(c, 10.0, delay_s=0.15)
    assert abs(track[-1, 1]) < 0.005 and d_hat == pytest.approx(0.5, rel=0.1)


def test_a_gust_is_rejected_without_ringing_and_the_feed_forward_is_robust_to_the_autopilots_gain() -> None:
    """A 1-cosine gust (1.5 s, 1.75 m/s^2 of drag) through a 0.08 s tilt lag and 50 ms of delays:
    pushed off, swung back less than it was pushed and settled (< 1.5 cm) 3 s after the gust, with
    the observer's cancellation sent as an acceleration; as a velocity offset -d / k_v it is only
    right for the k_v the controller assumes (an autopilot 30 % softer swings back far more)."""
    c = ServoConfig()
    for kv_scale in (1.0, 0.7, 1.3):
        track, _ = _hover_in_force(c, 8.0, _one_cosine, delay_s=0.05, kv_scale=kv_scale, tau_tilt=0.08)
        push, back = track[:, 1].max(), -track[:, 1].min()
        assert 0.03 < push < 0.2 and back < 0.8 * push, (kv_scale, push, back)
        assert np.abs(track[track[:, 0] > 5.5, 1]).max() < 0.015, kv_scale
    soft_offset, _ = _hover_in_force(replace(c, dob_feedforward=False), 8.0, _one_cosine, delay_s=0.05,
                                     kv_scale=0.7, tau_tilt=0.08)
    soft_ff, _ = _hover_in_force(c, 8.0, _one_cosine, delay_s=0.05, kv_scale=0.7, tau_tilt=0.08)
    assert -soft_offset[:, 1].min() > 1.5 * -soft_ff[:, 1].min()
    assert PbvsController(PAD, LANDED, cfg=replace(c, dob_feedforward=False))._a_ff() is None


def test_servo_config_takes_numbers_by_name_and_names_what_it_knows() -> None:
    c = servo_config(dob_bandwidth=4, max_attempts=2.0, latency_s=0.02)
    assert c.dob_bandwidth == 4.0 and c.max_attempts == 2 and isinstance(c.max_attempts, int) and c.latency_s == 0.02
    with pytest.raises(ValueError, match="unknown controller setting 'dob_bw'.*dob_bandwidth"):
        servo_config(dob_bw=4.0)


def test_the_pose_is_predicted_over_the_latency() -> None:
    c = ServoConfig(accel_max=1e9, gain_i_xy=0.0, dob_bandwidth=0.0)
    out = []
    for age in (0.0, 0.1):
        ctl = PbvsController(PAD, LANDED, cfg=c)
        clk = Clock()
        ctl.start_landing(clk(), airborne=True)
        ctl._go(clk.t, "failed")
        for _ in range(2):  # the first step has no dt (the rate limit holds the setpoint)
            cmd = ctl.update(clk(), above_pad(c.approach_height), COV, True, velocity=np.array([0.2, 0.0, 0.0]),
                             age_s=age)
        out.append(cmd.v_world[0])
    assert out[0] == pytest.approx(0.0, abs=1e-12)
    assert out[1] == pytest.approx(-c.gain_xy * 0.2 * 0.1)  # as if 2 cm further along x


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


def test_the_final_descent_aborts_beyond_twice_the_cone_only_above_the_commit_height() -> None:
    c = ServoConfig()
    for h, aborts in ((c.commit_height + 0.01, True), (c.commit_height - 0.01, False)):
        ctl, clk = PbvsController(PAD, LANDED), Clock()
        _descending(ctl, clk)
        run(ctl, clk, above_pad(LANDED + c.final_height - 0.001), 0.04)
        assert ctl.state == "final"
        r = ctl.cone_radius(h)
        run(ctl, clk, above_pad(LANDED + h, dx=4.0 * r), 0.3)  # a gust's push, far past 2 r
        assert (ctl.state == "abort") == aborts, (h, ctl.events)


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
