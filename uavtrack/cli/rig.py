"""``uavtrack rig check|import|export``: validate a rig file; its cameras from and to calibration files.

``rig import FILE... --base RIG --out NEW`` reads OpenCV FileStorage YAML, ROS camera_info YAML
and Kalibr camchains (``uavtrack.adapters.calibfiles``) and writes a complete rig file: the base
rig with those cameras' intrinsics (and poses, where the files have them) replaced, cameras the
base lacks added. ``rig export RIG --format opencv|ros|kalibr --out-dir DIR`` writes them back.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from uavtrack.adapters.calibfiles import (FORMATS, CalibratedCamera, read_calibration, write_kalibr, write_opencv,
                                          write_ros)
from uavtrack.errors import RigError, UavtrackError
from uavtrack.rig import DEFAULT_RIG, Rig, coverage, load_rig
from uavtrack.rigfiles import CameraCalibration, load_rig_table, merge_calibrations, rig_from_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="rig files: validate and summarise")
    rs = p.add_subparsers(dest="rig_command", metavar="ACTION")
    rs.required = True
    c = rs.add_parser("check", help="validate a rig file and print cameras and volume coverage")
    c.add_argument("path", nargs="?", default=str(DEFAULT_RIG), help="rig file (default: rigs/lab.toml)")
    c.add_argument("--step", type=float, default=0.2, help="coverage grid step [m] (default 0.2)")
    c.set_defaults(func=run_check)
    i = rs.add_parser("import", help="a rig file with its cameras from calibration files (OpenCV, ROS, Kalibr YAML)")
    i.add_argument("files", nargs="+", help="OpenCV FileStorage YAML, ROS camera_info YAML or Kalibr camchain YAML")
    i.add_argument("--base", default=str(DEFAULT_RIG),
                   help="the rig whose vehicle, colours and camera settings are kept (default rigs/lab.toml)")
    i.add_argument("--out", required=True, help="the rig file to write")
    i.add_argument("--name", action="append", default=[], metavar="FILE_NAME=RIG_NAME",
                   help="rename a camera of the files (repeatable; e.g. cam0=ext1 for a Kalibr chain)")
    i.add_argument("--fisheye", action="store_true",
                   help="4-coefficient OpenCV files are cv2.fisheye (equidistant) calibrations")
    i.set_defaults(func=run_import)
    e = rs.add_parser("export", help="write a rig's cameras as calibration files")
    e.add_argument("path", nargs="?", default=str(DEFAULT_RIG), help="rig file (default: rigs/lab.toml)")
    e.add_argument("--format", choices=FORMATS, required=True,
                   help="opencv / ros: one NAME.yaml per camera; kalibr: camchain.yaml of the external cameras")
    e.add_argument("--out-dir", required=True)
    e.set_defaults(func=run_export)


def run_check(args: argparse.Namespace) -> int:
    rig = load_rig(args.path)
    print(f"rig {rig.name!r} ({args.path}): ok")
    size = rig.volume_max - rig.volume_min
    print(f"  volume      {size[0]:.1f} x {size[1]:.1f} x {size[2]:.1f} m")
    for cam in (*rig.cameras, rig.onboard):
        m = cam.model
        edge = m.rays([[-0.5, m.cy], [m.width - 0.5, m.cy]])  # through the lens model (fisheye too)
        hfov = np.degrees(np.arccos(np.clip(edge[0] @ edge[1], -1.0, 1.0)))
        where = "body" if cam is rig.onboard else "world"
        pos = cam.T_parent_cam[:3, 3]
        print(f"  camera {cam.name:6s} {m.width}x{m.height} @ {cam.rate_hz:g} Hz, fx {m.fx:.1f} {m.distortion_model}, "
              f"HFOV {hfov:.1f} deg, at {np.round(pos, 3).tolist()} ({where})")
    v = rig.vehicle
    print(f"  vehicle     {len(v.markers)} markers (r = {v.marker_radius * 1000:.0f} mm): "
          + ", ".join(f"{mk.name}/{mk.colour}" for mk in v.markers))
    print(f"  pad         at {rig.pad_position.tolist()}, {rig.pad_size:g} m")
    cov = coverage(rig, step=args.step)
    print(f"  coverage    >=1 camera {cov['ge1']:.1%}, >=2 cameras {cov['ge2']:.1%}, "
          f"all {len(rig.cameras)} {cov['all']:.1%} (grid {args.step:g} m, {cov['points']} points)")
    return 0


def _renames(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        a, sep, b = it.partition("=")
        if not sep or not a or not b:
            raise UavtrackError(f"--name: expected FILE_NAME=RIG_NAME, got {it!r}")
        out[a] = b
    return out


def import_calibrations(files: list[str], base: Rig, renames: dict[str, str],
                        fisheye: bool = False) -> dict[str, CameraCalibration]:
    """The calibrations of ``files`` by rig camera name, their poses in the rig's frames: a file's
    world / body pose as it is; a Kalibr chain's (relative to its first camera) anchored on that
    camera's pose in ``base``; no pose: the base rig's camera keeps its own."""
    out: dict[str, CameraCalibration] = {}
    for f in files:
        cams = read_calibration(f, fisheye=fisheye)
        base_names = {c.name for c in (*base.cameras, base.onboard)}

        def name_of(c: CalibratedCamera) -> str:
            """``--name``'s, else the first element of a Kalibr camera's rostopic when the base rig
            has a camera of that name (drivers name topics after cameras), else the file's."""
            if c.name in renames:
                return renames[c.name]
            t = next((s for s in c.topic.split("/") if s), "")
            return t if t in base_names else c.name

        anchor = None
        for c in cams:
            name = name_of(c)
            if name in out:
                raise RigError(f"{f}: camera {name} is in more than one file")
            if c.ref == "cam0":
                if anchor is None:  # the chain's first camera: its pose in the world from the base rig
                    try:
                        anchor = base.camera(name).T_parent_cam
                    except KeyError:
                        raise RigError(f"{f}: a Kalibr chain gives poses relative to its first camera {c.name}; "
                                       f"its rig name {name!r} is not in the base rig {base.source}, so the chain "
                                       f"has no place in the world (rename it with --name {c.name}=RIG_NAME)") from None
                assert c.T_ref_cam is not None
                out[name] = CameraCalibration(c.model, anchor @ c.T_ref_cam, "world")
            else:
                out[name] = CameraCalibration(c.model, c.T_ref_cam, c.ref)
    return out


def run_import(args: argparse.Namespace) -> int:
    base = load_rig(args.base)
    cals = import_calibrations(args.files, base, _renames(args.name), args.fisheye)
    known = {c.name: c for c in (*base.cameras, base.onboard)}
    for name, cal in cals.items():
        if cal.T_parent_cam is None and name not in known:
            raise RigError(f"camera {name}: its file has no pose and the base rig {base.source} has no camera of "
                           f"that name (its cameras: {', '.join(known)}; rename with --name)")
        if name in known and (known[name].model.width, known[name].model.height) != (cal.model.width, cal.model.height):
            print(f"uavtrack: note: camera {name}: image size {cal.model.width}x{cal.model.height} "
                  f"(the base rig had {known[name].model.width}x{known[name].model.height})")
    table = merge_calibrations(load_rig_table(args.base), cals)
    out = Path(args.out)
    header = (f"generated by uavtrack rig import from {args.base} and {', '.join(args.files)}\n"
              f"cameras from the files: {', '.join(cals)}")
    rig = rig_from_table(table, str(out), header)  # validated before anything is written
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(rig.text, encoding="utf-8")
    os.replace(tmp, out)
    for name, cal in cals.items():
        m = cal.model
        pose = "pose from the file" if cal.T_parent_cam is not None else "pose kept from the base rig"
        print(f"  camera {name:6s} {m.width}x{m.height} fx {m.fx:.2f} {m.distortion_model}, {pose}")
    print(f"wrote {out}: {len(rig.cameras)} external cameras, onboard {rig.onboard.name}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    rig = load_rig(args.path)
    d = Path(args.out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    if args.format == "kalibr":
        p = d / "camchain.yaml"
        write_kalibr(p, [(c.name, c.model, c.T_parent_cam) for c in rig.cameras])
        written.append(p)
    else:
        for c, ref in [*((c, "world") for c in rig.cameras), (rig.onboard, "body")]:
            p = d / f"{c.name}.yaml"
            if args.format == "opencv":
                write_opencv(p, c.name, c.model, c.T_parent_cam, ref)
            else:
                write_ros(p, c.name, c.model)
            written.append(p)
    print(f"wrote {', '.join(str(p) for p in written)}"
          + (" (ROS camera_info has no extrinsics: in ROS they come from TF)" if args.format == "ros" else "")
          + (" (external cameras only: the chain is one frame's)" if args.format == "kalibr" else ""))
    return 0
