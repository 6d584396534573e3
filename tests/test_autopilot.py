"""The mock autopilot: interop with pymavlink's mavutil (not our code), command semantics,
failsafes, signing, fuzzing; and the PBVS companion flying it in lockstep."""

from __future__ import annotations

import contextlib
import os
import threading
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from sim.autopilot import MockAutopilot  # noqa: E402
from uavtrack.adapters.mavlink import MavEndpoint, UdpTransport, mav, memory_pair  # noqa: E402
from uavtrack.bridge import MavlinkBridge  # noqa: E402
from uavtrack.companion import Companion  # noqa: E402
from uavtrack.core.servo import PbvsController  # noqa: E402
from uavtrack.frames import make_T  # noqa: E402
from uavtrack.model import FusedEstimate, PoseEstimate  # noqa: E402

DT = 1 / 200


def _drain(c: "mavutil.mavfile", want: str, timeout: float, cond=lambda m: True):
    end = time.time() + timeout
    while time.time() < end:
        m = c.recv_match(type=want, blocking=True, timeout=0.2)
        if m is not None and cond(m):
            return m
    return None


@contextlib.contextmanager
def _served(seconds: float, **kw):
    """A mock autopilot served on the wall clock over UDP on loopback, and a pymavlink mavutil
    client (not our code) talking to it: yields (autopilot, client); stops and closes both."""
    tr = UdpTransport(("127.0.0.1", 0), [])
    ap = MockAutopilot(tr, rng=np.random.default_rng(0), **kw)
    stop = threading.Event()
    th = threading.Thread(target=ap.serve, args=(stop,), kwargs={"duration": seconds}, daemon=True)
    th.start()
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{tr.address[1]}", source_system=255)
    try:
        yield ap, c
    finally:
        stop.set()
        th.join(5)
        c.close()
        ap.close()


def test_mavutil_client_flies_it_over_udp() -> None:
    """A standard client (pymavlink mavutil) connects, reads telemetry, arms, takes off,
    switches to offboard, flies a velocity setpoint, lands; the autopilot disarms."""
    with _served(30.0, params={"MIS_TAKEOFF_ALT": 1.0, "MPC_LAND_SPEED": 1.0, "COM_DISARM_LAND": 0.5}) as (ap, c):
        c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = c.wait_heartbeat(timeout=3)
        assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert _drain(c, "EXTENDED_SYS_STATE", 3).landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        assert _drain(c, "PARAM_VALUE", 2).param_value == pytest.approx(1.0)
        time.sleep(1.0)  # arming is refused until the estimator is ready (1 s)
        c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert _drain(c, "COMMAND_ACK", 2).result == mav.MAV_RESULT_ACCEPTED
        c.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, float("nan"), 0, 0, 1.0)
        assert _drain(c, "COMMAND_ACK", 2).result == mav.MAV_RESULT_ACCEPTED
        lp = _drain(c, "LOCAL_POSITION_NED", 6, lambda m: m.z < -1.0)
        assert lp is not None, "did not climb to the take-off height"
        for _ in range(10):  # stream, then request offboard (PX4 semantics)
            c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x5C7, 0, 0, 0, 0.5, 0, 0,
                                                     0, 0, 0, 0, 0)
            time.sleep(0.05)
        c.set_mode_px4("OFFBOARD", None, None)
        assert _drain(c, "COMMAND_ACK", 2).result == mav.MAV_RESULT_ACCEPTED
        x0, moved, hb = lp.x, False, None
        for _ in range(60):
            c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x5C7, 0, 0, 0, 0.5, 0, 0,
                                                     0, 0, 0, 0, 0)
            m = c.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"], blocking=True, timeout=0.05)
            if m is not None and m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                hb = m
            moved = moved or (m is not None and m.get_type() == "LOCAL_POSITION_NED" and m.x > x0 + 0.3)
        assert hb is not None and hb.custom_mode == 393216  # OFFBOARD, as MAVSDK requires
        assert moved  # flew north
        c.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, float("nan"), 0, 0, 0)
        assert _drain(c, "COMMAND_ACK", 2).result == mav.MAV_RESULT_ACCEPTED
        assert _drain(c, "EXTENDED_SYS_STATE", 8, lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND)
        assert _drain(c, "HEARTBEAT", 4, lambda m: m.get_srcSystem() == 1 and
                      not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) is not None
    assert any(e.kind == "landed" for e in ap.events)


class Lockstep:
    """Autopilot and a raw client endpoint in memory, on a simulated clock."""

    def __init__(self, **kw):
        a, b = memory_pair()
        self.ap = MockAutopilot(a, rng=np.random.default_rng(2), **kw)
        self.cl = MavEndpoint(b, 255, 0)
        self.msgs: list = []

    def run(self, seconds: float, each=None) -> None:
        for _ in range(int(round(seconds / DT))):
            if each is not None:
                each()
            self.ap.step(DT)
            self.msgs += self.cl.poll()

    def command(self, cmd: int, *params: float) -> int:
        p = (list(params) + [float("nan")] * 7)[:7]
        self.cl.send(self.cl.mav.command_long_encode(1, 1, cmd, 0, *p))
        self.msgs = []
        self.run(0.02)
        acks = [m for m in self.msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1 and acks[0].target_system == 255
        return acks[0].result

    def velocity(self, vx_ned: float = 0.0, vz_ned: float = 0.0) -> None:
        self.cl.send(self.cl.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x5C7, 0, 0, 0, vx_ned, 0, vz_ned,
                                                                       0, 0, 0, 0, 0))


def test_commands_out_of_order_get_the_right_ack() -> None:
    s = Lockstep()
    assert s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # not ready
    assert any(m.get_type() == "STATUSTEXT" and "not ready" in m.text for m in s.msgs)
    s.run(1.0)
    assert s.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_DENIED  # land while disarmed
    assert s.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == mav.MAV_RESULT_DENIED
    assert s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint stream
    assert s.command(31337) == mav.MAV_RESULT_UNSUPPORTED
    assert s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert s.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    assert any(m.get_type() == "AUTOPILOT_VERSION" for m in s.msgs)


def test_offboard_loss_failsafe_holds_then_lands() -> None:
    s = Lockstep(params={"UT_FS_LAND_T": 2.0})
    s.run(1.0)
    assert s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    s.run(0.5, lambda: s.velocity(vz_ned=-0.8))
    assert s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    s.run(2.0, lambda: s.velocity(vz_ned=-0.8))
    z_air = s.ap.state.p_world[2]
    assert z_air > 0.5 and s.ap.mode == "offboard"  # climbing (this seed's plant is 27 % heavy for its motors)
    s.run(1.1)  # link lost: PX4 keeps the last setpoint for COM_OF_LOSS_T, then holds
    assert s.ap.mode == "hold"
    z_hold = s.ap.state.p_world[2]
    s.run(1.5)
    assert s.ap.mode == "hold" and abs(s.ap.state.p_world[2] - z_hold) < 0.3 and z_hold > z_air
    s.run(8.0)
    kinds = [e.text for e in s.ap.events]
    assert "failsafe: offboard lost, hold" in kinds and "failsafe: landing" in kinds
    assert s.ap.state.on_ground and not s.ap.armed


def test_geofence_and_vision_reporting() -> None:
    s = Lockstep(params={"GF_MAX_VER_DIST": 1.5})
    s.run(1.0)
    s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    s.run(0.3, lambda: s.velocity(vz_ned=-1.5))
    s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    s.run(3.0, lambda: s.velocity(vz_ned=-1.5))
    assert s.ap.mode == "hold" and any(e.kind == "geofence" for e in s.ap.events)
    assert s.ap.state.p_world[2] < 1.8
    # external vision: fused, and SYS_STATUS reports the vision sensor healthy
    st_before = [m for m in s.msgs if m.get_type() == "SYS_STATUS"][-1]
    assert not st_before.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION

    def vision() -> None:
        p = s.ap.state.p_world
        s.cl.send(s.cl.mav.vision_position_estimate_encode(0, p[1], p[0], -p[2], 0, 0, 0, [0.0] * 21, 0))

    s.msgs = []
    s.run(2.0, vision)
    st_after = [m for m in s.msgs if m.get_type() == "SYS_STATUS"][-1]
    assert st_after.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    assert np.linalg.norm(s.ap.p_est - s.ap.state.p_world) < 0.03  # EKF2_EVP_NOISE 0.1 m against an IMU drift


def test_fuzzed_datagrams_do_not_stop_it() -> None:
    rng = np.random.default_rng(11)
    s = Lockstep()
    s.run(1.0)
    good = s.cl.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(s.cl.mav)
    other = s.cl.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x5C7, 0, 0, 0, 1e30, float("nan"), 0,
                                                           0, 0, 0, 0, 0).pack(s.cl.mav)
    for i in range(2000):
        k = i % 3
        if k == 0:
            d = rng.integers(0, 256, rng.integers(1, 280)).astype(np.uint8).tobytes()
        else:
            b = bytearray(good if k == 1 else other)
            for _ in range(rng.integers(1, 4)):
                b[rng.integers(0, len(b))] = rng.integers(0, 256)
            d = bytes(b[: rng.integers(1, len(b) + 1)])
        s.cl.transport.send(d)
        if i % 50 == 0:
            s.run(DT)
    s.run(0.1)
    c = s.ap.ep.counts
    assert c["bad_data"] + c["bad_crc"] + c["truncated"] + c["unknown_id"] > 1000
    assert s.ap.counts["setpoint_nan"] >= 0
    s.ap.arm(False, force=True)
    assert s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED  # still answering


def _truth_flight(start: tuple[float, float, float], seconds: float, setup=None):
    a, b = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(5), start_world=start, rest_height=0.1)
    ctl = PbvsController(np.zeros(3), 0.1)
    comp = Companion(MavlinkBridge(b), ctl)
    t, k, log = 0.0, 0, []
    while t < seconds and ctl.state != "done":
        ap.step(DT)
        t += DT
        k += 1
        if k % 7 == 0:  # ~30 Hz estimates
            s = ap.state
            tn = int(round(t * 1e9))
            if setup is not None:
                setup(ctl, tn, s)
            # the truth as the pipeline's fused estimate would give it: pose and velocity (ODOMETRY carries both)
            est = FusedEstimate(tn, "truth", True, make_T(s.R_world_body(), s.p_world), np.eye(6) * 1e-6, "6dof",
                                velocity=s.v_world.copy(), velocity_cov=np.eye(3) * 1e-4, sources=("imu", "rig"))
            comp.step(t, est)
            log.append((t, *s.p_world, *s.v_world, s.on_ground, ctl.state))
    return ap, ctl, log


@pytest.mark.parametrize("start", [(1.5, -1.0, 0.1), (-2.0, 1.5, 1.8)])
def test_companion_lands_on_the_pad(start: tuple[float, float, float]) -> None:
    def go(ctl, tn, s):
        if ctl.state == "idle" and tn > 1.2e9:
            ctl.start_landing(tn, airborne=not s.on_ground)

    ap, ctl, log = _truth_flight(start, 60.0, go)
    assert ctl.state == "done" and not ap.armed
    touch = next(i for i in range(1, len(log)) if log[i][7] and not log[i - 1][7] and log[i - 1][8] != "takeoff")
    assert np.hypot(log[touch][1], log[touch][2]) < 0.01
    assert abs(log[touch - 1][6]) <= 0.3  # vertical speed at touchdown
    assert log[touch - 1][8] == "final"  # no ground contact before the final descent


def test_height_control_step() -> None:
    def go(ctl, tn, s):
        if ctl.state == "idle" and tn > 1.2e9:
            ctl.command_height(tn, 1.0)
        if ctl.mission == "height" and ctl.height_ref == 1.0 and tn > 8e9:
            ctl.command_height(tn, 2.0)

    ap, ctl, log = _truth_flight((0.0, 0.0, 0.1), 16.0, go)
    L = np.array([r[:7] for r in log], float)
    t_step = next(e[0] for e in ctl.events if e[1] == "height->height") * 1e-9 if any(
        e[1] == "height->height" for e in ctl.events) else 8.0
    after = L[L[:, 0] >= t_step]
    z = after[:, 3]
    overshoot = (z.max() - 2.0) / 1.0
    settled = after[np.abs(z - 2.0) > 0.02][:, 0]
    t_settle = (settled.max() if len(settled) else t_step) - t_step
    assert overshoot <= 0.05, overshoot
    assert t_settle <= 3.0, t_settle
    assert abs(z[-1] - 2.0) <= 0.02  # within the 2 % band (the autopilot flies on its own velocity estimate)


@pytest.mark.parametrize("plant", ["rigid", "kinematic"])
@pytest.mark.parametrize("ki", [0.0, 0.4])
def test_velocity_loop_integral_rejects_a_steady_wind(ki: float, plant: str) -> None:
    """Holding in a 3 m/s wind (drag 0.35 /s): without the velocity loop's integral term the
    vehicle sits downwind by drag x wind / (velocity gain x MPC_XY_P) (the velocity gain is
    MPC_XY_VEL_P_ACC for the rigid plant's cascade, 1 / tau_v for the kinematic one); with PX4's
    MPC_XY_VEL_I_ACC it returns to the hold point, the integral holding the drag."""
    from sim.wind import WindField, WindSpec

    a, _ = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(5), start_world=(0.0, 0.0, 1.5), rest_height=0.1,
                       params={"MPC_XY_VEL_I_ACC": ki}, estimator_drift=0.0, plant=plant)
    ap.wind = WindField(WindSpec(mean_speed_m_s=3.0, direction_deg=90.0, drag_mismatch=0.0, rotor_radius_m=0.0),
                        np.random.default_rng(0))
    for _ in range(int(40 / DT)):
        ap.step(DT)
    y = float(ap.state.p_world[1])
    k_vel = ap.quad.K.vel_p_xy if ap.quad is not None else 1.0 / ap.limits.tau_v
    if ki == 0.0:
        assert y == pytest.approx(0.35 * 3.0 / (k_vel * ap.params["MPC_XY_P"]), rel=0.1)
    else:
        assert abs(y) < 0.01
        held = ap.quad.K.vel_i_xy * ap.quad.i_v[1] if ap.quad is not None else ap.vel_i[1] / ap.limits.tau_v
        assert held == pytest.approx(-0.35 * 3.0, rel=0.1)  # [m/s^2]


def test_a_command_acts_after_the_actuation_delay() -> None:
    """The plant's setpoint -> thrust delay (a scenario's [latency] actuation_s)."""
    from sim.autopilot.core import MockAutopilot
    from uavtrack.adapters.mavlink import UdpTransport

    moved = {}
    for delay in (0.0, 0.05):
        tr = UdpTransport(("127.0.0.1", 0), [])
        ap = MockAutopilot(tr, rng=np.random.default_rng(0), start_world=(0.0, 0.0, 1.0), rest_height=0.05)
        try:
            ap.actuation_delay_s = delay
            ap.armed, ap.mode, ap.hold_p = True, "hold", np.array([0.0, 0.0, 1.0])
            ap.state.on_ground = False
            ap._command_velocity = lambda: (np.array([1.0, 0.0, 0.0]), None, 0.0)  # a step at t = 0
            t = []
            for _ in range(200):
                ap.step(0.001)
                t.append((ap.now - ap.t0, ap.state.a_world[0]))
            moved[delay] = next(tt for tt, a in t if a > 0.05)
        finally:
            ap.close()
    assert moved[0.05] - moved[0.0] == pytest.approx(0.05, abs=0.0025)


@pytest.mark.parametrize("ki,plant", [(0.0, "kinematic"), (2.0, "kinematic"), (0.0, "rigid"), (2.0, "rigid")])
def test_the_vertical_velocity_integral_lands_through_the_ground_effect(ki: float, plant: str) -> None:
    """Ground effect adds thrust near the pad: a proportional velocity loop cannot push through it at
    a slow descent command; PX4's vertical integral (MPC_Z_VEL_I_ACC) does, and so does the rigid
    plant's hover-thrust estimate, alone (it takes the extra thrust for a lighter vehicle)."""
    from sim.autopilot.core import MockAutopilot
    from sim.wind import WindField, WindSpec
    from uavtrack.adapters.mavlink import UdpTransport

    tr = UdpTransport(("127.0.0.1", 0), [])
    ap = MockAutopilot(tr, rng=np.random.default_rng(0), start_world=(0.0, 0.0, 0.15), rest_height=0.05,
                       params={"MPC_Z_VEL_I_ACC": ki}, plant=plant)
    try:
        ap.wind = WindField(WindSpec(), np.random.default_rng(1))
        ap.armed, ap.mode, ap.hold_p = True, "hold", np.array([0.0, 0.0, 0.15])
        ap.state.on_ground = False
        ap._command_velocity = lambda: (np.array([0.0, 0.0, -0.12]), None, 0.0)
        for _ in range(15000):
            ap.step(0.001)
            if ap.state.on_ground:
                break
        assert ap.state.on_ground == (ki > 0 or plant == "rigid")
    finally:
        ap.close()


def _moving_estimator(delay_s: float, stamped: bool, seconds: float = 6.0, drift: float = 0.02):
    """The autopilot's estimator on a vehicle moving at 1 m/s along x (accelerating from rest over
    the first second), fed 30 Hz vision positions ``delay_s`` old, stamped with their time (the
    delayed-state buffer uses it) or not (taken as current). Returns the last second's mean
    position error along x [m]."""
    from sim.autopilot.estimator import PositionEstimator

    rng = np.random.default_rng(3)
    est = PositionEstimator(np.zeros(3), drift, rng)
    dt, t, p, v = 0.001, 0.0, np.zeros(3), np.zeros(3)
    hist, errs = [], []
    for k in range(int(seconds / dt)):
        a = np.array([1.0 if t < 1.0 else 0.0, 0.0, 0.0])
        v = v + a * dt
        p = p + v * dt
        t += dt
        est.propagate(a, dt, still=False)
        hist.append((t, p.copy()))
        if k % 33 == 0 and t > delay_s + 0.05:
            t_m, p_m = next((th, ph) for th, ph in reversed(hist) if th <= t - delay_s)
            est.vision(p_m, t, 0.01, t_meas=t_m if stamped else None)
        if t > seconds - 1.0:
            errs.append(est.p_est[0] - p[0])
    return float(np.mean(errs))


def test_the_estimators_delayed_state_buffer_fuses_late_vision_at_its_own_time() -> None:
    """EKF2's delayed-state buffer: a 100 ms old position fused at its time leaves no lag; the same
    taken as current pulls the estimate back towards where the vehicle was."""
    buffered = _moving_estimator(0.1, stamped=True)
    as_now = _moving_estimator(0.1, stamped=False)
    assert abs(buffered) < 0.01
    assert as_now < -0.02 and abs(as_now) > 3 * abs(buffered)


def test_the_estimators_gate_rejects_an_outlier_and_a_lasting_jump_resets_it() -> None:
    from sim.autopilot.estimator import RESET_AFTER_S, PositionEstimator

    est = PositionEstimator(np.zeros(3), 0.0, np.random.default_rng(0))
    t = 0.0
    for _ in range(300):  # still, vision at the origin
        for _ in range(33):
            est.propagate(np.zeros(3), 0.001, still=False)
            t += 0.001
        assert est.vision(np.zeros(3), t, 0.01) in ("started", "fused")
    assert est.vision(np.array([1.0, 0.0, 0.0]), t, 0.01) == "rejected"  # one outlier: 1 m at ~0.1 m sigma
    assert np.allclose(est.p_est, 0, atol=1e-3)
    # the vision frame jumps by 0.8 m and stays: rejected for RESET_AFTER_S, then followed (a reset)
    jumped, out = np.array([0.8, 0.0, 0.0]), []
    t0 = t
    while t - t0 < RESET_AFTER_S + 0.2:
        for _ in range(33):
            est.propagate(np.zeros(3), 0.001, still=False)
            t += 0.001
        out.append((t - t0, est.vision(jumped, t, 0.01)))
    assert all(r == "rejected" for dt, r in out if dt < RESET_AFTER_S - 0.05)
    assert ("reset" in [r for _, r in out]) and np.allclose(est.p_est, jumped, atol=1e-3) and est.resets == 1
    # ODOMETRY's reset_counter: a new value is a new frame, followed at once
    est.vision(jumped, t, 0.01, reset_counter=4)
    assert est.vision(np.array([0.0, 0.5, 0.0]), t, 0.01, reset_counter=5) == "reset"
    assert np.allclose(est.p_est, [0.0, 0.5, 0.0], atol=1e-3) and est.resets == 2


def test_the_vision_noise_floor_is_ekf2_evp_noise() -> None:
    """A fix reported at 1 mm is fused with max(1 mm, EKF2_EVP_NOISE): the posterior variance is
    the Kalman update's for that noise, and the autopilot passes its parameter's value."""
    from sim.autopilot.estimator import PositionEstimator

    for floor in (0.1, 0.01):
        est = PositionEstimator(np.zeros(3), 0.0, np.random.default_rng(0))
        est.propagate(np.zeros(3), 0.001, still=False)
        est.vision(np.zeros(3), est.t, 0.001, min_sigma=0.05)  # started: P = 0.05^2
        P0 = est.var
        assert est.vision(np.full(3, 0.002), est.t, 0.001, min_sigma=floor) == "fused"
        assert est.var == pytest.approx(P0 * floor**2 / (P0 + floor**2), rel=1e-9)
    a, _ = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(1), start_world=(0.0, 0.0, 1.0), estimator_drift=0.0)
    ap.params["EKF2_EVP_NOISE"] = 0.02
    used = []
    orig = ap.est.vision
    ap.est.vision = lambda *x, **kw: used.append(kw["min_sigma"]) or orig(*x, **kw)  # type: ignore[method-assign]
    ap._vision(np.zeros(3), (0.0, 0.0, 0.0), 1e-6)
    assert used == [0.02]


def test_sim_acc_noise_is_the_imus_and_zero_is_a_perfect_one() -> None:
    """SIM_ACC_NOISE (the simulator's accelerometer noise density) drives the autopilot's IMU-only
    drift: over 3 s of hover without vision the velocity estimate wanders by about
    noise * sqrt(t) at 0.05 and not at all at 0; the parameter reaches the estimator when set."""
    drift = {}
    for noise in (0.05, 0.0):
        a, _ = memory_pair()
        ap = MockAutopilot(a, rng=np.random.default_rng(3), start_world=(0.0, 0.0, 1.0),
                           params={"SIM_ACC_NOISE": noise})
        assert ap.est.drift == noise
        worst = 0.0
        for _ in range(3000):
            ap.step(0.001)
            worst = max(worst, float(np.linalg.norm(ap.est.v_est - ap.state.v_world)))  # IMU only
        drift[noise] = worst
    assert 0.02 < drift[0.05] < 0.5 and drift[0.0] < 1e-9, drift
    a, _ = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(3), start_world=(0.0, 0.0, 1.0))
    assert ap.params["SIM_ACC_NOISE"] == 0.02  # the constructor's estimator_drift
    ap.params["SIM_ACC_NOISE"] = 0.0
    ap.step(0.001)
    assert ap.est.drift == 0.0


def test_timesync_carries_the_companions_stamps_onto_the_autopilots_clock() -> None:
    """The mock asks for the companion's clock (TIMESYNC, as PX4 does), the bridge answers; with
    its clock 100 s ahead, an ODOMETRY stamped at its exposure lands at the right autopilot time."""
    a, b = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(1), start_world=(0.0, 0.0, 1.0), rest_height=0.1,
                       estimator_drift=0.0)
    br = MavlinkBridge(b)
    seen = []
    orig = ap.est.vision

    def spy(p, now, sigma=0.1, t_meas=None, *rest, **kw):
        seen.append((now, t_meas))
        return orig(p, now, sigma, t_meas, *rest, **kw)

    ap.est.vision = spy  # type: ignore[method-assign]
    for k in range(3000):
        ap.step(0.001)
        br.tick(ap.now + 100.0)
        if k % 33 == 0 and k > 2000:  # a pose exposed 40 ms ago, on the companion's clock
            br.send_vision(int((ap.now + 100.0 - 0.040) * 1e9), make_T(np.eye(3), ap.state.p_world), np.eye(6) * 1e-6,
                           force=True)
    assert ap.timesync_offset_ns == pytest.approx(100e9, abs=2e6)
    late = [now - t for now, t in seen[2:]]
    assert late and np.allclose(late, 0.040, atol=0.003)
    assert br.counts["timesync_answered"] >= 2


def _precland_flight(target, seconds: float, stop_target_at: float | None = None, params: dict | None = None):
    """The mock over memory with our bridge as the companion: true pose as ODOMETRY and the target
    ``target(t)`` (3,) as LANDING_TARGET at 30 Hz, then MAV_CMD_NAV_LAND with precision land mode
    "required". Returns the autopilot, the bridge and a log (t, p (3), on_ground, target (3))."""
    a, b = memory_pair()
    ap = MockAutopilot(a, rng=np.random.default_rng(7), start_world=(0.0, 0.0, 3.0), rest_height=0.1,
                       params={"COM_DISARM_LAND": 0.5, **(params or {})})
    clock = [0.0]
    br = MavlinkBridge(b, clock=lambda: clock[0])
    t, k, log, asked = 0.0, 0, [], False
    while t < seconds:
        ap.step(DT)
        t += DT
        clock[0] = t
        k += 1
        br.tick(t)
        if k % 7 == 0:
            s, tn = ap.state, int(round(t * 1e9))
            br.send_vision(tn, make_T(s.R_world_body(), s.p_world), np.eye(6) * 1e-6, force=True,
                           velocity=s.v_world.copy(), velocity_cov=np.eye(3) * 1e-4)
            if stop_target_at is None or t < stop_target_at:
                br.send_landing_target(tn, make_T(np.eye(3), target(t)), make_T(s.R_world_body(), s.p_world))
            if t > 1.5 and not asked and br.ap.seen:
                asked = br.precision_land()
        log.append((t, *ap.state.p_world, ap.state.on_ground, *target(t)))
        if not ap.armed and t > 2.0:
            break
    return ap, br, np.array(log, float)


def test_precision_landing_lands_on_a_target_moving_at_1_m_s() -> None:
    """PX4's precland states on LANDING_TARGET (position_valid, LOCAL_NED): horizontal approach
    within PLD_HACC_RAD, descent over the target at MPC_LAND_SPEED with the moving-target estimator's
    velocity fed forward, touchdown on it, auto-disarm; AUTO_PRECLAND in the HEARTBEAT."""
    ap, br, log = _precland_flight(lambda t: np.array([1.0 + 1.0 * t, 0.5, 0.0]), 20.0)
    texts = [e.text for e in ap.events]
    order = ["horizontal_approach", "descend_above_target", "done"]
    idx = [next(i for i, x in enumerate(texts) if f"-> {s}" in x) for s in order]
    assert idx == sorted(idx), texts
    assert br.last_result("precision_land") == mav.MAV_RESULT_ACCEPTED
    assert ap.counts["landing_target"] > 100 and not ap.armed
    touch = int(np.argmax(log[:, 4] > 0.5))
    assert touch > 0
    err = np.hypot(*(log[touch, 1:3] - log[touch, 5:7]))
    assert err < 0.1, err  # on the target, which moved ~10 m meanwhile
    assert log[touch, 5] - log[0, 5] > 5.0


def test_precision_landing_searches_when_the_target_is_lost_high_and_refuses_other_frames() -> None:
    """The target lost above PLD_FAPPR_ALT: back to start, a search climbing to PLD_SRCH_ALT; a
    LANDING_TARGET in another frame is refused with a STATUSTEXT; angle-only ones are counted."""
    ap, br, log = _precland_flight(lambda t: np.array([0.5, 0.0, 0.0]), 6.0, stop_target_at=2.5,
                                   params={"PLD_BTOUT": 1.0, "PLD_SRCH_ALT": 5.0})
    texts = [e.text for e in ap.events]
    assert any("-> start: target lost" in x for x in texts) and any("-> search" in x for x in texts), texts
    assert log[-1, 3] > log[int(np.searchsorted(log[:, 0], 4.0)), 3]  # climbing
    enc = br.ep.mav
    ap.handle(enc.landing_target_encode(0, 0, mav.MAV_FRAME_BODY_FRD, 0, 0, 1, 0, 0, 0, 0, 1, [1, 0, 0, 0], 2, 1))
    ap.handle(enc.landing_target_encode(0, 0, mav.MAV_FRAME_LOCAL_NED, 0.1, 0.1, 2, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0))
    assert ap.counts["landing_target_bad_frame"] == 1 and ap.counts["landing_target_angles_ignored"] == 1
    assert any("coordinate frame" in e.text for e in ap.events)


def test_mavutil_client_enters_precision_landing() -> None:
    """A standard client (pymavlink mavutil): LANDING_TARGET stream, MAV_CMD_NAV_LAND with
    param2 = 2 is accepted and the HEARTBEAT reports PX4's AUTO_PRECLAND (main 4, sub 9)."""
    with _served(15.0, start_world=(0.0, 0.0, 2.0)) as (ap, c):
        c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert c.wait_heartbeat(timeout=3) is not None
        for _ in range(10):
            c.mav.landing_target_send(0, 0, mav.MAV_FRAME_LOCAL_NED, 0, 0, 2.0, 0, 0, 0.2, 0.1, 0.0, [1, 0, 0, 0],
                                      mav.LANDING_TARGET_TYPE_VISION_FIDUCIAL, 1)
            time.sleep(0.03)
        c.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 2, 0, float("nan"), 0, 0, 0)
        assert _drain(c, "COMMAND_ACK", 2).result == mav.MAV_RESULT_ACCEPTED
        hb = _drain(c, "HEARTBEAT", 3, lambda m: m.get_srcSystem() == 1 and m.custom_mode == (4 << 16 | 9 << 24))
        assert hb is not None
    assert ap.counts["landing_target"] >= 5


def test_an_acceleration_feed_forward_removes_the_velocity_loops_lag() -> None:
    """SET_POSITION_TARGET_LOCAL_NED with velocity and acceleration (type mask 0x407): the rigid
    plant's cascade adds the acceleration to its velocity loop's output, as PX4's does; a ramp of
    1.5 m/s^2 (a car speeding up) is tracked with a small fraction of the lag without it."""
    lag = {}
    for with_a in (False, True):
        s = Lockstep(start_world=(0.0, 0.0, 2.0))
        s.run(0.5)
        assert s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) in (mav.MAV_RESULT_ACCEPTED,
                                                                mav.MAV_RESULT_TEMPORARILY_REJECTED)
        a, t0 = 1.5, s.ap.now
        errs = []

        def each() -> None:
            t = s.ap.now - t0
            v = a * min(t, 2.0)
            acc = a if t < 2.0 else 0.0
            s.cl.send(s.cl.mav.set_position_target_local_ned_encode(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x407 if with_a else 0x5C7, 0, 0, 0, v, 0, 0,
                acc if with_a else 0, 0, 0, 0, 0))
            if 1.0 < t < 2.0:
                errs.append(v - s.ap.state.v_world[1])  # NED north is world y
        s.run(0.1, each)
        assert s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
        t0 = s.ap.now
        s.run(2.2, each)
        assert s.ap.mode == "offboard"
        lag[with_a] = float(np.mean(errs))
    assert lag[False] > 0.4, lag  # ~ a / MPC_XY_VEL_P_ACC (1.5 / 1.8)
    assert abs(lag[True]) < 0.25 * lag[False], lag
