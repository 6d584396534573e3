"""External rig tracking in a worker process, for the replay daemon.

The replay's reader hands each complete external frame set (JPEG bytes) to :class:`RigWorker`
as soon as it has read it, ahead of the pipeline; the worker decodes and tracks it while the main
process runs the odometry, fusion and control of the frames before. The main process collects the
results in order (:meth:`RigWorker.result`), so the run is the same as the sequential one (the
tracker depends on nothing the main process computes). Two cores: one for each side.

The worker is forked when the calling process has a single OS thread (cheap, nothing to import),
otherwise spawned (forking a threaded process is unsafe; numpy's BLAS usually has started threads
by then, so spawning, ~1 s of imports, is the common case).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
from dataclasses import dataclass, field

import numpy as np

from uavtrack.errors import UavtrackError
from uavtrack.model import PoseEstimate
from uavtrack.procs import os_threads

RESULT_TIMEOUT_S = 60.0  # a frame set takes milliseconds; this long means the worker is gone


@dataclass
class RigResult:
    t_ns: int
    est: PoseEstimate
    last: PoseEstimate | None  # the tracker's state after this frame set (for prediction)
    velocity: np.ndarray
    decode_ms: dict[str, float] = field(default_factory=dict)
    corrupt: list[str] = field(default_factory=list)
    rig_ms: float = 0.0


def _serve(rig_text: str, roi_tracking: bool, inq: mp.Queue, outq: mp.Queue) -> None:  # pragma: no cover - child
    import signal

    import cv2

    from uavtrack.adapters.opencv import decode_jpeg
    from uavtrack.rig import rig_from_text
    from uavtrack.tracking import RigTracker

    # the parent owns shutdown: Ctrl-C reaches the whole process group, but only the parent acts
    # on it (and finishes its output); SIGTERM (close() after a timeout) ends the worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    cv2.setNumThreads(1)  # the other core runs the main process
    tracker = RigTracker(rig_from_text(rig_text, "rig"), roi_tracking=roi_tracking)
    try:
        while True:
            item = inq.get()
            if item is None:
                break
            t_ns, jpegs = item
            imgs, dec, bad = {}, {}, []
            for cam, data in jpegs.items():
                t1 = time.perf_counter()
                imgs[cam] = decode_jpeg(data)
                dec[cam] = (time.perf_counter() - t1) * 1e3
                if imgs[cam] is None:
                    bad.append(cam)
            t1 = time.perf_counter()
            est = tracker.process(t_ns, imgs)
            outq.put(RigResult(t_ns, est, tracker.last, tracker.velocity.copy(), dec, bad,
                               (time.perf_counter() - t1) * 1e3))
        counts: dict = dict(tracker.counts)
        try:  # the worker's own peak memory (Linux), for the replay's figures
            with open("/proc/self/status") as f:
                counts["worker_peak_rss_mib"] = next(int(x.split()[1]) for x in f if x.startswith("VmHWM")) / 1024
        except (OSError, StopIteration, ValueError):
            pass
        outq.put(("counts", counts))
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        outq.put(("error", f"{type(e).__name__}: {e}"))


class RigWorker:
    """One tracking process. :meth:`submit` frame sets in time order, :meth:`result` them back in
    the same order, :meth:`close` at the end (returns the tracker's counters)."""

    def __init__(self, rig_text: str, roi_tracking: bool = True):
        ctx = mp.get_context("fork" if os_threads() == 1 else "spawn")
        self._in: mp.Queue = ctx.Queue()
        self._out: mp.Queue = ctx.Queue()
        self._proc = ctx.Process(target=_serve, args=(rig_text, roi_tracking, self._in, self._out),
                                 name="uavtrack-rig", daemon=True)
        self._proc.start()
        self.pending = 0
        self.counts: dict = {}

    def submit(self, t_ns: int, jpegs: dict[str, bytes]) -> None:
        self._in.put((t_ns, jpegs))
        self.pending += 1

    def result(self) -> RigResult:
        """The next frame set's result (blocks until the worker has it)."""
        while True:
            try:
                item = self._out.get(timeout=1.0)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise UavtrackError("rig tracking worker died") from None
                continue
            if isinstance(item, tuple) and item[0] == "error":
                raise UavtrackError(f"rig tracking worker failed: {item[1]}")
            self.pending -= 1
            return item

    def close(self, timeout: float = 5.0) -> dict:
        """Stop the worker (after the frame sets already submitted) and return its counters."""
        try:
            self._in.put(None)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    item = self._out.get(timeout=max(deadline - time.monotonic(), 0.01))
                except queue.Empty:
                    break
                if isinstance(item, tuple) and item[0] == "counts":
                    self.counts = item[1]
                    break
        finally:
            self._proc.join(1.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(1.0)
            self._in.close()
            self._out.close()
        return self.counts
