"""Scenario files: the trajectory, noise levels, flight phases and timed disturbances.

A scenario is a TOML file (format documented in ``docs/scenarios.md``); the built-in ones
live in ``sim/scenarios/NAME.toml``. ``load_scenario(name_or_path)`` validates it and
raises :class:`ScenarioError` with one line naming file, key and problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.car import CarSpec, parse_car
from sim.trajectory import LissajousTrajectory, Trajectory, WandTrajectory, WaypointTrajectory
from sim.wind import WindSpec, parse_wind
from uavtrack.config import Table, load_toml
from uavtrack.errors import ScenarioError

Array = np.ndarray
BUILTIN_DIR = Path(__file__).resolve().parent / "scenarios"
PHASES = ("takeoff", "cruise", "landing", "hover", "ground", "wave", "ground_x", "ground_y")
EVENT_TYPES = ("blind", "gain_ramp", "flicker", "distractors")


@dataclass(frozen=True)
class Noise:
    """Noise levels; the pixel noise itself is the rig's per-camera ``noise_sigma`` times ``pixel_scale``."""

    pixel_scale: float = 1.0
    gyro_sigma: float = 0.003  # [rad/s] white noise per sample
    accel_sigma: float = 0.03  # [m/s^2] white noise per sample
    gyro_bias_sigma: float = 0.002  # [rad/s] initial bias spread
    accel_bias_sigma: float = 0.03  # [m/s^2] initial bias spread
    gyro_bias_walk: float = 2e-5  # [rad/s/sqrt(s)]
    accel_bias_walk: float = 2e-4  # [m/s^2/sqrt(s)]


@dataclass(frozen=True)
class Event:
    """A timed disturbance. ``type``: blind (camera image dark), gain_ramp (exposure gain from
    ``start`` to ``end``), flicker (gain modulated by ``amplitude`` at ``freq_hz``), distractors
    (``count`` marker-coloured objects in each external camera's background)."""

    type: str
    t0: float
    t1: float
    camera: str = ""
    start: float = 1.0
    end: float = 1.0
    amplitude: float = 0.0
    freq_hz: float = 0.0
    count: int = 0


@dataclass(frozen=True)
class WandSpec:
    """A calibration wand: markers on a straight stick at ``offsets`` along it [m] (known and
    asymmetric), each of a rig colour; ``marker_radius`` [m]; the stick a thin cylinder of
    ``stick_radius`` from the first marker's centre to the last's, or ``stick_overhang`` past each;
    through the markers, or ``stick_offset`` beside them with a post from each marker to it."""

    names: tuple[str, ...]
    colours: tuple[str, ...]
    offsets: tuple[float, ...]
    marker_radius: float = 0.0125
    stick_radius: float = 0.005
    stick_rgb: tuple[float, float, float] = (30.0, 30.0, 32.0)
    stick_overhang: float = 0.0  # how far the rod (a cylinder) goes on past each end marker's centre [m]
    stick_offset: float = 0.0  # the rod's distance from the markers' line [m] (0: through them; else a post to each)

    @property
    def body_x(self) -> Array:
        """(M,) each marker's position along body x (the wand's centre at the body origin) [m]."""
        o = np.asarray(self.offsets, float)
        return o - (o.min() + o.max()) / 2


@dataclass(frozen=True)
class Latency:
    """A scenario's ``[latency]`` block: the closed loop's delays (``uavtrack fly`` in lockstep).
    ``image_s``: exposure -> the estimate from it (transfer, driver, processing), plus a uniform
    +-``image_jitter_s`` per frame; ``actuation_s``: setpoint received -> thrust (the autopilot's
    inner loops, ESCs, motors); ``imu_s``: each IMU sample stamped this much after the motion it
    reports (a real IMU's filter delay, undeclared to the pipeline). The controller is told ``actuation_s`` (its ``latency_s``; what a
    user measures once) and measures the image's age itself."""

    image_s: float = 0.0
    image_jitter_s: float = 0.0
    actuation_s: float = 0.0
    imu_s: float = 0.0


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    duration: float
    trajectory: Trajectory
    noise: Noise
    phases: tuple[tuple[float, float, str], ...]
    events: tuple[Event, ...]
    motion_blur: bool
    blur_exposure_s: float
    text: str = field(repr=False, default="")
    wand: WandSpec | None = None
    wand_box: tuple[Array, Array] | None = None  # the wave's box (lo, hi) [m, world]
    wind: WindSpec | None = None  # [wind]: weather for the closed loop (sim/wind.py); None: still air
    latency: "Latency" = field(default_factory=lambda: Latency())  # [latency]: the loop's delays (closed loop)
    car: CarSpec | None = None  # [car]: a car carrying the rig's [target] board (sim/car.py); closed loop

    def for_seed(self, seed: int) -> "Scenario":
        """The scenario as recorded with ``seed``: a wand's wave is drawn from it (other
        scenarios are deterministic and come back unchanged)."""
        if self.wand is None or self.wand_box is None:
            return self
        from dataclasses import replace

        tr = self.trajectory
        assert isinstance(tr, WandTrajectory)
        rng = np.random.default_rng([seed, 0x3A4D])
        return replace(self, trajectory=WandTrajectory(self.duration, *self.wand_box, float(self.wand.body_x.min()),
                                                       self.wand.marker_radius, rng, ground_s=tr.ground_s))

    def phase_at(self, t: float) -> str:
        for t0, t1, name in self.phases:
            if t0 <= t < t1:
                return name
        return ""

    def gain(self, t: float) -> float:
        """Exposure gain multiplier at time t for every camera (lighting events)."""
        g = 1.0
        for e in self.events:
            if e.t0 <= t <= e.t1:
                if e.type == "gain_ramp":
                    s = (t - e.t0) / max(e.t1 - e.t0, 1e-9)
                    g *= e.start + (e.end - e.start) * s
                elif e.type == "flicker":
                    g *= 1.0 + e.amplitude * np.sin(2 * np.pi * e.freq_hz * t)
        return g

    def blinded(self, camera: str, t: float) -> bool:
        return any(e.type == "blind" and e.camera == camera and e.t0 <= t <= e.t1 for e in self.events)

    @property
    def distractor_count(self) -> int:
        return sum(e.count for e in self.events if e.type == "distractors")


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"{p}: scenario file not found")
        return p
    q = BUILTIN_DIR / f"{name_or_path}.toml"
    if not q.is_file():
        raise ScenarioError(f"unknown scenario {name_or_path!r} (built-in: {', '.join(builtin_names())}; "
                            "or give a path to a .toml scenario file)")
    return q


def load_scenario(name_or_path: str, duration: float | None = None) -> Scenario:
    """Load a built-in scenario by name or a scenario file by path.

    ``duration`` overrides the file's duration (trajectories are cut, or held at the end).
    """
    p = resolve(name_or_path)
    data = load_toml(p, ScenarioError)
    return parse_scenario(data, str(p), p.read_text(encoding="utf-8"), duration)


def parse_scenario(data: dict, source: str, text: str = "", duration: float | None = None) -> Scenario:
    root = Table(data, source, "", ScenarioError)
    root.check_unknown({"name", "duration_s", "trajectory", "noise", "phases", "events", "motion_blur", "wand", "wind",
                      "latency", "car"})
    dur = root.number("duration_s", positive=True, max=7200.0)
    tr = root.table("trajectory")
    kind = tr.string("type")
    if kind == "waypoints":
        tr.check_unknown({"type", "waypoints"})
        try:
            w = np.asarray(tr.raw("waypoints"), dtype=float)
        except (TypeError, ValueError):
            raise tr.fail("waypoints", "must be an array of [t, x, y, z, yaw_deg] rows") from None
        if w.ndim != 2 or w.shape[1] != 5 or len(w) < 2:
            raise tr.fail("waypoints", f"must be >= 2 rows of [t, x, y, z, yaw_deg], got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise tr.fail("waypoints", "must be finite")
        if np.any(np.diff(w[:, 0]) <= 0) or w[0, 0] != 0.0:
            raise tr.fail("waypoints", "times must start at 0 and increase strictly")
        if np.any(w[:, 3] < 0):
            raise tr.fail("waypoints", "z must be >= 0 (above the ground)")
        traj: Trajectory = WaypointTrajectory(w)
    elif kind == "lissajous":
        tr.check_unknown({"type", "centre", "amplitude", "freq_hz", "phase_deg", "yaw_deg", "yaw_amplitude_deg",
                          "yaw_freq_hz", "ramp_s"})
        traj = LissajousTrajectory(
            dur, tr.array("centre", (3,)), tr.array("amplitude", (3,)), tr.array("freq_hz", (3,)),
            tr.array("phase_deg", (3,), [0, 0, 0]), tr.number("yaw_deg", 0.0),
            tr.number("yaw_amplitude_deg", 0.0), tr.number("yaw_freq_hz", 0.0, min=0.0),
            tr.number("ramp_s", 2.0, positive=True))
    elif kind == "wand":
        tr.check_unknown({"type", "min", "max", "ground_s"})
        lo, hi = tr.array("min", (3,)), tr.array("max", (3,))
        if np.any(hi <= lo) or lo[2] < 0.1:
            raise tr.fail("max", "the wave's box must have max > min and min z >= 0.1 m")
        ground_s = tr.number("ground_s", 2.0, min=0.5, max=30.0)
        wt = root.table("wand")
        wt.check_unknown({"marker_radius", "stick_radius", "stick_rgb", "stick_overhang", "stick_offset", "markers"})
        mk = wt.tables("markers", min_count=3)
        for m in mk:
            m.check_unknown({"name", "colour", "offset"})
        offsets = tuple(m.number("offset", min=0.0, max=3.0) for m in mk)
        gaps = np.diff(sorted(offsets))
        if np.any(gaps < 0.05):
            raise wt.fail("markers", "offsets must be at least 50 mm apart")
        if np.isclose(gaps[0], gaps[-1], atol=0.02):
            raise wt.fail("markers", "offsets must be asymmetric (the first and last gaps differ by > 20 mm)")
        wand = WandSpec(tuple(m.string("name") for m in mk), tuple(m.string("colour") for m in mk), offsets,
                        wt.number("marker_radius", 0.0125, positive=True, max=0.1),
                        wt.number("stick_radius", 0.005, min=0.0, max=0.05),
                        tuple(float(x) for x in wt.array("stick_rgb", (3,), [30, 30, 32])),
                        wt.number("stick_overhang", 0.0, min=0.0, max=1.0), wt.number("stick_offset", 0.0, min=0.0, max=0.5))
        if len(set(wand.colours)) != len(wand.colours):
            raise wt.fail("markers", "each wand marker needs a colour of its own (they are told apart by colour)")
        dur0 = duration if duration is not None else dur
        try:
            traj = WandTrajectory(dur0, lo, hi, float(wand.body_x.min()), wand.marker_radius,
                                  np.random.default_rng([0, 0x3A4D]), ground_s=ground_s)
        except ValueError as e:
            raise root.fail("duration_s", str(e)) from None
    else:
        raise tr.fail("type", f"unknown trajectory type {kind!r} (waypoints, lissajous, wand)")

    nt = root.table("noise", {})
    nt.check_unknown(set(Noise.__dataclass_fields__))
    noise = Noise(**{k: nt.number(k, getattr(Noise, k), min=0.0) for k in Noise.__dataclass_fields__})

    phases = []
    for ph in root.tables("phases"):
        ph.check_unknown({"t0", "t1", "name"})
        name = ph.string("name")
        if name not in PHASES:
            raise ph.fail("name", f"unknown phase {name!r} ({', '.join(PHASES)})")
        t0, t1 = ph.number("t0", min=0.0), ph.number("t1", min=0.0)
        if t1 <= t0:
            raise ph.fail("t1", "must be after t0")
        phases.append((t0, t1, name))
    events = []
    for ev in root.tables("events"):
        ev.check_unknown({"type", "t0", "t1", "camera", "start", "end", "amplitude", "freq_hz", "count"})
        et = ev.string("type")
        if et not in EVENT_TYPES:
            raise ev.fail("type", f"unknown event type {et!r} ({', '.join(EVENT_TYPES)})")
        events.append(Event(
            type=et, t0=ev.number("t0", 0.0, min=0.0), t1=ev.number("t1", dur, min=0.0),
            camera=ev.string("camera") if et == "blind" else str(ev.raw("camera", "")),
            start=ev.number("start", 1.0, min=0.0), end=ev.number("end", 1.0, min=0.0),
            amplitude=ev.number("amplitude", 0.0, min=0.0, max=1.0), freq_hz=ev.number("freq_hz", 0.0, min=0.0),
            count=ev.integer("count", 0, min=0, max=100)))
    if duration is not None:
        if not (duration > 0 and np.isfinite(duration)):
            raise ScenarioError(f"--duration must be > 0, got {duration}")
        dur = float(duration)
    if kind == "wand":  # the phases follow from the trajectory
        assert isinstance(traj, WandTrajectory)
        g = traj.ground_s
        phases = [(0.0, traj.t_wave, "wave")] + [(traj.t_wave + k * g, min(traj.t_wave + (k + 1) * g, dur), n)
                                                 for k, n in enumerate(("ground_x", "ground_y", "ground_x", "ground_y"))]
    elif root.has("wand"):
        raise root.fail("wand", "only a scenario of trajectory type \"wand\" has a wand")
    return Scenario(
        name=root.string("name"), source=source, duration=dur, trajectory=traj, noise=noise,
        phases=tuple(phases), events=tuple(events), motion_blur=root.boolean("motion_blur", False),
        blur_exposure_s=0.012 if root.boolean("motion_blur", False) else 0.0, text=text,
        wand=wand if kind == "wand" else None, wand_box=(lo, hi) if kind == "wand" else None,
        wind=parse_wind(root.table("wind")) if root.has("wind") else None,
        latency=_latency(root.table("latency")) if root.has("latency") else Latency(),
        car=parse_car(root.table("car")) if root.has("car") else None)


def _latency(t: Table) -> Latency:
    t.check_unknown({"image_s", "image_jitter_s", "actuation_s", "imu_s"})
    lat = Latency(t.number("image_s", 0.0, min=0.0, max=0.5), t.number("image_jitter_s", 0.0, min=0.0, max=0.1),
                  t.number("actuation_s", 0.0, min=0.0, max=0.5), t.number("imu_s", 0.0, min=0.0, max=0.02))
    if lat.image_jitter_s > lat.image_s:
        raise t.fail("image_jitter_s", f"must not exceed image_s ({lat.image_s} s): an image cannot arrive before its exposure")
    return lat
