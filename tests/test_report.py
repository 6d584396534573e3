"""Replay and report: the numbers agree with evo; bounds fail with a message; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uavtrack.cli import main
from uavtrack.report import compute, export_tum, flatten, load_run


def test_report_agrees_with_evo(run_log: Path, tmp_path: Path) -> None:
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    run = load_run(run_log)
    m = compute(run)
    export_tum(run, tmp_path)
    for src in ("rig", "fused", "odometry"):
        est = file_interface.read_tum_trajectory_file(str(tmp_path / f"{src}.tum"))
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / f"{src}_truth.tum"))
        ref, est = sync.associate_trajectories(ref, est)
        assert est.num_poses == m["sources"][src]["phases"]["all"]["n"]
        ape = em.APE(em.PoseRelation.translation_part)
        ape.process_data((ref, est))
        ours = m["sources"][src]["phases"]["all"]["ate"]
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            assert ape.get_statistic(getattr(em.StatisticsType, k)) == pytest.approx(ours[k], rel=1e-6, abs=1e-12), (src, k)
        for key, delta, unit in (("rpe_per_m", 1.0, em.Unit.meters),
                                 ("rpe_per_s", m["sources"][src]["rpe_per_s"]["delta_frames"], em.Unit.frames)):
            rpe = em.RPE(em.PoseRelation.translation_part, delta, unit, all_pairs=False)
            rpe.process_data((ref, est))
            assert rpe.get_statistic(em.StatisticsType.rmse) == pytest.approx(m["sources"][src][key]["rmse"], rel=1e-6)


def test_report_figures_are_plausible(run_log: Path) -> None:
    m = compute(load_run(run_log))
    rig, fused = m["sources"]["rig"]["phases"]["all"], m["sources"]["fused"]["phases"]["all"]
    assert rig["pos_rmse_m"] < 0.002 and fused["pos_rmse_m"] < 0.002
    assert m["sources"]["rig"]["availability_pct"] == 100.0
    assert "cruise" in m["sources"]["rig"]["phases"]
    flat = flatten(m)
    assert flat["fused.all.pos_rmse_m"] == fused["pos_rmse_m"]
    assert flat["latency.rig_ms.p99"] > 0


def test_report_cli_outputs_and_fail_above(run_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    js, page = tmp_path / "m.json", tmp_path / "r.html"
    assert main(["report", str(run_log), "--json", str(js), "--html", str(page), "--tum", str(tmp_path / "tum")]) == 0
    data = json.loads(js.read_text())
    assert data["sources"]["fused"]["phases"]["all"]["n"] > 50
    assert "data:image/png;base64," in page.read_text()
    rc = main(["report", str(run_log), "--fail-above", "rig.all.pos_rmse_m=1e-9", "--fail-above", "no.such=1"])
    err = capsys.readouterr().out
    assert rc == 1 and "rig.all.pos_rmse_m" in err and "no.such: unknown metric" in err


def test_report_on_a_recording_says_what_it_cannot_do(cruise_log: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["report", str(cruise_log)]) == 0
    assert "run `uavtrack replay` on it first" in capsys.readouterr().out


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 10])
def test_bad_input_is_one_line(tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture) -> None:
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    for argv in (["report", str(p)], ["replay", str(p), "--out", str(tmp_path / "o.mcap")]):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("uavtrack: error:")
    assert not (tmp_path / "o.mcap").exists()


def test_report_runs_the_consistency_test_and_flags_overconfidence(run_log: Path) -> None:
    """Each source's NEES test is in the JSON; a covariance shrunk 10x (NEES x 10) is flagged in the
    table and the JSON as not consistent, while the run as recorded is judged on its own figures."""
    from uavtrack.report import table

    run = load_run(run_log)
    m = compute(run)
    b = m["sources"]["rig"]["phases"]["all"]
    t = b["nees_pos_test"]
    assert t["n"] == b["n"] and t["tau"] >= 1.0 and t["bounds"][0] < 3.0 < t["bounds"][1]
    assert b["covariance"] == ("consistent" if t["consistent"] and b["nees_rot_test"]["consistent"]
                               else "covariance not consistent")
    run.sources["rig"].cov = run.sources["rig"].cov / 10.0
    m2 = compute(run)
    b2 = m2["sources"]["rig"]["phases"]["all"]
    assert b2["nees_pos"] == pytest.approx(10 * b["nees_pos"], rel=1e-6)
    assert b2["covariance"] == "covariance not consistent"
    assert "! covariance not consistent" in table(m2) and "rig all" in table(m2)
