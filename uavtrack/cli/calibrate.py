"""``uavtrack calibrate WAND.mcap --rig START.toml --out CALIBRATED.toml``: the rig's cameras from a wand log."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from uavtrack.errors import UavtrackError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="the external cameras' poses (and intrinsics) from a wand log")
    p.add_argument("log", help="a wand recording (.mcap; `uavtrack sim record --scenario wand`)")
    p.add_argument("--rig", required=True, help="the start rig: intrinsics and rough extrinsics, vehicle and settings")
    p.add_argument("--out", required=True, help="the calibrated rig file to write (plus OUT_<camera>.yaml, OpenCV)")
    p.add_argument("--intrinsics", action="store_true",
                   help="refine each camera's focal lengths, principal point and lens distortion too")
    p.add_argument("--fix-distortion", action="store_true",
                   help="with --intrinsics: keep the start rig's distortion coefficients (focal lengths and principal "
                        "points only)")
    p.add_argument("--html", help="write the report with plots here")
    p.add_argument("--json", help="write the report as JSON here")
    p.add_argument("--wand", help="a TOML file with the wand's [wand] table (default: the log's metadata)")
    p.add_argument("--stride", type=int, default=2, help="examine every N-th image of each camera (default 2)")
    p.add_argument("--skip-unseen", action="store_true",
                   help="calibrate the cameras that see the wand; keep the others' start poses")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from uavtrack.adapters.calibfiles import write_opencv
    from uavtrack.adapters.mcaplog import read_metadata, summary_topics
    from uavtrack.calibrate import calibrate, observe, table_text, wand_from_meta, wand_from_toml, write_html
    from uavtrack.logformat import topics as tp
    from uavtrack.rig import load_rig
    from uavtrack.rigfiles import load_rig_table

    if args.stride < 1:
        raise UavtrackError("--stride must be >= 1")
    if args.fix_distortion and not args.intrinsics:
        raise UavtrackError("--fix-distortion goes with --intrinsics (without it nothing of the lens is refined)")
    out = Path(args.out)
    if out.suffix != ".toml":
        raise UavtrackError(f"{out}: the calibrated rig must end in .toml")
    table = load_rig_table(args.rig)
    cams = [c for c in table.get("cameras", []) if isinstance(c, dict)]
    no_pose = [str(c.get("name", "?")) for c in cams if "position" not in c or "rotation" not in c]
    initialise = bool(cams) and len(no_pose) == len(cams)
    if no_pose and not initialise:
        raise UavtrackError(f"{args.rig}: cameras {', '.join(no_pose)} have no position / rotation: give every "
                            f"external camera's extrinsics (a rough start) or none (initialised from the wand)")
    if initialise:  # parsed with placeholder poses; the calibration places the cameras itself
        from uavtrack.rigfiles import rig_from_table

        placeholder = {**table, "cameras": [{**c, "position": [0.0, 0.0, 0.0],
                                             "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}
                                            for c in cams]}
        start = rig_from_table(placeholder, str(args.rig))
    else:
        start = load_rig(args.rig)
    log = Path(args.log)
    in_log = sorted(c for c in (tp.camera_of_image_topic(t) for t in summary_topics(log)) if c)
    missing = [c.name for c in start.cameras if c.name not in in_log]
    if missing:
        raise UavtrackError(f"{args.rig}: cameras {', '.join(missing)} are not in {log} "
                            f"(the rig's: {', '.join(c.name for c in start.cameras)}; the log's: {', '.join(in_log)})")
    wand = wand_from_toml(args.wand) if args.wand else wand_from_meta(read_metadata(log).get(tp.META, {}), str(log))
    for c in wand.colours:
        if c not in start.colours:
            raise UavtrackError(f"wand colour {c!r} is not a colour of the start rig ({', '.join(start.colours)})")
    print(f"{log.name}: wand {' / '.join(f'{o * 1e3:.0f}' for o in wand.offsets)} mm "
          f"({', '.join(wand.colours)}); start rig {args.rig}"
          + (" (no extrinsics: initialised from essential matrices of the wand)" if initialise else ""))
    obs = observe(log, start, wand, stride=args.stride)
    cal = calibrate(obs, start, wand, intrinsics=args.intrinsics, distortion=not args.fix_distortion,
                    skip_unseen=args.skip_unseen,
                    start_table=table, progress=lambda s: print(f"  {s} ...", flush=True), initialise=initialise)
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(cal.rig.text, encoding="utf-8")
    os.replace(tmp, out)
    yamls = []
    for c in cal.rig.cameras:
        y = out.with_name(f"{out.stem}_{c.name}.yaml")
        write_opencv(y, c.name, c.model, c.T_parent_cam, "world")
        yamls.append(y.name)
    print(table_text(cal.report))
    if args.json:
        Path(args.json).write_text(json.dumps(cal.report, indent=1), encoding="utf-8")
    if args.html:
        write_html(args.html, cal.report, obs, [c.name for c in start.cameras],
                   [(c.model.width, c.model.height) for c in start.cameras])
    print(f"wrote {out} and {', '.join(yamls)}" + (f", {args.json}" if args.json else "") + (f", {args.html}" if args.html else ""))
    if not cal.ground_found:
        print("uavtrack: warning: no ground frame in the log: the calibrated cameras are in the start rig's world")
    return 0
