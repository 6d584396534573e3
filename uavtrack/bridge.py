"""The MAVLink bridge: the companion computer's side of the link to the autopilot.

Over any :class:`uavtrack.adapters.mavlink.Transport` (UDP in flight, in-memory in tests) it
sends a companion HEARTBEAT at 1 Hz, velocity setpoints (SET_POSITION_TARGET_LOCAL_NED,
velocity + yaw rate, type_mask 0x5C7), the external-vision pose (ODOMETRY with pose, velocity,
their covariances, quality and reset counter, or VISION_POSITION_ESTIMATE), answers the
autopilot's TIMESYNC (so it can carry the poses' exposure stamps onto its clock), and commands (arm, disarm, offboard/guided mode, land) with COMMAND_ACK
handling and retries (3 attempts, 0.5 s apart, what MAVSDK does). It tracks the autopilot's
HEARTBEAT (mode, armed), EXTENDED_SYS_STATE (landed), LOCAL_POSITION_NED and STATUSTEXT.

Frames: callers pass world-frame (ENU, z up) quantities; the conversion to NED is in
``adapters.mavlink`` only. The autopilot's local origin is the world origin.
Time: :meth:`MavlinkBridge.tick` takes ``now`` in seconds (simulated or wall clock).
"""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import MavEndpoint, SigningConfig, Transport, mav
from uavtrack.frames import quat_xyzw_from_R, rpy_from_R

Array = NDArray[np.float64]
PX4_OFFBOARD = (1, 6, 0)  # DO_SET_MODE params: base (custom enabled), main mode, sub mode
APM_GUIDED = (1, 4, 0)
ACK_TIMEOUT_S = 0.5
RETRIES = 3
RESEND_AFTER_S = 1.2  # a command answered this recently is not sent again
VISION_MESSAGES = ("odometry", "vision_position_estimate")


@dataclass
class PendingCommand:
    command: int
    params: list[float]
    name: str
    sent_at: float
    attempts: int = 1


@dataclass
class AutopilotView:
    """What the bridge knows of the autopilot."""

    seen: bool = False
    last_heartbeat: float | None = None
    autopilot: int = 0
    custom_mode: int = 0
    armed: bool = False
    landed_state: int = 0
    p_world: Array | None = None
    v_world: Array | None = None
    statustext: list[tuple[float, str]] = field(default_factory=list)

    @property
    def offboard(self) -> bool:
        if self.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return self.custom_mode == 4
        return (self.custom_mode >> 16) & 0xFF == 6

    @property
    def landed(self) -> bool:
        return self.landed_state == mav.MAV_LANDED_STATE_ON_GROUND


class MavlinkBridge:
    """Companion-side MAVLink link (system ``sysid``, component 191 = onboard computer)."""

    def __init__(self, transport: Transport, sysid: int = 1, compid: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
                 target: tuple[int, int] = (1, 1), signing: SigningConfig | None = None,
                 tlog: str | Path | None = None, clock: Callable[[], float] | None = None,
                 setpoint_rate_hz: float = 30.0, vision_rate_hz: float = 30.0, vision_message: str = "odometry"):
        if vision_message not in VISION_MESSAGES:
            raise ValueError(f"vision_message must be one of {VISION_MESSAGES}, got {vision_message!r}")
        self.vision_message = vision_message
        self.ep = MavEndpoint(transport, sysid, compid, signing, tlog, clock)
        self.target = target
        self.ap = AutopilotView()
        self.pending: dict[int, PendingCommand] = {}
        self.results: list[tuple[float, str, int]] = []  # (time, command name, MAV_RESULT or -1 timeout)
        self.counts: Counter[str] = Counter()
        self.next_heartbeat = -1.0
        self.now = 0.0
        self.setpoint_period = 1.0 / setpoint_rate_hz
        self.vision_period = 1.0 / vision_rate_hz
        self.last_setpoint_t = -1e9
        self.last_vision_t = -1e9
        self.setpoint_sent_at: list[float] = []  # clock time of every velocity setpoint sent
        self._last_sp_msg: Any = None
        self._stream_stop: threading.Event | None = None
        self.last_answer: dict[int, float] = {}

    # -- inbound ---------------------------------------------------------------------------------
    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if m.get_srcSystem() != self.target[0] or m.get_srcComponent() != self.target[1]:
            self.counts["other_source"] += 1
            return
        if t == "HEARTBEAT":
            self.ap.seen = True
            self.ap.last_heartbeat = self.now
            self.ap.autopilot = m.autopilot
            self.ap.custom_mode = m.custom_mode
            self.ap.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "COMMAND_ACK":
            if getattr(m, "target_system", 0) not in (0, self.ep.mav.srcSystem) or \
                    getattr(m, "target_component", 0) not in (0, self.ep.mav.srcComponent):
                self.counts["ack_for_another"] += 1  # another client's answer on a shared link
                return
            p = self.pending.get(m.command)
            if p is None:
                self.counts["unexpected_ack"] += 1
                return
            if m.result == mav.MAV_RESULT_IN_PROGRESS:
                return
            del self.pending[m.command]
            self.results.append((self.now, p.name, int(m.result)))
            self.last_answer[m.command] = self.now
        elif t == "EXTENDED_SYS_STATE":
            self.ap.landed_state = m.landed_state
        elif t == "LOCAL_POSITION_NED":
            pv = np.array([m.x, m.y, m.z, m.vx, m.vy, m.vz], float)
            if not np.all(np.isfinite(pv)):
                self.counts["bad_position"] += 1
                return
            self.ap.p_world = ml.world_from_ned(pv[:3])
            self.ap.v_world = ml.world_from_ned(pv[3:])
        elif t == "TIMESYNC":
            if m.tc1 == 0:  # the autopilot asks for our clock (PX4 carries our stamps onto its own with it)
                self.ep.send(self.ep.mav.timesync_encode(int(self.now * 1e9), m.ts1))
                self.counts["timesync_answered"] += 1
        elif t == "STATUSTEXT":
            txt = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            self.ap.statustext.append((self.now, txt.rstrip("\x00")))

    def tick(self, now: float) -> None:
        """Receive, retry unanswered commands, send the heartbeat when due."""
        self.now = now
        for m in self.ep.poll():
            self._handle(m)
        for cmd, p in list(self.pending.items()):
            if now - p.sent_at >= ACK_TIMEOUT_S:
                if p.attempts >= RETRIES:
                    del self.pending[cmd]
                    self.results.append((now, p.name, -1))
                    self.counts["command_timeout"] += 1
                else:
                    p.attempts += 1
                    p.sent_at = now
                    self._send_command(p.command, p.params, confirmation=p.attempts - 1)
        if now >= self.next_heartbeat:
            self.ep.send(self.ep.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mav.MAV_STATE_ACTIVE))
            self.next_heartbeat = now + 1.0

    # -- commands --------------------------------------------------------------------------------
    def _send_command(self, command: int, params: list[float], confirmation: int = 0) -> None:
        self.ep.send(self.ep.mav.command_long_encode(self.target[0], self.target[1], command, confirmation, *params))

    def command(self, command: int, params: list[float], name: str) -> bool:
        """Send a COMMAND_LONG unless the same one is awaiting its ACK. Returns True if sent."""
        if command in self.pending:
            return False
        last = self.last_answer.get(command)
        if last is not None and self.now - last < RESEND_AFTER_S:  # let the next HEARTBEAT show the effect
            return False
        params = (list(params) + [float("nan")] * 7)[:7]
        self.pending[command] = PendingCommand(command, params, name, self.now)
        self._send_command(command, params)
        return True

    def arm(self) -> bool:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0], "arm")

    def disarm(self) -> bool:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0.0, 0.0], "disarm")

    def set_offboard(self) -> bool:
        mode = APM_GUIDED if self.ap.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA else PX4_OFFBOARD
        return self.command(mav.MAV_CMD_DO_SET_MODE, [float(x) for x in mode], "offboard")

    def land(self) -> bool:
        return self.command(mav.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, float("nan"), float("nan"), float("nan"), float("nan")], "land")

    def precision_land(self) -> bool:
        """MAV_CMD_NAV_LAND with param2 = 2 (PX4's precision land mode "required", as a mission's
        land item carries it): the autopilot lands on the LANDING_TARGET stream."""
        return self.command(mav.MAV_CMD_NAV_LAND, [0.0, 2.0, 0.0, float("nan"), float("nan"), float("nan"), float("nan")],
                            "precision_land")

    def last_result(self, name: str) -> int | None:
        for t, n, r in reversed(self.results):
            if n == name:
                return r
        return None

    # -- streams ---------------------------------------------------------------------------------
    def send_velocity(self, v_world: Array, yaw_rate_world: float, force: bool = False,
                      a_world: Array | None = None) -> bool:
        """Velocity + yaw-rate setpoint in LOCAL_NED (rate-limited to ``setpoint_rate_hz`` unless
        ``force``), with an acceleration feed-forward when ``a_world`` (3,) is given (PX4's offboard
        adds it to its velocity loop's output)."""
        if not force and self.now - self.last_setpoint_t < 0.5 * self.setpoint_period:
            return False
        v = ml.ned_from_world(v_world)
        a = ml.ned_from_world(a_world) if a_world is not None else np.zeros(3)
        if not np.all(np.isfinite(v)) or not np.isfinite(yaw_rate_world) or not np.all(np.isfinite(a)):
            self.counts["setpoint_nan_refused"] += 1
            return False
        mask = 0x5C7 if a_world is None else 0x407  # position and yaw ignored (and the acceleration, without one)
        msg = self.ep.mav.set_position_target_local_ned_encode(
            int(self.now * 1e3) & 0xFFFFFFFF, self.target[0], self.target[1], mav.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, 0.0, float(v[0]), float(v[1]), float(v[2]), float(a[0]), float(a[1]), float(a[2]), 0.0,
            float(-yaw_rate_world))
        self.ep.send(msg)
        self._last_sp_msg = msg
        self.last_setpoint_t = self.now
        self.setpoint_sent_at.append(self.ep.clock())
        self.counts["setpoints"] += 1
        return True

    def send_landing_target(self, t_ns: int, T_world_pad: Array, T_world_body: Array | None = None) -> bool:
        """LANDING_TARGET (149) as PX4 accepts a position: ``position_valid`` = 1, MAV_FRAME_LOCAL_NED
        (the frame of our ODOMETRY), the pad's position and orientation (NED, FRD-like pad axes:
        x forward, y right, z down), ``time_usec`` its exposure (carried over by TIMESYNC), type
        VISION_FIDUCIAL; ``angle_x/y`` and ``distance`` from the camera when the body pose is given."""
        if not np.all(np.isfinite(T_world_pad)):
            self.counts["landing_target_nan_refused"] += 1
            return False
        p = ml.ned_from_world(T_world_pad[:3, 3])
        x, y, z, w = quat_xyzw_from_R(ml.R_ned_frd_from_world_body(T_world_pad[:3, :3]))
        ax = ay = dist = 0.0
        if T_world_body is not None and np.all(np.isfinite(T_world_body)):
            d_body = T_world_body[:3, :3].T @ (T_world_pad[:3, 3] - T_world_body[:3, 3])  # FLU
            dist = float(np.linalg.norm(d_body))
            if d_body[2] < 0:  # below the body: the angles of a downward camera (x forward, y right)
                ax, ay = float(np.arctan2(-d_body[1], -d_body[2])), float(np.arctan2(d_body[0], -d_body[2]))
        self.ep.send(self.ep.mav.landing_target_encode(
            t_ns // 1000, 0, mav.MAV_FRAME_LOCAL_NED, ax, ay, dist, 0.0, 0.0, *map(float, p),
            [float(w), float(x), float(y), float(z)], mav.LANDING_TARGET_TYPE_VISION_FIDUCIAL, 1))
        self.counts["landing_targets"] += 1
        return True

    def send_vision(self, t_ns: int, T_world_body: Array, cov: Array, force: bool = False,
                    velocity: Array | None = None, velocity_cov: Array | None = None, quality: int = 100,
                    reset_counter: int = 0) -> bool:
        """The external-vision pose, stamped at its exposure ``t_ns`` (this clock; the autopilot
        carries it onto its own through TIMESYNC, which the bridge answers). ``vision_message``
        "odometry" (PX4's preference): ODOMETRY (331), pose in LOCAL_NED with the body FRD
        quaternion, velocity in body FRD (MAVLink's child frame) when given, both covariances,
        ``quality`` 0-100 and ``reset_counter`` (incremented by the caller on every re-anchoring);
        "vision_position_estimate": NED position, FRD-in-NED Euler angles, 6x6 covariance. The
        covariances are (x, y, z, roll, pitch, yaw), upper-right triangles, NaN first when unknown."""
        if not force and self.now - self.last_vision_t < 0.5 * self.vision_period:
            return False
        if not np.all(np.isfinite(T_world_body)):
            return False
        p = ml.ned_from_world(T_world_body[:3, 3])
        R_ned_frd = ml.R_ned_frd_from_world_body(T_world_body[:3, :3])
        c = np.asarray(cov, float)
        # ours is [dtheta, dp] in world axes; MAVLink's is [x, y, z, roll, pitch, yaw] in NED
        P6 = np.zeros((6, 6))
        P6[:3, :3] = ml.cov_ned_from_world(c[3:, 3:])
        P6[3:, 3:] = ml.cov_ned_from_world(c[:3, :3])  # small-angle: rotation vector ~ Euler angles
        P6[:3, 3:] = ml.cov_ned_from_world(c[3:, :3])
        P6[3:, :3] = P6[:3, 3:].T
        if self.vision_message == "odometry":
            x, y, z, w = quat_xyzw_from_R(R_ned_frd)
            v_frd = np.full(3, np.nan)
            vcov = [float("nan")] + [0.0] * 20
            if velocity is not None and np.all(np.isfinite(velocity)):
                v_frd = R_ned_frd.T @ ml.ned_from_world(velocity)
                if velocity_cov is not None and np.all(np.isfinite(velocity_cov)):
                    V = np.eye(6) * 1e4  # the angular rates are not sent: no information
                    V[:3, :3] = R_ned_frd.T @ ml.cov_ned_from_world(np.asarray(velocity_cov, float)) @ R_ned_frd
                    vcov = ml.urt21(V)
            self.ep.send(self.ep.mav.odometry_encode(
                t_ns // 1000, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *map(float, p),
                [float(w), float(x), float(y), float(z)], *map(float, v_frd), float("nan"), float("nan"),
                float("nan"), ml.urt21(P6), vcov, int(reset_counter) & 0xFF, mav.MAV_ESTIMATOR_TYPE_VISION,
                int(np.clip(quality, 0, 100))))
        else:
            r, pi, yw = rpy_from_R(R_ned_frd)
            self.ep.send(self.ep.mav.vision_position_estimate_encode(t_ns // 1000, *map(float, p), float(r), float(pi),
                                                                     float(yw), ml.urt21(P6), int(reset_counter) & 0xFF))
        self.last_vision_t = self.now
        self.counts["vision"] += 1
        return True

    def start_stream(self, max_gap_s: float = 0.04) -> None:
        """Real time: a thread that repeats the last setpoint whenever none has gone out for
        ``max_gap_s`` (what MAVSDK's offboard plugin does), so a slow frame never starves the
        autopilot's offboard watchdog. Fresh setpoints still go out as soon as they are computed."""
        stop = self._stream_stop = threading.Event()

        def run() -> None:
            while not stop.wait(min(0.004, max_gap_s / 4)):
                msg, sent = self._last_sp_msg, self.setpoint_sent_at
                if msg is not None and sent and self.ep.clock() - sent[-1] >= max_gap_s:
                    self.ep.send(msg)
                    sent.append(self.ep.clock())
                    self.counts["setpoints_repeated"] += 1

        threading.Thread(target=run, name="uavtrack-setpoints", daemon=True).start()

    def close(self) -> None:
        if self._stream_stop is not None:
            self._stream_stop.set()
        self.ep.close()
