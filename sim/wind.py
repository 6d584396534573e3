"""Weather for the simulated vehicle: steady wind, Dryden turbulence, 1-cosine gusts, rotor drag and
ground effect (docs/scenarios.md, ``[wind]``).

Turbulence is the Dryden model of MIL-F-8785C (sec. 3.7.2) with the low-altitude scale lengths
and intensities of MIL-HDBK-1797 (h in feet, 10 <= h <= 1000 ft)::

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h)^1.2
    sigma_w = sigma_u (0.177 + 0.000823 h)^0.4            (sigma_u / sigma_w = 1 / (...)^0.4)

    Phi_u(w) = sigma_u^2 2 L_u / (pi V)  / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 L_v / (pi V) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2      (Phi_w alike)

one-sided in the angular frequency w [rad/s] (each integrates to sigma^2 over w in [0, inf)), for
a frozen field convected past the vehicle at the airspeed V. ``sigma`` in a scenario is the
horizontal intensity sigma_u = sigma_v [m/s]. Each axis is a linear filter sampled exactly:
x' = Phi x + q, q ~ N(0, P - Phi P Phi^T) with P its stationary covariance, so the samples have
the model's spectrum (up to aliasing) at any step. u is along the mean wind (world x when calm),
v across it, w up. Below 10 ft the scales are held at their 10 ft values; V is held at >= 1 m/s.

Discrete gusts are the 1-cosine shape of MIL-F-8785C sec. 3.7.4, in time:
v(t) = A / 2 (1 - cos(2 pi (t - t0) / T)) for t0 <= t <= t0 + T.

Ground effect: Cheeseman & Bennett (1955), T_IGE / T_OGE = 1 / (1 - (R / 4z)^2) for a rotor of
radius R at height z over the ground, held at its value for z = R / 2 below that (the formula's
validity ends at z / R ~ 0.25). Rotor drag: a force linear in the airspeed, -m D (v - v_air), with
D per axis (horizontal and vertical), as multirotor models use (e.g. Kai, Allibert et al. 2017).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm, solve_continuous_lyapunov

Array = NDArray[np.float64]
FT = 0.3048  # [m]
G = 9.81


@dataclass(frozen=True)
class Gust:
    t0_s: float
    duration_s: float
    amplitude_m_s: float
    direction_deg: float  # where the air moves towards, counter-clockwise from world +x
    vertical_m_s: float = 0.0  # its peak vertical component (up positive)


@dataclass(frozen=True)
class WindSpec:
    """A scenario's ``[wind]`` block. ``direction_deg`` is where the air moves towards,
    counter-clockwise from world +x (docs/frames.md), for the mean wind and each gust."""

    mean_speed_m_s: float = 0.0
    direction_deg: float = 0.0
    sigma_m_s: float = 0.0  # horizontal turbulence intensity sigma_u = sigma_v
    gusts: tuple[Gust, ...] = ()
    rotor_drag_xy: float = 0.35  # D [1/s] horizontal (a 1-2 kg quadrotor: 0.2-0.5)
    rotor_drag_z: float = 0.10  # D [1/s] vertical
    rotor_radius_m: float = 0.12  # for ground effect (0: none)
    drag_mismatch: float = 0.2  # the plant's drag differs from the nominal by up to +-this (seeded)
    update_hz: float = 100.0  # turbulence samples per second (held between)

    @property
    def calm(self) -> bool:
        return self.mean_speed_m_s == 0.0 and self.sigma_m_s == 0.0 and not self.gusts


def _unit(deg: float) -> Array:
    a = np.radians(deg)
    return np.array([np.cos(a), np.sin(a), 0.0])


def dryden_low_altitude(h_m: float, sigma_u: float) -> tuple[float, float, float, float]:
    """(L_u = L_v, L_w [m], sigma_u = sigma_v, sigma_w [m/s]) at height ``h_m`` (MIL-HDBK-1797
    low altitude; h clamped to 10-1000 ft)."""
    h = float(np.clip(h_m / FT, 10.0, 1000.0))
    k = 0.177 + 0.000823 * h
    return h / k**1.2 * FT, h * FT, sigma_u, sigma_u * k**0.4


def dryden_psd(omega: Array, V: float, L: float, sigma: float, longitudinal: bool) -> Array:
    """One-sided Dryden PSD [(m/s)^2 / (rad/s)] at angular frequencies ``omega`` (MIL-F-8785C):
    the longitudinal (u) form or the lateral / vertical (v, w) one."""
    x = L * np.asarray(omega, float) / V
    if longitudinal:
        return sigma**2 * 2 * L / (np.pi * V) / (1 + x**2)
    return sigma**2 * L / (np.pi * V) * (1 + 3 * x**2) / (1 + x**2) ** 2


def _filter(V: float, L: float, sigma: float, longitudinal: bool) -> tuple[Array, Array, Array]:
    """(A, B, C) of a state-space filter driven by unit white noise whose output has the Dryden
    spectrum's shape and variance sigma^2."""
    tau = L / V
    if longitudinal:
        A, B, C = np.array([[-1 / tau]]), np.array([[1.0]]), np.array([[1.0]])
    else:  # (1 + sqrt(3) tau s) / (1 + tau s)^2
        A = np.array([[0.0, 1.0], [-1 / tau**2, -2 / tau]])
        B = np.array([[0.0], [1.0]])
        C = np.array([[1 / tau**2, np.sqrt(3) / tau]])
    P = solve_continuous_lyapunov(A, -B @ B.T)
    C = C * sigma / np.sqrt(float((C @ P @ C.T)[0, 0]))
    return A, P, C


class DrydenAxis:
    """One turbulence component, sampled exactly at steps ``dt`` (see the module docstring)."""

    def __init__(self, longitudinal: bool, rng: np.random.Generator) -> None:
        self.longitudinal = longitudinal
        self.rng = rng
        self.x: Array | None = None
        self._key: tuple | None = None

    def step(self, dt: float, V: float, L: float, sigma: float) -> float:
        if sigma <= 0.0:
            return 0.0
        key = (round(dt, 9), round(np.log(V), 2), round(np.log(L), 2), sigma)  # re-discretised on a 1 % change
        if key != self._key:
            A, P, C = _filter(V, L, sigma, self.longitudinal)
            Phi = expm(A * dt)
            Q = P - Phi @ P @ Phi.T
            self._Phi, self._Qc, self._C, self._P = Phi, np.linalg.cholesky(Q + 1e-15 * np.eye(len(Q))), C, P
            self._key = key
            if self.x is None:  # start from the stationary distribution
                self.x = np.linalg.cholesky(P + 1e-15 * np.eye(len(P))) @ self.rng.standard_normal(len(P))
        assert self.x is not None
        self.x = self._Phi @ self.x + self._Qc @ self.rng.standard_normal(len(self.x))
        return float((self._C @ self.x)[0])


def gust_1cos(t: float, g: Gust) -> Array:
    """The air velocity [m/s] (world) of gust ``g`` at ``t`` [s]: 1-cosine in time."""
    if not g.t0_s <= t <= g.t0_s + g.duration_s:
        return np.zeros(3)
    s = 0.5 * (1 - np.cos(2 * np.pi * (t - g.t0_s) / g.duration_s))
    return s * (g.amplitude_m_s * _unit(g.direction_deg) + np.array([0.0, 0.0, g.vertical_m_s]))


def ground_effect_ratio(z_m: float, rotor_radius_m: float) -> float:
    """Cheeseman-Bennett thrust ratio in / out of ground effect at rotor height ``z_m`` (held at
    z = R / 2 below it; 1 without a rotor radius)."""
    if rotor_radius_m <= 0:
        return 1.0
    z = max(z_m, rotor_radius_m / 2)
    return 1.0 / (1.0 - (rotor_radius_m / (4 * z)) ** 2)


@dataclass
class WindField:
    """The air at the vehicle, stepped with the simulation: mean + turbulence + gusts [m/s, world]."""

    spec: WindSpec
    rng: np.random.Generator
    ground_z_m: float = 0.0
    # the top of something under the vehicle above the ground (a car's roof): p (3,) -> height [m]
    # or None; the ground effect and the turbulence's height are over it
    surface: Callable[[Array], float | None] | None = None
    drag_scale: float = 1.0  # this plant's drag over the nominal (the seeded mismatch)
    _axes: list[DrydenAxis] = field(default_factory=list)
    _t_next: float = 0.0
    _turb: Array = field(default_factory=lambda: np.zeros(3))
    last_air: Array = field(default_factory=lambda: np.zeros(3))  # the air at the vehicle, last step [m/s, world]

    def __post_init__(self) -> None:
        self._axes = [DrydenAxis(True, self.rng), DrydenAxis(False, self.rng), DrydenAxis(False, self.rng)]
        self.drag_scale = 1.0 + self.spec.drag_mismatch * float(self.rng.uniform(-1, 1))

    def height_over_surface(self, p_world: Array) -> float:
        """The vehicle's height over what is under it: the ground, or ``surface`` where it has one."""
        z = self.ground_z_m
        if self.surface is not None:
            top = self.surface(p_world)
            if top is not None and top > z:
                z = float(top)
        return float(p_world[2] - z)

    @property
    def mean(self) -> Array:
        return self.spec.mean_speed_m_s * _unit(self.spec.direction_deg)

    def air_velocity(self, t: float, p_world: Array, v_world: Array) -> Array:
        """The air's velocity at the vehicle at ``t`` (turbulence advanced at ``update_hz``)."""
        sp = self.spec
        if sp.sigma_m_s > 0 and t >= self._t_next:
            dt = 1.0 / sp.update_hz
            self._t_next = t + dt
            L_uv, L_w, s_uv, s_w = dryden_low_altitude(self.height_over_surface(p_world), sp.sigma_m_s)
            V = max(float(np.linalg.norm((self.mean - v_world)[:2])), 1.0)
            u, v, w = (ax.step(dt, V, L, s) for ax, L, s in zip(self._axes, (L_uv, L_uv, L_w), (s_uv, s_uv, s_w)))
            x_dir = _unit(sp.direction_deg) if sp.mean_speed_m_s > 0 else np.array([1.0, 0.0, 0.0])
            y_dir = np.array([-x_dir[1], x_dir[0], 0.0])
            self._turb = u * x_dir + v * y_dir + np.array([0.0, 0.0, w])
        out = self.mean + self._turb
        for g in sp.gusts:
            out = out + gust_1cos(t, g)
        return out

    def acceleration(self, t: float, p_world: Array, v_world: Array, a_world: Array) -> tuple[Array, Array]:
        """(the disturbance acceleration [m/s^2, world] on the vehicle, the air velocity): rotor
        drag on the airspeed and the ground effect's extra thrust (on the thrust the vehicle makes,
        g + a_z)."""
        sp = self.spec
        air = self.last_air = self.air_velocity(t, p_world, v_world)
        rel = np.asarray(v_world, float) - air
        d = -self.drag_scale * np.array([sp.rotor_drag_xy, sp.rotor_drag_xy, sp.rotor_drag_z]) * rel
        ge = ground_effect_ratio(self.height_over_surface(p_world), sp.rotor_radius_m) - 1.0
        d[2] += ge * max(G + float(a_world[2]), 0.0)
        return d, air


def parse_wind(t) -> WindSpec:  # noqa: ANN001 - a uavtrack.config.Table
    """The scenario's ``[wind]`` block (``t``: its :class:`uavtrack.config.Table`)."""
    t.check_unknown({"mean_speed_m_s", "direction_deg", "sigma_m_s", "gusts", "rotor_drag_xy", "rotor_drag_z",
                     "rotor_radius_m", "drag_mismatch"})
    gusts = []
    for g in t.tables("gusts"):
        g.check_unknown({"t0_s", "duration_s", "amplitude_m_s", "direction_deg", "vertical_m_s"})
        gusts.append(Gust(g.number("t0_s", min=0.0), g.number("duration_s", min=0.05, max=60.0),
                          g.number("amplitude_m_s", min=0.0, max=30.0),
                          g.number("direction_deg", 0.0, min=-360.0, max=360.0),
                          g.number("vertical_m_s", 0.0, min=-10.0, max=10.0)))
    return WindSpec(mean_speed_m_s=t.number("mean_speed_m_s", 0.0, min=0.0, max=20.0),
                    direction_deg=t.number("direction_deg", 0.0, min=-360.0, max=360.0),
                    sigma_m_s=t.number("sigma_m_s", 0.0, min=0.0, max=5.0), gusts=tuple(gusts),
                    rotor_drag_xy=t.number("rotor_drag_xy", 0.35, min=0.0, max=5.0),
                    rotor_drag_z=t.number("rotor_drag_z", 0.10, min=0.0, max=5.0),
                    rotor_radius_m=t.number("rotor_radius_m", 0.12, min=0.0, max=1.0),
                    drag_mismatch=t.number("drag_mismatch", 0.2, min=0.0, max=0.9))
