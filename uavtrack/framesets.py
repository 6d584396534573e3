"""The one rule that groups external images into frame sets (the pipeline, the replay's reader, tests
and benchmarks all use it).

A set is the external images of one exposure, in log order: the same stamp for a synchronised
rig; for cameras whose frames are offset by a known ``time_offset_s`` (the rig file), the same
stamp once each camera's offset is taken off, within half a frame period (exposure jitter). A set
is complete when every camera is in, when an image of another exposure arrives (or one of a
camera already in it), or when an onboard image stamped at or after its exposure (its last
camera's nominal exposure time, plus a few ms of jitter) arrives: the odometry then sees that set's rig
pose. Each image keeps its own stamp (``FrameSet.stamps``):
the set's time is their mean, and the tracker moves each camera's observations to it.

Offsets nobody declared (a camera's constant stamp error, free-running cameras) would split the
sets: when the rates are whole multiples of the lowest (one rate, or 30 and 60 Hz) the grouper
also learns each camera's phase from its stamps (the median, over its last frames, of its
offset-corrected stamp minus the first camera's latest, within half the shortest period) and groups by the declared offset plus the learnt phase (``learnt``, ns). A
synchronised rig's phases are exactly 0 and its rule stays the exact stamp.
"""

from __future__ import annotations

from collections import deque
from typing import Generic, Iterable, Iterator, Mapping, NamedTuple, TypeVar

T = TypeVar("T")

ONBOARD_MARGIN_NS = 5_000_000  # how far past its last camera's nominal exposure a set may still grow


class FrameSet(NamedTuple, Generic[T]):
    """One exposure of the external cameras: ``t_ns`` the set's time (the mean of its images'
    stamps), ``items`` by camera, ``stamps`` each image's own stamp [ns]."""

    t_ns: int
    items: dict[str, T]
    stamps: dict[str, int]


class FrameSetGrouper(Generic[T]):
    """Groups items (decoded images, JPEG bytes) of the cameras ``names`` by exposure; see the
    module docstring. ``offsets_ns``: each camera's known time offset; ``tolerance_ns``: how far a
    camera's offset-corrected stamp may be from the set's (0: the same stamp exactly; a rig with
    offsets gets half its frame period)."""

    PHASE_FRAMES = 31  # frames in each camera's phase median
    PHASE_MIN_FRAMES = 5  # before this many, no learnt phase
    PHASE_MIN_NS = 500_000  # learnt phases below this are taken as 0 (stamp noise, jitter)

    def __init__(self, names: Iterable[str], offsets_ns: Mapping[str, int] | None = None, tolerance_ns: int = 0,
                 period_ns: int | None = None):
        """``period_ns``: the cameras' common frame period, to learn their phases (None: not learnt)."""
        self.names = set(names)
        self.declared = {n: int((offsets_ns or {}).get(n, 0)) for n in self.names}
        self.offsets = dict(self.declared)  # declared plus learnt
        self.tolerance = int(tolerance_ns)
        self.period = int(period_ns) if period_ns else None
        self.ref = min(self.names) if self.names else None
        self._ref_u: int | None = None
        self._phases: dict[str, deque[int]] = {n: deque(maxlen=self.PHASE_FRAMES) for n in self.names}
        self.learnt: dict[str, int] = {n: 0 for n in self.names}
        self.u_ns: int | None = None  # the pending set's offset-corrected time (its first image's)
        self.t_first: int | None = None
        self.items: dict[str, T] = {}
        self.stamps: dict[str, int] = {}

    def _same_exposure(self, camera: str, t_ns: int) -> bool:
        assert self.u_ns is not None
        if camera in self.stamps and self.stamps[camera] != t_ns:
            return False  # a camera's next frame
        return abs(t_ns - self.offsets.get(camera, 0) - self.u_ns) <= self.tolerance

    def _learn(self, camera: str, t_ns: int) -> None:
        """Update ``camera``'s phase from this stamp (see the module docstring)."""
        if self.period is None:
            return
        u = t_ns - self.declared[camera]
        if camera == self.ref:
            self._ref_u = u
            return
        if self._ref_u is None:
            return
        half = self.period // 2
        ph = (u - self._ref_u + half) % self.period - half
        hist = self._phases[camera]
        hist.append(ph)
        if len(hist) < self.PHASE_MIN_FRAMES:
            return
        med = int(sorted(hist)[len(hist) // 2])
        self.learnt[camera] = med if abs(med) >= self.PHASE_MIN_NS else 0
        self.offsets[camera] = self.declared[camera] + self.learnt[camera]
        if self.learnt[camera] and self.tolerance == 0:
            self.tolerance = half  # cameras are not synchronised after all: group within half a period

    def add(self, camera: str, t_ns: int, item: T) -> list[FrameSet[T]]:
        """One external image; returns the sets it completes (in order)."""
        self._learn(camera, t_ns)
        done = self.flush() if self.u_ns is not None and not self._same_exposure(camera, t_ns) else []
        if self.u_ns is None:
            self.u_ns, self.t_first = t_ns - self.offsets.get(camera, 0), t_ns
        self.items[camera] = item
        self.stamps[camera] = t_ns
        if len(self.items) == len(self.names):
            done += self.flush()
        return done

    def before_onboard(self, t_ns: int) -> list[FrameSet[T]]:
        """An onboard image at ``t_ns`` arrives: the pending set if its exposure is over by then (its
        last camera's nominal exposure plus a margin for jitter, the tolerance or ONBOARD_MARGIN_NS
        whichever is less, for a synchronised rig its stamp, is not later). The fusion takes
        measurements in time order: a set still pending when a later onboard frame is fused would
        arrive too late for it."""
        margin = min(self.tolerance, ONBOARD_MARGIN_NS)
        if self.u_ns is None or self.u_ns + max(self.offsets.values(), default=0) + margin > t_ns:
            return []
        return self.flush()

    def flush(self) -> list[FrameSet[T]]:
        """The pending set, if any."""
        if self.u_ns is None:
            return []
        t = int(round(sum(self.stamps.values()) / len(self.stamps)))
        done = [FrameSet(t, self.items, self.stamps)]
        self.u_ns = self.t_first = None
        self.items, self.stamps = {}, {}
        return done


def group_frame_sets(images: Iterable[tuple[str, int, T]], external: Iterable[str],
                     onboard: str | None = None, offsets_ns: Mapping[str, int] | None = None,
                     tolerance_ns: int = 0, period_ns: int | None = None) -> Iterator[FrameSet[T]]:
    """(camera, t_ns, item) in log order -> frame sets by the grouper's rule (the pipeline's); items
    of other cameras are skipped, an ``onboard`` camera's close sets. ``period_ns``: learn phases."""
    g: FrameSetGrouper[T] = FrameSetGrouper(external, offsets_ns, tolerance_ns, period_ns)
    for cam, t_ns, item in images:
        if cam in g.names:
            yield from g.add(cam, t_ns, item)
        elif cam == onboard:
            yield from g.before_onboard(t_ns)
    yield from g.flush()


def grouper_for(cameras: Iterable) -> FrameSetGrouper:
    """The grouper for a rig's external cameras (``uavtrack.rig.Camera``): their known offsets and,
    when they differ or the cameras run at different rates, a tolerance of half the shortest frame
    period; phases learnt modulo the shortest period when every rate is a whole multiple of the
    lowest (one rate; 30 and 60 Hz: a camera's stamps then keep one phase against any other's
    within the shortest period; 25 and 30 Hz drift through each other and have none)."""
    cams = list(cameras)
    offsets = {c.name: int(round(c.time_offset_s * 1e9)) for c in cams}
    rates = sorted({float(c.rate_hz) for c in cams})
    shortest = int(round(1e9 / rates[-1]))
    tol = shortest // 2 if len(set(offsets.values())) > 1 or len(rates) > 1 else 0
    multiples = all(abs(r / rates[0] - round(r / rates[0])) < 1e-6 for r in rates)
    return FrameSetGrouper([c.name for c in cams], offsets, tol, shortest if multiples else None)


class ClockReport:
    """What the cameras' stamps say about their clocks, for the replay's summary: each camera's
    phase within the frame period relative to the first camera seen (a synchronised rig: all 0;
    offsets nobody set show here), the share of frame sets each camera shared with another, and
    how many sets were multi-camera."""

    def __init__(self, period_ns: int):
        self.period = int(period_ns)
        self.ref: int | None = None
        self.phases: dict[str, list[int]] = {}
        self.sets = 0
        self.shared: dict[str, int] = {}
        self.seen: dict[str, int] = {}

    def image(self, camera: str, t_ns: int) -> None:
        if self.ref is None:
            self.ref = t_ns
        ph = (t_ns - self.ref) % self.period
        if ph > self.period // 2:
            ph -= self.period
        lst = self.phases.setdefault(camera, [])
        if len(lst) < 5000:
            lst.append(ph)

    def frame_set(self, fs: FrameSet) -> None:
        self.sets += 1
        for cam in fs.items:
            self.seen[cam] = self.seen.get(cam, 0) + 1
            if len(fs.items) > 1:
                self.shared[cam] = self.shared.get(cam, 0) + 1

    def offsets_ms(self) -> dict[str, float]:
        """Each camera's median phase [ms], the earliest camera's taken as 0, in camera name order."""
        med = {}
        for cam, v in self.phases.items():
            s = sorted(v)
            med[cam] = s[len(s) // 2] * 1e-6 if s else 0.0
        lo = min(med.values(), default=0.0)
        return {c: med[c] - lo for c in sorted(med)}

    def never_shared(self) -> list[str]:
        """Cameras whose frames never joined another camera's in a set while other cameras' did
        (when none ever did, that is the multi-view share's to say)."""
        if not any(self.shared.values()):
            return []
        return sorted(c for c, n in self.seen.items() if n and not self.shared.get(c))
