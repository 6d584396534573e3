"""The static world: a textured ground plane with the landing pad, and each external camera's
cluttered background. Everything is generated from the seed, so a seed is a world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.rig import Rig

U8 = NDArray[np.uint8]


@dataclass
class GroundTexture:
    """A periodic grey texture of the ground plane z = 0 (world), with a mip pyramid.

    Level 0 pixel (row j, column i) has its centre at world
    ``x = -L/2 + (i + 0.5) s``, ``y = -L/2 + (j + 0.5) s`` (s = ``metres_per_px``, L = ``size_m``);
    level l has pixels 2^l times larger. The texture repeats with period L.
    """

    levels: list[U8]
    size_m: float
    detail: list[U8] = field(default_factory=list)  # fine-grain tile pyramid (level 0: 0.1 mm pixels)
    detail_size_m: float = 0.1024  # period of the detail tile

    @property
    def metres_per_px(self) -> float:
        return self.size_m / self.levels[0].shape[1]


def make_ground(rng: np.random.Generator, rig: Rig, size_px: int = 8192, size_m: float = 8.0) -> GroundTexture:
    """Multi-scale ground texture: 1/f value noise over 13 octaves, tiles, stones and scuffs,
    and the landing pad (white square, black border, black H) at the rig's pad position."""
    # 1/f-like value noise: a pyrUp cascade adding white noise at every octave (amplitude ~ 2^(-0.6 k)).
    # The finest octave is added in uint8 from a tiled noise block (cheap at 8192^2).
    n_oct = int(np.log2(size_px))
    acc = rng.standard_normal((4, 4), dtype=np.float32) * 40.0
    for k in range(3, n_oct):
        acc = cv2.pyrUp(acc)
        noise = rng.standard_normal(acc.shape, dtype=np.float32)
        noise *= (2.0 ** (-(k - 2) * 0.6)) * 40.0
        acc += noise
        del noise
    acc += 128
    np.clip(acc, 0, 255, out=acc)
    img = cv2.resize(acc.astype(np.uint8), (size_px, size_px), interpolation=cv2.INTER_LINEAR)
    del acc
    amp = (2.0 ** (-(n_oct - 2) * 0.6)) * 40.0
    tile = rng.normal(0, amp, size=(size_px // 4, size_px // 4)).round()
    pos = np.tile(np.clip(tile, 0, 255).astype(np.uint8), (4, 4))
    cv2.add(img, pos, dst=img)
    pos[:] = np.tile(np.roll(np.clip(-tile, 0, 255).astype(np.uint8), (size_px // 8 + 3, size_px // 8 + 5), (0, 1)), (4, 4))
    cv2.subtract(img, pos, dst=img)
    del pos, tile
    s = size_px / size_m  # px per metre
    # paving joints every 0.5 m, faint
    for x in np.arange(0, size_m, 0.5):
        c = int(x * s)
        cv2.line(img, (c, 0), (c, size_px - 1), 70, max(1, int(0.004 * s)))
        cv2.line(img, (0, c), (size_px - 1, c), 70, max(1, int(0.004 * s)))
    # stones and scuffs at several scales: corners for the feature tracker
    for radius_m, count in ((0.05, 400), (0.02, 3000), (0.008, 20000)):
        pts = rng.integers(0, size_px, size=(count, 2))
        vals = rng.integers(20, 236, size=count)
        rad = np.maximum(1, (rng.uniform(0.4, 1.0, count) * radius_m * s)).astype(int)
        kinds = rng.integers(0, 3, size=count)
        for (x, y), v, r, kd in zip(pts, vals, rad, kinds):
            if kd == 0:
                cv2.circle(img, (int(x), int(y)), int(r), int(v), -1, cv2.LINE_AA)
            elif kd == 1:
                cv2.rectangle(img, (int(x), int(y)), (int(x + r), int(y + r * 0.7)), int(v), -1)
            else:
                cv2.line(img, (int(x), int(y)), (int(x + 2 * r), int(y + r)), int(v), max(1, int(r // 3)), cv2.LINE_AA)
    # the landing pad
    half = size_m / 2
    cx = (rig.pad_position[0] + half) * s
    cy = (rig.pad_position[1] + half) * s
    a = rig.pad_size / 2 * s
    # white with the ground texture showing through at reduced contrast (a printed, worn pad)
    ys, xs = slice(int(cy - a), int(cy + a)), slice(int(cx - a), int(cx + a))
    img[ys, xs] = cv2.addWeighted(img[ys, xs], 0.35, np.full_like(img[ys, xs], 235), 0.65, 0)
    cv2.rectangle(img, (int(cx - a), int(cy - a)), (int(cx + a), int(cy + a)), 25, int(0.04 * s))
    hw, hh, bar = 0.16 * s, 0.2 * s, 0.05 * s
    cv2.rectangle(img, (int(cx - hw), int(cy - hh)), (int(cx - hw + bar), int(cy + hh)), 25, -1)
    cv2.rectangle(img, (int(cx + hw - bar), int(cy - hh)), (int(cx + hw), int(cy + hh)), 25, -1)
    cv2.rectangle(img, (int(cx - hw), int(cy - bar / 2)), (int(cx + hw), int(cy + bar / 2)), 25, -1)
    if rig.ground_illumination > 0:  # sun and shade: a slow field over 0.5-4 m, times (1 + a f), f in [-1, 1]
        irng = np.random.default_rng(rng.integers(2**63))
        f = np.zeros((4, 4), np.float32)
        for _ in range(5):  # 4 -> 128 samples over size_m: ~6 cm, blurred to ~0.5 m
            f = cv2.pyrUp(f) + irng.standard_normal((f.shape[0] * 2, f.shape[1] * 2)).astype(np.float32)
        f = np.tile(f, (3, 3))  # blurred periodically, as the texture repeats
        n = f.shape[0] // 3
        f = cv2.GaussianBlur(f, (0, 0), 4.0)[n:2 * n, n:2 * n]
        f /= max(float(np.abs(f).max()), 1e-6)
        big = cv2.resize(1.0 + rig.ground_illumination * f, (size_px, size_px), interpolation=cv2.INTER_LINEAR)
        for r0 in range(0, size_px, 1024):
            img[r0:r0 + 1024] = np.clip(img[r0:r0 + 1024] * big[r0:r0 + 1024], 0, 255).astype(np.uint8)
        del big
    levels = [img]
    while levels[-1].shape[0] > 512:
        levels.append(cv2.pyrDown(levels[-1]))
    return GroundTexture(levels=levels, size_m=size_m, detail=make_detail(rng))


def make_detail(rng: np.random.Generator, size_px: int = 1024) -> list[U8]:
    """Fine grain of the ground surface (0.3-3 mm structure on 0.1 mm pixels), a periodic tile with
    its pyramid; blended in where the camera is low enough to resolve below the base texture's
    1 mm pixels (real ground has detail at every scale; a magnified base texture would not)."""
    acc = rng.standard_normal((16, 16), dtype=np.float32) * 10.0
    k = 4
    while acc.shape[0] < size_px:
        acc = cv2.pyrUp(acc)
        k += 1
        acc += rng.standard_normal(acc.shape, dtype=np.float32) * (40.0 if k in (7, 8, 9) else 12.0)
    img = np.clip(128 + acc * 1.2, 0, 255).astype(np.uint8)
    pyr = [img]
    while pyr[-1].shape[0] > 64:
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def make_background(rng: np.random.Generator, width: int, height: int, distractors: list[tuple[int, int, int]],
                    distractor_count: int = 0) -> U8:
    """A cluttered, low-saturation BGR background for an external camera (walls, floor, clutter),
    with ``distractor_count`` marker-coloured blobs (colours from ``distractors``, BGR)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 90 + 60 * (yy / height) + 15 * np.sin(xx / width * 3 + rng.uniform(0, 6))
    img = np.repeat(base[:, :, None], 3, axis=2)
    img += rng.uniform(-8, 8, size=3).astype(np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(60):
        g = int(rng.integers(30, 220))
        tint = rng.integers(-12, 13, size=3)
        col = tuple(int(np.clip(g + t, 0, 255)) for t in tint)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        w, h = int(rng.integers(8, 160)), int(rng.integers(8, 120))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + w, y + h), col, -1)
        elif kind == 1:
            cv2.ellipse(img, (x, y), (w // 2, h // 2), float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        else:
            cv2.line(img, (x, y), (x + w, y + h), col, int(rng.integers(1, 6)), cv2.LINE_AA)
    noise = rng.normal(0, 3, size=(height, width, 1)).astype(np.float32)
    img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0.7)
    for i in range(distractor_count):
        col = distractors[i % len(distractors)]
        x, y = int(rng.integers(20, width - 20)), int(rng.integers(20, height - 20))
        r = int(rng.integers(2, 9))
        if i % 3 == 2:  # some are elongated (cables, tape), not round
            cv2.ellipse(img, (x, y), (3 * r, max(1, r // 2)), float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        else:
            cv2.circle(img, (x, y), r, col, -1, cv2.LINE_AA)
    return img
