"""Eye-in-hand servoing on a moving landing target: follow a car, and land on it (pure math).

Two laws, one state machine (Chaumette & Hutchinson, "Visual servo control I: basic approaches",
IEEE RAM 2006):

- **PBVS** (sec. IV): the task error is the body's position relative to the desired pose over the
  target, from the target filter (board pose and velocity in the world, uavtrack/core/target.py)
  and the vehicle's estimate, both predicted to when the command acts; ``v = v_target - lambda e``
  (the target's velocity fed forward), yaw towards the board's heading with its yaw rate fed forward.
  The goal's velocity is the board's plus the follow offset turning with it (w x r), and its
  acceleration (the filter's, plus the lever's centripetal w x (w x r)) goes with the setpoint as
  PX4's offboard acceleration feed-forward: a velocity loop of bandwidth k (PX4's MPC_XY_VEL_P_ACC,
  1.8/s) tracking a car that speeds up at a lags it by a / k in velocity, which no position gain
  fixes without overshoot.
- **IBVS** (sec. III): the features are the board corners seen in the last frame (normalised
  coordinates), de-rotated into a virtual camera that is level with the vehicle's yaw (the
  roll and pitch a quadrotor must tilt to move are not the controller's to command: Jabbari,
  Oriolo & Bolandi, "An adaptive scheme for image-based visual servoing of an underactuated UAV",
  IJRA 2014); the desired features are where those corners would be seen from the desired pose.
  With the 4-DoF interaction matrix of a point, (vx, vy, vz, wz) of the virtual camera,
  ``L = [[-1/Z, 0, x/Z, y], [0, -1/Z, y/Z, -x]]`` (the lecture's image Jacobian, eq. 11 of the
  paper with the roll and pitch columns dropped), ``v_c = -lambda L^+ (s - s*)``, depth Z of each
  corner from the PnP pose; plus the target's velocity fed forward (without it IBVS lags a moving
  target by v / lambda).

Both laws add a lateral integral of the position error (PI, conditional integration within
``i_zone_xy``, bounded): what the feed-forward misses, a curve the filter's acceleration lags and
a bias between our velocity estimate and the autopilot's, would otherwise stay a steady offset.

States: ``search`` (the target not seen yet: hold, never descend), ``follow`` (hold the offset
above and behind it), then for a landing ``descend`` (the goal height over the board falls at
``v_descent`` while the lateral error stays inside a cone ``r0 + slope h``), ``flare`` (the last
``flare_height`` at ``v_final`` relative to the roof), ``touchdown`` -> ``done``; ``abort`` (the
error left the cone: climb back to the follow offset, retry up to ``max_attempts``), ``lost``
(no detection for ``lost_timeout_s``: climb to the follow height, hold, re-acquire), ``failed``.
Commands are world-frame velocities [m/s] and a yaw rate about world z [rad/s]; times integer ns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from uavtrack.core.servo import ServoCommand, rate_limit
from uavtrack.core.target import TargetState, wrap
from uavtrack.frames import rot_z, rpy_from_R

Array = NDArray[np.float64]
LAWS = ("pbvs", "ibvs")
LANDINGS = ("companion", "autopilot")  # who descends in land_car: this servo, or the autopilot's precision landing
TARGET_STATES = ("idle", "search", "follow", "descend", "flare", "touchdown", "done", "abort", "lost", "failed",
                 "precland")
TARGET_FLYING = ("search", "follow", "descend", "flare", "abort", "lost", "failed", "precland")


@dataclass(frozen=True)
class TargetServoConfig:
    law: str = "pbvs"
    gain_xy: float = 2.4  # lambda [1/s]
    gain_z: float = 1.5
    gain_yaw: float = 1.2
    v_max_xy: float = 5.0  # beyond the car's speed [m/s]
    v_max_z: float = 1.0
    yaw_rate_max: float = 1.0  # [rad/s]
    accel_max: float = 4.0  # setpoint change limit [m/s^2]
    gain_i_xy: float = 1.0  # the lateral integral [1/s^2]: what feed-forward misses (curves, velocity biases)
    i_zone_xy: float = 0.2  # integrates only this close to the goal [m]
    i_max: float = 0.8  # bound on the integral's velocity offset [m/s]
    accel_feedforward: bool = True  # send the goal's acceleration with the velocity (PX4 offboard adds it)
    accel_ff_max: float = 3.0  # [m/s^2]
    follow_offset: tuple[float, float, float] = (-0.5, 0.0, 3.0)  # body goal in the pad frame (behind, above) [m]
    converge_tol_xy: float = 0.15  # following error that counts as converged before a landing [m]
    converge_time_s: float = 1.5
    v_descent: float = 0.5  # the goal height's descent rate over the board [m/s]
    flare_height: float = 0.35  # above touchdown, the last part at v_final [m]
    v_final: float = 0.25  # relative to the roof [m/s]
    cone_r0: float = 0.06  # lateral error allowed at touchdown [m]
    cone_slope: float = 0.15  # per metre above it
    max_attempts: int = 3
    lost_timeout_s: float = 0.5  # without a detection this long: lost (climb, hold)
    latency_s: float = 0.0  # setpoint -> actuation [s], added to the estimate's age
    touchdown_height: float = 0.02  # within this of the landed height over the roof [m]
    touchdown_time_s: float = 0.2
    ibvs_min_features: int = 8
    # land_car: "companion" descends by this servo; "autopilot" hands the landing, once converged
    # over the board, to the autopilot's precision landing on the LANDING_TARGET stream
    landing: str = "companion"


@dataclass
class TargetView:
    """What the controller needs of the last onboard frame for IBVS: the corners' normalised
    coordinates (N, 2) in the camera, their board points (N, 3, pad frame), ``T_cam_pad`` (4, 4),
    and the frame time [ns]."""

    t_ns: int
    xy: Array
    X_pad: Array
    T_cam_pad: Array


@dataclass
class TargetServo:
    """The state machine and both laws. ``T_body_cam`` (4, 4): the onboard camera on the body;
    ``landed_height``: the body's height above the surface it rests on; ``mission``: "follow" or
    "land"."""

    T_body_cam: Array
    landed_height: float
    mission: str = "follow"
    cfg: TargetServoConfig = field(default_factory=TargetServoConfig)
    state: str = "idle"
    events: list[tuple[int, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.cfg.law not in LAWS:
            raise ValueError(f"law must be one of {LAWS}")
        if self.cfg.landing not in LANDINGS:
            raise ValueError("landing must be 'companion' or 'autopilot'")
        self.v = np.zeros(3)
        self.t_ns: int | None = None
        self.since: int | None = None
        self.h_goal: float | None = None
        self.attempts = 0
        self.target: TargetState | None = None
        self.view: TargetView | None = None
        self.hold_p: Array | None = None
        self.i_xy = np.zeros(2)  # the lateral integral's velocity offset (world x, y) [m/s]

    # -- inputs -----------------------------------------------------------------------------------
    def observe(self, target: TargetState | None, view: TargetView | None) -> None:
        """The target filter's state (predicted to now) and the last frame's features."""
        self.target = target
        if view is not None:
            self.view = view

    def note(self, t_ns: int, text: str) -> None:
        self.events.append((t_ns, text))

    def _go(self, t_ns: int, state: str) -> None:
        if state != self.state:
            self.events.append((t_ns, f"{self.state}->{state}"))
        self.state = state
        self.since = None

    def start_landing(self, t_ns: int, airborne: bool) -> None:
        """Start the mission (the companion's entry point, as for the pad landing)."""
        self._go(t_ns, "search")

    def disarmed(self, t_ns: int) -> None:
        if self.state in ("touchdown", "precland"):
            self._go(t_ns, "done")

    # -- the step ---------------------------------------------------------------------------------
    def update(self, t_ns: int, T_world_body: Array | None, cov: Array | None, valid: bool,
               landed: bool = False, external: bool = True, velocity: Array | None = None,
               age_s: float = 0.0) -> ServoCommand:
        """One control step (the same call as :meth:`uavtrack.core.servo.PbvsController.update`;
        the target comes from :meth:`observe`). ``velocity`` (3,) the vehicle's [m/s, world]."""
        c = self.cfg
        dt = 0.0 if self.t_ns is None else max((t_ns - self.t_ns) * 1e-9, 0.0)
        self.t_ns = t_ns
        err = np.full(4, np.nan)
        ok = bool(valid and T_world_body is not None and np.all(np.isfinite(T_world_body)))
        if self.state in ("idle", "done") or not ok:
            self.v = rate_limit(self.v, np.zeros(3), dt, c.accel_max)
            return ServoCommand(t_ns, self.state, self.v.copy(), 0.0, None, err)
        assert T_world_body is not None
        vel = np.asarray(velocity, float) if velocity is not None and np.all(np.isfinite(velocity)) else np.zeros(3)
        tau = min(max(age_s, 0.0) + c.latency_s, 0.3)
        p = T_world_body[:3, 3] + vel * tau
        yaw = float(rpy_from_R(T_world_body[:3, :3])[2])
        tg = self.target
        seen = tg is not None and tg.usable and tg.since_detection_s <= c.lost_timeout_s
        request = "fly"
        if self.state == "touchdown":
            return ServoCommand(t_ns, self.state, np.array([*(tg.v_world[:2] if seen else np.zeros(2)), -c.v_final]),
                                0.0, "disarm", err)
        if self.state == "precland":  # the autopilot lands (and handles a loss itself); we only watch
            return ServoCommand(t_ns, self.state, np.zeros(3), 0.0, "precland", err)
        if not seen:
            if self.state in ("follow", "descend", "flare", "abort"):
                self.note(t_ns, "target lost: climbing to the follow height, holding")
                self._go(t_ns, "lost")
                self.hold_p = p.copy()
            if self.hold_p is None:
                self.hold_p = p.copy()
            goal = self.hold_p.copy()
            if self.state == "lost" and tg is not None and np.isfinite(tg.p_world[2]):
                goal[2] = max(goal[2], float(tg.p_world[2]) + c.follow_offset[2])
            v_goal = np.clip(-np.array([c.gain_xy, c.gain_xy, c.gain_z]) * (p - goal), -c.v_max_z, c.v_max_z)
            self.v = rate_limit(self.v, v_goal, dt, c.accel_max)
            return ServoCommand(t_ns, self.state, self.v.copy(), 0.0, request, err)
        assert tg is not None
        if self.state in ("search", "lost"):
            self.note(t_ns, f"target acquired at {np.linalg.norm(tg.p_world - p):.2f} m")
            self._go(t_ns, "follow")
            self.hold_p = None
            self.i_xy[:] = 0.0
        # the target where the command will act (constant acceleration over tau)
        a_t = np.asarray(tg.a_world, float).copy()
        a_t[2] = 0.0
        an = float(np.linalg.norm(a_t))
        if an > c.accel_ff_max:
            a_t *= c.accel_ff_max / an
        pt = tg.p_world + tg.v_world * tau + 0.5 * a_t * tau**2
        vt = tg.v_world + a_t * tau
        yaw_t = tg.yaw + tg.yaw_rate * tau
        Rz = rot_z(yaw_t)
        h_rel = p[2] - pt[2]  # body above the board
        h_td = h_rel - self.landed_height  # above touchdown
        off = np.array(c.follow_offset, float)
        if self.mission == "land":  # a landing follows straight over the board
            off[:2] = 0.0
        if self.state in ("descend", "flare"):
            if self.h_goal is None:
                self.h_goal = h_rel
            rate = c.v_final if self.state == "flare" else c.v_descent
            self.h_goal = max(self.h_goal - rate * dt, self.landed_height - 0.05)
            off = np.array([0.0, 0.0, self.h_goal])
        elif self.state == "abort":
            off = np.array([0.0, 0.0, c.follow_offset[2]])
        lever = Rz @ off  # the goal from the board (world): it turns with the car
        goal = pt + lever
        e = p - goal
        err = np.array([*e, wrap(yaw - yaw_t)])
        # the goal's own velocity and acceleration: the board's, plus the lever turning at its yaw rate
        w_t = np.array([0.0, 0.0, tg.yaw_rate])
        v_ff = vt + np.cross(w_t, lever)
        v_ff[2] = 0.0
        a_ff = a_t + np.cross(w_t, np.cross(w_t, lever))
        a_ff[2] = 0.0
        if c.law == "ibvs" and self.view is not None and len(self.view.xy) >= c.ibvs_min_features:
            v_fb, w_fb = self._ibvs(T_world_body, off, yaw, Rz)
        else:
            v_fb = -np.array([c.gain_xy, c.gain_xy, c.gain_z]) * e
            w_fb = -c.gain_yaw * err[3]
        s = float(np.hypot(v_fb[0], v_fb[1]))
        if s > c.v_max_xy:
            v_fb[:2] *= c.v_max_xy / s
        # PI on the lateral error, as the pad's PBVS (uavtrack/core/servo.py): a curve's centripetal
        # acceleration the filter lags, and a bias between our velocity and the autopilot's, leave a
        # proportional law with a steady offset; conditional integration near the goal (anti-windup)
        if dt > 0 and float(np.hypot(e[0], e[1])) < c.i_zone_xy:
            self.i_xy = self.i_xy - c.gain_i_xy * e[:2] * dt
            n = float(np.hypot(*self.i_xy))
            if n > c.i_max:
                self.i_xy *= c.i_max / n
        v_fb[:2] += self.i_xy
        v_goal = v_ff + v_fb
        v_goal[2] = float(np.clip(v_goal[2], -c.v_max_z, c.v_max_z))
        if self.state == "descend" or self.state == "flare":
            # the descent's vertical follows the goal height's schedule, relative to the roof
            v_goal[2] = float(np.clip(tg.v_world[2] - c.gain_z * (h_rel - self.h_goal) -
                                      (c.v_final if self.state == "flare" else c.v_descent), -c.v_max_z, c.v_max_z))
        w = float(np.clip(tg.yaw_rate + w_fb, -c.yaw_rate_max, c.yaw_rate_max))
        self._decide(t_ns, err, h_td, landed)
        self.v = rate_limit(self.v, v_goal, dt, c.accel_max)
        return ServoCommand(t_ns, self.state, self.v.copy(), w, request, err,
                            a_world=a_ff if c.accel_feedforward else None)

    def _ibvs(self, T_world_body: Array, off_pad: Array, yaw: float, Rzt: Array) -> tuple[Array, float]:
        """IBVS in the level virtual camera (module docstring): world velocity (3,) and yaw rate.
        ``Rzt``: the board's heading (rotation about world z) where the command acts."""
        c = self.cfg
        view = self.view
        assert view is not None
        R_wb = T_world_body[:3, :3]
        R_bc = self.T_body_cam[:3, :3]
        R_w_vc = rot_z(yaw) @ R_bc  # the camera as it would be with the body level
        R_w_c = R_wb @ R_bc
        # the board's points in the virtual camera, from the PnP pose (depths) and the observed rays
        P_c = view.X_pad @ view.T_cam_pad[:3, :3].T + view.T_cam_pad[:3, 3]
        P_vc = P_c @ (R_w_vc.T @ R_w_c).T
        s = P_vc[:, :2] / P_vc[:, 2:3]
        Z = P_vc[:, 2]
        # desired: the virtual camera at the goal over the board (pad axes yaw_t), looking down, with
        # the camera's own offset on the body
        R_w_vc_des = Rzt @ R_bc
        # board points in the world relative to the board (the pad frame's heading is Rzt here)
        X_w = view.X_pad @ Rzt.T
        c_des = Rzt @ off_pad + Rzt @ self.T_body_cam[:3, 3]  # the camera centre, relative to the board
        P_des = (X_w - c_des) @ R_w_vc_des
        ok = P_des[:, 2] > 0.05
        s_des = P_des[:, :2] / np.where(ok, P_des[:, 2], 1.0)[:, None]
        x, y = s[:, 0], s[:, 1]
        n = len(s)
        L = np.zeros((2 * n, 4))
        L[0::2, 0] = -1 / Z
        L[0::2, 2] = x / Z
        L[0::2, 3] = y
        L[1::2, 1] = -1 / Z
        L[1::2, 2] = y / Z
        L[1::2, 3] = -x
        e = (s - s_des)
        e[~ok] = 0.0
        lam = np.array([c.gain_xy, c.gain_xy, c.gain_z, c.gain_yaw])
        v_c = -np.linalg.pinv(L) @ e.ravel()
        v_c *= lam
        v_world = R_w_vc @ v_c[:3]
        # the camera's z is down: a rate about it is minus the yaw rate
        return v_world, float(-v_c[3])

    def _decide(self, t_ns: int, err: Array, h_td: float, landed: bool) -> None:
        c = self.cfg
        lat = float(np.hypot(err[0], err[1]))
        if self.state == "follow" and self.mission == "land":
            if lat < c.converge_tol_xy and abs(err[2]) < 0.2:
                self.since = self.since if self.since is not None else t_ns
                if (t_ns - self.since) * 1e-9 >= c.converge_time_s:
                    self.h_goal = None
                    if c.landing == "autopilot":
                        self.note(t_ns, "over the board: the autopilot's precision landing takes over")
                        self._go(t_ns, "precland")
                    else:
                        self._go(t_ns, "descend")
            else:
                self.since = None
        elif self.state in ("descend", "flare"):
            r = c.cone_r0 + c.cone_slope * max(h_td, 0.0)
            if landed or h_td <= c.touchdown_height:
                self.since = self.since if self.since is not None else t_ns
                if landed or (t_ns - self.since) * 1e-9 >= c.touchdown_time_s:
                    self._go(t_ns, "touchdown")
                return
            if lat > r and h_td > 0.03:
                self.attempts += 1
                self.note(t_ns, f"abort {self.attempts}/{c.max_attempts}: lateral error {lat * 100:.1f} cm outside "
                                f"the cone {r * 100:.1f} cm at {h_td:.2f} m")
                self._go(t_ns, "abort")
            elif self.state == "descend" and h_td <= c.flare_height:
                self._go(t_ns, "flare")
        elif self.state == "abort":
            if lat < c.converge_tol_xy and abs(err[2]) < 0.2:
                if self.attempts >= c.max_attempts:
                    self.note(t_ns, f"landing given up after {self.attempts} aborted attempts: following")
                    self._go(t_ns, "failed")
                else:
                    self.note(t_ns, f"retry {self.attempts + 1}/{c.max_attempts}")
                    self.h_goal = None
                    self._go(t_ns, "descend")
