"""The closed loop end to end: render -> pipeline -> PBVS -> MAVLink/UDP -> mock autopilot -> dynamics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.fly import fly
from sim.scenarios import load_scenario
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from uavtrack.adapters import foxglove as fg
from uavtrack.adapters.mcaplog import read_messages, summary_topics
from uavtrack.logformat import load_truth
from uavtrack.rig import DEFAULT_RIG, load_rig
from uavtrack.logformat import topics as tp


def test_closed_loop_landing_with_an_outage(tmp_path: Path) -> None:
    """A short landing from 0.9 m above the pad, all external cameras blind for 1.5 s in the descent:
    the controller holds on odometry + IMU, resumes, and touches down on the pad."""
    rig = load_rig(DEFAULT_RIG)
    out = tmp_path / "fly.mcap"
    r = fly(load_scenario("landing"), rig, 3, out, start=(0.25, -0.2, 0.9), blind=[("all", 4.0, 5.5)],
            duration=16.0, progress=False)
    assert r.final_state == "done", r.events
    assert r.touchdown is not None and not r.early_contact
    assert r.touchdown["xy_error_m"] < 0.03 and abs(r.touchdown["vz_m_s"]) <= 0.3
    texts = [t for _, k, t in r.events if k == "controller"]
    assert any(t.endswith("->hold") for t in texts) and any(t.startswith("hold->") for t in texts)
    gaps = np.array(r.setpoint_gaps_s)
    assert gaps.max() < 0.05  # simulated clock: >= 20 Hz always
    topics = summary_topics(out)
    for t in (tp.estimate_pose("fused"), tp.estimate_pose("rig"), tp.CONTROL_COMMAND, tp.mavlink_raw("out"),
              tp.mavlink_raw("in"), tp.mavlink_decoded("HEARTBEAT"), tp.TRUTH_POSE, tp.cam_image("ext1"), tp.IMU,
              tp.EVENTS):
        assert t in topics, t
    assert out.with_suffix(".tlog").stat().st_size > 1000
    # the fused estimate stayed close to the truth during the outage (odometry + IMU)
    truth = load_truth(out)
    errs = []
    for m in read_messages(out, {tp.estimate_pose("fused")}):
        if 4.0e9 <= m.log_time_ns <= 5.5e9:
            T = fg.T_from_pose_in_frame(PoseInFrame.FromString(m.data))
            errs.append(np.linalg.norm(T[:3, 3] - truth.T_world_body[truth.index_at(m.log_time_ns)][:3, 3]))
    assert len(errs) >= 40 and max(errs) < 0.02
