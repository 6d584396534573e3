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
    # no tip-over: level at contact and over the final descent (PX4's land detector wants < ~8 deg)
    assert r.touchdown["tilt_deg"] < 5.0 and r.touchdown["tilt_final_max_deg"] < 8.0, r.touchdown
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
    # on the pad after touchdown the fused height stays on the rig's: the IMU's samples carry the
    # contact's impulse (sim/imu.interval_sample; 16 mm off, NEES ~260, when they missed it)
    from uavtrack.report import compute, load_run

    ground = compute(load_run(out))["sources"]["fused"]["phases"]["ground"]
    assert ground["pos_rmse_m"] < 2e-3, ground


def test_closed_loop_with_unsynchronised_rolling_shutter_cameras(tmp_path: Path) -> None:
    """The closed loop honours the cameras' clock keys: offsets 0/5/11 ms, +-1 ms jitter, 0.2 ms
    stamp noise, 1 % drops and a 15 ms rolling shutter. It still lands on the pad, and the rig's
    estimates stay multi-view and within a millimetre."""
    from sim.rigvariants import with_clocks
    from uavtrack.report import compute, load_run

    rig = with_clocks([0, 0.005, 0.011], time_jitter_s=0.001, stamp_noise_s=0.0002, drop_rate=0.01,
                      readout_s=0.015)
    out = tmp_path / "fly_clocks.mcap"
    r = fly(load_scenario("landing"), rig, 3, out, start=(0.25, -0.2, 0.9), duration=16.0, progress=False)
    assert r.final_state == "done" and r.touchdown is not None and not r.early_contact
    assert r.touchdown["xy_error_m"] < 0.01
    stamps = [m.log_time_ns for m in read_messages(out, {tp.cam_image("ext3")})]
    assert len(stamps) < 0.995 * 16 * 30 and any(s % 1_000_000 for s in stamps)  # drops; stamps off the tick
    rep = compute(load_run(out))["sources"]["rig"]["phases"]["all"]
    assert rep["pos_rmse_m"] < 1e-3, rep["pos_rmse_m"]


def test_a_flight_sees_what_a_replay_of_its_log_sees(tmp_path: Path) -> None:
    """The closed loop feeds the pipeline each camera's JPEG, as its log stores them: the rig's and
    the odometry's poses of the flight are those of a replay of its log, to the bit (fed the
    rendered images, as it was, they differed by up to 7 mm: the closed loop saw no compression)."""
    from uavtrack.pipeline import run_log
    from uavtrack.report import load_run

    out = tmp_path / "f.mcap"
    fly(load_scenario("landing"), load_rig(DEFAULT_RIG), 1, out, duration=1.5, progress=False)
    res = run_log(out)
    flown = load_run(out)
    for src, replayed in (("rig", res.rig_estimates), ("odometry", res.odometry_estimates)):
        a = flown.sources[src]
        at = {int(t): T for t, T in zip(a.t_ns, a.T)}
        pairs = [(at[e.t_ns], e.T_world_body) for e in replayed if e.valid and e.t_ns in at]
        assert len(pairs) >= 0.9 * len(at) and len(pairs) > 30, (src, len(pairs), len(at))
        assert max(float(np.abs(x - y).max()) for x, y in pairs) < 1e-9, src
