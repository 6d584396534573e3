"""The replay's tracking stages in two worker processes: the rig tracker and the odometry.

The replay's reader thread hands each complete external frame set (JPEG bytes) to the rig
process and each onboard frame (JPEG bytes) to the odometry process as soon as it has read them,
ahead of the pipeline; it also tells the odometry process where, in log order, each frame set
falls (``stream``). The rig process decodes (only its search regions: the restart intervals
they cover, ``uavtrack.adapters.jpeg``, or for a plain JPEG its rows and columns through
libjpeg-turbo, ``uavtrack.adapters.libjpeg``) and tracks; its results go to the odometry
process, which takes each one over (the tracker's last pose and velocity are the odometry's
reference) when the stream reaches it and forwards it, then decodes and runs each onboard frame
(:class:`uavtrack.odometry_stage.OdometryStage`). The main process reads one ordered stream of rig and
odometry results (:meth:`TrackingWorkers.result`) and does the fusion, control and output: the
run is the same as the sequential one. The one input the odometry takes from the main process,
the fused estimate while the rig is lost (or always, with the fused vertical), is sent by the
main process when it reaches that frame (:meth:`TrackingWorkers.send_fused`, in the same cases,
``uavtrack.odometry_stage.needs_fused``); the odometry process waits for it then, and only then.
With a target (a car mission, ``uavtrack.target_stage``) the odometry process also detects the
board in each onboard frame, and takes from the main process, for every onboard frame, the
carrier's outline to mask out of the odometry's image (:meth:`TrackingWorkers.send_onboard_inputs`:
the target filter and the vehicle's pose it is projected with live there); the filter's side of
each detection runs in the main process.

Three processes on two cores (their CPU per frame set: ``python -m benchmarks.replay_speed``).
Messages between them are the small records below, sent in batches (one pickle, pipe write and
wake-up for several items): a process flushes what it holds before it waits for input, so
batching adds no latency and cannot deadlock.

The workers are started before the caller sets up (their imports overlap its work) and then
configured (:meth:`TrackingWorkers.configure`: the rig and the undistortion grids the caller has
computed). They are forked when the calling process has a single OS thread (cheap, nothing to
import), otherwise spawned (forking a threaded process is unsafe; numpy's BLAS usually has
started threads by then, so spawning, ~0.3 s of imports, is the common case).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from uavtrack.errors import UavtrackError
from uavtrack.model import PoseEstimate
from uavtrack.procs import die_with_parent, os_threads
from uavtrack.tracking import RigState

if TYPE_CHECKING:
    from uavtrack.odometry_stage import OdometryStep
    from uavtrack.target_stage import TargetObservation

RESULT_TIMEOUT_S = 60.0  # a frame set takes milliseconds: this long without a result is a hang


# -- the messages between the processes ---------------------------------------------------------------
@dataclass(frozen=True)
class RigConfig:
    """To the rig worker, first: the rig (TOML text), tracking options, the undistortion grids."""

    rig_text: str
    roi_tracking: bool = True
    grids: list | None = None
    refine_extrinsics: bool = False


@dataclass(frozen=True)
class OdometryConfig:
    """To the odometry worker, first: the rig, the vertical rule, whether there is a fusion, the grid."""

    rig_text: str
    vertical: str = "rig"
    has_fusion: bool = True
    grid: np.ndarray | None = None
    target: bool = False  # detect the rig's [target] board; each frame waits for its OnboardInputs


@dataclass(frozen=True)
class OnboardInputs:
    """To the odometry worker, per onboard frame with a target: the carrier's outline in the image
    (``TargetStage.carrier_hull``: K x 1 x 2 pixels; None while the target is not tracked)."""

    t_ns: int
    hull: np.ndarray | None


@dataclass(frozen=True)
class FrameSetJob:
    """To the rig worker: one external frame set, JPEG bytes and their stamps by camera."""

    t_ns: int
    jpegs: dict[str, bytes]
    stamps: dict[str, int] | None = None


@dataclass(frozen=True)
class RigMark:
    """In the odometry worker's stream: the frame set at ``t_ns`` falls here in log order (its
    result, from the rig worker, is taken over and forwarded at this point)."""

    t_ns: int


@dataclass(frozen=True)
class OnboardJob:
    """In the odometry worker's stream: one onboard frame (JPEG bytes)."""

    t_ns: int
    jpeg: bytes


@dataclass(frozen=True)
class Stop:
    """End of input (to a worker), or: the run stopped before the fused estimate a worker waits for."""


@dataclass(frozen=True)
class WorkerError:
    text: str


@dataclass(frozen=True)
class WorkerCounts:
    """A worker's last message: its counters (and peak RSS, CPU seconds)."""

    counts: dict


STOP = Stop()


@dataclass
class RigResult:
    t_ns: int
    est: PoseEstimate
    state: RigState  # the tracker's state after this frame set (the odometry's reference)
    decode_ms: dict[str, float] = field(default_factory=dict)
    corrupt: list[str] = field(default_factory=list)
    rig_ms: float = 0.0


@dataclass
class OdometryResult:
    t_ns: int
    step: "OdometryStep"
    decode_ms: float = 0.0
    corrupt: bool = False
    target: "TargetObservation | None" = None  # the board's detection (a target run; None: not found)
    target_ms: float = 0.0


class _Batch(list):
    """Several items sent as one queue message (one pickle, one pipe write, one wake-up)."""


class _Sender:
    """Collects items for a queue and sends them in batches of up to ``size``."""

    def __init__(self, q: mp.Queue, size: int = 16):
        self.q, self.size, self.items = q, size, _Batch()

    def put(self, item: object) -> None:
        self.items.append(item)
        if len(self.items) >= self.size:
            self.flush()

    def flush(self) -> None:
        if self.items:
            self.q.put(self.items)
            self.items = _Batch()


class _Receiver:
    """Takes a queue's items one at a time, batches or not. Before it would block, it flushes the
    given senders: a process never waits for input with results of its own held back (so the
    batching adds no latency and cannot deadlock)."""

    def __init__(self, q: mp.Queue, flush_first: tuple[_Sender, ...] = ()):
        self.q, self.flush_first = q, flush_first
        self.items: list[object] = []

    def get(self, timeout: float | None = None) -> object:
        if not self.items:
            try:
                got = self.q.get_nowait()
            except queue.Empty:
                for s in self.flush_first:
                    s.flush()
                got = self.q.get(timeout=timeout)
            self.items = list(reversed(got)) if isinstance(got, _Batch) else [got]
        return self.items.pop()


def _peak_rss_mib() -> float | None:
    try:  # this process's peak memory (Linux), for the replay's figures
        with open("/proc/self/status") as f:
            return next(int(x.split()[1]) for x in f if x.startswith("VmHWM")) / 1024
    except (OSError, StopIteration, ValueError):
        return None


def _child_setup() -> None:  # pragma: no cover - child
    import signal

    import cv2

    # the parent owns shutdown: Ctrl-C reaches the whole process group, but only the parent acts
    # on it (and finishes its output); SIGTERM (close() after a timeout) ends the worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent()  # a parent killed with SIGKILL must not leave the workers running
    cv2.setNumThreads(1)  # one core each: the processes share the machine's two


def _serve_rig(inq_: mp.Queue, outq_: mp.Queue) -> None:  # pragma: no cover - child
    _child_setup()
    outq = _Sender(outq_, 8)
    inq = _Receiver(inq_, (outq,))
    from uavtrack.adapters.jpeg import JpegImage
    from uavtrack.adapters.libjpeg import region_decoder
    from uavtrack.rig import rig_from_text
    from uavtrack.tracking import RigTracker

    try:
        cfg = inq.get()  # imported while the parent checked the log; the rig and grids come now
        if not isinstance(cfg, RigConfig):
            return
        tracker = RigTracker(rig_from_text(cfg.rig_text, "rig"), roi_tracking=cfg.roi_tracking, grids=cfg.grids,
                             refine_extrinsics=cfg.refine_extrinsics)
        regions = region_decoder()
        while isinstance(job := inq.get(), FrameSetJob):
            t1 = time.perf_counter()
            # decoded lazily: only the search regions (restart intervals, or libjpeg-turbo's
            # partial decompression for plain JPEGs)
            imgs = {cam: JpegImage(data, regions) for cam, data in job.jpegs.items()}
            bad = [cam for cam, im in imgs.items() if im.shape[0] == 0]
            est = tracker.process(job.t_ns, {cam: (None if cam in bad else im) for cam, im in imgs.items()}, job.stamps)
            dec = {cam: im.decode_ms for cam, im in imgs.items()}
            outq.put(RigResult(job.t_ns, est, tracker.state, dec, bad,
                               (time.perf_counter() - t1) * 1e3 - sum(dec.values())))
        counts: dict = dict(tracker.counts)
        rss = _peak_rss_mib()
        if rss is not None:
            counts["worker_peak_rss_mib"] = rss
        counts["worker_cpu_s"] = time.process_time()
        outq.put(WorkerCounts(counts))
    except BaseException as e:  # noqa: BLE001 - reported to the parent (through the odometry worker)
        outq.put(WorkerError(f"rig worker: {type(e).__name__}: {e}"))
    outq.flush()


def _serve_odometry(stream_: mp.Queue, rigq_: mp.Queue, fusedq_: mp.Queue,
                    outq_: mp.Queue) -> None:  # pragma: no cover - child
    _child_setup()
    outq = _Sender(outq_, 8)
    stream, rigq, fusedq = (_Receiver(q, (outq,)) for q in (stream_, rigq_, fusedq_))
    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.odometry_stage import OdometryStage
    from uavtrack.rig import rig_from_text
    from uavtrack.target_stage import TargetStage, mask_from_hull

    class Stopped(Exception):
        pass

    def rig_item() -> object:
        item = rigq.get()
        if isinstance(item, WorkerError):
            raise UavtrackError(item.text)
        return item

    def fused_at(t_ns: int) -> PoseEstimate:
        est = fusedq.get()
        if not isinstance(est, PoseEstimate):  # Stop: the run ended before it reached this frame
            raise Stopped
        return est

    def inputs_at(t_ns: int) -> OnboardInputs:
        item = fusedq.get()
        if not isinstance(item, OnboardInputs):  # Stop
            raise Stopped
        assert item.t_ns == t_ns, "onboard inputs out of step with the stream"
        return item

    try:
        cfg = stream.get()
        if not isinstance(cfg, OdometryConfig):
            return
        the_rig = rig_from_text(cfg.rig_text, "rig")
        stage = OdometryStage(the_rig, vertical=cfg.vertical, grid=cfg.grid)
        target = TargetStage(the_rig) if cfg.target else None  # its detect() only: the filter is the parent's
        w, h = the_rig.onboard.model.width, the_rig.onboard.model.height
        rig = RigState()
        rig_now: PoseEstimate | None = None  # the sequential pipeline's flushed set: none here
        fused = fused_at if cfg.has_fusion else None
        try:
            while not isinstance(item := stream.get(), Stop):
                if isinstance(item, RigMark):
                    r = rig_item()
                    assert isinstance(r, RigResult) and r.t_ns == item.t_ns
                    rig = r.state
                    outq.put(r)
                    continue
                assert isinstance(item, OnboardJob)
                t1 = time.perf_counter()
                img = decode_jpeg(item.jpeg, grey=True)
                dec = (time.perf_counter() - t1) * 1e3
                mask, det, det_ms = None, None, 0.0
                if target is not None:
                    mask = mask_from_hull(inputs_at(item.t_ns).hull, w, h)
                step = stage.step(item.t_ns, img, rig, fused, rig_now, mask=mask)
                if target is not None:
                    t2 = time.perf_counter()
                    det = target.detect(item.t_ns, img)
                    det_ms = (time.perf_counter() - t2) * 1e3
                outq.put(OdometryResult(item.t_ns, step, dec, img is None, det, det_ms))
        except Stopped:
            pass
        while not isinstance(last := rig_item(), WorkerCounts):
            pass  # frame sets tracked after the stop
        outq.put(WorkerCounts({"rig": last.counts, "odometry": dict(stage.odometry.counts),
                               "odometry_worker_peak_rss_mib": _peak_rss_mib(),
                               "odometry_worker_cpu_s": time.process_time()}))
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        outq.put(WorkerError(f"{type(e).__name__}: {e}" if not isinstance(e, UavtrackError) else str(e)))
    outq.flush()


class TrackingWorkers:
    """The rig and odometry processes. Started first (their imports overlap the caller's set-up),
    then :meth:`configure` d. The reader calls :meth:`submit_frame_set` / :meth:`submit_onboard`
    in log order; the consumer calls :meth:`result` once per submission, in the same order (a
    :class:`RigResult` or an :class:`OdometryResult`), :meth:`send_fused` where the odometry needs
    the fused estimate, and :meth:`close` at the end (returns the counters: ``{"rig": ...,
    "odometry": ...}``)."""

    def __init__(self) -> None:
        ctx = mp.get_context("fork" if os_threads() == 1 else "spawn")
        self._rig_in: mp.Queue = ctx.Queue()
        rig_out: mp.Queue = ctx.Queue()
        self._stream: mp.Queue = ctx.Queue()
        self._fused: mp.Queue = ctx.Queue()
        self._out: mp.Queue = ctx.Queue()
        self._queues = [self._rig_in, rig_out, self._stream, self._fused, self._out]
        self._stream_out = _Sender(self._stream, 64)  # flushed by the reader (flush_stream)
        self._results = _Receiver(self._out)
        self._procs = [
            ctx.Process(target=_serve_rig, args=(self._rig_in, rig_out), name="uavtrack-rig", daemon=True),
            ctx.Process(target=_serve_odometry, args=(self._stream, rig_out, self._fused, self._out),
                        name="uavtrack-odometry", daemon=True)]
        for p in self._procs:
            p.start()
        self.counts: dict = {}
        self.configured = False
        self._closing = False  # close() has begun

    def configure(self, rig_text: str, roi_tracking: bool = True, vertical: str = "rig", has_fusion: bool = True,
                  grids: list | None = None, onboard_grid: np.ndarray | None = None,
                  refine_extrinsics: bool = False, target: bool = False) -> None:
        """The rig (TOML text), tracking options and, when the caller has them, the cameras'
        undistortion grids (``RigTracker.grids``, ``HomographyOdometry.grid``), which the workers
        would otherwise compute again. ``target``: the odometry worker detects the rig's board, and
        each onboard frame then waits for :meth:`send_onboard_inputs`."""
        self._rig_in.put(RigConfig(rig_text, roi_tracking, grids, refine_extrinsics))
        self._stream.put(OdometryConfig(rig_text, vertical, has_fusion, onboard_grid, target))
        self.configured = True

    def submit_frame_set(self, t_ns: int, jpegs: dict[str, bytes], stamps: dict[str, int] | None = None) -> None:
        self._rig_in.put(FrameSetJob(t_ns, jpegs, stamps))  # one message per frame set
        self._stream_out.put(RigMark(t_ns))

    def submit_onboard(self, t_ns: int, jpeg: bytes) -> None:
        self._stream_out.put(OnboardJob(t_ns, jpeg))

    def flush_stream(self) -> None:
        """Send the submissions collected for the odometry worker: the reader calls it before it
        hands its messages on, so a result is never awaited before its submission went out."""
        self._stream_out.flush()

    def send_fused(self, est: PoseEstimate) -> None:
        self._fused.put(est)

    def send_onboard_inputs(self, t_ns: int, hull: np.ndarray | None) -> None:
        """A target run: the carrier's outline for the onboard frame at ``t_ns``, sent when the
        consumer reaches it (before :meth:`send_fused`, if that frame needs it too)."""
        self._fused.put(OnboardInputs(t_ns, hull))

    def result(self) -> RigResult | OdometryResult:
        """The next submission's result (blocks until the workers have it)."""
        waited = 0.0
        while True:
            try:
                item = self._results.get(timeout=1.0)
            except queue.Empty:
                if not all(p.is_alive() for p in self._procs):
                    raise UavtrackError("a tracking worker died") from None
                waited += 1.0
                if waited >= RESULT_TIMEOUT_S:
                    raise UavtrackError(f"tracking workers gave no result for {RESULT_TIMEOUT_S:.0f} s") from None
                continue
            if isinstance(item, WorkerError):
                raise UavtrackError(f"tracking worker failed: {item.text}")
            assert isinstance(item, (RigResult, OdometryResult))
            return item

    def close(self, timeout: float = 5.0) -> dict:
        """Stop the workers (after what was already submitted) and return their counters. Once
        closed (or while closing, when a second signal interrupts it), a second call only finishes
        the processes off."""
        if self._closing:
            for p in self._procs:
                if p.is_alive():
                    p.terminate()
                    p.join(1.0)
            for q in self._queues:
                q.cancel_join_thread()  # what is still buffered for a dead worker must not hold up the exit
                q.close()
            return self.counts
        self._closing = True
        try:
            self._rig_in.put(STOP)
            self._stream.put(STOP)
            self._fused.put(STOP)  # unblocks an odometry waiting for a fused estimate it will not get
            if not self.configured:  # the Stop came in place of the configuration: nothing ran
                timeout = 0.0
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    item = self._results.get(timeout=max(deadline - time.monotonic(), 0.01))
                except queue.Empty:
                    break
                if isinstance(item, WorkerCounts):
                    self.counts = item.counts
                    break
        finally:
            for p in self._procs:
                p.join(1.0)
                if p.is_alive():
                    p.terminate()
                    p.join(1.0)
            for q in self._queues:
                q.cancel_join_thread()
                q.close()
        return self.counts
