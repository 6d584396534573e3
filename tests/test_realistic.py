"""The realistic camera (sim/sensor.py, rigs/lab_realistic.toml) and what the pipeline does about it:
the sensor model against its definitions, the renderer's highlights and propellers, and the
detector's centroids on isolated spheres rendered through it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.render import ExternalRenderer
from sim.sensor import Sensor
from uavtrack.core.camera import linear_to_srgb, srgb_to_linear
from uavtrack.adapters.jpeg import encode_jpeg
from uavtrack.core.detect import ColourSpec, detect_blobs
from uavtrack.frames import make_T, transform_points
from uavtrack.rig import load_rig

REALISTIC = Path(__file__).resolve().parent.parent / "rigs" / "lab_realistic.toml"


@given(st.floats(0.0, 1.0))
def test_srgb_curve_round_trips(x: float) -> None:
    # the standard constants meet at 0.04045 to ~1e-7 (the curve is continuous to that)
    assert float(linear_to_srgb(srgb_to_linear(x))) == pytest.approx(x, abs=1e-6)


def _camera(**kw):
    cam = load_rig(REALISTIC).cameras[0]
    return dataclasses.replace(cam, **kw)


def test_noiseless_sensor_reproduces_its_input() -> None:
    """No blur, vignetting or noise: linearising then exposing gives the image back (to 1 DN)."""
    cam = _camera(psf_sigma_px=0.0, vignetting=0.0, full_well_e=0.0, noise_sigma=0.0)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    sen = Sensor(cam, img.shape, rng)
    out = sen.expose(sen.blur(sen.linear(img)), 1.0, rng)
    assert np.abs(out.astype(int) - img).max() <= 1


def test_shot_noise_and_vignetting_follow_their_definitions() -> None:
    """A flat field: the variance at each level is signal / full well (of full scale) plus read
    noise, measured in linear light; the corner loses `vignetting` of the centre's light."""
    fw, read = 4000.0, 1.0
    cam = _camera(psf_sigma_px=0.0, vignetting=0.3, full_well_e=fw, noise_sigma=read, gamma="none")
    rng = np.random.default_rng(5)
    sen = Sensor(cam, (480, 640), rng)
    for level in (30.0, 120.0):
        frames = np.array([sen.expose(np.full((480, 640), level, np.float32), 1.0, rng).astype(float) for _ in range(30)])
        centre = frames[:, 200:280, 280:360]
        var = centre.var(axis=0).mean()
        want = level * 255.0 / fw + read**2 + 1 / 12  # + quantisation
        assert var == pytest.approx(want, rel=0.1)
    flat = sen.expose(np.full((480, 640), 200.0, np.float32), 1.0, rng, noise_scale=0.0).astype(float)
    m = cam.model
    corner = max((0, 0), (0, 639), (479, 0), (479, 639), key=lambda p: (p[1] - m.cx) ** 2 + (p[0] - m.cy) ** 2)
    assert flat[corner] / flat[int(round(m.cy)), int(round(m.cx))] == pytest.approx(0.7, abs=0.01)


def _isolated(spec: float, gamma: str = "srgb"):
    """The realistic rig with nothing but the markers over a uniform grey wall (no body, arms,
    propellers or noise): the detector's errors are its own."""
    base = load_rig(REALISTIC)
    v = dataclasses.replace(base.vehicle, propellers=(), arm_radius=0.0, body_radii=np.full(3, 1e-3))
    cams = tuple(dataclasses.replace(c, full_well_e=0.0, noise_sigma=0.0, vignetting=0.0, gamma=gamma)
                 for c in base.cameras)
    rig = dataclasses.replace(base, vehicle=v, specular=spec, cameras=cams)
    cam = rig.cameras[0]
    return rig, cam, ExternalRenderer(rig, cam, np.full((480, 640, 3), 140, np.uint8), np.random.default_rng(1))


def _centroid_errors(rig, cam, ren, n: int, linearise: bool = True, jpeg: str | None = None) -> np.ndarray:
    rng = np.random.default_rng(11)
    errs = []
    for k in range(n):
        T = make_T(np.eye(3), np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(0.5, 2.0)]))
        img, truth = ren.render([T], 1.0, False, np.random.default_rng(k))
        if jpeg:
            img = cv2.imdecode(np.frombuffer(encode_jpeg(img, 85, jpeg, False), np.uint8), cv2.IMREAD_COLOR)
        uv = cam.model.project_world(cam.T_cam_parent, transform_points(T, rig.vehicle.marker_positions_body))
        for i, mk in enumerate(rig.vehicle.markers):
            if truth[i].visible_fraction < 0.999 or not truth[i].in_frame:
                continue
            c = rig.colours[mk.colour]
            x, y = np.round(uv[i]).astype(int)
            bl = detect_blobs(img, [ColourSpec(mk.colour, c.rgb[::-1].astype(float), c.hsv_min, c.hsv_max)],
                              roi=(x - 12, y - 12, x + 13, y + 13), linear=cam.linear_lut if linearise else None)
            if bl:
                errs.append(min((b.uv - uv[i] for b in bl), key=np.linalg.norm))
    return np.array(errs)


def test_highlights_render_and_the_detector_stays_near_the_centre() -> None:
    """With the sun's highlight the spheres get brighter in their upper part (a white, saturated
    spot); the detector, mixing in linear light and filling the highlight's hole, keeps its
    centroid within 0.2 px RMS and 0.12 px of bias of the projected centre (measured 0.13 / 0.07;
    without the highlight 0.09 / 0.00: `python benchmarks/jpeg_centroids.py` has the figures on
    whole flights)."""
    rig, cam, ren = _isolated(0.6)
    rig0, _, ren0 = _isolated(0.0)
    T = make_T(np.eye(3), np.array([0.5, 0.3, 1.2]))
    a, _ = ren.render([T], 1.0, False, np.random.default_rng(0))
    b, _ = ren0.render([T], 1.0, False, np.random.default_rng(0))
    assert (a.astype(int) - b).max() > 60 and (a.astype(int) - b).min() >= -1  # highlights only add light
    e = _centroid_errors(rig, cam, ren, 60)
    assert len(e) > 150
    assert np.sqrt(np.mean(np.sum(e**2, 1))) < 0.2 and np.abs(e.mean(0)).max() < 0.12


def test_propeller_discs_veil_without_hiding() -> None:
    """A translucent propeller disc over a marker dims it but leaves it visible (its truth keeps
    it visible), and the arms are rendered in the airframe's colour."""
    rig = load_rig(REALISTIC)
    rig = dataclasses.replace(rig, specular=0.0, cameras=tuple(dataclasses.replace(c, noise_sigma=0.0, full_well_e=0.0)
                                                               for c in rig.cameras))
    cam = rig.cameras[0]
    ren = ExternalRenderer(rig, cam, np.full((480, 640, 3), 200, np.uint8), np.random.default_rng(1))
    bare = dataclasses.replace(rig, vehicle=dataclasses.replace(rig.vehicle, propellers=(), arm_radius=0.0))
    ren0 = ExternalRenderer(bare, cam, np.full((480, 640, 3), 200, np.uint8), np.random.default_rng(1))
    T = make_T(np.eye(3), np.array([0.0, 0.0, 1.0]))
    a, ta = ren.render([T], 1.0, False, np.random.default_rng(0))
    b, tb = ren0.render([T], 1.0, False, np.random.default_rng(0))
    assert [t.visible_fraction for t in ta] == pytest.approx([t.visible_fraction for t in tb], abs=0.05)
    luma = np.array([0.114, 0.587, 0.299])
    darker = (b.astype(float) - a) @ luma
    assert (darker > 20).sum() > 200  # discs and arms over the bright wall
    assert darker.min() >= -25  # only where an arm's dark grey is brighter than a blue marker
