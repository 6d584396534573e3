"""Cameras that are not synchronised: known offsets, exposure jitter, stamp noise, dropped frames
(the simulator's clock keys, rigs/README.md). The frame sets form per exposure and each camera's
observations are moved to the set's time with the motion model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.evaluate import track_against_truth
from sim.record import camera_clock, record
from sim.rigvariants import with_clocks
from sim.scenarios import load_scenario
from uavtrack.rig import DEFAULT_RIG
from uavtrack.adapters.mcaplog import read_messages
from uavtrack.logformat import topics as tp
from uavtrack.replay import ReplayOptions, replay

CLOCK = {"time_jitter_s": 0.001, "stamp_noise_s": 0.0002, "drop_rate": 0.01}


def rig_with(offsets_ms: list[float], clock: dict | None = None):
    """The default rig with these external camera offsets (and clock keys)."""
    return with_clocks([o / 1000.0 for o in offsets_ms], **(clock or {}))


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    sc = load_scenario("cruise", duration=4.0)
    out = {}
    for name, rig in (("sync", rig_with([0, 0, 0])), ("async", rig_with([0, 5, 11], CLOCK))):
        out[name] = tmp_path_factory.mktemp("clocks") / f"{name}.mcap"
        record(sc, rig, 1, out[name], progress=False)
    return out


def track(log: Path, use_stamps: bool = True) -> tuple[float, float]:
    """(position RMSE [m] against the truth at each set's time, multi-view share)."""
    r = track_against_truth(log, use_stamps)
    return r["pos_rmse_m"], r["multi_view_pct"] / 100.0


def test_the_clock_keys_shape_the_stamps() -> None:
    rig = rig_with([0, 5, 11], CLOCK)
    t, stamp = camera_clock(rig.cameras[2], 60.0, np.random.default_rng(0))
    nominal = np.round(np.arange(len(t) + 30) * 1e9 / 30 + 11e6)
    assert 0.97 * 1801 < len(t) < 0.995 * 1801  # ~1 % dropped
    k = np.searchsorted(nominal, t - 1.5e6)
    assert np.all(np.abs(t - nominal[k]) <= 1.0e6 + 1)  # +-1 ms jitter, reported in the stamp
    assert 0.1e6 < np.std(stamp - t) < 0.3e6  # 0.2 ms stamp noise, not
    t0, s0 = camera_clock(rig_with([0, 0, 0]).cameras[0], 1.0, np.random.default_rng(0))
    assert np.array_equal(t0, s0)  # every key at 0: the nominal times, as before


def test_unsynchronised_cameras_stay_multi_view_and_accurate(logs: dict[str, Path]) -> None:
    """Offsets 0 / 5 / 11 ms, +-1 ms jitter, 0.2 ms stamp noise, 1 % dropped frames: the multi-view
    share stays >= 95 % and the RMSE within 1.3x the synchronised rig's; without the motion model
    the same sets are several times worse."""
    rmse_sync, multi_sync = track(logs["sync"])
    rmse_async, multi_async = track(logs["async"])
    rmse_raw, _ = track(logs["async"], use_stamps=False)
    assert multi_sync > 0.99 and multi_async >= 0.95
    assert rmse_async <= 1.3 * rmse_sync, (rmse_async, rmse_sync)
    assert rmse_raw > 1.8 * rmse_async, (rmse_raw, rmse_async)
    stamps = {m.log_time_ns for m in read_messages(logs["async"], {tp.cam_image("ext3")})}
    assert len(stamps) < 121 and any(s % 1_000_000 for s in stamps)  # dropped frames, stamps off the grid


def test_the_replay_workers_group_and_compensate_as_one_process(logs: dict[str, Path], tmp_path: Path) -> None:
    outs = {}
    for w in (False, True):
        out = tmp_path / f"w{int(w)}.mcap"
        r = replay(logs["async"], out, ReplayOptions(progress=False, workers=w))
        outs[w] = [(m.log_time_ns, m.data) for m in read_messages(out, {tp.estimate_pose("rig")})]
        assert r.frame_sets > 100
    assert outs[True] == outs[False] and len(outs[True]) > 100


def test_receive_latency_in_log_time_costs_nothing(cruise_log: Path, tmp_path: Path) -> None:
    """A recorder that logs on receipt: every image's log time 5-30 ms after its stamp (jittered),
    the IMU's 1-3 ms, the file in receive order. The pipeline takes each message's time from its own
    stamp and reads in stamp order: the rig's estimates are the clean log's, the fused ones as good."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments, read_metadata
    from uavtrack.logformat import message_stamp
    from uavtrack.report import compute, load_run

    rng = np.random.default_rng(7)
    late = tmp_path / "late.mcap"
    msgs = []
    for m in read_messages(cruise_log):
        t = message_stamp(m)
        if tp.camera_of_image_topic(m.topic) is not None:
            t += int(rng.uniform(5e6, 30e6))
        elif m.topic == tp.IMU:
            t += int(rng.uniform(1e6, 3e6))
        msgs.append((t, len(msgs), m))
    w = McapLogWriter(late)
    for name, d in read_attachments(cruise_log).items():
        w.attach(name, d, "application/toml")
    w.metadata(tp.META, read_metadata(cruise_log)[tp.META])
    for t, _, m in sorted(msgs):
        w.write_copy(type(m)(m.topic, m.schema_name, m.encoding, t, m.data, m.schema_encoding, m.schema_data))
    w.close()
    got = {}
    for name, log in (("clean", cruise_log), ("late", late)):
        out = tmp_path / f"{name}_run.mcap"
        replay(log, out, ReplayOptions(progress=False))
        got[name] = ([(m.log_time_ns, m.data) for m in read_messages(out, {tp.estimate_pose("rig")})],
                     compute(load_run(out))["sources"]["fused"]["phases"]["all"]["pos_rmse_m"])
    assert got["late"][0] == got["clean"][0] and len(got["clean"][0]) > 100
    assert got["late"][1] <= 1.02 * got["clean"][1], (got["late"][1], got["clean"][1])


def test_unsynchronised_cameras_nobody_declared_are_named(logs: dict[str, Path], tmp_path: Path) -> None:
    """The same unsynchronised log with a rig file that says the cameras are synchronised: the replay
    says so, with the offsets it sees, instead of quietly tracking one camera at a time."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments, read_metadata

    undeclared = tmp_path / "undeclared.mcap"
    w = McapLogWriter(undeclared)
    for name, d in read_attachments(logs["async"]).items():
        w.attach(name, Path(DEFAULT_RIG).read_bytes() if name == "rig.toml" else d, "application/toml")
    for m in read_messages(logs["async"]):
        w.write_copy(m)
    w.close()
    out = tmp_path / "u_run.mcap"
    r = replay(undeclared, out, ReplayOptions(progress=False))
    assert r.clocks["multi_view_pct"] < 50
    offs = r.clocks["offsets_seen_ms"]
    assert abs(offs["ext2"] - offs["ext1"] - 5.0) < 1.0 and abs(offs["ext3"] - offs["ext1"] - 11.0) < 1.0
    warn = " ".join(r.warnings())
    assert "cameras not synchronised?" in warn and "ext3 1" in warn and "time_offset_s" in warn
    assert "cameras not synchronised?" in read_metadata(out)[tp.META_REPLAY]["warnings"]
    # the declared log: no warning, nearly every pose multi-view
    r2 = replay(logs["async"], tmp_path / "d_run.mcap", ReplayOptions(progress=False))
    assert r2.clocks["multi_view_pct"] > 95 and not r2.warnings()
