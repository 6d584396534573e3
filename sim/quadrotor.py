"""A force-level quadrotor under a PX4-style cascaded controller (the mock autopilot's plant).

The plant is a rigid body (mass m, inertia J, body FLU, world z up; docs/frames.md) with four
rotors in an X: each rotor's thrust follows its command through a first-order motor lag (time
constant ``motor_tau_s``) and saturates at ``f_max``; the collective thrust acts along body z,
the rotor torques through the allocation matrix; external accelerations (rotor drag on the
airspeed, ground effect: ``sim/wind.py``) are added in the world::

    m dv/dt = R e3 T - m g e3 + m a_ext          J dw/dt = tau - w x J w          dR/dt = R [w]x

integrated semi-implicitly at the autopilot's step (1 kHz), R by the exponential map.

The controller is PX4's multicopter cascade (PX4 user guide, "Controller diagrams"): velocity
PID -> acceleration setpoint -> thrust vector with a tilt limit (``MPC_TILTMAX_AIR``) ->
attitude P on SO(3) (the error of Lee, Leok & McClamroch, "Geometric tracking control of a
quadrotor UAV on SE(3)", CDC 2010, eq. 10) -> body-rate PI -> torques -> mixer. It uses the
*nominal* model (mass, inertia, motor constant); the plant differs from it by up to
+-``mismatch`` on mass, motor constant and inertia (seeded), as a real vehicle differs from its
parameters, and a hover-thrust estimate (PX4's MPC_USE_HTE in spirit: the thrust commanded over
the vertical acceleration it gave, low-passed) learns the mass-to-motor ratio in flight. Gains default to PX4's (MPC_XY_VEL_P_ACC 1.8, _I 0.4, _D 0.2; MPC_Z_VEL_P_ACC 4,
_I 2; MC_ROLL_P 6.5, MC_YAW_P 2.8) with SI rate gains of a ~15 rad/s rate loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import rot_z, so3_exp

Array = NDArray[np.float64]
G = 9.81
E3 = np.array([0.0, 0.0, 1.0])
HTE_TAU_S = 1.0  # the hover-thrust estimate's time constant [s]
VEL_I_ZONE_Z = 0.3  # the vertical velocity integral runs within this error [m/s]


@dataclass(frozen=True)
class QuadParams:
    """The nominal airframe (a 1.5 kg, 450 mm quadrotor)."""

    mass_kg: float = 1.5
    inertia: tuple[float, float, float] = (0.0125, 0.0125, 0.022)  # [kg m^2], body FLU
    arm_m: float = 0.16  # rotor distance from the centre [m]
    yaw_per_thrust_m: float = 0.016  # rotor drag torque per unit thrust [N m / N]
    motor_tau_s: float = 0.03
    thrust_to_weight: float = 2.0  # all rotors at full thrust over the weight
    mismatch: float = 0.2  # the plant differs from the nominal by up to +-this (seeded)


@dataclass(frozen=True)
class CascadeGains:
    vel_p_xy: float = 1.8  # MPC_XY_VEL_P_ACC [1/s]
    vel_i_xy: float = 0.4  # MPC_XY_VEL_I_ACC [1/s^2]
    vel_d_xy: float = 0.2  # MPC_XY_VEL_D_ACC [-]
    vel_p_z: float = 4.0  # MPC_Z_VEL_P_ACC
    vel_i_z: float = 2.0  # MPC_Z_VEL_I_ACC
    vel_d_z: float = 0.0  # MPC_Z_VEL_D_ACC
    att_p: float = 6.5  # MC_ROLL_P = MC_PITCH_P [1/s]
    att_p_yaw: float = 2.8  # MC_YAW_P
    rate_p: float = 15.0  # body-rate loop [1/s] (torque = J (rate_p e + rate_i int e))
    rate_i: float = 8.0  # [1/s^2]
    rate_p_yaw: float = 6.0
    max_tilt_deg: float = 30.0  # MPC_TILTMAX_AIR
    max_rate_deg: float = 220.0  # MC_ROLLRATE_MAX
    max_yaw_rate_deg: float = 90.0  # MC_YAWRATE_MAX


def yaw_of(R: Array) -> float:
    """The yaw [rad] of R_world_body (its body x's heading; ZYX, as ``uavtrack.frames.rpy_from_R``)."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _vee(M: Array) -> Array:
    return np.array([M[2, 1], M[0, 2], M[1, 0]])


def allocation(arm_m: float, yaw_per_thrust_m: float) -> Array:
    """(4, 4): rotor thrusts (front-left, back-right, front-right, back-left; the first two
    spinning clockwise seen from above) -> [T, tau_x, tau_y, tau_z] in body FLU."""
    a = arm_m / np.sqrt(2.0)
    x = np.array([a, -a, a, -a])
    y = np.array([a, -a, -a, a])
    spin = np.array([1.0, 1.0, -1.0, -1.0])  # reaction torque about +z per unit thrust (clockwise rotors)
    return np.vstack([np.ones(4), y, -x, spin * yaw_per_thrust_m])


@dataclass
class RigidState:
    p: Array = field(default_factory=lambda: np.zeros(3))  # world [m]
    v: Array = field(default_factory=lambda: np.zeros(3))  # world [m/s]
    R: Array = field(default_factory=lambda: np.eye(3))  # R_world_body
    w: Array = field(default_factory=lambda: np.zeros(3))  # body rates (FLU) [rad/s]
    f: Array = field(default_factory=lambda: np.zeros(4))  # rotor thrusts [N]
    on_ground: bool = True


class Quadrotor:
    """The plant and its cascade. :meth:`step` takes the velocity setpoint (world) and a yaw or
    yaw-rate setpoint and advances ``dt``; ``a_thrust_world`` (the thrust's acceleration,
    without gravity) and ``a_ext_world`` are those of the last step."""

    def __init__(self, rng: np.random.Generator, params: QuadParams = QuadParams(),
                 gains: CascadeGains = CascadeGains(), rest_height: float = 0.1):
        self.P, self.K = params, gains
        self.rest_height = rest_height
        # something to land on above the ground: p (3,) -> (its top's height [m], its velocity (3,)) or None
        self.surface: Callable[[Array], tuple[float, Array] | None] | None = None
        u = rng.uniform(-1.0, 1.0, 3) * params.mismatch
        self.m_nom = params.mass_kg
        self.J_nom = np.array(params.inertia)
        self.m = params.mass_kg * (1.0 + u[0])  # the plant's
        self.J = self.J_nom * (1.0 + u[2])
        self.k_motor = 1.0 + u[1]  # thrust per unit command over the nominal
        self.A = allocation(params.arm_m, params.yaw_per_thrust_m)
        self.A_inv = np.linalg.inv(self.A)
        self.f_max = params.thrust_to_weight * params.mass_kg * G / 4.0
        self.s = RigidState()
        self.i_v = np.zeros(3)  # velocity integral [m/s * s]
        self.i_w = np.zeros(3)  # rate integral [rad]
        self.v_prev: Array | None = None
        self.a_f = np.zeros(3)  # filtered velocity derivative (the D term's)
        self.yaw_ref: float | None = None
        self.a_thrust_world = np.zeros(3)
        self.a_ext_world = np.zeros(3)
        # hover-thrust estimate as an effective mass [kg]: the thrust commanded over the vertical
        # acceleration it gave (PX4's hover thrust estimator, MPC_USE_HTE, in spirit)
        self.m_hat = self.m_nom
        self.T_cmd = 0.0  # the collective thrust commanded last [N, nominal]

    # -- the cascade (nominal model) ---------------------------------------------------------------
    def reset_integrals(self) -> None:
        self.i_v[:] = 0.0
        self.i_w[:] = 0.0

    def control(self, v_sp: Array, yaw_sp: float | None, yaw_rate_sp: float | None, dt: float,
                v_meas: Array | None = None, a_ff: Array | None = None) -> Array:
        """Rotor thrust commands (4,) [N, nominal] for the velocity setpoint ``v_sp`` (world), on
        the velocity ``v_meas`` the autopilot estimates (default: the true one); ``a_ff`` (3,) an
        acceleration feed-forward [m/s^2, world] added to the velocity PID's output."""
        K, s = self.K, self.s
        vm = s.v if v_meas is None else np.asarray(v_meas, float)
        e = np.asarray(v_sp, float) - vm
        if self.v_prev is not None and dt > 0:
            self.a_f += (np.clip((vm - self.v_prev) / dt, -50, 50) - self.a_f) * min(dt / 0.02, 1.0)
        self.v_prev = vm.copy()
        kp = np.array([K.vel_p_xy, K.vel_p_xy, K.vel_p_z])
        ki = np.array([K.vel_i_xy, K.vel_i_xy, K.vel_i_z])
        kd = np.array([K.vel_d_xy, K.vel_d_xy, K.vel_d_z])
        tilt = np.tan(np.radians(K.max_tilt_deg))
        a_xy_max = G * tilt
        # on the ground only a climb's error integrates (the take-off ramps the thrust up); in the
        # air the vertical one only near the setpoint (a climb's lag would wind it up: overshoot)
        if s.on_ground:
            self.i_v[2] += e[2] * dt if e[2] > 0.1 else 0.0
        else:
            self.i_v[:2] += e[:2] * dt
            self.i_v[2] += e[2] * dt if abs(e[2]) < VEL_I_ZONE_Z else 0.0
            lim = np.array([a_xy_max, a_xy_max, 0.5 * G]) / np.maximum(ki, 1e-9)
            self.i_v = np.clip(self.i_v, -lim, lim)
        a_sp = kp * e + ki * self.i_v - kd * self.a_f
        if a_ff is not None and np.all(np.isfinite(a_ff)):
            a_sp = a_sp + np.asarray(a_ff, float)
        # thrust vector with the tilt limit (vertical first, as PX4 prioritises it)
        a_sp[2] = float(np.clip(a_sp[2], -0.8 * G, (self.P.thrust_to_weight * 0.9 - 1.0) * G))
        F = self.m_hat * (a_sp + G * E3)
        h = float(np.hypot(F[0], F[1]))
        if h > F[2] * tilt:
            F[:2] *= F[2] * tilt / h
        z_des = F / np.linalg.norm(F)
        T = float(F @ s.R[:, 2])
        # attitude: body z along the thrust, yaw from the setpoint (or the rate integrated)
        yaw_now = yaw_of(s.R)
        if yaw_sp is not None:
            self.yaw_ref = float(yaw_sp)
        else:
            if self.yaw_ref is None:
                self.yaw_ref = yaw_now
            r = np.radians(K.max_yaw_rate_deg)
            self.yaw_ref += float(np.clip(yaw_rate_sp or 0.0, -r, r)) * dt
            # do not run away from a vehicle that cannot follow
            self.yaw_ref = yaw_now + float((self.yaw_ref - yaw_now + np.pi) % (2 * np.pi) - np.pi)
        c = np.array([np.cos(self.yaw_ref), np.sin(self.yaw_ref), 0.0])
        y_des = np.cross(z_des, c)
        y_des /= max(float(np.linalg.norm(y_des)), 1e-9)
        R_des = np.column_stack([np.cross(y_des, z_des), y_des, z_des])
        e_R = 0.5 * _vee(R_des.T @ s.R - s.R.T @ R_des)  # Lee et al. eq. 10 (body)
        w_sp = -np.array([K.att_p, K.att_p, K.att_p_yaw]) * e_R
        rmax = np.radians([K.max_rate_deg, K.max_rate_deg, K.max_yaw_rate_deg])
        w_sp = np.clip(w_sp, -rmax, rmax)
        e_w = w_sp - s.w
        if not s.on_ground:
            self.i_w = np.clip(self.i_w + e_w * dt, -0.3, 0.3)
        kr = np.array([K.rate_p, K.rate_p, K.rate_p_yaw])
        tau = self.J_nom * (kr * e_w + K.rate_i * self.i_w) + np.cross(s.w, self.J_nom * s.w)
        f = np.clip(self.A_inv @ np.array([max(T, 0.0), *tau]), 0.0, self.f_max)
        self.T_cmd = float(np.sum(f))
        return f

    def _floor(self, p: Array) -> tuple[float, Array]:
        """The body height when resting at ``p`` (the ground's rest height, or a car's roof under
        it: ``surface``) and the velocity of what it rests on."""
        if self.surface is not None:
            hit = self.surface(p)
            if hit is not None:
                return float(hit[0]) + self.rest_height, np.asarray(hit[1], float)
        return self.rest_height, np.zeros(3)

    # -- the plant ---------------------------------------------------------------------------------
    def step(self, dt: float, v_sp: Array | None, yaw_sp: float | None, yaw_rate_sp: float | None,
             armed: bool, a_ext_world: Array | None = None, v_meas: Array | None = None,
             a_ff: Array | None = None) -> RigidState:
        s = self.s
        if armed and v_sp is not None:
            f_cmd = self.control(v_sp, yaw_sp, yaw_rate_sp, dt, v_meas, a_ff)
        else:
            f_cmd = np.zeros(4)
            self.reset_integrals()
            self.yaw_ref = None
        alpha = 1.0 - np.exp(-dt / self.P.motor_tau_s)
        s.f = s.f + (np.clip(f_cmd * self.k_motor, 0.0, self.f_max * self.k_motor) - s.f) * alpha
        wrench = self.A @ s.f
        T, tau = float(wrench[0]), wrench[1:]
        self.a_thrust_world = s.R[:, 2] * (T / self.m) - G * E3
        ext = np.zeros(3) if a_ext_world is None else np.asarray(a_ext_world, float)
        a = self.a_thrust_world + ext
        floor_z, floor_v = self._floor(s.p)
        if s.on_ground and a[2] <= 0.0:  # resting: the ground (or a car's roof) carries the weight
            s.v = floor_v.copy()
            s.p = s.p + floor_v * dt
            s.p[2] = floor_z
            s.w = np.zeros(3)
            self.a_ext_world = np.zeros(3)
            if T <= 0.0 or not armed:
                self.i_v[:] = 0.0
            return s
        self.a_ext_world = ext
        s.on_ground = False
        if armed and self.T_cmd > 0.3 * self.m_nom * G and abs(a[2]) < 3.0 and s.R[2, 2] > 0.8:
            m_meas = self.T_cmd * s.R[2, 2] / max(a[2] + G, 1.0)
            self.m_hat += (np.clip(m_meas, 0.5 * self.m_nom, 2.0 * self.m_nom) - self.m_hat) * min(dt / HTE_TAU_S, 1.0)
        s.v = s.v + a * dt
        s.p = s.p + s.v * dt
        w_dot = (tau - np.cross(s.w, self.J * s.w)) / self.J
        s.w = s.w + w_dot * dt
        s.R = s.R @ so3_exp(s.w * dt)
        floor_z, floor_v = self._floor(s.p)
        if s.p[2] <= floor_z:  # contact: the legs stop it, it settles level (on a car: moves with it)
            s.p[2] = floor_z
            if s.v[2] - floor_v[2] <= 0.0:
                s.v = floor_v.copy()
                s.w = np.zeros(3)
                s.R = rot_z(yaw_of(s.R))
                s.on_ground = True
        return s
