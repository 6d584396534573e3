"""Observation noise estimated from the data: per-camera variance factors from reprojection residuals.

The centroid covariances the detector gives (:mod:`uavtrack.core.detect`) follow a white-noise
model of the pixels; real images add what that model leaves out (JPEG, chroma subsampling,
specular highlights, blur, partial occlusion, calibration). The classic remedy of photogrammetry
is the a-posteriori variance factor (variance component estimation; Foerstner, "Ein Verfahren zur
Schaetzung von Varianz- und Kovarianzkomponenten", AVN 1979; Koch, *Parameter Estimation and
Hypothesis Testing in Linear Models*, 1999, sec. 3.6): for a least-squares fit with n
observations and u unknowns, E[r^T C^-1 r] = (n - u) sigma0^2 when C is right up to the factor
sigma0^2. Each camera's factor is estimated from its share of the residuals, over an exponential
window of frame sets, and multiplies that camera's observation covariances.

Residuals see only the part of a bias that the pose cannot absorb; a constant per-marker bias
shows in them (markers disagree), which is why the factor covers it on average over the
geometry, and why it should be estimated over many frames, not one.

Pure arrays: no I/O, no clocks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class VarianceFactors:
    """Per-camera variance factors sigma0^2 (n_cams,), from the fits' residuals.

    ``window``: the exponential window [frame sets]; ``prior_dof``: the weight of the prior
    factor 1 in degrees of freedom (the factor starts at the detector's model and moves off it as
    residuals arrive); ``clip``: one set's factor counts at most this much (a gross outlier that
    the gates let through must not inflate the noise of the next seconds); ``bounds``: the range
    of the factor. It never goes below 1 (the detector's model): residuals miss the part of the
    errors the pose absorbs, so residuals smaller than the model predicts are no evidence of less
    noise (on lab.toml a factor of ~0.7 took the cruise position NEES from 3.7 to 4.9).
    """

    def __init__(self, n_cams: int, window: float = 300.0, prior_dof: float = 20.0, clip: float = 25.0,
                 bounds: tuple[float, float] = (1.0, 400.0)):
        self.lam = 1.0 - 1.0 / window
        self.prior_dof = prior_dof
        self.clip = clip
        self.bounds = bounds
        self.chi2 = np.full(n_cams, prior_dof)  # windowed sums: residual chi2 under the detector's model
        self.dof = np.full(n_cams, prior_dof)  # and the degrees of freedom it had

    @property
    def factor(self) -> Array:
        """sigma0^2 per camera (n_cams,)."""
        return np.clip(self.chi2 / self.dof, *self.bounds)

    def update(self, cams: NDArray, chi2_model: Array, n_obs: NDArray, n_params: int = 6) -> None:
        """One fit: for each camera in ``cams`` (k,), its residuals' chi2 (k,) under the detector's
        covariances (without the factor) and its number of 2D observations (k,). The fit's
        redundancy 2N - n_params is shared among the cameras by their share 2 n_c / 2N (each camera's
        expected chi2 is 2 n_c (1 - n_params / 2N) on average over the geometry)."""
        n_obs = np.asarray(n_obs, float)
        N2 = 2.0 * n_obs.sum()
        red = N2 - n_params
        if red <= 0:
            return
        dof = 2.0 * n_obs * red / N2
        per = np.minimum(np.asarray(chi2_model, float) / np.maximum(dof, 1e-9), self.clip * self.factor[cams])
        self.chi2 *= self.lam
        self.dof *= self.lam
        self.chi2 += self.prior_dof * (1 - self.lam)  # the prior's weight stays prior_dof
        self.dof += self.prior_dof * (1 - self.lam)
        self.chi2[cams] += per * dof
        self.dof[cams] += dof


class ResidualCorrelation:
    """The frame-to-frame correlation of the reprojection residuals, and the correlation time it
    implies: tau = (1 + rho) / (1 - rho) frames for errors that follow a first-order autoregression
    (the integrated autocorrelation time of AR(1)). A filter that fuses measurements whose errors
    are correlated over tau frames as if they were white counts each tau times (Bar-Shalom, Li and
    Kirubarajan 2001, sec. 8.4 on coloured measurement noise): fused with its covariance times tau,
    a measurement carries the information it has. rho is the lag-one correlation of each (camera,
    marker) residual (normalised, 2-vectors) with its value in the previous frame set, over an
    exponential window of ``window`` pairs."""

    def __init__(self, window: float = 3000.0, prior_pairs: float = 30.0, tau_max: float = 200.0):
        self.lam = 1.0 - 1.0 / window
        self.s_xy = 0.0  # windowed sums: r_t . r_(t-1), and (|r_t|^2 + |r_(t-1)|^2) / 2
        self.s_xx = prior_pairs  # the prior: uncorrelated, with the weight of prior_pairs unit pairs
        self.tau_max = tau_max
        self.last: dict[tuple[int, int], tuple[int, Array]] = {}  # (camera, marker) -> (set index, residual)
        self.set_index = 0

    @property
    def rho(self) -> float:
        return float(np.clip(self.s_xy / self.s_xx, 0.0, 0.999))

    @property
    def tau(self) -> float:
        """The correlation time [frame sets], in [1, tau_max]."""
        r = self.rho
        return float(min((1 + r) / (1 - r), self.tau_max))

    def update(self, keys: list[tuple[int, int]], r: Array) -> None:
        """One frame set's whitened residuals r (n, 2) of the (camera, marker) pairs ``keys``;
        pairs seen in the previous set add their products. Call once per set (sets without a fit
        break the pairs)."""
        self.set_index += 1
        for key, rk in zip(keys, r):
            prev = self.last.get(key)
            if prev is not None and prev[0] == self.set_index - 1:
                self.s_xy = self.lam * self.s_xy + float(rk @ prev[1])
                self.s_xx = self.lam * self.s_xx + 0.5 * float(rk @ rk + prev[1] @ prev[1])
            self.last[key] = (self.set_index, rk)

    def skip(self) -> None:
        """A frame set without residuals: the next one pairs with nothing."""
        self.set_index += 1


class CommonModeNoise:
    """Per-camera variance s_c [normalised units^2, per axis] of an error shared by all of one
    camera's observations in a frame set (see :func:`uavtrack.core.rigidfit.common_mode_terms`),
    by moment matching on the camera's mean residual: E[rbar rbar^T] = Q S Q^T + W with S = s I,
    so s = (sum |rbar|^2 - tr W) / sum tr(Q Q^T) over an exponential window of sets. Only the part
    of the shift the pose does not absorb shows in the residuals; Q says how much that is, so the
    estimate is of the whole shift. The part of a bias that every camera shares consistently with
    a pose change stays unobservable from the images (benchmarks/rig_tracking.py measures it)."""

    def __init__(self, n_cams: int, window: float = 300.0):
        self.lam = 1.0 - 1.0 / window
        self.num = np.zeros(n_cams)
        self.den = np.full(n_cams, 1e-30)

    @property
    def variance(self) -> Array:
        """s_c per camera (n_cams,), >= 0."""
        return np.maximum(self.num, 0.0) / self.den

    def update(self, cams: NDArray, rbar: list[Array], Q: list[Array], W: list[Array]) -> None:
        """One multi-camera fit: per camera entry its mean residual rbar (2,), Q (2, 2), W (2, 2)."""
        for c, r, q, w in zip(cams, rbar, Q, W):
            self.num[c] = self.lam * self.num[c] + float(r @ r) - float(np.trace(w))
            self.den[c] = self.lam * self.den[c] + float(np.sum(q * q))
