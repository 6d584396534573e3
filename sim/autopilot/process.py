"""The mock autopilot in a process of its own, on the wall clock, as a SITL is to the companion."""

from __future__ import annotations

import queue
import threading

import numpy as np

from sim.autopilot.core import Event, MockAutopilot
from sim.vehicle import VehicleState

_FIELDS = 29  # now, p(3), v(3), a(3), yaw, yaw_rate, on_ground, w(3), a_ext(3), R(9)


def _pack(now: float, s: VehicleState) -> list[float]:
    w = s.w if s.w is not None else np.zeros(3)
    return [now, *s.p_world, *s.v_world, *s.a_world, s.yaw, s.yaw_rate, float(s.on_ground), *w, *s.a_ext_world,
            *s.R_world_body().ravel()]


def _unpack(x) -> tuple[float, VehicleState]:  # noqa: ANN001
    st = VehicleState(np.array(x[1:4]), np.array(x[4:7]), np.array(x[7:10]), float(x[10]), float(x[11]), bool(x[12]))
    st.w = np.array(x[13:16])
    st.a_ext_world = np.array(x[16:19])
    st.R = np.array(x[19:28]).reshape(3, 3)
    return float(x[0]), st


class ProcessAutopilot:
    """A :class:`MockAutopilot` serving in a forked process; the parent sees its vehicle state
    (``snapshot``, a seqlock over shared memory), every 5 ms state (:meth:`drain_history`, for the
    IMU) and its events. What a real SITL is to the companion: another process on the same machine."""

    def __init__(self, ap: MockAutopilot, rate_hz: float = 1000.0):
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self.t0 = ap.t0
        self.state = ap.state
        self._shm = ctx.Array("d", _FIELDS, lock=False)
        self._seq = ctx.Value("q", 0, lock=False)
        self._hist = ctx.Queue()
        self._ev = ctx.Queue()
        self._stop = ctx.Event()
        self._events: list[Event] = []
        self._shm[:] = _pack(ap.now, ap.state) + [0.0]
        self._proc = ctx.Process(target=self._child, args=(ap, rate_hz), daemon=True, name="mock-autopilot")
        self._proc.start()
        ap.ep.transport.close()  # the child owns the socket now

    def _child(self, ap: MockAutopilot, rate_hz: float) -> None:
        import signal

        from uavtrack.procs import die_with_parent

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops it (close)
        die_with_parent()
        last_slot = [-1]
        n_ev = [0]

        def publish(a: MockAutopilot) -> None:
            vals = _pack(a.now, a.state)
            self._seq.value += 1  # odd: writing
            self._shm[:len(vals)] = vals
            self._seq.value += 1
            slot = int((a.now - a.t0) * 200.0 + 1e-9)
            if slot != last_slot[0]:
                last_slot[0] = slot
                self._hist.put(vals)
            for e in a.events[n_ev[0]:]:
                self._ev.put((e.t, e.kind, e.text))
            n_ev[0] = len(a.events)

        ap.on_step = publish
        stop = threading.Event()
        threading.Thread(target=lambda: (self._stop.wait(), stop.set()), daemon=True).start()
        ap.serve(stop, rate_hz=rate_hz)
        ap.close()

    @property
    def snapshot(self) -> tuple[float, VehicleState]:
        while True:
            s1 = self._seq.value
            x = self._shm[:]
            if s1 % 2 == 0 and self._seq.value == s1:
                t, st = _unpack(x)
                self.state = st
                return t, st

    def drain_history(self) -> list[tuple[float, VehicleState]]:
        """The (time, state) of every 5 ms step the child published since the last call, oldest first
        (as :meth:`MockAutopilot.drain_history`)."""
        out = []
        while True:
            try:
                out.append(_unpack(self._hist.get_nowait()))
            except queue.Empty:
                return out

    @property
    def events(self) -> list[Event]:
        """The child's events so far (as :attr:`MockAutopilot.events`)."""
        while True:
            try:
                t, k, x = self._ev.get_nowait()
            except queue.Empty:
                break
            self._events.append(Event(t, k, x))
        return self._events

    def close(self) -> None:
        self._stop.set()
        self._proc.join(3)
        if self._proc.is_alive():
            self._proc.terminate()


