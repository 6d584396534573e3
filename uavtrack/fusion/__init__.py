"""Fusion of IMU, rig poses and odometry motions: the back-end contract and its two implementations.

- :mod:`uavtrack.fusion.contract`: :class:`FusionBackend` (the protocol), :class:`FusionPolicy`
  (one config for both), :class:`ImuBuffer` (the one IMU integration rule), :class:`PolicyState`.
- :mod:`uavtrack.fusion.ekf`: :class:`PoseEkf`, error-state EKF (filterpy).
- :mod:`uavtrack.adapters.gtsam_backend`: ``PoseGraph``, iSAM2 fixed-lag smoother (gtsam).

The back ends are imported by :func:`make_fusion` only when asked for: the odometry worker
process needs neither filterpy nor gtsam.
"""

from __future__ import annotations

from uavtrack.errors import UavtrackError
from uavtrack.fusion.contract import (CHI2_6_999, FusionBackend, FusionPolicy, ImuBuffer, PolicyState, RigView,
                                     inflate, is_precise, rig_gate_warning)

BACKENDS = ("ekf", "graph")


def make_fusion(name: str | None, policy: FusionPolicy | None = None) -> FusionBackend | None:
    """``ekf`` (filterpy), ``graph`` (gtsam) or None / "none" (no fusion)."""
    if name is None or name == "none":
        return None
    if name == "ekf":
        from uavtrack.fusion.ekf import PoseEkf

        return PoseEkf(policy)
    if name == "graph":
        from uavtrack.adapters.gtsam_backend import PoseGraph

        return PoseGraph(policy=policy)
    raise UavtrackError(f"unknown fusion back end {name!r} ({', '.join(BACKENDS)})")


__all__ = ["BACKENDS", "CHI2_6_999", "FusionBackend", "FusionPolicy", "ImuBuffer", "PolicyState", "RigView",
           "inflate", "is_precise", "make_fusion", "rig_gate_warning"]
