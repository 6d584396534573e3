"""The rig-tracking stage on simulator recordings: accuracy against the truth, robustness to bad frames."""

import numpy as np
import pytest

from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log, load_truth
from uavtrack.core.metrics import pose_errors, summary
from uavtrack.tracking import RigTracker


def run(log, roi=True, mangle=None):
    rig = load_rig_from_log(log)
    tr = RigTracker(rig, roi_tracking=roi)
    out = []
    for k, (t, imgs, stamps) in enumerate(frame_sets_of(log, rig)):
        if mangle:
            imgs = mangle(k, imgs)
        out.append(tr.process(t, {n: decode_jpeg(j) for n, j in imgs.items()}, stamps))
    return rig, out, tr


def errors(log, ests):
    truth = load_truth(log)
    v = [e for e in ests if e.valid]
    T_true = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in v])
    return summary(pose_errors(np.array([e.T_world_body for e in v]), T_true)), v


@pytest.mark.parametrize("roi", [True, False])
def test_cruise_accuracy(cruise_log, roi):
    _, ests, _ = run(cruise_log, roi)
    s, valid = errors(cruise_log, ests)
    assert len(valid) == len(ests)  # every frame set gives a pose
    assert s["pos_rmse_m"] < 0.0015 and s["pos_max_m"] < 0.005
    assert max(s["roll_rmse_deg"], s["pitch_rmse_deg"], s["yaw_rmse_deg"]) < 0.3
    assert all(e.mode == "6dof" for e in ests)
    # the covariance is honest: position NEES near 3 (not overconfident by more than 2x)
    truth = load_truth(cruise_log)
    nees = [d @ np.linalg.solve(e.cov[3:, 3:], d) for e in valid
            for d in [e.T_world_body[:3, 3] - truth.T_world_body[truth.index_at(e.t_ns)][:3, 3]]]
    assert np.mean(nees) < 6.0


def test_distractors_are_rejected(record_log):
    log = record_log("distractors", 5.0)
    _, ests, _ = run(log, roi=False)  # full-frame search sees every distractor
    s, valid = errors(log, ests)
    assert len(valid) >= 0.99 * len(ests)
    assert s["pos_max_m"] < 0.05 and s["pos_rmse_m"] < 0.002


def test_single_camera_pnp_while_two_are_blind(record_log):
    log = record_log("occlusion", 11.5)
    _, ests, _ = run(log)
    s, valid = errors(log, [e for e in ests if 10.1e9 <= e.t_ns <= 10.9e9])
    assert s["n"] >= 20  # one camera left: still a pose on nearly every frame
    modes = {e.mode for e in ests if 10.1e9 <= e.t_ns <= 10.9e9 and e.valid}
    assert modes == {"pnp"}
    # one camera at ~6 m: depth is weak (predicted sigma ~3 cm); what matters is that the
    # covariance says so, so that fusion weighs it right
    assert s["pos_rmse_m"] < 0.1
    truth = load_truth(log)
    win = [e for e in ests if 10.1e9 <= e.t_ns <= 10.9e9 and e.valid]
    nees = [d @ np.linalg.solve(e.cov[3:, 3:], d) for e in win
            for d in [e.T_world_body[:3, 3] - truth.T_world_body[truth.index_at(e.t_ns)][:3, 3]]]
    assert np.mean(nees) < 8.0
    s_all, _ = errors(log, [e for e in ests if 8.0e9 <= e.t_ns <= 10.0e9])  # one camera blind
    assert s_all["pos_rmse_m"] < 0.01


def test_corrupt_missing_and_empty_frames_are_skipped_and_counted(cruise_log):
    def mangle(k, imgs):
        imgs = dict(imgs)
        if k % 10 == 3:
            imgs["ext1"] = imgs["ext1"][: len(imgs["ext1"]) // 3]  # truncated JPEG
        if k % 10 == 5:
            imgs.pop("ext2")  # missing camera
        if k % 10 == 7:
            imgs["ext3"] = b""  # empty frame
        if k % 10 == 9:
            imgs["ext1"] = bytes(len(imgs["ext1"]))  # garbage
        return imgs

    _, ests, tr = run(cruise_log, mangle=mangle)
    assert tr.counts["missing_or_corrupt_image"] >= 4 * len(ests) // 10 - 1
    s, valid = errors(cruise_log, ests)
    assert len(valid) == len(ests) and s["pos_rmse_m"] < 0.003


def test_nan_calibration_disables_the_camera_until_a_valid_one_arrives(cruise_log):
    from uavtrack.core.camera import CameraModel

    rig = load_rig_from_log(cruise_log)
    tr = RigTracker(rig)
    good = rig.cameras[1].model
    bad = CameraModel.from_params(good.width, good.height, float("nan"), good.fy, good.cx, good.cy, good.dist)
    ests = []
    for k, (t, imgs, stamps) in enumerate(frame_sets_of(cruise_log, rig)):
        if k == 10:
            assert not tr.set_calibration("ext2", bad)
        if k == 20:
            assert tr.set_calibration("ext2", good)
        e = tr.process(t, {n: decode_jpeg(j) for n, j in imgs.items()}, stamps)
        ests.append(e)
        if 10 <= k < 20:
            assert "ext2" not in e.diag.get("cameras_used", [])
        if k == 25:
            assert "ext2" in e.diag.get("cameras_used", [])
    assert tr.counts["bad_calibration"] == 10 and tr.counts["bad_calibration_message"] == 1
    assert all(e.valid for e in ests)


def test_a_wrong_triangulation_keeps_the_other_cameras():
    """Three markers triangulated, one of them 6 cm off (camera 0 saw a wrong blob for it): the
    rigid fit fails, and the pose comes from the prediction refined over all three cameras with the
    wrong view dropped, not from PnP on one camera's three markers (an exact, unchecked P3P)."""
    from uavtrack.core.detect import Blob
    from uavtrack.frames import make_T, R_from_rpy, transform_points
    from uavtrack.rig import load_rig
    from uavtrack.tracking import _Cand

    rig = load_rig()
    T = make_T(R_from_rpy(0.05, -0.03, 0.4), np.array([0.2, -0.1, 1.2]))
    for with_pred in (True, False):
        tr = RigTracker(rig)
        pw = transform_points(T, tr.X_body)
        used = {}
        for mi in range(3):
            views = []
            for ci, cam in enumerate(tr.cams):
                pc = transform_points(tr.T_cam_world[ci], pw[mi:mi + 1])[0]
                xy = pc[:2] / pc[2]
                if mi == 0 and ci == 0:
                    xy = xy + 8.0 / cam.model.fx  # 8 px off
                s = 0.2 / cam.model.fx
                views.append(_Cand(ci, Blob("x", np.zeros(2), np.eye(2), 10.0, 10, 2.0), xy, s * s * np.eye(2),
                                   np.zeros(2), 1.5))
            used[mi] = views
        tri = pw[:3].copy()
        tri[0] += [0.06, 0.0, 0.0]
        T_pred = make_T(R_from_rpy(0.05, -0.03, 0.41), np.array([0.203, -0.098, 1.197])) if with_pred else None
        est = tr._solve(1_000_000_000, [0, 1, 2], tri, used, T_pred)
        if with_pred:
            assert est.valid and est.mode == "6dof" and len(est.diag["cameras_used"]) == 3
            assert np.linalg.norm(est.T_world_body[:3, 3] - T[:3, 3]) < 1e-3
            assert tr.counts["dropped_observations"] == 1
        else:  # no prediction to start from: the single-camera fallback, flagged as such
            assert est.mode in ("pnp", "rejected", "lost")


def test_three_markers_in_one_view_need_a_prediction():
    """One camera sees three markers, nothing triangulated: P3P fits up to four poses exactly, so
    nothing checks the blobs' labels or the branch. With a prediction it picks the branch and the
    dynamics gate checks it; without one (re-acquiring after 0.5 s out of view) no pose is made
    (lab_realistic's fov_exit had one 7.6 m off at 8 cm sigma)."""
    from uavtrack.core.detect import Blob
    from uavtrack.frames import make_T, R_from_rpy, transform_points
    from uavtrack.rig import load_rig
    from uavtrack.tracking import _Cand

    rig = load_rig()
    T = make_T(R_from_rpy(0.05, -0.03, 0.4), np.array([0.2, -0.1, 1.2]))
    for with_pred in (True, False):
        tr = RigTracker(rig)
        pw = transform_points(T, tr.X_body)
        ci = 0
        cam = tr.cams[ci]
        used = {}
        for mi in range(3):
            pc = transform_points(tr.T_cam_world[ci], pw[mi:mi + 1])[0]
            s = 0.2 / cam.model.fx
            used[mi] = [_Cand(ci, Blob("x", np.zeros(2), np.eye(2), 10.0, 10, 2.0), pc[:2] / pc[2], s * s * np.eye(2),
                              np.zeros(2), 1.5)]
        T_pred = make_T(R_from_rpy(0.06, -0.02, 0.41), np.array([0.21, -0.09, 1.19])) if with_pred else None
        est = tr._solve(1_000_000_000, [], np.zeros((0, 3)), used, T_pred)
        if with_pred:
            assert est.valid and est.mode == "pnp"
            assert np.linalg.norm(est.T_world_body[:3, 3] - T[:3, 3]) < 1e-3
        else:
            assert not est.valid and est.mode == "lost" and tr.counts["p3p_without_prediction"] == 1
