"""``uavtrack calibrate``: the external cameras' poses (and optionally focal lengths) from a wand log.

1. **Wand observations**: every ``stride``-th image of each external camera is decoded and its
   blobs of the wand's colours detected (the tracker's detector, linear light when the camera
   says so); the wand is the combination that is collinear with the right spacing ratios
   (:func:`uavtrack.core.wand.pick_wand`), in ideal (undistorted) pixels through the start rig's
   lens model. Images are grouped into frames by stamp.
2. **Checks before the solve** (one line each): a camera that never sees the wand (its count; or
   ``--skip-unseen`` keeps its start pose), wand spacing unlike the one given (the spacing measured
   from the start rig), degenerate motion (the wand's directions span a plane: too few
   orientations), start-rig camera names missing from the log.
3. **Bundle adjustment** (:mod:`uavtrack.adapters.gtsam_calib`): from the start rig's poses (a
   start rig without extrinsics: from pairwise essential matrices of the wand points, scaled by
   its length, :func:`essential_initialisation`),
   Huber loss; the worst ``prune`` share of each camera's observations dropped and the problem solved
   again (Caliscope's scheme); with ``intrinsics`` the focal lengths and principal points are free
   and the ideal pixels are recomputed with them before a final solve.
   Unsynchronised cameras (stamps that differ within a frame) and rolling shutters (each marker
   exposed at its row's time, ``Camera.line_delay_s``): each observation is moved to its
   frame's time (the mean of its images' stamps) along its own image track (velocity and
   acceleration from its camera's track: :func:`image_velocities`; where that is not known, at a gap or a jump between floor
   placements, the observation is not used), from its stamp less its camera's constant stamp
   error, which the residuals along the velocities estimate at each bias iteration (zero mean
   over the cameras; reported with its sigma).
4. **World frame from the ground frame**: the last run (up to four) of still placements of the wand
   at right angles: on the floor along x with its first marker over the origin, along y, and
   along x and y further out (:func:`uavtrack.core.wand.ground_frame`).
5. **Outputs**: a complete rig file (the start rig with the calibrated cameras), an OpenCV
   FileStorage YAML per camera, and the report (per camera: observations, reprojection RMS, image
   coverage, pose standard deviation relative to the anchor camera; wand-length error statistics).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from uavtrack.errors import UavtrackError
from uavtrack.rig import Rig

Array = NDArray[np.float64]
MIN_OBSERVATIONS = 40
# the rod-aware centroid (core/detect.refine_centroid's band) needs a marker image with an interior to
# fit its shading on: smaller ones keep the rod's pull, which the wand's lengths turn into the rig's
# scale (a far camera seeing markers ~2 px in radius: +230-300 ppm on benchmarks/calibration.py)
SMALL_MARKER_PX = 3.0
# the share of a camera's image (8 x 6 cells) the wand must cover for its distortion to be refined
# without a warning: on synthetic waves (tests/test_lensfit.py) 62-77 % gave 0.05-0.08 px of
# projection error over the whole image, 27-33 % 0.16-0.32 px
LENS_COVER_PCT = 60.0


class CalibrationError(UavtrackError):
    """A wand log or start rig that cannot be calibrated (one line)."""


@dataclass(frozen=True)
class Wand:
    names: tuple[str, ...]
    colours: tuple[str, ...]
    offsets: Array  # (M,) [m] along the wand
    marker_radius: float
    stick_radius: float | None = None  # the rod's [m]; None: not known (at most 0.4 x marker_radius)

    @property
    def stick_ratio(self) -> float:
        """The rod's radius over the markers' (how wide a band its crossing of an outline takes)."""
        return 0.4 if self.stick_radius is None else self.stick_radius / self.marker_radius


def wand_from_meta(meta: dict[str, str], source: str) -> Wand:
    """The wand a recording declares (metadata ``wand`` = ``name:colour:offset;...``)."""
    text = meta.get("wand", "")
    if not text:
        raise CalibrationError(f"{source}: no wand in the log's metadata (record one with "
                               f"`uavtrack sim record --scenario wand`, or give --wand FILE.toml)")
    parts = [p.split(":") for p in text.split(";") if p]
    try:
        return Wand(tuple(p[0] for p in parts), tuple(p[1] for p in parts), np.array([float(p[2]) for p in parts]),
                    float(meta.get("wand_marker_radius", "0.025")),
                    float(meta["wand_stick_radius"]) if "wand_stick_radius" in meta else None)
    except (IndexError, ValueError):
        raise CalibrationError(f"{source}: unreadable wand metadata {text!r}") from None


def wand_from_toml(path: str | Path) -> Wand:
    """A ``[wand]`` table as a scenario file has it (markers: name, colour, offset; marker_radius,
    stick_radius)."""
    from uavtrack.config import Table, load_toml

    data = load_toml(path, CalibrationError)
    root = Table(data, str(path), "", CalibrationError)
    wt = root.table("wand")
    mk = wt.tables("markers", min_count=3)
    return Wand(tuple(m.string("name") for m in mk), tuple(m.string("colour") for m in mk),
                np.array([m.number("offset", min=0.0) for m in mk]), wt.number("marker_radius", 0.025, positive=True),
                wt.number("stick_radius", 0.4 * wt.number("marker_radius", 0.025, positive=True), min=0.0))


# -- 1. observations --------------------------------------------------------------------------------
_DET: dict[str, Any] = {}


def _det_init(rig_text: str, colours: tuple[str, ...], offsets: Array, stick_ratio: float,
              backgrounds: list[NDArray[np.uint8] | None]) -> None:
    import cv2

    from uavtrack.core.detect import ColourSpec
    from uavtrack.rig import rig_from_text

    cv2.setNumThreads(1)
    rig = rig_from_text(rig_text)
    _DET["rig"] = rig
    _DET["offsets"] = offsets
    _DET["stick_ratio"] = stick_ratio
    _DET["backgrounds"] = backgrounds
    _DET["colours"] = [ColourSpec(c, rig.colours[c].rgb[::-1].astype(float), rig.colours[c].hsv_min,
                                  rig.colours[c].hsv_max) for c in colours]


def _det_task(item: tuple[int, int, bytes]) -> tuple[int, int, Array | None]:
    """The wand in one image: (camera index, stamp, (M, 3) its markers' distorted pixels and
    equivalent radii, or None where it is not found unambiguously)."""
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.core.detect import detect_blobs_coarse_to_fine, refine_centroid, segment_blobs
    from uavtrack.core.wand import pick_wand

    ci, t_ns, jpeg = item
    rig: Rig = _DET["rig"]
    cam = rig.cameras[ci]
    img = decode_jpeg(jpeg)
    if img is None or img.ndim != 3:
        return ci, t_ns, None  # a corrupt frame: no wand in it
    blobs = detect_blobs_coarse_to_fine(img, _DET["colours"], noise_sigma=cam.noise_sigma, linear=cam.linear_lut)
    cands = [np.array([[*b.uv, b.radius] for b in blobs if b.colour == c.name]).reshape(-1, 3) for c in _DET["colours"]]
    ideal = [cam.model.undistort_pixels(c[:, :2]) for c in cands]
    P = pick_wand(ideal, _DET["offsets"])
    if P is None:
        return ci, t_ns, None
    i = [int(np.argmin(np.linalg.norm(ideal[k] - P[k], axis=1))) for k in range(len(P))]
    B = np.array([cands[k][i[k]] for k in range(len(P))])
    # each marker's centroid again, against the camera's static background and with the rod's
    # crossings of its outline given coverage from the marker's own light (refine_centroid's band):
    # the rod's direction in the image, a half-width of 0.4 of the marker's image radius (or the
    # declared rod's proportion where larger) and one pixel of fringe (a rod thins toward the
    # wand's ends and wobbles in the image; a wider band costs little)
    d = B[-1, :2] - B[0, :2]
    d /= max(float(np.linalg.norm(d)), 1e-9)
    for k, c in enumerate(_DET["colours"]):
        u, v, rad = B[k]
        pad = int(np.ceil(rad)) + 4
        sg = segment_blobs(img, [c], roi=(int(u) - pad, int(v) - pad, int(u) + pad + 2, int(v) + pad + 2),
                           noise_sigma=cam.noise_sigma, linear=cam.linear_lut)
        if sg is None or not sg.masks:
            return ci, t_ns, None
        best = None
        for m, (x0, y0) in zip(sg.masks, sg.corners):
            ys, xs = np.nonzero(m)
            dist = np.hypot(xs.mean() + x0 + sg.offset[0] - u, ys.mean() + y0 + sg.offset[1] - v)
            if best is None or dist < best[0]:
                best = (dist, m, x0 + sg.offset[0], y0 + sg.offset[1])
        b = refine_centroid(img, best[1], best[2], best[3], c, noise_sigma=cam.noise_sigma, linear=cam.linear_lut,
                            band=(d, max(0.4, _DET["stick_ratio"]) * rad + 1.0), background=_DET["backgrounds"][ci])
        if b is None or np.hypot(*(b.uv - B[k, :2])) > 1.0:
            return ci, t_ns, None
        B[k, :2] = b.uv
    return ci, t_ns, B


@dataclass
class Observations:
    """Wand observations: ``t_ns`` (F,) frame stamps; ``uv`` (C, F, M, 2) distorted pixels (NaN
    where not seen); ``images`` (C,) images examined per camera; ``t_cam`` (C, F) each image's own
    stamp [ns] (-1 where the camera has none in the frame: unsynchronised cameras differ); ``radius``
    (C, F, M) the blobs' equivalent radii [px] (NaN where not seen)."""

    t_ns: NDArray[np.int64]
    uv: Array
    images: NDArray[np.int_]
    t_cam: NDArray[np.int64] | None = None
    radius: Array | None = None


def observe(path: str | Path, rig: Rig, wand: Wand, stride: int = 2, workers: int | None = None,
            progress: bool = True) -> Observations:
    """Detect the wand in every ``stride``-th image of each external camera of ``rig``."""
    import multiprocessing as mp

    from tqdm import tqdm

    from uavtrack.logformat import iter_images
    from uavtrack.procs import os_threads

    names = [c.name for c in rig.cameras]
    seen_count = {n: 0 for n in names}

    def items():
        for im in iter_images(path, set(names)):
            k = seen_count[im.camera]
            seen_count[im.camera] += 1
            if k % stride == 0:
                yield names.index(im.camera), im.t_ns, im.jpeg

    backgrounds = static_backgrounds(path, names)
    per: dict[int, dict[int, Array]] = {}
    n_img = np.zeros(len(names), int)
    ctx = mp.get_context("fork" if os_threads() == 1 else "spawn")
    nw = workers or min(2, os.cpu_count() or 1)
    with ctx.Pool(nw, initializer=_det_init, initargs=(rig.text, wand.colours, wand.offsets, wand.stick_ratio,
                                                                  backgrounds)) as pool, \
            tqdm(desc="wand: detecting", unit="image", disable=not progress, leave=False) as bar:
        for ci, t_ns, B in pool.imap(_det_task, items(), chunksize=8):
            bar.update(1)
            n_img[ci] += 1
            if B is None:
                continue
            # distorted pixels (the ideal ones are recomputed with refined intrinsics later); markers
            # whose images touch (the wand pointing at the camera) bias each other's centroids
            gap = np.linalg.norm(B[:, None, :2] - B[None, :, :2], axis=2) - (B[:, None, 2] + B[None, :, 2])
            if np.min(gap + np.eye(len(B)) * 1e9) < 3.0:
                continue
            per.setdefault(t_ns, {})[ci] = B
    if not per:
        raise CalibrationError(f"{path}: the wand was found in no image (colours {', '.join(wand.colours)})")
    frames = _frames(sorted(per), 1e9 / max(c.rate_hz for c in rig.cameras))
    uv = np.full((len(names), len(frames), len(wand.offsets), 2), np.nan)
    radius = np.full(uv.shape[:3], np.nan)
    t_out = np.empty(len(frames), np.int64)
    t_cam = np.full((len(names), len(frames)), -1, np.int64)
    for f, stamps in enumerate(frames):
        t_out[f] = stamps[0]
        for t in stamps:
            for ci, P in per[t].items():
                uv[ci, f], radius[ci, f] = P[:, :2], P[:, 2]
                t_cam[ci, f] = t
    return Observations(t_out, uv, n_img, t_cam, radius)


def static_backgrounds(path: str | Path, names: list[str], every: int = 40, min_samples: int = 7
                       ) -> list[NDArray[np.uint8] | None]:
    """Each camera's view without the wand: the per-pixel median of every ``every``-th image
    (the wand covers any one pixel in few of them; the cameras stand still while it is waved).
    None for a camera with fewer than ``min_samples`` images sampled. The centroids then mix each
    pixel with its own background (``refine_centroid``'s ``background``)."""
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.logformat import iter_images

    samples: dict[str, list[NDArray[np.uint8]]] = {n: [] for n in names}
    count = {n: 0 for n in names}
    for im in iter_images(path, set(names)):
        count[im.camera] += 1
        if count[im.camera] % every == 1:
            img = decode_jpeg(im.jpeg)
            if img is not None and img.ndim == 3 and (not samples[im.camera] or img.shape == samples[im.camera][0].shape):
                samples[im.camera].append(img)
    return [np.median(np.stack(samples[n]), axis=0).astype(np.uint8) if len(samples[n]) >= min_samples else None
            for n in names]


def _frames(stamps: list[int], period_ns: float) -> list[list[int]]:
    """Stamps grouped into frames: a new frame where a stamp is more than half a period after the
    frame's first."""
    out: list[list[int]] = []
    for t in stamps:
        if out and t - out[-1][0] < period_ns / 2:
            out[-1].append(t)
        else:
            out.append([t])
    return out


# -- 2-5. the solve ----------------------------------------------------------------------------------
@dataclass
class Calibration:
    rig: Rig  # the calibrated rig
    report: dict = field(default_factory=dict)
    ground_found: bool = True


def _triangulate(T_cal_cam: Array, K: Array, ideal: Array, min_views: int = 2) -> tuple[Array, NDArray[np.bool_]]:
    """Wand points (F, M, 3) by linear triangulation from the cameras that see them (ideal pixels
    (C, F, M, 2)); ok (F, M) where at least ``min_views`` saw it."""
    from uavtrack.core.triangulate import triangulate_many
    from uavtrack.frames import invert_T

    C, F, M = ideal.shape[:3]
    T_cam_cal = np.array([invert_T(T) for T in T_cal_cam])
    xy = (ideal - K[:, None, None, :2, 2]) / np.array([K[:, 0, 0], K[:, 1, 1]]).T[:, None, None, :]
    seen = np.all(np.isfinite(xy), axis=3)
    P = np.full((F, M, 3), np.nan)
    ok = seen.sum(0) >= min_views
    if np.any(ok):  # the linear step only (iterations=0), equal weights: all points at once
        pts = np.transpose(np.nan_to_num(xy), (1, 2, 0, 3))[ok]  # (n, C, 2)
        P[ok] = triangulate_many(T_cam_cal, pts, np.broadcast_to(np.eye(2), pts.shape + (2,)),
                                 np.transpose(seen, (1, 2, 0))[ok], iterations=0)[0]
    return P, ok


def calibrate(obs: Observations, start: Rig, wand: Wand, intrinsics: bool = False, prune: float = 0.025,
              skip_unseen: bool = False, max_frames: int = 900, sigma_px: float = 0.25,
              start_table: dict | None = None, progress: Callable[[str], None] | None = None,
              bias_iterations: int = 3, initialise: bool = False, distortion: bool = True) -> Calibration:
    """Calibrate the external cameras of ``start`` from wand observations (the module docstring).
    ``initialise``: the start rig has no extrinsics: the cameras' first poses come from pairwise
    essential matrices of the wand points (:func:`essential_initialisation`). With ``intrinsics``
    and ``distortion`` every distortion coefficient is refined too, with the lenses' K and the
    poses, the points eliminated (:func:`uavtrack.core.lensfit.fit_lenses`), before the bundle
    adjustment's iterations."""
    from uavtrack.adapters.gtsam_calib import bundle_adjust
    from uavtrack.core.camera import sphere_centre_normalized
    from uavtrack.core.lensfit import distorted_shift, fit_lenses
    from uavtrack.core.wand import ground_frame, static_segments, wand_lengths
    from uavtrack.frames import invert_T

    say = progress or (lambda s: None)
    names = [c.name for c in start.cameras]
    C, F, M = obs.uv.shape[:3]
    counts = np.all(np.isfinite(obs.uv), axis=(2, 3)).sum(1)
    unseen = [(n, int(k)) for n, k in zip(names, counts) if k < MIN_OBSERVATIONS]
    if unseen and not skip_unseen:
        raise CalibrationError("cameras that barely see the wand: " + ", ".join(f"{n} ({k} frames)" for n, k in unseen)
                               + f" (at least {MIN_OBSERVATIONS} needed): calibrate the others with --skip-unseen, or stop")
    active = [i for i, k in enumerate(counts) if k >= MIN_OBSERVATIONS]
    if len(active) < 2:
        raise CalibrationError("fewer than two cameras see the wand: nothing to calibrate")
    models = [c.model for c in start.cameras]  # the lenses: their distortion refined with ``distortion``
    K = np.array([m.K for m in models])

    depth: Array | None = None  # (C, F, M) each marker's depth in each camera [m], once triangulated

    def ideal_of(K_now: Array) -> Array:
        """Ideal pixels of the markers' centres: undistorted, and each silhouette's centroid moved
        to its sphere's projected centre (``sphere_centre_normalized``) once the depths are known."""
        out = np.full_like(obs.uv, np.nan)
        for c in range(C):
            m = models[c]
            m_now = replace(m, K=K_now[c])
            sel = np.all(np.isfinite(obs.uv[c]), axis=2)
            if np.any(sel):
                xy = m_now.pixels_to_normalized(obs.uv[c][sel])
                if depth is not None:
                    xy = sphere_centre_normalized(xy, depth[c][sel], wand.marker_radius)
                out[c][sel] = xy * K_now[c, [0, 1], [0, 1]] + K_now[c, :2, 2]
        return out

    ideal = ideal_of(K)
    ideal[[c for c in range(C) if c not in active]] = np.nan
    # unsynchronised cameras (stamps that differ within a frame) and rolling shutters (a marker's
    # row is exposed after the image's stamp): each observation is moved to its frame's time (the
    # mean of its images' stamps) along its own image velocity, from its stamp (plus its row's
    # delay) less its camera's constant stamp error (estimated below from the residuals along the
    # velocities, zero mean over the cameras); an observation whose velocity is not known (a gap,
    # a jump between the floor placements) is not used
    t_cam = obs.t_cam if obs.t_cam is not None else np.tile(obs.t_ns, (C, 1))
    seen_t = t_cam >= 0
    t_ref = np.where(seen_t, t_cam, 0).sum(0) / np.maximum(seen_t.sum(0), 1)  # (F,) [ns]
    dt_stamp = np.where(seen_t, (t_cam - t_ref) * 1e-9, 0.0)  # (C, F) [s]
    # a rolling shutter exposes each marker at its row's time: stamp + row x line delay (rig.py)
    line = np.array([c.line_delay_s for c in start.cameras])  # (C,) [s per row]
    dt_obs = dt_stamp[:, :, None] + line[:, None, None] * np.nan_to_num(obs.uv[..., 1])  # (C, F, M) [s]
    timed = bool(np.any(np.abs(dt_obs) > 1e-4))
    vel = np.zeros_like(ideal)
    acc = np.zeros_like(ideal)
    unknown = np.zeros((C, F), bool)
    if timed:
        vel, acc = image_velocities(ideal, t_cam)
        unknown = np.any(~np.isfinite(vel), axis=(2, 3)) & (np.max(np.abs(dt_obs), axis=2) > 2e-4)
        ideal[unknown] = np.nan
        vel, acc = np.nan_to_num(vel), np.nan_to_num(acc)
    stamp_err = np.zeros(C)  # [s]
    stamp_sd = np.full(C, np.nan)

    def timed_ideal(ideal_now: Array) -> Array:
        dt = (dt_obs - stamp_err[:, None, None])[..., None]  # each observation's time after its frame's
        return ideal_now - vel * dt + 0.5 * acc * dt * dt

    ideal_raw = ideal
    ideal = timed_ideal(ideal_raw)
    T = np.array([c.T_parent_cam for c in start.cameras])  # the cal frame starts as the start rig's world
    if initialise:
        say("initial poses from essential matrices")
        T = essential_initialisation(ideal, K, active, wand.offsets)
    P0, ok = _triangulate(T, K, ideal)
    # the markers' depths from this first triangulation (the centre correction is ~1e-4 of the
    # image radius: depths good to centimetres make it exact to ~1e-6), the ideal pixels again
    T_cam_cal = np.array([invert_T(Tc) for Tc in T])
    depth = np.einsum("cj,fmj->cfm", T_cam_cal[:, 2, :3], P0) + T_cam_cal[:, 2, 3][:, None, None]
    ideal_raw = ideal_of(K)
    ideal_raw[[c for c in range(C) if c not in active]] = np.nan
    ideal_raw[unknown] = np.nan
    ideal = timed_ideal(ideal_raw)
    full = np.all(ok, axis=1)
    if full.sum() < 20:
        raise CalibrationError(f"the wand is seen whole by two or more cameras in only {int(full.sum())} frames: "
                               f"are the start rig's poses within reach of the truth (and its cameras the log's)?")
    L = wand_lengths(P0[full])
    want = wand.offsets[1:] - wand.offsets[0]
    med = np.median(L, axis=0)
    if np.any(np.abs(med - want) > 0.1 * want):
        raise CalibrationError("the wand's spacing does not match the observations: measured "
                               + " / ".join(f"{x * 1e3:.0f}" for x in [0.0, *med]) + " mm from the first marker, given "
                               + " / ".join(f"{x * 1e3:.0f}" for x in wand.offsets - wand.offsets[0]) + " mm")
    d = P0[full, -1] - P0[full, 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sv = np.linalg.svd(d, compute_uv=False) / np.sqrt(len(d))  # of the directions' second moment
    if sv[2] < 0.1:
        raise CalibrationError(f"degenerate wand motion: its directions span a plane (singular values "
                               f"{sv[0]:.2f} / {sv[1]:.2f} / {sv[2]:.2f}): wave it at more orientations")
    # frames for the solve: whole wands seen by two or more cameras, evenly thinned to max_frames
    use = np.nonzero(full)[0]
    if len(use) > max_frames:
        use = use[np.linspace(0, len(use) - 1, max_frames).round().astype(int)]
    anchor = active[0]
    keep = np.zeros((C, F, M), bool)
    keep[:, use] = np.all(np.isfinite(ideal[:, use]), axis=3)

    def solve(ideal_now: Array, K_now: Array, T_now: Array, refine: bool, cov: bool):
        cs, fs, ms = np.nonzero(keep)
        fi = {f: i for i, f in enumerate(use)}
        pidx = np.array([fi[f] * M + m for f, m in zip(fs, ms)])
        P_init = P0[use]
        res = bundle_adjust(T_now, K_now, cs, pidx, ideal_now[cs, fs, ms], P_init, wand.offsets, sigma_px=sigma_px,
                            anchor=anchor, refine_intrinsics=refine, covariances=cov)
        return res, (cs, fs, ms)

    say("bundle adjustment")
    res, idx = solve(ideal, K, T, False, False)
    # prune the worst share of each camera's observations, solve again
    err = np.linalg.norm(res.residuals, axis=1)
    cs = idx[0]
    for c in active:
        sel = np.nonzero(cs == c)[0]
        if len(sel) > 20:
            cut = np.quantile(err[sel], 1 - prune)
            bad = sel[err[sel] > cut]
            keep[idx[0][bad], idx[1][bad], idx[2][bad]] = False
    keep &= keep.sum(axis=0) >= 2  # a marker left in one view after pruning is not a wand point any more
    say("bundle adjustment after pruning")
    K_now = K
    lens_moved: dict[str, float] = {}  # how far the lens fit moved each lens (its image, max) [px]
    if intrinsics and distortion:
        # every lens with the poses, the points eliminated (core/lensfit.fit_lenses), on the distorted
        # pixels of the observations kept, the corrections made on ideal pixels carried through each lens
        say("lenses")
        sel = np.zeros((C, F, M), bool)
        sel[:, use] = keep[:, use]
        fr, mk = np.nonzero(sel.any(axis=0))
        targets = np.full((C, len(fr), 2), np.nan)
        before = [replace(m, K=K_now[c]) for c, m in enumerate(models)]
        for c in active:
            s_c = sel[c, fr, mk]
            uv_d = obs.uv[c, fr[s_c], mk[s_c]]
            shift = ideal[c, fr[s_c], mk[s_c]] - before[c].undistort_pixels(uv_d)
            targets[c, s_c] = uv_d + distorted_shift(before[c], uv_d, shift)
        fit = fit_lenses(before, res.T_cal_cam, targets, active, anchor, sigma_px=sigma_px)
        for c in active:
            models[c] = fit.models[c]
            lens_moved[names[c]] = _lens_moved_px(fit.models[c], before[c])
        K_now = np.array([m.K for m in models])
        say(f"lenses: reprojection {fit.rms_px:.3f} px after {fit.evaluations} evaluations; the distortion moved the "
            f"image by up to {max(lens_moved.values()):.2f} px")
        res = type(res)(fit.T_cal_cam, K_now, res.points, res.residuals, res.pose_cov, res.iterations, res.error)
        ideal_raw = ideal_of(K_now)
        ideal_raw[[c for c in range(C) if c not in active]] = np.nan
        ideal_raw[unknown] = np.nan
        ideal = timed_ideal(ideal_raw)
    bias = np.zeros((C, M, 2))  # each camera's centroid bias per marker (colour) [px], zero mean over markers
    stretch = np.zeros((C, M))  # and along the wand's image, its observable part only (below) [px]

    null = np.linalg.qr(np.column_stack([np.ones(M), wand.offsets - wand.offsets.mean()]))[0]  # (M, 2)

    def corrected(ideal_now: Array) -> Array:
        d = ideal_now[:, :, -1] - ideal_now[:, :, 0]
        u = d / np.linalg.norm(d, axis=2, keepdims=True)  # (C, F, 2) the wand's direction in each image
        return ideal_now - bias[:, None, :, :] - stretch[:, None, :, None] * u[:, :, None, :]

    timed_extra = 3 if timed else 0  # iterations for the stamp errors (the points absorb part of each step)
    for it in range(bias_iterations + timed_extra + 1):
        if intrinsics and it < 2:  # free focal lengths; the ideal pixels follow the refined intrinsics
            res, idx = solve(corrected(ideal), K_now, res.T_cal_cam, True, False)
            K_now = res.K
            ideal_raw = ideal_of(K_now)
            ideal_raw[[c for c in range(C) if c not in active]] = np.nan
            ideal_raw[unknown] = np.nan
            ideal = timed_ideal(ideal_raw)
        else:
            res, idx = solve(corrected(ideal), K_now, res.T_cal_cam, intrinsics, False)
        if it == bias_iterations + timed_extra:
            break
        if timed:
            stamp_err, stamp_sd = _stamp_errors(res.residuals, idx, vel, stamp_err, active, sigma_px)
            ideal = timed_ideal(ideal_raw)
        # a coloured sphere under light from above images with its centroid off its centre, by an
        # amount that depends on its colour: each (camera, marker)'s mean residual, less the mean
        # over its markers (a common shift is the camera's pose), is taken off its observations
        cs, fs, ms = idx
        d = ideal[cs, fs, -1] - ideal[cs, fs, 0]
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        along = np.sum(res.residuals * u, axis=1)
        for c in active:
            mr = np.array([np.nanmean(res.residuals[(cs == c) & (ms == m)], axis=0) for m in range(M)])
            ma = np.array([np.nanmean(along[(cs == c) & (ms == m)]) for m in range(M)])
            if np.all(np.isfinite(mr)) and np.all(np.isfinite(ma)):
                bias[c] -= mr - mr.mean(0)
                # only the part of the along-wand residuals that no change of scale explains: a
                # pattern constant or linear in the markers' offsets lengthens or moves the wand's
                # image, which the rig's scale and the points absorb (left in, each iteration moved
                # the scale, and the result depended on their count)
                stretch[c] -= ma - null @ (null.T @ ma)
    res, idx = solve(corrected(ideal), K_now, res.T_cal_cam, intrinsics, True)
    ideal = corrected(ideal)
    K_now = res.K
    T_cal = res.T_cal_cam
    # 4. the ground frame: the last two still placements, from all frames triangulated with the solution
    P_all, ok_all = _triangulate(T_cal, K_now, ideal)
    whole = np.all(ok_all, axis=1)
    fw = np.nonzero(whole)[0]
    segs = static_segments(obs.t_ns[fw] * 1e-9, np.nanmean(P_all[fw], axis=1))
    G = None
    placed = [np.median(P_all[fw[a:b]], axis=0) for a, b in segs]
    dirs = [(Pm[-1] - Pm[0]) / np.linalg.norm(Pm[-1] - Pm[0]) for Pm in placed]
    # the last run of still placements alternating at right angles (x, y[, x, y]; which is which
    # ground_frame tells from their geometry and the cameras' side of the floor, so a missed one
    # does not turn the world)
    start_i = len(placed) - 1
    while start_i > 0 and abs(np.dot(dirs[start_i], dirs[start_i - 1])) < 0.5 and len(placed) - start_i < 4:
        start_i -= 1
    chosen = placed[start_i:]
    if len(chosen) >= 2:
        up = np.mean([T_cal[c][:3, 3] for c in active], axis=0) - np.mean(np.concatenate(chosen), axis=0)
        G = ground_frame(chosen, wand.marker_radius, up)
    ground = G is not None
    if G is None:
        G = np.eye(4)  # the start rig's world: reported
    T_world = np.array([G @ Tc for Tc in T_cal])
    for c in range(C):
        if c not in active:
            T_world[c] = start.cameras[c].T_parent_cam
    # 5. report
    rep = _report(names, active, res, idx, obs, models, K_now, P_all[whole], wand, counts, sigma_px, ground)
    rep["gauge"] = {"anchor_camera": names[anchor], "ground_frame_found": ground,
                    "ground_placements": len(chosen) if ground else 0,
                    "ground_placement_frames": [int(b - a) for a, b in segs[len(segs) - len(chosen):]] if ground else []}
    rep["centroid_bias_px"] = {n: {wand.names[m]: [float(x) for x in bias[c, m]] for m in range(M)}
                               for c, n in enumerate(names)}
    rep["centroid_stretch_px"] = {n: {wand.names[m]: float(stretch[c, m]) for m in range(M)} for c, n in enumerate(names)}
    rep["stamp_errors_ms"] = ({n: {"error": float(stamp_err[c] * 1e3), "sigma": float(stamp_sd[c] * 1e3)}
                               for c, n in enumerate(names) if c in active} if timed else {})
    lenses = [replace(m, K=K_now[c]) for c, m in enumerate(models)]  # K refined after the lens fit too
    if intrinsics:
        rep["lens"] = {n: {"distortion_model": lenses[c].distortion_model,
                           "start": [float(x) for x in start.cameras[c].model.dist],
                           "calibrated": [float(x) for x in lenses[c].dist],
                           "refined": bool(distortion),
                           "moved_px_max": _lens_moved_px(lenses[c], start.cameras[c].model)}
                       for c, n in enumerate(names) if c in active}
        rep["lens_moved_px"] = lens_moved
    rig = _rig_with(start, start_table, T_world, lenses, active)
    return Calibration(rig, rep, ground)


def _lens_moved_px(a, b) -> float:  # noqa: ANN001
    """How far lens ``a`` puts any pixel of its image from where lens ``b`` does (K and distortion,
    the same ray) [px]."""
    from uavtrack.core.lensfit import projection_error_px

    return float(np.max(projection_error_px(a, np.eye(4), b, np.eye(4), depths=(1.0,))))


def essential_initialisation(ideal: Array, K: Array, active: list[int], offsets: Array, min_frames: int = 20,
                             threshold_px: float = 1.0) -> Array:
    """First camera poses ``T_cal_cam`` (C, 4, 4) without any start extrinsics: the cal frame is the
    first active camera's; every other camera is placed from the camera already placed with which
    it shares the most whole-wand frames (breadth first) by the essential matrix of their
    wand points (:func:`uavtrack.adapters.opencv.essential_pose`, RANSAC at ``threshold_px``), its
    baseline scaled so the triangulated wands have their known length (median). Cameras that
    share too few frames with any placed one keep the identity (the solve will say they are off)."""
    from uavtrack.adapters.opencv import essential_pose
    from uavtrack.core.triangulate import triangulate_many
    from uavtrack.frames import invert_T, make_T

    C, F, M = ideal.shape[:3]
    xy = (ideal - K[:, None, None, :2, 2]) / np.array([K[:, 0, 0], K[:, 1, 1]]).T[:, None, None, :]
    whole = np.all(np.isfinite(xy), axis=(2, 3))  # (C, F)
    T = np.tile(np.eye(4), (C, 1, 1))
    placed = [active[0]]
    todo = [c for c in active[1:]]
    length = float(offsets[-1] - offsets[0])
    while todo:
        best = max(((a, c, int(np.sum(whole[a] & whole[c]))) for a in placed for c in todo), key=lambda x: x[2])
        a, c, n = best
        if n < min_frames:
            break
        fs = np.nonzero(whole[a] & whole[c])[0]
        x1, x2 = xy[a, fs].reshape(-1, 2), xy[c, fs].reshape(-1, 2)
        thr = threshold_px / float(np.mean([K[a, 0, 0], K[c, 0, 0]]))
        sol = essential_pose(x1, x2, thr)
        todo.remove(c)
        if sol is None:
            continue
        R, t, _ = sol
        T_c_a = make_T(R, t)  # X_c = R X_a + t, unit baseline
        # triangulate the wand in camera a's frame with the unit baseline, scale to its length
        pts = np.stack([x1, x2], axis=1)
        P = triangulate_many(np.array([np.eye(4), T_c_a]), pts, np.broadcast_to(np.eye(2), pts.shape + (2,)),
                             np.ones(pts.shape[:2], bool), iterations=0)[0].reshape(len(fs), M, 3)
        L = np.linalg.norm(P[:, -1] - P[:, 0], axis=1)
        s = length / float(np.median(L[np.isfinite(L)])) if np.any(np.isfinite(L)) else 1.0
        T_c_a[:3, 3] *= s
        T[c] = T[a] @ invert_T(T_c_a)  # T_cal_c = T_cal_a T_a_c
        placed.append(c)
    return T


def image_velocities(ideal: Array, t_cam: NDArray[np.int64], max_gap_s: float = 0.2) -> tuple[Array, Array]:
    """Each wand observation's image velocity and acceleration (C, F, M, 2) [px/s, px/s^2] from
    its own camera's track: the central differences of its neighbouring frames over their stamps
    ``t_cam`` (C, F) [ns]; NaN where a neighbour is missing (beyond ``max_gap_s``) or where the
    backward and forward differences disagree (by more than half the larger plus 30 px/s: a jump,
    e.g. the wand moved between its floor placements, or a mislabelled marker). Against the
    simulator's truth on a 60 s wand log: median velocity error 0.6-0.8 px/s at ~50-70 px/s; the
    jumps gave up to 19000 px/s. With the acceleration the step to the frame's time follows the
    markers' arcs (a wand turning at 1.5 rad/s), not their tangents: second order, ~10 ppm of the
    rig's scale at offsets of 5-11 ms."""
    C, F = t_cam.shape
    ok = np.all(np.isfinite(ideal), axis=(2, 3)) & (t_cam >= 0)
    t = t_cam * 1e-9
    vel = np.full(ideal.shape, np.nan)
    acc = np.full(ideal.shape, np.nan)
    for c in range(C):
        for f in np.nonzero(ok[c])[0]:
            if not (0 < f < F - 1 and ok[c, f - 1] and ok[c, f + 1]):
                continue
            ta, tb = t[c, f] - t[c, f - 1], t[c, f + 1] - t[c, f]
            if not (0 < ta < max_gap_s and 0 < tb < max_gap_s):
                continue
            vb = (ideal[c, f] - ideal[c, f - 1]) / ta
            vf = (ideal[c, f + 1] - ideal[c, f]) / tb
            big = np.maximum(np.linalg.norm(vb, axis=1), np.linalg.norm(vf, axis=1))
            if np.all(np.linalg.norm(vf - vb, axis=1) <= 0.5 * big + 30.0):
                # the parabola through the three samples: its slope and curvature at the middle one
                acc[c, f] = 2.0 * (vf - vb) / (ta + tb)
                vel[c, f] = (vb * tb + vf * ta) / (ta + tb)
    return vel, acc


def _stamp_errors(residuals: Array, idx: tuple, vel: Array, err: Array, active: list[int], sigma_px: float
                  ) -> tuple[Array, Array]:
    """Each camera's constant stamp error [s] updated from the bundle adjustment's residuals along
    the observations' image velocities (a residual r = u (e_true - e_used): the least-squares step
    sum u.r / sum |u|^2), the mean over the active cameras taken off (a common error is the
    frames' time, not the geometry's); and its sigma from ``sigma_px``."""
    cs, fs, ms = idx
    u = vel[cs, fs, ms]
    new = err.copy()
    sd = np.full(len(err), np.nan)
    for c in active:
        sel = (cs == c) & np.all(np.isfinite(residuals), axis=1)
        uu = float(np.sum(u[sel] * u[sel]))
        if uu > 0:
            new[c] += float(np.sum(u[sel] * residuals[sel])) / uu
            sd[c] = sigma_px / np.sqrt(uu)
    new[active] -= np.mean(new[active])
    return new, sd


def _report(names: list[str], active: list[int], res, idx, obs: Observations, models, K: Array, P_whole: Array,  # noqa: ANN001
            wand: Wand, counts: NDArray, sigma_px: float, ground: bool) -> dict:
    from uavtrack.core.wand import wand_lengths

    cs, fs, ms = idx
    err = res.residuals
    # the a-posteriori variance factor (chi^2 per degree of freedom, the points and poses few
    # against the observations): the marginals scaled by it are the poses' uncertainty at the noise
    # the residuals show, not at the solve's assumed sigma_px
    var_factor = float(np.nanmean(np.sum(err ** 2, axis=1)) / (2.0 * sigma_px ** 2)) if len(err) else 1.0
    cams = {}
    for c, n in enumerate(names):
        sel = cs == c
        e = err[sel]
        uv = obs.uv[c][np.all(np.isfinite(obs.uv[c]), axis=2)]
        m = models[c]
        gx, gy = 8, 6
        cells = np.zeros((gy, gx), bool)
        if len(uv):
            ix = np.clip((uv[:, 0] / m.width * gx).astype(int), 0, gx - 1)
            iy = np.clip((uv[:, 1] / m.height * gy).astype(int), 0, gy - 1)
            cells[iy, ix] = True
        cov = res.pose_cov[c] * var_factor
        rads = obs.radius[c][np.isfinite(obs.radius[c])] if obs.radius is not None else np.zeros(0)
        cams[n] = {"calibrated": c in active, "images": int(obs.images[c]), "wand_frames": int(counts[c]),
                   "observations_used": int(sel.sum()),
                   "reprojection_rms_px": float(np.sqrt(np.nanmean(np.sum(e ** 2, axis=1)))) if len(e) else None,
                   "coverage_pct": float(100 * cells.mean()),
                   "pose_sd_mm": float(1e3 * np.sqrt(np.trace(cov[3:, 3:]))) if np.all(np.isfinite(cov)) else None,
                   "pose_sd_deg": float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))) if np.all(np.isfinite(cov)) else None,
                   "focal_px": float(K[c, 0, 0]),
                   "marker_radius_px_median": float(np.median(rads)) if len(rads) else None,
                   "small_markers_pct": float(100 * np.mean(rads < SMALL_MARKER_PX)) if len(rads) else None}
    Lw = wand_lengths(P_whole) if len(P_whole) else np.zeros((0, len(wand.offsets) - 1))
    dev = (Lw - (wand.offsets[1:] - wand.offsets[0])) * 1e3
    return {"cameras": cams, "iterations": res.iterations, "sigma_px": sigma_px, "variance_factor": var_factor,
            "pose_sd_gauge": f"relative to {names[active[0]]} (held fixed), scaled by the variance factor",
            "wand_length_error_mm": {"frames": int(len(dev)), "mean": float(np.mean(dev)) if dev.size else None,
                                     "rms": float(np.sqrt(np.mean(dev ** 2))) if dev.size else None,
                                     "p95_abs": float(np.percentile(np.abs(dev), 95)) if dev.size else None},
            "ground_frame": "found: the world from the wand laid on the floor" if ground else
                            "not found: the world is the start rig's (no two still placements at right angles)"}


def _rig_with(start: Rig, table: dict | None, T_world: Array, lenses: list, active: list[int]) -> Rig:
    """The start rig with each active camera's lens (``lenses``, (C,), the start's unless refined)
    and pose ``T_world`` (C, 4, 4)."""
    import tomllib

    from uavtrack.rigfiles import CameraCalibration, merge_calibrations, rig_from_table

    data = table if table is not None else tomllib.loads(start.text)
    cals = {}
    for c, cam in enumerate(start.cameras):
        if c not in active:
            continue
        cals[cam.name] = CameraCalibration(lenses[c], T_world[c], "world")
    merged = merge_calibrations(data, cals, add_missing=False)
    return rig_from_table(merged, "calibrated", f"calibrated by uavtrack calibrate from the start rig {start.source}")


# -- outputs --------------------------------------------------------------------------------------
def table_text(rep: dict) -> str:
    lines = [f"{'camera':8s} {'images':>7s} {'wand':>6s} {'used':>6s} {'reproj px':>10s} {'cover %':>8s} "
             f"{'sd mm':>7s} {'sd deg':>7s} {'f px':>9s}"]
    for n, c in rep["cameras"].items():
        def f(x: Any, fmt: str) -> str:
            return format(x, fmt) if x is not None else "-"
        lines.append(f"{n:8s} {c['images']:7d} {c['wand_frames']:6d} {c['observations_used']:6d} "
                     f"{f(c['reprojection_rms_px'], '10.3f')} {c['coverage_pct']:8.0f} {f(c['pose_sd_mm'], '7.3f')} "
                     f"{f(c['pose_sd_deg'], '7.4f')} {c['focal_px']:9.2f}" + ("" if c["calibrated"] else "  (not calibrated)"))
    w = rep["wand_length_error_mm"]
    if w["frames"]:
        lines.append(f"wand length error over {w['frames']} frames: mean {w['mean']:+.3f} mm, rms {w['rms']:.3f} mm, "
                     f"p95 |e| {w['p95_abs']:.3f} mm")
    if rep.get("stamp_errors_ms"):
        lines.append("cameras' stamp errors (unsynchronised; zero mean over the cameras): " + ", ".join(
            f"{n} {e['error']:+.3f}+-{e['sigma']:.3f} ms" for n, e in rep["stamp_errors_ms"].items()))
    g = rep["gauge"]
    placed = (f" ({g['ground_placements']} floor placements of {' / '.join(str(n) for n in g['ground_placement_frames'])}"
              " frames)" if g.get("ground_frame_found") else "")
    lines.append(f"ground frame: {rep['ground_frame']}{placed}; pose sd relative to camera {g['anchor_camera']}")
    thin = {n: c["coverage_pct"] for n, c in rep["cameras"].items()
            if c["calibrated"] and rep.get("lens", {}).get(n, {}).get("refined") and c["coverage_pct"] < LENS_COVER_PCT}
    if thin:
        lines.append("warning: the lens distortion was refined from a wand that covers only "
                     + ", ".join(f"{p:.0f} % of {n}'s image" for n, p in thin.items())
                     + ": beyond that it is extrapolated; wave the wand into every camera's corners, or keep a "
                       "checkerboard calibration's distortion with --fix-distortion")
    small = {n: c["small_markers_pct"] for n, c in rep["cameras"].items()
             if c.get("small_markers_pct") is not None and c["small_markers_pct"] >= 25.0}
    if small:
        lines.append("warning: wand markers under " f"{SMALL_MARKER_PX:g} px in radius in "
                     + ", ".join(f"{n} ({p:.0f} % of them)" for n, p in small.items())
                     + ": the rod's pull on them is not corrected and shortens the wand's images, so expect the rig "
                       "a few 0.01 % too large; wave the wand nearer those cameras or use larger markers")
    return "\n".join(lines)


def write_html(path: str | Path, rep: dict, obs: Observations, names: list[str], sizes: list[tuple[int, int]]) -> None:
    """The report with plots: each camera's wand observations over its image (coverage)."""
    import base64
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for c, (ax, n) in enumerate(zip(axes[0], names)):
        uv = obs.uv[c].reshape(-1, 2)
        ax.scatter(uv[:, 0], uv[:, 1], s=1, alpha=0.4)
        w, h = sizes[c]
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        rms = rep["cameras"][n]["reprojection_rms_px"]
        ax.set_title(f"{n}: {rep['cameras'][n]['coverage_pct']:.0f} % covered, "
                     f"{rms:.3f} px" if rms is not None else n)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    img = base64.b64encode(buf.getvalue()).decode()
    html = ("<html><head><meta charset='utf-8'><title>uavtrack calibration</title></head><body>"
            "<h1>uavtrack calibration</h1><pre>" + table_text(rep) + "</pre>"
            f"<h2>Wand observations per camera</h2><img src='data:image/png;base64,{img}'/>"
            "<h2>JSON</h2><pre>" + json.dumps(rep, indent=1) + "</pre></body></html>")
    Path(path).write_text(html, encoding="utf-8")
