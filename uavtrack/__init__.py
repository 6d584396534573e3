"""uavtrack: multi-camera UAV tracking with MAVLink output.

Layers: ``uavtrack.core`` is pure math (arrays in, arrays out); ``uavtrack.adapters`` wraps
OpenCV, MCAP, pymavlink and gtsam; ``uavtrack.cli`` is the one command line. See
docs/architecture.md.
"""

__version__ = "0.1.0"
