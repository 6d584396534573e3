"""Online estimation of each camera's constant stamp error from the rig's own observations.

A camera whose stamps are off by a constant ``e_c`` (software triggering, a driver's latency) places
its markers where the body was at another time; the pose fitted from all cameras then leaves each
camera's residuals along its markers' image velocities (:func:`uavtrack.core.rigidfit.time_offset_information`).
The errors are constant, so the frame sets' information adds up: a linear Gaussian estimate in
information form (the recursive least squares of a constant; Bar-Shalom et al. 2001, sec. 3.4),
each set's information taken about the correction in use when it was measured (the tracker may
apply the estimate as it goes, or only report it),. A shift common to every camera is invisible to the cameras
(the whole body moves): the gauge here is a zero mean over the cameras; the common part is the
camera-to-IMU offset, which this module does not estimate.

Pure math: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

PRIOR_SIGMA_S = 0.01  # prior std of each camera's stamp error [s]
GAUGE_SIGMA_S = 1e-5  # how tightly the mean of the errors is held at 0 [s]


class StampErrorEstimate:
    """Per-camera stamp errors ``e`` (n,) [s] (stamp minus true exposure time, zero mean over the
    cameras) in information form: information matrix (n, n) [1/s^2] and vector. Each set's
    information is linearised about the correction then in use, which in the first seconds is far
    from the truth: those sets keep a bias (0.16 ms in tests/test_clocks.py's synthetic flight) that
    the stated sigma does not include."""

    def __init__(self, n: int, prior_sigma_s: float = PRIOR_SIGMA_S, gauge_sigma_s: float = GAUGE_SIGMA_S):
        self.info = np.eye(n) / prior_sigma_s**2 + np.ones((n, n)) / (n * n * gauge_sigma_s**2)
        self.eta = np.zeros(n)
        self.e = np.zeros(n)
        self.updates = 0

    def update(self, cams: list[int], H: Array, g: Array, applied: Array) -> None:
        """One set's information about the cameras ``cams`` (H (k, k), g (k,) from
        ``time_offset_information``) whose residuals were left after taking off ``applied`` (k,)
        [s] (the estimate then in use, or zeros): the set measures e = applied + H^+ g."""
        idx = np.asarray(cams, int)
        self.info[np.ix_(idx, idx)] += H
        self.eta[idx] += H @ np.asarray(applied, float) + g
        self.e = np.linalg.solve(self.info, self.eta)
        self.updates += 1

    @property
    def sigma(self) -> Array:
        """Each camera's standard deviation (n,) [s]."""
        return np.sqrt(np.diag(np.linalg.inv(self.info)))
