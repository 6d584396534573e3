"""One sweep task, run where Ray puts it: build the rigs, record and replay (or fly), report.

A task writes only into a temporary folder next to its final one and commits it by renaming it
(``tasks/<name>_<key>/``, holding ``result.json``): a task killed half-way leaves a ``.part``
folder that the sweep removes, never a half-written result; a retried or repeated task whose
folder exists returns what is there. It returns its metrics only (a few kB): logs stay on disk.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
import traceback
import uuid
from dataclasses import replace
from pathlib import Path

from sim.sweep.spec import Task

RESULT = "result.json"
LOG_SUFFIXES = (".mcap", ".tlog")


def _rss_mib() -> float:
    """This process's resident memory [MiB] (Linux /proc; elsewhere its peak so far)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class MemoryWatch:
    """Samples the resident memory every ``period_s``; above ``limit_mib`` it sets ``stop`` (the
    record / replay / flight then ends at its next block, and the task fails with the reason)."""

    def __init__(self, limit_mib: float, stop: threading.Event, period_s: float = 0.2) -> None:
        self.limit_mib, self.stop, self.period_s = limit_mib, stop, period_s
        self.peak_mib = _rss_mib()
        self.over = False
        self._done = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True, name="memory-watch")

    def _run(self) -> None:
        while not self._done.wait(self.period_s):
            m = _rss_mib()
            self.peak_mib = max(self.peak_mib, m)
            if m > self.limit_mib and not self.over:
                self.over = True
                self.stop.set()

    def __enter__(self) -> "MemoryWatch":
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._th.join(2)
        self.peak_mib = max(self.peak_mib, _rss_mib())


def true_rig_text(task: Task) -> str:
    """The rig the world is rendered with: the rig file with the task's clock and image keys."""
    from sim.rigvariants import set_camera_keys

    text = Path(task.rig_path).read_text()
    keys: dict[str, object] = {}
    onboard: dict[str, object] = {}
    if task.time_offsets_ms is not None:
        n = text.count("[[cameras]]")
        offs = list(task.time_offsets_ms)
        if len(offs) != n:
            from uavtrack.errors import UavtrackError

            raise UavtrackError(f"time_offsets_ms {offs}: {len(offs)} values for the {n} cameras of {task.rig}")
        keys["time_offset_s"] = [o * 1e-3 for o in offs]
    if task.chroma is not None:
        keys["jpeg_sampling"] = onboard["jpeg_sampling"] = task.chroma
    return set_camera_keys(text, keys, onboard) if keys or onboard else text


def _scenario(task: Task):  # noqa: ANN202
    from sim.scenarios import load_scenario

    sc = load_scenario(task.scenario_path, duration=task.duration_s)
    if task.noise_scale != 1.0:
        sc = replace(sc, noise=replace(sc.noise, pixel_scale=sc.noise.pixel_scale * task.noise_scale))
    if task.wind is not None:
        from sim.wind import WindSpec

        mean, direction, sigma = task.wind
        sc = replace(sc, wind=replace(sc.wind or WindSpec(), mean_speed_m_s=mean, direction_deg=direction,
                                      sigma_m_s=sigma))
    return sc


def execute(task: Task, folder: Path, stop: threading.Event) -> tuple[dict, dict, list[str]]:
    """Run ``task`` writing into ``folder``; (metrics, timings [s], the replay's warnings). The
    metrics are the report's (:func:`uavtrack.report.flatten` names) plus the flight's own for
    ``fly``; raises on failure."""
    import cv2

    from sim.rigvariants import with_extrinsic_error
    from uavtrack.errors import UavtrackError
    from uavtrack.report import compute, flatten, load_run
    from uavtrack.rig import rig_from_text

    cv2.setNumThreads(1)
    timings: dict[str, float] = {}
    rig_text = true_rig_text(task)
    (folder / "rig.toml").write_text(rig_text)
    rig = rig_from_text(rig_text, str(folder / "rig.toml"))
    believed_path: Path | None = None
    if task.extrinsic_error != (0.0, 0.0):
        believed_path = folder / "rig_believed.toml"
        believed_path.write_text(with_extrinsic_error(folder / "rig.toml", *task.extrinsic_error, seed=task.seed))
    scenario = _scenario(task)
    run_path = folder / "run.mcap"
    extra: dict[str, float] = {}
    warnings: list[str] = []
    t0 = time.perf_counter()
    if task.mode == "replay":
        from sim.record import record
        from uavtrack.replay import ReplayOptions, replay

        log = folder / "log.mcap"
        st = record(scenario, rig, task.seed, log, workers=0, progress=False, stop=stop)
        timings["record_s"] = time.perf_counter() - t0
        if st.interrupted:
            raise UavtrackError("stopped while recording")
        t1 = time.perf_counter()
        r = replay(log, run_path, ReplayOptions(fusion=task.fusion, progress=False, workers=not task.one_process,
                                                rig=str(believed_path) if believed_path else None), stop)
        timings["replay_s"] = time.perf_counter() - t1
        if r.interrupted:
            raise UavtrackError("stopped while replaying")
        extra["replay.frame_sets"] = float(r.frame_sets)
        warnings = r.warnings()  # what the replay says is wrong (unsynchronised, dropped IMU, ...)
    else:
        from sim.fly import fly
        from uavtrack.rig import load_rig

        believed = load_rig(believed_path) if believed_path else None
        fr = fly(scenario, rig, task.seed, run_path, fusion=task.fusion, duration=task.duration_s, progress=False,
                 stop=stop, believed=believed)
        timings["fly_s"] = time.perf_counter() - t0
        if fr.interrupted:
            raise UavtrackError("stopped while flying")
        if fr.touchdown:
            extra["flight.touchdown_xy_error_m"] = float(fr.touchdown["xy_error_m"])
            extra["flight.touchdown_vz_m_s"] = abs(float(fr.touchdown["vz_m_s"]))
        extra["flight.early_contact"] = float(fr.early_contact)
        extra["flight.landed"] = float(fr.final_state in ("touchdown", "done"))
    t2 = time.perf_counter()
    metrics = compute(load_run(run_path))
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=1, default=lambda x: None))
    timings["report_s"] = time.perf_counter() - t2
    return {**flatten(metrics), **extra}, timings, warnings


def _is_timing(name: str) -> bool:
    return name.startswith(("latency.", "latency_ms."))


def _ray_node() -> str | None:
    """The Ray node this runs on (None outside a Ray worker)."""
    import sys

    ray = sys.modules.get("ray")
    try:
        return ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else None
    except Exception:  # noqa: BLE001 - an informational field
        return None


def run_task(settings: dict, paths: tuple[str, str], key: str, tasks_dir: str, keep_logs: str = "none",
             memory_mib: float = 3000.0, stop: threading.Event | None = None) -> dict:
    """Run one task (its :meth:`Task.settings` and resolved (rig, scenario) paths) into
    ``tasks_dir/<name>_<key>/`` and return its result: ``status`` ok | failed, ``error``,
    ``metrics`` (name -> number), ``timing`` (latencies and seconds: what differs between two
    runs of the same task), ``peak_rss_mib``. Idempotent: a committed folder is returned as is."""
    task = Task(**{"one_process": True, **settings, "extrinsic_error": tuple(settings["extrinsic_error"]),
                   "wind": None if settings.get("wind") is None else tuple(settings["wind"]),
                   "time_offsets_ms": None if settings["time_offsets_ms"] is None else tuple(settings["time_offsets_ms"])},
                rig_path=paths[0], scenario_path=paths[1])
    final = Path(tasks_dir) / f"{task.folder}_{key}"
    done = final / RESULT
    if done.is_file():
        return json.loads(done.read_text())
    tmp = final.with_name(f".{final.name}.part-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    tmp.mkdir(parents=True)
    stop = stop or threading.Event()
    t0 = time.perf_counter()
    status, error, metrics, timing, warnings = "ok", None, {}, {}, []
    with MemoryWatch(memory_mib, stop) as mem:
        try:
            flat, timing, warnings = execute(task, tmp, stop)
            metrics = {k: v for k, v in flat.items() if not _is_timing(k)}
            timing.update({k: v for k, v in flat.items() if _is_timing(k)})
        except Exception as e:  # a task's failure is a result (the sweep counts it), not a crash
            status = "failed"
            error = f"{type(e).__name__}: {e}".splitlines()[0][:500]
            (tmp / "error.txt").write_text(traceback.format_exc())
    if mem.over:
        status, error = "failed", f"over its memory bound of {memory_mib:g} MiB (peak {mem.peak_mib:.0f} MiB)"
    elif stop.is_set():  # the sweep was stopped: not a result, nothing committed (a rerun redoes it)
        shutil.rmtree(tmp, ignore_errors=True)
        return {"key": key, "folder": final.name, "task": task.settings(), "status": "interrupted",
                "error": "stopped", "metrics": {}, "timing": {}, "peak_rss_mib": round(mem.peak_mib, 1)}
    timing["wall_s"] = time.perf_counter() - t0
    result = {"key": key, "folder": final.name, "task": task.settings(), "status": status, "error": error,
              "metrics": metrics, "warnings": warnings, "timing": timing,
              "peak_rss_mib": round(mem.peak_mib, 1), "host": socket.gethostname(), "pid": os.getpid(), "node": _ray_node()}
    if keep_logs == "none" or (keep_logs == "failed" and status == "ok"):
        for f in tmp.iterdir():
            if f.suffix in LOG_SUFFIXES:
                f.unlink()
    result["files"] = sorted(f.name for f in tmp.iterdir()) + [RESULT]
    (tmp / RESULT).write_text(json.dumps(result, indent=1))
    try:
        os.rename(tmp, final)  # the commit
    except OSError:  # the same task finished elsewhere first (a retry racing its original)
        shutil.rmtree(tmp, ignore_errors=True)
        if done.is_file():
            return json.loads(done.read_text())
        raise
    return result
