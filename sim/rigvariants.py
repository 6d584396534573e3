"""Variants of a rig file for experiments: the same rig with other camera clock keys (rigs/README.md).

The rig's text is what a recording embeds and the pipeline reads, so a variant is made by editing
the text, key by key, and parsing it again (the parse validates every value)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from uavtrack.rig import DEFAULT_RIG, Rig, rig_from_text

CLOCK_KEYS = ("time_offset_s", "time_jitter_s", "stamp_noise_s", "stamp_error_s", "drop_rate", "rate_hz",
              "readout_s")


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    raise TypeError(f"cannot write {v!r} as a rig value")


def set_camera_keys(text: str, keys: dict[str, object], onboard: dict[str, object] | None = None) -> str:
    """The rig TOML ``text`` with every key of ``keys`` set in each ``[[cameras]]`` table (one
    value for all, or a list with one per camera, in their order) and every key of ``onboard`` in
    the ``[onboard]`` table; a key already there is replaced on its line, a new one goes after the
    table's header. Only those tables are touched (comments and layout elsewhere stay)."""
    lines = text.splitlines(keepends=True)
    heads = [i for i, ln in enumerate(lines) if re.match(r"\s*\[", ln)]
    n_cams = sum(1 for i in heads if lines[i].strip() == "[[cameras]]")
    for k, v in keys.items():
        if isinstance(v, list) and len(v) != n_cams:
            raise ValueError(f"{k}: {len(v)} values for {n_cams} cameras")
    if not n_cams and keys:
        raise ValueError("the rig has no [[cameras]]")
    out: list[str] = []
    cam = -1
    bounds = [*heads, len(lines)]
    out += lines[: bounds[0]]
    for a, b in zip(bounds, bounds[1:]):
        head = lines[a].strip()
        sec = lines[a:b]
        if head == "[[cameras]]":
            cam += 1
            mine = {k: (v[cam] if isinstance(v, list) else v) for k, v in keys.items()}
        elif head == "[onboard]":
            mine = dict(onboard or {})
        else:
            mine = {}
        for k, v in mine.items():
            line = f"{k} = {_toml_value(v)}\n"
            for j in range(1, len(sec)):
                if re.match(rf"\s*{re.escape(k)}\s*=", sec[j]):
                    sec[j] = line
                    break
            else:
                sec.insert(1, line)
        out += sec
    return "".join(out)


def with_clocks(offsets_s: list[float], base: str | Path = DEFAULT_RIG, **keys: float | list[float]) -> Rig:
    """The rig at ``base`` with the external cameras' ``time_offset_s`` set to ``offsets_s`` (in
    their order) and every other clock key in ``keys`` set on each of them: one value for all, or
    a list with one per camera (in their order)."""
    bad = set(keys) - set(CLOCK_KEYS)
    if bad:
        raise ValueError(f"not clock keys: {', '.join(sorted(bad))}")
    text = Path(base).read_text()
    n = text.count("[[cameras]]")
    if len(offsets_s) > n:
        raise ValueError(f"{len(offsets_s)} offsets for {n} cameras")
    offs = [float(o) for o in offsets_s] + [0.0] * (n - len(offsets_s))
    for k, v in keys.items():
        if isinstance(v, list):
            if len(v) != len(offsets_s):
                raise ValueError(f"{k}: {len(v)} values for {len(offsets_s)} cameras")
            keys[k] = [float(x) for x in v] + [0.0] * (n - len(v))
        else:
            keys[k] = float(v)
    return rig_from_text(set_camera_keys(text, {"time_offset_s": offs, **keys}), f"{base} (clock variant)")


def with_extrinsic_error(base: str | Path, mm: float, deg: float, seed: int, focal_pct: float = 0.0,
                         dist_pct: float = 0.0) -> str:
    """The TOML text of the rig file at ``base`` with each external camera moved by ``mm`` and
    turned by ``deg`` about random directions (seeded), its focal lengths scaled by
    1 +- ``focal_pct`` % and each distortion coefficient by 1 +- ``dist_pct`` % (signs seeded
    per coefficient): a start rig for ``uavtrack calibrate``."""
    import tomllib

    import numpy as np
    from scipy.spatial.transform import Rotation

    from uavtrack.config import dump_toml

    d = tomllib.loads(Path(base).read_text())
    rng = np.random.default_rng([seed, 0x57A7])
    for c in d["cameras"]:
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        c["rotation"] = (Rotation.from_rotvec(np.radians(deg) * ax).as_matrix() @ np.array(c["rotation"])).tolist()
        dp = rng.normal(size=3)
        c["position"] = (np.array(c["position"]) + mm * 1e-3 * dp / np.linalg.norm(dp)).tolist()
        if focal_pct:
            s = 1 + focal_pct / 100 * rng.choice([-1, 1])
            c["fx"], c["fy"] = c["fx"] * s, c["fy"] * s
        if dist_pct and "distortion" in c:
            k = np.array(c["distortion"], float)
            c["distortion"] = (k * (1 + dist_pct / 100 * rng.choice([-1, 1], len(k)))).tolist()
    return dump_toml(d, f"{Path(base).name} with extrinsic errors: {mm} mm, {deg} deg, focal {focal_pct} %"
                        + (f", distortion {dist_pct} %" if dist_pct else ""))
