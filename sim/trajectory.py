"""Vehicle truth trajectories: smooth position/yaw curves and quadrotor attitude from them.

Position is C2 (continuous velocity and acceleration): quintic Hermite segments through timed
waypoints, or a Lissajous curve under a smoothstep (C2) envelope. Attitude follows from
differential flatness of the quadrotor (Mellinger & Kumar, "Minimum snap trajectory
generation and control for quadrotors", ICRA 2011, eq. 5-7): the body z axis is along the
thrust, ``a + g e_z``; the body x axis is as close as possible to the desired yaw heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator

from uavtrack.frames import so3_log

Array = NDArray[np.float64]
GRAVITY = 9.80665  # [m/s^2]


@dataclass(frozen=True)
class TruthSample:
    """Truth at times t (N,) [s]. Frames: world z up; body FLU."""

    t: Array  # (N,)
    p_world_body: Array  # (N, 3) position of the body origin in the world [m]
    v_world: Array  # (N, 3) velocity in the world [m/s]
    a_world: Array  # (N, 3) acceleration in the world [m/s^2]
    R_world_body: Array  # (N, 3, 3)
    w_body: Array  # (N, 3) angular velocity in the body frame [rad/s]


class Trajectory:
    """Position p(t), yaw(t) and their derivatives; subclasses implement :meth:`_eval`."""

    duration: float

    def _eval(self, t: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Return p (N,3), v (N,3), a (N,3), yaw (N,), yaw_rate (N,)."""
        raise NotImplementedError

    def sample(self, t: Array) -> TruthSample:
        t = np.asarray(t, dtype=float)
        p, v, a, yaw, _ = self._eval(t)
        R = attitude_from_accel(a, yaw)
        # body angular velocity from a central difference of the attitude (h = 1 ms)
        h = 1e-3
        _, _, a_m, yaw_m, _ = self._eval(t - h)
        _, _, a_p, yaw_p, _ = self._eval(t + h)
        R_m = attitude_from_accel(a_m, yaw_m)
        R_p = attitude_from_accel(a_p, yaw_p)
        w = np.array([so3_log(Rm.T @ Rp) for Rm, Rp in zip(R_m, R_p)]) / (2 * h)
        return TruthSample(t, p, v, a, R, w)


def attitude_from_accel(a_world: Array, yaw: Array) -> Array:
    """Flatness attitude ``R_world_body`` (N, 3, 3) from acceleration (N, 3) and yaw (N,)."""
    thrust = a_world + np.array([0.0, 0.0, GRAVITY])
    zb = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
    xc = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    yb = np.cross(zb, xc)
    yb /= np.linalg.norm(yb, axis=1, keepdims=True)
    xb = np.cross(yb, zb)
    return np.stack([xb, yb, zb], axis=2)


class WaypointTrajectory(Trajectory):
    """Quintic Hermite segments through timed waypoints (C2, no overshoot on monotone runs).

    ``waypoints`` (K, 5): t [s], x, y, z [m], yaw [deg]. Velocities at the waypoints are the
    shape-preserving PCHIP slopes (Fritsch & Carlson, SIAM J. Numer. Anal. 1980), accelerations
    there are zero, so acceleration is continuous everywhere; repeated waypoints are holds.
    Before the first and after the last waypoint the vehicle holds still.
    """

    def __init__(self, waypoints: Array):
        w = np.asarray(waypoints, dtype=float)
        self.knots = w[:, 0]
        self.duration = float(w[-1, 0])
        self.values = np.column_stack([w[:, 1:4], np.unwrap(np.radians(w[:, 4]))])  # (K, 4)
        self.slopes = PchipInterpolator(self.knots, self.values, axis=0).derivative()(self.knots)
        self.slopes[[0, -1]] = 0.0

    def _eval(self, t: Array):
        t = np.asarray(t, dtype=float)
        tc = np.clip(t, self.knots[0], self.knots[-1])
        i = np.clip(np.searchsorted(self.knots, tc, side="right") - 1, 0, len(self.knots) - 2)
        h = (self.knots[i + 1] - self.knots[i])[:, None]
        s = ((tc - self.knots[i])[:, None]) / h
        p0, p1 = self.values[i], self.values[i + 1]
        v0, v1 = self.slopes[i] * h, self.slopes[i + 1] * h
        s2, s3, s4, s5 = s**2, s**3, s**4, s**5
        H0, H1, H4 = 1 - 10 * s3 + 15 * s4 - 6 * s5, s - 6 * s3 + 8 * s4 - 3 * s5, -4 * s3 + 7 * s4 - 3 * s5
        dH0, dH1, dH4 = -30 * s2 + 60 * s3 - 30 * s4, 1 - 18 * s2 + 32 * s3 - 15 * s4, -12 * s2 + 28 * s3 - 15 * s4
        ddH0, ddH1 = -60 * s + 180 * s2 - 120 * s3, -36 * s + 96 * s2 - 60 * s3
        ddH4 = -24 * s + 84 * s2 - 60 * s3
        q = H0 * p0 + H1 * v0 + H4 * v1 + (1 - H0) * p1
        dq = (dH0 * p0 + dH1 * v0 + dH4 * v1 - dH0 * p1) / h
        ddq = (ddH0 * p0 + ddH1 * v0 + ddH4 * v1 - ddH0 * p1) / h**2
        inside = ((t >= self.knots[0]) & (t <= self.knots[-1])).astype(float)[:, None]
        dq, ddq = dq * inside, ddq * inside
        return q[:, :3], dq[:, :3], ddq[:, :3], q[:, 3], dq[:, 3]


def _smoothstep(s: Array) -> tuple[Array, Array, Array]:
    """C2 quintic ramp 0 -> 1 on s in [0, 1]: value, d/ds, d2/ds2."""
    s = np.clip(s, 0.0, 1.0)
    return (6 * s**5 - 15 * s**4 + 10 * s**3, 30 * s**4 - 60 * s**3 + 30 * s**2, 120 * s**3 - 180 * s**2 + 60 * s)


class LissajousTrajectory(Trajectory):
    """``p(t) = centre + e(t) * A * sin(2 pi f t + phase)`` per axis, yaw likewise.

    The envelope e(t) ramps 0 -> 1 over ``ramp_s`` at the start and 1 -> 0 at the end
    (C2 quintic), so the vehicle starts and ends at rest at the centre.
    """

    def __init__(self, duration: float, centre: Array, amplitude: Array, freq_hz: Array, phase_deg: Array,
                 yaw_deg: float, yaw_amplitude_deg: float, yaw_freq_hz: float, ramp_s: float):
        self.duration = float(duration)
        self.c = np.asarray(centre, float)
        self.A = np.asarray(amplitude, float)
        self.w = 2 * np.pi * np.asarray(freq_hz, float)
        self.ph = np.radians(np.asarray(phase_deg, float))
        self.yaw0 = np.radians(yaw_deg)
        self.yA = np.radians(yaw_amplitude_deg)
        self.yw = 2 * np.pi * yaw_freq_hz
        self.ramp = max(float(ramp_s), 1e-3)

    def _envelope(self, t: Array) -> tuple[Array, Array, Array]:
        e1, d1, dd1 = _smoothstep(t / self.ramp)
        e2, d2, dd2 = _smoothstep((self.duration - t) / self.ramp)
        r = 1.0 / self.ramp
        e = e1 * e2
        de = d1 * r * e2 - e1 * d2 * r
        dde = dd1 * r * r * e2 - 2 * d1 * r * d2 * r + e1 * dd2 * r * r
        return e, de, dde

    def _eval(self, t: Array):
        t = np.asarray(t, float)
        e, de, dde = self._envelope(t)
        arg = self.w[None, :] * t[:, None] + self.ph[None, :]
        s, c = np.sin(arg), np.cos(arg)
        f = self.A * s
        df = self.A * self.w * c
        ddf = -self.A * self.w**2 * s
        p = self.c + e[:, None] * f
        v = de[:, None] * f + e[:, None] * df
        a = dde[:, None] * f + 2 * de[:, None] * df + e[:, None] * ddf
        ys = np.sin(self.yw * t)
        yaw = self.yaw0 + e * self.yA * ys
        yaw_rate = de * self.yA * ys + e * self.yA * self.yw * np.cos(self.yw * t)
        return p, v, a, yaw, yaw_rate


class WandTrajectory(Trajectory):
    """A calibration wand waved by hand through a volume, then laid on the floor four times.

    The wave (``[0, duration - 4 ground_s]``): a C2 cubic spline through positions every ``knot_s``
    from a random walk reflected into the box ``[lo, hi]`` (a hand's sweep, ~``speed``), and a C2 rotation
    spline (``scipy.spatial.transform.RotationSpline``) through orientations from a random walk
    whose steps turn the wand by ~1.5 rad/s about random axes, so it is seen at every orientation.
    The ground frame: the wand at rest on the floor, ``ground_s`` at each of four places: along
    world +x with its first marker (``axis_min``, the wand's most negative body-x marker) over the
    origin; along +y from the origin; along +x from (``ground_span``, 0); along +y from
    (0, ``ground_span``): an L whose arms are ``ground_span`` + the wand long (the floor plane and
    the axes then rest on a lever of ~2 m, not the wand's 0.5 m). Body frame: the wand's axis is
    body x; its markers' centres are at height ``marker_radius`` above the floor when laid.
    ``rng`` draws the wave (pass a seeded one).
    """

    def __init__(self, duration: float, lo: Array, hi: Array, axis_min: float, marker_radius: float,
                 rng: np.random.Generator, knot_s: float = 1.2, ground_s: float = 2.0, turn_rate: float = 1.5,
                 speed: float = 1.0, ground_span: float = 1.5):
        from scipy.interpolate import CubicSpline
        from scipy.spatial.transform import Rotation, RotationSpline

        self.duration = float(duration)
        self.ground_s = float(ground_s)
        self.t_wave = self.duration - 4 * self.ground_s
        if self.t_wave < 2 * knot_s:
            raise ValueError("duration too short for a wave and four ground placements")
        n = int(np.ceil(self.t_wave / knot_s)) + 1
        knots = np.linspace(0.0, self.t_wave, n)
        pts = [rng.uniform(lo, hi)]  # a random walk, reflected into the box: ~1 m/s with step ~ speed * knot_s
        for _ in range(n - 1):
            q = pts[-1] + rng.normal(size=3) * speed * knot_s / np.sqrt(3)
            q = np.where(q < lo, 2 * lo - q, np.where(q > hi, 2 * hi - q, q))
            pts.append(np.clip(q, lo, hi))
        pts = np.array(pts)
        self._pos = CubicSpline(knots, pts, bc_type="natural")
        rots = [Rotation.from_rotvec(rng.normal(size=3) * 0.8)]
        for _ in range(n - 1):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            rots.append(rots[-1] * Rotation.from_rotvec(axis * turn_rate * (knots[1] - knots[0])))
        self._rot = RotationSpline(knots, Rotation.concatenate(rots))
        # laid on the floor: marker axis_min over the origin, along +x, then along +y
        a, g, r = -axis_min, ground_span, marker_radius
        self._ground = [np.array([a, 0.0, r]), np.array([0.0, a, r]), np.array([g + a, 0.0, r]), np.array([0.0, g + a, r])]
        Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        self._ground_R = [np.eye(3), Rz, np.eye(3), Rz]

    def placement(self, t: Array) -> NDArray[np.int_]:
        """-1 while waving, then 0..3: the floor placements (x, y, x further out, y further out)."""
        t = np.asarray(t, dtype=float)
        return np.where(t < self.t_wave, -1, np.clip(((t - self.t_wave) // self.ground_s).astype(int), 0, 3))

    def sample(self, t: Array) -> TruthSample:
        t = np.asarray(t, dtype=float)
        tw = np.clip(t, 0.0, self.t_wave)
        p, v, a = self._pos(tw), self._pos(tw, 1), self._pos(tw, 2)
        R = self._rot(tw).as_matrix()
        h = 1e-3
        Rm, Rp = self._rot(np.clip(tw - h, 0, self.t_wave)).as_matrix(), self._rot(np.clip(tw + h, 0, self.t_wave)).as_matrix()
        w = np.array([so3_log(a_.T @ b_) for a_, b_ in zip(Rm, Rp)]) / (2 * h)
        pl = self.placement(t)
        for k in range(4):
            sel = pl == k
            p[sel], R[sel] = self._ground[k], self._ground_R[k]
            v[sel], a[sel], w[sel] = 0.0, 0.0, 0.0
        return TruthSample(t, p, v, a, R, w)
