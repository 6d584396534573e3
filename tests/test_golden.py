"""The golden pair: replaying logs/golden/hover_short.mcap reproduces its expected report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uavtrack.replay import ReplayOptions, replay
from uavtrack.report import compute, load_run

GOLDEN = Path(__file__).resolve().parent.parent / "logs" / "golden"


def _numbers(d, prefix=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{prefix}.{k}")
    elif d is None:  # the JSON writes NaN (e.g. an RPE over a path too short) as null
        yield prefix, float("nan")
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        yield prefix, float(d)


def test_golden_log_reproduces_its_report(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    replay(GOLDEN / "hover_short.mcap", out, ReplayOptions(progress=False))
    got = compute(load_run(out))
    want = json.loads((GOLDEN / "hover_short.report.json").read_text())
    g, w = dict(_numbers(got["sources"])), dict(_numbers(want["sources"]))
    assert g.keys() == w.keys()
    assert len(w) > 100
    for k, v in w.items():
        assert g[k] == pytest.approx(v, rel=1e-6, abs=1e-12, nan_ok=True), k
    assert got["landing"] == want["landing"]
