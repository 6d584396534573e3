"""Camera model: property tests and agreement with OpenCV."""

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uavtrack.core.camera import CameraModel
from uavtrack.rig import load_rig

RIG = load_rig()
CAMERAS = [c.model for c in (*RIG.cameras, RIG.onboard)]

cam_index = st.integers(0, len(CAMERAS) - 1)
fraction = st.floats(0.0, 1.0, allow_nan=False)


def pixel(m: CameraModel, fu: float, fv: float) -> np.ndarray:
    return np.array([[fu * (m.width - 1), fv * (m.height - 1)]])


@settings(max_examples=300, deadline=None)
@given(cam_index, fraction, fraction)
def test_undistort_then_distort_is_identity_over_the_image(ci, fu, fv):
    m = CAMERAS[ci]
    uv = pixel(m, fu, fv)
    back = m.normalized_to_pixels(m.pixels_to_normalized(uv))
    assert np.abs(back - uv).max() < 1e-6


@settings(max_examples=300, deadline=None)
@given(cam_index, fraction, fraction, st.floats(0.3, 20.0))
def test_rays_round_trip(ci, fu, fv, depth):
    m = CAMERAS[ci]
    uv = pixel(m, fu, fv)
    ray = m.rays(uv)
    assert abs(np.linalg.norm(ray) - 1) < 1e-12
    assert np.abs(m.project(ray * depth) - uv).max() < 1e-6


@settings(max_examples=200, deadline=None)
@given(cam_index, st.floats(-0.6, 0.6), st.floats(-0.45, 0.45), st.floats(0.5, 30.0))
def test_project_matches_cv2_projectPoints(ci, x, y, z):
    m = CAMERAS[ci]
    p = np.array([[x * z, y * z, z]])
    ours = m.project(p)
    theirs, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), m.K, m.dist)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-6


@settings(max_examples=200, deadline=None)
@given(cam_index, fraction, fraction)
def test_undistort_matches_cv2_undistortPoints(ci, fu, fv):
    m = CAMERAS[ci]
    uv = pixel(m, fu, fv)
    ours = m.undistort_pixels(uv)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    # OpenCV 5 folds undistortPointsIter into undistortPoints(criteria=...); 4.x has both
    undistort = getattr(cv2, "undistortPointsIter", None)
    if undistort is not None:
        theirs = undistort(uv.reshape(-1, 1, 2), m.K, m.dist, None, m.K, crit)
    else:
        theirs = cv2.undistortPoints(uv.reshape(-1, 1, 2), m.K, m.dist, R=None, P=m.K, criteria=crit)
    theirs = theirs.reshape(-1, 2)
    assert np.abs(ours - theirs).max() < 1e-6


def test_behind_camera_is_nan_and_not_in_image():
    m = CAMERAS[0]
    uv = m.project(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 2.0]]))
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()
    assert list(m.in_image(uv)) == [False, True]


def test_normalized_grid_matches_pointwise_undistortion():
    m = CAMERAS[0]
    g = m.normalized_grid()
    rng = np.random.default_rng(3)
    for _ in range(20):
        u, v = int(rng.integers(0, m.width)), int(rng.integers(0, m.height))
        assert np.abs(g[v, u] - m.pixels_to_normalized([[u, v]])[0]).max() < 1e-6


def test_grid_lookup_matches_newton_undistortion():
    m = CAMERAS[0]
    g = m.normalized_grid()
    rng = np.random.default_rng(5)
    uv = np.column_stack([rng.uniform(0, m.width - 1, 500), rng.uniform(0, m.height - 1, 500)])
    # the band between the outer pixel centres and the image edge (extrapolated from the outer cells)
    band = np.column_stack([rng.uniform(-0.5, 0.0, 50), rng.uniform(-0.5, m.height - 0.5, 50)])
    band = np.vstack([band, np.column_stack([rng.uniform(m.width - 1, m.width - 0.5, 50), rng.uniform(-0.5, m.height - 0.5, 50)]),
                      np.column_stack([rng.uniform(-0.5, m.width - 0.5, 50), rng.uniform(m.height - 1, m.height - 0.5, 50)]),
                      [[-0.5, -0.5], [m.width - 0.5, m.height - 0.5]]])
    uv = np.vstack([uv, band, [[-3.0, 10.0], [m.width + 2.0, 5.0]]])  # outside: Newton fallback
    for cam in (m, RIG.onboard.model):
        grid = g if cam is m else cam.normalized_grid()
        err = cam.normalized_to_pixels(cam.lookup_normalized(grid, uv)) - uv
        assert np.abs(err).max() < 1e-3  # float32 grid, bilinear: far below the centroid noise


def test_sphere_centre_from_its_silhouette_against_ray_sampling() -> None:
    """The silhouette of a sphere, sampled densely by rays on the normalised plane, has its area
    centroid where sphere_centre_normalized says: the centre's projection magnified by
    1 / (1 - r^2 / Z^2) (here 4e-5 .. 3e-4 of the radius from the principal point)."""
    from uavtrack.core.camera import sphere_centre_normalized

    rng = np.random.default_rng(11)
    for _ in range(4):
        C = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(1.5, 4.0)])
        r = 0.025
        c = C[:2] / C[2]
        g = np.linspace(-1.2 * r / C[2], 1.2 * r / C[2], 2001)
        X, Y = np.meshgrid(c[0] + g, c[1] + g)
        d = np.stack([X, Y, np.ones_like(X)], -1)
        hit = (d @ C) ** 2 - (d * d).sum(-1) * (C @ C - r * r) >= 0  # the ray meets the sphere
        centroid = np.array([X[hit].mean(), Y[hit].mean()])
        shift = np.linalg.norm(centroid - c)
        assert shift > 0.9 * np.linalg.norm(c) * r * r / C[2] ** 2  # the effect is there
        got = sphere_centre_normalized(centroid, [C[2]], r)[0]
        assert np.linalg.norm(got - c) < 0.01 * shift
    # unknown depth: unchanged
    assert np.array_equal(sphere_centre_normalized([[0.3, 0.2]], [np.nan], r), [[0.3, 0.2]])
