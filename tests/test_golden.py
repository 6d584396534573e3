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


def test_a_rig_with_its_cameras_in_another_order_and_one_more_gives_the_same_run(tmp_path: Path) -> None:
    """``--rig`` with the golden log's cameras in another order plus a camera the log has no
    images from (reported missing) gives the golden report's rig and fused figures."""
    import tomllib

    from uavtrack.config import dump_toml
    from uavtrack.logformat import load_rig_from_log
    from uavtrack.logformat import topics as tp

    rig_text = load_rig_from_log(GOLDEN / "hover_short.mcap").text
    d = tomllib.loads(rig_text)
    by = {c["name"]: c for c in d["cameras"]}
    extra = dict(by["ext1"], name="ext4")
    d["cameras"] = [by["ext3"], extra, by["ext1"], by["ext2"]]
    rig = tmp_path / "reordered.toml"
    rig.write_text(dump_toml(d, "the golden log's rig, cameras reordered, one added"))
    out = tmp_path / "run.mcap"
    res = replay(GOLDEN / "hover_short.mcap", out, ReplayOptions(progress=False, rig=str(rig)))
    assert res.missing == [tp.cam_image("ext4")], res.missing  # reported, the rest runs
    got = compute(load_run(out))["sources"]
    want = json.loads((GOLDEN / "hover_short.report.json").read_text())["sources"]
    # the rig's figures to the digit; the fused ones within 1e-3: with a camera that never sends, a
    # frame set closes on the next frame instead of its last image, and the fusion has by then more
    # often the IMU sample after the pose (the mean over an interval split by a pose needs it,
    # contract.ImuBuffer; fused RMSE 0.470052 against 0.470024 mm; the order alone changes nothing)
    for src, rel in (("rig", 1e-6), ("fused", 1e-3)):
        for k in ("n", "pos_rmse_m", "yaw_rmse_deg", "nees_pos"):
            assert got[src]["phases"]["all"][k] == pytest.approx(want[src]["phases"]["all"][k], rel=rel), (src, k)
