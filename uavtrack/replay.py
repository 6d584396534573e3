"""The replay daemon: a recorded log through the full pipeline (rig, odometry, fusion, PBVS, MAVLink).

``replay(in, out)`` is the API function; ``watch(dir, out_dir)`` the daemon loop. A log is
validated first (MCAP magic, embedded rig, cameras present); a truncated log is read up to the
damage (every complete message), and what was missing is reported. The output (written to
``OUT.part`` and renamed when finished, so a finished name is always a whole file) holds what the
report needs from the input (truth, calibration, transforms, attachments, metadata), the images
and the IMU (so the output opens on its own in Foxglove), plus the run topics (``uavtrack.logformat.runlog``); the bridge's MAVLink traffic also goes to ``OUT.tlog``.

PBVS runs on the fused estimate in open loop (the recorded vehicle does not obey it): its commands
are what the controller would have sent, and they go to ``mavlink`` (an autopilot endpoint) when
given, otherwise to an in-memory sink. A stop request (SIGINT/SIGTERM in the CLI) ends the run at
the next message and finishes the output with everything processed so far.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Generator

import numpy as np

from uavtrack import __version__
from uavtrack.adapters.mavlink import Transport, UdpTransport, memory_pair, parse_endpoint, resolve_endpoint
from uavtrack.adapters.mcaplog import LogMessage, McapLogWriter, ReadReport, is_complete, read_metadata
from uavtrack.adapters.jpeg import decoded_jpeg
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.bridge import MavlinkBridge
from uavtrack.companion import Companion
from uavtrack.core.servo import PbvsController
from uavtrack.core.target_servo import LANDINGS, LAWS, TargetServo, TargetServoConfig
from uavtrack.errors import LogError, UavtrackError
from uavtrack.framesets import ClockReport, FrameSet, FrameSetGrouper, grouper_for
from uavtrack.fusion import FusionPolicy, rig_gate_warning
from uavtrack.logformat import (RunLogWriter, image_from_message, imu_from_message, in_stamp_order, is_imu,
                                is_truth_or_static)
from uavtrack.logformat import topics as tp
from uavtrack.logformat.source import LogSource, open_log
from uavtrack.pipeline import Pipeline, PipelineOutput
from uavtrack.rig import Rig
from uavtrack.run import MISSIONS, TARGET_MISSIONS, CompanionRun, Mission
from uavtrack.workers import OdometryResult, RigResult, TrackingWorkers


SYNCHRONISED_MS = 1.0  # cameras whose frames' phases all lie within this are exposed together


@dataclass
class ReplayOptions:
    fusion: str = "ekf"
    rig_errors: str = "white"  # FusionPolicy.rig_error_model ("markov": both back ends)
    rate: float | None = None  # None: as fast as possible; 1.0: the recorded rate
    mavlink: str | None = None  # "udpout:HOST:PORT" or None (in-memory sink)
    vision_message: str = "odometry"  # or "vision_position_estimate" (uavtrack.bridge.VISION_MESSAGES)
    # what the controller flies: land, height, or a car mission (follow, land_car: the target stage
    # tracks the rig's [target] board, and its carrier is masked out of the odometry); None: the
    # log's own (a flight's metadata), else land
    mission: str | None = None
    servo: str | None = None  # a car mission's law (pbvs, ibvs); None: the log's own, else pbvs
    # the rig file (None: the log's own); its cameras without calibration come from the log
    rig: str | None = None
    camera_topics: dict[str, str] | None = None  # ROS 2 bags: camera name -> image topic
    truth_topic: str | None = None  # ROS 2 bags: a geometry_msgs/PoseStamped topic holding the truth
    progress: bool = True
    workers: bool = True  # rig tracking and odometry in worker processes (uavtrack.workers)
    # refine the cameras' extrinsics from the tracked vehicle while tracking; the refined rig is
    # written next to the output (refined_rig_path)
    refine_extrinsics: bool = False


@dataclass
class ReplayResult:
    out: Path
    frame_sets: int = 0
    log_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False
    read: ReadReport = field(default_factory=ReadReport)
    missing: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    clocks: dict = field(default_factory=dict)  # see _clock_summary
    extrinsics: dict | None = None  # the last extrinsic update of --refine-extrinsics (RigTracker)
    refined_rig: Path | None = None  # where the refined rig was written
    rig_errors: str = "white"  # the fusion's rig error model (ReplayOptions.rig_errors)
    mission: str = "land"  # the mission flown (ReplayOptions.mission, or the log's)

    def warnings(self) -> list[str]:
        """What the run's clocks and inputs suggest is wrong, one line each, with the likely cause."""
        c, out = self.clocks, []
        if c.get("multi_view_pct", 100.0) < 50.0 and self.frame_sets:
            seen = c.get("offsets_seen_ms", {})
            offs = ", ".join(f"{k} {v:.1f} ms" for k, v in seen.items())
            if seen and max(seen.values()) - min(seen.values()) < SYNCHRONISED_MS:
                # the frames are exposed together: it is the view, not the clocks (a car mission
                # leaving the rig's volume, cameras blocked)
                out.append(f"only {c['multi_view_pct']:.0f} % of the frame sets gave a rig pose from two or more "
                           f"cameras, though the cameras' frames are synchronised (offsets seen: {offs}): the "
                           f"vehicle out of the cameras' common view, or the markers hidden, for most of the run?")
            else:
                out.append(f"only {c['multi_view_pct']:.0f} % of the rig poses come from two or more cameras: cameras "
                           f"not synchronised? offsets seen: {offs} (set each camera's time_offset_s in the rig file)")
        und = c.get("undeclared_offsets_ms", {})
        if und:
            offs = ", ".join(f"{k} {v:.1f} ms" for k, v in c.get("offsets_seen_ms", {}).items())
            out.append(f"cameras not synchronised as the rig file says? offsets seen: {offs}; beyond the declared "
                       f"ones: {', '.join(f'{k} {v:+.1f} ms' for k, v in und.items())} (the frame sets were grouped "
                       f"by the phases seen; set each camera's time_offset_s in the rig file)")
        rates = c.get("rates_hz", {})
        if len(set(rates.values())) > 1 and 50.0 <= c.get("multi_view_pct", 100.0) < 90.0 and self.frame_sets:
            out.append(f"cameras at different frame rates ({', '.join(f'{k} {v:g} Hz' for k, v in rates.items())}) "
                       f"and only {c['multi_view_pct']:.0f} % of the rig poses from two or more cameras: the "
                       f"slower cameras' last frames could not be moved to the faster ones' times often enough "
                       f"(the tracker lost, or frames older than a period: dropped frames?)")
        ob = onboard_offset_warning(*c["onboard_imu_offset_ms"]) if "onboard_imu_offset_ms" in c else None
        if ob:
            out.append(ob)
        for cam in c.get("never_shared", []):
            out.append(f"camera {cam}: its frames never overlap another camera's in time")
        if c.get("imu_dropped", 0):
            out.append(f"{c['imu_dropped']} IMU samples dropped ({c['imu_malformed']} malformed, "
                       f"{c['imu_out_of_order']} out of order or non-finite)")
        fc = self.counts.get("fusion", {})
        gate = rig_gate_warning(fc, self.rig_errors == "markov")
        if gate:
            out.append(gate)
        if fc.get("odom_inflated_updates"):
            out.append(f"the fusion took {fc['odom_inflated_updates']} odometry motions with an inflated covariance "
                       f"after its gate refused them ({fc.get('odom_gated', 0)} gated): the odometry and the IMU "
                       f"disagreed (a moving object in the onboard view, or a wrong odometry scale?)")
        if fc.get("graph_marginal_collapsed"):
            out.append(f"the factor graph's pose marginal collapsed {fc['graph_marginal_collapsed']} times (a "
                       f"near-singular covariance from iSAM2, e.g. the rig back after an outage): the previous "
                       f"pose's covariance was carried there, the estimate kept")
        restarts = self.counts.get("odometry", {}).get("chain_restarts", 0)
        if restarts:
            od = self.counts.get("odometry", {})
            out.append(f"the odometry lost its tracks and restarted its chain {restarts} times ({od.get('reanchored', 0)} "
                       f"re-anchored on the reference pose; {od.get('lost_frames', 0)} frames without a position while "
                       f"it had none)")
        for cam, (e, sd) in c.get("stamp_errors_ms", {}).items():
            # its sigma is optimistic in the first seconds (the estimate's early bias reaches ~1 ms
            # on a steady flight): only errors well above both are named
            if abs(e) > max(5.0 * sd, 2.0):
                out.append(f"camera {cam}: its stamps are {abs(e):.2f} +- {sd:.2f} ms {'late' if e > 0 else 'early'} "
                           f"against the other cameras' (estimated from the images: declare it in its "
                           f"time_offset_s, or let the rig's stamp_errors = \"correct\" take it off)")
        for cam, x in c.get("centroid_noise_x", {}).items():
            if x > 2.0:
                out.append(f"camera {cam}: its marker centroids scatter {x:.1f}x what the detector's noise model "
                           f"(noise_sigma) predicts (from its reprojection residuals; the rig's covariances use "
                           f"the measured noise): compression, blur, highlights or calibration")
        tau = c.get("rig_error_corr_frames", 1.0)
        if tau > 10.0:
            out.append(f"the rig's errors are correlated over {tau:.0f} frames (its residuals): successive rig poses "
                       f"are far from independent measurements")
        bad_in = self.counts.get("input_undecodable", 0) + self.counts.get("input_malformed", 0)
        if bad_in:
            out.append(f"{bad_in} input messages could not be used ({self.counts.get('input_undecodable', 0)} "
                       f"undecodable, {self.counts.get('input_malformed', 0)} malformed): skipped; images among "
                       f"them are counted as corrupt frames")
        if c.get("stamps_backwards", 0):
            out.append(f"{c['stamps_backwards']} messages whose stamps go backwards (skipped)")
        if c.get("stamps_jumped", 0) or c.get("clock_jumps", 0):
            out.append(f"{c.get('stamps_jumped', 0)} messages whose stamps jump more than a second ahead (skipped); "
                       f"{c.get('clock_jumps', 0)} clock jumps taken as a topic's new clock")
        return out

    def target_line(self) -> str | None:
        """A car mission's target stage in one line (None without one)."""
        c = self.counts.get("target")
        if not c:
            return None
        od = self.counts.get("odometry", {})
        return (f"target: detected in {c['detected']}/{c['frames']} onboard frames, {c['rejected']} gated out, "
                f"{c['jumps_followed']} jumps of the vehicle's estimate followed; odometry stopped for "
                f"{od.get('target_fills_view', 0)} frames while the carrier filled the view")

    def clock_line(self) -> str:
        """The clocks in one line: the estimated offsets (camera-IMU, each camera's stamp error
        against the others'), IMU samples dropped, stamps skipped."""
        c = self.clocks
        td, sd = c.get("camera_imu_offset_ms", (0.0, float("nan")))
        errs = ", ".join(f"{k} {e:+.2f}+-{s:.2f}" for k, (e, s) in c.get("stamp_errors_ms", {}).items())
        carried = (f"; slower cameras' last frames carried into {c.get('carried_pct', 0.0):.1f} % of the sets"
                   if len(set(c.get("rates_hz", {}).values())) > 1 else "")
        ob = c.get("onboard_imu_offset_ms", (0.0, float("nan"), 0.0, False))
        ob_use = "taken off" if ob[2] else "shown, not taken off" if ob[3] else "not shown"
        if not c.get("onboard_imu_offset_updates", 1):
            ob_use = "no odometry motion off the rig's attitude to read it from"
        return (f"clocks: camera-IMU offset {td:+.2f}+-{sd:.2f} ms; onboard camera-IMU offset "
                f"{ob[0]:+.2f}+-{ob[1]:.2f} ms ({ob_use}); camera stamp errors (ms) {errs or 'none'}; "
                f"IMU samples dropped {c.get('imu_dropped', 0)}; stamps backwards {c.get('stamps_backwards', 0)}, "
                f"jumped {c.get('stamps_jumped', 0)}{carried}")

    def extrinsics_line(self) -> str:
        """The refined extrinsics in one line: each camera's correction [mm, deg] with its sigma,
        and where the rig was written."""
        e = self.extrinsics
        if not e or self.refined_rig is None:
            return "extrinsics: not refined (too few frames with two or more cameras); no rig written"
        parts = []
        for name, v in e.items():
            if name == "frames":
                continue
            x, sd = np.asarray(v["correction"]), np.asarray(v["sigma"])
            parts.append(f"{name} {np.linalg.norm(x[3:]) * 1e3:.2f} mm +-{np.linalg.norm(sd[3:]) * 1e3:.2f}, "
                         f"{np.degrees(np.linalg.norm(x[:3])):.3f} deg +-{np.degrees(np.linalg.norm(sd[:3])):.3f}"
                         + ("" if v.get("used", True) else " (not significant: not used)"))
        return f"extrinsics refined over {e['frames']} frames: {'; '.join(parts)}; wrote {self.refined_rig}"

    @property
    def speed(self) -> float:
        return self.log_s / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def partial(self) -> bool:
        """The input was damaged or truncated: the output holds what could be read."""
        return not self.read.complete

    @property
    def state(self) -> str:
        parts = ["interrupted, partial output is valid" if self.interrupted else "done"]
        if self.partial:
            parts.append(f"input damaged: partial, {self.read.lost_s:.1f} s of log lost" if self.read.lost_ns
                         else "input truncated: partial")
        return "; ".join(parts)

    def damage_text(self) -> str:
        """One line on what the input's damage cost."""
        lost = ", ".join(f"{a * 1e-9:.2f}-{b * 1e-9:.2f} s" for a, b in self.read.lost_ns[:8])
        more = f" (+{len(self.read.lost_ns) - 8} more)" if len(self.read.lost_ns) > 8 else ""
        return (f"damaged or truncated ({self.read.problem}); read on past it, {self.read.messages} messages "
                f"recovered" + (f"; lost log time {lost}{more}" if lost else ""))


def replay(in_path: str | Path | LogSource, out_path: str | Path, opts: ReplayOptions | None = None,
           stop: threading.Event | None = None, on_progress: Callable[[float], None] | None = None) -> ReplayResult:
    """Run the pipeline over ``in_path`` (a log, or one opened with :func:`open_log`) and write
    ``out_path``. ``stop`` ends it early (cleanly)."""
    o = opts or ReplayOptions()
    src_given = in_path if isinstance(in_path, LogSource) else None
    inp, out = (src_given.path if src_given is not None else Path(in_path)), Path(out_path)
    if inp.resolve() == out.resolve():
        raise UavtrackError(f"{out}: output would overwrite the input")
    # the workers start first: their imports overlap the checks and set-up here
    workers = TrackingWorkers() if o.workers else None
    transport: Transport | None = None
    sink: Transport | None = None
    try:
        src = src_given or open_log(inp, o.rig, o.camera_topics, o.truth_topic)
        rig, meta, missing = src.rig, src.meta, src.missing
        mission, law, landing = replay_mission(o, meta, rig)
        target = mission in TARGET_MISSIONS
        pipe = Pipeline(rig, fusion=o.fusion, stages_here=workers is None, refine_extrinsics=o.refine_extrinsics,
                        policy=FusionPolicy(rig_error_model=o.rig_errors), target=target)
        if o.mavlink:
            try:
                host, port = resolve_endpoint(*parse_endpoint(o.mavlink))  # once, at start: a bad name fails here
                transport = UdpTransport(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0),
                                         [(host, port)], learn_peers=False)
            except (ValueError, OSError) as e:
                raise UavtrackError(f"--mavlink: {e}") from None
        else:
            transport, sink = memory_pair(maxlen=1024)  # nobody reads the sink: bounded
        writer = McapLogWriter(out)
    except BaseException:
        for c in (workers, transport, sink):
            if c is not None:
                c.close()
        raise
    bridge: MavlinkBridge | None = None
    try:  # set-up: a signal here (the workers still importing) must not leave the .part behind
        res = ReplayResult(out, missing=missing, rig_errors=o.rig_errors, mission=mission)
        if workers is not None:  # the grids are computed here while the workers import
            workers.configure(rig.text, vertical=pipe.odometry_vertical, has_fusion=pipe.fusion is not None,
                              grids=[c.model.normalized_grid() for c in rig.cameras],
                              onboard_grid=rig.onboard.model.normalized_grid(),
                              refine_extrinsics=o.refine_extrinsics, target=target)
        wall0 = time.perf_counter()
        t_log0: int | None = None
        clock = [0.0]
        bridge = MavlinkBridge(transport, tlog=out.with_suffix(".tlog"), clock=lambda: clock[0],
                               vision_message=opts.vision_message)
        run_log = RunLogWriter(writer)
        ctl: PbvsController | TargetServo
        if target:
            ctl = TargetServo(rig.onboard.T_parent_cam, rig.vehicle.rest_height,
                              "land" if mission == "land_car" else "follow", TargetServoConfig(law=law, landing=landing))
        else:
            ctl = PbvsController(rig.pad_position, rig.vehicle.rest_height)
        run = CompanionRun(Companion(bridge, ctl), run_log, Mission(mission))
        if pipe.target_stage is not None:
            run.target_predict = pipe.target_stage.filter.predict
        t_now = [0]
        bridge.ep.tap = lambda d, data, msgs: run_log.mavlink(t_now[0], d, data, msgs)
        decode_ms: dict[str, float] = {}  # per camera, since the last frame set
        stamp_counts: dict[str, int] = {}  # the reader's: messages out of stamp order, stamps far from log time
        clocks = ClockReport(int(round(1e9 / max(c.rate_hz for c in rig.cameras))))  # the reader's too
        deferred: dict[str, float] = {}  # stage times of outputs without a frame set: logged with the next one

        def handle(out_: PipelineOutput) -> None:
            """One pipeline output to the run; its timing with the decode times of the images read since."""
            if out_.rig is None:
                deferred.update(out_.timing)
                run.step(out_, clock[0])
                return
            run.step(out_, clock[0], timing={**deferred, "decode_ms": float(sum(decode_ms.values()))})
            deferred.clear()
            decode_ms.clear()
            if on_progress is not None:
                on_progress(res.log_s)

        def count(key: str, n: int = 1) -> None:
            res.counts[key] = res.counts.get(key, 0) + n
    except BaseException:
        writer.abort()
        for c in (workers, transport, sink, bridge):
            if c is not None:
                c.close()
        raise
    try:
        for name, data in src.attachments.items():  # the rig the run used (resolved: open_log)
            writer.attach(name, data, "application/toml" if name.endswith(".toml") else "application/octet-stream")
        writer.metadata(tp.META_INPUT, {**meta, "path": str(inp), "format": src.kind})
        writer.metadata(tp.META, {"kind": "replay", "version": __version__, "fusion": o.fusion, "mission": mission,
                                  "servo": law if target else "", "landing": landing if target else "",
                                  "rig_errors": o.rig_errors, "input": inp.name, "phases": meta.get("phases", ""),
                                  "scenario": meta.get("scenario", ""), "rig": rig.name,
                                  "rig_source": src.rig_source})
        # closed here, not by the garbage collector: an exception while it stops (a second signal
        # during the reader thread's join) then propagates instead of being printed and lost
        with contextlib.closing(_prefetch(src, res.read, rig, stop, workers, stamp_counts, clocks)) as items:
            for item in items:
                if stop is not None and stop.is_set():
                    res.interrupted = True
                    break
                if item.kind == "rig":  # a frame set the workers have tracked: its result, in log order
                    assert workers is not None
                    r = workers.result()
                    if not isinstance(r, RigResult) or r.t_ns != item.t_ns:
                        raise UavtrackError("tracking workers out of step with the log")  # a bug, not bad input
                    decode_ms.update(r.decode_ms)
                    if r.corrupt:
                        count("corrupt_frames", len(r.corrupt))
                    handle(pipe.on_rig_result(r.est, r.state, r.rig_ms))
                    continue
                m = item.msg
                assert m is not None
                t = m.log_time_ns  # the companion's clock: when the message was logged (received)
                if t_log0 is None:
                    t_log0 = t
                if o.rate:
                    ahead = (t - t_log0) * 1e-9 / o.rate - (time.perf_counter() - wall0)
                    if ahead > 0:
                        time.sleep(min(ahead, 0.5))
                clock[0] = t * 1e-9
                t_now[0] = t
                res.log_s = max(res.log_s, (t - t_log0) * 1e-9)
                if is_truth_or_static(m):
                    writer.write_copy(m)
                    continue
                # the output is self-contained: images and IMU open beside the estimates; images go into
                # chunks of their own so that the report reads the small topics without them
                if is_imu(m):
                    writer.write_copy(m)
                    try:
                        s = imu_from_message(m)
                        pipe.on_imu(s.t_ns, s.gyro, s.accel)
                    except (ValueError, KeyError, TypeError):
                        count("imu_bad")
                    continue
                if tp.camera_of_image_topic(m.topic) is not None:
                    writer.write_bulk_copy(m)
                if item.kind == "odo":  # an onboard frame the odometry worker runs: the fusion's side here
                    assert workers is not None
                    vehicle = None
                    if target:  # the carrier's outline for the odometry's mask, from the target filter here
                        vehicle, hull = pipe.onboard_inputs(item.t_ns)
                        workers.send_onboard_inputs(item.t_ns, hull)
                    if pipe.needs_fused_for_odometry(item.t_ns):
                        assert pipe.fusion is not None
                        workers.send_fused(pipe.fused_for_onboard(item.t_ns))
                    r = workers.result()
                    if not isinstance(r, OdometryResult) or r.t_ns != item.t_ns:
                        raise UavtrackError("tracking workers out of step with the log")  # a bug, not bad input
                    decode_ms[rig.onboard.name] = r.decode_ms
                    if r.corrupt:
                        count("corrupt_frames")
                    handle(pipe.on_odometry_result(r.step, item.t_ns, r.target, vehicle, r.target_ms))
                    continue
                im = image_from_message(m)
                if im is None or workers is not None:
                    continue
                decode_ms[im.camera] = item.decode_ms
                if item.image is None:
                    count("corrupt_frames")
                handle(pipe.on_image(im.camera, im.t_ns, item.image))
        if not res.interrupted and workers is None:
            handle(pipe.flush())
        elif not res.interrupted:
            pipe.flush_fusion()
        if workers is not None:
            wc = workers.close()
            rig_counts, odo_counts = wc.get("rig", {}), wc.get("odometry", {})
            for k in ("odometry_worker_peak_rss_mib", "odometry_worker_cpu_s"):
                if wc.get(k) is not None:
                    odo_counts[k] = wc[k]
        else:
            assert pipe.tracker is not None and pipe.odometry_stage is not None
            rig_counts, odo_counts = dict(pipe.tracker.counts), dict(pipe.odometry_stage.odometry.counts)
        workers = None
        res.frame_sets = run.frame_sets
        res.counts.update(stamp_counts)
        res.counts.update({f"input_{k}": v for k, v in src.counts.items()})
        res.clocks = _clock_summary(clocks, run, res, pipe)
        if pipe.target_stage is not None:
            res.counts["target"] = pipe.target_stage.summary
        res.counts.update({"rig": rig_counts, "odometry": odo_counts,
                           "fusion": dict(pipe.fusion.counts) if pipe.fusion is not None else {},
                           "mavlink": dict(bridge.ep.counts)})
        res.wall_s = time.perf_counter() - wall0
        if o.refine_extrinsics:
            res.extrinsics = run.extrinsics
            res.refined_rig = _write_refined_rig(rig, run.extrinsics, out, inp)
        _finish(writer, res)
    except KeyboardInterrupt:
        # stop now (a second signal): no waiting for the workers; the output keeps what was done,
        # marked interrupted, or, if it cannot be closed cleanly, no file under its final name
        if workers is not None:
            workers.close(timeout=0.0)
            workers = None
        res.interrupted = True
        res.wall_s = time.perf_counter() - wall0
        res.frame_sets = run.frame_sets
        try:
            _finish(writer, res, aborted=True)
        except Exception:  # noqa: BLE001 - the writer was cut mid-record
            writer.abort()
        raise
    except BaseException:
        # an unexpected failure must not leave a half file under the final name
        writer.abort()
        raise
    finally:
        if workers is not None:
            workers.close(timeout=1.0)
        bridge.close()
        if sink is not None:
            sink.close()
    return res


def replay_mission(o: ReplayOptions, meta: dict, rig: Rig) -> tuple[str, str, str]:
    """The mission a replay flies, and for a car mission its servo law and landing: the options',
    else the log's (a flight's metadata), else land / pbvs / companion."""
    mission = o.mission or (meta.get("mission") if meta.get("mission") in MISSIONS else "land")
    if mission not in MISSIONS:
        raise UavtrackError(f"--mission: expected one of {', '.join(MISSIONS)}, got {mission!r}")
    law = o.servo or (meta.get("servo") if meta.get("servo") in LAWS else "pbvs")
    if law not in LAWS:
        raise UavtrackError(f"--servo: expected one of {', '.join(LAWS)}, got {law!r}")
    landing = meta.get("landing") if meta.get("landing") in LANDINGS else "companion"
    if mission in TARGET_MISSIONS and rig.target is None:
        raise UavtrackError(f"mission {mission}: rig {rig.name!r} has no [target] (the board the onboard camera "
                            f"tracks; rigs/README.md)")
    return mission, law, landing


def _clock_summary(clocks: ClockReport, run: CompanionRun, res: ReplayResult, pipe: Pipeline) -> dict:
    """The clocks and inputs, for the summary line, the metadata and the warnings."""
    fus = pipe.fusion.counts if pipe.fusion is not None else {}
    bad_imu = int(res.counts.get("imu_bad", 0))
    late_imu = int(fus.get("imu_out_of_order", 0) + fus.get("imu_nan", 0))
    return {"multi_view_pct": 100.0 * run.multi_view / run.frame_sets if run.frame_sets else 0.0,
            "carried_pct": 100.0 * run.carried / run.frame_sets if run.frame_sets else 0.0,
            "offsets_seen_ms": clocks.offsets_ms(), "never_shared": clocks.never_shared(),
            "imu_dropped": bad_imu + late_imu, "imu_malformed": bad_imu, "imu_out_of_order": late_imu,
            "stamps_backwards": int(res.counts.get("stamps_backwards", 0)),
            "stamps_jumped": int(res.counts.get("stamps_jumped", 0)), "clock_jumps": int(res.counts.get("clock_jumps", 0)),
            # cameras of the rig that sent no image (an extra camera in the rig file) have no estimate
            "stamp_errors_ms": {k: v for k, v in _stamp_errors_ms(pipe).items() if k in clocks.offsets_ms()},
            "centroid_noise_x": _noise_factors(pipe),
            "centroid_floor_px": _noise_floors(pipe),
            "rig_error_corr_frames": float(pipe.rig_state.error_corr_frames),
            "camera_imu_offset_ms": (pipe.timeshift.td * 1e3, pipe.timeshift.sigma * 1e3),
            "onboard_imu_offset_ms": onboard_imu_offset_ms(pipe),
            "onboard_imu_offset_updates": pipe.onboard_timeshift.updates,
            "rates_hz": {cam.name: cam.rate_hz for cam in pipe.rig.cameras},
            "undeclared_offsets_ms": _undeclared(clocks.offsets_ms(), pipe.rig, clocks.period)}


def onboard_imu_offset_ms(pipe: Pipeline) -> tuple[float, float, float, bool]:
    """The onboard camera's offset from the IMU (``GyroTimeshift``): (td, sigma, taken off [ms],
    shown to exist): a frame stamped t shows the body at IMU time t - td."""
    g = pipe.onboard_timeshift
    return (g.td * 1e3, g.sigma * 1e3, pipe.onboard_shift_ns * 1e-6, g.shown)


def onboard_offset_warning(td_ms: float, sd_ms: float, applied_ms: float, shown: bool) -> str | None:
    """One line when the onboard camera's offset from the IMU was shown to exist (None otherwise)."""
    if not shown and not applied_ms:
        return None
    side = "late" if td_ms > 0 else "early"
    what = ("the odometry's motions and the onboard stages' poses were re-timed by it" if applied_ms else
            "not taken off (the rig's onboard_imu_offset = \"report\"): set it to \"correct\"")
    return (f"the onboard camera's stamps are {abs(td_ms):.2f} +- {sd_ms:.2f} ms {side} against the IMU's "
            f"(its rotations against the gyro's; an IMU stamped late reads as early): {what}")


def _undeclared(seen_ms: dict[str, float], rig: Rig, period_ns: int) -> dict[str, float]:
    """Each camera's phase seen beyond its declared ``time_offset_s`` [ms], relative to the first
    camera's, where some camera's differs by more than 1 ms ({} otherwise)."""
    declared = {c.name: c.time_offset_s * 1e3 for c in rig.cameras}
    cams = [c for c in sorted(seen_ms) if c in declared]
    if len(cams) < 2:
        return {}
    per = period_ns * 1e-6
    dev = {c: seen_ms[c] - declared[c] for c in cams}
    rel = {c: (dev[c] - dev[cams[0]] + per / 2) % per - per / 2 for c in cams}
    return rel if max(abs(v) for v in rel.values()) > 1.0 else {}

def _noise_factors(pipe: Pipeline) -> dict[str, float]:
    """Each external camera's centroid noise as a multiple of what the detector's model (from the
    rig's ``noise_sigma``) predicts: the square root of the variance factor its residuals show."""
    st = pipe.rig_state
    if st.noise_factors is None:
        return {}
    return {c.name: float(np.sqrt(f)) for c, f in zip(pipe.rig.cameras, st.noise_factors)}


def _noise_floors(pipe: Pipeline) -> dict[str, float]:
    """Each external camera's centroid noise floor [px] (sigma per axis) that its residuals show
    beyond the detector's model (the tracker's variance components)."""
    st = pipe.rig_state
    if st.noise_floor_px2 is None:
        return {}
    return {c.name: float(np.sqrt(f)) for c, f in zip(pipe.rig.cameras, st.noise_floor_px2)}


def _stamp_errors_ms(pipe: Pipeline) -> dict[str, tuple[float, float]]:
    """Each external camera's estimated constant stamp error and its sigma [ms], zero mean over the
    cameras (the tracker's ``stamp_errors``), when the tracker has learnt any."""
    st = pipe.rig_state
    if st.stamp_errors_s is None or st.stamp_sigma_s is None:
        return {}
    names = [c.name for c in pipe.rig.cameras]
    return {n: (float(e) * 1e3, float(sd) * 1e3) for n, e, sd in zip(names, st.stamp_errors_s, st.stamp_sigma_s)}


def refined_rig_path(out: Path) -> Path:
    """Where ``--refine-extrinsics`` writes the refined rig: ``OUT.rig.toml`` beside ``OUT.mcap``."""
    return out.with_suffix(".rig.toml")


def _write_refined_rig(rig: Rig, update: dict | None, out: Path, inp: Path) -> Path | None:
    """The rig with the tracker's last extrinsic corrections, written (whole or not at all) to
    :func:`refined_rig_path`; None when the tracker made no update (too few multi-camera frames)."""
    from uavtrack.rigfiles import with_extrinsic_corrections

    if not update:
        return None
    # a camera whose correction never became significant keeps the given rig's extrinsics
    corr = {c.name: update[c.name]["correction"] for c in rig.cameras
            if c.name in update and update[c.name].get("used", True)}
    new = with_extrinsic_corrections(rig, corr, f"extrinsics refined by uavtrack replay --refine-extrinsics over "
                                                f"{update['frames']} frames of {inp.name} (world held at the given rig's on average)")
    path = refined_rig_path(out)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(new.text)
    tmp.replace(path)
    return path


def _finish(writer: McapLogWriter, res: ReplayResult, aborted: bool = False) -> None:
    """The replay's metadata record, and the output closed (renamed to its final name)."""
    writer.metadata(tp.META_REPLAY, {
        "frame_sets": str(res.frame_sets), "log_s": f"{res.log_s:.3f}", "wall_s": f"{res.wall_s:.3f}",
        "interrupted": str(res.interrupted), "aborted": str(aborted), "read_complete": str(res.read.complete),
        "partial": str(res.partial), "read_problem": res.read.problem, "missing": "; ".join(res.missing),
        "lost_s": f"{res.read.lost_s:.3f}",
        "lost_ranges_s": ";".join(f"{a * 1e-9:.3f}:{b * 1e-9:.3f}" for a, b in res.read.lost_ns),
        "multi_view_pct": f"{res.clocks.get('multi_view_pct', 0.0):.2f}",
        "carried_pct": f"{res.clocks.get('carried_pct', 0.0):.2f}",
        "offsets_seen_ms": ";".join(f"{k}:{v:.2f}" for k, v in res.clocks.get("offsets_seen_ms", {}).items()),
        "imu_dropped": str(res.clocks.get("imu_dropped", 0)),
        "stamps_backwards": str(res.clocks.get("stamps_backwards", 0)),
        "stamps_jumped": str(res.clocks.get("stamps_jumped", 0)), "clock_jumps": str(res.clocks.get("clock_jumps", 0)),
        "camera_imu_offset_ms": "{:.3f}+-{:.3f}".format(*res.clocks.get("camera_imu_offset_ms", (0.0, 10.0))),
        "onboard_imu_offset_ms": "{:.3f}+-{:.3f};applied:{:.3f}".format(
            *res.clocks.get("onboard_imu_offset_ms", (0.0, 10.0, 0.0, False))[:3]),
        "undeclared_offsets_ms": ";".join(f"{k}:{v:.2f}" for k, v in res.clocks.get("undeclared_offsets_ms", {}).items()),
        "stamp_errors_ms": ";".join(f"{k}:{e:.3f}+-{sd:.3f}" for k, (e, sd) in res.clocks.get("stamp_errors_ms", {}).items()),
        "centroid_noise_x": ";".join(f"{k}:{v:.2f}" for k, v in res.clocks.get("centroid_noise_x", {}).items()),
        "rig_error_corr_frames": f"{res.clocks.get('rig_error_corr_frames', 1.0):.2f}",
        "warnings": " | ".join(res.warnings())})
    writer.close()


@dataclass(frozen=True)
class ReadItem:
    """One item of the reader's stream (:func:`_prefetch`). ``kind``: "msg", a message to handle in
    the main process (``image``: its decoded image when it is one the main process tracks, with
    ``decode_ms``); "odo", an onboard image handed to the odometry worker (its result is due here;
    ``t_ns`` its stamp); "rig", a frame set handed to the rig worker (``msg`` None, ``t_ns`` its
    stamp: its result is due here, where the sequential pipeline would have tracked it)."""

    kind: str
    msg: LogMessage | None
    t_ns: int = 0
    image: np.ndarray | None = None
    decode_ms: float = 0.0


def _prefetch(src: LogSource, report: ReadReport, rig: Rig, stop: threading.Event | None,
              workers: TrackingWorkers | None = None, stamp_counts: dict | None = None,
              clocks: ClockReport | None = None,
              depth: int = 1600, batch: int = 32) -> Generator[ReadItem, None, None]:
    """Read and JPEG-decode in a second thread (``cv2.imdecode`` releases the GIL), ``depth``
    messages ahead of the pipeline, handed over ``batch`` at a time (one queue operation per
    batch, not per message). With ``workers``, images are not decoded here: each complete
    external frame set (the :class:`FrameSetGrouper` rule) goes to the rig worker as soon as it is
    read and each onboard image to the odometry worker; see :class:`ReadItem` for the stream."""
    q: queue.Queue = queue.Queue(maxsize=max(depth // batch, 2))
    done = object()
    quit_ = threading.Event()
    pending: list[ReadItem] = []

    def flush() -> None:
        if workers is not None:
            workers.flush_stream()
        while pending and not quit_.is_set():
            try:
                q.put(pending[:], timeout=0.1)
                pending.clear()
                return
            except queue.Full:
                continue

    def put(item: ReadItem) -> None:
        pending.append(item)
        if len(pending) >= batch:
            flush()

    def work() -> None:
        sets: FrameSetGrouper[bytes] = grouper_for(rig.cameras)
        onboard = rig.onboard.name

        def hand_over(sets_done: list[FrameSet[bytes]]) -> None:
            assert workers is not None
            for fs in sets_done:
                if clocks is not None:
                    clocks.frame_set(fs)
                workers.submit_frame_set(fs.t_ns, fs.items, fs.stamps)
                put(ReadItem("rig", None, fs.t_ns))

        try:
            # a complete log by its chunk index (struct-parsed), a truncated one by the forward scan
            for m in in_stamp_order(src.messages(report), stamp_counts):
                if quit_.is_set():
                    break
                im = image_from_message(m)
                if im is not None and clocks is not None and im.camera in sets.names:
                    clocks.image(im.camera, im.t_ns)
                if im is not None and workers is not None and im.camera in sets.names:
                    completed = sets.add(im.camera, im.t_ns, im.jpeg)
                    # another exposure closes the pending set before this image; a complete set after it
                    mine = [c.stamps.get(im.camera) == im.t_ns and c.items.get(im.camera) is im.jpeg for c in completed]
                    hand_over([c for c, own in zip(completed, mine) if not own])
                    put(ReadItem("msg", m, im.t_ns))
                    hand_over([c for c, own in zip(completed, mine) if own])
                    continue
                if im is not None and workers is not None and im.camera == onboard:
                    hand_over(sets.before_onboard(im.t_ns))
                    workers.submit_onboard(im.t_ns, im.jpeg)
                    put(ReadItem("odo", m, im.t_ns))
                    continue
                if im is None:
                    put(ReadItem("msg", m, m.log_time_ns))
                    continue
                t0 = time.perf_counter()
                img = decode_jpeg(im.jpeg, grey=True) if im.camera == onboard else decoded_jpeg(im.jpeg)
                put(ReadItem("msg", m, im.t_ns, img, (time.perf_counter() - t0) * 1e3))
            if workers is not None and not quit_.is_set():
                hand_over(sets.flush())
            flush()
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            flush()
            q.put(e)
        q.put(done)

    th = threading.Thread(target=work, name="uavtrack-prefetch", daemon=True)
    th.start()
    try:
        while True:
            got = q.get()
            if got is done:
                break
            if isinstance(got, BaseException):
                raise got
            yield from got
    finally:
        quit_.set()
        th.join(2)


# -- the watch daemon -----------------------------------------------------------------------------
def finished(out: Path) -> bool:
    """An output is finished when it is a whole file whose replay was not interrupted."""
    if not out.exists() or not is_complete(out):
        return False
    try:
        return read_metadata(out).get("uavtrack.replay", {}).get("interrupted") == "False"
    except LogError:
        return False

def ready(path: Path, settle_s: float = 1.0) -> bool:
    """A log is ready once it is complete (footer magic) and its size has not changed for ``settle_s``."""
    try:
        st = path.stat()
    except OSError:
        return False
    return is_complete(path) and time.time() - st.st_mtime >= settle_s


def watch(in_dir: str | Path, out_dir: str | Path, opts: ReplayOptions, stop: threading.Event,
          poll_s: float = 0.5, status: Callable[[str], None] = print, settle_s: float = 1.0,
          once: bool = False) -> list[ReplayResult]:
    """Process each finished ``*.mcap`` in ``in_dir`` once into ``out_dir/<name>.mcap``. An output that
    exists under its final name and was not interrupted is done; an interrupted one is redone.
    ``once``: a single pass (for tests and cron-style use)."""
    src, dst = Path(in_dir), Path(out_dir)
    if not src.is_dir():
        raise UavtrackError(f"{src}: not a directory")
    dst.mkdir(parents=True, exist_ok=True)
    results: list[ReplayResult] = []
    failed: set[str] = set()
    while not stop.is_set():
        todo = sorted(p for p in src.glob("*.mcap") if not finished(dst / p.name) and p.name not in failed)
        waiting = [p for p in todo if not ready(p, settle_s)]
        todo = [p for p in todo if p not in waiting]
        for p in todo:
            if stop.is_set():
                break
            status(f"replay {p.name} -> {dst / p.name}")
            try:
                r = replay(p, dst / p.name, opts, stop)
            except UavtrackError as e:
                status(f"skip {p.name}: {e}")
                failed.add(p.name)
                continue
            results.append(r)
            if r.interrupted:
                status(f"interrupted {p.name}: partial output kept (valid MCAP), it will be redone")
            else:
                status(f"done {p.name}: {r.frame_sets} frame sets, {r.log_s:.1f} s of log in {r.wall_s:.1f} s "
                       f"({r.speed:.2f}x)" + (f"; missing: {', '.join(r.missing)}" if r.missing else "")
                       + (f"; partial: {r.damage_text()}" if r.partial else ""))
        if once:
            break
        status(f"watching {src} ({len(waiting)} being written, {len(failed)} unusable)")
        stop.wait(poll_s)
    return results
