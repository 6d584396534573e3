"""The one rule that groups external images into frame sets (the pipeline, the replay's reader, tests
and benchmarks all use it).

A set is the external images of one exposure stamp, in log order. It is complete when every
camera is in, when a newer external stamp arrives, or when an onboard image stamped at or after it
arrives (the odometry then sees that set's rig pose).
"""

from __future__ import annotations

from typing import Generic, Iterable, Iterator, TypeVar

T = TypeVar("T")


class FrameSetGrouper(Generic[T]):
    """Groups items (decoded images, JPEG bytes) of the cameras ``names`` by stamp; see the module
    docstring for when a set is complete."""

    def __init__(self, names: Iterable[str]):
        self.names = set(names)
        self.t_ns: int | None = None
        self.items: dict[str, T] = {}

    def add(self, camera: str, t_ns: int, item: T) -> list[tuple[int, dict[str, T]]]:
        """One external image; returns the sets it completes (in order)."""
        done = self.flush() if self.t_ns is not None and t_ns != self.t_ns else []
        self.t_ns = t_ns
        self.items[camera] = item
        if len(self.items) == len(self.names):
            done += self.flush()
        return done

    def before_onboard(self, t_ns: int) -> list[tuple[int, dict[str, T]]]:
        """An onboard image at ``t_ns`` arrives: the pending set if it is not later."""
        return self.flush() if self.t_ns is not None and self.t_ns <= t_ns else []

    def flush(self) -> list[tuple[int, dict[str, T]]]:
        """The pending set, if any."""
        if self.t_ns is None:
            return []
        done = [(self.t_ns, self.items)]
        self.t_ns, self.items = None, {}
        return done


def group_frame_sets(images: Iterable[tuple[str, int, T]], external: Iterable[str],
                     onboard: str | None = None) -> Iterator[tuple[int, dict[str, T]]]:
    """(camera, t_ns, item) in log order -> (t_ns, {camera: item}) frame sets by the grouper's rule
    (the pipeline's); items of other cameras are skipped, an ``onboard`` camera's close sets."""
    g: FrameSetGrouper[T] = FrameSetGrouper(external)
    for cam, t_ns, item in images:
        if cam in g.names:
            yield from g.add(cam, t_ns, item)
        elif cam == onboard:
            yield from g.before_onboard(t_ns)
    yield from g.flush()
