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
    for name, rig in (("sync", rig_with([0, 0, 0])), ("async", rig_with([0, 5, 11], CLOCK)),
                      ("rolling", rig_with([0, 5, 11], {**CLOCK, "readout_s": 0.015})),
                      ("mixed", rig_with([0, 5, 11], {"rate_hz": [30.0, 30.0, 60.0]}))):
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
    the same sets are much worse (1.8x; 2.6x before the tracker estimated each camera's noise
    from its residuals, which weights the late cameras' observations down)."""
    rmse_sync, multi_sync = track(logs["sync"])
    rmse_async, multi_async = track(logs["async"])
    rmse_raw, _ = track(logs["async"], use_stamps=False)
    assert multi_sync > 0.99 and multi_async >= 0.95
    assert rmse_async <= 1.3 * rmse_sync, (rmse_async, rmse_sync)
    assert rmse_raw > 1.5 * rmse_async, (rmse_raw, rmse_async)
    stamps = {m.log_time_ns for m in read_messages(logs["async"], {tp.cam_image("ext3")})}
    assert len(stamps) < 121 and any(s % 1_000_000 for s in stamps)  # dropped frames, stamps off the grid


def test_cameras_at_different_rates_stay_multi_view(logs: dict[str, Path], tmp_path: Path) -> None:
    """Two cameras at 30 Hz and one at 60 Hz (offsets 0 / 5 / 11 ms): every 60 Hz frame between the
    others' takes their last frames (22-28 ms old) moved by the motion model. Before, those were
    one-camera PnP sets: 50 % multi-view and 7.2 mm RMSE on a 20 s cruise (benchmarks.clocks).
    Now >= 95 % multi-view at twice the pose rate, within 1.3x the synchronised rig's RMSE,
    and the replay says what it did (carried_pct) and warns of nothing. With a rig file that does
    not declare the offsets, the grouper learns the phases modulo the shortest period (before:
    every image a set of its own) and the replay names them."""
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments

    rmse_sync, _ = track(logs["sync"])
    r = track_against_truth(logs["mixed"])
    assert r["frame_sets"] > 230  # 60 Hz poses
    assert r["multi_view_pct"] >= 95.0, r
    assert r["pos_rmse_m"] <= 1.3 * rmse_sync, (r["pos_rmse_m"], rmse_sync)
    res = replay(logs["mixed"], tmp_path / "mixed_run.mcap", ReplayOptions(progress=False))
    assert 40.0 < res.clocks["carried_pct"] < 55.0 and res.clocks["multi_view_pct"] >= 95.0
    assert not res.warnings(), res.warnings()
    assert "carried into" in res.clock_line()
    undeclared = tmp_path / "mixed_undeclared.mcap"
    w = McapLogWriter(undeclared)
    for name, d in read_attachments(logs["mixed"]).items():
        w.attach(name, rig_with([0, 0, 0], {"rate_hz": [30.0, 30.0, 60.0]}).text.encode() if name == "rig.toml" else d,
                 "application/toml")
    for m in read_messages(logs["mixed"]):
        w.write_copy(m)
    w.close()
    ru = replay(undeclared, tmp_path / "mixed_u_run.mcap", ReplayOptions(progress=False))
    assert ru.clocks["multi_view_pct"] > 90.0 and ru.clocks["carried_pct"] > 40.0, ru.clocks
    assert "cameras not synchronised as the rig file says?" in " ".join(ru.warnings())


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
    """The same unsynchronised log with a rig file that says the cameras are synchronised: the frame
    sets form by the phases the stamps show (multi-view, not one camera at a time), and the replay
    names the offsets it saw beyond the declared ones instead of staying quiet."""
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
    r_declared = replay(logs["async"], tmp_path / "d_run.mcap", ReplayOptions(progress=False))
    assert r.clocks["multi_view_pct"] > 80 and r_declared.clocks["multi_view_pct"] > 95
    offs = r.clocks["offsets_seen_ms"]
    assert abs(offs["ext2"] - offs["ext1"] - 5.0) < 1.0 and abs(offs["ext3"] - offs["ext1"] - 11.0) < 1.0
    und = r.clocks["undeclared_offsets_ms"]
    assert abs(und["ext2"] - 5.0) < 1.0 and abs(und["ext3"] - 11.0) < 1.0
    warn = " ".join(r.warnings())
    assert "cameras not synchronised as the rig file says?" in warn and "ext3 +1" in warn and "time_offset_s" in warn
    assert "cameras not synchronised" in read_metadata(out)[tp.META_REPLAY]["warnings"]
    assert not r_declared.warnings() and not r_declared.clocks["undeclared_offsets_ms"]


def test_the_grouper_learns_phases_nobody_declared() -> None:
    """Three 30 Hz cameras with undeclared phases 0 / +9.6 / -8.7 ms and 1 ms jitter: after a few
    frames every set holds all three; a synchronised rig's sets keep the exact-stamp rule."""
    from uavtrack.framesets import group_frame_sets

    rng = np.random.default_rng(5)
    period = 1e9 / 30
    ph = {"a": 0.0, "b": 9.6e6, "c": -8.7e6}
    images = sorted((int(k * period + ph[c] + rng.uniform(-1e6, 1e6)) + 50_000_000, c) for k in range(90) for c in ph)
    sets = list(group_frame_sets(((c, t, t) for t, c in images), ph, period_ns=int(period)))
    raw = list(group_frame_sets(((c, t, t) for t, c in images), ph))  # without learning: one camera a set
    assert max(len(s.items) for s in raw) == 1
    assert sum(len(s.items) == 3 for s in sets[15:]) == len(sets[15:]) >= 75  # after 5 frames learning
    sync = [(c, int(k * period), k) for k in range(30) for c in ph]
    assert all(len(s.items) == 3 for s in group_frame_sets(iter(sync), ph, period_ns=int(period)))


def test_a_rolling_shutter_exposes_each_row_at_its_own_time() -> None:
    """The renderer's rolling shutter: a marker moving at 8 m/s across camera ext1 is imaged where it
    was when its own row was exposed (the centroid agrees with that projection to a few hundredths
    of a pixel, as the global-shutter render agrees with the projection at its instant), not where
    it was at the first row's time."""
    from sim.render import ExternalRenderer
    from uavtrack.core.detect import ColourSpec, detect_blobs_coarse_to_fine
    from uavtrack.frames import make_T

    rig = rig_with([0, 0, 0], {"readout_s": 0.015})
    cam = rig.cameras[0]
    bg = np.full((cam.model.height, cam.model.width, 3), 60, np.uint8)
    r = ExternalRenderer(rig, cam, bg, np.random.default_rng(0))
    r.noise.pos[:] = 0
    r.noise.neg[:] = 0
    centre = 0.5 * (rig.volume_min + rig.volume_max)
    vel = 8.0 * cam.T_parent_cam[:3, 0]  # along the camera's x axis

    def at(t: np.ndarray) -> np.ndarray:
        return np.array([make_T(np.eye(3), centre + vel * ti) for ti in np.atleast_1d(t)])

    m0 = rig.vehicle.markers[0]
    spec = [ColourSpec(m0.colour, rig.colours[m0.colour].rgb[::-1].astype(float),
                       rig.colours[m0.colour].hsv_min, rig.colours[m0.colour].hsv_max)]
    X = rig.vehicle.marker_positions_body[0]

    def proj(t: float) -> np.ndarray:
        return cam.model.project_world(cam.T_cam_parent, (at(np.array([t]))[0] @ np.append(X, 1.0))[None, :3])[0]

    img_rs, _ = r.render([lambda v: at(v * cam.line_delay_s)], 1.0, False, np.random.default_rng(0), 0.0)
    uv_rs = detect_blobs_coarse_to_fine(img_rs, spec, noise_sigma=0.5)[0].uv
    t_row = 0.0
    for _ in range(5):  # the time of the marker's own row: a fixed point
        t_row = proj(t_row)[1] * cam.line_delay_s
    img_gs, _ = r.render([at(np.array([t_row]))[0]], 1.0, False, np.random.default_rng(0), 0.0)
    uv_gs = detect_blobs_coarse_to_fine(img_gs, spec, noise_sigma=0.5)[0].uv
    err_rs = np.linalg.norm(uv_rs - proj(t_row))
    err_gs = np.linalg.norm(uv_gs - proj(t_row))
    assert t_row > 0.004 and np.linalg.norm(proj(t_row) - proj(0.0)) > 3.0
    assert err_rs < err_gs + 0.05, (err_rs, err_gs)
    assert np.linalg.norm(uv_rs - proj(0.0)) > 3.0


def test_rolling_shutter_rows_are_timed_by_the_tracker(logs: dict[str, Path]) -> None:
    """15 ms rolling shutter on top of the offsets, jitter, stamp noise and drops: each observation
    is moved to the set's time from its row's exposure; RMSE within 1.3x the synchronised global
    shutter's, multi-view >= 95 %; untimed rows are several times worse."""
    rmse_sync, _ = track(logs["sync"])
    rmse_rs, multi_rs = track(logs["rolling"])
    rmse_raw, _ = track(logs["rolling"], use_stamps=False)
    assert multi_rs >= 0.95
    assert rmse_rs <= 1.3 * rmse_sync, (rmse_rs, rmse_sync)
    assert rmse_raw > 3 * rmse_rs, (rmse_raw, rmse_rs)


def test_stamp_errors_are_learnt_from_residuals_along_the_image_velocity() -> None:
    """Pure math: three cameras whose stamps are off by +3.2 / -8.7 / +9.6 ms watch a body flying a
    curve; each set's pose is refined from all cameras and the residuals' information
    (``time_offset_information``) is added up (``StampErrorEstimate``), the estimate taken off the
    next sets' times (or only reported). After 10 s it agrees with the truth (zero mean over the
    cameras) within 0.2 ms (the issue's figure) and its sigma is under 0.1 ms."""
    from uavtrack.core.clockcal import StampErrorEstimate
    from uavtrack.core.rigidfit import Observation, refine_pose, time_offset_information
    from uavtrack.frames import make_T, so3_exp

    rig = rig_with([0, 0, 0])
    X = rig.vehicle.marker_positions_body
    e_true = np.array([0.0032, -0.0087, 0.0096])
    centre = 0.5 * (rig.volume_min + rig.volume_max)
    rng = np.random.default_rng(3)
    sigma = 0.15 / 500.0  # 0.15 px in normalised units

    def pose(t: float) -> np.ndarray:
        p = centre + np.array([0.8 * np.sin(1.3 * t), 0.6 * np.sin(0.9 * t + 1), 0.2 * np.sin(2.1 * t)])
        return make_T(so3_exp(np.array([0.1 * np.sin(t), 0.1 * np.cos(1.5 * t), 0.8 * t])), p)

    def xy_of(ci: int, t: float) -> np.ndarray:
        pc = (rig.cameras[ci].T_cam_parent @ pose(t) @ np.c_[X, np.ones(len(X))].T).T
        return pc[:, :2] / pc[:, 2:3]

    for apply in (True, False):
        est = StampErrorEstimate(3)
        for t in np.arange(0.0, 10.0, 1 / 30):
            applied = est.e.copy() if apply else np.zeros(3)
            obs, us = [], []
            for ci in range(3):
                # exposed at t - e_c (true), given the time t - applied_c: moved to t by the motion
                seen = xy_of(ci, t - e_true[ci]) + rng.normal(0, sigma, (len(X), 2))
                moved = seen + xy_of(ci, t) - xy_of(ci, t - applied[ci])
                us.append((xy_of(ci, t + 1e-3) - xy_of(ci, t - 1e-3)) / 2e-3)
                obs.append(Observation(rig.cameras[ci].T_cam_parent, np.arange(len(X)), moved,
                                       np.tile(np.eye(2) * sigma**2, (len(X), 1, 1))))
            T, _, _ = refine_pose(pose(t), X, obs)
            H, g, _ = time_offset_information(T, X, obs, us)
            est.update([0, 1, 2], H, g, applied)
        rel = e_true - e_true.mean()
        assert np.all(np.abs(est.e - rel) < 2e-4), (apply, est.e, rel)
        assert np.all(est.sigma < 1e-4)
