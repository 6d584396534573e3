"""A car carrying the landing board: its path, its pose, the surface it offers a landing vehicle,
and the board's texture for the onboard camera.

The path (scenario ``[car]``, docs/scenarios.md) is a start pose and legs driven in order, each
``[duration_s, speed_m_s, curvature_1_m]``: the speed ramps towards the leg's speed at no more
than ``accel_max`` (so a leg of speed 0 is a stop), the path curvature is the leg's (0: straight;
1 / radius, positive turning left). The car is a unicycle (x, y, heading) integrated at 1 kHz
with its speed and yaw rate = speed x curvature, so the heading is always tangent to the path.
Frames: ``car`` at the ground under its centre, x forward, y left, z up; ``pad`` at the board's
centre on the roof, ``T_car_pad`` = translation (0, 0, carrier height) (uavtrack/core/target.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.core.target import TargetSpec, layout
from uavtrack.frames import make_T, rot_z

Array = NDArray[np.float64]
DT_S = 1e-3


@dataclass(frozen=True)
class CarSpec:
    start: tuple[float, float, float]  # x, y [m, world], heading [deg]
    legs: tuple[tuple[float, float, float], ...]  # (duration_s, speed_m_s, curvature_1_m)
    accel_max: float = 1.5  # [m/s^2]
    start_speed: float = 0.0  # [m/s]


class CarPath:
    """The car's state at any time (held at the end of its legs; before 0 at the start)."""

    def __init__(self, spec: CarSpec, height: float):
        self.spec = spec
        self.height = height
        T = sum(leg[0] for leg in spec.legs)
        n = int(np.ceil(T / DT_S)) + 2
        xs = np.zeros((n, 5))  # x, y, heading, speed, yaw rate
        x, y, h = spec.start[0], spec.start[1], np.radians(spec.start[2])
        v = spec.start_speed
        k = 0
        t_end = np.cumsum([leg[0] for leg in spec.legs])
        for i in range(n):
            t = i * DT_S
            while k < len(spec.legs) - 1 and t >= t_end[k]:
                k += 1
            _, v_goal, kappa = spec.legs[k]
            xs[i] = (x, y, h, v, v * kappa)
            dv = np.clip(v_goal - v, -spec.accel_max * DT_S, spec.accel_max * DT_S)
            v_mid = v + dv / 2
            h_mid = h + v_mid * kappa * DT_S / 2
            x += v_mid * np.cos(h_mid) * DT_S
            y += v_mid * np.sin(h_mid) * DT_S
            h += v_mid * kappa * DT_S
            v += dv
        self.states = xs
        self.duration = T

    def state(self, t_s: float) -> tuple[Array, float, Array, float]:
        """(position (3,) of the car frame, heading [rad], velocity (3,) [m/s], yaw rate [rad/s]) at ``t_s``."""
        i = float(np.clip(t_s / DT_S, 0.0, len(self.states) - 1.0))
        i0 = int(np.floor(i))
        i1 = min(i0 + 1, len(self.states) - 1)
        f = i - i0
        a, b = self.states[i0], self.states[i1]
        x, y = a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f
        h = a[2] + (b[2] - a[2]) * f
        v = a[3] + (b[3] - a[3]) * f
        w = a[4] + (b[4] - a[4]) * f
        if t_s > self.duration:
            v, w = 0.0, 0.0
        return np.array([x, y, 0.0]), float(h), np.array([v * np.cos(h), v * np.sin(h), 0.0]), float(w)

    def T_world_pad(self, t_s: float) -> Array:
        p, h, _, _ = self.state(t_s)
        return make_T(rot_z(h), p + np.array([0.0, 0.0, self.height]))

    def surface(self, t_s: float, p_world: Array, target: TargetSpec) -> tuple[float, Array, str] | None:
        """What of the car is under ``p_world``: (its height [m], its velocity (3,) there [m/s],
        "roof" | "body"), or None off the car. The car is two boxes (:func:`car_boxes`)."""
        p, h, v, w = self.state(t_s)
        d = np.asarray(p_world, float)[:2] - p[:2]
        c, s = np.cos(h), np.sin(h)
        x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        vel = v + np.array([-w * d[1], w * d[0], 0.0])  # v + w x r
        for (lo, hi), part in zip(car_boxes(target), ("roof", "body")):
            if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]:
                return float(hi[2] + target.carrier[2]), vel, part
        return None


def car_boxes(target: TargetSpec) -> list[tuple[Array, Array]]:
    """The car as two boxes (lo (3,), hi (3,)) in the pad frame, the cabin (whose roof carries the
    board, its top at pad z = 0) first, then the body (bonnet and boot, 0.3 of the height lower)."""
    L, W, H = target.carrier
    cab_l, cab_w = max(0.45 * L, target.size + 0.2), max(0.72 * W, target.size + 0.1)
    cabin = (np.array([-cab_l / 2, -cab_w / 2, -0.3 * H]), np.array([cab_l / 2, cab_w / 2, 0.0]))
    body = (np.array([-L / 2, -W / 2, -H]), np.array([L / 2, W / 2, -0.3 * H]))
    return [cabin, body]


def parse_car(t) -> CarSpec:  # noqa: ANN001 - a uavtrack.config.Table
    t.check_unknown({"start", "legs", "accel_max", "start_speed"})
    start = t.array("start", (3,))
    try:
        legs = np.asarray(t.raw("legs"), float)
    except (TypeError, ValueError):
        raise t.fail("legs", "must be an array of [duration_s, speed_m_s, curvature_1_m] rows") from None
    if legs.ndim != 2 or legs.shape[1] != 3 or len(legs) < 1:
        raise t.fail("legs", f"must be >= 1 rows of [duration_s, speed_m_s, curvature_1_m], got shape {legs.shape}")
    if not np.all(np.isfinite(legs)) or np.any(legs[:, 0] <= 0) or np.any(legs[:, 1] < 0) or np.any(legs[:, 1] > 15):
        raise t.fail("legs", "durations must be > 0 and speeds in 0..15 m/s")
    if np.any(np.abs(legs[:, 2]) > 1.0):
        raise t.fail("legs", "curvature must be within +-1 /m (a turning radius of at least 1 m)")
    return CarSpec((float(start[0]), float(start[1]), float(start[2])), tuple(tuple(map(float, r)) for r in legs),
                   t.number("accel_max", 1.5, positive=True, max=10.0), t.number("start_speed", 0.0, min=0.0, max=15.0))


def board_texture(spec: TargetSpec, metres_per_px: float = 0.0005, margin_m: float = 0.02) -> tuple[NDArray[np.uint8], float]:
    """The board as printed (grey, white background and quiet zones, black markers), its pixel
    (row j, column i) centred at pad ``x = -S/2 + (i + 0.5) s``, ``y = S/2 - (j + 0.5) s``, S the
    board's side plus twice ``margin_m``; returns (image, S)."""
    import cv2.aruco as aruco

    d = aruco.getPredefinedDictionary(getattr(aruco, spec.dictionary))
    S = spec.size + 2 * margin_m
    n = int(round(S / metres_per_px))
    img = np.full((n, n), 235, np.uint8)
    ids, corners = layout(spec)
    bits = d.markerSize + 2
    for mid, c in zip(ids, corners):
        side = c[1, 0] - c[0, 0]
        px = int(round(side / metres_per_px))
        m = aruco.generateImageMarker(d, int(mid), bits, borderBits=1)
        m = cv2.resize(m, (px, px), interpolation=cv2.INTER_NEAREST)
        m = np.where(m > 127, 235, 20).astype(np.uint8)
        i0 = int(round((c[0, 0] + S / 2) / metres_per_px + (side / metres_per_px - px) / 2))
        j0 = int(round((S / 2 - c[0, 1]) / metres_per_px + (side / metres_per_px - px) / 2))
        img[j0:j0 + px, i0:i0 + px] = m
    return img, S
