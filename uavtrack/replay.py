"""The replay daemon: a recorded log through the full pipeline (rig, odometry, fusion, PBVS, MAVLink).

``replay(in, out)`` is the API function; ``watch(dir, out_dir)`` the daemon loop. A log is
validated first (MCAP magic, embedded rig, cameras present); a truncated log is read up to the
damage (every complete message), and what was missing is reported. The output (written to
``OUT.part`` and renamed when finished, so a finished name is always a whole file) holds what the
report needs from the input (truth, calibration, transforms, attachments, metadata), the images
and the IMU (so the output opens on its own in Foxglove), plus the run topics (``uavtrack.outlog``); the bridge's MAVLink traffic also goes to ``OUT.tlog``.

PBVS runs on the fused estimate in open loop (the recorded vehicle does not obey it): its commands
are what the controller would have sent, and they go to ``mavlink`` (an autopilot endpoint) when
given, otherwise to an in-memory sink. A stop request (SIGINT/SIGTERM in the CLI) ends the run at
the next message and finishes the output with everything processed so far.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from uavtrack import __version__
from uavtrack.adapters.mavlink import UdpTransport, memory_pair, parse_endpoint
from uavtrack.adapters.mcaplog import (LogMessage, McapLogWriter, ReadReport, is_complete, read_attachments, read_messages,
                                       read_messages_fast, read_metadata)
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.adapters.recording import image_from_message
from uavtrack.bridge import MavlinkBridge
from uavtrack.companion import Companion
from uavtrack.core.servo import PbvsController
from uavtrack.errors import LogError, RigError, UavtrackError
from uavtrack.outlog import RunLogWriter
from uavtrack.pipeline import FrameSetGrouper, Pipeline, imu_from_message
from uavtrack.rig import Rig, rig_from_text
from uavtrack.workers import OdometryResult, TrackingWorkers

COPIED_PREFIXES = ("/truth/", "/tf")
START_AT_NS = 1_500_000_000


@dataclass
class ReplayOptions:
    fusion: str = "ekf"
    rate: float | None = None  # None: as fast as possible; 1.0: the recorded rate
    mavlink: str | None = None  # "udpout:HOST:PORT" or None (in-memory sink)
    mission: str = "land"
    progress: bool = True
    workers: bool = True  # rig tracking and odometry in worker processes (uavtrack.workers)


@dataclass
class ReplayResult:
    out: Path
    frame_sets: int = 0
    log_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False
    read: ReadReport = field(default_factory=ReadReport)
    missing: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=dict)

    @property
    def speed(self) -> float:
        return self.log_s / self.wall_s if self.wall_s > 0 else float("nan")


def validate_log(path: str | Path) -> tuple[Rig, dict[str, str], list[str]]:
    """Check a log is usable before running: returns (rig, recording metadata, what is missing).
    Raises :class:`LogError` (one line) for an unusable log."""
    p = Path(path)
    att = read_attachments(p)  # raises LogError for a missing file or bad magic
    if "rig.toml" not in att:
        raise LogError(f"{p}: no embedded rig (attachment rig.toml): not a uavtrack recording")
    try:
        rig = rig_from_text(att["rig.toml"].decode(errors="replace"), f"{p}:rig.toml")
    except RigError as e:
        raise LogError(f"{p}: embedded rig is invalid: {e}") from None
    meta = read_metadata(p).get("uavtrack", {})
    missing = []
    seen: set[str] = set()
    want = {f"/cam/{c.name}/image" for c in (*rig.cameras, rig.onboard)} | {"/truth/pose", "/imu"}
    for m in read_messages(p):  # one pass over the first seconds tells which topics exist
        seen.add(m.topic)
        if want <= seen or m.log_time_ns > 2_000_000_000:
            break
    for t in sorted(want - seen):
        missing.append(t)
    if not any(t.startswith("/cam/") and t in seen for t in want):
        raise LogError(f"{p}: no camera images in the first 2 s: nothing to track")
    if not is_complete(p):
        missing.append("end of file (truncated or still being written: complete messages are recovered)")
    return rig, meta, missing


def replay(in_path: str | Path, out_path: str | Path, opts: ReplayOptions | None = None,
           stop: threading.Event | None = None, on_progress: Callable[[float], None] | None = None) -> ReplayResult:
    """Run the pipeline over ``in_path`` and write ``out_path``. ``stop`` ends it early (cleanly)."""
    o = opts or ReplayOptions()
    inp, out = Path(in_path), Path(out_path)
    if inp.resolve() == out.resolve():
        raise UavtrackError(f"{out}: output would overwrite the input")
    # the workers start first: their imports overlap the checks and set-up here
    workers = TrackingWorkers() if o.workers else None
    transport = sink = None
    try:
        rig, meta, missing = validate_log(inp)
        pipe = Pipeline(rig, fusion=o.fusion)
        if o.mavlink:
            try:
                host, port = parse_endpoint(o.mavlink)
                transport = UdpTransport(("127.0.0.1" if host in ("127.0.0.1", "localhost") else "0.0.0.0", 0),
                                         [(host, port)], learn_peers=False)
            except (ValueError, OSError) as e:
                raise UavtrackError(f"--mavlink: {e}") from None
        else:
            transport, sink = memory_pair(maxlen=1024)  # nobody reads the sink: bounded
        writer = McapLogWriter(out)
    except BaseException:
        for c in (workers, transport, sink):
            if c is not None:
                c.close()
        raise
    res = ReplayResult(out, missing=missing)
    ext_names = {c.name for c in rig.cameras}
    if workers is not None:
        workers.configure(rig.text, vertical=pipe.odometry_vertical, has_fusion=pipe.fusion is not None,
                          grids=pipe.tracker.grids, onboard_grid=pipe.odometry.grid)
    wall0 = time.perf_counter()
    t_log0: int | None = None
    clock = [0.0]
    bridge = MavlinkBridge(transport, tlog=out.with_suffix(".tlog"), clock=lambda: clock[0])
    ctl = PbvsController(rig.pad_position, rig.vehicle.rest_height)
    comp = Companion(bridge, ctl)
    run = RunLogWriter(writer)
    t_now = [0]
    bridge.ep.tap = lambda d, data, msgs: run.mavlink(t_now[0], d, data, msgs)
    n_ctl_events = 0
    decode_ms: dict[str, float] = {}

    def _handle(out_, n_events: int) -> int:
        """Emit one pipeline output, report progress, log the controller's new events."""
        _emit(out_, run, comp, ctl, o, res, decode_ms)
        if on_progress is not None and out_.rig is not None:
            on_progress(res.log_s)
        for t_ev, text in ctl.events[n_events:]:
            run.event(t_ev, "controller", text)
        return len(ctl.events)
    try:
        for name, data in read_attachments(inp).items():
            writer.attach(name, data, "application/toml" if name.endswith(".toml") else "application/octet-stream")
        writer.metadata("uavtrack.input", {**meta, "path": str(inp)})
        writer.metadata("uavtrack", {"kind": "replay", "version": __version__, "fusion": o.fusion,
                                     "input": inp.name, "phases": meta.get("phases", ""),
                                     "scenario": meta.get("scenario", ""), "rig": rig.name})
        # aux: a plain message's decode ms; the stamp of a "rig" / "odo" item (see _prefetch)
        for kind, m, img, aux in _prefetch(inp, res.read, rig.onboard.name, stop, ext_names, workers):
            if stop is not None and stop.is_set():
                res.interrupted = True
                break
            if kind == "rig":  # a frame set the workers have tracked: its result, in log order
                r = workers.result()
                decode_ms.update(r.decode_ms)
                if r.corrupt:
                    res.counts["corrupt_frames"] = res.counts.get("corrupt_frames", 0) + len(r.corrupt)
                n_ctl_events = _handle(pipe.on_rig_result(r.est, r.last, r.velocity, r.rig_ms), n_ctl_events)
                continue
            t = m.log_time_ns
            if t_log0 is None:
                t_log0 = t
            if o.rate:
                ahead = (t - t_log0) * 1e-9 / o.rate - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(min(ahead, 0.5))
            clock[0] = t * 1e-9
            t_now[0] = t
            res.log_s = max(res.log_s, (t - t_log0) * 1e-9)
            if m.topic.startswith(COPIED_PREFIXES) or m.topic.endswith("/calibration"):
                writer.write_copy(m)
                continue
            # the output is self-contained: images and IMU open beside the estimates; images go into
            # chunks of their own so that the report reads the small topics without them
            if m.topic.endswith("/image"):
                writer.write_bulk_copy(m)
            elif m.topic == "/imu":
                writer.write_copy(m)
            if m.topic == "/imu":
                try:
                    pipe.on_imu(t, *imu_from_message(m.data))
                except (ValueError, KeyError, TypeError):
                    res.counts["imu_bad"] = res.counts.get("imu_bad", 0) + 1
                continue
            if kind == "odo":  # an onboard frame the odometry worker runs: the fusion's side here
                t_img = aux
                if pipe.needs_fused_for_odometry(t_img):
                    workers.send_fused(pipe.fusion.estimate(t_img))
                r = workers.result()
                if not isinstance(r, OdometryResult) or r.t_ns != t_img:
                    raise UavtrackError("tracking workers out of step with the log")  # a bug, not bad input
                decode_ms[rig.onboard.name] = r.decode_ms
                if r.corrupt:
                    res.counts["corrupt_frames"] = res.counts.get("corrupt_frames", 0) + 1
                n_ctl_events = _handle(pipe.on_odometry_result(r.step), n_ctl_events)
                continue
            im = image_from_message(m)
            if im is None or (workers is not None and im.camera in ext_names):
                continue
            decode_ms[im.camera] = aux
            if img is None:
                res.counts["corrupt_frames"] = res.counts.get("corrupt_frames", 0) + 1
            n_ctl_events = _handle(pipe.on_image(im.camera, im.t_ns, img), n_ctl_events)
        if not res.interrupted:
            _emit(pipe.flush(), run, comp, ctl, o, res, decode_ms)
        if workers is not None:
            wc = workers.close()
            rig_counts, odo_counts = wc.get("rig", {}), wc.get("odometry", {})
            for k in ("odometry_worker_peak_rss_mib", "odometry_worker_cpu_s"):
                if wc.get(k) is not None:
                    odo_counts[k] = wc[k]
        else:
            rig_counts, odo_counts = dict(pipe.tracker.counts), dict(pipe.odometry.counts)
        workers = None
        res.counts.update({"rig": rig_counts, "odometry": odo_counts,
                           "fusion": dict(pipe.fusion.counts) if pipe.fusion is not None else {},
                           "mavlink": dict(bridge.ep.counts)})
        res.wall_s = time.perf_counter() - wall0
        writer.metadata("uavtrack.replay", {
            "frame_sets": str(res.frame_sets), "log_s": f"{res.log_s:.3f}", "wall_s": f"{res.wall_s:.3f}",
            "interrupted": str(res.interrupted), "read_complete": str(res.read.complete),
            "read_problem": res.read.problem, "missing": "; ".join(res.missing)})
        writer.close()
    except BaseException:
        # an unexpected failure must not leave a half file under the final name
        writer.abort()
        raise
    finally:
        if workers is not None:
            workers.close(timeout=1.0)
        bridge.close()
        if sink is not None:
            sink.close()
    return res


def _prefetch(path: Path, report: ReadReport, onboard: str, stop: threading.Event | None,
              ext_names: set[str] | None = None, workers: TrackingWorkers | None = None,
              depth: int = 1600, batch: int = 32) -> "Iterator[tuple[str, LogMessage | None, np.ndarray | None, float]]":
    """Read and JPEG-decode in a second thread (``cv2.imdecode`` releases the GIL), ``depth``
    messages ahead of the pipeline, handed over ``batch`` at a time (one queue operation per
    batch, not per message); yields (kind, message, decoded image or None, aux): aux is the decode
    ms of a plain message, the stamp of a "rig" or "odo" item.

    ``kind`` is "msg" for a message to handle here. With ``workers``, images are not decoded here:
    each complete external frame set goes to the rig worker as soon as it is read, and
    ``("rig", None, None, t_ns)`` takes its place in the stream where the sequential pipeline would
    have tracked it (the same :class:`FrameSetGrouper` rule: all cameras in, a newer external
    stamp, or an onboard image at or after it); each onboard image goes to the odometry worker and
    comes out as ``("odo", message, None, t_ns)``, t_ns its stamp (its result is due there)."""
    q: queue.Queue = queue.Queue(maxsize=max(depth // batch, 2))
    done = object()
    quit_ = threading.Event()
    pending: list = []

    def flush() -> None:
        if workers is not None:
            workers.flush_stream()
        while pending and not quit_.is_set():
            try:
                q.put(pending[:], timeout=0.1)
                pending.clear()
                return
            except queue.Full:
                continue

    def put(item) -> None:
        pending.append(item)
        if len(pending) >= batch:
            flush()

    def work() -> None:
        sets = FrameSetGrouper(ext_names or set())

        def hand_over(sets_done: list[tuple[int, dict]]) -> None:
            for t, jpegs in sets_done:
                workers.submit_frame_set(t, jpegs)
                put(("rig", None, None, t))

        try:
            # a complete log by its chunk index (struct-parsed), a truncated one by the forward scan
            for m in read_messages_fast(path, None, report):
                if quit_.is_set():
                    break
                img, ms = None, 0.0
                im = image_from_message(m)
                if im is not None and workers is not None and im.camera in sets.names:
                    completed = sets.add(im.camera, im.t_ns, im.jpeg)
                    # a newer stamp closes the pending set before this image; a complete set after it
                    hand_over([c for c in completed if c[0] != im.t_ns])
                    put(("msg", m, None, 0.0))
                    hand_over([c for c in completed if c[0] == im.t_ns])
                    continue
                if im is not None and workers is not None and im.camera == onboard:
                    hand_over(sets.before_onboard(im.t_ns))
                    workers.submit_onboard(im.t_ns, im.jpeg)
                    put(("odo", m, None, im.t_ns))
                    continue
                if im is not None:
                    t0 = time.perf_counter()
                    img = decode_jpeg(im.jpeg, grey=(im.camera == onboard))
                    ms = (time.perf_counter() - t0) * 1e3
                put(("msg", m, img, ms))
            if workers is not None and not quit_.is_set():
                hand_over(sets.flush())
            flush()
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            flush()
            q.put(e)
        q.put(done)

    th = threading.Thread(target=work, name="uavtrack-prefetch", daemon=True)
    th.start()
    try:
        while True:
            item = q.get()
            if item is done:
                break
            if isinstance(item, BaseException):
                raise item
            yield from item
    finally:
        quit_.set()
        th.join(2)


def _emit(out, run: RunLogWriter, comp: Companion, ctl: PbvsController, o: ReplayOptions, res: ReplayResult,
          decode_ms: dict[str, float]) -> None:
    if out.odometry is not None:
        run.estimate(out.odometry)
    if out.rig is None:
        decode_ms.update({k: v for k, v in out.timing.items()})  # odometry stage: reported with the next frame set
        return
    res.frame_sets += 1
    t = out.rig.t_ns
    run.estimate(out.rig)
    est = out.fused if out.fused is not None else out.rig
    if out.fused is not None:
        run.estimate(out.fused, np.array(out.fused.diag["velocity"]) if "velocity" in out.fused.diag else None,
                     out.fused.diag.get("sources"))
    t0 = time.perf_counter()
    if ctl.state == "idle" and t >= START_AT_NS:
        if o.mission == "land":
            ctl.start_landing(t, airborne=True)
        else:
            ctl.command_height(t, float(est.T_world_body[2, 3]))
    cmd = comp.step(t * 1e-9, est)
    run.command(cmd)
    timing = dict(out.timing)
    timing["control_ms"] = (time.perf_counter() - t0) * 1e3
    for k in [k for k in decode_ms if k.endswith("_ms")]:
        timing[k] = decode_ms.pop(k)
    timing["decode_ms"] = float(sum(decode_ms.values()))
    decode_ms.clear()
    run.timing(t, timing)


# -- the watch daemon -----------------------------------------------------------------------------
def finished(out: Path) -> bool:
    """An output is finished when it is a whole file whose replay was not interrupted."""
    if not out.exists() or not is_complete(out):
        return False
    try:
        return read_metadata(out).get("uavtrack.replay", {}).get("interrupted") == "False"
    except LogError:
        return False

def ready(path: Path, settle_s: float = 1.0) -> bool:
    """A log is ready once it is complete (footer magic) and its size has not changed for ``settle_s``."""
    try:
        st = path.stat()
    except OSError:
        return False
    return is_complete(path) and time.time() - st.st_mtime >= settle_s


def watch(in_dir: str | Path, out_dir: str | Path, opts: ReplayOptions, stop: threading.Event,
          poll_s: float = 0.5, status: Callable[[str], None] = print, settle_s: float = 1.0,
          once: bool = False) -> list[ReplayResult]:
    """Process each finished ``*.mcap`` in ``in_dir`` once into ``out_dir/<name>.mcap``. An output that
    exists under its final name and was not interrupted is done; an interrupted one is redone.
    ``once``: a single pass (for tests and cron-style use)."""
    src, dst = Path(in_dir), Path(out_dir)
    if not src.is_dir():
        raise UavtrackError(f"{src}: not a directory")
    dst.mkdir(parents=True, exist_ok=True)
    results: list[ReplayResult] = []
    failed: set[str] = set()
    while not stop.is_set():
        todo = sorted(p for p in src.glob("*.mcap") if not finished(dst / p.name) and p.name not in failed)
        waiting = [p for p in todo if not ready(p, settle_s)]
        todo = [p for p in todo if p not in waiting]
        for p in todo:
            if stop.is_set():
                break
            status(f"replay {p.name} -> {dst / p.name}")
            try:
                r = replay(p, dst / p.name, opts, stop)
            except UavtrackError as e:
                status(f"skip {p.name}: {e}")
                failed.add(p.name)
                continue
            results.append(r)
            if r.interrupted:
                status(f"interrupted {p.name}: partial output kept (valid MCAP), it will be redone")
            else:
                status(f"done {p.name}: {r.frame_sets} frame sets, {r.log_s:.1f} s of log in {r.wall_s:.1f} s "
                       f"({r.speed:.2f}x)" + (f"; missing: {', '.join(r.missing)}" if r.missing else ""))
        if once:
            break
        status(f"watching {src} ({len(waiting)} being written, {len(failed)} unusable)")
        stop.wait(poll_s)
    return results
