"""Shared fixtures: short recordings made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

# property tests draw from a fixed seed: CI runs are reproducible
settings.register_profile("uavtrack", derandomize=True, deadline=None)
settings.load_profile("uavtrack")

from sim.record import record
from sim.scenarios import load_scenario
from uavtrack.rig import load_rig


def _record(tmp_path_factory: pytest.TempPathFactory, name: str, duration: float, seed: int = 1) -> Path:
    out = tmp_path_factory.mktemp("logs") / f"{name}_{seed}.mcap"
    record(load_scenario(name, duration=duration), load_rig(), seed, out, progress=False)
    return out


@pytest.fixture(scope="session")
def cruise_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 s of the cruise scenario, seed 1."""
    return _record(tmp_path_factory, "cruise", 4.0)


@pytest.fixture(scope="session")
def record_log(tmp_path_factory: pytest.TempPathFactory):
    """Factory: record(name, duration, seed) -> path, cached per session."""
    cache: dict[tuple, Path] = {}

    def make(name: str, duration: float, seed: int = 1) -> Path:
        key = (name, duration, seed)
        if key not in cache:
            cache[key] = _record(tmp_path_factory, name, duration, seed)
        return cache[key]

    return make


@pytest.fixture(scope="session")
def run_log(cruise_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The replay output of ``cruise_log`` (EKF, workers)."""
    from uavtrack.replay import ReplayOptions, replay

    out = tmp_path_factory.mktemp("runs") / "cruise_run.mcap"
    replay(cruise_log, out, ReplayOptions(progress=False))
    return out
