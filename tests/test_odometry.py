"""Homography odometry on simulator recordings, and its behaviour on bad frames."""

import numpy as np

from uavtrack.logformat import load_rig_from_log, load_truth
from uavtrack.core.metrics import mape, pose_errors
from uavtrack.odometry import HomographyOdometry
from uavtrack.pipeline import run_log
from uavtrack.logformat import topics as tp


def odometry_errors(log, keyframes=True):
    truth = load_truth(log)
    res = run_log(log, keyframes=keyframes, initial_pose=(int(truth.t_ns[0]), truth.T_world_body[0]))
    od = res.odometry_estimates
    Tt = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in od])
    E = pose_errors(np.array([e.T_world_body for e in od]), Tt)
    path = np.sum(np.linalg.norm(np.diff(Tt[:, :3, 3], axis=0), axis=1))
    return res, E, Tt, path


def test_cruise_odometry_alone_is_accurate(cruise_log):
    res, E, Tt, path = odometry_errors(cruise_log)
    od = res.odometry_estimates
    assert np.mean([e.valid for e in od]) > 0.97
    assert all(np.all(np.isfinite(e.T_world_body)) for e in od)
    assert np.all(mape(E["pos"], Tt[:, :3, 3]) < 1.0)
    assert np.all(np.sqrt(np.mean(E["rpy"] ** 2, axis=0)) < 0.2)
    assert np.linalg.norm(E["pos"][-1]) / path < 0.005
    # the scale came from the pipeline's own (rig) estimate
    srcs = {m.diag["height_source"] for m in res.motions}
    assert srcs <= {"rig", "odometry"} and "rig" in srcs


def test_keyframe_and_frame_to_frame_modes(record_log):
    """Both modes stay within the drift bound; keyframe mode re-anchors rarely. (How they compare is
    measured by benchmarks/odometry.py: with the plane-fixed refinement the difference is small.)"""
    log = record_log("cruise", 12.0)
    res_kf, E_kf, _, path = odometry_errors(log, keyframes=True)
    res_f2f, E_f2f, _, _ = odometry_errors(log, keyframes=False)
    for E in (E_kf, E_f2f):
        assert np.linalg.norm(E["pos"][-1]) / path < 0.003
        assert np.sqrt(np.mean(E["angle"] ** 2)) < 0.5
    n = len(res_kf.odometry_estimates)
    assert res_kf.counts["odometry"]["keyframes"] < n / 10
    assert res_f2f.counts["odometry"]["keyframes"] >= n - 2


def test_bad_frames_give_no_motion_and_the_chain_resumes(cruise_log):
    rig = load_rig_from_log(cruise_log)
    truth = load_truth(cruise_log)
    od = HomographyOdometry(rig)
    od.reset(0, truth.T_world_body[0])
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.logformat import iter_images

    frames = [(im.t_ns, decode_jpeg(im.jpeg, grey=True)) for im in iter_images(cruise_log, {"down"})][:60]
    outs = []
    taken_at_own_time: set[int] = set()
    for k, (t, img) in enumerate(frames):
        if k == 20:
            img = np.full_like(img, 128)  # textureless
        elif k == 30:
            img = None  # corrupt JPEG (decode failed)
        elif k == 40:
            continue  # dropped frame
        ref = truth.T_world_body[truth.index_at(t)]
        outs.append(od.process(t, img, ref))
        if od.kf.t_ns == t:
            taken_at_own_time.add(t)
        # after a frame with a motion, the keyframe is one that was taken at its own frame's time,
        # never one re-anchored on an earlier frame: the fusion clones the pose when a keyframe is
        # taken and cannot clone an instant older than the filter
        if outs[-1][1] is not None:
            assert od.kf.t_ns in taken_at_own_time
    modes = [e.mode for e, _ in outs]
    assert modes[20] == "no_motion" and modes[30] == "bad_frame"
    assert all(m is None for m in (outs[20][1], outs[30][1]))
    assert modes[-1] == "homography"  # resumed
    assert all(np.all(np.isfinite(e.T_world_body)) for e, _ in outs)
    assert od.counts["bad_frame"] == 1 and od.counts["no_motion"] >= 1


def test_body_covariance_matches_finite_differences(cruise_log):
    """The closed-form camera-to-body covariance map equals a numerical Jacobian."""
    from uavtrack.frames import R_from_rpy, make_T, so3_exp

    od = HomographyOdometry(load_rig_from_log(cruise_log))
    T = make_T(R_from_rpy(0.05, -0.02, 0.3), [0.1, -0.05, 0.02])
    A, Ai = od.T_body_cam, od.T_cam_body
    base = A @ T @ Ai
    J = np.zeros((6, 6))
    h = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Tb = A @ make_T(so3_exp(d[:3]) @ T[:3, :3], T[:3, 3] + d[3:]) @ Ai
        dR = Tb[:3, :3] @ base[:3, :3].T
        J[:3, k] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * h)
        J[3:, k] = (Tb[:3, 3] - base[:3, 3]) / h
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
    assert np.allclose(od._cov_to_body(T, C), J @ C @ J.T, rtol=1e-4, atol=1e-12)


def test_levelled_keyframes_take_tilt_from_the_prior_and_keep_heading(record_log):
    """normal_prior="level": at each keyframe the odometry's vertical is the flat-terrain prior's
    (the reference attitude, filtered), while the heading stays the chain's: the correction is a
    rotation about a horizontal axis. Against the truth, tilt and heading stay small."""
    from uavtrack.adapters.mcaplog import read_messages
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.logformat import image_from_message

    log = record_log("cruise", 12.0)
    truth = load_truth(log)
    rig = load_rig_from_log(log)
    od = HomographyOdometry(rig, normal_prior="level")
    checked, errs = 0, []
    for m in read_messages(log, {tp.cam_image("down")}):
        im = image_from_message(m)
        T_ref = truth.T_world_body[truth.index_at(im.t_ns)]
        if not od.initialised:
            od.reset(im.t_ns, T_ref)
        n_kf = od.counts["keyframes"]
        before = od.T_world_cam
        est, _ = od.process(im.t_ns, decode_jpeg(im.jpeg, grey=True), T_ref)
        if od.counts["keyframes"] > n_kf and before is not None:
            up_kf = od.kf.T_world_cam[2, :3]  # world up in the keyframe camera
            up_prior = od.kf.R_world_cam_prior[2, :]
            assert np.allclose(up_kf, up_prior, atol=1e-9)
            checked += 1
        if est.valid:
            errs.append(pose_errors(est.T_world_body[None], T_ref[None])["rpy"][0])
    assert checked >= 2
    rmse = np.sqrt(np.mean(np.array(errs) ** 2, axis=0))
    assert np.all(rmse[:2] < 0.15) and rmse[2] < 0.3


def test_fused_vertical_pins_the_odometry_tilt_to_the_imu_rig_attitude(record_log):
    """odometry_vertical="fused", fuse_odometry=False: the fusion runs over the IMU and the rig only
    (no odometry update reaches it), and the odometry's roll and pitch follow the fused attitude (its
    tight prior) while its heading and position stay the homographies'."""
    import pytest

    log = record_log("cruise", 12.0)
    rig = load_rig_from_log(log)
    from uavtrack.pipeline import Pipeline

    with pytest.raises(ValueError):
        Pipeline(rig, odometry_vertical="fused")
    truth = load_truth(log)
    res = run_log(log, initial_pose=(int(truth.t_ns[0]), truth.T_world_body[0]), fusion="ekf",
                  odometry_vertical="fused", fuse_odometry=False)
    assert not any(k.startswith("odom") for k in res.counts["fusion"])
    fused = {e.t_ns: e for e in res.fused_estimates if e.valid}
    od = [e for e in res.odometry_estimates if e.valid and e.mode == "homography"]
    assert len(od) > 300
    # the fused estimate at the frame set just before each onboard frame (same exposure grid); the
    # odometry starts from the true pose and is levelled toward the fused vertical with a 2 s time
    # constant, so the comparison starts after 5 s
    times = np.array(sorted(fused))
    diffs, errs = [], []
    for e in od[150:]:
        f = fused[times[np.searchsorted(times, e.t_ns, side="right") - 1]]
        diffs.append(pose_errors(e.T_world_body[None], f.T_world_body[None])["rpy"][0][:2])
        errs.append(pose_errors(e.T_world_body[None], truth.T_world_body[truth.index_at(e.t_ns)][None])["rpy"][0])
    assert np.sqrt(np.mean(np.array(diffs) ** 2)) < 0.03  # deg
    rmse = np.sqrt(np.mean(np.array(errs) ** 2, axis=0))
    assert np.all(rmse[:2] < 0.15) and rmse[2] < 0.3


def test_a_broken_chain_restarts_on_the_reference_or_declares_itself_lost(cruise_log):
    """Textureless frames break the chain (more than 5 without motion). With a reference pose the
    chain restarts on it (here the truth moved by 0.2 m, so a stale chain would show); without
    one the odometry reports no position ("lost") until a reference comes, then starts from it."""
    rig = load_rig_from_log(cruise_log)
    truth = load_truth(cruise_log)
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.logformat import iter_images

    frames = [(im.t_ns, decode_jpeg(im.jpeg, grey=True)) for im in iter_images(cruise_log, {"down"})][:70]
    shift = np.eye(4)
    shift[:3, 3] = [0.2, 0.0, 0.0]
    for with_ref in (True, False):
        od = HomographyOdometry(rig)
        od.reset(frames[0][0], truth.T_world_body[truth.index_at(frames[0][0])])
        outs = []
        for k, (t, img) in enumerate(frames):
            ref = truth.T_world_body[truth.index_at(t)]
            if k >= 20:
                ref = shift @ ref  # the reference the pipeline has after the break (moved: detectable)
            if 20 <= k < 28:
                img = np.full_like(img, 128)
                if not with_ref:
                    ref = None
            outs.append(od.process(t, img, ref)[0])
        modes = [e.mode for e in outs]
        assert od.counts["chain_restarts"] >= 1
        if with_ref:
            assert od.counts["reanchored"] == od.counts["chain_restarts"] and "lost" not in modes
        else:
            assert "lost" in modes and not any(e.valid for e, m in zip(outs, modes) if m == "lost")
        # the chain after the break follows the new reference, not the stale pose
        later = [(e, t) for e, (t, _) in zip(outs[30:], frames[30:]) if e.valid]
        assert len(later) > 30
        err = [np.linalg.norm(e.T_world_body[:3, 3] - (shift @ truth.T_world_body[truth.index_at(t)])[:3, 3])
               for e, t in later]
        assert max(err) < 0.02
