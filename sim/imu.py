"""IMU from the truth: gyro and accelerometer in the body frame (FLU), with white noise and
random-walk biases, as an autopilot's IMU reports them (specific force: +g up at rest)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim.scenarios import Noise
from sim.trajectory import GRAVITY, TruthSample
from uavtrack.frames import so3_exp, so3_log


class ImuModel:
    """Stateful: biases walk from one block of samples to the next. ``rng`` is owned by the caller."""

    def __init__(self, noise: Noise, rng: np.random.Generator):
        self.noise = noise
        self.rng = rng
        self.gyro_bias = rng.normal(0, noise.gyro_bias_sigma, 3)
        self.accel_bias = rng.normal(0, noise.accel_bias_sigma, 3)

    def measure(self, truth: TruthSample, dt: float) -> tuple[NDArray, NDArray]:
        """Gyro [rad/s] and accel [m/s^2], each (N, 3), for consecutive samples ``dt`` apart."""
        n = len(truth.t)
        nz = self.noise
        f_world = truth.a_world + np.array([0.0, 0.0, GRAVITY])
        f_body = np.einsum("nji,nj->ni", truth.R_world_body, f_world)  # R^T f
        gw = np.cumsum(self.rng.normal(0, nz.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0) + self.gyro_bias
        aw = np.cumsum(self.rng.normal(0, nz.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0) + self.accel_bias
        self.gyro_bias, self.accel_bias = gw[-1].copy(), aw[-1].copy()
        gyro = truth.w_body + gw + self.rng.normal(0, nz.gyro_sigma, (n, 3))
        accel = f_body + aw + self.rng.normal(0, nz.accel_sigma, (n, 3))
        return gyro, accel


def interval_sample(t0_s: float, v0_world: NDArray, R0_world_body: NDArray, t1_s: float, v1_world: NDArray,
                    R1_world_body: NDArray) -> TruthSample:
    """The truth an IMU integrates over one sample interval [t0, t1], as one sample that belongs to
    the interval's middle (the caller stamps it there): the mean acceleration (v1 - v0) / dt (3,)
    [m/s^2, world], the mean body rate log(R0^T R1) / dt (3,) [rad/s, body FLU] and the attitude
    at the middle (the specific force's frame, to second order). A real IMU reports its samples
    so (PX4's delta velocities and angles from the sensor's FIFO): a step change of velocity (a
    ground contact, whose impulse lasts less than a sample) is in the sample's mean, where an
    instantaneous acceleration at t1 misses it. Stamped at t1 instead of the middle, the mean
    lags by half an interval (2.5 ms at 200 Hz). ``v*`` (3,); ``R*`` (3, 3) body -> world. The
    sample's position is not known here and is left zero (:class:`ImuModel` does not read it)."""
    dt = t1_s - t0_s
    if dt <= 0.0:
        raise ValueError(f"IMU interval must be positive, got {dt} s")
    w = so3_log(R0_world_body.T @ R1_world_body) / dt
    R_mid = R0_world_body @ so3_exp(0.5 * dt * w)
    a = (np.asarray(v1_world, float) - np.asarray(v0_world, float)) / dt
    return TruthSample(np.array([t1_s]), np.zeros((1, 3)), np.asarray(v1_world, float)[None], a[None], R_mid[None],
                       w[None])


def camera_gyro_stream(scenario: str | None, td_true: float, seconds: float = 10.0, seed: int = 4,
                       rot_sigma: float = 1e-4, keyframe_every: int = 8) -> list[tuple]:
    """A body-fixed camera's rotations and the simulator's gyro, in the order a pipeline gets them:
    ("imu", t [s], gyro (3,)) at 200 Hz and ("motion", t0, t1, R_b0_b1 (3, 3), cov (3, 3)) at 30 Hz
    from keyframes every ``keyframe_every`` frames, each after the IMU up to 20 ms past its end. A
    frame stamped t shows the body at IMU time t - ``td_true``, with ``rot_sigma`` [rad] of noise.
    ``scenario`` None: the closed loop's wobble (body rates of 0.5-1 rad/s at 1.2-2 Hz about roll
    and pitch), else that scenario's trajectory. For ``uavtrack.fusion.timeshift.GyroTimeshift``."""
    from sim.record import IMU_RATE_HZ
    from sim.scenarios import load_scenario

    sc = load_scenario(scenario or "hover", duration=seconds + 1.0)
    rng = np.random.default_rng(seed)
    imu = ImuModel(sc.noise, np.random.default_rng([seed, 1]))
    t_imu = np.arange(0.0, seconds + 0.5, 1.0 / IMU_RATE_HZ)
    s = sc.trajectory.sample(t_imu)
    if scenario is None:
        fine = np.arange(0.0, seconds + 0.6, 1e-4)
        w = np.stack([0.8 * np.sin(2 * np.pi * 1.7 * fine), 0.6 * np.sin(2 * np.pi * 1.2 * fine + 1.0),
                      0.05 * np.sin(2 * np.pi * 0.3 * fine)], axis=1)
        R = [np.eye(3)]
        for wi in w[:-1]:
            R.append(R[-1] @ so3_exp(wi * 1e-4))
        R_fine = np.array(R)

        def rot(t: NDArray) -> NDArray:
            return R_fine[np.round(np.asarray(t) / 1e-4).astype(int)]

        s.R_world_body[:] = rot(t_imu)
        s.w_body[:] = w[np.round(t_imu / 1e-4).astype(int)]
    else:
        def rot(t: NDArray) -> NDArray:
            return sc.trajectory.sample(np.asarray(t)).R_world_body

    gyro, _ = imu.measure(s, 1.0 / IMU_RATE_HZ)
    t_cam = np.arange(0.05, seconds, 1.0 / 30)
    R_meas = np.array([so3_exp(rng.normal(0.0, rot_sigma, 3)) @ Ri for Ri in rot(t_cam - td_true)])
    cov = np.eye(3) * (2 * rot_sigma**2)
    out: list[tuple] = []
    k, kf = 0, 0
    for i, t in enumerate(t_cam):
        while k < len(t_imu) and t_imu[k] <= t + 0.02:
            out.append(("imu", t_imu[k], gyro[k]))
            k += 1
        if i > 0:
            out.append(("motion", t_cam[kf], t, R_meas[kf].T @ R_meas[i], cov))
        if i % keyframe_every == 0:
            kf = i
    out.extend(("imu", t_imu[j], gyro[j]) for j in range(k, len(t_imu)))
    return out
