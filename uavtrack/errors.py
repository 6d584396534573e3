"""Errors that mean "the user gave us something we cannot use".

The CLI's central handler prints these as one line and exits 1; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations


class UavtrackError(Exception):
    """A known, user-facing error: bad input file, bad argument, unusable log."""


class RigError(UavtrackError):
    """A rig file is missing, unreadable or invalid. The message names file, key and problem."""


class ScenarioError(UavtrackError):
    """A scenario name is unknown or a scenario file is invalid."""


class LogError(UavtrackError):
    """A log file is missing, not MCAP, truncated beyond use, or lacks required topics."""
