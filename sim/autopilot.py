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

Time is a parameter: :meth:`MockAutopilot.step` advances a simulated clock (lockstep, used by
``uavtrack fly`` and the tests); :meth:`MockAutopilot.serve` runs it against wall time.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.vehicle import DynamicsLimits, VehicleState, step as vehicle_step
from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import MavEndpoint, SigningConfig, Transport, UdpTransport, mav
from uavtrack.errors import UavtrackError
from uavtrack.frames import rpy_from_R

PX4_MODES = {"manual": (1, 0), "hold": (4, 3), "takeoff": (4, 2), "land": (4, 6), "offboard": (6, 0),
             "position": (3, 0), "altitude": (2, 0)}
APM_MODES = {"manual": 0, "hold": 5, "takeoff": 4, "land": 9, "offboard": 4, "position": 16, "altitude": 2}
HOME_LAT, HOME_LON, HOME_ALT = 47.397742, 8.545594, 488.0  # PX4 SITL's default home (Zurich)
SETPOINT_FRESH_S = 0.5

DEFAULT_PARAMS: dict[str, float] = {
    "COM_OF_LOSS_T": 1.0,  # offboard loss timeout [s] (PX4 default)
    "UT_FS_LAND_T": 3.0,  # hold this long after offboard loss, then land [s]
    "COM_DISARM_LAND": 2.0,  # disarm after landing [s]
    "GF_MAX_HOR_DIST": 6.0,  # geofence radius from home [m]
    "GF_MAX_VER_DIST": 4.0,  # geofence height [m]
    "MIS_TAKEOFF_ALT": 1.5,  # default take-off height [m]
    "MPC_LAND_SPEED": 0.5,  # [m/s]
    "MPC_XY_P": 1.0,  # position gain [1/s]
    "EKF2_EV_DELAY": 0.0,
    "EKF2_EV_CTRL": 15.0,
    "SYSID_THISMAV": 1.0,
}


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


class MockAutopilot:
    """The mock autopilot over any :class:`Transport`. ``rng`` drives the estimator drift."""

    def __init__(self, transport: Transport, *, flavour: str = "px4", sysid: int = 1, compid: int = 1,
                 signing: SigningConfig | None = None, home_world: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 rest_height: float = 0.1, start_world: tuple[float, float, float] | None = None,
                 start_yaw: float = 0.0, rng: np.random.Generator | None = None, tlog: str | Path | None = None,
                 limits: DynamicsLimits = DynamicsLimits(), params: dict[str, float] | None = None,
                 estimator_drift: float = 0.02, now: float = 0.0):
        if flavour not in ("px4", "ardupilot"):
            raise UavtrackError(f"unknown autopilot flavour {flavour!r} (px4, ardupilot)")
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
        self.params = dict(DEFAULT_PARAMS)
        self.params.update(params or {})
        self.params["SYSID_THISMAV"] = float(sysid)
        self.mode = "hold" if flavour == "px4" else "manual"
        self.armed = False
        self.setpoint: Setpoint | None = None
        self.hold_p: np.ndarray | None = None
        self.takeoff_z: float | None = None
        self.failsafe_t: float | None = None
        self.landed_since: float | None = now
        self.p_est = self.state.p_world.copy()  # the autopilot's own position estimate (world)
        self.drift = estimator_drift  # random-walk of the estimate without vision [m/sqrt(s)]
        self.vision_t: float | None = None
        self.vision_used = False
        self.vision_count = 0
        if not self.state.on_ground:  # started in the air (a scenario's start): armed, holding there
            self.armed, self.mode, self.hold_p, self.landed_since = True, "hold", self.p_est.copy(), None
        self.intervals: dict[int, float] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            mav.MAVLINK_MSG_ID_ATTITUDE: 0.05, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5, mav.MAVLINK_MSG_ID_HIGHRES_IMU: 0.05,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2, mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
        }
        self.next_send: dict[int, float] = {k: now for k in self.intervals}
        self.counts: Counter[str] = Counter()
        self.events: list[Event] = []
        self.snapshot: tuple[float, VehicleState] = (self.now, self.state)
        self.history: deque[tuple[float, VehicleState]] = deque(maxlen=5000)
        self.on_step: Any = None  # called after every step (the process runner publishes the state)

    # -- mode helpers -----------------------------------------------------------------------------
    def custom_mode(self, mode: str | None = None) -> int:
        m = mode or self.mode
        if self.flavour == "px4":
            main, sub = PX4_MODES[m]
            return (main << 16) | (sub << 24)
        return APM_MODES[m]

    def _mode_from_command(self, base: float, custom: float, sub: float) -> str | None:
        if self.flavour == "px4":
            key = (int(custom) if math.isfinite(custom) else -1, int(sub) if math.isfinite(sub) else 0)
            for name, mm in PX4_MODES.items():
                if mm == key or (key[0] == mm[0] and mm[0] != 4 and key[1] == 0):
                    return name
            return None
        for name, num in APM_MODES.items():
            if math.isfinite(custom) and int(custom) == num:
                return "offboard" if num == 4 else name
        return None

    def _event(self, kind: str, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self.events.append(Event(self.now, kind, text))
        self.ep.send(self.ep.mav.statustext_encode(severity, text.encode()[:50]))

    def _setpoint_fresh(self) -> bool:
        return self.setpoint is not None and self.now - self.setpoint.t <= SETPOINT_FRESH_S

    def set_mode(self, mode: str) -> tuple[int, str]:
        """Switch mode; returns (MAV_RESULT, reason)."""
        if mode == self.mode:
            return mav.MAV_RESULT_ACCEPTED, ""
        if mode == "offboard" and not self._setpoint_fresh():
            return mav.MAV_RESULT_TEMPORARILY_REJECTED, "offboard rejected: no setpoint stream"
        if mode == "land" and not self.armed:
            return mav.MAV_RESULT_DENIED, "land rejected: disarmed"
        if mode == "takeoff":
            if not self.armed:
                return mav.MAV_RESULT_DENIED, "takeoff rejected: disarmed"
            self.takeoff_z = self.p_est[2] + self.params["MIS_TAKEOFF_ALT"]
        if mode == "hold":
            self.hold_p = self.p_est.copy()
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
            self._event("disarm", "disarmed")
            return mav.MAV_RESULT_ACCEPTED, ""
        if not force:
            if self.now - self.t0 < 1.0:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED, "arming denied: estimator not ready"
            if not self.state.on_ground:
                return mav.MAV_RESULT_DENIED, "arming denied: not landed"
            if self._outside_fence(self.p_est):
                return mav.MAV_RESULT_DENIED, "arming denied: outside geofence"
            if self.mode == "land":
                return mav.MAV_RESULT_DENIED, "arming denied: land mode"
        self.armed = True
        self.landed_since = self.now
        self._event("arm", "armed")
        return mav.MAV_RESULT_ACCEPTED, ""

    def _outside_fence(self, p: np.ndarray) -> bool:
        d = p - self.home
        return bool(np.hypot(d[0], d[1]) > self.params["GF_MAX_HOR_DIST"] or d[2] > self.params["GF_MAX_VER_DIST"])

    # -- message handling -------------------------------------------------------------------------
    def handle(self, m: Any) -> None:
        t = m.get_type()
        self.counts[f"rx_{t}"] += 1
        if t == "COMMAND_LONG":
            if m.target_system not in (0, self.ep.mav.srcSystem) or m.target_component not in (0, self.ep.mav.srcComponent):
                self.counts["not_for_us"] += 1
                return
            result, reason = self._command(m)
            if reason:
                self._event("reject" if result != mav.MAV_RESULT_ACCEPTED else "info", reason, mav.MAV_SEVERITY_WARNING)
            self.ep.send(self.ep.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        elif t == "COMMAND_INT":
            self.ep.send(self.ep.mav.command_ack_encode(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, 0,
                                                        m.get_srcSystem(), m.get_srcComponent()))
        elif t == "SET_MODE":
            mode = self._mode_from_command(m.base_mode, float((m.custom_mode >> 16) & 0xFF) if self.flavour == "px4"
                                           else float(m.custom_mode), float((m.custom_mode >> 24) & 0xFF))
            if mode is not None:
                self.set_mode(mode)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(m)
        elif t == "VISION_POSITION_ESTIMATE":
            self._vision(np.array([m.x, m.y, m.z]))
        elif t == "ODOMETRY":
            if m.frame_id in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
                self._vision(np.array([m.x, m.y, m.z]))
        elif t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params):
                self._param_value(name, i)
        elif t == "PARAM_REQUEST_READ":
            names = list(self.params)
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
            pid = pid.rstrip("\x00")
            if m.param_index >= 0 and m.param_index < len(names):
                self._param_value(names[m.param_index], m.param_index)
            elif pid in self.params:
                self._param_value(pid, names.index(pid))
            else:
                self.counts["param_unknown"] += 1
        elif t == "PARAM_SET":
            pid = (m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")).rstrip("\x00")
            if pid in self.params and math.isfinite(m.param_value):
                self.params[pid] = float(m.param_value)
                self._param_value(pid, list(self.params).index(pid))
            else:
                self.counts["param_rejected"] += 1
        elif t in ("HEARTBEAT", "SYSTEM_TIME", "TIMESYNC", "PING"):
            if t == "TIMESYNC" and m.tc1 == 0:
                self.ep.send(self.ep.mav.timesync_encode(int(self.now * 1e9), m.ts1))
        else:
            self.counts["ignored"] += 1

    def _param_value(self, name: str, index: int) -> None:
        self.ep.send(self.ep.mav.param_value_encode(name.encode(), self.params[name], mav.MAV_PARAM_TYPE_REAL32,
                                                    len(self.params), index))

    def _command(self, m: Any) -> tuple[int, str]:
        c = m.command
        p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return mav.MAV_RESULT_DENIED, "arm: param1 missing"
            return self.arm(p[0] > 0.5, force=math.isfinite(p[1]) and int(p[1]) == 21196)
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return mav.MAV_RESULT_DENIED, "takeoff rejected: disarmed"
            alt = p[6]
            rel = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt) else (alt - HOME_ALT if alt > 100 else alt)
            r = self.set_mode("takeoff")
            self.takeoff_z = self.home[2] + self.rest_height + max(rel, 0.3)
            return r
        if c == mav.MAV_CMD_NAV_LAND:
            return self.set_mode("land")
        if c == mav.MAV_CMD_DO_SET_MODE:
            mode = self._mode_from_command(p[0], p[1], p[2])
            if mode is None:
                return mav.MAV_RESULT_DENIED, "set mode: unknown mode"
            return self.set_mode(mode)
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]) or not math.isfinite(p[1]):
                return mav.MAV_RESULT_DENIED, ""
            mid = int(p[0])
            if p[1] < 0:
                self.intervals.pop(mid, None)
            elif p[1] > 0:
                self.intervals[mid] = p[1] * 1e-6
                self.next_send[mid] = self.now
            return mav.MAV_RESULT_ACCEPTED, ""
        if c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_GET_HOME_POSITION):
            mid = (int(p[0]) if math.isfinite(p[0]) else -1) if c == mav.MAV_CMD_REQUEST_MESSAGE else \
                (mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                 else mav.MAVLINK_MSG_ID_HOME_POSITION)
            if not self._send_message(mid):
                return mav.MAV_RESULT_UNSUPPORTED, ""
            return mav.MAV_RESULT_ACCEPTED, ""
        if c == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode("land")
        return mav.MAV_RESULT_UNSUPPORTED, ""

    def _setpoint(self, m: Any) -> None:
        if m.target_system not in (0, self.ep.mav.srcSystem):
            self.counts["not_for_us"] += 1
            return
        tm = m.type_mask
        vals = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate]
        if not all(math.isfinite(v) for i, v in enumerate(vals) if not tm & (1 << (i if i < 9 else i + 1))):
            self.counts["setpoint_nan"] += 1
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
            return w + (self.p_est if offset else self.home)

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

    def _vision(self, p_ned: np.ndarray) -> None:
        if not np.all(np.isfinite(p_ned)):
            self.counts["vision_rejected"] += 1
            return
        p = ml.world_from_ned(p_ned) + self.home
        if self.vision_used and np.linalg.norm(p - self.p_est) > 1.0:  # innovation gate
            self.counts["vision_rejected"] += 1
            return
        k = 0.2  # blend per measurement (~30 Hz: 0.15 s time constant)
        self.p_est = self.p_est + k * (p - self.p_est) if self.vision_used else p.copy()
        self.vision_t = self.now
        self.vision_count += 1
        if not self.vision_used:
            self.vision_used = True
            self._event("vision", "EKF: fusing external vision")

    # -- control and dynamics ---------------------------------------------------------------------
    def _command_velocity(self) -> tuple[np.ndarray | None, float | None, float | None]:
        kp = self.params["MPC_XY_P"]
        if not self.armed:
            return None, None, None
        if self.mode == "offboard" and self.setpoint is not None:
            sp = self.setpoint
            v = np.zeros(3)
            if sp.p is not None:
                v += kp * (sp.p - self.p_est)
            if sp.v is not None:
                v += sp.v
            if sp.a is not None:
                v += sp.a * self.limits.tau_v
            return v, sp.yaw, sp.yaw_rate
        if self.mode == "takeoff":
            z = self.takeoff_z if self.takeoff_z is not None else self.p_est[2] + 1.5
            hp = self.hold_p if self.hold_p is not None else self.p_est
            v = np.array([kp * (hp[0] - self.p_est[0]), kp * (hp[1] - self.p_est[1]), np.clip(1.5 * (z - self.p_est[2]), -1, 1)])
            if abs(z - self.p_est[2]) < 0.05:
                self.hold_p = np.array([hp[0], hp[1], z])
                self.set_mode("hold")
            return v, None, 0.0
        if self.mode == "land":
            hp = self.hold_p if self.hold_p is not None else self.p_est
            return np.array([kp * (hp[0] - self.p_est[0]), kp * (hp[1] - self.p_est[1]),
                             -self.params["MPC_LAND_SPEED"]]), None, 0.0
        if self.mode in ("hold", "position", "altitude", "manual"):
            if self.state.on_ground:
                return np.zeros(3), None, 0.0
            if self.hold_p is None:
                self.hold_p = self.p_est.copy()
            return kp * (self.hold_p - self.p_est), None, 0.0
        return np.zeros(3), None, 0.0

    def step(self, dt: float) -> None:
        """Advance the simulated clock by ``dt`` [s]: messages in, failsafes, dynamics, telemetry out."""
        for m in self.ep.poll():
            self.handle(m)
        self.now += dt
        # offboard loss failsafe
        if self.mode == "offboard" and self.armed and self.setpoint is not None and \
                self.now - self.setpoint.t > self.params["COM_OF_LOSS_T"]:
            self.set_mode("hold")
            self.failsafe_t = self.now
            self._event("failsafe", "failsafe: offboard lost, hold", mav.MAV_SEVERITY_CRITICAL)
        if self.failsafe_t is not None and self.mode == "hold" and self.now - self.failsafe_t > self.params["UT_FS_LAND_T"]:
            self.set_mode("land")
            self._event("failsafe", "failsafe: landing", mav.MAV_SEVERITY_CRITICAL)
        if self.armed and not self.state.on_ground and self._outside_fence(self.p_est) and self.mode not in ("hold", "land"):
            self.set_mode("hold")
            self.hold_p = self.p_est.copy()
            self.hold_p[:2] = self.home[:2] + (self.hold_p[:2] - self.home[:2]) * 0.95
            self.hold_p[2] = min(self.hold_p[2], self.home[2] + 0.95 * self.params["GF_MAX_VER_DIST"])
            self._event("geofence", "geofence breached: hold", mav.MAV_SEVERITY_CRITICAL)
        v_cmd, yaw_cmd, yaw_rate = self._command_velocity()
        prev = self.state
        self.state = vehicle_step(self.state, dt, v_cmd, yaw_cmd, yaw_rate, self.armed, self.rest_height, self.limits)
        # estimator: IMU-propagated state that drifts unless external vision pulls it back
        self.p_est = self.p_est + (self.state.p_world - prev.p_world) + self.rng.normal(0, self.drift * math.sqrt(dt), 3) * \
            (0.0 if self.state.on_ground and not self.armed else 1.0)
        if self.vision_used and self.vision_t is not None and self.now - self.vision_t > 1.0:
            self.vision_used = False
            self._event("vision", "EKF: external vision lost", mav.MAV_SEVERITY_WARNING)
        # landed detection and auto-disarm
        if self.state.on_ground:
            if self.landed_since is None:
                self.landed_since = self.now
                if self.armed:
                    self._event("landed", "landed")
            if self.armed and self.mode != "takeoff" and self.now - self.landed_since > self.params["COM_DISARM_LAND"] and \
                    (self.mode == "land" or (v_cmd is not None and v_cmd[2] <= 0)):
                self.armed = False
                self._event("disarm", "disarmed: landed")
                if self.mode == "land":
                    self.mode = "hold" if self.flavour == "px4" else "land"
        else:
            self.landed_since = None
        self._telemetry()
        self.snapshot = (self.now, self.state)  # one assignment: a consistent pair for other threads
        self.history.append(self.snapshot)  # every step's state, for an IMU sampled by another thread
        if self.on_step is not None:
            self.on_step(self)

    # -- telemetry --------------------------------------------------------------------------------
    def landed_state(self) -> int:
        if self.state.on_ground:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "land":
            return mav.MAV_LANDED_STATE_LANDING
        if self.mode == "takeoff":
            return mav.MAV_LANDED_STATE_TAKEOFF
        return mav.MAV_LANDED_STATE_IN_AIR

    def _send_message(self, mid: int) -> bool:
        e, s = self.ep.mav, self.state
        tb = int((self.now - self.t0) * 1e3) & 0xFFFFFFFF
        tus = int((self.now - self.t0) * 1e6)
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode in ("offboard", "takeoff", "land", "hold"):
                base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_AUTO_ENABLED * (self.mode != "offboard")
            if self.armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            ap = mav.MAV_AUTOPILOT_PX4 if self.flavour == "px4" else mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
            self.ep.send(e.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode(), status))
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                       mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
                       mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_GEOFENCE)
            health = sensors if self.vision_used else sensors & ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            if self._outside_fence(self.p_est):  # ground stations show the fence bit as breach / OK
                health &= ~mav.MAV_SYS_STATUS_GEOFENCE
            drop = sum(self.ep.counts[k] for k in ("bad_data", "bad_crc", "unknown_id", "rejected_signature"))
            self.ep.send(e.sys_status_encode(sensors, sensors, health, 200, 12600, -1, 100, min(drop, 65535), 0, 0, 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            R = ml.R_ned_frd_from_world_body(s.R_world_body())
            r, p, y = rpy_from_R(R)
            w = ml.frd_from_flu(s.w_body())
            self.ep.send(e.attitude_encode(tb, r, p, y, *w))
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = ml.ned_from_world(self.p_est - self.home)
            v = ml.ned_from_world(s.v_world)
            self.ep.send(e.local_position_ned_encode(tb, *p, *v))
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.ep.send(e.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state()))
        elif mid == mav.MAVLINK_MSG_ID_HIGHRES_IMU:
            a = ml.frd_from_flu(s.specific_force_body())
            w = ml.frd_from_flu(s.w_body())
            self.ep.send(e.highres_imu_encode(tus, *a, *w, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 25.0, 0x1FFF))
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            ned = ml.ned_from_world(self.p_est - self.home)
            lat = HOME_LAT + math.degrees(ned[0] / 6378137.0)
            lon = HOME_LON + math.degrees(ned[1] / (6378137.0 * math.cos(math.radians(HOME_LAT))))
            v = ml.ned_from_world(s.v_world)
            hdg = int(math.degrees(ml.yaw_ned_from_world(s.yaw)) % 360 * 100)
            self.ep.send(e.global_position_int_encode(tb, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT - ned[2]) * 1e3),
                                                      int(-ned[2] * 1e3), int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg))
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self.ep.send(e.home_position_encode(int(HOME_LAT * 1e7), int(HOME_LON * 1e7), int(HOME_ALT * 1e3),
                                                0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                    mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
            self.ep.send(e.autopilot_version_encode(caps, 0x01100000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18))
        else:
            return False
        return True

    def _telemetry(self) -> None:
        for mid, iv in list(self.intervals.items()):
            if self.now + 1e-9 >= self.next_send.get(mid, self.now):
                self._send_message(mid)
                self.next_send[mid] = max(self.next_send.get(mid, self.now) + iv, self.now)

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


# -- running it in its own process (real time, as SITL does) ---------------------------------------
_FIELDS = 17  # now, p(3), v(3), a(3), yaw, yaw_rate, on_ground, w(3)


def _pack(now: float, s: VehicleState) -> list[float]:
    w = s.w if s.w is not None else np.zeros(3)
    return [now, *s.p_world, *s.v_world, *s.a_world, s.yaw, s.yaw_rate, float(s.on_ground), *w]


def _unpack(x) -> tuple[float, VehicleState]:  # noqa: ANN001
    st = VehicleState(np.array(x[1:4]), np.array(x[4:7]), np.array(x[7:10]), float(x[10]), float(x[11]), bool(x[12]))
    st.w = np.array(x[13:16])
    return float(x[0]), st


class ProcessAutopilot:
    """A :class:`MockAutopilot` serving in a forked process; the parent sees its vehicle state
    (``snapshot``, a seqlock over shared memory), every 5 ms state (``history``, for the IMU) and its
    events. What a real SITL is to the companion: another process on the same machine."""

    def __init__(self, ap: MockAutopilot, rate_hz: float = 1000.0):
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self.t0 = ap.t0
        self.state = ap.state
        self._shm = ctx.Array("d", _FIELDS, lock=False)
        self._seq = ctx.Value("q", 0, lock=False)
        self._hist = ctx.Queue()
        self._ev = ctx.Queue()
        self._stop = ctx.Event()
        self._events: list[Event] = []
        self._buf: deque = deque()
        self._shm[:] = _pack(ap.now, ap.state) + [0.0]
        self._proc = ctx.Process(target=self._child, args=(ap, rate_hz), daemon=True, name="mock-autopilot")
        self._proc.start()
        ap.ep.transport.close()  # the child owns the socket now

    def _child(self, ap: MockAutopilot, rate_hz: float) -> None:
        last_slot = [-1]
        n_ev = [0]

        def publish(a: MockAutopilot) -> None:
            vals = _pack(a.now, a.state)
            self._seq.value += 1  # odd: writing
            self._shm[:len(vals)] = vals
            self._seq.value += 1
            slot = int((a.now - a.t0) * 200.0 + 1e-9)
            if slot != last_slot[0]:
                last_slot[0] = slot
                self._hist.put(vals)
            for e in a.events[n_ev[0]:]:
                self._ev.put((e.t, e.kind, e.text))
            n_ev[0] = len(a.events)

        ap.on_step = publish
        stop = threading.Event()
        threading.Thread(target=lambda: (self._stop.wait(), stop.set()), daemon=True).start()
        ap.serve(stop, rate_hz=rate_hz)
        ap.close()

    @property
    def snapshot(self) -> tuple[float, VehicleState]:
        while True:
            s1 = self._seq.value
            x = self._shm[:]
            if s1 % 2 == 0 and self._seq.value == s1:
                t, st = _unpack(x)
                self.state = st
                return t, st

    @property
    def history(self) -> "ProcessAutopilot":
        return self

    def __bool__(self) -> bool:
        import queue as _q

        while True:
            try:
                self._buf.append(_unpack(self._hist.get_nowait()))
            except _q.Empty:
                break
        return bool(self._buf)

    def popleft(self) -> tuple[float, VehicleState]:
        return self._buf.popleft()

    def append(self, item) -> None:  # noqa: ANN001 - lockstep compatibility (unused in real time)
        self._buf.append(item)

    @property
    def events(self) -> list[Event]:
        import queue as _q

        while True:
            try:
                t, k, x = self._ev.get_nowait()
            except _q.Empty:
                break
            self._events.append(Event(t, k, x))
        return self._events

    def close(self) -> None:
        self._stop.set()
        self._proc.join(3)
        if self._proc.is_alive():
            self._proc.terminate()


# -- CLI -------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("autopilot", help="run the mock autopilot (MAVLink 2 over UDP, PX4 SITL ports)")
    p.add_argument("--bind", default="127.0.0.1:14580", help="listen HOST:PORT (default 127.0.0.1:14580)")
    p.add_argument("--send", action="append", default=None,
                   help="peer HOST:PORT to stream to (repeatable; default 127.0.0.1:14540 and 127.0.0.1:14550)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="mode encoding (default px4)")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--signing-key", default=None, help="passphrase; enables MAVLink 2 signing (SHA-256 of it is the key)")
    p.add_argument("--permissive", action="store_true", help="with signing: also accept unsigned packets (counted)")
    p.add_argument("--failsafe-land-delay", type=float, default=None, help="hold this long after offboard loss, then land [s]")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--tlog", default=None, help="write all traffic to this .tlog")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_autopilot)


def run_autopilot(args: argparse.Namespace) -> int:
    try:
        bind = ml.parse_endpoint(args.bind)
        peers = [ml.parse_endpoint(s) for s in (args.send or ["127.0.0.1:14540", "127.0.0.1:14550"])]
    except ValueError as e:
        raise UavtrackError(str(e)) from None
    try:
        tr = UdpTransport(bind, peers)
    except OSError as e:
        raise UavtrackError(f"cannot bind {args.bind}: {e.strerror}") from None
    signing = SigningConfig(ml.signing_key_from_passphrase(args.signing_key), args.permissive) if args.signing_key else None
    params = {"UT_FS_LAND_T": args.failsafe_land_delay} if args.failsafe_land_delay is not None else None
    ap = MockAutopilot(tr, flavour=args.flavour, sysid=args.sysid, signing=signing, tlog=args.tlog,
                       rng=np.random.default_rng(args.seed), params=params)
    print(f"mock autopilot ({args.flavour}) on {tr.address[0]}:{tr.address[1]} -> "
          f"{', '.join(f'{h}:{p}' for h, p in peers)}; Ctrl-C stops", flush=True)
    stop = threading.Event()
    try:
        ap.serve(stop, duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        ap.close()
    dropped = {k: v for k, v in ap.ep.counts.items() if k not in ("sent", "received")}
    print(f"stopped at t={ap.now - ap.t0:.1f} s; received {ap.ep.counts['received']}, sent {ap.ep.counts['sent']}, "
          f"dropped {dropped or 'nothing'}")
    return 0
