"""Sweeps (issue 22): specs into keyed tasks, statistics and bounds, and a sweep on a local Ray that
survives a killed worker and an interrupt, resumes without redoing finished tasks, and gives each
task the metrics it gives run alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.sweep import results as R
from sim.sweep.spec import EXAMPLE, parse_spec, task_key
from uavtrack.errors import UavtrackError
from uavtrack.rig import DEFAULT_RIG, rig_from_text


def test_example_spec_parses_into_the_product_of_its_axes() -> None:
    spec = parse_spec(EXAMPLE, "example.toml")
    assert len(spec.tasks) == 4  # 2 scenarios x 2 seeds
    assert spec.varying() == ["scenario"]
    assert {t.scenario for t in spec.tasks} == {"hover", "cruise"} and {t.seed for t in spec.tasks} == {1, 2}
    assert all(t.duration_s == 1.5 and t.mode == "replay" for t in spec.tasks)


def test_spec_axes_explicit_tasks_and_dedupe() -> None:
    text = """
mode = "replay"
[axes]
scenario = "hover"
seed = {first = 3, count = 4}
extrinsic_error = [[0, 0], [1.0, 0.05]]
chroma = ["444", "420"]
[[tasks]]
scenario = "landing"
seed = 9
time_offsets_ms = [0, 5, 11]
[[tasks]]
scenario = "hover"
seed = 3
chroma = "444"
extrinsic_error = [0.0, 0.0]
"""
    spec = parse_spec(text, "s.toml")
    assert len(spec.tasks) == 4 * 2 * 2 + 1  # the second explicit task repeats one of the product
    assert sorted({t.seed for t in spec.tasks}) == [3, 4, 5, 6, 9]
    assert set(spec.varying()) == {"scenario", "extrinsic_error", "time_offsets_ms", "chroma"}
    last = spec.tasks[-1]
    assert last.time_offsets_ms == (0.0, 5.0, 11.0) and last.scenario == "landing"
    assert last.rig_path == str(DEFAULT_RIG.resolve())


@pytest.mark.parametrize("text, msg", [
    ("mode = 'fly'\n[axes]\nwind = [1.0]", "expected a table of mean_speed_m_s"),
    ("[axes]\nwind = [{mean_speed_m_s = 3.0}]", "closed loop only"),
    ("[axes]\nsky = [1]", "unknown axis 'sky'"),
    ("mode = 'walk'\n[axes]\nseed = [1]", "mode 'walk'"),
    ("[axes]\nrig = ['nope']", "no such rig file"),
    ("[axes]\nscenario = ['nope']", "not a built-in"),
    ("[axes]\nseed = {first = 1}", "axes.seed"),
    ("[axes]\nextrinsic_error = [[1.0]]", "[mm, deg]"),
    ("[axes]\nchroma = ['411']", "chroma '411'"),
    ("colour = 1", "unknown key"),
    ("name = 'x'", "no tasks"),
    ("[axes", "not valid TOML"),
])
def test_bad_specs_are_one_clear_error(text: str, msg: str) -> None:
    with pytest.raises(UavtrackError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        parse_spec(text, "bad.toml")


def test_a_wind_axis_sets_the_flights_weather() -> None:
    from sim.sweep.task import _scenario

    spec = parse_spec("mode = 'fly'\n[axes]\nscenario = ['landing_windy']\n"
                      "wind = [{mean_speed_m_s = 0.0}, {mean_speed_m_s = 5.0, direction_deg = 90.0, sigma_m_s = 0.3}]",
                      "s.toml")
    assert [t.wind for t in spec.tasks] == [(0.0, 0.0, 0.0), (5.0, 90.0, 0.3)] and spec.varying() == ["wind"]
    w = _scenario(spec.tasks[1]).wind
    assert w is not None and (w.mean_speed_m_s, w.direction_deg, w.sigma_m_s) == (5.0, 90.0, 0.3)
    assert _scenario(spec.tasks[0]).wind.calm


def test_task_keys_follow_settings_code_and_file_contents(tmp_path: Path) -> None:
    rig = tmp_path / "r.toml"
    rig.write_text(DEFAULT_RIG.read_text())
    spec = parse_spec(f"[axes]\nseed = [1, 2]\nrig = ['{rig}']", "s.toml")
    k1, k2 = (task_key(t, "code-a") for t in spec.tasks)
    assert k1 != k2 and task_key(spec.tasks[0], "code-a") == k1
    assert task_key(spec.tasks[0], "code-b") != k1
    rig.write_text(DEFAULT_RIG.read_text().replace("noise_sigma = 2.0", "noise_sigma = 2.5", 1))
    assert task_key(spec.tasks[0], "code-a") != k1  # the rig's contents, not its path


def test_set_camera_keys_touches_only_the_named_tables() -> None:
    from sim.rigvariants import set_camera_keys

    base = DEFAULT_RIG.read_text()
    text = set_camera_keys(base, {"jpeg_sampling": "420", "time_offset_s": [0.0, 0.005, 0.011]})
    rig, ref = rig_from_text(text, "v"), rig_from_text(base, "b")
    assert [c.jpeg_sampling for c in rig.cameras] == ["420"] * 3
    assert [c.time_offset_s for c in rig.cameras] == [0.0, 0.005, 0.011]
    assert rig.onboard.jpeg_sampling == ref.onboard.jpeg_sampling  # [onboard] untouched
    assert rig.onboard.time_offset_s == ref.onboard.time_offset_s
    with pytest.raises(ValueError, match="2 values for 3 cameras"):
        set_camera_keys(base, {"time_offset_s": [0.0, 0.1]})


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 1, allow_nan=False), min_size=1, max_size=40))
def test_stats_agree_with_numpy(values: list[float]) -> None:
    v = np.array(values)
    s = R.stats(values, "fused.all.pos_rmse_m")
    assert s["median"] == pytest.approx(np.median(v)) and s["worst"] == v.max() and s["n"] == len(v)
    assert s["p95"] == pytest.approx(np.percentile(v, 95))
    a = R.stats(values, "rig.availability_pct")  # more is better: its worst is the least
    assert a["worst"] == v.min() and a["p95"] == pytest.approx(np.percentile(v, 5))


def _summary() -> dict:
    spec = parse_spec("[axes]\nscenario = ['hover', 'cruise']\nseed = [1, 2]", "s.toml")
    res = []
    for t in spec.tasks:
        if t.scenario == "cruise" and t.seed == 2:
            res.append({"status": "failed", "error": "boom", "metrics": {}})
        else:
            res.append({"status": "ok", "metrics": {"fused.all.pos_rmse_m": 0.001 * t.seed,
                                                    "rig.all.pos_rmse_m": 0.002}})
    return R.aggregate(spec, spec.tasks, res, ["rig.all.pos_rmse_m"])


def test_aggregate_groups_by_condition_and_counts_failures() -> None:
    s = _summary()
    by = {c["label"]: c for c in s["conditions"]}
    assert set(by) == {"hover", "cruise"}
    assert by["hover"]["metrics"]["fused.all.pos_rmse_m"]["worst"] == 0.002
    assert by["cruise"]["failures"] == 1 and by["cruise"]["failed"][0]["seed"] == 2
    assert by["cruise"]["metrics"]["fused.all.pos_rmse_m"]["n"] == 1
    assert "failed seed 2: boom" in R.table(s)


def test_fail_above_follows_the_report_rules() -> None:
    s = _summary()
    assert R.check_bounds(s, {"fused.all.pos_rmse_m.worst": 0.003}) == []
    bad = R.check_bounds(s, {"fused.all.pos_rmse_m.p95": 0.0015})
    assert bad == ["hover: fused.all.pos_rmse_m.p95 = 0.00195 > 0.0015"]
    assert "unknown metric (nearest: fused.all.pos_rmse_m" in R.check_bounds(s, {"fused.all.pos_rms_m.p95": 1})[0]
    assert R.check_bounds(s, {"failures": 0}) == ["cruise: failures = 1 > 0"]
    with pytest.raises(UavtrackError, match="METRIC.STAT"):
        R.parse_bounds(["fused.all.pos_rmse_m=0.1"])
    with pytest.raises(UavtrackError, match="finite"):
        R.parse_bounds(["fused.all.pos_rmse_m.p95=nan"])


def test_cli_without_ray_and_bad_spec_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture) -> None:
    from uavtrack.cli import main

    spec = tmp_path / "s.toml"
    spec.write_text(EXAMPLE)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails
    assert main(["sweep", str(spec), "--out-dir", str(tmp_path / "o")]) == 1
    assert "pip install -e '.[sweep]'" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 1
    assert "no such sweep spec" in capsys.readouterr().err
    assert main(["sweep", "--example"]) == 0
    assert capsys.readouterr().out == EXAMPLE


SPEC = """
name = "t"
duration_s = 1.0
metrics = ["rig.all.pos_rmse_m", "fused.all.pos_rmse_m"]
[axes]
scenario = ["hover"]
seed = [1, 2]
[[tasks]]
scenario = "hover"
seed = 1
time_offsets_ms = [0, 5]
"""


def _wait_for(pred, timeout_s: float, what: str):  # noqa: ANN001, ANN202
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_sweep_survives_a_killed_worker_and_an_interrupt_then_resumes(tmp_path: Path) -> None:
    """One local-Ray sweep: SIGKILL to the worker running the first task (Ray runs it again), SIGINT
    to the driver once a task has committed (exit 130, no half folder); the rerun skips what is
    done; a task's metrics equal those of the same task run alone in this process."""
    from sim.sweep.driver import run_sweep
    from sim.sweep.spec import load_spec
    from sim.sweep.task import run_task

    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "out"
    tasks_dir = out / "tasks"
    p = subprocess.Popen([sys.executable, "-m", "uavtrack.cli", "sweep", str(spec_path), "--out-dir", str(out),
                          "--max-parallel", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        part = _wait_for(lambda: next(iter(tasks_dir.glob(".*.part-*")), None) if tasks_dir.is_dir() else None,
                         120, "a task to start")
        os.kill(int(part.name.split(".part-")[1].split("-")[0]), signal.SIGKILL)
        _wait_for(lambda: list(tasks_dir.glob("*/result.json")), 120, "a task to commit")
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr[-2000:]
    assert "interrupted: a rerun resumes" in stdout
    assert not list(tasks_dir.glob(".*.part-*"))  # the killed and the cancelled attempts left nothing
    committed = {d.name for d in tasks_dir.iterdir()}
    assert committed and all((tasks_dir / d / "result.json").is_file() for d in committed)
    assert len(committed) < 3

    # the rerun (a fresh driver, as a user would run it): only what is not done
    p2 = subprocess.run([sys.executable, "-m", "uavtrack.cli", "sweep", str(spec_path), "--out-dir", str(out)],
                        capture_output=True, text=True, timeout=300)
    assert p2.returncode == 0, p2.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["skipped"] == len(committed) and summary["run"]["ran"] == 3 - len(committed)
    assert [r["interrupted"] for r in summary["runs"]] == [True, False]  # both invocations, newest last
    results = [json.loads(f.read_text()) for f in sorted(tasks_dir.glob("*/result.json"))]
    status = {(r["task"]["seed"], r["task"]["time_offsets_ms"] is None): r["status"] for r in results}
    assert status == {(1, True): "ok", (2, True): "ok", (1, False): "failed"}
    bad = next(r for r in results if r["status"] == "failed")
    assert "2 values for the 3 cameras" in bad["error"]
    assert not list(out.rglob("*.mcap"))  # --keep-logs none
    for r in results:
        if r["status"] == "ok":
            assert 0 < r["metrics"]["rig.all.pos_rmse_m"] < 0.002
    assert any(c["failures"] == 1 for c in summary["conditions"])

    spec = load_spec(spec_path)
    again = run_sweep(spec, out, progress=False, serial=True)
    assert again.ran == 0 and again.skipped == 3

    alone = tmp_path / "alone"
    t = spec.tasks[1]
    r_alone = run_task(t.settings(), (t.rig_path, t.scenario_path), "k", str(alone), keep_logs="all")
    assert {"log.mcap", "run.mcap", "run.tlog", "result.json"} <= set(r_alone["files"])
    assert all((alone / r_alone["folder"] / f).is_file() for f in r_alone["files"])
    r_sweep = next(r for r in results if r["task"] == t.settings())
    assert r_alone["metrics"] == r_sweep["metrics"]  # identical, timing aside


def test_a_tasks_replay_warnings_reach_the_table() -> None:
    spec = parse_spec("[axes]\nseed = [1, 2]", "s.toml")
    res = [{"status": "ok", "metrics": {}, "warnings": ["only 20 % of the rig poses come from two or more cameras"]},
           {"status": "ok", "metrics": {}, "warnings": []}]
    s = R.aggregate(spec, spec.tasks, res)
    assert s["conditions"][0]["warned"] == [{"seed": 1, "warning": res[0]["warnings"][0], "n": 1}]
    assert "1 task(s) with replay warnings, e.g. seed 1: only 20 %" in R.table(s)
