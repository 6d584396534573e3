"""Every lens model against OpenCV: plumb_bob and rational_polynomial against ``cv2.projectPoints`` /
``cv2.undistortPointsIter``, equidistant against ``cv2.fisheye``; rectified CameraInfo as ROS defines it."""

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from uavtrack.core.camera import DISTORTION_MODELS, CameraModel

CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)


def models() -> st.SearchStrategy[CameraModel]:
    """Random cameras of every model, with coefficients of the size real lenses have, kept only
    where the distortion is invertible over the image."""
    f = st.floats(250.0, 900.0)
    c = st.floats(-20.0, 20.0)
    small = st.floats(-2e-3, 2e-3)

    @st.composite
    def build(draw: st.DrawFn) -> CameraModel:
        kind = draw(st.sampled_from(sorted(DISTORTION_MODELS)))
        fx = draw(f)
        fy = fx * draw(st.floats(0.98, 1.02))
        if kind == "equidistant":
            d = [draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.05, 0.05)), draw(st.floats(-0.02, 0.02)),
                 draw(st.floats(-0.01, 0.01))]
        else:
            d = [draw(st.floats(-0.35, 0.1)), draw(st.floats(-0.05, 0.15)), draw(small), draw(small),
                 draw(st.floats(-0.03, 0.03))]
            if kind == "rational_polynomial":
                d += [draw(st.floats(-0.1, 0.3)), draw(st.floats(-0.05, 0.05)), draw(st.floats(-0.02, 0.02))]
        m = CameraModel.from_params(640, 480, fx, fy, 320 + draw(c), 240 + draw(c), d, kind)
        assume(m.radial_monotone())
        return m

    return build()


def _points_in_view(m: CameraModel, fu: float, fv: float, depth: float) -> np.ndarray:
    xy = m.pixels_to_normalized([[fu * (m.width - 1), fv * (m.height - 1)]])
    return np.column_stack([xy * depth, [depth]])


def _cv2_project(m: CameraModel, P: np.ndarray) -> np.ndarray:
    if m.fisheye:
        uv, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), m.K, m.dist)
    else:
        uv, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), m.K, m.dist)
    return uv.reshape(-1, 2)


def _cv2_undistort(m: CameraModel, uv: np.ndarray) -> np.ndarray:
    pts = uv.reshape(-1, 1, 2).astype(np.float64)
    if m.fisheye:
        return cv2.fisheye.undistortPoints(pts, m.K, m.dist, criteria=CRIT).reshape(-1, 2)
    it = getattr(cv2, "undistortPointsIter", None)  # OpenCV 5 folds it into undistortPoints(criteria=...)
    if it is not None:
        return it(pts, m.K, m.dist, None, None, CRIT).reshape(-1, 2)
    return cv2.undistortPoints(pts, m.K, m.dist, R=None, P=None, criteria=CRIT).reshape(-1, 2)


fraction = st.floats(0.0, 1.0)


@settings(max_examples=250, deadline=None)
@given(models(), fraction, fraction, st.floats(0.3, 30.0))
def test_projection_matches_opencv(m, fu, fv, depth):
    P = _points_in_view(m, fu, fv, depth)
    np.testing.assert_allclose(m.project(P), _cv2_project(m, P), atol=1e-6)


@settings(max_examples=250, deadline=None)
@given(models(), fraction, fraction)
def test_undistortion_matches_opencv_and_round_trips(m, fu, fv):
    uv = np.array([[fu * (m.width - 1), fv * (m.height - 1)]])
    xy = m.pixels_to_normalized(uv)
    np.testing.assert_allclose(m.normalized_to_pixels(xy), uv, atol=1e-7)
    theirs = _cv2_undistort(m, uv)
    # OpenCV's iterations stop short in the corners of strong lenses (plumb_bob ~1e-6; the
    # fisheye's beyond ~70 degrees off axis): where OpenCV's own answer reprojects onto the pixel
    # the two agree, and everywhere ours reprojects at least as well as OpenCV's
    err_ours = np.abs(m.normalized_to_pixels(xy) - uv).max()
    err_theirs = np.abs(m.normalized_to_pixels(theirs) - uv).max()
    assert err_ours <= max(err_theirs, 1e-7)
    if err_theirs < 1e-7:
        np.testing.assert_allclose(xy, theirs, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(models(), st.floats(-0.7, 0.7), st.floats(-0.5, 0.5))
def test_distortion_jacobian_matches_finite_differences(m, x, y):
    xy = np.array([[x, y]])
    e = 1e-6
    num = np.stack([(m.distort(xy + [e, 0]) - m.distort(xy - [e, 0])) / (2 * e),
                    (m.distort(xy + [0, e]) - m.distort(xy - [0, e])) / (2 * e)], axis=2)
    np.testing.assert_allclose(m._distort_jacobian(xy), num, atol=1e-6)


def test_equidistant_with_zero_coefficients_is_not_a_pinhole():
    m = CameraModel.from_params(640, 480, 300, 300, 320, 240, [0, 0, 0, 0], "equidistant")
    P = np.array([[1.0, 0.0, 1.0]])  # 45 degrees off axis: theta = pi/4 on the image, not tan = 1
    assert m.project(P)[0, 0] == pytest.approx(320 + 300 * np.pi / 4)
    assert m.pixels_to_normalized(m.project(P))[0] == pytest.approx([1.0, 0.0])


def test_wrong_coefficient_count_and_unknown_model_are_errors():
    with pytest.raises(ValueError, match="takes 4"):
        CameraModel.from_params(640, 480, 300, 300, 320, 240, [0.1, 0, 0, 0, 0.2], "equidistant")
    with pytest.raises(ValueError, match="unknown distortion model"):
        CameraModel.from_params(640, 480, 300, 300, 320, 240, [0.1], "kannala_brandt8")


def test_ros_camera_info_rectified_uses_P():
    K = [400, 0, 320, 0, 400, 240, 0, 0, 1]
    P = [380, 0, 310, 0, 0, 380, 235, 0, 0, 0, 1, 0]
    m = CameraModel.from_ros(640, 480, "plumb_bob", [0] * 5, K, P)  # a rectified image: D zero, P != K
    assert (m.fx, m.cx, m.cy) == (380, 310, 235)
    m = CameraModel.from_ros(640, 480, "plumb_bob", [0.1, 0, 0, 0, 0], K, P)  # raw: K and D
    assert (m.fx, m.cx) == (400, 320)
    with pytest.raises(ValueError, match="uncalibrated"):
        CameraModel.from_ros(640, 480, "plumb_bob", [0] * 5, [0] * 9, None)


def test_every_stage_runs_on_every_lens_model(tmp_path):
    """A lab whose ext1 is rational_polynomial and whose ext2 and onboard camera are fisheyes
    (equidistant): rendered, tracked, odometry and fusion as on the plain lab."""
    import tomllib

    from sim.record import record
    from sim.scenarios import load_scenario
    from uavtrack.config import dump_toml
    from uavtrack.replay import ReplayOptions, replay
    from uavtrack.report import compute, load_run
    from uavtrack.rig import DEFAULT_RIG, load_rig

    d = tomllib.loads(DEFAULT_RIG.read_text())
    c = d["cameras"]
    c[0].update(distortion_model="rational_polynomial", distortion=[-0.1, 0.05, 5e-4, -3e-4, 0.002, 0.15, 0.01, 0.002])
    c[1].update(distortion_model="equidistant", distortion=[0.02, -0.01, 0.003, -0.001], fx=330.0, fy=330.0)
    d["onboard"].update(distortion_model="equidistant", distortion=[0.03, -0.005, 0.0, 0.0], fx=300.0, fy=300.0)
    rig_path = tmp_path / "lenses.toml"
    rig_path.write_text(dump_toml(d))
    log, out = tmp_path / "lenses.mcap", tmp_path / "run.mcap"
    record(load_scenario("hover", duration=2.0), load_rig(rig_path), 1, log, progress=False)
    replay(log, out, ReplayOptions(progress=False, workers=False))
    m = compute(load_run(out))
    for source, limit in (("rig", 1.0e-3), ("odometry", 1.5e-3), ("fused", 1.0e-3)):
        got = m["sources"][source]
        assert got["availability_pct"] > 95, (source, got["availability_pct"])
        assert got["phases"]["all"]["pos_rmse_m"] < limit, (source, got["phases"]["all"]["pos_rmse_m"])
