"""The replay daemon: damaged logs, clean stops, the watch loop, MAVLink out to the mock autopilot."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from sim.autopilot import MockAutopilot
from uavtrack.adapters.mavlink import UdpTransport
from uavtrack.adapters.mcaplog import is_complete, read_messages, read_metadata, summary_topics
from uavtrack.replay import ReplayOptions, finished, replay, watch
from uavtrack.logformat import topics as tp


def test_truncated_log_recovers_complete_messages(cruise_log: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    data = cruise_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(rng.integers(len(data) // 3, 2 * len(data) // 3))])
    out = tmp_path / "out.mcap"
    r = replay(cut, out, ReplayOptions(progress=False))
    assert not r.read.complete and any("end of file" in m for m in r.missing)
    assert r.frame_sets > 20
    assert is_complete(out) and tp.estimate_pose("fused") in summary_topics(out)


def test_bit_flips_in_images_do_not_stop_it(cruise_log: Path, tmp_path: Path) -> None:
    """Corrupt JPEG payloads (CRCs recomputed, so the reader passes them) are dropped frames, not crashes."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments

    rng = np.random.default_rng(8)
    bad = tmp_path / "flipped.mcap"
    w = McapLogWriter(bad)
    for name, d in read_attachments(cruise_log).items():
        w.attach(name, d, "application/toml")
    n_bad = 0
    for m in read_messages(cruise_log):
        if m.topic.endswith("/image") and rng.random() < 0.2:
            b = bytearray(m.data)
            for _ in range(20):
                b[int(rng.integers(60, len(b)))] = int(rng.integers(0, 256))
            m = type(m)(m.topic, m.schema_name, m.encoding, m.log_time_ns, bytes(b[: len(b) // 2]),
                        m.schema_encoding, m.schema_data)
            n_bad += 1
        w.write_copy(m)
    w.close()
    r = replay(bad, tmp_path / "o.mcap", ReplayOptions(progress=False))
    assert n_bad > 10 and r.frame_sets > 100 and is_complete(tmp_path / "o.mcap")


def test_stop_leaves_a_valid_partial_output(cruise_log: Path, tmp_path: Path) -> None:
    stop = threading.Event()
    out = tmp_path / "o.mcap"
    r = replay(cruise_log, out, ReplayOptions(progress=False), stop,
               on_progress=lambda t: stop.set() if t > 1.5 else None)
    assert r.interrupted and 30 < r.frame_sets < 100
    assert is_complete(out) and read_metadata(out)["uavtrack.replay"]["interrupted"] == "True"
    assert not finished(out)


def test_watch_processes_new_logs_once_and_redoes_interrupted(cruise_log: Path, tmp_path: Path) -> None:
    src, dst = tmp_path / "logs", tmp_path / "runs"
    src.mkdir()
    shutil.copy(cruise_log, src / "a.mcap")
    (src / "b.mcap").write_bytes(cruise_log.read_bytes()[:5000])  # still being written: no footer
    stop = threading.Event()
    msgs: list[str] = []
    t = threading.Thread(target=watch, args=(src, dst, ReplayOptions(progress=False), stop),
                         kwargs={"status": msgs.append, "settle_s": 0.0, "poll_s": 0.05})
    t.start()
    for _ in range(400):
        if finished(dst / "a.mcap"):
            break
        stop.wait(0.05)
    stop.set()
    t.join(30)
    assert finished(dst / "a.mcap") and not (dst / "b.mcap").exists()
    assert any("being written" in m for m in msgs)
    # a restarted daemon does not redo a finished output
    mtime = (dst / "a.mcap").stat().st_mtime_ns
    res = watch(src, dst, ReplayOptions(progress=False), threading.Event(), status=msgs.append, settle_s=0.0,
                once=True, poll_s=0.01)
    assert res == [] and (dst / "a.mcap").stat().st_mtime_ns == mtime


def test_replay_sends_mavlink_to_the_mock_autopilot(cruise_log: Path, tmp_path: Path) -> None:
    tr = UdpTransport(("127.0.0.1", 0), [])
    ap = MockAutopilot(tr, rng=np.random.default_rng(0))
    stop = threading.Event()
    th = threading.Thread(target=ap.serve, args=(stop,), daemon=True)
    th.start()
    try:
        out = tmp_path / "o.mcap"
        replay(cruise_log, out, ReplayOptions(mavlink=f"udpout:127.0.0.1:{tr.address[1]}", rate=2.0, progress=False))
    finally:
        stop.set()
        th.join(5)
        ap.close()
    assert ap.counts["rx_ODOMETRY"] > 30 and ap.counts["rx_SET_POSITION_TARGET_LOCAL_NED"] > 30
    # fused as vision: how many depends on the machine's load (the mock's delay buffer runs on the
    # wall clock: 77 of 121 fused on an idle 2-core VM, 30 in a loaded CI run, the rest late or gated)
    assert ap.vision_count > 10
    topics = summary_topics(out)
    assert tp.mavlink_decoded("HEARTBEAT") in topics  # the autopilot's heartbeats came back and were logged
    tlog = out.with_suffix(".tlog").read_bytes()
    assert len(tlog) > 1000
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(out.with_suffix(".tlog")))
    types = set()
    while (m := mlog.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "ODOMETRY"} <= types


def test_watch_redoes_an_interrupted_output(cruise_log: Path, tmp_path: Path) -> None:
    src, dst = tmp_path / "logs", tmp_path / "runs"
    src.mkdir()
    dst.mkdir()
    shutil.copy(cruise_log, src / "c.mcap")
    stop = threading.Event()
    replay(src / "c.mcap", dst / "c.mcap", ReplayOptions(progress=False), stop,
           on_progress=lambda t: stop.set() if t > 0.5 else None)
    assert not finished(dst / "c.mcap")
    res = watch(src, dst, ReplayOptions(progress=False), threading.Event(), status=lambda s: None, settle_s=0.0,
                once=True)
    assert len(res) == 1 and not res[0].interrupted and finished(dst / "c.mcap")


def test_fast_reader_returns_what_the_stream_reader_does(cruise_log: Path) -> None:
    from uavtrack.adapters.mcaplog import read_messages_fast

    topics = {tp.TRUTH_POSE, tp.IMU, tp.cam_image("ext2")}
    slow = [(m.topic, m.log_time_ns, m.data, m.schema_name) for m in read_messages(cruise_log, topics)]
    fast = [(m.topic, m.log_time_ns, m.data, m.schema_name) for m in read_messages_fast(cruise_log, topics)]
    assert len(slow) > 1000 and fast == slow
    # every topic (the replay's read): the same messages, schemas included
    assert list(read_messages_fast(cruise_log, None)) == list(read_messages(cruise_log))


def test_output_keeps_every_image_in_chunks_of_their_own(cruise_log: Path, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "o.mcap"
    replay(cruise_log, out, ReplayOptions(progress=False))
    n_in = sum(1 for m in read_messages(cruise_log) if m.topic.endswith("/image"))
    n_out = sum(1 for m in read_messages(out) if m.topic.endswith("/image"))
    assert n_in == n_out > 400
    with open(out, "rb") as f:
        s = make_reader(f).get_summary()
    image_ids = {cid for cid, ch in s.channels.items() if ch.topic.endswith("/image")}
    truth_ids = {cid for cid, ch in s.channels.items() if ch.topic == tp.TRUTH_POSE}
    mixed = [ci for ci in s.chunk_indexes if ci.message_index_offsets.keys() & image_ids
             and ci.message_index_offsets.keys() & truth_ids]
    assert not mixed  # the report can skip every image chunk


def _untimed(data: bytes):
    """A JSON record without its wall-clock fields (``ms``, ``*_ms``)."""
    import json

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if not (k == "ms" or k.endswith("_ms"))}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(json.loads(data))


def test_worker_processes_give_the_sequential_run(cruise_log: Path, tmp_path: Path) -> None:
    """Tracking and odometry in worker processes change the speed, not the run: every
    estimate, command and event matches the one-process replay, message for message."""
    outs = {}
    for w in (False, True):
        out = tmp_path / f"w{int(w)}.mcap"
        r = replay(cruise_log, out, ReplayOptions(progress=False, workers=w))
        outs[w] = [(m.topic, m.log_time_ns, _untimed(m.data) if m.encoding == "json" else m.data)
                   for m in read_messages(out) if tp.estimate_topic_parts(m.topic) or m.topic in (tp.CONTROL_COMMAND, tp.EVENTS)]
        assert r.frame_sets > 100
    assert len(outs[True]) == len(outs[False]) > 300
    assert outs[True] == outs[False]


def test_workers_give_the_sequential_run_while_the_rig_is_lost(cruise_log: Path, tmp_path: Path) -> None:
    """With the external images blanked for 1.2 s the rig is lost and the odometry takes the fused
    estimate as its reference, which the main process hands to the odometry worker: the run still
    equals the one-process one, message for message, and the fused reference was used."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments

    blind = tmp_path / "blind.mcap"
    w = McapLogWriter(blind)
    for name, d in read_attachments(cruise_log).items():
        w.attach(name, d, "application/toml")
    for m in read_messages(cruise_log):
        if (tp.camera_of_image_topic(m.topic) or "").startswith("ext") and 1.8e9 <= m.log_time_ns <= 3.0e9:
            m = type(m)(m.topic, m.schema_name, m.encoding, m.log_time_ns, b"\xff\xd8 not a frame",
                        m.schema_encoding, m.schema_data)
        w.write_copy(m)
    w.close()
    outs = {}
    for workers in (False, True):
        out = tmp_path / f"b{int(workers)}.mcap"
        replay(blind, out, ReplayOptions(progress=False, workers=workers))
        outs[workers] = [(m.topic, m.log_time_ns, _untimed(m.data) if m.encoding == "json" else m.data)
                         for m in read_messages(out) if tp.estimate_topic_parts(m.topic) or m.topic in (tp.CONTROL_COMMAND, tp.EVENTS)]
    assert outs[True] == outs[False]
    sources = [d["diag"].get("height_source") for topic, _, d in outs[True] if topic == tp.estimate_state("odometry")]
    assert sources.count("fused") > 10


def test_the_mission_comes_from_the_options_else_the_log(tmp_path: Path) -> None:
    """A replay flies the log's own mission (a flight's metadata) unless told otherwise; a car
    mission needs the rig's [target], said in one line; the servo law likewise."""
    from dataclasses import replace

    from uavtrack.errors import UavtrackError
    from uavtrack.replay import replay_mission
    from uavtrack.rig import DEFAULT_RIG, load_rig

    rig = load_rig(DEFAULT_RIG)
    assert replay_mission(ReplayOptions(), {}, rig) == ("land", "pbvs", "companion")
    flight = {"mission": "land_car", "servo": "ibvs", "landing": "autopilot"}
    assert replay_mission(ReplayOptions(), flight, rig) == ("land_car", "ibvs", "autopilot")
    assert replay_mission(ReplayOptions(mission="height"), flight, rig)[0] == "height"
    assert replay_mission(ReplayOptions(servo="pbvs"), flight, rig)[1] == "pbvs"
    assert replay_mission(ReplayOptions(), {"mission": "loiter"}, rig)[0] == "land"  # not ours: the default
    with pytest.raises(UavtrackError, match="no \\[target\\]"):
        replay_mission(ReplayOptions(), flight, replace(rig, target=None))
    with pytest.raises(UavtrackError, match="--servo"):
        replay_mission(ReplayOptions(servo="visual"), {}, rig)


def test_a_synchronised_rig_out_of_view_is_not_called_unsynchronised(tmp_path: Path) -> None:
    """Few multi-view poses with the cameras' frames together in time: the warning names the view,
    not the clocks; with their phases apart, the clocks."""
    from uavtrack.replay import ReplayResult

    r = ReplayResult(tmp_path / "o.mcap", frame_sets=100)
    r.clocks = {"multi_view_pct": 17.0, "offsets_seen_ms": {"ext1": 0.0, "ext2": 0.0, "ext3": 0.2}}
    (w,) = r.warnings()
    assert "common view" in w and "not synchronised" not in w
    r.clocks = {"multi_view_pct": 17.0, "offsets_seen_ms": {"ext1": 0.0, "ext2": 5.0, "ext3": 11.0}}
    (w,) = r.warnings()
    assert "not synchronised" in w


def test_a_collapsed_graph_marginal_is_said(tmp_path: Path) -> None:
    from uavtrack.replay import ReplayResult

    r = ReplayResult(tmp_path / "o.mcap", frame_sets=10, counts={"fusion": {"graph_marginal_collapsed": 2}})
    (w,) = r.warnings()
    assert "collapsed 2 times" in w
