"""The companion's run loop (uavtrack/run.py) on outputs given by hand: mission decisions, the
fused-else-rig choice, the run-log writes, link loss."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uavtrack.adapters.mavlink import memory_pair
from uavtrack.adapters.mcaplog import McapLogWriter, read_messages
from uavtrack.bridge import MavlinkBridge
from uavtrack.companion import Companion
from uavtrack.core.servo import PbvsController
from uavtrack.frames import make_T
from uavtrack.logformat import RunLogWriter
from uavtrack.logformat import topics as tp
from uavtrack.model import FusedEstimate, PoseEstimate
from uavtrack.pipeline import PipelineOutput
from uavtrack.run import START_AT_NS, CompanionRun, Mission

PAD = np.array([0.0, 0.0, 0.0])


def make_run(tmp_path, mission: Mission):
    a, b = memory_pair(maxlen=1024)
    t = [0.0]
    bridge = MavlinkBridge(a, clock=lambda: t[0])
    w = McapLogWriter(tmp_path / "run.mcap")
    run = CompanionRun(Companion(bridge, PbvsController(PAD, 0.06)), RunLogWriter(w), mission)
    return run, w, (a, b, bridge)


def out_at(t_ns: int, z: float = 1.0, fused: bool = True, rig_valid: bool = True) -> PipelineOutput:
    T = make_T(np.eye(3), np.array([0.2, 0.0, z]))
    rig = PoseEstimate(t_ns, "rig", rig_valid, T, np.eye(6) * 1e-6, "6dof")
    f = FusedEstimate(t_ns, "fused", True, T, np.eye(6) * 1e-6, "ekf", velocity=np.zeros(3),
                      sources=("imu", "rig")) if fused else None
    return PipelineOutput(rig=rig, fused=f, timing={"rig_ms": 1.0})


def close(w, ends) -> list:
    a, b, bridge = ends
    bridge.close()
    b.close()
    w.close()
    return list(read_messages(w.path))


def test_land_mission_starts_at_its_time_and_everything_is_logged(tmp_path) -> None:
    run, w, ends = make_run(tmp_path, Mission("land"))
    dt = 33_333_333
    for k in range(60):
        t = k * dt
        cmd = run.step(out_at(t), t * 1e-9, airborne=True, timing={"decode_ms": 2.0})
        assert cmd is not None
        if t < START_AT_NS:
            assert run.ctl.state == "idle"
    assert run.ctl.state != "idle" and run.frame_sets == 60
    assert run.events and run.events[0][0] >= START_AT_NS and run.events[0][1:] == ("controller", "idle->approach")
    msgs = close(w, ends)
    topics = {m.topic for m in msgs}
    assert {tp.estimate_pose("rig"), tp.estimate_pose("fused"), tp.estimate_state("fused"), tp.CONTROL_COMMAND,
            tp.TIMING, tp.EVENTS} <= topics
    timing = [json.loads(m.data) for m in msgs if m.topic == tp.TIMING]
    assert len(timing) == 60 and all({"rig_ms", "control_ms", "decode_ms"} <= set(x) for x in timing)
    state = next(json.loads(m.data) for m in msgs if m.topic == tp.estimate_state("fused"))
    assert state["velocity"] == [0.0, 0.0, 0.0] and state["sources"] == ["imu", "rig"]


def test_the_controller_gets_the_fused_estimate_else_the_rigs(tmp_path) -> None:
    run, w, ends = make_run(tmp_path, Mission("height", start_at_ns=0))
    run.step(out_at(0, z=1.0, fused=False), 0.0)  # no fusion: the rig's pose starts the height hold
    assert run.ctl.state == "height" and run.ctl.height_ref == pytest.approx(1.0)
    o = out_at(33_333_333, z=1.0)
    o.fused.T_world_body = make_T(np.eye(3), np.array([0.2, 0.0, 1.3]))
    cmd = run.step(o, 0.033)
    assert cmd.error[2] == pytest.approx(0.3)  # the fused height, not the rig's
    close(w, ends)


def test_height_steps_are_commanded_at_their_times(tmp_path) -> None:
    run, w, ends = make_run(tmp_path, Mission("height", [(0.0, 1.0), (1.0, 2.0)], start_at_ns=0))
    refs = []
    for k in range(45):
        t = k * 33_333_333
        run.step(out_at(t), t * 1e-9)
        refs.append(run.ctl.height_ref)
    assert refs[0] == 1.0 and refs[29] == 1.0 and refs[31] == 2.0 and refs[-1] == 2.0
    close(w, ends)


def test_outputs_without_a_frame_set_only_log(tmp_path) -> None:
    run, w, ends = make_run(tmp_path, Mission("land"))
    odo = PoseEstimate(5, "odometry", True, np.eye(4), np.eye(6), "homography")
    assert run.step(PipelineOutput(odometry=odo), 0.0) is None and run.frame_sets == 0
    msgs = close(w, ends)
    assert {m.topic for m in msgs} == {tp.estimate_pose("odometry"), tp.estimate_state("odometry")}


def test_a_killed_link_sends_nothing_and_says_so_once(tmp_path) -> None:
    run, w, ends = make_run(tmp_path, Mission("land", start_at_ns=0))
    run.step(out_at(0), 0.0)
    run.kill_link(33_333_333)
    run.kill_link(66_666_666)
    assert run.step(out_at(33_333_333), 0.033) is None and run.frame_sets == 2
    assert [e for e in run.events if e[1] == "link"] == [(33_333_333, "link", "bridge killed")]
    msgs = close(w, ends)
    assert sum(m.topic == tp.CONTROL_COMMAND for m in msgs) == 1


def test_unknown_mission_is_refused() -> None:
    with pytest.raises(ValueError):
        Mission("loiter")
