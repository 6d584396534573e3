"""The sweep's driver: tasks to Ray (local, or a cluster by address), finished ones skipped, at most
``max_parallel`` in flight, a progress bar, a stop that cancels cleanly (docs/sweeps.md).

The object store carries task settings (a few hundred bytes) and their metrics (a few kB) only:
images and logs stay in each task's folder on the node that ran it.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from sim.sweep.spec import SweepSpec, Task, code_version, task_key
from sim.sweep.task import RESULT, run_task
from uavtrack.errors import UavtrackError

INSTALL_HINT = "Ray is not installed: pip install -e '.[sweep]' (or: pip install 'ray>=2.9')"
MAX_RETRIES = 3  # a task whose worker dies (SIGKILL, out of memory, a lost node) runs again


@dataclass
class SweepOutcome:
    tasks: list[Task]
    keys: list[str]
    results: list[dict | None]
    ran: int = 0
    skipped: int = 0
    interrupted: bool = False
    wall_s: float = 0.0
    cluster: dict = field(default_factory=dict)

    @property
    def failures(self) -> int:
        return sum(1 for r in self.results if r and r["status"] == "failed")


def _import_ray():  # noqa: ANN202
    try:
        import ray
    except ImportError:
        raise UavtrackError(INSTALL_HINT) from None
    return ray


class SweepLock:
    """One sweep per output folder at a time (an flock on ``.sweep.lock``)."""

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / ".sweep.lock"
        self._f = None

    def __enter__(self) -> "SweepLock":
        self._f = open(self.path, "w")
        try:
            fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._f.close()
            raise UavtrackError(f"{self.path.parent}: another sweep is running in this folder") from None
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._f is not None
        fcntl.flock(self._f, fcntl.LOCK_UN)
        self._f.close()


def remove_stale(tasks_dir: Path) -> int:
    """Remove the ``.part`` folders of tasks that never committed (killed, interrupted)."""
    n = 0
    for p in tasks_dir.glob(".*.part-*"):
        shutil.rmtree(p, ignore_errors=True)
        n += 1
    return n


def _read_done(folder: Path) -> dict | None:
    try:
        return json.loads((folder / RESULT).read_text())
    except (OSError, ValueError):
        return None


def _commit_here(tasks_dir: Path, r: dict) -> None:
    """A result that came back from another node (no shared disk): its result.json here too, so a
    rerun from this machine skips it."""
    folder = tasks_dir / r["folder"]
    if (folder / RESULT).is_file():
        return
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / (RESULT + ".part")
    tmp.write_text(json.dumps({**r, "files": [RESULT], "remote": True}, indent=1))
    tmp.replace(folder / RESULT)


def _ray_init(ray, address: str | None, max_parallel: int | None) -> bool:  # noqa: ANN001
    """Connect to (or start) Ray; True if this call started it (the driver then shuts it down)."""
    if ray.is_initialized():
        return False
    import logging

    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    kw = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
              runtime_env={"env_vars": env})
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            cpus = os.cpu_count() or 1
            ray.init(num_cpus=min(cpus, max_parallel) if max_parallel else cpus, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UavtrackError(f"--address {address}: cannot connect to a Ray cluster ({str(e).splitlines()[0]})"
                            if address else f"cannot start a local Ray instance ({str(e).splitlines()[0]})") from None
    return True


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, address: str | None = None, max_parallel: int | None = None,
              keep_logs: str = "none", retry_failed: bool = False, serial: bool = False,
              only: list[str] | None = None, progress: bool = True, stop: threading.Event | None = None
              ) -> SweepOutcome:
    """Run the spec's tasks not yet done into ``out_dir/tasks/`` and return every task's result
    (None for tasks not run: filtered out by ``only``, or the sweep stopped). ``serial`` runs
    them one after another in this process, without Ray."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    tasks_dir = out / "tasks"
    tasks_dir.mkdir(parents=True, exist_ok=True)
    code = code_version()
    keys = [task_key(t, code) for t in spec.tasks]
    if only:
        bad = [k for k in only if k not in keys]
        if bad:
            raise UavtrackError(f"--only: no task with key {', '.join(bad)} in {spec.source} (see --list)")
    stop = stop or threading.Event()
    oc = SweepOutcome(spec.tasks, keys, [None] * len(keys))
    with SweepLock(out):
        remove_stale(tasks_dir)
        todo = []
        for i, (t, k) in enumerate(zip(spec.tasks, keys)):
            r = _read_done(tasks_dir / f"{t.folder}_{k}")
            if r is not None and not (retry_failed and r["status"] == "failed"):
                oc.results[i] = r
                oc.skipped += 1
            elif not only or k in only:
                if r is not None:
                    shutil.rmtree(tasks_dir / f"{t.folder}_{k}", ignore_errors=True)
                todo.append(i)
        mem = spec.memory_mib
        cpus_per_task = 1 if all(spec.tasks[i].one_process or spec.tasks[i].mode == "fly" for i in todo) else 2
        args = [(spec.tasks[i].settings(), (spec.tasks[i].rig_path, spec.tasks[i].scenario_path), keys[i],
                 str(tasks_dir.resolve()), keep_logs, float(mem)) for i in todo]
        bar = tqdm(total=len(todo), unit="task", desc=f"sweep {spec.name}", disable=not progress, leave=False)
        try:
            if serial:
                oc.cluster = {"backend": "serial", "cpus": 1, "nodes": 1}
                for i, a in zip(todo, args):
                    if stop.is_set():
                        break
                    r = run_task(*a, stop=stop)
                    if r["status"] != "interrupted":
                        oc.results[i] = r
                        oc.ran += 1
                    bar.update(1)
            elif todo:
                _run_on_ray(oc, todo, args, address, max_parallel, mem, cpus_per_task, tasks_dir, stop, bar)
        finally:
            bar.close()
            oc.interrupted = stop.is_set()
            remove_stale(tasks_dir)
    oc.wall_s = time.perf_counter() - t_start
    return oc


def _run_on_ray(oc: SweepOutcome, todo: list[int], args: list[tuple], address: str | None,
                max_parallel: int | None, mem_mib: int, cpus_per_task: int, tasks_dir: Path, stop: threading.Event,
                bar: tqdm) -> None:
    ray = _import_ray()
    started = _ray_init(ray, address, max_parallel)
    try:
        res = ray.cluster_resources()
        cpus = int(res.get("CPU", 1))
        alive = [n for n in ray.nodes() if n.get("Alive")]
        nodes = len(alive)
        fit = [n for n in alive if n.get("Resources", {}).get("CPU", 0) >= cpus_per_task
               and n.get("Resources", {}).get("memory", 0) >= mem_mib * 2**20]
        if not fit:
            best = max((n.get("Resources", {}).get("memory", 0) for n in alive), default=0) / 2**20
            raise UavtrackError(f"no Ray node offers a task's {cpus_per_task} CPU(s) and memory_mib = {mem_mib} "
                                f"(the largest offers {best:.0f} MiB): lower memory_mib in the spec")
        window = max(1, min(max_parallel or cpus // cpus_per_task, max(1, cpus // cpus_per_task)))
        oc.cluster = {"backend": "ray", "address": address or "local", "cpus": cpus, "nodes": nodes,
                      "in_flight": window}
        remote = ray.remote(run_task).options(num_cpus=cpus_per_task, max_retries=MAX_RETRIES, retry_exceptions=False,
                                              memory=int(mem_mib * 2**20))
        queue = list(zip(todo, args))
        pending: dict = {}
        while queue or pending:
            while queue and len(pending) < window and not stop.is_set():
                i, a = queue.pop(0)
                pending[remote.remote(*a)] = i
            if stop.is_set():
                for ref in pending:
                    ray.cancel(ref, force=True)
                break
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in done:
                i = pending.pop(ref)
                try:
                    r = ray.get(ref)
                except ray.exceptions.RayError as e:  # retries spent: failed this time, not cached
                    t = oc.tasks[i]
                    r = {"key": oc.keys[i], "folder": f"{t.folder}_{oc.keys[i]}", "task": t.settings(),
                         "status": "failed", "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}",
                         "metrics": {}, "timing": {}, "peak_rss_mib": None, "not_cached": True}
                else:
                    _commit_here(tasks_dir, r)
                oc.results[i] = r
                oc.ran += 1
                bar.update(1)
                bar.set_postfix(failed=sum(1 for x in oc.results if x and x["status"] == "failed"))
    finally:
        if started:
            ray.shutdown()
