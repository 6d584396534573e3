"""A SITL-style mock autopilot: real MAVLink 2 over UDP, PX4 or ArduPilot conventions, simulated
dynamics (docs/autopilot.md). :class:`MockAutopilot` (``core``) is assembled from ``modes``,
``params``, ``estimator`` and ``telemetry``; :class:`ProcessAutopilot` (``process``) runs one in a
process of its own; ``cli`` is ``uavtrack sim autopilot``."""

from sim.autopilot.cli import register, run_autopilot
from sim.autopilot.core import Event, MockAutopilot, Setpoint
from sim.autopilot.params import DEFAULT_PARAMS
from sim.autopilot.process import ProcessAutopilot

__all__ = ["DEFAULT_PARAMS", "Event", "MockAutopilot", "ProcessAutopilot", "Setpoint", "register", "run_autopilot"]
