"""Rig definitions: the cameras, the vehicle's markers, the landing pad (``rigs/*.toml``).

``load_rig(path)`` validates everything and raises :class:`RigError` with one line naming
the file, the key and the problem. ``rigs/README.md`` documents every key.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from uavtrack.config import Table, load_toml
from uavtrack.core.camera import DISTORTION_MODELS, CameraModel, srgb_to_linear
from uavtrack.core.target import TargetSpec
from uavtrack.errors import RigError
from uavtrack.frames import invert_T, make_T

Array = NDArray[np.float64]

DEFAULT_RIG = Path(__file__).resolve().parent.parent / "rigs" / "lab.toml"


@dataclass(frozen=True)
class Colour:
    """A marker colour: rendered albedo (RGB 0..255) and segmentation box in OpenCV HSV."""

    name: str
    rgb: Array  # (3,)
    hsv_min: Array  # (3,) H in 0..179; hsv_min[0] > hsv_max[0] wraps through 0
    hsv_max: Array  # (3,)


@dataclass(frozen=True)
class Camera:
    """One camera: intrinsics plus its mounting.

    For an external camera ``T_parent_cam`` is ``T_world_cam``; for the onboard camera it is
    ``T_body_cam``.
    """

    name: str
    model: CameraModel
    T_parent_cam: Array  # (4, 4)
    rate_hz: float
    exposure_s: float
    time_offset_s: float
    noise_sigma: float
    jpeg_quality: int
    jpeg_sampling: str  # "444" or "420" (chroma subsampling of the recorded JPEG)
    # the simulator's clock model for this camera (rigs/README.md); the pipeline knows only time_offset_s
    time_jitter_s: float = 0.0  # exposure-time jitter, uniform +- this (the stamp reports the true time)
    stamp_noise_s: float = 0.0  # stamp noise, Gaussian sigma (not in the true time)
    stamp_error_s: float = 0.0  # a constant stamp error that no file records
    drop_rate: float = 0.0  # share of frames that never arrive
    # rolling shutter: the time from the first row's exposure to the last's [s]; row v (pixel
    # centre v) is exposed at stamp + v * readout_s / height. 0: a global shutter. The pipeline uses it.
    readout_s: float = 0.0
    # the simulator's sensor and optics (rigs/README.md); defaults: the plain renderer of lab.toml
    gamma: str = "none"  # "srgb": rendered in linear light, written sRGB-encoded
    vignetting: float = 0.0  # relative loss of irradiance at the image corner (cos^4-like falloff)
    full_well_e: float = 0.0  # electrons at full scale: shot noise (0: none)
    psf_sigma_px: float = 0.0  # Gaussian optics blur [px]
    motion_blur: bool = False  # integrate the vehicle's motion over exposure_s
    jpeg_restart: bool = True  # restart markers tiling the MCU rows (False: plain baseline JPEG)
    # the pipeline's marker centroid: "coverage" (colour-coverage moments, core/detect.py) or
    # "sphere" (a shaded sphere with its highlight fitted to luma and chroma, core/spherefit.py)
    centroid: str = "coverage"

    @property
    def linear_lut(self) -> Array | None:
        """(256,) 8-bit code -> linear light (same 0..255 scale) for a camera whose images are
        sRGB-encoded (``gamma = "srgb"``), None when the codes are linear."""
        return 255.0 * srgb_to_linear(np.arange(256) / 255.0) if self.gamma == "srgb" else None

    @property
    def realistic_sensor(self) -> bool:
        """Whether the simulator renders this camera through the linear-light sensor model."""
        return self.gamma != "none" or self.vignetting > 0 or self.full_well_e > 0 or self.psf_sigma_px > 0

    @property
    def line_delay_s(self) -> float:
        """Time between the exposures of two consecutive rows [s] (0 for a global shutter)."""
        return self.readout_s / self.model.height

    @property
    def T_cam_parent(self) -> Array:
        return invert_T(self.T_parent_cam)


@dataclass(frozen=True)
class Marker:
    name: str
    colour: str
    p_body: Array  # (3,) marker centre in the body frame [m]


@dataclass(frozen=True)
class Vehicle:
    markers: tuple[Marker, ...]
    marker_radius: float
    body_radii: Array  # (3,) ellipsoid semi-axes in the body frame [m]
    body_rgb: Array
    rest_height: float
    max_speed: float
    max_accel: float
    max_rate: float
    # simulator only: spinning propellers as translucent discs (hub (3,) body [m], radius [m]) and
    # the arms from the body origin to each hub as thin ellipsoids of ``arm_radius`` [m] (0: none)
    propellers: tuple[tuple[Array, float], ...] = ()
    propeller_opacity: float = 0.3
    arm_radius: float = 0.0
    # simulator only: capped cylinders (end p0 (3,), end p1 (3,) body [m], radius [m]) of the airframe's colour (a wand's rod and posts)
    rods: tuple[tuple[Array, Array, float], ...] = ()

    @property
    def marker_positions_body(self) -> Array:
        """(M, 3) marker centres in the body frame."""
        return np.array([m.p_body for m in self.markers])


@dataclass(frozen=True)
class Rig:
    name: str
    source: str
    volume_min: Array
    volume_max: Array
    ambient: float
    colours: dict[str, Colour]
    cameras: tuple[Camera, ...]  # external, T_parent_cam = T_world_cam
    onboard: Camera  # T_parent_cam = T_body_cam
    vehicle: Vehicle
    pad_position: Array  # (3,) world
    pad_size: float
    text: str = field(repr=False, default="")
    # the external cameras' constant stamp errors (uavtrack/core/clockcal.py): "report" estimates
    # them and says so; "correct" also takes them off the stamps as they are learnt
    stamp_errors: str = "report"
    # the onboard camera's offset from the IMU, estimated from the gyro against the odometry's
    # rotations (uavtrack/fusion/timeshift.GyroTimeshift): "correct" (default) takes it off once it is
    # shown to exist; "report" only says it
    onboard_imu_offset: str = "correct"
    # simulator only (rigs/README.md): a sun for the markers' specular highlights (Blinn-Phong,
    # strength ``specular`` of full scale, exponent ``shininess``) and a slow illumination field
    # over the ground (relative amplitude ``ground_illumination``)
    specular: float = 0.0
    shininess: float = 40.0
    sun: Array = field(default_factory=lambda: np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0]))
    ground_illumination: float = 0.0
    # a landing target for the onboard camera (uavtrack/core/target.py): a fiducial board, on a carrier
    target: TargetSpec | None = None

    def camera(self, name: str) -> Camera:
        for c in (*self.cameras, self.onboard):
            if c.name == name:
                return c
        raise KeyError(name)


_CAMERA_KEYS = {"name", "width", "height", "fx", "fy", "cx", "cy", "distortion", "distortion_model", "rate_hz", "exposure_s",
                "time_offset_s", "time_jitter_s", "stamp_noise_s", "stamp_error_s", "drop_rate", "readout_s", "noise_sigma", "jpeg_quality", "jpeg_sampling", "position", "rotation",
                "gamma", "vignetting", "full_well_e", "psf_sigma_px", "motion_blur", "jpeg_restart", "centroid"}


def _camera(t: Table) -> Camera:
    t.check_unknown(_CAMERA_KEYS)
    w = t.integer("width", min=16, max=8192)
    h = t.integer("height", min=16, max=8192)
    fx = t.number("fx", positive=True)
    fy = t.number("fy", positive=True)
    cx = t.number("cx", min=0, max=w)
    cy = t.number("cy", min=0, max=h)
    dmodel = _choice(t, "distortion_model", tuple(DISTORTION_MODELS), "plumb_bob")
    dist = t.array("distortion", (DISTORTION_MODELS[dmodel],))
    model = CameraModel.from_params(w, h, fx, fy, cx, cy, dist, dmodel)
    # the distortion must stay invertible over the image: monotone radial mapping to the corner
    if not model.radial_monotone():
        raise t.fail("distortion", "radial distortion folds over inside the image (not invertible)")
    rate = t.number("rate_hz", 30.0, positive=True)
    exposure = t.number("exposure_s", 0.004, positive=True)
    if exposure >= 1.0 / rate:
        raise t.fail("exposure_s", f"must be shorter than the frame period 1/rate_hz = {1 / rate:.4g} s")
    return Camera(
        name=t.string("name"),
        model=model,
        T_parent_cam=make_T(t.rotation("rotation"), t.array("position", (3,))),
        rate_hz=rate,
        exposure_s=exposure,
        time_offset_s=t.number("time_offset_s", 0.0, min=-1.0, max=1.0),
        noise_sigma=t.number("noise_sigma", 2.0, min=0.0, max=50.0),
        jpeg_quality=t.integer("jpeg_quality", 90, min=10, max=100),
        jpeg_sampling=_choice(t, "jpeg_sampling", ("444", "422", "420"), "444"),
        time_jitter_s=t.number("time_jitter_s", 0.0, min=0.0, max=0.25 / rate),
        stamp_noise_s=t.number("stamp_noise_s", 0.0, min=0.0, max=0.1 / rate),
        stamp_error_s=t.number("stamp_error_s", 0.0, min=-0.5 / rate, max=0.5 / rate),
        drop_rate=t.number("drop_rate", 0.0, min=0.0, max=0.5),
        readout_s=t.number("readout_s", 0.0, min=0.0, max=1.0 / rate),
        gamma=_choice(t, "gamma", ("none", "srgb"), "none"),
        vignetting=t.number("vignetting", 0.0, min=0.0, max=0.9),
        full_well_e=t.number("full_well_e", 0.0, min=0.0, max=1e7),
        psf_sigma_px=t.number("psf_sigma_px", 0.0, min=0.0, max=3.0),
        motion_blur=t.boolean("motion_blur", False),
        jpeg_restart=t.boolean("jpeg_restart", True),
        centroid=_choice(t, "centroid", ("coverage", "sphere"), "coverage"),
    )


def _choice(t: Table, key: str, options: tuple[str, ...], default: str) -> str:
    v = t.string(key, default)
    if v not in options:
        raise t.fail(key, f"must be one of {', '.join(options)}, got {v!r}")
    return v


def parse_rig(data: dict, source: str, text: str = "") -> Rig:
    """Validate a parsed rig table (see ``rigs/README.md``)."""
    root = Table(data, source, "", RigError)
    root.check_unknown({"name", "volume", "lighting", "colours", "vehicle", "pad", "cameras", "onboard", "stamp_errors",
                        "onboard_imu_offset",
                       "target"})
    vol = root.table("volume")
    vmin, vmax = vol.array("min", (3,)), vol.array("max", (3,))
    if np.any(vmax <= vmin):
        raise vol.fail("max", "must exceed volume.min on every axis")
    light = root.table("lighting", {})
    light.check_unknown({"ambient", "specular", "shininess", "sun", "ground_illumination"})
    ambient = light.number("ambient", 0.6, min=0.0, max=1.0)
    sun = light.array("sun", (3,), default=[0.3, -0.2, 1.0])
    if np.linalg.norm(sun) < 1e-9 or sun[2] <= 0:
        raise light.fail("sun", "must point up, towards the light (world, z > 0)")

    colours: dict[str, Colour] = {}
    ctab = root.table("colours")
    if not ctab.data:
        raise root.fail("colours", "needs at least one colour")
    for cname in ctab.data:
        c = ctab.table(cname)
        c.check_unknown({"rgb", "hsv_min", "hsv_max"})
        rgb = c.array("rgb", (3,))
        lo, hi = c.array("hsv_min", (3,)), c.array("hsv_max", (3,))
        if np.any(rgb < 0) or np.any(rgb > 255):
            raise c.fail("rgb", "components must be in 0..255")
        for k, a in (("hsv_min", lo), ("hsv_max", hi)):
            if not (0 <= a[0] <= 179 and np.all((a[1:] >= 0) & (a[1:] <= 255))):
                raise c.fail(k, "must be OpenCV HSV: H in 0..179, S and V in 0..255")
        if np.any(lo[1:] > hi[1:]):
            raise c.fail("hsv_min", "S and V minimum exceed hsv_max")
        colours[cname] = Colour(cname, rgb, lo, hi)

    vt = root.table("vehicle")
    vt.check_unknown({"marker_radius", "body_radii", "body_rgb", "rest_height", "max_speed", "max_accel",
                      "max_rate", "markers", "propellers", "propeller_opacity", "arm_radius"})
    markers = []
    for mt in vt.tables("markers", min_count=3):
        mt.check_unknown({"name", "colour", "position"})
        col = mt.string("colour")
        if col not in colours:
            raise mt.fail("colour", f"unknown colour {col!r} (defined: {', '.join(colours)})")
        markers.append(Marker(mt.string("name"), col, mt.array("position", (3,))))
    names = [m.name for m in markers]
    if len(set(names)) != len(names):
        raise vt.fail("markers", "marker names must be unique")
    P = np.array([m.p_body for m in markers])
    if np.linalg.matrix_rank(P - P.mean(0), tol=1e-3) < 2:
        raise vt.fail("markers", "marker positions are collinear: yaw would be unobservable")
    vehicle = Vehicle(
        markers=tuple(markers),
        marker_radius=vt.number("marker_radius", positive=True, max=0.5),
        body_radii=vt.array("body_radii", (3,)),
        body_rgb=vt.array("body_rgb", (3,), default=[45, 45, 50]),
        rest_height=vt.number("rest_height", 0.1, min=0.0, max=2.0),
        max_speed=vt.number("max_speed", 4.0, positive=True),
        max_accel=vt.number("max_accel", 15.0, positive=True),
        max_rate=vt.number("max_rate", 6.0, positive=True),
    )
    props = []
    for pt in vt.tables("propellers"):
        pt.check_unknown({"position", "radius"})
        props.append((pt.array("position", (3,)), pt.number("radius", positive=True, max=1.0)))
    vehicle = replace(vehicle, propellers=tuple(props),
                      propeller_opacity=vt.number("propeller_opacity", 0.3, min=0.0, max=1.0),
                      arm_radius=vt.number("arm_radius", 0.0, min=0.0, max=0.2))
    if np.any(vehicle.body_radii <= 0):
        raise vt.fail("body_radii", "must be > 0")

    cams = [_camera(c) for c in root.tables("cameras", min_count=2)]
    onboard = _camera(root.table("onboard"))
    if onboard.readout_s:
        raise root.table("onboard").fail("readout_s", "rolling shutter is modelled for the external cameras only")
    all_names = [c.name for c in cams] + [onboard.name]
    if len(set(all_names)) != len(all_names):
        raise root.fail("cameras", "camera names must be unique")
    pad = root.table("pad")
    pad.check_unknown({"position", "size"})
    return Rig(
        name=root.string("name"),
        source=source,
        volume_min=vmin,
        volume_max=vmax,
        ambient=ambient,
        colours=colours,
        cameras=tuple(cams),
        onboard=onboard,
        vehicle=vehicle,
        pad_position=pad.array("position", (3,)),
        pad_size=pad.number("size", positive=True),
        text=text,
        stamp_errors=_choice(root, "stamp_errors", ("report", "correct"), "report"),
        onboard_imu_offset=_choice(root, "onboard_imu_offset", ("correct", "report"), "correct"),
        specular=light.number("specular", 0.0, min=0.0, max=1.0),
        shininess=light.number("shininess", 40.0, min=1.0, max=2000.0),
        sun=sun / np.linalg.norm(sun),
        ground_illumination=light.number("ground_illumination", 0.0, min=0.0, max=0.8),
        target=_target(root.table("target")) if root.has("target") else None,
    )


ARUCO_DICTIONARIES = {"DICT_4X4_50": 50, "DICT_4X4_100": 100, "DICT_4X4_250": 250, "DICT_5X5_50": 50,
                      "DICT_5X5_100": 100, "DICT_6X6_50": 50, "DICT_6X6_100": 100, "DICT_APRILTAG_36h11": 587}


def _target(t: Table) -> TargetSpec:
    """The ``[target]`` table: a fiducial landing board (uavtrack/core/target.py, rigs/README.md)."""
    t.check_unknown({"dictionary", "size", "grid", "marker", "centre_marker", "carrier", "pixel_sigma"})
    d = t.string("dictionary", "DICT_4X4_50")
    if d not in ARUCO_DICTIONARIES:
        raise t.fail("dictionary", f"unknown ArUco dictionary {d!r} ({', '.join(ARUCO_DICTIONARIES)})")
    size = t.number("size", 0.9, positive=True, max=5.0)
    grid = t.integer("grid", 5, min=1, max=20)
    marker = t.number("marker", 0.13, positive=True)
    if marker >= size / grid:
        raise t.fail("marker", f"must be smaller than a cell ({size / grid:.3f} m): markers need a quiet zone")
    centre = t.number("centre_marker", 0.07, min=0.0)
    if centre and (grid % 2 == 0 or centre >= size / grid):
        raise t.fail("centre_marker", "needs an odd grid (a centre cell) and must fit in it")
    n = grid * grid - (1 if grid % 2 else 0) + (1 if centre else 0)
    if n > ARUCO_DICTIONARIES[d]:
        raise t.fail("grid", f"{n} markers exceed the {ARUCO_DICTIONARIES[d]} of {d}")
    carrier = t.array("carrier", (3,), [4.2, 1.8, 1.45])
    if np.any(carrier <= 0) or carrier[0] < size or carrier[1] < size:
        raise t.fail("carrier", "must be [length, width, height] > 0, at least the board's size across")
    return TargetSpec(d, size, grid, marker, centre, (float(carrier[0]), float(carrier[1]), float(carrier[2])),
                      t.number("pixel_sigma", 0.25, positive=True, max=5.0))


def load_rig(path: str | Path | None = None) -> Rig:
    """Load and validate a rig file (default ``rigs/lab.toml``)."""
    p = Path(path) if path is not None else DEFAULT_RIG
    data = load_toml(p, RigError)
    return parse_rig(data, str(p), p.read_text(encoding="utf-8"))


def rig_from_text(text: str, source: str = "<embedded rig>") -> Rig:
    """Parse a rig from its TOML text (as embedded in a log)."""
    import tomllib

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigError(f"{source}: not valid TOML: {e}") from None
    return parse_rig(data, source, text)


def coverage(rig: Rig, step: float = 0.2, margin_px: float = 5.0) -> dict[str, float]:
    """Fraction of the flight volume seen by >= 1, >= 2 and all external cameras.

    A grid point counts as seen by a camera when it is in front of it and projects at least
    ``margin_px`` inside the image. Returns ``{"ge1": f, "ge2": f, "all": f, "points": n}``.
    """
    axes = [np.arange(lo + step / 2, hi, step) for lo, hi in zip(rig.volume_min, rig.volume_max)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    seen = np.zeros((len(rig.cameras), len(g)), dtype=bool)
    for i, cam in enumerate(rig.cameras):
        uv = cam.model.project_world(cam.T_cam_parent, g)
        seen[i] = cam.model.in_image(uv, margin_px)
    n = seen.sum(0)
    return {
        "ge1": float(np.mean(n >= 1)),
        "ge2": float(np.mean(n >= 2)),
        "all": float(np.mean(n == len(rig.cameras))),
        "points": int(len(g)),
    }
