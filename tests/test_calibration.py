"""Wand calibration: the pure-math pieces against constructions with known answers (hypothesis),
the gtsam bundle adjustment on exact synthetic data, and the whole command on a short wand log
against the truth."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uavtrack.config import dump_toml
from uavtrack.core.wand import align_poses, ground_frame, pick_wand, rigid_align, static_segments
from uavtrack.frames import invert_T, make_T, so3_log
from uavtrack.rig import DEFAULT_RIG, load_rig

OFFSETS = np.array([0.0, 0.2, 0.5])
ROOT = Path(__file__).resolve().parents[1]


def _T(rotvec, t) -> np.ndarray:
    return make_T(Rotation.from_rotvec(rotvec).as_matrix(), t)


vec = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)


@settings(max_examples=100)
@given(vec, vec)
def test_rigid_align_recovers_a_transform(rv, t):
    rng = np.random.default_rng(0)
    A = rng.normal(size=(10, 3))
    R = Rotation.from_rotvec(rv * 2).as_matrix()
    Rg, tg = rigid_align(A, A @ R.T + t)
    np.testing.assert_allclose(Rg, R, atol=1e-9)
    np.testing.assert_allclose(tg, t, atol=1e-9)


@settings(max_examples=100)
@given(vec, vec)
def test_align_poses_recovers_the_gauge(rv, t):
    rig = load_rig(DEFAULT_RIG)
    T = np.array([c.T_parent_cam for c in rig.cameras])
    G = _T(rv, t)
    np.testing.assert_allclose(align_poses(np.array([G @ x for x in T]), T), invert_T(G), atol=1e-9)


@settings(max_examples=100)
@given(vec, vec, st.floats(0.01, 0.05), st.lists(st.integers(0, 3), min_size=2, max_size=4, unique=True),
       st.randoms(use_true_random=False))
def test_ground_frame_recovers_the_world_from_any_placements_in_any_order(rv, t, r, keep, rnd):
    """Markers laid along world x from the origin, along y from it, along x from (1.5, 0) and along
    y from (0, 1.5) (marker 0 nearest the origin, centres r above the floor), seen in a frame
    cal = G^-1 world with the cameras above: the ground frame gives T_world_cal = G back from any
    of them with at least one along each axis, in any order (a missed first placement once turned
    the world 180 deg), and None from one axis only."""
    G = _T(rv * 3, t * 3)  # T_world_cal
    Px = np.column_stack([OFFSETS, np.zeros(3), np.full(3, r)])
    Py = np.column_stack([np.zeros(3), OFFSETS, np.full(3, r)])
    inv = invert_T(G)
    to_cal = lambda P: P @ inv[:3, :3].T + inv[:3, 3]  # noqa: E731
    up_cal = inv[:3, :3] @ np.array([0.0, 0.0, 1.0])  # towards the cameras, cal axes
    placements = [Px, Py, Px + [1.5, 0, 0], Py + [0, 1.5, 0]]
    chosen = [placements[i] for i in keep]
    rnd.shuffle(chosen)
    got = ground_frame([to_cal(P) for P in chosen], r, up_cal)
    if {i % 2 for i in keep} == {0, 1}:
        assert got is not None
        np.testing.assert_allclose(got, G, atol=1e-9)
    else:
        assert got is None


@settings(max_examples=100)
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(2.0, 6.0), vec)
def test_pick_wand_finds_the_wand_among_distractors(x, y, z, rv):
    K = np.array([[460.0, 0, 320], [0, 460.0, 240], [0, 0, 1]])
    R = Rotation.from_rotvec(rv * 3).as_matrix()
    P = np.array([x, y, z]) + (OFFSETS - 0.25)[:, None] * R[:, 0]
    if np.any(P[:, 2] < 0.5):
        return
    uv = (P / P[:, 2:]) @ K.T
    uv = uv[:, :2]
    if np.linalg.norm(uv[-1] - uv[0]) < 10:
        return
    rng = np.random.default_rng(1)
    cands = [np.vstack([uv[k], rng.uniform([0, 0], [640, 480], (2, 2))]) for k in range(3)]
    got = pick_wand(cands, OFFSETS, ratio_tol=0.2)
    if got is not None:  # a distractor triple can make it ambiguous (None), never a wrong pick
        np.testing.assert_allclose(got, uv, atol=1e-9)


def test_static_segments():
    t = np.arange(0, 10, 0.1)
    c = np.zeros((len(t), 3))
    c[:40] = np.linspace(0, 4, 40)[:, None]  # moving
    c[40:60] = [1.0, 0, 0]  # still 2 s
    c[60:70] = np.linspace(1, 2, 10)[:, None]
    c[70:] = [2.0, 1, 0]  # still 3 s
    assert static_segments(t, c) == [(40, 60), (70, 100)]
    # the same with a still wand's centre jittering by 2 mm per axis (a noisy camera's triangulation):
    # the threshold follows the jitter (a fixed 2 mm found nothing)
    rng = np.random.default_rng(5)
    noisy = c + rng.normal(0.0, 0.002, c.shape)
    assert static_segments(t, noisy, still_m=0.002) == []
    got = static_segments(t, noisy)
    assert [(a, b) for a, b in got if b - a >= 15] == got and len(got) == 2
    assert abs(got[0][0] - 40) <= 5 and abs(got[0][1] - 60) <= 5 and abs(got[1][0] - 70) <= 5 and got[1][1] == 100


def test_bundle_adjustment_recovers_exact_synthetic_data():
    """Noise-free projections of wands seen by the lab's cameras, from poses off by 5 mm and 0.5
    deg: the bundle adjustment (anchored on camera 0, scale from the wand lengths) returns the
    true poses."""
    from uavtrack.adapters.gtsam_calib import bundle_adjust

    rig = load_rig(DEFAULT_RIG)
    T = np.array([c.T_parent_cam for c in rig.cameras])
    K = np.array([c.model.K for c in rig.cameras])
    rng = np.random.default_rng(3)
    F, M = 80, 3
    P = np.empty((F, M, 3))
    for f in range(F):
        R = Rotation.random(random_state=f).as_matrix()
        P[f] = rng.uniform([-1.5, -1.5, 0.5], [1.5, 1.5, 2.0]) + (OFFSETS - 0.25)[:, None] * R[:, 0]
    cams, pts, uvs = [], [], []
    for c in range(3):
        Tcw = invert_T(T[c])
        pc = P.reshape(-1, 3) @ Tcw[:3, :3].T + Tcw[:3, 3]
        uv = (pc / pc[:, 2:]) @ K[c].T
        cams += [c] * len(pc)
        pts += list(range(len(pc)))
        uvs.append(uv[:, :2])
    start = T.copy()
    for c in (1, 2):
        start[c] = T[c] @ _T(np.radians(0.5) * np.array([0.6, 0.0, 0.8]), [0.003, -0.004, 0.0])
    P0 = P + rng.normal(0, 0.01, P.shape)
    res = bundle_adjust(start, K, np.array(cams), np.array(pts), np.vstack(uvs), P0, OFFSETS, covariances=False)
    for c in range(3):
        assert np.linalg.norm(res.T_cal_cam[c][:3, 3] - T[c][:3, 3]) < 1e-6
        assert np.degrees(np.linalg.norm(so3_log(res.T_cal_cam[c][:3, :3].T @ T[c][:3, :3]))) < 1e-6
    assert np.abs(res.residuals).max() < 1e-6


def _record_wand(tmp_path_factory, rig) -> Path:  # noqa: ANN001
    """9 s of wave, 1.25 s at each of the four floor placements, seen by ``rig``."""
    from sim.record import record
    from sim.scenarios import load_scenario

    d = tmp_path_factory.mktemp("wand")
    sc = (ROOT / "sim" / "scenarios" / "wand.toml").read_text().replace("ground_s = 2.0", "ground_s = 1.25")
    (d / "wand.toml").write_text(sc)
    p = d / "wand.mcap"
    record(load_scenario(str(d / "wand.toml"), duration=14.0), rig, 1, p, progress=False)
    return p


@pytest.fixture(scope="module")
def wand_log(tmp_path_factory) -> Path:
    return _record_wand(tmp_path_factory, load_rig(DEFAULT_RIG))


def _start_rig(path: Path, mm: float, deg: float) -> Path:
    from sim.rigvariants import with_extrinsic_error

    path.write_text(with_extrinsic_error(DEFAULT_RIG, mm, deg, 11))
    return path


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uavtrack.cli", *args], capture_output=True, text=True, timeout=600)


def test_calibrate_recovers_a_perturbed_rig(wand_log, tmp_path):
    """From cameras off by 5 mm and 0.5 deg, 9 s of wand: the calibrated cameras (relative,
    gauge-free) are over 10x closer in angle, closer in position (its scale, from the wand's
    lengths, is the weak part: benchmarks/calibration.py), and the ground frame puts the world
    within 0.3 deg."""
    start = _start_rig(tmp_path / "start.toml", 5.0, 0.5)
    out = tmp_path / "cal.toml"
    r = _cli("calibrate", str(wand_log), "--rig", str(start), "--out", str(out), "--html", str(tmp_path / "r.html"),
             "--stride", "2")
    assert r.returncode == 0, r.stderr
    truth, got = load_rig(DEFAULT_RIG), load_rig(out)
    Tt = np.array([c.T_parent_cam for c in truth.cameras])
    Tg = np.array([got.camera(c.name).T_parent_cam for c in truth.cameras])
    G = align_poses(Tg, Tt)
    for a, b in zip(Tg, Tt):
        rel = G @ a
        assert np.linalg.norm(rel[:3, 3] - b[:3, 3]) < 4.5e-3
        assert np.degrees(np.linalg.norm(so3_log(rel[:3, :3].T @ b[:3, :3]))) < 0.04
        assert np.degrees(np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3]))) < 0.3  # the world, from the floor
    for c in truth.cameras:
        assert (out.with_name(f"cal_{c.name}.yaml")).exists()
    assert "reprojection" not in r.stderr and "ground frame: found" in r.stdout
    # lab.toml's cameras see the 25 mm markers ~2-3 px in radius: the report says the rod's pull stays
    assert "warning: wand markers under 3 px in radius in ext1" in r.stdout


def test_calibrate_bad_input_is_one_line(wand_log, tmp_path):
    d = tomllib.loads(DEFAULT_RIG.read_text())
    d["cameras"][0]["name"] = "cam9"
    bad = tmp_path / "names.toml"
    bad.write_text(dump_toml(d))
    r = _cli("calibrate", str(wand_log), "--rig", str(bad), "--out", str(tmp_path / "x.toml"))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "cam9" in r.stderr and "ext1" in r.stderr, r.stderr
    w = tmp_path / "wand.toml"
    w.write_text('[wand]\nmarker_radius = 0.025\n[[wand.markers]]\nname="a"\ncolour="red"\noffset=0.0\n'
                 '[[wand.markers]]\nname="b"\ncolour="green"\noffset=0.25\n[[wand.markers]]\nname="c"\ncolour="blue"\noffset=0.6\n')
    r = _cli("calibrate", str(wand_log), "--rig", str(DEFAULT_RIG), "--out", str(tmp_path / "x.toml"), "--wand", str(w),
             "--stride", "4")
    import re

    assert r.returncode == 1 and "spacing does not match" in r.stderr, r.stderr
    assert re.search(r"measured 0 / (199|200|201) / (499|500|501) mm from the first marker, given 0 / 250 / 600", r.stderr)
    assert not (tmp_path / "x.toml").exists()


def test_calibrate_times_unsynchronised_cameras_by_their_stamps(tmp_path_factory, tmp_path):
    """Cameras 0 / 5 / 11 ms apart (declared) with constant stamp errors +2 / -4 / +3 ms nobody
    declared: each wand observation is moved to its frame's time along its image velocity, the
    stamp errors (relative to each other) are estimated within 0.3 ms, the reprojection RMS is
    that of a synchronised rig and the cameras' rotations come out as well. Without the timing
    the same 60 s log gave 0.17-0.27 px and 0.022-0.032 deg (see the calibration note)."""
    from sim.rigvariants import with_clocks, with_extrinsic_error

    rig = with_clocks([0.0, 0.005, 0.011], stamp_error_s=[0.002, -0.004, 0.003])
    log = _record_wand(tmp_path_factory, rig)
    truth_path = tmp_path / "truth.toml"
    truth_path.write_text(rig.text)
    start = tmp_path / "start.toml"
    start.write_text(with_extrinsic_error(truth_path, 5.0, 0.5, 11))
    out, js = tmp_path / "cal.toml", tmp_path / "cal.json"
    r = _cli("calibrate", str(log), "--rig", str(start), "--out", str(out), "--json", str(js), "--stride", "2")
    assert r.returncode == 0, r.stderr
    rep = json.loads(js.read_text())
    true_rel = np.array([2.0, -4.0, 3.0]) - 1.0 / 3.0
    got = np.array([rep["stamp_errors_ms"][c]["error"] for c in ("ext1", "ext2", "ext3")])
    assert np.all(np.abs(got - true_rel) < 0.3), (got, true_rel)
    assert max(c["reprojection_rms_px"] for c in rep["cameras"].values()) < 0.15
    assert "stamp errors" in r.stdout
    Tt = np.array([c.T_parent_cam for c in rig.cameras])
    Tg = np.array([load_rig(out).camera(c.name).T_parent_cam for c in rig.cameras])
    G = align_poses(Tg, Tt)
    for a, b in zip(Tg, Tt):
        assert np.degrees(np.linalg.norm(so3_log((G @ a)[:3, :3].T @ b[:3, :3]))) < 0.04


def test_calibrate_without_start_extrinsics_initialises_from_the_wand(wand_log, tmp_path):
    """A start rig with intrinsics only: the cameras are placed from pairwise essential matrices of
    the wand points (scaled by the wand's length) and the solve reaches what a perturbed start does
    (60 s wand: identical to 0.003 mm); a rig where only some cameras lack extrinsics is one line."""
    data = tomllib.loads(Path(DEFAULT_RIG).read_text())
    for c in data["cameras"]:
        c.pop("position")
        c.pop("rotation")
    start = tmp_path / "no_extrinsics.toml"
    start.write_text(dump_toml(data, "lab.toml without extrinsics"))
    out = tmp_path / "cal.toml"
    r = _cli("calibrate", str(wand_log), "--rig", str(start), "--out", str(out), "--stride", "2")
    assert r.returncode == 0, r.stderr
    assert "initialised from essential matrices" in r.stdout and "ground frame: found" in r.stdout
    truth, got = load_rig(DEFAULT_RIG), load_rig(out)
    Tt = np.array([c.T_parent_cam for c in truth.cameras])
    Tg = np.array([got.camera(c.name).T_parent_cam for c in truth.cameras])
    G = align_poses(Tg, Tt)
    for a, b in zip(Tg, Tt):
        rel = G @ a
        assert np.linalg.norm(rel[:3, 3] - b[:3, 3]) < 4.5e-3
        assert np.degrees(np.linalg.norm(so3_log(rel[:3, :3].T @ b[:3, :3]))) < 0.04
        assert np.degrees(np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3]))) < 0.3
    data2 = tomllib.loads(Path(DEFAULT_RIG).read_text())
    del data2["cameras"][1]["position"]
    partial = tmp_path / "partial.toml"
    partial.write_text(dump_toml(data2, "one camera without a position"))
    r2 = _cli("calibrate", str(wand_log), "--rig", str(partial), "--out", str(tmp_path / "p.toml"))
    assert r2.returncode == 1 and "ext2 have no position / rotation" in r2.stderr and "Traceback" not in r2.stderr
    assert len(r2.stderr.strip().splitlines()) == 1


def test_the_centroid_bias_iterations_converge_instead_of_walking_the_scale(wand_log, tmp_path):
    """The along-wand centroid terms are estimated only in their observable part: a pattern
    constant or linear in the markers' offsets is what the points and the rig's scale absorb, and
    estimating it too made each bias iteration move the rig's scale, so the result depended on the
    iteration count. Two and five iterations now give the same cameras."""
    from uavtrack.adapters.mcaplog import read_metadata
    from uavtrack.calibrate import calibrate, observe, wand_from_meta
    from uavtrack.logformat import topics as tp

    start = load_rig(_start_rig(tmp_path / "start.toml", 5.0, 0.5))
    wand = wand_from_meta(read_metadata(wand_log).get(tp.META, {}), str(wand_log))
    assert wand.stick_radius == pytest.approx(0.003)  # the recording declares its rod
    obs = observe(wand_log, start, wand, progress=False)
    centres = []
    for n in (2, 5):
        rig = calibrate(obs, start, wand, bias_iterations=n).rig
        centres.append(np.array([c.T_parent_cam[:3, 3] for c in rig.cameras]))
    spread = np.linalg.norm(centres[0] - centres[0].mean(0), axis=1)
    assert np.abs(centres[1] - centres[0]).max() < 2e-4  # 0.2 mm
    assert np.abs(np.linalg.norm(centres[1] - centres[1].mean(0), axis=1) / spread - 1).max() < 3e-5  # 30 ppm of scale



def test_calibrate_fix_distortion_needs_intrinsics(wand_log, tmp_path):
    r = _cli("calibrate", str(wand_log), "--rig", str(DEFAULT_RIG), "--out", str(tmp_path / "x.toml"), "--fix-distortion")
    assert r.returncode == 1 and "--fix-distortion goes with --intrinsics" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.toml").exists()
