"""The simulated world: vehicle trajectories, camera rendering, IMU, recordings, mock autopilot.

``sim`` may import ``uavtrack``; ``uavtrack`` never imports ``sim``.
"""
