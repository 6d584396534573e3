"""The cameras' clock against the IMU's (uavtrack/fusion/timeshift.py), on the simulator's
trajectory and IMU model: rig poses stamped 1.37 ms late, with rig-like noise."""

from __future__ import annotations

import numpy as np
import pytest

from sim.imu import ImuModel, camera_gyro_stream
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
def gyro_run(scenario: str | None, td_true: float, seconds: float = 10.0, seed: int = 4) -> GyroTimeshift:
    """The estimator over :func:`sim.imu.camera_gyro_stream` (camera rotations at 30 Hz with 0.1
    mrad of noise, the simulator's gyro; ``scenario`` None: the closed loop's wobble)."""
    est = GyroTimeshift()
    for ev in camera_gyro_stream(scenario, td_true, seconds, seed):
        if ev[0] == "imu":
            est.add_imu(ev[1], ev[2])
        else:
            est.add_motion(*ev[1:])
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


def test_motions_levelled_on_the_rigs_attitude_do_not_inform_the_onboard_offset(cruise_log) -> None:
    """The odometry's tilt prior from the rig's attitude carries the rig's own timing into its
    rotations, which the gyro would read as the onboard camera's offset (+2.2 ms found and taken
    off, truth 0, on an aggressive flight whose cameras' stamps were 1.4 ms late on average): with
    the rig in view every motion is levelled on it and none goes to the estimate; a motion levelled
    on the fusion's attitude does."""
    from uavtrack.odometry import RelativeMotion
    from uavtrack.odometry_stage import OdometryStep
    from uavtrack.pipeline import Pipeline, PipelineOutput, run_log
    from uavtrack.rig import DEFAULT_RIG, load_rig

    seen: dict = {}

    def observe(pipe, t) -> None:  # noqa: ANN001
        if t is None:
            seen["updates"], seen["sigma"] = pipe.onboard_timeshift.updates, pipe.onboard_timeshift.sigma

    res = run_log(cruise_log, fusion="ekf", observe=observe)
    assert len(res.motions) > 50 and {m.diag["vertical_source"] for m in res.motions} == {"rig"}
    assert seen["updates"] == 0 and seen["sigma"] > 1e-3
    pipe = Pipeline(load_rig(DEFAULT_RIG), fusion="ekf")
    got = []
    pipe.onboard_timeshift.add_motion = lambda *a: got.append(a)  # type: ignore[method-assign]
    for src in ("rig", "fused", "none"):
        m = RelativeMotion(0, 33_000_000, np.eye(4), np.eye(6) * 1e-6, {"vertical_source": src})
        pipe.fuse_odometry_step(PipelineOutput(motion=m), OdometryStep(None, m, 0, 0, 0.0))
    assert len(got) == 2
