"""``uavtrack rig check PATH``: validate a rig file and summarise it."""

from __future__ import annotations

import argparse

import numpy as np

from uavtrack.rig import DEFAULT_RIG, coverage, load_rig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="rig files: validate and summarise")
    rs = p.add_subparsers(dest="rig_command", metavar="ACTION")
    rs.required = True
    c = rs.add_parser("check", help="validate a rig file and print cameras and volume coverage")
    c.add_argument("path", nargs="?", default=str(DEFAULT_RIG), help="rig file (default: rigs/lab.toml)")
    c.add_argument("--step", type=float, default=0.2, help="coverage grid step [m] (default 0.2)")
    c.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    rig = load_rig(args.path)
    print(f"rig {rig.name!r} ({args.path}): ok")
    size = rig.volume_max - rig.volume_min
    print(f"  volume      {size[0]:.1f} x {size[1]:.1f} x {size[2]:.1f} m")
    for cam in (*rig.cameras, rig.onboard):
        m = cam.model
        hfov = np.degrees(2 * np.arctan(m.width / 2 / m.fx))
        where = "body" if cam is rig.onboard else "world"
        pos = cam.T_parent_cam[:3, 3]
        print(f"  camera {cam.name:6s} {m.width}x{m.height} @ {cam.rate_hz:g} Hz, fx {m.fx:.1f}, "
              f"HFOV {hfov:.1f} deg, at {np.round(pos, 3).tolist()} ({where})")
    v = rig.vehicle
    print(f"  vehicle     {len(v.markers)} markers (r = {v.marker_radius * 1000:.0f} mm): "
          + ", ".join(f"{mk.name}/{mk.colour}" for mk in v.markers))
    print(f"  pad         at {rig.pad_position.tolist()}, {rig.pad_size:g} m")
    cov = coverage(rig, step=args.step)
    print(f"  coverage    >=1 camera {cov['ge1']:.1%}, >=2 cameras {cov['ge2']:.1%}, "
          f"all {len(rig.cameras)} {cov['all']:.1%} (grid {args.step:g} m, {cov['points']} points)")
    return 0
