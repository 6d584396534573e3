"""A SITL-style mock autopilot: real MAVLink 2 over UDP, PX4 or ArduPilot conventions, simulated dynamics.

Ports follow PX4 SITL: it listens on 127.0.0.1:14580 and sends to 127.0.0.1:14540 (offboard APIs
such as MAVSDK) and 127.0.0.1:14550 (ground stations), and answers any peer that writes to it.

Modes (``HEARTBEAT.custom_mode``, always the current one):

| mode      | PX4 (main<<16 | sub<<24)      | ArduCopter |
|-----------|-------------------------------|------------|
| manual    | MANUAL 65536                  | STABILIZE 0 |
| hold      | AUTO_LOITER 50593792          | LOITER 5   |
| takeoff   | AUTO_TAKEOFF 33816576         | GUIDED 4 (takeoff) |
| land      | AUTO_LAND 100925440           | LAND 9     |
| offboard  | OFFBOARD 393216               | GUIDED 4   |

Behaviour (documented in docs/autopilot.md): arming checks with a STATUSTEXT reason; offboard /
guided entry only while setpoints stream (one within ``0.5 s``); offboard-loss failsafe (no setpoint
for ``COM_OF_LOSS_T`` s: hold, then land after ``UT_FS_LAND_T`` s); geofence (``GF_MAX_HOR_DIST``,
``GF_MAX_VER_DIST`` from home: hold); auto-disarm ``COM_DISARM_LAND`` s after landing. External
vision (VISION_POSITION_ESTIMATE, ODOMETRY) is blended into the autopilot's own position
estimate, which otherwise drifts as a random walk; SYS_STATUS reports the vision sensor bit and
a STATUSTEXT says when fusion starts and stops.

The pieces: ``modes`` (mode encodings), ``params`` (parameters and their protocol),
``estimator`` (the position estimate and its vision fusion), ``telemetry`` (the streams), and
``core`` (commands, setpoints, failsafes, control, dynamics); ``process`` runs it in a process of
its own, ``cli`` is ``uavtrack sim autopilot``.

Time is a parameter: :meth:`MockAutopilot.step` advances a simulated clock (lockstep, used by
``uavtrack fly`` and the tests); :meth:`MockAutopilot.serve` runs it against wall time.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.autopilot.estimator import PositionEstimator
from sim.autopilot.modes import ModeCodec
from sim.autopilot.mission import MissionServer
from sim.autopilot.params import Parameters, param_name
from sim.autopilot.precland import OPPORTUNISTIC, REQUIRED, LandingTargetEstimator, PrecLand
from sim.autopilot.telemetry import HOME_ALT, Telemetry
from sim.quadrotor import Quadrotor, yaw_of
from sim.vehicle import G, DynamicsLimits, VehicleState, step as vehicle_step
from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import MavEndpoint, SigningConfig, Transport, mav
from uavtrack.frames import R_from_quat_xyzw, rot_z

SETPOINT_FRESH_S = 0.5
MAX_POS_M = 1.0e4  # a position from the network farther than this from the origin is refused
MAX_SPEED_M_S = 100.0  # velocities, accelerations [m/s^2] and rates [rad/s] are refused above this
STATUSTEXT_REPEAT_S = 1.0
APM_GUIDED_TIMEOUT_S = 3.0  # ArduCopter stops (holds) when GUIDED velocity setpoints stop for this long  # the same STATUSTEXT at most once per this


def command_params(m: Any) -> list[float]:
    """Params 1-7 of a COMMAND_LONG, or of a COMMAND_INT (x, y: degrees * 1e7 in global frames,
    metres * 1e4 in local ones; z as is), as floats."""
    if m.get_type() == "COMMAND_LONG":
        return [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
    scale = 1e-7 if m.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_INT,
                                 mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                                 mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT) else 1e-4
    return [m.param1, m.param2, m.param3, m.param4, m.x * scale, m.y * scale, m.z]


def in_range(values: Any, limit: float) -> bool:
    """All finite and within +-limit."""
    a = np.asarray(values, float)
    return bool(np.all(np.isfinite(a)) and np.all(np.abs(a) <= limit))
HISTORY_MAX = 5000  # dynamics steps kept for a reader that samples an IMU from them


@dataclass
class Setpoint:
    t: float
    p: np.ndarray | None = None  # world
    v: np.ndarray | None = None
    a: np.ndarray | None = None
    yaw: float | None = None  # world yaw
    yaw_rate: float | None = None  # world yaw rate (z up)


@dataclass
class Event:
    t: float
    kind: str
    text: str


VEL_I_ZONE_Z = 0.15  # [m/s]


class MockAutopilot:
    """The mock autopilot over any :class:`Transport`. ``rng`` drives the estimator drift."""

    def __init__(self, transport: Transport, *, flavour: str = "px4", sysid: int = 1, compid: int = 1,
                 signing: SigningConfig | None = None, home_world: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 rest_height: float = 0.1, start_world: tuple[float, float, float] | None = None,
                 start_yaw: float = 0.0, rng: np.random.Generator | None = None, tlog: str | Path | None = None,
                 limits: DynamicsLimits = DynamicsLimits(), params: dict[str, float] | None = None,
                 estimator_drift: float = 0.02, now: float = 0.0, plant: str = "rigid"):
        self.modes = ModeCodec(flavour)
        self.flavour = flavour
        self.now = now
        self.t0 = now
        self.ep = MavEndpoint(transport, sysid, compid, signing, tlog, clock=lambda: self.now)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.home = np.asarray(home_world, float)
        self.rest_height = rest_height
        st = np.array(start_world if start_world is not None else (home_world[0], home_world[1], rest_height), float)
        st[2] = max(st[2], rest_height)
        self.state = VehicleState(p_world=st, yaw=start_yaw, on_ground=st[2] <= rest_height + 1e-9)
        self.limits = limits
        self.counts: Counter[str] = Counter()
        self.params = Parameters(params, sysid, self.counts)
        if "SIM_ACC_NOISE" not in (params or {}):
            self.params["SIM_ACC_NOISE"] = estimator_drift
        self.mode = self.modes.initial
        self.armed = False
        self.setpoint: Setpoint | None = None
        self.hold_p: np.ndarray | None = None
        self.takeoff_z: float | None = None
        self.failsafe_t: float | None = None
        self.landed_since: float | None = now
        self.est = PositionEstimator(self.state.p_world, self.params["SIM_ACC_NOISE"], self.rng, t0=now)
        if not self.state.on_ground:  # started in the air (a scenario's start): armed, holding there
            self.armed, self.mode, self.hold_p, self.landed_since = True, "hold", self.est.p_est.copy(), None
        self.telemetry = Telemetry(self)
        self.mission = MissionServer(self.ep.mav, self.ep.send, self.counts)
        self.took_off = not self.state.on_ground  # since arming (for the pre-flight auto-disarm)
        self._last_text: dict[str, float] = {}
        self.events: list[Event] = []
        self.snapshot: tuple[float, VehicleState] = (self.now, self.state)
        self._history: deque[tuple[float, VehicleState]] = deque([self.snapshot], maxlen=HISTORY_MAX)
        self.on_step: Any = None  # called after every step (the process runner publishes the state)
        self.wind: Any = None  # a sim.wind.WindField: the weather the vehicle flies in (None: still air)
        self.actuation_delay_s = 0.0  # the plant's: a command acts on the thrust this much later [s]
        self._act_queue: deque = deque()
        self._act_applied: tuple = (np.zeros(3), None, 0.0, None)  # what acts until the first command arrives
        self._a_ff: np.ndarray | None = None  # the offboard setpoint's acceleration feed-forward (world)
        self.vel_i = np.zeros(3)  # the velocity loop's integral, as a velocity offset (world) [m/s]
        self.timesync_offset_ns: float | None = None  # the companion's clock minus ours (TIMESYNC)
        # precision landing on LANDING_TARGET (sim/autopilot/precland.py)
        self.landing_target: LandingTargetEstimator | None = None
        self.precland: PrecLand | None = None
        self.precland_mode = REQUIRED
        self._timesync_sent: int | None = None
        self._timesync_next = now
        # the plant: "rigid", a force-level quadrotor under PX4's cascade (sim/quadrotor.py), its
        # mass, motors and inertia off the nominal by a seeded +-20 %; "kinematic", the first-order
        # velocity tracker of sim/vehicle.py (faster, for tests of the autopilot's logic)
        if plant not in ("rigid", "kinematic"):
            raise ValueError(f"plant must be 'rigid' or 'kinematic', got {plant!r}")
        self.quad: Quadrotor | None = None
        if plant == "rigid":
            self.quad = Quadrotor(np.random.default_rng(self.rng.bit_generator.seed_seq.spawn(1)[0]),  # type: ignore[attr-defined]
                                  rest_height=rest_height)
            q = self.quad.s
            q.p = self.state.p_world.copy()
            q.R = rot_z(start_yaw)
            q.on_ground = self.state.on_ground
            if not q.on_ground:  # hovering: the rotors carry the plant's weight
                q.f = np.full(4, self.quad.m * G / 4.0)
                self.quad.m_hat = self.quad.m / self.quad.k_motor  # it has been flying: the estimate has converged
            self.state = self._state_of_quad()
            self.snapshot = (self.now, self.state)
            self._history = deque([self.snapshot], maxlen=HISTORY_MAX)

    def _state_of_quad(self) -> VehicleState:
        """The rigid body's state as the rest of the simulation reads it."""
        assert self.quad is not None
        q = self.quad.s
        return VehicleState(q.p.copy(), q.v.copy(), self.quad.a_thrust_world.copy() if not q.on_ground else np.zeros(3),
                            yaw_of(q.R), float((q.R @ q.w)[2]), q.on_ground, q.w.copy(), self.quad.a_ext_world.copy(),
                            q.R.copy())

    # -- what the estimator knows -------------------------------------------------------------------
    @property
    def p_est(self) -> np.ndarray:
        """The autopilot's own position estimate (world)."""
        return self.est.p_est

    @property
    def v_est(self) -> np.ndarray:
        """The velocity the autopilot flies on and reports (world): its estimator's once vision is
        fused, before that the vehicle's (the mock has no IMU-only velocity worth flying on)."""
        return self.est.v_est if self.est.vision_used else self.state.v_world

    @property
    def vision_count(self) -> int:
        return self.est.vision_count

    @property
    def vision_used(self) -> bool:
        return self.est.vision_used

    def custom_mode(self, mode: str | None = None) -> int:
        """HEARTBEAT.custom_mode of ``mode`` (default: the current one) in this flavour's encoding."""
        return self.modes.custom_mode(mode or self.mode)

    def drain_history(self) -> list[tuple[float, VehicleState]]:
        """Every dynamics step's (time, state) since the last call (the first includes the start)."""
        out = list(self._history)
        self._history.clear()
        return out

    # -- modes and arming ------------------------------------------------------------------------
    def _event(self, kind: str, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """An event, and its STATUSTEXT: the same text at most once per STATUSTEXT_REPEAT_S (a
        condition that persists must not flood the link)."""
        last = self._last_text.get(text)
        if last is not None and self.now - last < STATUSTEXT_REPEAT_S:
            self.counts["statustext_suppressed"] += 1
            return
        self._last_text[text] = self.now
        self.events.append(Event(self.now, kind, text))
        self.ep.send(self.ep.mav.statustext_encode(severity, text.encode()[:50]))

    def _setpoint_fresh(self) -> bool:
        return self.setpoint is not None and self.now - self.setpoint.t <= SETPOINT_FRESH_S

    def set_mode(self, mode: str) -> tuple[int, str]:
        """Switch mode; returns (MAV_RESULT, reason)."""
        if mode == self.mode:
            return mav.MAV_RESULT_ACCEPTED, ""
        if mode == "offboard" and not self._setpoint_fresh() and self.flavour == "px4":
            # PX4 enters offboard only while setpoints stream; ArduCopter's GUIDED holds without them
            return mav.MAV_RESULT_TEMPORARILY_REJECTED, "offboard rejected: no setpoint stream"
        if mode in ("land", "precland") and not self.armed:
            return mav.MAV_RESULT_DENIED, f"{mode} rejected: disarmed"
        if mode == "precland":
            self.precland = PrecLand(self.params, self.precland_mode)
            self.precland.start(self.now, self.est.p_est)
            self.precland_mode = REQUIRED  # AUTO_PRECLAND by DO_SET_MODE next time (a NAV_LAND sets its own)
        if mode == "takeoff":
            if not self.armed:
                return mav.MAV_RESULT_DENIED, "takeoff rejected: disarmed"
            self.takeoff_z = self.est.p_est[2] + self.params["MIS_TAKEOFF_ALT"]
        if mode == "hold":
            self.hold_p = self.est.p_est.copy()
        self.mode = mode
        self.failsafe_t = None
        self._event("mode", f"mode {mode}")
        return mav.MAV_RESULT_ACCEPTED, ""

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        if arm == self.armed:
            return mav.MAV_RESULT_ACCEPTED, ""
        if not arm:
            if not self.state.on_ground and not force:
                return mav.MAV_RESULT_DENIED, "disarm rejected: in air"
            self.armed = False
            self.failsafe_t = None
            self._event("disarm", "disarmed")
            return mav.MAV_RESULT_ACCEPTED, ""
        if not force:
            if self.now - self.t0 < 1.0:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED, "arming denied: estimator not ready"
            if not self.state.on_ground:
                return mav.MAV_RESULT_DENIED, "arming denied: not landed"
            if self.outside_fence(self.est.p_est):
                return mav.MAV_RESULT_DENIED, "arming denied: outside geofence"
            if self.mode == "land":
                return mav.MAV_RESULT_DENIED, "arming denied: land mode"
        self.armed = True
        self.took_off = not self.state.on_ground
        self.landed_since = self.now
        self._event("arm", "armed")
        return mav.MAV_RESULT_ACCEPTED, ""

    def outside_fence(self, p: np.ndarray) -> bool:
        d = p - self.home
        return bool(np.hypot(d[0], d[1]) > self.params["GF_MAX_HOR_DIST"] or d[2] > self.params["GF_MAX_VER_DIST"])

    # -- message handling -------------------------------------------------------------------------
    def _for_us(self, m: Any, component: bool = True) -> bool:
        """PX4's rule: a message with a target is for us when it names our system (or 0, broadcast)
        and, where it has one, our component (or 0). Others are ignored (counted)."""
        ok = int(getattr(m, "target_system", 0)) in (0, self.ep.mav.srcSystem)
        if ok and component and hasattr(m, "target_component"):
            ok = int(m.target_component) in (0, self.ep.mav.srcComponent)
        if not ok:
            self.counts["not_for_us"] += 1
        return ok

    def _ack(self, m: Any, command: int, result: int) -> None:
        self.ep.send(self.ep.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def handle(self, m: Any) -> None:
        t = m.get_type()
        self.counts[f"rx_{t}"] += 1
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(m):
                return
            result, reason = self._command(m.command, command_params(m))
            if reason:
                self._event("reject" if result != mav.MAV_RESULT_ACCEPTED else "info", reason, mav.MAV_SEVERITY_WARNING)
            self._ack(m, m.command, result)
        elif t == "SET_MODE":
            if not self._for_us(m, component=False):
                return
            mode = self.modes.from_set_mode(m.base_mode, m.custom_mode)
            result, reason = self.set_mode(mode) if mode is not None else (mav.MAV_RESULT_DENIED, "set mode: unknown mode")
            if reason:
                self._event("reject", reason, mav.MAV_SEVERITY_WARNING)
            self._ack(m, mav.MAV_CMD_DO_SET_MODE, result)  # as PX4 answers a SET_MODE
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(m):
                self._setpoint(m)
        elif t == "VISION_POSITION_ESTIMATE":
            self._vision(np.array([m.x, m.y, m.z], float), (m.roll, m.pitch, m.yaw), m.covariance[0], m.usec)
        elif t == "ODOMETRY":
            if m.frame_id in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
                self.counts["odometry"] += 1
                v_world, v_sigma = None, 0.0
                vel = np.array([m.vx, m.vy, m.vz], float)
                if int(self.params["EKF2_EV_CTRL"]) & 4 and np.all(np.isfinite(vel)) and np.all(np.isfinite(m.q)) \
                        and in_range(vel, 100.0):
                    w, x, y, z = (float(c) for c in m.q)
                    R_ned_frd = R_from_quat_xyzw([x, y, z, w])
                    v_ned = R_ned_frd @ vel if m.child_frame_id == mav.MAV_FRAME_BODY_FRD else vel
                    v_world = ml.world_from_ned(v_ned)
                    vc = float(m.velocity_covariance[0])
                    v_sigma = math.sqrt(vc) if math.isfinite(vc) and vc > 0 else 0.0
                self._vision(np.array([m.x, m.y, m.z], float), tuple(m.q), m.pose_covariance[0], m.time_usec,
                             int(m.reset_counter), v_world, v_sigma)
            else:
                self.counts["vision_bad_frame"] += 1
        elif t == "LANDING_TARGET":
            self._landing_target(m)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if not self._for_us(m):
                return
            if t == "PARAM_REQUEST_LIST":
                self.params.request_list(self.ep.mav, self.ep.send)
            elif t == "PARAM_REQUEST_READ":
                self.params.request_read(m, self.ep.mav, self.ep.send)
            elif self.params.set(m, self.ep.mav, self.ep.send) != "ok":
                self._event("param", f"param {param_name(m.param_id)[:16]} refused", mav.MAV_SEVERITY_WARNING)
        elif t.startswith("MISSION_"):
            if self._for_us(m) and not self.mission.handle(m):
                self.counts["ignored"] += 1
        elif t in ("HEARTBEAT", "SYSTEM_TIME", "TIMESYNC", "PING"):
            if t == "TIMESYNC" and m.tc1 == 0:
                self.ep.send(self.ep.mav.timesync_encode(int(self.now * 1e9), m.ts1))
            elif t == "TIMESYNC" and self._timesync_sent is not None and m.ts1 == self._timesync_sent:
                # the companion's answer to ours: its clock minus ours, at the round trip's middle
                now_ns = int(self.now * 1e9)
                off = m.tc1 - (m.ts1 + now_ns) / 2
                if now_ns - m.ts1 < 100_000_000:  # a slow round trip says little
                    self.timesync_offset_ns = off if self.timesync_offset_ns is None else \
                        self.timesync_offset_ns + 0.2 * (off - self.timesync_offset_ns)
                self._timesync_sent = None
        else:
            self.counts["ignored"] += 1

    def _command(self, c: int, p: list[float]) -> tuple[int, str]:
        """One command (COMMAND_LONG or COMMAND_INT, params 1-7 as floats): (MAV_RESULT, reason)."""
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return mav.MAV_RESULT_DENIED, "arm: param1 missing"
            return self.arm(p[0] > 0.5, force=math.isfinite(p[1]) and int(p[1]) == 21196)
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return mav.MAV_RESULT_DENIED, "takeoff rejected: disarmed"
            alt = p[6]
            rel = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt) else (alt - HOME_ALT if alt > 100 else alt)
            if not 0.0 <= rel <= self.params["GF_MAX_VER_DIST"]:
                return mav.MAV_RESULT_DENIED, "takeoff rejected: altitude out of range"
            r = self.set_mode("takeoff")
            self.takeoff_z = self.home[2] + self.rest_height + max(rel, 0.3)
            return r
        if c == mav.MAV_CMD_NAV_LAND:
            # param2: PX4's precision land mode (0 none, 1 opportunistic, 2 required), as a mission's land item
            plm = int(p[1]) if math.isfinite(p[1]) else 0
            if plm in (OPPORTUNISTIC, REQUIRED) and self.flavour == "px4":
                self.precland_mode = plm
                return self.set_mode("precland")
            return self.set_mode("land")
        if c == mav.MAV_CMD_DO_SET_MODE:
            mode = self.modes.from_command(p[0], p[1], p[2])
            if mode is None:
                return mav.MAV_RESULT_DENIED, "set mode: unknown mode"
            return self.set_mode(mode)
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]) or not math.isfinite(p[1]):
                return mav.MAV_RESULT_DENIED, ""
            self.telemetry.set_interval(int(p[0]), p[1])
            return mav.MAV_RESULT_ACCEPTED, ""
        if c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_GET_HOME_POSITION):
            mid = (int(p[0]) if math.isfinite(p[0]) else -1) if c == mav.MAV_CMD_REQUEST_MESSAGE else \
                (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                 else mav.MAVLINK_MSG_ID_HOME_POSITION)
            if not self.telemetry.send(mid):
                return mav.MAV_RESULT_UNSUPPORTED, ""
            return mav.MAV_RESULT_ACCEPTED, ""
        if c == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode("land")
        return mav.MAV_RESULT_UNSUPPORTED, ""

    def _setpoint(self, m: Any) -> None:
        tm = m.type_mask
        vals = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate]
        used = [v for i, v in enumerate(vals) if not tm & (1 << (i if i < 9 else i + 1))]
        if not all(math.isfinite(v) for v in used):
            self.counts["setpoint_nan"] += 1
            return
        limits = [MAX_POS_M] * 3 + [MAX_SPEED_M_S] * 6 + [2 * math.pi, MAX_SPEED_M_S]
        if any(abs(v) > lim for i, (v, lim) in enumerate(zip(vals, limits)) if not tm & (1 << (i if i < 9 else i + 1))):
            self.counts["setpoint_out_of_range"] += 1
            return
        frame = m.coordinate_frame
        if frame not in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED, mav.MAV_FRAME_BODY_NED,
                         mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_FRD):
            self.counts["setpoint_bad_frame"] += 1
            return
        yaw_ned = ml.yaw_ned_from_world(self.state.yaw)

        def conv(v: np.ndarray, offset: bool) -> np.ndarray:
            if frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_FRD):
                c, s = math.cos(yaw_ned), math.sin(yaw_ned)
                v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
            w = ml.world_from_ned(v)
            return w + (self.est.p_est if offset else self.home)

        sp = Setpoint(self.now)
        if not tm & 0b111:
            sp.p = conv(np.array([m.x, m.y, m.z]), frame in (mav.MAV_FRAME_LOCAL_OFFSET_NED,
                                                             mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_FRD))
        if not tm & 0b111000:
            sp.v = conv(np.array([m.vx, m.vy, m.vz]), False) - self.home
        if not tm & 0b111000000:
            sp.a = conv(np.array([m.afx, m.afy, m.afz]), False) - self.home
        if not tm & 1024:
            sp.yaw = ml.yaw_world_from_ned(m.yaw)
        if not tm & 2048:
            sp.yaw_rate = -m.yaw_rate
        if sp.p is None and sp.v is None and sp.a is None and sp.yaw is None and sp.yaw_rate is None:
            self.counts["setpoint_empty"] += 1
            return
        self.setpoint = sp
        self.counts["setpoints"] += 1

    def _vision(self, p_ned: np.ndarray, attitude: tuple, var_x: float, usec: int = 0,
                reset_counter: int | None = None, v_world: np.ndarray | None = None, v_sigma: float = 0.0) -> None:
        """An external-vision position (NED, from VISION_POSITION_ESTIMATE or ODOMETRY): checked
        (finite, within MAX_POS_M, attitude finite) before it can touch the estimate. Its time: the
        stamp ``usec`` (the companion's clock) carried onto ours through TIMESYNC when synced and
        plausible (within 1 s), else the arrival; less EKF2_EV_DELAY."""
        if not in_range(p_ned, MAX_POS_M) or not all(math.isfinite(float(x)) for x in attitude):
            self.counts["vision_rejected"] += 1
            self.counts["vision_out_of_range"] += 1
            return
        sigma = math.sqrt(var_x) if math.isfinite(var_x) and var_x > 0 else 0.0
        t_meas = self._stamp_time(usec, "vision_stamp_implausible") - self.params["EKF2_EV_DELAY"] * 1e-3
        r = self.est.vision(ml.world_from_ned(p_ned) + self.home, self.now, sigma, t_meas, reset_counter,
                            v_world, v_sigma, min_sigma=self.params["EKF2_EVP_NOISE"],
                            min_vel_sigma=self.params["EKF2_EVV_NOISE"], gate_sigma=self.params["EKF2_EVP_GATE"])
        if r in ("rejected", "late"):
            self.counts["vision_rejected"] += 1
            if r == "late":
                self.counts["vision_late"] += 1
        elif r == "started":
            self._event("vision", "EKF: fusing external vision")
        elif r == "reset":
            self.counts["vision_resets"] += 1
            self._event("vision", "EKF: reset to external vision", mav.MAV_SEVERITY_WARNING)

    def _stamp_time(self, usec: int, implausible: str) -> float:
        """A companion stamp [us] on our clock through TIMESYNC when synced and plausible (within
        1 s; else counted under ``implausible``), else the arrival time."""
        if usec and self.timesync_offset_ns is not None:
            t_ap = (int(usec) * 1000 - self.timesync_offset_ns) * 1e-9
            if abs(t_ap - self.now) <= 1.0:
                return t_ap
            self.counts[implausible] += 1
        return self.now

    def _landing_target(self, m: Any) -> None:
        """LANDING_TARGET (149): with position_valid in LOCAL_NED the target's position (checked,
        its time through TIMESYNC as for vision) goes to the landing-target estimator; another
        frame is refused with a STATUSTEXT; angle-only reports are counted (sim/autopilot/precland.py)."""
        if not getattr(m, "position_valid", 0):
            self.counts["landing_target_angles_ignored"] += 1
            return
        if m.frame != mav.MAV_FRAME_LOCAL_NED:
            self.counts["landing_target_bad_frame"] += 1
            self._event("reject", f"landing target: coordinate frame {m.frame} unsupported", mav.MAV_SEVERITY_WARNING)
            return
        p_ned = np.array([m.x, m.y, m.z], float)
        if not in_range(p_ned, MAX_POS_M):
            self.counts["landing_target_out_of_range"] += 1
            return
        t_meas = self._stamp_time(m.time_usec, "landing_target_stamp_implausible")
        p = ml.world_from_ned(p_ned) + self.home
        if self.landing_target is None:
            self.landing_target = LandingTargetEstimator(self.params["LTEST_ACC_UNC"], self.params["LTEST_MEAS_UNC"],
                                                         moving=int(self.params["LTEST_MODE"]) == 0)
        self.landing_target.update(t_meas, p, float(self.est.p_est[2] - p[2]))
        self.counts["landing_target"] += 1

    # -- control and dynamics ---------------------------------------------------------------------
    def _velocity_integral(self, v_cmd: np.ndarray | None, dt: float) -> np.ndarray | None:
        """PX4's velocity loop is PID (MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_P/I/D_ACC); the vehicle
        model's is P with gain 1 / tau_v. The integral, I * integral of (v_cmd - v), enters as the
        velocity offset I tau_v * integral that gives the same acceleration; it rejects a steady
        force (wind drag horizontally, ground effect and a thrust mismatch vertically), bounded by
        the tilt limit's acceleration (horizontal) and g / 2 (vertical), and clears on the ground
        or disarmed. The vertical one integrates only while the error is under VEL_I_ZONE_Z (a
        step's lag would wind it up and slow the settling; a steady force's error is small)."""
        ki_xy, ki_z = self.params["MPC_XY_VEL_I_ACC"], self.params["MPC_Z_VEL_I_ACC"]
        if v_cmd is None or not self.armed or self.state.on_ground or (ki_xy <= 0 and ki_z <= 0):
            self.vel_i[:] = 0.0
            return v_cmd
        tau = self.limits.tau_v
        err = np.asarray(v_cmd, float) - self.state.v_world
        self.vel_i[:2] += ki_xy * tau * err[:2] * dt
        if abs(err[2]) < VEL_I_ZONE_Z:  # conditional integration: a climb's lag does not wind it up
            self.vel_i[2] += ki_z * tau * err[2] * dt
        lim = G * np.tan(np.radians(self.limits.max_tilt_deg)) * tau
        n = float(np.hypot(*self.vel_i[:2]))
        if n > lim:
            self.vel_i[:2] *= lim / n
        self.vel_i[2] = float(np.clip(self.vel_i[2], -0.5 * G * tau, 0.5 * G * tau))
        return np.asarray(v_cmd, float) + self.vel_i

    def _command_velocity(self) -> tuple[np.ndarray | None, float | None, float | None]:
        """The velocity setpoint (world), yaw and yaw rate the mode commands; an offboard
        setpoint's acceleration feed-forward goes to the rigid plant's cascade as ``_a_ff`` (added
        to its velocity loop's output, as PX4's PositionControl adds it), to the kinematic plant
        as the velocity offset a tau_v that gives the same acceleration."""
        kp = self.params["MPC_XY_P"]
        self._a_ff = None
        if not self.armed:
            return None, None, None
        if self.mode == "offboard" and (self.setpoint is None or (self.flavour == "ardupilot" and
                                                                  self.now - self.setpoint.t > APM_GUIDED_TIMEOUT_S)):
            # ArduCopter's GUIDED without a (recent) setpoint: hold where it is
            if self.state.on_ground:
                return np.zeros(3), None, 0.0
            if self.hold_p is None:
                self.hold_p = self.est.p_est.copy()
            return kp * (self.hold_p - self.est.p_est), None, 0.0
        if self.mode == "offboard" and self.setpoint is not None:
            self.hold_p = None
            sp = self.setpoint
            v = np.zeros(3)
            if sp.p is not None:
                v += kp * (sp.p - self.est.p_est)
            if sp.v is not None:
                v += sp.v
            if sp.a is not None:
                if self.quad is None:
                    v += sp.a * self.limits.tau_v
                else:
                    self._a_ff = sp.a.copy()
            return v, sp.yaw, sp.yaw_rate
        if self.mode == "takeoff":
            z = self.takeoff_z if self.takeoff_z is not None else self.est.p_est[2] + 1.5
            hp = self.hold_p if self.hold_p is not None else self.est.p_est
            v = np.array([kp * (hp[0] - self.est.p_est[0]), kp * (hp[1] - self.est.p_est[1]), np.clip(1.5 * (z - self.est.p_est[2]), -1, 1)])
            if abs(z - self.est.p_est[2]) < 0.05:
                # PX4 holds after a take-off; ArduCopter stays in GUIDED, holding there
                self.hold_p = np.array([hp[0], hp[1], z])
                self.set_mode("hold" if self.flavour == "px4" else "offboard")
                self.hold_p = np.array([hp[0], hp[1], z])
            return v, None, 0.0
        if self.mode == "precland" and self.precland is not None:
            n_ev = len(self.precland.events)
            v = self.precland.step(self.now, self.est.p_est, self.landing_target, self.home, self.state.on_ground)
            for text in self.precland.events[n_ev:]:
                self._event("precland", text)
            return v, None, 0.0
        if self.mode == "land":
            hp = self.hold_p if self.hold_p is not None else self.est.p_est
            return np.array([kp * (hp[0] - self.est.p_est[0]), kp * (hp[1] - self.est.p_est[1]),
                             -self.params["MPC_LAND_SPEED"]]), None, 0.0
        if self.mode in ("hold", "position", "altitude", "manual"):
            if self.state.on_ground:
                return np.zeros(3), None, 0.0
            if self.hold_p is None:
                self.hold_p = self.est.p_est.copy()
            return kp * (self.hold_p - self.est.p_est), None, 0.0
        return np.zeros(3), None, 0.0

    def step(self, dt: float) -> None:
        """Advance the simulated clock by ``dt`` [s]: messages in, failsafes, dynamics, telemetry out."""
        for m in self.ep.poll():
            self.handle(m)
        self.now += dt
        # offboard loss failsafe (PX4; ArduCopter's GUIDED just stops and holds, see _command_velocity)
        if self.flavour == "px4" and self.mode == "offboard" and self.armed and self.setpoint is not None and \
                self.now - self.setpoint.t > self.params["COM_OF_LOSS_T"]:
            self.set_mode("hold")
            self.failsafe_t = self.now
            self._event("failsafe", "failsafe: offboard lost, hold", mav.MAV_SEVERITY_CRITICAL)
        if not self.armed:
            self.failsafe_t = None  # failsafe states clear on disarm
        if self.failsafe_t is not None and self.mode == "hold" and self.now - self.failsafe_t > self.params["UT_FS_LAND_T"]:
            self.failsafe_t = None
            if self.state.on_ground:
                self._event("failsafe", "failsafe: on the ground, holding")
            elif self.set_mode("land")[0] == mav.MAV_RESULT_ACCEPTED:
                self._event("failsafe", "failsafe: landing", mav.MAV_SEVERITY_CRITICAL)
        if self.armed and not self.state.on_ground and self.outside_fence(self.est.p_est) and \
                self.mode not in ("hold", "land", "precland"):
            self.set_mode("hold")
            self.hold_p = self.est.p_est.copy()
            self.hold_p[:2] = self.home[:2] + (self.hold_p[:2] - self.home[:2]) * 0.95
            self.hold_p[2] = min(self.hold_p[2], self.home[2] + 0.95 * self.params["GF_MAX_VER_DIST"])
            self._event("geofence", "geofence breached: hold", mav.MAV_SEVERITY_CRITICAL)
        v_cmd, yaw_cmd, yaw_rate = self._command_velocity()
        a_ff = self._a_ff
        if self.quad is None:
            v_cmd = self._velocity_integral(v_cmd, dt)
        else:  # the cascade's own velocity PID; its integral gains are the parameters
            K = self.quad.K
            if (K.vel_i_xy, K.vel_i_z) != (self.params["MPC_XY_VEL_I_ACC"], self.params["MPC_Z_VEL_I_ACC"]):
                self.quad.K = replace(K, vel_i_xy=self.params["MPC_XY_VEL_I_ACC"], vel_i_z=self.params["MPC_Z_VEL_I_ACC"])
        if self.actuation_delay_s > 0:  # the command acts on the thrust actuation_delay_s later
            self._act_queue.append((self.now, v_cmd, yaw_cmd, yaw_rate, a_ff))
            while self._act_queue and self._act_queue[0][0] <= self.now - self.actuation_delay_s + 1e-9:
                self._act_applied = self._act_queue.popleft()[1:]
            v_cmd, yaw_cmd, yaw_rate, a_ff = self._act_applied
        prev = self.state
        dist = None
        if self.wind is not None:  # rotor drag on the airspeed, ground effect (sim/wind.py)
            dist, _ = self.wind.acceleration(self.now, prev.p_world, prev.v_world, prev.a_world)
        if self.quad is not None:  # the cascade flies on the estimator's velocity, as PX4's does
            self.quad.step(dt, v_cmd, yaw_cmd, yaw_rate, self.armed, dist, v_meas=self.v_est, a_ff=a_ff)
            self.state = self._state_of_quad()
        else:
            self.state = vehicle_step(self.state, dt, v_cmd, yaw_cmd, yaw_rate, self.armed, self.rest_height,
                                      self.limits, disturbance=dist)
        # estimator: IMU-propagated state that drifts unless external vision pulls it back
        self.est.drift = self.params["SIM_ACC_NOISE"]
        self.est.propagate(self.state.a_motion_world() if not self.state.on_ground else np.zeros(3), dt,
                           still=self.state.on_ground and not self.armed, on_ground=self.state.on_ground)
        if self.now >= self._timesync_next:  # TIMESYNC to the companion, to carry its stamps onto this clock
            self._timesync_next = self.now + 1.0
            self._timesync_sent = int(self.now * 1e9)
            self.ep.send(self.ep.mav.timesync_encode(0, self._timesync_sent))
        if self.est.timed_out(self.now):
            self._event("vision", "EKF: external vision lost", mav.MAV_SEVERITY_WARNING)
        # landed detection and auto-disarm: COM_DISARM_LAND after a landing, COM_DISARM_PRFLT when
        # armed on the ground without taking off (PX4's two rules; a negative value disables)
        if self.state.on_ground:
            if self.landed_since is None:
                self.landed_since = self.now
                if self.armed:
                    self._event("landed", "landed")
            wait = self.params["COM_DISARM_LAND" if self.took_off else "COM_DISARM_PRFLT"]
            if self.armed and self.mode != "takeoff" and wait >= 0 and self.now - self.landed_since > wait and \
                    (self.mode in ("land", "precland") or (v_cmd is not None and v_cmd[2] <= 0)):
                self.armed = False
                self.failsafe_t = None
                self._event("disarm", "disarmed: landed" if self.took_off else "disarmed: not taken off")
                if self.mode in ("land", "precland"):
                    self.mode = self.modes.after_landing
        else:
            self.landed_since = None
            if self.armed:
                self.took_off = True
        self.telemetry.tick()
        self.snapshot = (self.now, self.state)  # one assignment: a consistent pair for other threads
        self._history.append(self.snapshot)  # every step's state, for an IMU sampled by another thread
        if self.on_step is not None:
            self.on_step(self)

    # -- telemetry --------------------------------------------------------------------------------
    def landed_state(self) -> int:
        if self.state.on_ground:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode in ("land", "precland"):
            return mav.MAV_LANDED_STATE_LANDING
        if self.mode == "takeoff":
            return mav.MAV_LANDED_STATE_TAKEOFF
        return mav.MAV_LANDED_STATE_IN_AIR

    def serve(self, stop: threading.Event, rate_hz: float = 250.0, duration: float | None = None) -> None:
        """Run against wall time until ``stop`` is set (or ``duration`` s pass)."""
        dt = 1.0 / rate_hz
        t_wall = time.monotonic()
        end = t_wall + duration if duration is not None else None
        while not stop.is_set() and (end is None or time.monotonic() < end):
            self.step(dt)
            t_wall += dt
            wait = t_wall - time.monotonic()
            if wait > 0:
                for m in self.ep.poll(timeout=wait):
                    self.handle(m)
            elif wait < -0.5:  # fell far behind (suspended): resynchronise
                t_wall = time.monotonic()

    def close(self) -> None:
        self.ep.close()


