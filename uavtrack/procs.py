"""Process helpers shared by the replay's rig worker and the simulator's render pool."""

from __future__ import annotations

import os


def os_threads() -> int:
    """OS threads of this process (Linux /proc; 1 where unknown). Forking is safe only at 1: a
    child forked while another thread holds a lock (OpenCV's or gtsam's pool, a server thread)
    can deadlock on it."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1


def die_with_parent() -> None:
    """In a worker process: be killed (SIGKILL) when the process that started it dies, however it
    dies (SIGKILL included: no cleanup of the parent's runs). Linux ``prctl(PR_SET_PDEATHSIG)``;
    the parent is checked once more afterwards, in case it died before the call. Elsewhere a no-op."""
    import ctypes
    import multiprocessing as mp
    import signal

    parent = mp.parent_process()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if parent is not None and os.getppid() != parent.pid:
        os._exit(1)  # the parent is gone already: reparented
