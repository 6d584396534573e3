"""Rig files and the cameras' calibrations from elsewhere: calibration files, a log's own topics.

A rig file's cameras may leave their calibration out (only ``name`` and the keys that are not
calibration: rate, exposure, ...), or the file may have no ``[[cameras]]`` at all: the cameras then
come from somewhere else (``uavtrack rig import`` from calibration files; ``uavtrack replay --rig``
from the log's calibration topics and static transforms). The merging works on the rig's TOML
table, so that the merged rig is a complete rig file again (:func:`rig_text`), which is what a log
embeds and the tracking workers parse.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from uavtrack.config import dump_toml, load_toml
from uavtrack.core.camera import CameraModel
from uavtrack.errors import RigError
from uavtrack.rig import Rig, parse_rig

Array = NDArray[np.float64]

# the keys of a rig camera that a calibration gives (intrinsics and pose); the others (rate,
# exposure, noise, the simulator's sensor) are the rig file's
CALIBRATION_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "distortion_model", "distortion", "position", "rotation")
INTRINSIC_KEYS = CALIBRATION_KEYS[:8]


@dataclass(frozen=True)
class CameraCalibration:
    """What a source knows of one camera: its model, and its pose in its parent (T_world_cam for an
    external camera, T_body_cam for the onboard one) when it knows it."""

    model: CameraModel
    T_parent_cam: Array | None = None
    parent: str = "world"  # "world" or "body"


def calibration_table(cal: CameraCalibration) -> dict[str, Any]:
    """The rig-file keys of a calibration (pose keys only when it has a pose)."""
    m = cal.model
    t: dict[str, Any] = {"width": m.width, "height": m.height, "fx": m.fx, "fy": m.fy, "cx": m.cx, "cy": m.cy,
                         "distortion_model": m.distortion_model, "distortion": [float(x) for x in m.dist]}
    if cal.T_parent_cam is not None:
        t["position"] = [float(x) for x in cal.T_parent_cam[:3, 3]]
        t["rotation"] = [[float(x) for x in row] for row in cal.T_parent_cam[:3, :3]]
    return t


def load_rig_table(path: str | Path) -> dict[str, Any]:
    return load_toml(path, RigError)


def uncalibrated_cameras(data: Mapping[str, Any]) -> list[str]:
    """The names of the rig table's cameras (external and onboard) that lack any intrinsic."""
    out = []
    for c in [*data.get("cameras", []), *([data["onboard"]] if isinstance(data.get("onboard"), dict) else [])]:
        if isinstance(c, dict) and any(k not in c for k in ("width", "height", "fx", "fy", "cx", "cy")):
            out.append(str(c.get("name", "?")))
    return out


def has_all_cameras(data: Mapping[str, Any]) -> bool:
    """Whether the table has external cameras and an onboard camera, each with its intrinsics."""
    return bool(data.get("cameras")) and isinstance(data.get("onboard"), dict) and not uncalibrated_cameras(data)


def merge_calibrations(data: Mapping[str, Any], cals: Mapping[str, CameraCalibration],
                       add_missing: bool = True) -> dict[str, Any]:
    """A copy of the rig table with each named camera's calibration keys replaced by ``cals``'s
    (a calibration without a pose keeps the camera's pose). ``add_missing``: cameras of ``cals``
    that the table does not have are added (external ones as ``[[cameras]]``, a body-mounted one as
    ``[onboard]`` when the table has none), with the rig defaults for everything else."""
    out = copy.deepcopy(dict(data))
    cams = out.setdefault("cameras", [])
    tables = {str(c.get("name")): c for c in cams if isinstance(c, dict)}
    onboard = out.get("onboard") if isinstance(out.get("onboard"), dict) else None
    if onboard is not None:
        tables[str(onboard.get("name"))] = onboard
    for name, cal in cals.items():
        t = tables.get(name)
        if t is None:
            if not add_missing:
                continue
            t = {"name": name}
            if cal.parent == "body":
                if onboard is not None:
                    continue  # the rig has its own onboard camera: a second body camera is not one we use
                out["onboard"] = onboard = t
            else:
                cams.append(t)
            tables[name] = t
        for k in CALIBRATION_KEYS:
            if k in ("position", "rotation") and cal.T_parent_cam is None:
                continue
            t.pop(k, None)
        t.update(calibration_table(cal))
    if not cams:
        out.pop("cameras")
    return out


def rig_text(data: Mapping[str, Any], header: str = "") -> str:
    """The TOML text of a rig table (the first lines a comment saying where it came from)."""
    return dump_toml(dict(data), header)


def rig_from_table(data: Mapping[str, Any], source: str, header: str = "") -> Rig:
    """Validate a merged rig table as a rig file (the rig's ``text`` is its TOML)."""
    text = rig_text(data, header)
    return parse_rig(tomllib.loads(text), source, text)



def with_extrinsic_corrections(rig: Rig, corrections: Mapping[str, Any], header: str) -> Rig:
    """``rig`` with each named external camera moved by its correction (6,) [dtheta rad, dp m]
    (world frame: ``uavtrack.core.extrinsics.apply_correction`` of its ``T_world_cam``); the rest
    of the rig file as it was."""
    from uavtrack.core.extrinsics import apply_correction

    cals = {c.name: CameraCalibration(c.model, apply_correction(c.T_parent_cam, np.asarray(corrections[c.name], float)),
                                      "world")
            for c in rig.cameras if c.name in corrections}
    return rig_from_table(merge_calibrations(tomllib.loads(rig.text), cals, add_missing=False), rig.source, header)
