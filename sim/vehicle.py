"""Quadrotor dynamics for the mock autopilot: velocity tracking with lag and limits, gravity, ground.

A multicopter's inner loops (attitude, thrust) make it track a velocity command like a first-order
system whose achievable acceleration is bounded by the tilt and thrust limits. Here:

    a_des = (v_cmd - v) / tau_v,  horizontal |a_des| <= g tan(max_tilt),  a_z in [-g, (tw - 1) g]
    a     <- a + (a_des - a) dt / tau_att                     (attitude / motor response)
    v     <- v + a dt,  p <- p + v dt                          (world frame, z up)

Attitude follows from the acceleration by differential flatness (thrust along body z) and the
yaw, which tracks a yaw or yaw-rate command with its own lag and rate limit. Ground contact:
the vehicle never goes below ``rest_height``; touching down zeroes the velocity; disarmed, it
falls and stays on the ground. Pure numpy, all state in the world frame (docs/frames.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import R_from_rpy, so3_log

Array = NDArray[np.float64]
G = 9.81


@dataclass(frozen=True)
class DynamicsLimits:
    tau_v: float = 0.3  # velocity loop time constant [s]
    tau_att: float = 0.08  # attitude / thrust response [s]
    max_tilt_deg: float = 30.0
    max_climb: float = 2.0  # [m/s]
    max_descent: float = 1.0  # [m/s]
    max_speed_xy: float = 3.0  # [m/s]
    thrust_to_weight: float = 2.0
    max_yaw_rate_deg: float = 90.0
    tau_yaw: float = 0.3  # [s]


def _cross(a: Array, b: Array) -> Array:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _flat_attitude(a_world: Array, yaw: float) -> Array:
    """R_world_body with body z along the specific force and body x in the yaw's vertical plane."""
    f = a_world + np.array([0.0, 0.0, G])
    z = f / max(float(np.sqrt(f @ f)), 1e-6)
    y = _cross(z, np.array([np.cos(yaw), np.sin(yaw), 0.0]))
    n = float(np.sqrt(y @ y))
    if n < 1e-6:
        return R_from_rpy(0.0, 0.0, yaw)
    y /= n
    return np.column_stack([_cross(y, z), y, z])


@dataclass
class VehicleState:
    p_world: Array = field(default_factory=lambda: np.zeros(3))
    v_world: Array = field(default_factory=lambda: np.zeros(3))
    a_world: Array = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0  # world yaw [rad]
    yaw_rate: float = 0.0
    on_ground: bool = True
    w: Array | None = None  # body angular velocity (FLU) over the last step [rad/s]
    # the external acceleration of the last step (rotor drag, ground effect: sim/wind.py) [m/s^2,
    # world]; ``a_world`` is the thrust's (it sets the attitude), the motion's is their sum
    a_ext_world: Array = field(default_factory=lambda: np.zeros(3))
    R: Array | None = None  # the attitude when the plant has one (sim/quadrotor.py); None: from flatness

    def a_motion_world(self) -> Array:
        """The vehicle's acceleration, d v / dt (3,) [m/s^2, world]: thrust's plus the external one."""
        return self.a_world + self.a_ext_world

    def R_world_body(self) -> Array:
        """The attitude: the plant's (``R``), else from the specific force (thrust direction) and
        the yaw (flatness), cached."""
        if self.R is not None:
            return self.R
        R = self.__dict__.get("_R")
        if R is None:
            R = self.__dict__["_R"] = _flat_attitude(self.a_world, self.yaw)
        return R

    def w_body(self) -> Array:
        """Body angular velocity (FLU) [rad/s]: the attitude change over the last step."""
        if self.w is not None:
            return self.w
        return self.R_world_body().T @ np.array([0.0, 0.0, self.yaw_rate])

    def specific_force_body(self) -> Array:
        """What an accelerometer reads (FLU) [m/s^2]: every non-gravitational force per unit mass,
        thrust and the aerodynamic ones (rotor drag is why it reads a horizontal component)."""
        if self.on_ground:
            return self.R_world_body().T @ np.array([0.0, 0.0, G])
        return self.R_world_body().T @ (self.a_motion_world() + np.array([0.0, 0.0, G]))


def step(s: VehicleState, dt: float, v_cmd_world: Array | None, yaw_cmd: float | None, yaw_rate_cmd: float | None,
         armed: bool, rest_height: float, lim: DynamicsLimits = DynamicsLimits(),
         disturbance: Array | None = None) -> VehicleState:
    """Advance ``s`` by ``dt`` [s] towards ``v_cmd_world`` (None: motors idle). Returns a new state.
    ``disturbance`` [m/s^2, world]: an external acceleration (wind drag, ground effect: sim/wind.py)
    added to the thrust's in the motion; the attitude stays the thrust's (``a_world``), the
    disturbance is kept as ``a_ext_world`` (an accelerometer feels it)."""
    p, v, a = s.p_world.copy(), s.v_world.copy(), s.a_world.copy()
    yaw, on_ground = s.yaw, s.on_ground
    if not armed or v_cmd_world is None:
        a_des = np.array([0.0, 0.0, -G]) if not on_ground else np.zeros(3)
        a = a_des
    else:
        vc = np.asarray(v_cmd_world, float).copy()
        sxy = np.linalg.norm(vc[:2])
        if sxy > lim.max_speed_xy:
            vc[:2] *= lim.max_speed_xy / sxy
        vc[2] = np.clip(vc[2], -lim.max_descent, lim.max_climb)
        a_des = (vc - v) / lim.tau_v
        amax = G * np.tan(np.radians(lim.max_tilt_deg))
        axy = np.linalg.norm(a_des[:2])
        if axy > amax:
            a_des[:2] *= amax / axy
        a_des[2] = np.clip(a_des[2], -G, (lim.thrust_to_weight - 1.0) * G)
        a = a + (a_des - a) * min(dt / lim.tau_att, 1.0)
    a_motion = a + disturbance if disturbance is not None and not on_ground else a
    rate = 0.0
    if armed and not on_ground and (yaw_cmd is not None or yaw_rate_cmd is not None):
        if yaw_cmd is not None:
            rate = ((yaw_cmd - yaw + np.pi) % (2 * np.pi) - np.pi) / lim.tau_yaw
        else:
            rate = float(yaw_rate_cmd)
        mr = np.radians(lim.max_yaw_rate_deg)
        rate = float(np.clip(rate, -mr, mr))
    v = v + a_motion * dt
    p = p + v * dt
    yaw = (yaw + rate * dt + np.pi) % (2 * np.pi) - np.pi
    if p[2] <= rest_height:
        p[2] = rest_height
        if v[2] <= 0.0:
            v = np.zeros(3)
            a = np.zeros(3) if a[2] <= 0 or not armed else a
            on_ground = True
    else:
        on_ground = False
    if on_ground and (not armed or a[2] <= 0):
        v, a = np.zeros(3), np.zeros(3)
    new = VehicleState(p, v, a, yaw, rate, on_ground)
    if disturbance is not None and not on_ground:
        new.a_ext_world = np.asarray(disturbance, float).copy()
    new.w = so3_log(s.R_world_body().T @ new.R_world_body()) / dt if dt > 0 else np.zeros(3)
    return new
