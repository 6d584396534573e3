"""Triangulation, rigid fits and pose refinement: against OpenCV, closed forms and synthetic truth."""

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uavtrack.adapters.jpeg import encode_jpeg
from uavtrack.core.detect import ColourSpec, Segments, detect_blobs, refine_centroid, refine_segments, segment_blobs
from uavtrack.core.rigidfit import Observation, fisher_information, kabsch, refine_pose, whitening_2x2, yaw_fit
from uavtrack.core.triangulate import triangulate, triangulate_linear, triangulate_many
from uavtrack.frames import R_from_rpy, make_T, rotation_angle, so3_exp, transform_points
from uavtrack.rig import load_rig

RIG = load_rig()
T_CW = np.array([c.T_cam_parent for c in RIG.cameras])
X_BODY = RIG.vehicle.marker_positions_body


def project_norm(T_cam_world, p):
    pc = transform_points(T_cam_world, p)
    return pc[:, :2] / pc[:, 2:3]


@settings(max_examples=100, deadline=None)
@given(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5), st.floats(0.2, 2.8))
def test_triangulation_exact_and_matches_cv2(x, y, z):
    p = np.array([x, y, z])
    xy = np.array([project_norm(T, p[None])[0] for T in T_CW])
    lin = triangulate_linear(T_CW, xy)
    ref, _, _ = triangulate(T_CW, xy, np.tile(np.eye(2) * 1e-8, (3, 1, 1)))
    assert np.allclose(lin, p, atol=1e-9) and np.allclose(ref, p, atol=1e-9)
    h = cv2.triangulatePoints(T_CW[0, :3], T_CW[1, :3], xy[0].reshape(2, 1), xy[1].reshape(2, 1))
    assert np.allclose((h[:3] / h[3]).ravel(), triangulate_linear(T_CW[:2], xy[:2]), atol=1e-7)


def test_triangulation_covariance_is_consistent():
    rng = np.random.default_rng(0)
    p = np.array([0.4, -0.3, 1.2])
    sig = 1e-4
    errs, covs = [], []
    for _ in range(400):
        xy = np.array([project_norm(T, p[None])[0] for T in T_CW]) + rng.normal(0, sig, (3, 2))
        q, C, _ = triangulate(T_CW, xy, np.tile(np.eye(2) * sig**2, (3, 1, 1)))
        errs.append(q - p)
        covs.append(C)
    e = np.array(errs)
    nees = np.mean([d @ np.linalg.solve(C, d) for d, C in zip(e, covs)])
    assert 2.5 < nees < 3.5  # chi-square with 3 dof


@settings(max_examples=100, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3), st.floats(-2, 2), st.floats(-2, 2), st.floats(0, 3))
def test_kabsch_recovers_any_rigid_motion(a, b, c, tx, ty, tz):
    R = so3_exp([a, b, c])
    Y = X_BODY @ R.T + [tx, ty, tz]
    R2, t2 = kabsch(X_BODY, Y)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, [tx, ty, tz], atol=1e-9)
    assert np.linalg.det(R2) > 0


def test_kabsch_never_returns_a_reflection():
    Y = X_BODY * [1, -1, 1]  # mirror image
    R, _ = kabsch(X_BODY, Y)
    assert abs(np.linalg.det(R) - 1) < 1e-9


def test_yaw_fit_two_markers():
    R = R_from_rpy(0, 0, 0.7)
    Y = X_BODY[:2] @ R.T + [0.5, -0.2, 1.1]
    psi, p = yaw_fit(X_BODY[:2], Y)
    assert abs(psi - 0.7) < 1e-12 and np.allclose(p, [0.5, -0.2, 1.1])


def _observations(T, sigma_n, rng, cams=range(3)):
    obs = []
    pw = transform_points(T, X_BODY)
    for ci in cams:
        xy = project_norm(T_CW[ci], pw) + rng.normal(0, sigma_n, (len(X_BODY), 2))
        obs.append(Observation(T_CW[ci], np.arange(len(X_BODY)), xy, np.tile(np.eye(2) * sigma_n**2, (len(X_BODY), 1, 1))))
    return obs


def test_refine_pose_reaches_the_cramer_rao_bound():
    """Monte Carlo: the refinement is efficient (error covariance ~ inverse Fisher information)."""
    rng = np.random.default_rng(1)
    T = make_T(R_from_rpy(0.05, -0.1, 1.0), [0.3, 0.2, 1.4])
    sigma_n = 0.1 / 460
    pos_err, crlb = [], None
    for _ in range(300):
        obs = _observations(T, sigma_n, rng)
        T0 = make_T(so3_exp([0.02, -0.01, 0.03]) @ T[:3, :3], T[:3, 3] + [0.01, -0.02, 0.01])
        Te, cov, _ = refine_pose(T0, X_BODY, obs)
        pos_err.append(Te[:3, 3] - T[:3, 3])
        if crlb is None:
            crlb = np.linalg.inv(fisher_information(T, X_BODY, obs))
    rmse = np.sqrt(np.mean(np.sum(np.array(pos_err) ** 2, axis=1)))
    bound = np.sqrt(np.trace(crlb[3:, 3:]))
    assert 0.85 < rmse / bound < 1.15


def test_refine_pose_single_camera_is_pnp():
    rng = np.random.default_rng(2)
    T = make_T(R_from_rpy(0.0, 0.1, -0.5), [0.0, 0.5, 1.0])
    obs = _observations(T, 1e-6, rng, cams=[1])
    Te, _, _ = refine_pose(make_T(so3_exp([0.05, 0, 0]) @ T[:3, :3], T[:3, 3] + 0.03), X_BODY, obs)
    assert np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-4 and rotation_angle(Te[:3, :3].T @ T[:3, :3]) < 1e-3


def test_batched_triangulation_equals_one_by_one():
    rng = np.random.default_rng(4)
    P = rng.uniform([-2, -2, 0.3], [2, 2, 2.5], (6, 3))
    xy = np.stack([np.array([project_norm(T, p[None])[0] for T in T_CW]) for p in P]) + rng.normal(0, 2e-4, (6, 3, 2))
    cov = np.tile(np.eye(2) * 4e-8, (6, 3, 1, 1)) * rng.uniform(0.5, 2, (6, 3, 1, 1))
    present = np.ones((6, 3), bool)
    present[1, 0] = present[4, 2] = False
    Pb, Cb, Rb = triangulate_many(T_CW, xy, cov, present)
    for m in range(6):
        v = present[m]
        p, C, r = triangulate(T_CW[v], xy[m, v], cov[m, v])
        assert np.allclose(Pb[m], p, atol=1e-9) and np.allclose(Cb[m], C, rtol=1e-6) and np.allclose(Rb[m, v], r, atol=1e-12)


def _blob_image(rng: np.random.Generator, h: int, w: int, colours: list[ColourSpec], n: int) -> np.ndarray:
    """Anti-aliased discs of the given colours on a noisy grey-brown texture, some cut by the border."""
    img = np.clip(rng.normal(70, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0.8)
    for k in range(n):
        c = colours[k % len(colours)]
        x, y = (rng.uniform(-2, w + 2), rng.uniform(-2, h + 2)) if k % 3 == 0 else (rng.uniform(8, w - 8), rng.uniform(8, h - 8))
        r = rng.uniform(2.0, 6.0)
        s = 16  # sub-pixel position through the shift argument
        cv2.circle(img, (int(x * s), int(y * s)), int(r * s), tuple(float(v) * rng.uniform(0.6, 1.0) for v in c.albedo_bgr),
                   -1, cv2.LINE_AA, shift=4)
    return img


def _jpeg_420(img: np.ndarray, quality: int = 85) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(encode_jpeg(img, quality, "420", False), np.uint8), cv2.IMREAD_COLOR)


def test_a_subsampled_images_fringe_brings_its_centroids_closer_to_the_truth():
    """Discs 2-4 px in radius under a 0.6 px optics blur through a 4:2:0 JPEG: the centroids with
    the weak box's fringe (``grow``) are closer to the discs' centres than with the one-pixel
    dilation alone (0.53 -> 0.36 px RMS here), the same discs found."""
    rng = np.random.default_rng(11)
    col = ColourSpec("green", np.array([60.0, 200.0, 60.0]), np.array([45, 120, 50]), np.array([80, 255, 255]))
    s = 16
    err: dict[float, list] = {1.0: [], 0.5: []}
    for trial in range(30):
        img = np.clip(rng.normal(90, 6, (64, 64, 3)), 0, 255).astype(np.uint8)
        truth = []
        for cx in (16, 48):
            for cy in (16, 48):
                x, y, r = cx + rng.uniform(-3, 3), cy + rng.uniform(-3, 3), rng.uniform(2.0, 4.0)
                cv2.circle(img, (int(x * s), int(y * s)), int(r * s), (60, 200, 60), -1, cv2.LINE_AA, shift=4)
                truth.append((x, y))
        im = _jpeg_420(cv2.GaussianBlur(img, (5, 5), 0.6))
        for g in err:
            for x, y in truth:
                bl = detect_blobs(im, [col], roi=(int(x) - 10, int(y) - 10, int(x) + 11, int(y) + 11), grow=g)
                if bl:
                    err[g].append(min((b.uv - (x, y) for b in bl), key=np.linalg.norm))
    e1, e5 = np.array(err[1.0]), np.array(err[0.5])
    assert len(e5) == len(e1) >= 100
    rms1, rms5 = np.sqrt((e1 ** 2).sum(1).mean()), np.sqrt((e5 ** 2).sum(1).mean())
    assert rms5 < 0.8 * rms1, (rms1, rms5)


def test_batched_centroids_equal_one_by_one():
    """refine_segments (all candidates of several regions in one batch) gives what refine_centroid
    gives blob by blob: same blobs, same centroids and covariances, including blobs cut by the
    image border and by the searched region's edge."""
    rng = np.random.default_rng(7)
    cols = [ColourSpec(n, np.array(bgr, float), np.array(lo), np.array(hi)) for n, bgr, lo, hi in [
        ("red", (40, 40, 220), (170, 90, 40), (8, 255, 255)), ("green", (60, 200, 60), (45, 90, 40), (75, 255, 255)),
        ("blue", (220, 90, 40), (100, 90, 40), (125, 255, 255))]]
    n_blobs = 0
    for trial in range(8):
        imgs = [_blob_image(rng, 120, 160, cols, 14) for _ in range(3)]
        grow = 1.0 if trial < 6 else 0.5  # the last two: subsampled images' fringes (and a mix of both)
        if grow < 1.0:
            imgs = [_jpeg_420(im) for im in imgs]
        rois = [None, (20, 10, 130, 100), (-5, 30, 90, 140)]
        segs = [segment_blobs(im, cols, roi=roi, noise_sigma=1.5 + k, grow=grow if k else 1.0)
                for k, (im, roi) in enumerate(zip(imgs, rois))]
        assert all(sg is not None for sg in segs)
        got = refine_segments(segs)
        for sg, blobs in zip(segs, got):
            fr = sg.fringes if sg.fringes is not None else [None] * len(sg.masks)
            assert grow == 1.0 or sg.fringes is None or any(f.any() for f in fr)
            ref = [refine_centroid(sg.sub, m, X0, Y0, c, sg.noise_sigma, fringe=f)
                   for m, (X0, Y0), c, f in zip(sg.masks, sg.corners, sg.colours, fr)]
            ref = [b for b in ref if b is not None]
            assert len(blobs) == len(ref)
            for a, b in zip(blobs, ref):
                assert a.colour == b.colour and a.n_pixels == b.n_pixels
                assert np.allclose(a.uv, b.uv + sg.offset, rtol=0, atol=1e-9)
                assert np.allclose(a.cov, b.cov, rtol=1e-9, atol=0) and np.isclose(a.area, b.area, rtol=1e-12)
            n_blobs += len(blobs)
    assert n_blobs > 100
    assert refine_segments([]) == [] and refine_segments([Segments(imgs[0], (0, 0), [], [], [], 2.0)]) == [[]]


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-9, 1e2), st.floats(1e-9, 1e2), st.floats(-0.99, 0.99))
def test_closed_form_whitening_is_the_information_cholesky(sx, sy, rho):
    cov = np.array([[[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]])
    Lt = whitening_2x2(cov)[0]
    L = np.linalg.cholesky(np.linalg.inv(cov[0]))
    assert np.allclose(Lt, L.T, rtol=1e-7, atol=0)


def test_fill_holes_agrees_with_scipy() -> None:
    """The detector's hole filling (an OpenCV flood fill from the box's frame) is scipy's
    binary_fill_holes on random masks."""
    from scipy import ndimage

    from uavtrack.core.detect import fill_holes

    rng = np.random.default_rng(0)
    for _ in range(500):
        m = rng.random((int(rng.integers(1, 14)), int(rng.integers(1, 14)))) < 0.6
        assert np.array_equal(fill_holes(m), ndimage.binary_fill_holes(m))


def _shaded_marker(rng: np.random.Generator, c: np.ndarray, R: float, ang: float, rod_hw: float, ss: int = 8,
                   size: int = 48) -> np.ndarray:
    """A red sphere of radius R [px] centred at c (pixel centres at integers), lit from the image's
    top (shade 0.6 .. 1.0), with a dark rod of half-width ``rod_hw`` leaving it along ``ang`` on one
    side (a wand's end marker); supersampled ss x ss, grey noise 1."""
    g = (np.arange(size * ss) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(g, g)
    dx, dy = X - c[0], Y - c[1]
    inside = dx * dx + dy * dy <= R * R
    img = np.empty(X.shape + (3,))
    img[:] = (120, 115, 110)
    t, off = dx * np.cos(ang) + dy * np.sin(ang), np.abs(-dx * np.sin(ang) + dy * np.cos(ang))
    img[(t > 0) & (off < rod_hw) & ~inside] = (30, 30, 32)
    img[inside] = np.array([40.0, 40.0, 220.0]) * (0.6 + 0.4 * (1 - dy[inside] / R) / 2)[:, None]
    out = img.reshape(size, ss, size, ss, 3).mean((1, 3)) + rng.normal(0, 1.0, (size, size, 3))
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def test_a_rod_through_a_marker_no_longer_pulls_its_centroid():
    """refine_centroid's band: a dark rod leaving a marker pulls the coverage-weighted centroid
    toward it (the rod's pixels read as covered); with the band the pull is at least 3x smaller,
    and without a rod the band changes nothing on average (synthetic shaded spheres, random
    sizes, sub-pixel positions and rod directions)."""
    col = ColourSpec("red", np.array([40.0, 40.0, 220.0]), np.array([170, 90, 40]), np.array([8, 255, 255]))
    rng = np.random.default_rng(3)
    for rod_hw in (0.0, 2.0):
        err: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(80):
            R, ang = rng.uniform(4, 10), rng.uniform(0, 2 * np.pi)
            c = np.array([24.0, 24.0]) + rng.uniform(-0.5, 0.5, 2)
            img = _shaded_marker(rng, c, R, ang, rod_hw)
            sg = segment_blobs(img, [col])
            assert sg is not None and len(sg.masks) == 1
            d = np.array([np.cos(ang), np.sin(ang)])
            for band in (False, True):
                b = refine_centroid(img, sg.masks[0], *sg.corners[0], col, band=(d, 0.4 * R + 1.0) if band else None)
                err[band].append(float((b.uv - c) @ d))
        plain, banded = np.mean(err[False]), np.mean(err[True])
        if rod_hw == 0.0:
            assert abs(plain) < 0.002 and abs(banded) < 0.003 and np.std(err[True]) < 0.015
        else:
            assert plain > 0.03 and abs(banded) < plain / 3


def test_a_blob_filling_its_region_is_dropped_not_a_crash_in_linear_light():
    """A region wholly inside a marker's colour leaves its blob no ring to take the background
    from: with an sRGB camera's lookup table that indexed past it (IndexError); now it is dropped."""
    col = ColourSpec("green", np.array([60.0, 200.0, 60.0]), np.array([45, 120, 50]), np.array([80, 255, 255]))
    img = np.zeros((40, 40, 3), np.uint8)
    img[:] = (60, 200, 60)
    lut = (255.0 * (np.arange(256) / 255.0) ** 2.2)
    sg = segment_blobs(img, [col], roi=(10, 10, 20, 20), linear=lut)
    assert sg is not None and len(sg.masks) == 1
    assert refine_segments([sg]) == [[]]
    assert detect_blobs(img, [col], roi=(10, 10, 20, 20), linear=lut, grow=0.5) == []


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(20, 48), st.integers(20, 48), st.booleans(), st.sampled_from([1.0, 0.5]),
       st.tuples(st.integers(-10, 40), st.integers(-10, 40), st.integers(-5, 60), st.integers(-5, 60)))
def test_the_detector_never_raises_and_its_blobs_are_sane(seed, h, w, srgb, grow, roi):
    """Any image (noise, flat colour, blobs cut by the border or filling the region), any region
    (empty, outside, reversed), with or without an sRGB lookup table and the 4:2:0 fringe: blobs
    with finite centroids inside the image and positive definite covariances, or none; never an
    exception (a corrupt frame reaches the detector as pixels like any other)."""
    rng = np.random.default_rng(seed)
    cols = [ColourSpec("green", np.array([60.0, 200.0, 60.0]), np.array([45, 120, 50]), np.array([80, 255, 255])),
            ColourSpec("red", np.array([40.0, 40.0, 220.0]), np.array([170, 120, 60]), np.array([8, 255, 255]))]
    kind = seed % 3
    if kind == 0:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    elif kind == 1:
        img = np.full((h, w, 3), (60, 200, 60), np.uint8)
    else:
        img = _blob_image(rng, h, w, cols, 4)
    lut = (255.0 * (np.arange(256) / 255.0) ** 2.2) if srgb else None
    blobs = detect_blobs(img, cols, roi=roi, linear=lut, grow=grow)
    for b in blobs:
        assert np.all(np.isfinite(b.uv)) and -1.0 <= b.uv[0] <= w and -1.0 <= b.uv[1] <= h
        assert np.all(np.linalg.eigvalsh(b.cov) > 0)
