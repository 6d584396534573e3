"""The log format's one owner (uavtrack/logformat): the names it defines are the documented ones
(docs/log-format.md, ../shared/tools/check_log.py), and what its writers write its readers read."""

from __future__ import annotations

import pytest
import numpy as np
from hypothesis import given, strategies as st

from uavtrack.adapters.mcaplog import McapLogWriter, ReadReport, read_messages, summary_topics
from uavtrack.frames import R_from_rpy, make_T
from uavtrack.logformat import (RecordingWriter, RunLogWriter, image_from_message, imu_from_message, load_truth,
                                read_run_topics)
from uavtrack.logformat import topics as tp
from uavtrack.model import FusedEstimate, PoseEstimate
from uavtrack.rig import load_rig


def test_the_names_are_the_documented_ones() -> None:
    """Renaming a topic breaks every log and client that exists: this pins them."""
    assert (tp.IMU, tp.TF, tp.TRUTH_POSE, tp.TRUTH_STATE) == ("/imu", "/tf", "/truth/pose", "/truth/state")
    assert tp.cam_image("ext1") == "/cam/ext1/image" and tp.cam_calibration("down") == "/cam/down/calibration"
    assert tp.truth_markers("ext2") == "/truth/markers/ext2"
    assert [tp.estimate_pose(s) for s in tp.ESTIMATE_SOURCES] == [
        "/estimate/rig/pose", "/estimate/odometry/pose", "/estimate/fused/pose"]
    assert tp.estimate_state("fused") == "/estimate/fused/state"
    assert (tp.CONTROL_COMMAND, tp.TIMING, tp.EVENTS) == ("/control/command", "/timing", "/events")
    assert tp.mavlink_raw("in") == "/mavlink/in" and tp.mavlink_decoded("HEARTBEAT") == "/mavlink/HEARTBEAT"


def test_topic_parsers() -> None:
    assert tp.camera_of_image_topic("/cam/ext1/image") == "ext1"
    assert tp.camera_of_image_topic("/cam/ext1/calibration") is None
    assert tp.camera_of_image_topic("/cam//image") is None and tp.camera_of_image_topic("/cam/a/b/image") is None
    assert tp.estimate_topic_parts("/estimate/fused/state") == ("fused", "state")
    assert tp.estimate_topic_parts("/estimate/other/pose") is None
    assert tp.is_calibration_topic("/cam/down/calibration") and not tp.is_calibration_topic("/cam/down/image")


@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-1, 1), st.floats(-3, 3)), min_size=1, max_size=5))
def test_recording_writer_and_readers_round_trip(tmp_path_factory, rpys) -> None:
    path = tmp_path_factory.mktemp("rt") / "r.mcap"
    rig = load_rig()
    w = McapLogWriter(path)
    rec = RecordingWriter(w)
    rec.header(rig, "name = 'x'\n", {"kind": "recording"})
    rec.static_tf(rig, 0)
    Ts = []
    for k, (a, b, c) in enumerate(rpys):
        t = k * 5_000_000
        T = make_T(R_from_rpy(a, b, c), np.array([a, b, c]))
        Ts.append(T)
        rec.imu(t, np.array([a, b, c]), np.array([c, b, 9.8]))
        rec.truth_pose(t, T)
        rec.truth_state(t, np.array([a, 0, 0]), np.zeros(3), np.zeros(3), "cruise")
        rec.image("ext1", t, b"\xff\xd8jpeg")
    w.close()
    truth = load_truth(path)
    assert np.allclose(truth.T_world_body, Ts, atol=1e-12) and truth.phase == ["cruise"] * len(rpys)
    imus = [imu_from_message(m) for m in read_messages(path, {tp.IMU})]
    assert [s.t_ns for s in imus] == [k * 5_000_000 for k in range(len(rpys))]
    assert np.allclose([s.gyro for s in imus], rpys)
    ims = [image_from_message(m) for m in read_messages(path, {tp.cam_image("ext1")})]
    assert all(im.camera == "ext1" and im.jpeg == b"\xff\xd8jpeg" for im in ims)
    assert summary_topics(path)[tp.TF][1] == len(rig.cameras) + 1


def test_run_log_writer_and_reader_round_trip(tmp_path) -> None:
    path = tmp_path / "run.mcap"
    w = McapLogWriter(path)
    run = RunLogWriter(w)
    T = make_T(np.eye(3), np.array([1.0, 2.0, 3.0]))
    run.estimate(PoseEstimate(10, "rig", True, T, np.eye(6) * 2.0, "6dof"))
    run.estimate(PoseEstimate(20, "rig", False, mode="lost"))
    run.estimate(FusedEstimate(10, "fused", True, T, np.eye(6), "ekf", velocity=np.array([0.1, 0, 0]),
                               sources=("imu", "rig")))
    run.timing(10, {"rig_ms": 1.5, "note": None})
    run.event(10, "controller", "idle->approach")
    RecordingWriter(w).truth_pose(10, T)
    w.close()
    rep = ReadReport()
    got = read_run_topics(path, rep)
    assert rep.complete and got.truth[0][0] == 10
    assert list(got.poses["rig"]) == [10] and got.poses["fused"][10][:3] == (1.0, 2.0, 3.0)
    assert [(t, v) for t, v, _ in got.states["rig"]] == [(10, True), (20, False)]
    assert got.states["rig"][0][2] == (np.eye(6) * 2.0).ravel().tolist()
    assert got.timing == {"rig_ms": [1.5]} and got.events == [(10, "controller", "idle->approach")]


def test_stamps_that_jump_or_go_backwards_are_skipped_and_counted() -> None:
    """IMU samples every 5 ms: one stamped 5 s ahead (a glitch), one 100 ms in the past, then
    a clock that jumps 7 s for good: the glitch and the one going backwards are skipped and
    counted, the new clock taken after three samples agree on it, and everything else passes in order."""
    import json as _json

    from uavtrack.adapters.mcaplog import LogMessage
    from uavtrack.logformat import in_stamp_order

    def imu(log_ms: int, stamp_ms: int) -> LogMessage:
        data = _json.dumps({"timestamp_ns": stamp_ms * 1_000_000, "angular_velocity": [0, 0, 0],
                            "linear_acceleration": [0, 0, 9.8]}).encode()
        return LogMessage(tp.IMU, "uavtrack.Imu", "json", log_ms * 1_000_000, data)

    msgs = [imu(5 * k, 5 * k) for k in range(40)]
    msgs[10] = imu(50, 5050)  # 5 s ahead
    msgs[30] = imu(150, 50)  # 100 ms back: beyond the reordering window
    msgs += [imu(200 + 5 * k, 7200 + 5 * k) for k in range(10)]  # the clock jumps 7 s for good
    counts: dict = {}
    out = [_json.loads(m.data)["timestamp_ns"] // 1_000_000 for m in in_stamp_order(iter(msgs), counts)]
    assert 5050 not in out and 50 not in out  # (sample 10 was the glitch: no stamp 50 is left)
    assert out == sorted(out) and len(out) == 50 - 2 - 2  # the first two on the new clock wait for the third
    assert counts["stamps_jumped"] == 3 and counts["stamps_backwards"] == 1 and counts["clock_jumps"] == 1


def test_an_interrupted_close_leaves_no_half_file(tmp_path, monkeypatch):
    """A second signal while close() writes the summary: abort() must still drop the .part, and
    nothing is left under the final name (test_cli_hostile's two-signal case under load)."""
    from uavtrack.adapters.mcaplog import McapLogWriter

    out = tmp_path / "x.mcap"
    w = McapLogWriter(out)
    w.write_raw("/mavlink/out", b"\x00" * 10, 1, "mavlink2")

    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(w._w, "finish", interrupted)
    with pytest.raises(KeyboardInterrupt):
        w.close()
    w.abort()
    assert not out.exists() and not out.with_name(out.name + ".part").exists()
    w2 = McapLogWriter(tmp_path / "y.mcap")
    w2.close()
    w2.abort()  # after a finished close: the whole file stays
    assert (tmp_path / "y.mcap").exists()
