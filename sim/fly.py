"""``uavtrack fly``: the closed loop. Rendering -> pipeline -> PBVS -> MAVLink/UDP -> mock autopilot -> dynamics.

Lockstep (default): one simulated clock at 1 kHz. Each tick the autopilot steps (it reads the
bridge's datagrams, flies its dynamics, sends telemetry); IMU samples are made at 200 Hz from the
vehicle state, each the mean motion over its 5 ms interval stamped at its middle (a touchdown's
impulse included: :func:`sim.imu.interval_sample`); each camera renders at its frame times
(rounded to the tick) from the vehicle's true pose; the pipeline gets the camera's JPEG (as the
log stores it; ``frames="raw"``: the rendered frame) the scenario's ``[latency]`` after exposure,
or without one once the IMU sample over the exposure has come (2.5-7.5 ms);
every external frame set gives a fused estimate, the companion turns it into a setpoint and sends
it over UDP on loopback. Deterministic for a seed. ``realtime=True`` runs the autopilot in its own
process on the wall clock and the loop paced to it, and measures the latency from image capture to
the setpoint leaving the socket.

The output log has the recording's topics (images, calibration, /tf, truth, /imu) plus the run
topics of ``uavtrack.logformat.runlog`` (estimates, commands, timing, events, MAVLink in and out), and a
.tlog of the bridge's traffic next to it.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sim.autopilot import MockAutopilot, ProcessAutopilot
from sim.car import CarPath
from sim.imu import ImuModel, interval_sample
from sim.record import SUB_EXPOSURES_CAMERA, build_world
from sim.scenarios import Scenario, builtin_names, load_scenario
from sim.trajectory import TruthSample
from sim.wind import WindField, WindSpec
from uavtrack import __version__
from uavtrack.adapters.jpeg import JpegImage, encode_jpeg
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.adapters.mavlink import UdpTransport
from uavtrack.adapters.mcaplog import McapLogWriter
from uavtrack.bridge import MavlinkBridge
from uavtrack.companion import Companion
from uavtrack.core.servo import PbvsController, servo_config
from uavtrack.core.target_servo import LANDINGS, LAWS, TargetServo, TargetServoConfig
from uavtrack.errors import UavtrackError
from uavtrack.frames import make_T, rpy_from_R, so3_exp
from uavtrack.logformat import RecordingWriter, RunLogWriter
from uavtrack.logformat.topics import META_FLIGHT
from uavtrack.fusion import FusionPolicy, rig_gate_warning
from uavtrack.pipeline import Pipeline
from uavtrack.replay import onboard_imu_offset_ms, onboard_offset_warning
from uavtrack.rig import DEFAULT_RIG, Rig, load_rig
from uavtrack.run import START_AT_NS, TARGET_MISSIONS, CompanionRun, Mission
from uavtrack.signals import StopSignals

TICK_NS = 1_000_000  # 1 kHz simulation clock


def _moved(T_world_body: np.ndarray, v_world: np.ndarray, w_world: np.ndarray, dt_s: float) -> np.ndarray:
    """The body pose ``dt_s`` [s] from ``T_world_body`` at constant linear and angular velocity (world)."""
    if dt_s == 0.0:
        return T_world_body
    return make_T(so3_exp(w_world * dt_s) @ T_world_body[:3, :3], T_world_body[:3, 3] + v_world * dt_s)


def _tilt(R_world_body: np.ndarray) -> float:
    """The angle [rad] between the body's z axis and the world's up (the tilt, whatever the yaw)."""
    return float(np.arccos(np.clip(R_world_body[2, 2], -1.0, 1.0)))


IMU_EVERY = 5  # 200 Hz
IMU_PERIOD_NS = IMU_EVERY * TICK_NS
PHASE_OF_STATE = {"idle": "ground", "takeoff": "takeoff", "approach": "cruise", "align": "cruise", "hold": "hover",
                  "descend": "landing", "final": "landing", "touchdown": "ground", "done": "ground", "height": "hover",
                  "abort": "cruise", "failed": "hover", "search": "hover", "follow": "cruise", "flare": "landing",
                  "lost": "hover", "precland": "landing"}


@dataclass
class FlightResult:
    path: Path
    sim_s: float
    wall_s: float
    frame_sets: int
    touchdown: dict | None
    early_contact: bool
    final_state: str
    events: list[tuple[float, str, str]] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    setpoint_gaps_s: list[float] = field(default_factory=list)
    height_log: list[tuple[float, float]] = field(default_factory=list)
    interrupted: bool = False
    warnings: list[str] = field(default_factory=list)  # degradations the run saw (printed by the CLI)
    # the onboard camera's offset from the IMU at the end: (td, sigma, taken off [ms], shown)
    onboard_imu_offset_ms: tuple[float, float, float, bool] | None = None


def fly(scenario: Scenario, rig: Rig, seed: int, out: str | Path, *, fusion: str = "ekf", mission: str = "land",
        start: tuple[float, float, float] | None = None, height_steps: list[tuple[float, float]] | None = None,
        blind: list[tuple[str, float, float]] | None = None, kill_bridge_at: float | None = None,
        realtime: bool = False, duration: float | None = None, progress: bool = True,
        flavour: str = "px4", stop: threading.Event | None = None, believed: Rig | None = None,
        autopilot_params: dict[str, float] | None = None, vision_message: str = "odometry",
        servo: str = "pbvs", landing: str = "companion", servo_params: dict[str, float] | None = None,
        rig_errors: str = "white", frames: str = "jpeg") -> FlightResult:
    """Fly ``mission`` ("land" or "height") from the scenario's start pose (or ``start``). ``stop``
    ends the flight at the next tick with a whole log (metadata ``uavtrack.flight.interrupted``).
    ``rig`` is the world's (rendering, truth); ``believed`` (default ``rig``) the pipeline's: the
    same rig with a calibration error, say. ``autopilot_params``: the mock autopilot's parameters
    that differ from its defaults (e.g. ``{"MPC_XY_VEL_I_ACC": 0.0}``). Missions "follow" and
    "land_car" fly on the onboard camera's view of the car of the scenario's ``[car]`` (the rig's
    ``[target]`` on its roof) with ``servo`` "pbvs" or "ibvs" (uavtrack/core/target_servo.py);
    ``landing`` "autopilot" hands a land_car landing to the mock's precision landing on the
    LANDING_TARGET stream (sim/autopilot/precland.py) once over the board. ``servo_params``: pad
    landing controller settings that differ from :class:`ServoConfig`'s defaults (e.g.
    ``{"dob_bandwidth": 4.0}``). ``frames``: what the pipeline is fed, "jpeg" (default: each
    camera's JPEG, as the log stores it and a replay reads it; the external ones decoded by the
    tracker where it searches) or "raw" (the rendered image, without compression: a diagnostic)."""
    if frames not in ("jpeg", "raw"):
        raise UavtrackError(f"frames must be 'jpeg' or 'raw', not {frames!r}")
    out = Path(out)
    car: CarPath | None = None
    policy = FusionPolicy(rig_error_model=rig_errors)  # checked before the autopilot and the pipeline start
    if mission in TARGET_MISSIONS:
        if scenario.car is None:
            raise UavtrackError(f"--mission {mission}: scenario {scenario.name!r} has no [car] (try follow_car or land_on_car)")
        if rig.target is None:
            raise UavtrackError(f"--mission {mission}: rig {rig.name!r} has no [target] (the board on the car; rigs/README.md)")
        car = CarPath(scenario.car, rig.target.carrier[2])
        # following a car leaves the lab: the geofence of an outdoor flight (as a user sets it), and a
        # precision landing's descent (MPC_LAND_SPEED, to touchdown) gentle enough for a roof
        autopilot_params = {"GF_MAX_HOR_DIST": 1000.0, "GF_MAX_VER_DIST": 30.0, "MPC_LAND_SPEED": 0.3,
                            **(autopilot_params or {})}
    blind = list(blind or [])
    cam_names = [c.name for c in rig.cameras]
    for cam, _, _ in blind:
        if cam != "all" and cam not in cam_names:
            raise UavtrackError(f"--blind: camera {cam!r} is not in rig {rig.name!r} ({', '.join(cam_names)})")
    dur = duration if duration is not None else scenario.duration
    s0 = scenario.trajectory.sample(np.array([0.0]))
    p0 = np.array(start if start is not None else s0.p_world_body[0], float)
    yaw0 = float(rpy_from_R(s0.R_world_body[0])[2])
    rest = rig.vehicle.rest_height + float(rig.pad_position[2])
    world = build_world(rig, scenario, seed)
    if car is not None:
        assert rig.target is not None
        world.onboard.set_car(rig.target)
    imu = ImuModel(scenario.noise, np.random.default_rng([seed, 0x1A0]))
    # MAVLink over UDP on loopback: the autopilot on an ephemeral port, the bridge talking to it
    ap_tr = UdpTransport(("127.0.0.1", 0), [])
    ap = MockAutopilot(ap_tr, flavour=flavour, rng=np.random.default_rng([seed, 0xA9]), start_world=tuple(p0),
                       start_yaw=yaw0, rest_height=rest, params=autopilot_params)
    # the air, still or not: rotor drag and the ground effect act in a calm too (sim/wind.py)
    ap.wind = WindField(scenario.wind or WindSpec(), np.random.default_rng([seed, 0x3170]),
                        ground_z_m=float(rig.pad_position[2]))
    br_tr = UdpTransport(("127.0.0.1", 0), [ap_tr.address], learn_peers=False)
    tlog = out.with_suffix(".tlog")
    out.parent.mkdir(parents=True, exist_ok=True)
    clock_ns = [0]
    wall0 = time.perf_counter()
    now_s = (lambda: time.perf_counter() - wall0) if realtime else (lambda: clock_ns[0] * 1e-9)
    bridge = MavlinkBridge(br_tr, tlog=tlog, clock=now_s, vision_message=vision_message)
    ap.actuation_delay_s = scenario.latency.actuation_s
    # the controller knows the actuation latency (measured once, as a user would); the image's age it measures
    ctl: PbvsController | TargetServo
    if car is not None:
        ctl = TargetServo(rig.onboard.T_parent_cam, rig.vehicle.rest_height, "land" if mission == "land_car" else "follow",
                          TargetServoConfig(law=servo, latency_s=scenario.latency.actuation_s, landing=landing))
        tgt = rig.target
        if ap.quad is not None:
            ap.quad.surface = lambda p: car.surface(clock_ns[0] * 1e-9, p, tgt)  # type: ignore[union-attr,arg-type]

        def _roof(p: np.ndarray) -> float | None:  # the ground effect (and turbulence height) over the car
            hit = car.surface(clock_ns[0] * 1e-9, p, tgt)  # type: ignore[union-attr,arg-type]
            return float(hit[0]) if hit is not None else None

        ap.wind.surface = _roof
    else:
        ctl = PbvsController(rig.pad_position, rig.vehicle.rest_height, 0.0,
                             servo_config(latency_s=scenario.latency.actuation_s, **(servo_params or {})))
    pipe = Pipeline(believed or rig, fusion=fusion, target=car is not None, policy=policy)
    writer = McapLogWriter(out)
    rec = RecordingWriter(writer)
    run_log = RunLogWriter(writer)
    steps = list(height_steps or [(0.0, float(p0[2]) + 1.0)])
    run = CompanionRun(Companion(bridge, ctl), run_log, Mission(mission, steps if mission == "height" else []))
    if pipe.target_stage is not None:
        run.target_predict = pipe.target_stage.filter.predict
    mav_pending: deque = deque()  # traffic to log; the streaming thread may add to it (the writer is ours)
    bridge.ep.tap = lambda d, data, msgs: mav_pending.append((_t_ns(), d, data, msgs))

    def _t_ns() -> int:
        return int(now_s() * 1e9) if realtime else clock_ns[0]

    cams = [*rig.cameras, rig.onboard]
    period_ns = [int(round(1e9 / c.rate_hz)) for c in cams]
    offset_ns = [int(round(c.time_offset_s * 1e9)) for c in cams]
    next_frame = [o for o in offset_ns]
    frame_k = [0] * len(cams)
    ap_events_seen = 0
    res = FlightResult(out, 0.0, 0.0, 0, None, False, "idle")
    prev_on_ground = ap.state.on_ground
    airborne_once = not prev_on_ground
    last_v = np.zeros(3)
    imu_prev: tuple[int, np.ndarray, np.ndarray] | None = None  # the last IMU sample's time [ns], velocity, attitude
    imu_delay_ns = int(round(scenario.latency.imu_s * 1e9))
    last_tilt = 0.0
    tilt_final_max = 0.0  # the largest tilt [rad] over the final descent and the contact (tip-over check)
    if realtime:  # the autopilot in its own process, as a SITL is: it does not compete for our GIL
        ap = ProcessAutopilot(ap)  # type: ignore[assignment]
        bridge.start_stream(0.036)  # a frame period (33 ms) plus a little: repeats only after a late frame
    try:
        rec.header(rig, scenario.text, {"kind": "flight", "version": __version__, "rig": rig.name,
                                        "scenario": scenario.name, "seed": str(seed), "mission": mission,
                                        "servo": servo if car is not None else "", "landing": landing if car is not None else "",
                                        "fusion": fusion, "rig_errors": rig_errors, "realtime": str(realtime), "duration_s": repr(dur),
                                        "pad": ",".join(map(str, rig.pad_position))})
        arrivals: list = []  # (due_ns, k, camera, stamp_ns, image): frames on their way to the pipeline
        arrival_k = itertools.count()

        def deliver(cam_name: str, stamp_ns: int, feed: np.ndarray | JpegImage | None, t_cap: float) -> None:
            """The pipeline gets a frame (now), and the companion acts on its output."""
            o = pipe.on_image(cam_name, stamp_ns, feed)
            if o.rig is not None and kill_bridge_at is not None and t_s >= kill_bridge_at:
                run.kill_link(t_ns)
            cmd = run.step(o, now_s(), airborne=not st.on_ground)
            if cmd is not None and realtime:
                res.latency_ms.append((time.perf_counter() - t_cap) * 1e3)
            if o.rig is not None:
                res.height_log.append((t_s, float(st.p_world[2])))

        n_ticks = int(round(dur * 1e9 / TICK_NS))
        bar = tqdm(total=n_ticks // (1_000_000_000 // TICK_NS), unit="sim s", disable=not progress,
                   desc=f"fly {scenario.name}", leave=False)
        done_at: int | None = None
        k = 0
        last_t = -1
        next_imu = 0
        next_tf = 0
        while True:
            if stop is not None and stop.is_set():
                res.interrupted = True
                break
            if realtime:  # the autopilot process owns the dynamics; stamp with the state's own time
                t_ap, st = ap.snapshot
                t_ns = int(round((t_ap - ap.t0) * 1e9))
                if t_ns <= last_t:
                    time.sleep(0.0003)
                    continue
            else:
                t_ns = k * TICK_NS
                clock_ns[0] = t_ns
                if k > 0:
                    ap.step(TICK_NS * 1e-9)
                st = ap.state
            if t_ns > n_ticks * TICK_NS:
                break
            last_t = t_ns
            T_true = make_T(st.R_world_body(), st.p_world)
            t_s = t_ns * 1e-9
            if t_ns >= next_tf:
                next_tf += 1_000_000_000
                bar.update(1)
                rec.static_tf(rig, t_ns)
            # IMU and truth at 200 Hz from every dynamics step (the autopilot may run in its own process)
            for t_h, st_h in ap.drain_history():
                th_ns = int(round((t_h - ap.t0) * 1e9))
                if th_ns < next_imu:
                    continue
                next_imu = th_ns - th_ns % IMU_PERIOD_NS + IMU_PERIOD_NS
                T_h = make_T(st_h.R_world_body(), st_h.p_world)
                if imu_prev is None:
                    ts = TruthSample(np.array([th_ns * 1e-9]), st_h.p_world[None], st_h.v_world[None],
                                     st_h.a_motion_world()[None], T_h[None, :3, :3], st_h.w_body()[None])
                    t_imu = th_ns + imu_delay_ns
                else:  # the interval's mean motion, a contact's impulse included, stamped at its middle
                    ts = interval_sample(imu_prev[0] * 1e-9, imu_prev[1], imu_prev[2], th_ns * 1e-9, st_h.v_world,
                                         T_h[:3, :3])
                    t_imu = (imu_prev[0] + th_ns) // 2 + imu_delay_ns  # [latency] imu_s: a filter's delay
                imu_prev = (th_ns, st_h.v_world.copy(), T_h[:3, :3].copy())
                gyro, accel = imu.measure(ts, IMU_PERIOD_NS * 1e-9)
                rec.imu(t_imu, gyro[0], accel[0])
                pipe.on_imu(t_imu, gyro[0], accel[0])
                rec.truth_pose(th_ns, T_h)
                if car is not None:
                    rec.truth_target(th_ns, car.T_world_pad(th_ns * 1e-9))
                wind = getattr(ap, "wind", None)
                rec.truth_state(th_ns, st_h.v_world, st_h.a_motion_world(), st_h.w_body(), PHASE_OF_STATE.get(ctl.state, ""),
                                wind.last_air if wind is not None and scenario.wind is not None else None)
            # ground contact bookkeeping (truth)
            if st.on_ground and not prev_on_ground and airborne_once:
                td = {"t_s": t_s, "xy_error_m": float(np.hypot(*(st.p_world[:2] - rig.pad_position[:2]))),
                      "vz_m_s": float(last_v[2]), "state": ctl.state,
                      "tilt_deg": float(np.degrees(last_tilt)),  # the last airborne tick's (the ground levels it)
                      "tilt_final_max_deg": float(np.degrees(tilt_final_max))}
                if car is not None:  # on the car: the error from the board's centre, the speeds relative to the roof
                    assert rig.target is not None
                    Tp = car.T_world_pad(t_s)
                    d = Tp[:3, :3].T @ (st.p_world - Tp[:3, 3])
                    _, _, v_car, _ = car.state(t_s)
                    hit = car.surface(t_s, st.p_world, rig.target)
                    td.update(xy_error_m=float(np.hypot(d[0], d[1])), vz_m_s=float(last_v[2] - v_car[2]),
                              v_xy_rel_m_s=float(np.hypot(*(last_v[:2] - v_car[:2]))),
                              surface=hit[2] if hit is not None else "ground",
                              on_board=bool(hit is not None and hit[2] == "roof" and
                                            max(abs(d[0]), abs(d[1])) <= rig.target.size / 2))
                if ctl.state not in ("final", "touchdown", "done", "flare", "precland"):
                    res.early_contact = True
                if res.touchdown is None or ctl.state in ("final", "touchdown", "precland"):
                    res.touchdown = td
            if not st.on_ground:
                airborne_once = True
                last_tilt = _tilt(st.R_world_body())
                if ctl.state in ("final", "flare", "precland", "touchdown"):
                    tilt_final_max = max(tilt_final_max, last_tilt)
            prev_on_ground, last_v = st.on_ground, st.v_world.copy()
            while arrivals and arrivals[0][0] <= t_ns + TICK_NS // 2:  # delayed frames now due
                _, _, name_a, stamp_a, feed_a = heapq.heappop(arrivals)
                deliver(name_a, stamp_a, feed_a, time.perf_counter())
            # cameras due at this tick
            for ci, cam in enumerate(cams):
                if next_frame[ci] > t_ns + TICK_NS // 2:
                    continue
                next_frame[ci] += period_ns[ci]
                frame_k[ci] += 1
                onboard = ci == len(rig.cameras)
                rng = np.random.default_rng([seed, ci, frame_k[ci]])
                # the camera's clock keys (rigs/README.md, as sim/record.py's camera_clock): exposure
                # jitter (in the stamp), a constant stamp error and stamp noise (not), drops, and for
                # an external camera a rolling shutter; the pose off the tick from the vehicle's
                # velocities (a few ms: their change is negligible)
                clk = np.random.default_rng([seed, 0xC10C, ci, frame_k[ci]])
                if cam.drop_rate and clk.random() < cam.drop_rate:
                    continue
                jit = clk.uniform(-cam.time_jitter_s, cam.time_jitter_s) if cam.time_jitter_s else 0.0
                err = cam.stamp_error_s + (clk.normal(0.0, cam.stamp_noise_s) if cam.stamp_noise_s else 0.0)
                stamp_ns = max(t_ns + int(round((jit + err) * 1e9)), 0)
                w_world = T_true[:3, :3] @ st.w_body()
                subs = ((np.arange(SUB_EXPOSURES_CAMERA) + 0.5) / SUB_EXPOSURES_CAMERA - 0.5) * cam.exposure_s \
                    if cam.motion_blur else np.zeros(1)  # motion blur: sub-exposures over exposure_s
                poses: list = [_moved(T_true, st.v_world, w_world, jit + d) for d in subs]
                if not onboard and cam.readout_s > 0:
                    line = cam.line_delay_s
                    poses = [lambda v, T0=T_true, vw=st.v_world.copy(), ww=w_world, j=jit + d:
                             np.array([_moved(T0, vw, ww, j + vi * line) for vi in np.atleast_1d(v)]) for d in subs]
                if onboard:
                    pads = [car.T_world_pad(t_s + jit + d) for d in subs] if car is not None else None
                    img = world.onboard.render(poses, scenario.gain(t_s), rng, scenario.noise.pixel_scale, pads)
                    mt = None
                else:
                    blinded = scenario.blinded(cam.name, t_s) or any(
                        c in ("all", cam.name) and a <= t_s <= b for c, a, b in blind)
                    img, mt = world.external[ci].render(poses, scenario.gain(t_s), blinded, rng,
                                                        scenario.noise.pixel_scale)
                # the camera's JPEG, as a recording stores it and a replay reads it
                jpeg = encode_jpeg(img, cam.jpeg_quality, cam.jpeg_sampling, cam.jpeg_restart)
                if frames == "raw":  # the rendered image itself (no compression: a diagnostic)
                    feed = img if not onboard or img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                elif onboard:
                    feed = decode_jpeg(jpeg, grey=True)
                else:  # decoded by the tracker where it searches, as the replay's rig worker does
                    feed = JpegImage(jpeg)
                t_cap = time.perf_counter()  # the frame exists from here on
                lat = scenario.latency
                if realtime:
                    deliver(cam.name, stamp_ns, feed, t_cap)
                elif lat.image_s <= 0:  # no later than the IMU sample whose interval holds its exposure
                    due = -(-(t_ns + IMU_PERIOD_NS // 2) // IMU_PERIOD_NS) * IMU_PERIOD_NS  # 2.5-7.5 ms on
                    heapq.heappush(arrivals, (due, next(arrival_k), cam.name, stamp_ns, feed))
                else:  # exposure -> estimate: the pipeline gets the frame this much later (lockstep)
                    d = lat.image_s + (clk.uniform(-lat.image_jitter_s, lat.image_jitter_s) if lat.image_jitter_s else 0.0)
                    heapq.heappush(arrivals, (t_ns + int(round(d * 1e9)), next(arrival_k), cam.name, stamp_ns, feed))
                rec.image(cam.name, stamp_ns, jpeg)
                if frame_k[ci] % int(round(cam.rate_hz)) == 1:
                    rec.calibration(cam.name, stamp_ns, cam.model)
                if mt is not None:
                    rec.marker_truth(cam.name, stamp_ns, [(m.name, round(x.visible_fraction, 4), x.in_frame)
                                                      for m, x in zip(rig.vehicle.markers, mt)])
                if not onboard and ci == 0:
                    rec.body_tf(t_ns, T_true)
            while mav_pending:
                run_log.mavlink(*mav_pending.popleft())
            for e in ap.events[ap_events_seen:]:
                res.events.append((e.t - ap.t0, "autopilot", e.text))
                run_log.event(t_ns, "autopilot:" + e.kind, e.text)
            ap_events_seen = len(ap.events)
            if mission in ("land", "land_car") and ctl.state == "done" and done_at is None:
                done_at = t_ns
            if done_at is not None and t_ns - done_at > 1_000_000_000:
                break
            k += 1
        bar.close()
        while mav_pending:
            run_log.mavlink(*mav_pending.popleft())
        res.frame_sets = run.frame_sets
        res.events = sorted(res.events + [(t_ev * 1e-9, kind, text) for t_ev, kind, text in run.events],
                            key=lambda e: e[0])
        sent = np.array(bridge.setpoint_sent_at)
        res.setpoint_gaps_s = np.diff(sent[sent >= START_AT_NS * 1e-9]).tolist() if len(sent) > 2 else []
        res.sim_s = t_ns * 1e-9
        res.final_state = ctl.state
        res.warnings = _degradations(pipe)
        res.onboard_imu_offset_ms = onboard_imu_offset_ms(pipe)
        writer.metadata(META_FLIGHT, {"touchdown": repr(res.touchdown), "final_state": ctl.state,
                                      "interrupted": str(res.interrupted),
                                            "early_contact": str(res.early_contact)})
        writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        bridge.close()
        ap.close()
    res.wall_s = time.perf_counter() - wall0
    return res


def _degradations(pipe: Pipeline) -> list[str]:
    """What the target stage and the odometry lost in this run, in words (none: nothing lost)."""
    out = []
    ts = pipe.target_stage
    if ts is not None:
        c = ts.summary
        if c["frames"] and c["detected"] < c["frames"]:
            out.append(f"target: detected in {c['detected']}/{c['frames']} onboard frames")
        if c["rejected"] or c["jumps_followed"]:
            out.append(f"target: {c['rejected']} detections gated out, {c['jumps_followed']} jumps of the vehicle's "
                       f"estimate followed")
    fc = pipe.fusion.counts if pipe.fusion is not None else {}
    gate = rig_gate_warning(dict(fc), pipe.fusion is not None and pipe.fusion.policy.rig_error_model == "markov")
    if gate:
        out.append(gate)
    ob = onboard_offset_warning(*onboard_imu_offset_ms(pipe))
    if ob:
        out.append(ob)
    if fc.get("odom_inflated_updates"):
        out.append(f"fusion: {fc['odom_inflated_updates']} odometry motions fused with an inflated covariance after "
                   f"the gate refused them ({fc.get('odom_gated', 0)} gated): the odometry and the IMU disagreed")
    odo = pipe.odometry_stage.odometry.counts if pipe.odometry_stage is not None else {}
    if odo.get("target_fills_view"):
        out.append(f"odometry: stopped for {odo['target_fills_view']} frames while the car filled the view "
                   "(the vehicle's estimate was IMU only then)")
    return out


# -- CLI -------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fly", help="closed loop: simulator -> pipeline -> PBVS -> MAVLink -> mock autopilot")
    p.add_argument("--scenario", default="landing",
                   help=f"start pose, events and noise from this scenario ({', '.join(builtin_names())} or a .toml)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rig", default=str(DEFAULT_RIG))
    p.add_argument("--out", default="runs/fly.mcap")
    p.add_argument("--fusion", choices=("ekf", "graph"), default="ekf")
    p.add_argument("--rig-errors", choices=("white", "markov"), default="white",
                   help="the fusion's model of the rig's correlated errors (as uavtrack replay's)")
    p.add_argument("--frames", choices=("jpeg", "raw"), default="jpeg",
                   help="what the pipeline is fed: each camera's JPEG (default, as the log stores it) or the "
                        "rendered image (no compression; a diagnostic)")
    p.add_argument("--mission", choices=("land", "height", *TARGET_MISSIONS), default="land",
                   help="land on the pad, hold heights, follow the scenario's car, or land on it")
    p.add_argument("--servo", choices=LAWS, default="pbvs",
                   help="follow / land_car: position-based or image-based visual servoing")
    p.add_argument("--landing", choices=LANDINGS, default="companion",
                   help="land_car: descend by the companion's servo, or hand over to the autopilot's precision "
                        "landing on LANDING_TARGET (PX4's PLD_* behaviour)")
    p.add_argument("--start", default=None, help="start position X,Y,Z in the world [m] (default: the scenario's)")
    p.add_argument("--height", action="append", default=None, metavar="T:Z",
                   help="height mission: at T s command height Z m (repeatable; default 1 m above the start)")
    p.add_argument("--blind", action="append", default=None, metavar="CAM:T0:T1",
                   help="blind an external camera (or 'all') from T0 to T1 s (repeatable)")
    p.add_argument("--kill-bridge-at", type=float, default=None, help="stop the companion's MAVLink at T s")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock (the autopilot in its own process)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--vision-message", choices=("odometry", "vision_position_estimate"), default="odometry",
                   help="how the pose goes to the autopilot (ODOMETRY: pose + velocity, PX4's preference)")
    p.set_defaults(func=run_fly)


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != n or not all(np.isfinite(v)):
        raise UavtrackError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return v


def run_fly(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, duration=args.duration)
    rig = load_rig(args.rig)
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise UavtrackError(f"{out}: output must end in .mcap")
    start = tuple(_floats(args.start, 3, "--start")) if args.start else None
    blind = []
    for b in args.blind or []:
        parts = b.split(":")
        if len(parts) != 3:
            raise UavtrackError(f"--blind: expected CAM:T0:T1, got {b!r}")
        t0, t1 = _floats(f"{parts[1]},{parts[2]}", 2, "--blind")
        blind.append((parts[0], t0, t1))
    steps = None
    if args.height:
        steps = []
        for h in args.height:
            t, z = _floats(h.replace(":", ","), 2, "--height")
            steps.append((t, z))
    with StopSignals() as sig:
        r = fly(scenario, rig, args.seed, out, fusion=args.fusion, mission=args.mission, start=start,
                height_steps=steps, blind=blind, kill_bridge_at=args.kill_bridge_at, realtime=args.realtime,
                flavour=args.flavour, stop=sig.event, vision_message=args.vision_message, servo=args.servo,
                landing=args.landing, rig_errors=args.rig_errors, frames=args.frames)
    print(f"wrote {r.path} and {r.path.with_suffix('.tlog')}{' (interrupted, the log is whole)' if r.interrupted else ''}: "
          f"{r.sim_s:.1f} s simulated in {r.wall_s:.1f} s, "
          f"{r.frame_sets} frame sets, final state {r.final_state}")
    if r.touchdown:
        td = r.touchdown
        print(f"touchdown at {td['t_s']:.2f} s: {td['xy_error_m'] * 100:.2f} cm from the pad centre, "
              + (f"on the {td['surface']}{'' if td.get('on_board') else ' (off the board!)'}, "
                 f"{td['v_xy_rel_m_s']:.2f} m/s across the roof, " if "surface" in td else "") +
              f"vertical speed {abs(td['vz_m_s']):.2f} m/s, tilt {td['tilt_deg']:.1f} deg "
              f"(at most {td['tilt_final_max_deg']:.1f} over the final descent)" + (" (ground contact before the final descent!)"
                                                                  if r.early_contact else ""))
    if r.latency_ms:
        lat = np.array(r.latency_ms)
        print(f"latency image -> setpoint: p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms; "
              f"setpoint rate min {1 / max(r.setpoint_gaps_s):.1f} Hz")
    for w in r.warnings:
        print(f"warning: {w}")
    for t, kind, text in r.events:
        if kind != "controller" or "hold" in text:
            print(f"  {t:7.2f} s  {kind}: {text}")
    return sig.exit_code
