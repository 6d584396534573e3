"""Weather (sim/wind.py): Dryden turbulence against its spectra, the low-altitude scales, the
1-cosine gust, ground effect against Cheeseman-Bennett, the [wind] block, and the closed loop
feeling it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import welch

from sim.scenarios import load_scenario, parse_scenario
from sim.wind import (FT, DrydenAxis, Gust, WindField, WindSpec, dryden_low_altitude, dryden_psd, ground_effect_ratio,
                      gust_1cos)
from uavtrack.errors import ScenarioError


@pytest.mark.parametrize("longitudinal, L", [(True, 20.0), (False, 20.0), (False, 3.0)])
def test_dryden_samples_have_the_model_spectrum_and_variance(longitudinal: bool, L: float) -> None:
    """Welch PSD of 6000 s of samples within 20 % of the model's in log-spaced bands from half the
    corner frequency to 1/5 of Nyquist, and the variance within 10 % (both several standard
    errors of the estimates; 20000 s give 1-9 % and 0.3-2 %)."""
    rng = np.random.default_rng(7)
    V, sigma, fs = 10.0, 0.5, 10.0
    ax = DrydenAxis(longitudinal, rng)
    x = np.array([ax.step(1 / fs, V, L, sigma) for _ in range(int(6000 * fs))])
    assert np.var(x) == pytest.approx(sigma**2, rel=0.10)
    f, pxx = welch(x, fs=fs, nperseg=4096)
    model = 2 * np.pi * dryden_psd(2 * np.pi * f, V, L, sigma, longitudinal)  # per Hz, one-sided
    fc = V / (2 * np.pi * L)
    edges = np.geomspace(fc / 2, fs / 10, 6)
    for a, b in zip(edges, edges[1:]):
        band = (f >= a) & (f < b)
        assert band.sum() >= 3
        ratio = pxx[band].mean() / model[band].mean()
        assert 0.8 < ratio < 1.2, (a, b, ratio)


def test_low_altitude_scales_and_intensities_follow_mil_hdbk_1797() -> None:
    L_uv, L_w, s_uv, s_w = dryden_low_altitude(100 * FT, 1.0)
    k = 0.177 + 0.000823 * 100
    assert L_w == pytest.approx(100 * FT) and L_uv == pytest.approx(100 / k**1.2 * FT)
    assert s_uv == 1.0 and s_w == pytest.approx(k**0.4)
    assert dryden_low_altitude(0.5, 1.0) == dryden_low_altitude(10 * FT, 1.0)  # held below 10 ft
    # every PSD integrates to sigma^2
    w = np.linspace(0, 2000, 400001)
    for lon in (True, False):
        assert np.trapezoid(dryden_psd(w, 5.0, 7.0, 0.3, lon), w) == pytest.approx(0.09, rel=0.01)


def test_one_minus_cosine_gust() -> None:
    g = Gust(2.0, 1.0, 5.0, 90.0, vertical_m_s=-1.0)
    assert np.allclose(gust_1cos(1.99, g), 0) and np.allclose(gust_1cos(3.01, g), 0)
    assert np.allclose(gust_1cos(2.5, g), [0.0, 5.0, -1.0], atol=1e-12)
    assert np.allclose(gust_1cos(2.25, g), gust_1cos(2.75, g)) and np.allclose(gust_1cos(2.25, g)[1], 2.5)


def test_ground_effect_is_cheeseman_bennett() -> None:
    R = 0.12
    for z in (0.06, 0.12, 0.3, 1.0):
        assert ground_effect_ratio(z, R) == pytest.approx(1 / (1 - (R / (4 * z)) ** 2))
    assert ground_effect_ratio(0.01, R) == ground_effect_ratio(R / 2, R)  # held below R / 2
    assert ground_effect_ratio(5.0, R) == pytest.approx(1.0, abs=1e-4) and ground_effect_ratio(0.1, 0.0) == 1.0
    z = np.linspace(R / 2, 2, 50)
    assert np.all(np.diff([ground_effect_ratio(x, R) for x in z]) < 0)


def test_wind_field_drag_pushes_a_still_vehicle_downwind() -> None:
    spec = WindSpec(mean_speed_m_s=3.0, direction_deg=90.0, drag_mismatch=0.0, rotor_radius_m=0.0)
    wf = WindField(spec, np.random.default_rng(0))
    a, air = wf.acceleration(0.0, np.array([0, 0, 1.5]), np.zeros(3), np.zeros(3))
    assert np.allclose(air, [0, 3, 0], atol=1e-12) and np.allclose(a, [0, 0.35 * 3, 0], atol=1e-12)


def test_wind_block_parses_and_rejects_unknown_keys() -> None:
    sc = load_scenario("landing_windy")
    assert sc.wind is not None and sc.wind.mean_speed_m_s == 3.0 and sc.wind.sigma_m_s == 0.5
    gusty = load_scenario("hover_gusty")
    assert gusty.wind is not None and len(gusty.wind.gusts) == 3 and max(g.amplitude_m_s for g in gusty.wind.gusts) == 5
    assert load_scenario("landing").wind is None
    base = {"name": "x", "duration_s": 5.0, "trajectory": {"type": "waypoints", "waypoints": [[0, 0, 0, 1, 0], [5, 0, 0, 1, 0]]}}
    with pytest.raises(ScenarioError, match="wind.*unknown key"):
        parse_scenario({**base, "wind": {"speed": 3}}, "x.toml")
    with pytest.raises(ScenarioError, match="sigma_m_s"):
        parse_scenario({**base, "wind": {"sigma_m_s": -1}}, "x.toml")


def test_latency_block_parses_and_refuses_an_image_before_its_exposure() -> None:
    lat = load_scenario("landing_windy").latency
    assert (lat.image_s, lat.image_jitter_s, lat.actuation_s) == (0.030, 0.005, 0.020)
    assert load_scenario("landing").latency.image_s == 0.0
    base = {"name": "x", "duration_s": 5.0, "trajectory": {"type": "waypoints", "waypoints": [[0, 0, 0, 1, 0], [5, 0, 0, 1, 0]]}}
    with pytest.raises(ScenarioError, match="image_jitter_s.*before its exposure"):
        parse_scenario({**base, "latency": {"image_s": 0.01, "image_jitter_s": 0.02}}, "x.toml")
    with pytest.raises(ScenarioError, match="latency.*unknown key"):
        parse_scenario({**base, "latency": {"camera_s": 0.01}}, "x.toml")
    assert parse_scenario({**base, "latency": {"imu_s": 0.004}}, "x.toml").latency.imu_s == 0.004
    with pytest.raises(ScenarioError, match="imu_s"):
        parse_scenario({**base, "latency": {"imu_s": 0.05}}, "x.toml")


def test_an_imu_delay_stamps_the_closed_loops_imu_late(tmp_path) -> None:  # noqa: ANN001
    """[latency] imu_s: each IMU sample of the closed loop is stamped that much after the middle of
    the 5 ms interval whose mean motion it reports (undeclared to the pipeline)."""
    from dataclasses import replace

    from sim.fly import fly
    from sim.scenarios import Latency
    from uavtrack.adapters.mcaplog import read_messages
    from uavtrack.logformat import topics as tp
    from uavtrack.logformat.recording import imu_from_message
    from uavtrack.rig import DEFAULT_RIG, load_rig

    sc = load_scenario("landing")
    for d_s, out in ((0.0, tmp_path / "a.mcap"), (0.004, tmp_path / "b.mcap")):
        fly(replace(sc, latency=Latency(imu_s=d_s)), load_rig(DEFAULT_RIG), 1, out, duration=0.3, progress=False)
        t = np.array([imu_from_message(m).t_ns for m in read_messages(out, {tp.IMU})][1:])
        assert len(t) > 40 and np.all(np.diff(t) == 5_000_000)
        assert np.all(t % 5_000_000 == (2_500_000 + int(d_s * 1e9)) % 5_000_000), t[:3]


def test_an_imu_stamped_late_is_found_and_taken_off_on_the_car(tmp_path) -> None:  # noqa: ANN001
    """The car mission (onboard camera alone) with the IMU stamped 5 ms late: untreated, the fused
    attitude lags the body by 5 ms, the board's position in the world swings with the vehicle's
    tilt rate and the servo loop that follows it rocks the vehicle (roll / pitch rates 1.1 / 1.4
    rad/s RMS after 3 s, seed 2). The onboard camera's offset from the IMU is found from the gyro
    against the odometry's rotations, said, and taken off: the vehicle stays steady."""
    import json
    from dataclasses import replace

    from mcap.reader import make_reader

    from sim.fly import fly
    from uavtrack.logformat import topics as tp
    from uavtrack.rig import DEFAULT_RIG, load_rig

    sc = load_scenario("land_on_car")
    sc = replace(sc, latency=replace(sc.latency, imu_s=0.005))
    out = tmp_path / "car.mcap"
    r = fly(sc, load_rig(DEFAULT_RIG), 2, out, mission="land_car", duration=6.0, progress=False)
    said = [w for w in r.warnings if w.startswith("the onboard camera's stamps are")]
    assert len(said) == 1 and "early" in said[0] and "re-timed" in said[0], r.warnings
    td_ms = float(said[0].split("are ")[1].split(" +-")[0])
    assert 4.0 < td_ms < 5.5, said
    w = []
    with open(out, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[tp.TRUTH_STATE]):
            j = json.loads(m.data)
            if j["timestamp_ns"] > 3_000_000_000:
                w.append(j["angular_velocity_body"][:2])
    rms = np.sqrt((np.array(w) ** 2).mean(axis=0))
    assert len(w) > 400 and np.all(rms < 0.5), rms


def test_the_closed_loop_feels_a_gust_and_recovers(tmp_path) -> None:  # noqa: ANN001
    """A 5 m/s side gust (1-cosine, 1.5 s) while the vehicle holds at 1.0 m: still before it, pushed
    off by centimetres (rotor drag on the airspeed through the velocity loops), brought back after
    without swinging past (the controller's disturbance observer)."""
    import tomllib

    from sim.fly import fly
    from uavtrack.report import load_run
    from uavtrack.rig import DEFAULT_RIG, load_rig

    text = ('name = "g"\nduration_s = 6.0\n[trajectory]\ntype = "waypoints"\n'
            'waypoints = [[0, 0.3, -0.2, 1.0, 0], [6, 0.3, -0.2, 1.0, 0]]\n'
            '[wind]\nrotor_radius_m = 0.0\n[[wind.gusts]]\nt0_s = 1.0\nduration_s = 1.5\namplitude_m_s = 5.0\n'
            'direction_deg = 90.0\n')
    sc = parse_scenario(tomllib.loads(text), "g.toml", text)
    out = tmp_path / "g.mcap"
    r = fly(sc, load_rig(DEFAULT_RIG), 1, out, mission="height", height_steps=[(0.0, 1.0)], progress=False)
    assert not r.interrupted
    truth = load_run(out).truth
    t, y = truth.t_ns * 1e-9, truth.T[:, 1, 3] + 0.2
    dy = np.abs(y)
    before, push, back, after = dy[t < 1.0].max(), y[(t > 1.0) & (t < 4.0)].max(), -y[t > 1.0].min(), dy[t > 5.5].max()
    assert before < 0.005
    assert push > 0.03  # pushed off by centimetres
    # the gust's end does not throw it back further than the gust pushed it (the observer's
    # cancellation as a feed-forward; with a rate-limited velocity offset and a lateral integral
    # beside it the vehicle swung -22 cm after a +14 cm push and rang for 4 s)
    assert back < 0.8 * push
    assert after < 0.015
    # the IMU feels the drag (an accelerometer reads every non-gravitational force), so the fused
    # estimate stays on the truth through the gust (it drifted and gated the rig out when it did not)
    run = load_run(out)
    fu = run.sources["fused"]
    ti = np.searchsorted(truth.t_ns, fu.t_ns).clip(0, len(truth.t_ns) - 1)
    ok = truth.t_ns[ti] == fu.t_ns
    err = np.linalg.norm(fu.T[ok, :3, 3] - truth.T[ti[ok], :3, 3], axis=1)
    tf = fu.t_ns[ok] * 1e-9
    assert np.percentile(err[(tf > 1.0) & (tf < 4.0)], 95) < 0.003
    # the air is in the truth (the report plots the lateral error beside it): the gust's 5 m/s peak
    assert run.truth_air is not None
    gust = np.hypot(run.truth_air[:, 0], run.truth_air[:, 1])
    assert gust.max() == pytest.approx(5.0, abs=0.3) and gust[t < 0.9].max() < 0.01
    from uavtrack.report import plots

    assert "landing_wind" in plots(run)


def test_an_accelerometer_reads_the_drag_and_the_attitude_stays_the_thrusts() -> None:
    from sim.vehicle import G, VehicleState, step

    s0 = VehicleState(np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), 0.0, 0.0, False)
    d = np.array([0.6, -0.3, 0.1])  # rotor drag, ground effect [m/s^2]
    s1 = step(s0, 0.001, np.zeros(3), 0.0, None, True, 0.05, disturbance=d)
    s2 = step(s1, 0.001, np.zeros(3), 0.0, None, True, 0.05, disturbance=d)
    assert np.allclose(s2.a_ext_world, d)
    assert np.allclose((s2.v_world - s1.v_world) / 0.001, s2.a_motion_world(), atol=1e-9)
    R = s2.R_world_body()
    f_thrust = s2.a_world + np.array([0, 0, G])
    assert np.allclose(R[:, 2], f_thrust / np.linalg.norm(f_thrust))  # body z along the thrust only
    assert np.allclose(s2.specific_force_body(), R.T @ (s2.a_world + d + np.array([0, 0, G])))
