"""``uavtrack sim autopilot``: the mock autopilot on its own, for MAVSDK, MAVProxy, QGroundControl."""

from __future__ import annotations

import argparse

import numpy as np

from sim.autopilot.core import MockAutopilot
from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import SigningConfig, UdpTransport
from uavtrack.errors import UavtrackError
from uavtrack.signals import StopSignals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("autopilot", help="run the mock autopilot (MAVLink 2 over UDP, PX4 SITL ports)")
    p.add_argument("--bind", default="127.0.0.1:14580", help="listen HOST:PORT (default 127.0.0.1:14580)")
    p.add_argument("--send", action="append", default=None,
                   help="peer HOST:PORT to stream to (repeatable; default 127.0.0.1:14540 and 127.0.0.1:14550)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="mode encoding (default px4)")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--signing-key", default=None, help="passphrase; enables MAVLink 2 signing (SHA-256 of it is the key)")
    p.add_argument("--permissive", action="store_true", help="with signing: also accept unsigned packets (counted)")
    p.add_argument("--failsafe-land-delay", type=float, default=None, help="hold this long after offboard loss, then land [s]")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--tlog", default=None, help="write all traffic to this .tlog")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_autopilot)


def run_autopilot(args: argparse.Namespace) -> int:
    try:
        bind = ml.parse_endpoint(args.bind)
        peers = [ml.parse_endpoint(s) for s in (args.send or ["127.0.0.1:14540", "127.0.0.1:14550"])]
    except ValueError as e:
        raise UavtrackError(str(e)) from None
    try:
        bind = (ml.resolve_endpoint(*bind)[0], bind[1])
        peers = [ml.resolve_endpoint(*p) for p in peers]
    except ValueError as e:
        raise UavtrackError(str(e)) from None
    try:
        tr = UdpTransport(bind, peers)
    except OSError as e:
        raise UavtrackError(f"cannot bind {args.bind}: {e.strerror}") from None
    if not 1 <= args.sysid <= 255:
        raise UavtrackError(f"--sysid must be 1-255, got {args.sysid}")
    signing = SigningConfig(ml.signing_key_from_passphrase(args.signing_key), args.permissive) if args.signing_key else None
    params = {"UT_FS_LAND_T": args.failsafe_land_delay} if args.failsafe_land_delay is not None else None
    try:
        ap = MockAutopilot(tr, flavour=args.flavour, sysid=args.sysid, signing=signing, tlog=args.tlog,
                           rng=np.random.default_rng(args.seed), params=params)
    except OSError as e:
        tr.close()
        raise UavtrackError(f"--tlog {args.tlog}: cannot write: {e.strerror or e}") from None
    print(f"mock autopilot ({args.flavour}) on {tr.address[0]}:{tr.address[1]} -> "
          f"{', '.join(f'{h}:{p}' for h, p in peers)}; Ctrl-C stops", flush=True)
    with StopSignals() as sig:  # SIGINT / SIGTERM: the summary below, the .tlog whole
        try:
            ap.serve(sig.event, duration=args.duration)
        finally:
            ap.close()  # flushes and closes the .tlog
    dropped = {k: v for k, v in ap.ep.counts.items() if k not in ("sent", "received")}
    print(f"stopped at t={ap.now - ap.t0:.1f} s; received {ap.ep.counts['received']}, sent {ap.ep.counts['sent']}, "
          f"dropped {dropped or 'nothing'}", flush=True)
    return sig.exit_code
