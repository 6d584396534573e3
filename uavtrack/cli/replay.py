"""``uavtrack replay``: one log, or ``--watch`` a directory as a daemon."""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from uavtrack.adapters.mavlink import parse_endpoint, resolve_endpoint
from uavtrack.errors import UavtrackError
from uavtrack.replay import ReplayOptions, replay, validate_log, watch
from uavtrack.signals import StopSignals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the full pipeline over a recorded log (or watch a directory)")
    p.add_argument("input", nargs="?", help="input .mcap")
    p.add_argument("--out", help="output .mcap (default runs/<input name>)")
    p.add_argument("--watch", metavar="DIR", help="daemon: process every new finished log in DIR")
    p.add_argument("--out-dir", default="runs", help="with --watch: where outputs go (default runs/)")
    p.add_argument("--fusion", choices=("ekf", "graph"), default="ekf")
    p.add_argument("--rate", default="max", help="1.0 = the recorded rate, 2.0 = twice as fast, max = as fast as possible")
    p.add_argument("--mavlink", default=None, metavar="udpout:HOST:PORT",
                   help="send the bridge's MAVLink (setpoints, vision, commands) to this endpoint")
    p.add_argument("--mission", choices=("land", "height"), default="land", help="what the PBVS controller flies")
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
    opts = ReplayOptions(fusion=args.fusion, rate=rate, mavlink=args.mavlink, mission=args.mission,
                         workers=not args.one_process)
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
    out = Path(args.out) if args.out else Path("runs") / inp.name
    if out.suffix != ".mcap":
        raise UavtrackError(f"{out}: output must end in .mcap")
    _, meta, missing = validate_log(inp)
    for m in missing:
        print(f"uavtrack: warning: {inp}: missing {m}")
    total = float(meta["duration_s"]) if "duration_s" in meta else None
    with StopSignals() as sig, tqdm(total=total, unit="log s", desc=f"replay {inp.name}", leave=False,
                                    bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}, {rate_fmt}]"
                                    ) as bar:
        def progress(t: float) -> None:
            bar.update(t - bar.n)

        r = replay(inp, out, opts, sig.event, progress)
    print(f"wrote {out} and {out.with_suffix('.tlog')} ({r.state}): {r.frame_sets} frame sets "
          f"({r.clocks.get('multi_view_pct', 0.0):.1f} % multi-view), {r.log_s:.1f} s of log "
          f"in {r.wall_s:.1f} s ({r.speed:.2f}x real time), fusion {opts.fusion}")
    print(r.clock_line())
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
