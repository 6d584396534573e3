"""``uavtrack sim record``: render a scenario into one self-contained MCAP log.

Rendering runs in a pool of worker processes (fork: the world, its textures and noise banks are
shared copy-on-write). Every image draws its noise from ``default_rng([seed, camera, frame])``,
so the output does not depend on scheduling: the same scenario and seed give the same bytes.
Work is done in one-second blocks, the next block rendering while the current one is written,
so memory stays flat in the duration.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sim.imu import ImuModel
from sim.render import ExternalRenderer, OnboardRenderer
from sim.scenarios import Scenario, builtin_names, load_scenario
from sim.world import make_background, make_ground
from uavtrack.adapters.jpeg import encode_jpeg
from uavtrack.adapters.mcaplog import McapLogWriter
from uavtrack.logformat import RecordingWriter
from uavtrack.logformat.topics import META_RECORD, RECORDING_FORMAT
from uavtrack.errors import ScenarioError, UavtrackError
from uavtrack.frames import make_T
from uavtrack.procs import die_with_parent, os_threads
from uavtrack.rig import DEFAULT_RIG, Camera, Rig, load_rig
from uavtrack.signals import StopSignals

IMU_RATE_HZ = 200.0
BLOCK_S = 1.0
SUB_EXPOSURES_BLUR = 5
# a camera's own motion blur (short exposures: a few mm of travel) from fewer sub-exposures
SUB_EXPOSURES_CAMERA = 3

@dataclass
class World:
    rig: Rig
    scenario: Scenario
    seed: int
    external: list[ExternalRenderer] = field(default_factory=list)
    onboard: OnboardRenderer | None = None


def build_world(rig: Rig, scenario: Scenario, seed: int) -> World:
    rng = np.random.default_rng([seed, 0xB0A2D])
    world = World(rig, scenario, seed)
    distractor_bgr = [tuple(int(c) for c in rig.colours[m.colour].rgb[::-1]) for m in rig.vehicle.markers]
    for cam in rig.cameras:
        bg = make_background(rng, cam.model.width, cam.model.height, distractor_bgr, scenario.distractor_count)
        world.external.append(ExternalRenderer(rig, cam, bg, rng))
    world.onboard = OnboardRenderer(rig, make_ground(rng, rig), rng)
    return world


def T_world_body_at(scenario: Scenario, t_s: np.ndarray) -> list[np.ndarray]:
    """T_world_body (4, 4) at each of the times ``t_s`` [s]."""
    return list(_poses_array(scenario, t_s))


def _poses_array(scenario: Scenario, t_s: np.ndarray) -> np.ndarray:
    """T_world_body (k, 4, 4) at the times ``t_s`` (k,) [s]."""
    smp = scenario.trajectory.sample(np.asarray(t_s, float))
    T = np.zeros((len(smp.p_world_body), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = smp.R_world_body, smp.p_world_body, 1.0
    return T


_WORLD: World | None = None  # set in the parent before forking the pool


def _init_worker(rig: Rig | None, scenario: Scenario | None, seed: int) -> None:
    """Render worker: dies with the recorder, ignores Ctrl-C (the parent finishes the log), one
    OpenCV thread; spawned ones build the world here (same seed, same world), forked ones share
    the parent's (``rig`` None)."""
    import signal

    global _WORLD
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    cv2.setNumThreads(1)
    if rig is not None and scenario is not None:
        _WORLD = build_world(rig, scenario, seed)


def _render_task(task: tuple[int, int, int]) -> tuple[int, int, int, bytes, list]:
    """Render image ``k`` of camera ``ci`` (ci == n_external: the onboard camera) at ``t_ns``."""
    ci, k, t_ns = task
    w = _WORLD
    assert w is not None
    sc, rig = w.scenario, w.rig
    rng = np.random.default_rng([w.seed, ci, k])
    t = t_ns * 1e-9
    onboard = ci == len(rig.cameras)
    cam = rig.onboard if onboard else rig.cameras[ci]
    if sc.motion_blur or cam.motion_blur:  # the scenario's long exposures, or the camera's own
        exposure = max(sc.blur_exposure_s if sc.motion_blur else 0.0, cam.exposure_s)
        n_sub = SUB_EXPOSURES_BLUR if sc.motion_blur else SUB_EXPOSURES_CAMERA
        ts = t + (np.arange(n_sub) + 0.5) / n_sub * exposure - exposure / 2
    else:
        ts = np.array([t])
    poses: list = T_world_body_at(sc, ts)
    if not onboard and cam.readout_s > 0:  # rolling shutter: row v exposed line_delay * v after row 0
        line = cam.line_delay_s
        poses = [lambda v, ti=ti: _poses_array(sc, ti + v * line) for ti in ts]
    gain = sc.gain(t)
    scale = sc.noise.pixel_scale
    if onboard:
        assert w.onboard is not None
        img = w.onboard.render(poses, gain, rng, scale)
        truth: list = []
    else:
        img, mt = w.external[ci].render(poses, gain, sc.blinded(cam.name, t), rng, scale)
        truth = [(m.name, round(x.visible_fraction, 4), x.in_frame) for m, x in zip(rig.vehicle.markers, mt)]
    # one restart interval per MCU row: the tracker can decode the rows it searches on their own
    return ci, k, t_ns, encode_jpeg(img, cam.jpeg_quality, cam.jpeg_sampling, cam.jpeg_restart), truth


@dataclass
class RecordStats:
    path: Path
    duration_s: float
    frame_sets: int
    images: int
    wall_s: float
    bytes: int
    interrupted: bool = False

    @property
    def frame_sets_per_s(self) -> float:
        return self.frame_sets / self.wall_s if self.wall_s > 0 else float("inf")


def _frame_times(rate_hz: float, offset_s: float, duration_s: float) -> np.ndarray:
    """Nominal exposure-centre times [ns] of every frame inside [0, duration]."""
    n = int(np.floor(duration_s * rate_hz + 1e-9)) + 1
    t = np.round(np.arange(n) * 1e9 / rate_hz + offset_s * 1e9).astype(np.int64)
    return t[(t >= 0) & (t <= int(duration_s * 1e9))]


def camera_clock(cam: Camera, duration_s: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(true exposure times, stamps) [ns] of the frames a camera delivers, by its clock keys
    (rigs/README.md): nominal times with ``time_offset_s``, plus exposure jitter (uniform,
    ``time_jitter_s``; the stamp reports it), then the stamp's own error (``stamp_error_s``,
    constant) and noise (``stamp_noise_s``, Gaussian); ``drop_rate`` of the frames never arrive.
    With every key at 0 the stamps are the nominal times, as before."""
    t = _frame_times(cam.rate_hz, cam.time_offset_s, duration_s)
    if cam.time_jitter_s:
        t = t + np.round(rng.uniform(-cam.time_jitter_s, cam.time_jitter_s, len(t)) * 1e9).astype(np.int64)
    stamp = t + int(round(cam.stamp_error_s * 1e9))
    if cam.stamp_noise_s:
        stamp = stamp + np.round(rng.normal(0.0, cam.stamp_noise_s, len(t)) * 1e9).astype(np.int64)
    keep = (t >= 0) & (t <= int(duration_s * 1e9)) & (stamp >= 0)
    if cam.drop_rate:
        keep &= rng.random(len(t)) >= cam.drop_rate
    return t[keep], stamp[keep]


def record(scenario: Scenario, rig: Rig, seed: int, out: str | Path, workers: int | None = None,
           progress: bool = True, stop: threading.Event | None = None) -> RecordStats:
    """Simulate ``scenario`` on ``rig`` and write ``out`` (MCAP). Returns what was written. ``stop``
    ends it after the block being written: the log is then whole, shorter, and says so in its
    metadata (``uavtrack.record.interrupted``). ``workers`` render processes (None: min(2, cores));
    0 renders in this process (a sweep task's one core): the same bytes either way."""
    scenario = scenario.for_seed(seed)
    if scenario.wand is not None:  # the wand is what the cameras see (the embedded rig stays the rig file)
        rig = wand_rig(rig, scenario)
    for e in scenario.events:
        if e.type == "blind" and e.camera not in [c.name for c in rig.cameras]:
            raise ScenarioError(f"{scenario.source}: events: blind camera {e.camera!r} is not in rig {rig.name!r}")
    probe = scenario.trajectory.sample(np.linspace(0, scenario.duration, 2001))
    if scenario.wand is None and probe.p_world_body[:, 2].min() < rig.vehicle.rest_height - 1e-6:
        raise ScenarioError(f"{scenario.source}: trajectory goes below the landed height "
                            f"{rig.vehicle.rest_height} m of rig {rig.name!r}")
    t_start = time.perf_counter()
    writer = McapLogWriter(out)
    rec = RecordingWriter(writer)
    global _WORLD
    # One OpenCV thread per process: the pool already uses every core, and forking while
    # OpenCV's own thread pool is alive can deadlock the children.
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        # fork shares the world copy-on-write, but forking a process with other OS threads alive
        # (gtsam's TBB pool, MAVSDK, a server thread) can deadlock a child on a lock one of them held:
        # then spawn fresh workers that build the same (seeded) world themselves
        inline = workers == 0
        use_fork = not inline and os_threads() == 1
        if use_fork or inline:
            _WORLD = build_world(rig, scenario, seed)
        n_ext = len(rig.cameras)
        cams = [*rig.cameras, rig.onboard]
        clocks = [camera_clock(c, scenario.duration, np.random.default_rng([seed, 0xC10C, ci])) for ci, c in enumerate(cams)]
        cam_times = [c[0] for c in clocks]
        stamp_of = {(ci, k): int(c[1][k]) for ci, c in enumerate(clocks) for k in range(len(c[1]))}
        _write_header(rec, rig, scenario, seed)
        imu = ImuModel(scenario.noise, np.random.default_rng([seed, 0x1A0]))
        n_blocks = int(np.ceil(scenario.duration / BLOCK_S + 1e-9))
        dur_ns = int(round(scenario.duration * 1e9))
        imu_times = np.round(np.arange(0, dur_ns + 1, 1e9 / IMU_RATE_HZ)).astype(np.int64)
        n_workers = workers or min(2, os.cpu_count() or 1)
        ctx = mp.get_context("fork" if use_fork else "spawn")
        pool_args = {"initializer": _init_worker, "initargs": (None, None, seed) if use_fork else (rig, scenario, seed)}
        images = 0
        pool_cm = _InlinePool() if inline else ctx.Pool(n_workers, **pool_args)
        with pool_cm as pool, tqdm(total=len(cam_times[0]), unit="frame set", disable=not progress,
                                               desc=f"record {scenario.name}", leave=False) as bar:
            def block_tasks(b: int) -> list[tuple[int, int, int]]:
                lo, hi = int(b * BLOCK_S * 1e9), int((b + 1) * BLOCK_S * 1e9)
                tasks = []
                for ci, ts in enumerate(cam_times):
                    idx = np.nonzero((ts >= lo) & ((ts < hi) | ((b == n_blocks - 1) & (ts <= hi))))[0]
                    tasks += [(ci, int(k), int(ts[k])) for k in idx]
                return sorted(tasks, key=lambda x: (x[2], x[0]))

            pending = pool.map_async(_render_task, block_tasks(0), chunksize=4)
            interrupted = False
            for b in range(n_blocks):
                results = pending.get()
                interrupted = stop is not None and stop.is_set()
                if b + 1 < n_blocks and not interrupted:
                    pending = pool.map_async(_render_task, block_tasks(b + 1), chunksize=4)
                lo, hi = int(b * BLOCK_S * 1e9), int((b + 1) * BLOCK_S * 1e9)
                last = b == n_blocks - 1
                t_imu = imu_times[(imu_times >= lo) & ((imu_times < hi) | (last & (imu_times <= hi)))]
                # images and truth carry the stamps (the true exposure times only shaped the pixels)
                t_cam = np.unique(np.array([stamp_of[(r[0], r[1])] for r in results], dtype=np.int64))
                rec.static_tf(rig, lo)
                _write_truth_block(rec, scenario, imu, t_imu, t_cam)
                for ci, k, _, jpeg, truth in results:
                    cam = cams[ci]
                    t_ns = stamp_of[(ci, k)]
                    rec.image(cam.name, t_ns, jpeg)
                    if k % int(round(cam.rate_hz)) == 0:
                        rec.calibration(cam.name, t_ns, cam.model)
                    if ci < n_ext:
                        rec.marker_truth(cam.name, t_ns, truth)
                    images += 1
                bar.update(int(sum(1 for r in results if r[0] == 0)))
                written_s = min((b + 1) * BLOCK_S, scenario.duration)
                if interrupted:
                    break
        writer.metadata(META_RECORD, {"interrupted": str(interrupted), "recorded_s": repr(written_s)})
        size = writer.part.stat().st_size
        writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        _WORLD = None
        cv2.setNumThreads(cv_threads)
    frame_sets = int(np.sum(cam_times[0] <= int(round(written_s * 1e9))))
    return RecordStats(Path(out), written_s, frame_sets, images, time.perf_counter() - t_start, size, interrupted)


class _InlineResult:
    def __init__(self, tasks: list[tuple[int, int, int]]) -> None:
        self._tasks = tasks

    def get(self) -> list[tuple[int, int, int, bytes, list]]:
        return [_render_task(t) for t in self._tasks]


class _InlinePool:
    """What :func:`record` uses of a pool, rendering in this process when a result is asked for."""

    def __enter__(self) -> "_InlinePool":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def map_async(self, fn, tasks: list[tuple[int, int, int]], chunksize: int = 1) -> _InlineResult:  # noqa: ANN001
        assert fn is _render_task
        return _InlineResult(tasks)


def wand_rig(rig: Rig, scenario: Scenario) -> Rig:
    """``rig`` with the scenario's wand as its 'vehicle': markers along body x, the stick a thin
    capped cylinder along them (to the end markers' centres, or ``stick_overhang`` past them; through
    their centres, or ``stick_offset`` beside them with a post to each), no airframe, no propellers
    (``Rig.text`` stays the rig file's)."""
    from dataclasses import replace

    from uavtrack.rig import Marker

    w = scenario.wand
    assert w is not None
    for c in w.colours:
        if c not in rig.colours:
            raise ScenarioError(f"{scenario.source}: wand colour {c!r} is not a colour of rig {rig.name!r} "
                                f"({', '.join(rig.colours)})")
    xs = w.body_x
    markers = tuple(Marker(n, c, np.array([x, 0.0, 0.0])) for n, c, x in zip(w.names, w.colours, xs))
    rods = []
    if w.stick_radius > 0:
        # the rod from the first marker's centre to the last's (or stick_overhang past them), stick_offset
        # to body -y of the markers' line, with a post from each marker's centre to it when offset
        y = -w.stick_offset
        rods.append((np.array([xs.min() - w.stick_overhang, y, 0.0]), np.array([xs.max() + w.stick_overhang, y, 0.0]),
                     w.stick_radius))
        if w.stick_offset > 0:
            rods += [(np.array([x, y, 0.0]), np.array([x, 0.0, 0.0]), w.stick_radius) for x in xs]
    vehicle = replace(rig.vehicle, markers=markers, marker_radius=w.marker_radius, propellers=(), arm_radius=0.0,
                      body_radii=np.full(3, 1e-4), body_rgb=np.array(w.stick_rgb), rest_height=0.0, rods=tuple(rods))
    return replace(rig, vehicle=vehicle)


def _write_header(rec: RecordingWriter, rig: Rig, scenario: Scenario, seed: int) -> None:
    from uavtrack import __version__

    rec.header(rig, scenario.text, {
        "kind": "recording", "version": __version__, "format": RECORDING_FORMAT, "rig": rig.name,
        "scenario": scenario.name,
        "seed": str(seed), "duration_s": repr(scenario.duration),
        "phases": ";".join(f"{a}:{b}:{n}" for a, b, n in scenario.phases),
        **({"wand": ";".join(f"{n}:{c}:{o!r}" for n, c, o in zip(scenario.wand.names, scenario.wand.colours,
                                                                 scenario.wand.offsets)),
            "wand_marker_radius": repr(scenario.wand.marker_radius),
            "wand_stick_radius": repr(scenario.wand.stick_radius),
            "wand_stick_overhang": repr(scenario.wand.stick_overhang),
            "wand_stick_offset": repr(scenario.wand.stick_offset)} if scenario.wand is not None else {}),
    })


def _write_truth_block(rec: RecordingWriter, scenario: Scenario, imu: ImuModel, t_imu: np.ndarray,
                       t_cam: np.ndarray) -> None:
    if len(t_imu):
        s = scenario.trajectory.sample(t_imu * 1e-9)
        gyro, accel = imu.measure(s, 1.0 / IMU_RATE_HZ)
        for i, t in enumerate(t_imu):
            rec.imu(int(t), gyro[i], accel[i])
    # truth at every IMU and camera instant, in time order
    t_all = np.unique(np.concatenate([t_imu, t_cam]))
    if not len(t_all):
        return
    s = scenario.trajectory.sample(t_all * 1e-9)
    for i, t in enumerate(t_all):
        T = make_T(s.R_world_body[i], s.p_world_body[i])
        rec.truth_pose(int(t), T)
        if i % 3 == 0 or t in t_cam:
            rec.body_tf(int(t), T)
        rec.truth_state(int(t), s.v_world[i], s.a_world[i], s.w_body[i], scenario.phase_at(t * 1e-9))


# -- CLI -------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="simulate a scenario and write an MCAP log")
    p.add_argument("--scenario", default="landing",
                   help=f"built-in name ({', '.join(builtin_names())}) or path to a scenario .toml (default landing)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--rig", default=str(DEFAULT_RIG), help="rig file (default rigs/lab.toml)")
    p.add_argument("--out", default=None, help="output .mcap (default logs/<scenario>.mcap)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario duration [s]")
    p.add_argument("--workers", type=int, default=None, help="render processes (default: min(2, cores); 0: render in this process)")
    p.set_defaults(func=run_record)


def run_record(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, duration=args.duration)
    rig = load_rig(args.rig)
    out = Path(args.out) if args.out else Path("logs") / f"{scenario.name}.mcap"
    if out.suffix != ".mcap":
        raise UavtrackError(f"{out}: output must end in .mcap")
    with StopSignals() as sig:
        st = record(scenario, rig, args.seed, out, workers=args.workers, progress=True, stop=sig.event)
    print(f"wrote {st.path} ({st.bytes / 2**20:.1f} MiB{', interrupted: the log is whole but shorter' if st.interrupted else ''}): "
          f"{scenario.name}, {st.duration_s:g} s, "
          f"{st.frame_sets} frame sets, {st.images} images in {st.wall_s:.1f} s "
          f"({st.frame_sets_per_s:.1f} frame sets/s, {st.duration_s / st.wall_s:.2f}x real time)")
    return sig.exit_code
