"""The sphere-model centroid (core/spherefit.py): its Jacobian against finite differences, its
centres on markers rendered by an independent supersampled renderer (Lambertian sphere with a
Blinn-Phong highlight in linear light, optics blur, sRGB, 4:2:0 JPEG by OpenCV) against the truth
and against the coverage centroid, and the JPEG sampling read from the bitstream."""

import cv2
import numpy as np
import pytest

from uavtrack.adapters.jpeg import JpegImage, chroma_subsampled, encode_jpeg
from uavtrack.core.camera import linear_to_srgb, srgb_to_linear
from uavtrack.core.detect import ColourSpec, detect_blobs, refine_spheres
from uavtrack.core.spherefit import N_PARAMS, _residuals, geometry, patch_origin
from uavtrack.errors import RigError
from uavtrack.rig import load_rig

ALBEDO_RGB = np.array([30.0, 70.0, 220.0])  # a blue marker (sRGB codes)
BG_RGB = np.array([140.0, 135.0, 130.0])


def render_marker(c: np.ndarray, R: float, rng: np.random.Generator, size: int = 40, ss: int = 8,
                  highlight: float = 0.6) -> np.ndarray:
    """(size, size, 3) BGR uint8: a sphere of image radius R at c (pixel centres at integers),
    overhead light plus a sun highlight up and to the left, supersampled ss x ss, blurred by a
    0.6 px Gaussian in linear light, sRGB-encoded, read noise 1.5 DN."""
    n = size * ss
    g = (np.arange(n) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(g, g)
    dx, dy = (X - c[0]) / R, (Y - c[1]) / R
    r2 = dx**2 + dy**2
    inside = r2 < 1.0
    nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    normal = np.stack([dx, -dy, nz], -1)  # x right, y up, z toward the camera
    light = np.array([-0.4, 0.5, 0.77]) / np.linalg.norm([-0.4, 0.5, 0.77])
    shade = 0.6 + 0.4 * np.clip(normal @ light, 0, None)
    half = (light + [0, 0, 1.0]) / np.linalg.norm(light + [0, 0, 1.0])
    spec = highlight * np.clip(normal @ half, 0, None) ** 60
    alb = 255.0 * srgb_to_linear(ALBEDO_RGB / 255.0)
    bg = 255.0 * srgb_to_linear(BG_RGB / 255.0)
    lin = np.where(inside[..., None], alb * shade[..., None] + 255.0 * spec[..., None], bg)
    lin = lin.reshape(size, ss, size, ss, 3).mean(axis=(1, 3))
    lin = cv2.GaussianBlur(lin, (0, 0), 0.6)
    lin = lin + rng.normal(0.0, 1.5, lin.shape)
    return np.clip(np.round(255.0 * linear_to_srgb(np.clip(lin, 0, 255) / 255.0)), 0, 255).astype(np.uint8)[..., ::-1]


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(3)
    img = render_marker(np.array([20.3, 19.6]), 3.0, rng)
    x0, y0 = patch_origin(20.3, 19.6, 6)
    for c420 in (False, True):
        g = geometry(img[None, y0:y0 + 14, x0:x0 + 14], np.array([[x0, y0]]), np.ones((1, 14, 14), bool), True, c420)
        p = np.array([[20.2, 19.7, 2.9, 0.8, 10.0, 20.0, 150.0, 0.1, -0.2, 60.0, 55.0, 50.0,
                       0.5, -0.3, 0.2, 0.1, 0.4, -0.2, 80.0, -0.3, -0.4]])
        r, J = _residuals(p, g, True)
        for k in range(N_PARAMS):
            h = 1e-6 * max(1.0, abs(p[0, k]))
            pp, pm = p.copy(), p.copy()
            pp[0, k] += h
            pm[0, k] -= h
            num = (_residuals(pp, g, False)[0] - _residuals(pm, g, False)[0]) / (2 * h)
            assert np.allclose(J[0, :, k], num[0], rtol=1e-4, atol=1e-5 * np.abs(num).max() + 1e-8), k


@pytest.mark.parametrize("jpeg", [False, True])
def test_sphere_centroid_beats_coverage_on_an_independent_render(jpeg: bool) -> None:
    """Sub-pixel placements of a 3 px marker with a highlight: the sphere model's error is below
    the coverage centroid's, and its bias (the highlight's pull) is gone."""
    rng = np.random.default_rng(11)
    col = ColourSpec("blue", ALBEDO_RGB[::-1].copy(), np.array([105, 120, 50]), np.array([128, 255, 255]))
    lut = 255.0 * srgb_to_linear(np.arange(256) / 255.0)
    e_cov, e_sph = [], []
    for _ in range(24):
        c = np.array([19.0, 20.0]) + rng.uniform(0, 1, 2)
        img = render_marker(c, 3.0, rng)
        if jpeg:
            data = encode_jpeg(img, 85, "420", False)
            assert chroma_subsampled(data)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        bl = detect_blobs(img, [col], noise_sigma=1.5, linear=lut)
        assert len(bl) == 1
        sp = refine_spheres([(img, (0, 0), bl)], {"blue": col}, [lut], [jpeg])[0]
        e_cov.append(bl[0].uv - c)
        e_sph.append(sp[0].uv - c)
    e_cov, e_sph = np.array(e_cov), np.array(e_sph)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, 1))))  # noqa: E731
    assert rms(e_sph) < 0.8 * rms(e_cov)
    assert np.linalg.norm(e_sph.mean(0)) < 0.5 * np.linalg.norm(e_cov.mean(0))
    assert rms(e_sph) < (0.15 if jpeg else 0.06)


def test_chroma_sampling_is_read_from_the_bitstream() -> None:
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    for s, want in (("444", False), ("422", False), ("420", True)):
        for restart in (False, True):
            assert chroma_subsampled(encode_jpeg(img, 90, s, restart)) is want
            assert JpegImage(encode_jpeg(img, 90, s, restart)).chroma_420 is want
    assert not chroma_subsampled(encode_jpeg(img[..., 0], 90))
    assert not chroma_subsampled(b"\xff\xd8\xff")
    assert not chroma_subsampled(b"not a jpeg")


def test_the_rig_file_chooses_the_centroid(tmp_path) -> None:
    text = open("rigs/lab.toml").read()
    assert all(c.centroid == "coverage" for c in load_rig("rigs/lab.toml").cameras)
    p = tmp_path / "r.toml"
    p.write_text(text.replace('name = "ext1"', 'name = "ext1"\ncentroid = "sphere"', 1))
    assert [c.centroid for c in load_rig(p).cameras][:2] == ["sphere", "coverage"]
    p.write_text(text.replace('name = "ext1"', 'name = "ext1"\ncentroid = "blob"', 1))
    with pytest.raises(RigError, match="centroid"):
        load_rig(p)


def test_the_tracker_runs_on_sphere_centroids(cruise_log) -> None:
    """End to end on lab.toml's 4 s cruise (JpegImage frames, ROI search): every camera on the
    sphere model tracks as the coverage centroid does, within a millimetre-level bound."""
    import dataclasses

    from uavtrack.core.metrics import pose_errors
    from uavtrack.logformat import frame_sets_of, load_rig_from_log, load_truth
    from uavtrack.tracking import RigTracker

    rig = load_rig_from_log(cruise_log)
    truth = load_truth(cruise_log)
    rmse = {}
    for mode in ("coverage", "sphere"):
        r = dataclasses.replace(rig, cameras=[dataclasses.replace(c, centroid=mode) for c in rig.cameras])
        tr = RigTracker(r)
        est = [tr.process(t, {k: JpegImage(v) for k, v in imgs.items()}, stamps)
               for t, imgs, stamps in frame_sets_of(cruise_log, r)]
        ok = [e for e in est if e.valid]
        assert len(ok) >= 0.95 * len(est)
        e = pose_errors(np.array([x.T_world_body for x in ok]),
                        np.array([truth.T_world_body[truth.index_at(x.t_ns)] for x in ok]))
        rmse[mode] = float(np.sqrt(np.mean(np.sum(e["pos"] ** 2, 1))))
    assert rmse["sphere"] < 1.5e-3 and rmse["sphere"] < 1.5 * rmse["coverage"], rmse


def test_degenerate_patches_keep_their_blobs() -> None:
    """A flat image, a saturated one and a blob at the border: no exception, no NaN; a blob the
    fit cannot place keeps its coverage centroid."""
    from uavtrack.core.detect import Blob

    col = ColourSpec("blue", ALBEDO_RGB[::-1].copy(), np.array([105, 120, 50]), np.array([128, 255, 255]))
    lut = 255.0 * srgb_to_linear(np.arange(256) / 255.0)
    for fill in (0, 128, 255):
        img = np.full((40, 40, 3), fill, np.uint8)
        blobs = [Blob("blue", np.array([20.2, 19.7]), np.eye(2) * 0.01, 20.0, 20, 2.5),
                 Blob("blue", np.array([1.0, 1.0]), np.eye(2) * 0.01, 20.0, 20, 2.5)]
        for c420 in (False, True):
            out = refine_spheres([(img, (0, 0), blobs)], {"blue": col}, [lut], [c420])[0]
            assert len(out) == 2 and all(np.all(np.isfinite(b.uv)) for b in out)
            assert np.array_equal(out[1].uv, blobs[1].uv)  # its patch leaves the image
            assert np.linalg.norm(out[0].uv - blobs[0].uv) <= 1.0
