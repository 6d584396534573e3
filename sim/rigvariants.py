"""Variants of a rig file for experiments: the same rig with other camera clock keys (rigs/README.md).

The rig's text is what a recording embeds and the pipeline reads, so a variant is made by editing
the text, key by key, and parsing it again (the parse validates every value)."""

from __future__ import annotations

import re
from pathlib import Path

from uavtrack.rig import DEFAULT_RIG, Rig, rig_from_text

CLOCK_KEYS = ("time_offset_s", "time_jitter_s", "stamp_noise_s", "stamp_error_s", "drop_rate", "rate_hz",
              "readout_s")


def with_clocks(offsets_s: list[float], base: str | Path = DEFAULT_RIG, **keys: float | list[float]) -> Rig:
    """The rig at ``base`` with the external cameras' ``time_offset_s`` set to ``offsets_s`` (in
    their order) and every other clock key in ``keys`` set on each of them: one value for all, or
    a list with one per camera (in their order)."""
    bad = set(keys) - set(CLOCK_KEYS)
    if bad:
        raise ValueError(f"not clock keys: {', '.join(sorted(bad))}")
    parts = Path(base).read_text().split("[[cameras]]")
    if len(offsets_s) > len(parts) - 1:
        raise ValueError(f"{len(offsets_s)} offsets for {len(parts) - 1} cameras")
    for k, v in keys.items():
        if isinstance(v, list) and len(v) != len(offsets_s):
            raise ValueError(f"{k}: {len(v)} values for {len(offsets_s)} cameras")
    for i, off in enumerate(offsets_s):
        block = parts[i + 1]
        mine = {k: (v[i] if isinstance(v, list) else v) for k, v in keys.items()}
        for k, v in {"time_offset_s": off, **mine}.items():
            line = f"{k} = {float(v)!r}"
            block, n = re.subn(rf"(?m)^{k}\s*=.*$", line, block, count=1)
            if not n:  # the key after the block's first line (its name)
                head, _, rest = block.partition("\n")
                block = f"{head}\n{line}\n{rest}"
        parts[i + 1] = block
    return rig_from_text("[[cameras]]".join(parts), f"{base} (clock variant)")


def with_extrinsic_error(base: str | Path, mm: float, deg: float, seed: int, focal_pct: float = 0.0) -> str:
    """The TOML text of the rig file at ``base`` with each external camera moved by ``mm`` and
    turned by ``deg`` about random directions (seeded), and its focal lengths scaled by
    1 +- ``focal_pct`` %: a start rig for ``uavtrack calibrate``."""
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
    return dump_toml(d, f"{Path(base).name} with extrinsic errors: {mm} mm, {deg} deg, focal {focal_pct} %")
