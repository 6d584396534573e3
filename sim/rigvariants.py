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
