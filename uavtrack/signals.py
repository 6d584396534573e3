"""SIGINT and SIGTERM for the long-running commands, one rule for all of them.

The first signal is a stop request (:attr:`StopSignals.event`): the command finishes its output
with what it has and exits with 128 + the signal number (130 for SIGINT, 143 for SIGTERM). A
second signal means now: :class:`Interrupted` is raised in the main thread; the command closes
what it can as it unwinds (an output marked interrupted, never a half file under its final name)
and the CLI exits with the same code, without a traceback.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType, TracebackType


class Interrupted(KeyboardInterrupt):
    """A second SIGINT / SIGTERM: stop at once."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopSignals:
    """Install with ``with StopSignals() as sig:``; ``sig.event`` is set by the first signal,
    ``sig.signum`` says which; the previous handlers come back on exit."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.event.is_set():
            raise Interrupted(signum)
        self.signum = signum
        self.event.set()

    @property
    def exit_code(self) -> int:
        """0 when no signal came, else 128 + its number."""
        return 0 if self.signum is None else 128 + self.signum

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handler) for s in self.SIGNALS}
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)  # type: ignore[arg-type]
