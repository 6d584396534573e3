"""Sweep specs: axes whose product (or an explicit list) becomes tasks, each keyed by a content hash.

A task is one simulated run: record a scenario on a rig (with perturbations) and replay it, or fly
it in closed loop; then the report. Its key hashes the code (every source file of ``uavtrack`` and
``sim``), the task's settings and the contents of its rig and scenario files, so a rerun of the
same sweep skips what it finished and a change anywhere re-runs what it touches (docs/sweeps.md).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

from uavtrack.errors import UavtrackError

MODES = ("replay", "fly")
FUSIONS = ("ekf", "graph")
CHROMA = ("444", "422", "420")
AXES = ("mode", "scenario", "seed", "rig", "fusion", "extrinsic_error", "time_offsets_ms", "chroma", "noise_scale",
        "wind")
WIND_KEYS = ("mean_speed_m_s", "direction_deg", "sigma_m_s")
DEFAULT_METRICS = ("rig.all.pos_rmse_m", "fused.all.pos_rmse_m", "fused.all.yaw_rmse_deg", "fused.all.nees_pos",
                   "rig.availability_pct")
KEEP_LOGS = ("none", "failed", "all")

EXAMPLE = '''\
# A sweep spec (docs/sweeps.md): the product of [axes] becomes tasks, run on Ray.
name = "example"
mode = "replay"        # replay: record the scenario, replay it through the pipeline; fly: closed loop
duration_s = 1.5       # shorten every scenario to this [s] (omit: the scenario's own length)
# metrics gathered per condition (report names, as `uavtrack report --fail-above` takes them)
metrics = ["rig.all.pos_rmse_m", "fused.all.pos_rmse_m", "fused.all.nees_pos"]
memory_mib = 3000      # a task stopped (failed) above this resident memory; Ray schedules by it
one_process = true     # replay every stage in the task's process, one CPU per task (false: 2 worker processes, 2 CPUs)

[axes]
scenario = ["hover", "cruise"]     # built-in names or scenario .toml paths (relative to this file)
seed = [1, 2]                      # a list, or {first = 1, count = 10}
rig = ["lab"]                      # rig files: a name in rigs/ or a path (relative to this file)
fusion = ["ekf"]                   # ekf | graph
extrinsic_error = [[0.0, 0.0]]     # [mm, deg]: the pipeline's rig has every camera moved by mm, turned by deg
# time_offsets_ms = [[0, 0, 0], [0, 5, 11]]  # each external camera's trigger phase (declared in its rig)
# chroma = ["444", "420"]                    # every camera's JPEG chroma subsampling
# noise_scale = [1.0, 2.0]                   # image noise times this
# wind = [{mean_speed_m_s = 3.0, direction_deg = 30.0, sigma_m_s = 0.5}]  # mode "fly" only: the scenario's [wind] with these

# Explicit tasks, added to the product (keys as in [axes], one value each):
# [[tasks]]
# scenario = "landing"
# seed = 7
'''


@dataclass(frozen=True)
class Task:
    """One run. ``rig`` and ``scenario`` are what the user wrote, ``rig_path`` / ``scenario_path``
    the files they resolve to (a built-in scenario's path is its name)."""

    mode: str
    scenario: str
    seed: int
    rig: str
    fusion: str = "ekf"
    duration_s: float | None = None
    extrinsic_error: tuple[float, float] = (0.0, 0.0)  # [mm, deg]
    time_offsets_ms: tuple[float, ...] | None = None
    chroma: str | None = None
    noise_scale: float = 1.0
    wind: tuple[float, float, float] | None = None  # (mean [m/s], direction [deg], sigma [m/s]); None: the scenario's
    one_process: bool = True  # replay: every stage in the task's process (False: the two worker processes)
    rig_path: str = field(default="", compare=False)
    scenario_path: str = field(default="", compare=False)

    def settings(self) -> dict:
        """The task's settings as JSON values (without the resolved paths)."""
        d = asdict(self)
        d.pop("rig_path")
        d.pop("scenario_path")
        d["extrinsic_error"] = list(self.extrinsic_error)
        d["time_offsets_ms"] = list(self.time_offsets_ms) if self.time_offsets_ms is not None else None
        d["wind"] = list(self.wind) if self.wind is not None else None
        return d

    def condition(self) -> dict:
        """The settings but the seed: tasks with the same condition are one distribution."""
        d = self.settings()
        d.pop("seed")
        return d

    @property
    def folder(self) -> str:
        return f"{Path(self.scenario).stem}_s{self.seed}"


def condition_label(cond: dict, varying: list[str]) -> str:
    """A short name of a condition from the axes that vary in the sweep (all fixed: 'all')."""
    parts = []
    for k in varying:
        v = cond.get(k)
        if k == "extrinsic_error":
            parts.append(f"ext {v[0]:g}mm/{v[1]:g}deg")
        elif k == "time_offsets_ms":
            parts.append("offsets " + ("/".join(f"{x:g}" for x in v) if v else "none") + " ms")
        elif k == "scenario":
            parts.append(Path(str(v)).stem)
        elif k == "rig":
            parts.append(f"rig {Path(str(v)).stem}")
        elif k == "noise_scale":
            parts.append(f"noise x{v:g}")
        elif k == "chroma":
            parts.append(f"chroma {v}")
        elif k == "wind":
            parts.append("wind: the scenario's" if v is None else f"wind {v[0]:g} m/s sigma {v[2]:g}")
        else:
            parts.append(str(v))
    return ", ".join(parts) or "all"


@dataclass
class SweepSpec:
    name: str
    source: str
    tasks: list[Task]
    metrics: list[str]
    memory_mib: int
    axes: dict[str, list]  # axis -> its values as written (product axes only)

    def varying(self) -> list[str]:
        """Axes (seed excluded) whose value differs between tasks."""
        out = []
        for k in AXES:
            if k == "seed":
                continue
            if len({json.dumps(t.settings()[k]) for t in self.tasks}) > 1:
                out.append(k)
        return out


def _err(source: str, msg: str) -> UavtrackError:
    return UavtrackError(f"{source}: {msg}")


def _resolve_rig(value: str, base: Path, source: str) -> str:
    from uavtrack.rig import DEFAULT_RIG

    cands = [base / value, Path(value), DEFAULT_RIG.parent / value, DEFAULT_RIG.parent / f"{value}.toml"]
    for c in cands:
        if c.is_file():
            return str(c.resolve())
    raise _err(source, f"rig {value!r}: no such rig file (a path, or a name in {DEFAULT_RIG.parent})")


def _resolve_scenario(value: str, base: Path, source: str) -> str:
    from sim.scenarios import builtin_names

    if value in builtin_names():
        return value
    for c in (base / value, Path(value)):
        if c.is_file():
            return str(c.resolve())
    raise _err(source, f"scenario {value!r}: not a built-in ({', '.join(builtin_names())}) nor a file")


def _number(v: object, what: str, source: str, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or v in (float("inf"), float("-inf")):
        raise _err(source, f"{what}: expected a number, got {v!r}")
    if lo is not None and v < lo:
        raise _err(source, f"{what}: must be >= {lo:g}, got {v!r}")
    return float(v)


def _axis_values(key: str, v: object, source: str) -> list:
    """The values of axis ``key`` as written (a scalar becomes a one-value axis)."""
    if key == "seed" and isinstance(v, dict):
        bad = set(v) - {"first", "count"}
        if bad or "count" not in v:
            raise _err(source, f"axes.seed: expected {{first = N, count = M}}, got {v!r}")
        first, count = v.get("first", 1), v["count"]
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in (first, count)) or count < 1:
            raise _err(source, f"axes.seed: first and count must be integers, count >= 1 (got {v!r})")
        return list(range(first, first + count))
    list_valued = key in ("extrinsic_error", "time_offsets_ms")
    if not isinstance(v, list) or (list_valued and v and not isinstance(v[0], list)):
        v = [v]
    if not v:
        raise _err(source, f"axes.{key}: empty")
    return list(v)


def _task(values: dict, top: dict, source: str, base: Path) -> Task:
    """A task from one value per axis (``values``) over the spec's top-level defaults."""
    where = f"task {values}" if values else "task"
    mode = values.get("mode", top.get("mode", "replay"))
    if mode not in MODES:
        raise _err(source, f"mode {mode!r}: expected one of {', '.join(MODES)}")
    fusion = values.get("fusion", "ekf")
    if fusion not in FUSIONS:
        raise _err(source, f"fusion {fusion!r}: expected one of {', '.join(FUSIONS)}")
    seed = values.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _err(source, f"seed {seed!r}: expected an integer >= 0")
    scen = values.get("scenario", "hover")
    rig = values.get("rig", "lab")
    if not isinstance(scen, str) or not isinstance(rig, str):
        raise _err(source, f"{where}: scenario and rig must be strings")
    ext = values.get("extrinsic_error", [0.0, 0.0])
    if not isinstance(ext, list) or len(ext) != 2:
        raise _err(source, f"extrinsic_error {ext!r}: expected [mm, deg]")
    ext_t = (_number(ext[0], "extrinsic_error mm", source, 0.0), _number(ext[1], "extrinsic_error deg", source, 0.0))
    offs = values.get("time_offsets_ms")
    if offs is not None:
        if not isinstance(offs, list) or not offs:
            raise _err(source, f"time_offsets_ms {offs!r}: expected a list of milliseconds, one per external camera")
        offs = tuple(_number(x, "time_offsets_ms", source, 0.0) for x in offs)
    chroma = values.get("chroma")
    if chroma is not None and str(chroma) not in CHROMA:
        raise _err(source, f"chroma {chroma!r}: expected one of {', '.join(CHROMA)}")
    one = top.get("one_process", True)
    if not isinstance(one, bool):
        raise _err(source, f"one_process {one!r}: expected true or false")
    dur = top.get("duration_s")
    if dur is not None:
        dur = _number(dur, "duration_s", source, 0.1)
    wind = values.get("wind")
    if wind is not None:
        if not isinstance(wind, dict) or set(wind) - set(WIND_KEYS):
            raise _err(source, f"wind {wind!r}: expected a table of {', '.join(WIND_KEYS)}")
        if mode != "fly":
            raise _err(source, "wind acts in the closed loop only: give it with mode = \"fly\" (a recording "
                               "follows its trajectory)")
        wind = (_number(wind.get("mean_speed_m_s", 0.0), "wind.mean_speed_m_s", source, 0.0),
                _number(wind.get("direction_deg", 0.0), "wind.direction_deg", source),
                _number(wind.get("sigma_m_s", 0.0), "wind.sigma_m_s", source, 0.0))
    return Task(mode=mode, scenario=scen, seed=seed, rig=rig, fusion=fusion, duration_s=dur, extrinsic_error=ext_t,
                time_offsets_ms=offs, chroma=None if chroma is None else str(chroma),
                noise_scale=_number(values.get("noise_scale", 1.0), "noise_scale", source, 0.0), wind=wind, one_process=one,
                rig_path=_resolve_rig(rig, base, source), scenario_path=_resolve_scenario(scen, base, source))


def parse_spec(text: str, source: str, base: Path | None = None) -> SweepSpec:
    """Parse a spec's TOML ``text`` (``source`` names it in errors; paths are relative to ``base``)."""
    base = base or Path(".")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _err(source, f"not valid TOML: {e}") from None
    known = {"name", "mode", "duration_s", "metrics", "memory_mib", "one_process", "axes", "tasks"}
    bad = set(d) - known
    if bad:
        raise _err(source, f"unknown key(s) {', '.join(sorted(bad))} (known: {', '.join(sorted(known))})")
    axes_in = d.get("axes", {})
    if not isinstance(axes_in, dict):
        raise _err(source, "[axes] must be a table")
    for k in list(axes_in) + [k for t in d.get("tasks", []) if isinstance(t, dict) for k in t]:
        if k not in AXES:
            raise _err(source, f"unknown axis {k!r} (known: {', '.join(AXES)})")
    axes = {k: _axis_values(k, v, source) for k, v in axes_in.items()}
    tasks: list[Task] = []
    if axes:
        keys = list(axes)
        for combo in itertools.product(*(axes[k] for k in keys)):
            tasks.append(_task(dict(zip(keys, combo)), d, source, base))
    explicit = d.get("tasks", [])
    if not isinstance(explicit, list) or not all(isinstance(t, dict) for t in explicit):
        raise _err(source, "[[tasks]] must be an array of tables")
    tasks += [_task(t, d, source, base) for t in explicit]
    if not tasks:
        raise _err(source, "no tasks: give [axes] or [[tasks]]")
    seen: set[Task] = set()
    tasks = [t for t in tasks if not (t in seen or seen.add(t))]  # type: ignore[func-returns-value]
    metrics = d.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) and m for m in metrics):
        raise _err(source, "metrics: expected a list of metric names (as `uavtrack report --fail-above` takes)")
    mem = d.get("memory_mib", 3000)
    if isinstance(mem, bool) or not isinstance(mem, int) or mem < 200:
        raise _err(source, f"memory_mib {mem!r}: expected an integer >= 200")
    name = d.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise _err(source, "name: expected a string")
    return SweepSpec(name, source, tasks, list(metrics), mem, axes)


def load_spec(path: str | Path) -> SweepSpec:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise UavtrackError(f"{p}: no such sweep spec") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UavtrackError(f"{p}: cannot read the sweep spec ({e})") from None
    return parse_spec(text, str(p), p.parent)


# -- keys ------------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of every source file of the ``uavtrack`` and ``sim`` packages (and the built-in
    scenarios): the code a task's result came from."""
    import sim
    import uavtrack

    h = hashlib.sha256()
    for pkg in (uavtrack, sim):
        root = Path(pkg.__file__).resolve().parent
        for f in sorted([*root.rglob("*.py"), *root.rglob("*.toml")]):
            if "__pycache__" in f.parts:
                continue
            h.update(str(f.relative_to(root.parent)).encode())
            h.update(b"\0")
            h.update(f.read_bytes())
            h.update(b"\0")
    return h.hexdigest()[:16]


def _file_hash(path: str) -> str:
    from sim.scenarios import resolve

    p = Path(path) if Path(path).is_file() else resolve(path)
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16]


def task_key(task: Task, code: str | None = None) -> str:
    """The content hash naming a task's result: code version, settings, rig and scenario contents."""
    blob = json.dumps({"code": code or code_version(), "task": task.settings(),
                       "rig_sha": _file_hash(task.rig_path), "scenario_sha": _file_hash(task.scenario_path)},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]
