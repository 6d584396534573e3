"""Observation noise estimated from the data: per-camera variance components from reprojection residuals.

The centroid covariances the detector gives (:mod:`uavtrack.core.detect`) follow a white-noise
model of the pixels; real images add what that model leaves out (JPEG, chroma subsampling,
specular highlights, blur, partial occlusion, calibration). The classic remedy of photogrammetry
is the a-posteriori variance factor (variance component estimation; Foerstner, "Ein Verfahren zur
Schaetzung von Varianz- und Kovarianzkomponenten", AVN 1979; Koch, *Parameter Estimation and
Hypothesis Testing in Linear Models*, 1999, sec. 3.6): for a least-squares fit with n
observations and u unknowns, E[r^T C^-1 r] = (n - u) sigma0^2 when C is right up to the factor
sigma0^2. Each camera has two components, a factor on the detector's covariances and an additive
floor in pixels (:class:`VarianceFactors`), estimated over an exponential window of frame sets from
each observation's residual and its redundancy number (how much of its error the residual can
show: small for a camera the fit leans on).

Residuals see only the part of a bias that the pose cannot absorb; a constant per-marker bias
shows in them in part (markers disagree), which is why the components cover it on average over
the geometry, and why they are estimated over many frames, not one.

Pure arrays: no I/O, no clocks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class VarianceFactors:
    """Per-camera variance components from the fits' residuals: a factor a_c on the detector's
    covariances and an additive floor b_c [px^2] (isotropic, in pixels), so that an observation's
    covariance is a_c C_detector + b_c I (n_cams,) each.

    Two components because real centroid errors are not proportional to the detector's white-noise
    model: a large, well-lit blob's model variance is small, but its centroid still carries the
    biases of JPEG, chroma subsampling, highlights and the airframe's edges, which are about the
    same in pixels for every blob (on lab_realistic's hover, errors of 0.07-0.15 px against model
    sigmas from 0.09 to 0.85 px). One factor can only fit their average, which leaves the precise
    observations overconfident and the fit leaning on them. The components are estimated as in
    variance component estimation (Foerstner, AVN 1979; Koch 1999, sec. 3.6): under covariances
    C = a C_d + b F, each observation's residual chi2 has the expectation r_k (a alpha_k + b beta_k),
    with r_k its redundancy number (:func:`uavtrack.core.rigidfit.redundancy_numbers`) and alpha_k,
    beta_k = tr(C_cur^-1 C_d,k) / 2, tr(C_cur^-1 F_k) / 2 under the covariances it was fitted
    with; a_c and b_c solve the least-squares problem over an exponential window of frame sets.

    ``window``: the exponential window [frame sets]; ``prior_dof``: the weight of the prior (a, b)
    = (1, 0) (the components start at the detector's model and move off it as residuals arrive);
    ``clip``: one observation's chi2 counts at most this many times its expectation (a gross
    outlier that the gates let through must not inflate the noise of the next seconds);
    ``bounds``: the range of the factor; ``floor_max_px``: the largest floor. The factor never
    goes below 1 (the detector's model): residuals miss the part of the errors the pose absorbs,
    so residuals smaller than the model predicts are no evidence of less noise (on lab.toml a
    factor of ~0.7 took the cruise position NEES from 3.7 to 4.9).
    """

    def __init__(self, n_cams: int, window: float = 300.0, prior_dof: float = 20.0, clip: float = 25.0,
                 bounds: tuple[float, float] = (1.0, 400.0), floor_max_px: float = 5.0):
        self.lam = 1.0 - 1.0 / window
        self.prior_dof = prior_dof
        self.clip = clip
        self.bounds = bounds
        self.floor_max_px2 = floor_max_px**2
        # windowed normal equations of the (a, b) least-squares problem per camera (the data's), and
        # the windowed sums of r_k, r_k alpha_k and r_k beta_k, which scale the priors on a and b
        self.M = np.zeros((n_cams, 2, 2))
        self.y = np.zeros((n_cams, 2))
        self.sum_r = np.zeros(n_cams)
        self.sum_ra = np.zeros(n_cams)
        self.sum_rb = np.zeros(n_cams)
        self._a = np.ones(n_cams)
        self._b = np.zeros(n_cams)

    @property
    def factor(self) -> Array:
        """a_c, the factor on the detector's covariances, per camera (n_cams,)."""
        return self._a.copy()

    @property
    def floor_px2(self) -> Array:
        """b_c, the additive floor [px^2] per camera (n_cams,)."""
        return self._b.copy()

    def _decay(self) -> None:
        self.M *= self.lam
        self.y *= self.lam
        self.sum_r *= self.lam
        self.sum_ra *= self.lam
        self.sum_rb *= self.lam

    def _solve(self, cams: NDArray) -> None:
        """(a, b) per camera from its normal equations with the prior, within a in ``bounds``, b in
        [0, floor max]: the unconstrained solution, or on an active bound the other component's
        best value. The prior is ``prior_dof`` pseudo-observations a alpha_mean = alpha_mean and
        b beta_mean = 0, with alpha_mean, beta_mean the data's mean alpha and beta: it weighs as
        much as that many observations would, whatever the pixels' scale against the detector's
        model and however far the factor already is from 1 (alpha ~ 1 / a: with a plain a = 1 a
        factor of 4 was pulled to 3.76, the floor taking up the rest)."""
        lo, hi = self.bounds
        for c in np.unique(cams):
            has = self.sum_r[c] > 0
            alpha_mean = self.sum_ra[c] / self.sum_r[c] if has else 1.0
            beta_mean = self.sum_rb[c] / self.sum_r[c] if has else 0.0
            M = self.M[c] + self.prior_dof * np.diag([alpha_mean**2, beta_mean**2 + 1e-12])
            y = self.y[c] + np.array([self.prior_dof * alpha_mean**2, 0.0])
            try:
                a, b = np.linalg.solve(M, y)
            except np.linalg.LinAlgError:
                a, b = y[0] / max(M[0, 0], 1e-12), 0.0
            if not (lo <= a <= hi):
                a = float(np.clip(a, lo, hi))
                b = (y[1] - M[1, 0] * a) / max(M[1, 1], 1e-12)
            if not (0.0 <= b <= self.floor_max_px2):
                b = float(np.clip(b, 0.0, self.floor_max_px2))
                a = float(np.clip((y[0] - M[0, 1] * b) / max(M[0, 0], 1e-12), lo, hi))
            self._a[c], self._b[c] = a, b

    def update(self, cams: NDArray, chi2_model: Array, n_obs: NDArray, n_params: int = 6,
               redundancy: Array | None = None) -> None:
        """One fit, per camera: for each camera in ``cams`` (k,), its residuals' chi2 (k,) under the
        detector's covariances (without the factor, no floor) and its number of 2D observations
        (k,); the factor alone. Each camera's expected chi2 is its redundancy, given as
        ``redundancy`` (k,), or, without, the fit's 2N - n_params shared by the cameras' share
        2 n_c / 2N (right on average over the geometry, not for a camera the fit leans on)."""
        n_obs = np.asarray(n_obs, float)
        N2 = 2.0 * n_obs.sum()
        red = N2 - n_params
        if red <= 0:
            return
        dof = 2.0 * n_obs * red / N2 if redundancy is None else np.maximum(np.asarray(redundancy, float), 1e-3)
        ratio = np.minimum(np.asarray(chi2_model, float) / dof, self.clip * self._a[cams])
        self._decay()
        for c, r, q in zip(cams, dof, ratio):
            self.M[c, 0, 0] += r
            self.y[c, 0] += r * q
            self.sum_r[c] += r
            self.sum_ra[c] += r  # alpha = 1: the chi2 is under the detector's model
        self._solve(np.asarray(cams))

    def update_observations(self, cam: NDArray, chi2: Array, redundancy: Array, alpha: Array, beta: Array) -> None:
        """One fit, per observation k (K,): its camera, its residual's chi2 under the covariance it
        was fitted with (a C_d + b F), its redundancy number, alpha_k = tr(C^-1 C_d) / 2 and
        beta_k = tr(C^-1 F) / 2 (F: the floor of 1 px^2 in the fit's units). Each observation is
        one equation chi2_k / r_k = a alpha_k + b beta_k, weighted by r_k (its information)."""
        cam = np.asarray(cam)
        r = np.maximum(np.asarray(redundancy, float), 1e-3)
        q = np.minimum(np.asarray(chi2, float) / r, self.clip)
        V = np.stack([np.asarray(alpha, float), np.asarray(beta, float)], axis=1)  # (K, 2)
        self._decay()
        np.add.at(self.M, cam, r[:, None, None] * V[:, :, None] * V[:, None, :])
        np.add.at(self.y, cam, (r * q)[:, None] * V)
        np.add.at(self.sum_r, cam, r)
        np.add.at(self.sum_ra, cam, r * V[:, 0])
        np.add.at(self.sum_rb, cam, r * V[:, 1])
        self._solve(cam)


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
