"""The cameras' clock against the IMU's (uavtrack/fusion/timeshift.py), on the simulator's
trajectory and IMU model: rig poses stamped 1.37 ms late, with rig-like noise."""

from __future__ import annotations

import numpy as np
import pytest

from sim.imu import ImuModel
from sim.record import IMU_RATE_HZ
from sim.scenarios import load_scenario
from uavtrack.frames import make_T, so3_exp
from uavtrack.fusion.timeshift import CameraImuTimeshift, GyroTimeshift


def run(scenario: str, td_true: float, seconds: float = 10.0, seed: int = 4, imu_lead_s: float = 0.05
        ) -> CameraImuTimeshift:
    """Poses at 30 Hz, each given after the IMU samples up to ``imu_lead_s`` past its stamp."""
    sc = load_scenario(scenario, duration=seconds + 1.0)
    rng = np.random.default_rng(seed)
    imu = ImuModel(sc.noise, np.random.default_rng([seed, 1]))
    t_imu = np.arange(0.0, seconds + 0.5, 1.0 / IMU_RATE_HZ)
    gyro, accel = imu.measure(sc.trajectory.sample(t_imu), 1.0 / IMU_RATE_HZ)
    t_cam = np.arange(0.05, seconds, 1.0 / 30)
    truth = sc.trajectory.sample(t_cam - td_true)  # a pose stamped t shows the body at t - td
    cov = np.diag([2e-3**2] * 3 + [0.6e-3**2] * 3)
    est = CameraImuTimeshift()
    k = 0
    for i, t in enumerate(t_cam):
        while k < len(t_imu) and t_imu[k] <= t + imu_lead_s:
            est.add_imu(t_imu[k], gyro[k], accel[k])
            k += 1
        noise = rng.multivariate_normal(np.zeros(6), cov)
        T = make_T(so3_exp(noise[:3]) @ truth.R_world_body[i], truth.p_world_body[i] + noise[3:])
        est.add_pose(t, T, cov)
    return est


@pytest.mark.parametrize("td_true", [0.00137, -0.0085])
def test_the_offset_is_estimated_within_0_2_ms_on_an_aggressive_flight(td_true: float) -> None:
    est = run("aggressive", td_true)
    assert abs(est.td - td_true) < 0.2e-3, (est.td, td_true)
    assert est.sigma < 0.2e-3 and abs(est.td - td_true) < 4 * est.sigma
    assert est.updates > 250


def test_a_gentle_flight_says_it_knows_less() -> None:
    """Cruise excites the offset less: its sigma is larger than aggressive's, and still honest."""
    gentle, hard = run("cruise", 0.00137), run("aggressive", 0.00137)
    assert gentle.sigma > 1.5 * hard.sigma
    assert abs(gentle.td - 0.00137) < 4 * gentle.sigma


def test_a_synchronised_rig_gives_zero_not_half_an_imu_period() -> None:
    """The reason for the midpoint integration: with a synchronised rig the estimate is ~0, not the
    half IMU period (2.5 ms) a zero-order hold delays the integrated trajectory by."""
    est = run("aggressive", 0.0)
    assert abs(est.td) < 0.2e-3


@pytest.mark.parametrize("td_true", [0.0, 0.00137])
def test_poses_ahead_of_the_imu_wait_for_it(td_true: float) -> None:
    """A replay reads a log in time order: a pose comes before the IMU samples after its stamp. The
    estimate must not integrate past the newest sample to meet it (held, an acceleration's change
    read as a clock offset: replays of closed-loop logs said -19 to -29 +- 0.6 ms for a true 0);
    it holds the pose until the IMU reaches it, and gives the estimate of an IMU ahead."""
    late, ahead = run("aggressive", td_true, imu_lead_s=-0.002), run("aggressive", td_true)
    assert abs(late.td - td_true) < 0.2e-3 and abs(late.td - ahead.td) < 0.05e-3, (late.td, ahead.td)
    assert late.updates >= ahead.updates - 1


# -- the onboard camera against the gyro (GyroTimeshift) ------------------------------------------
def gyro_run(scenario: str | None, td_true: float, seconds: float = 10.0, seed: int = 4, rot_sigma: float = 1e-4,
             keyframe_every: int = 8) -> GyroTimeshift:
    """Camera rotations at 30 Hz from keyframes (every ``keyframe_every`` frames), stamped so that a
    frame stamped t shows the body at IMU time t - td_true, with ``rot_sigma`` [rad] of noise per
    frame; the IMU is the simulator's (noise, bias). ``scenario`` None: the closed loop's wobble,
    body rates of 0.5-1 rad/s at 1.2-2 Hz about roll and pitch."""
    from uavtrack.frames import so3_log

    sc = load_scenario(scenario or "hover", duration=seconds + 1.0)
    rng = np.random.default_rng(seed)
    imu = ImuModel(sc.noise, np.random.default_rng([seed, 1]))
    t_imu = np.arange(0.0, seconds + 0.5, 1.0 / IMU_RATE_HZ)
    if scenario is None:
        fine = np.arange(0.0, seconds + 0.6, 1e-4)
        w = np.stack([0.8 * np.sin(2 * np.pi * 1.7 * fine), 0.6 * np.sin(2 * np.pi * 1.2 * fine + 1.0),
                      0.05 * np.sin(2 * np.pi * 0.3 * fine)], axis=1)
        R = [np.eye(3)]
        for wi in w[:-1]:
            R.append(R[-1] @ so3_exp(wi * 1e-4))
        R_fine = np.array(R)

        def rot(t: np.ndarray) -> np.ndarray:
            return R_fine[np.round(np.asarray(t) / 1e-4).astype(int)]

        s = sc.trajectory.sample(t_imu)
        s.R_world_body[:] = rot(t_imu)
        s.w_body[:] = w[np.round(t_imu / 1e-4).astype(int)]
    else:
        def rot(t: np.ndarray) -> np.ndarray:
            return sc.trajectory.sample(np.asarray(t)).R_world_body

        s = sc.trajectory.sample(t_imu)
    gyro, _ = imu.measure(s, 1.0 / IMU_RATE_HZ)
    t_cam = np.arange(0.05, seconds, 1.0 / 30)
    R_cam = rot(t_cam - td_true)
    R_meas = np.array([so3_exp(rng.normal(0.0, rot_sigma, 3)) @ Ri for Ri in R_cam])
    cov = np.eye(3) * (2 * rot_sigma**2)
    est = GyroTimeshift()
    k, kf = 0, 0
    for i, t in enumerate(t_cam):
        while k < len(t_imu) and t_imu[k] <= t + 0.02:
            est.add_imu(t_imu[k], gyro[k])
            k += 1
        if i > 0:
            est.add_motion(t_cam[kf], t, R_meas[kf].T @ R_meas[i], cov)
            assert np.all(np.isfinite(so3_log(R_meas[kf].T @ R_meas[i])))
        if i % keyframe_every == 0:
            kf = i
    while k < len(t_imu):
        est.add_imu(t_imu[k], gyro[k])
        k += 1
    return est


@pytest.mark.parametrize("scenario,td_true", [(None, -0.005), (None, 0.0025), (None, -0.0012),
                                              ("aggressive", -0.005)])
def test_the_onboard_offset_is_found_from_the_gyro(scenario: str | None, td_true: float) -> None:
    """The closed loop's wobble (which an IMU stamped 5 ms late set off) and the aggressive
    flight: within 0.3 ms and 3 sigma, sigma under the 0.5 ms at which it is taken off, and shown
    (taken off) when it is there."""
    est = gyro_run(scenario, td_true)
    assert abs(est.td - td_true) < max(0.3e-3, 3 * est.sigma), (est.td, est.sigma)
    assert est.sigma < 0.25e-3
    assert est.shown and est.correction == est.td


def test_no_onboard_offset_is_shown_where_there_is_none() -> None:
    est = gyro_run(None, 0.0)
    assert abs(est.td) < 3 * est.sigma and est.sigma < 0.2e-3
    assert not est.shown and est.correction == 0.0


@pytest.mark.parametrize("scenario", ["hover", "landing"])
def test_gyro_noise_on_a_smooth_flight_is_not_taken_for_an_offset(scenario: str) -> None:
    """A smooth flight: the rates change between frames by far less than the gyro's noise (3e-3
    rad/s per sample). Regressed on the noisy rates, the estimate claimed 0.4-0.5 ms of sigma and
    sat 8 sigma off zero on recorded logs; it must stay unsure (sigma > 1 ms) and show nothing,
    also with a true offset it cannot see."""
    for td_true in (0.0, -0.005):
        est = gyro_run(scenario, td_true)
        assert est.sigma > 1e-3, (scenario, td_true, est.td, est.sigma)
        assert not est.shown and est.correction == 0.0
