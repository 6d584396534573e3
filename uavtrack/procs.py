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
