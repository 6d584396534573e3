"""``uavtrack replay``: one log, or ``--watch`` a directory as a daemon."""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from uavtrack.adapters.mavlink import parse_endpoint, resolve_endpoint
from uavtrack.core.target_servo import LAWS
from uavtrack.errors import UavtrackError
from uavtrack.logformat.source import open_log
from uavtrack.replay import ReplayOptions, replay, watch
from uavtrack.run import MISSIONS
from uavtrack.signals import StopSignals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the full pipeline over a recorded log (or watch a directory)")
    p.add_argument("input", nargs="?", help="input: a uavtrack recording (.mcap), a rosbag2 MCAP file or bag folder")
    p.add_argument("--rig", help="rig file giving or overriding the log's rig; its cameras without calibration "
                                 "come from the log's calibration and static transforms (needed for ROS 2 bags)")
    p.add_argument("--camera-topic", action="append", default=[], metavar="NAME=TOPIC",
                   help="ROS 2 bags: the image topic of rig camera NAME (default: matched by header.frame_id)")
    p.add_argument("--truth-topic", metavar="TOPIC",
                   help="ROS 2 bags: a geometry_msgs/msg/PoseStamped topic of the vehicle's true pose (mocap), for the report")
    p.add_argument("--out", help="output .mcap (default runs/<input name>)")
    p.add_argument("--watch", metavar="DIR", help="daemon: process every new finished log in DIR")
    p.add_argument("--out-dir", default="runs", help="with --watch: where outputs go (default runs/)")
    p.add_argument("--fusion", choices=("ekf", "graph"), default="ekf")
    p.add_argument("--rig-errors", choices=("white", "markov"), default="white",
                   help="how the fusion takes the rig's time-correlated errors: white with fixed inflation factors "
                        "(default), or markov: the correlated part of the position error a Gauss-Markov "
                        "state decorrelating with the distance flown, its share estimated from the poses")
    p.add_argument("--rate", default="max", help="1.0 = the recorded rate, 2.0 = twice as fast, max = as fast as possible")
    p.add_argument("--mavlink", default=None, metavar="udpout:HOST:PORT",
                   help="send the bridge's MAVLink (setpoints, vision, commands) to this endpoint")
    p.add_argument("--vision-message", choices=("odometry", "vision_position_estimate"), default="odometry",
                   help="how the pose goes to the autopilot: ODOMETRY (pose + velocity, PX4's preference) or "
                        "VISION_POSITION_ESTIMATE")
    p.add_argument("--mission", choices=MISSIONS, default=None,
                   help="what the controller flies: land or height (PBVS on the pad), follow or land_car (the target "
                        "stage tracks the rig's [target] board, its carrier masked out of the odometry; the servo on "
                        "the board); default: the log's own mission (a flight's), else land")
    p.add_argument("--servo", choices=LAWS, default=None,
                   help="a car mission's servo law (default: the log's, else pbvs)")
    p.add_argument("--refine-extrinsics", action="store_true",
                   help="refine the external cameras' extrinsics from the tracked vehicle while tracking (the world "
                        "held at the given rig's on average) and write the refined rig to OUT.rig.toml")
    p.add_argument("--one-process", action="store_true",
                   help="run every stage in this process (default: rig tracking and odometry in two worker processes, in parallel)")
    p.set_defaults(func=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    if args.rate == "max":
        rate = None
    else:
        try:
            rate = float(args.rate)
        except ValueError:
            raise UavtrackError(f"--rate: expected a number or 'max', got {args.rate!r}") from None
        if not rate > 0:
            raise UavtrackError("--rate must be > 0")
    topics = {}
    for item in args.camera_topic:
        name, sep, topic = item.partition("=")
        if not sep or not name or not topic:
            raise UavtrackError(f"--camera-topic: expected NAME=TOPIC, got {item!r}")
        topics[name] = topic
    opts = ReplayOptions(fusion=args.fusion, rig_errors=args.rig_errors, rate=rate, mavlink=args.mavlink, mission=args.mission,
                         servo=args.servo,
                         vision_message=args.vision_message,
                         workers=not args.one_process, rig=args.rig, camera_topics=topics or None,
                         truth_topic=args.truth_topic, refine_extrinsics=args.refine_extrinsics)
    if args.mavlink:  # resolved once, at start: a name that does not resolve is one line, before any work
        try:
            resolve_endpoint(*parse_endpoint(args.mavlink))
        except ValueError as e:
            raise UavtrackError(f"--mavlink: {e}") from None
    if args.watch:
        if args.input:
            raise UavtrackError("give either an input log or --watch DIR, not both")
        with StopSignals() as sig:
            watch(args.watch, args.out_dir, opts, sig.event, status=_status)
        return sig.exit_code
    if not args.input:
        raise UavtrackError("no input log (or --watch DIR)")
    inp = Path(args.input)
    out = Path(args.out) if args.out else Path("runs") / (inp.name if inp.suffix == ".mcap" else inp.name + ".mcap")
    if out.suffix != ".mcap":
        raise UavtrackError(f"{out}: output must end in .mcap")
    src = open_log(inp, opts.rig, opts.camera_topics, opts.truth_topic)
    print(f"{inp.name}: {'ROS 2 bag' if src.kind == 'ros2' else 'uavtrack recording'}; {src.rig_source}")
    for n in src.notes:
        print(f"uavtrack: note: {inp}: {n}")
    for m in src.missing:
        print(f"uavtrack: warning: {inp}: missing {m}")
    total = float(src.meta["duration_s"]) if "duration_s" in src.meta else src.duration_s()
    with StopSignals() as sig, tqdm(total=total, unit="log s", desc=f"replay {inp.name}", leave=False,
                                    bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}, {rate_fmt}]"
                                    ) as bar:
        def progress(t: float) -> None:
            bar.update(t - bar.n)

        r = replay(src, out, opts, sig.event, progress)
    print(f"wrote {out} and {out.with_suffix('.tlog')} ({r.state}): {r.frame_sets} frame sets "
          f"({r.clocks.get('multi_view_pct', 0.0):.1f} % multi-view), {r.log_s:.1f} s of log "
          f"in {r.wall_s:.1f} s ({r.speed:.2f}x real time), fusion {opts.fusion}"
          f"{', rig errors markov' if opts.rig_errors == 'markov' else ''}")
    print(r.clock_line())
    if r.target_line():
        print(r.target_line())
    if args.refine_extrinsics:
        print(r.extrinsics_line())
    for w in r.warnings():
        print(f"uavtrack: warning: {inp}: {w}")
    if not r.read.complete:
        print(f"uavtrack: warning: {inp}: {r.damage_text()}")
    return sig.exit_code


def _status(text: str) -> None:
    """A daemon's status line; a closed stdout does not stop the daemon."""
    try:
        print(text, flush=True)
    except (BrokenPipeError, ValueError):
        pass
