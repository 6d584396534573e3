"""Benchmark: replay speed (``--rate max``, full pipeline, decoding included), peak RSS against log
length, and the report's time on the output. Each replay runs in its own process so its peak RSS
is its own. ``--plain-jpeg``: the logs' JPEGs re-encoded without restart markers first (as most
cameras write them: the rig worker then decodes whole frames). JSON out.

    python -m benchmarks.replay_speed [--durations 60,600] [--backends ekf,graph] [--scenario landing] [--plain-jpeg]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.rig_tracking import OUT, ensure_log

# peak RSS from /proc (VmHWM starts afresh at exec; ru_maxrss would carry the parent's high-water mark)
HWM = "def hwm():\n    return int([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]) / 1024\n"
CHILD = HWM + r"""
import json, sys, time
from uavtrack.replay import ReplayOptions, replay
t0 = time.perf_counter()
def rss():
    return int([l for l in open('/proc/self/status') if l.startswith('VmRSS')][0].split()[1]) / 1024
by_minute = {}  # the main process's RSS when each log minute is reached (flatness over the run)
c0 = time.process_time()
r = replay(sys.argv[1], sys.argv[2], ReplayOptions(fusion=sys.argv[3], progress=False),
           on_progress=lambda t: by_minute.setdefault(int(t // 60), rss()))
rig, odo = r.counts.get("rig", {}), r.counts.get("odometry", {})
w_rig, w_odo = rig.get("worker_peak_rss_mib", 0.0), odo.get("odometry_worker_peak_rss_mib", 0.0)
print(json.dumps({"frame_sets": r.frame_sets, "log_s": r.log_s, "wall_s": r.wall_s, "speed_x": r.speed,
                  "peak_rss_mib": hwm() + w_rig + w_odo, "main_peak_rss_mib": hwm(),
                  "rig_worker_peak_rss_mib": w_rig, "odometry_worker_peak_rss_mib": w_odo,
                  "main_rss_mib_by_log_minute": [round(by_minute[k], 1) for k in sorted(by_minute)],
                  "cpu_ms_per_frame_set": {"main": 1e3 * (time.process_time() - c0) / r.frame_sets,
                                           "rig_worker": 1e3 * rig.get("worker_cpu_s", 0.0) / r.frame_sets,
                                           "odometry_worker": 1e3 * odo.get("odometry_worker_cpu_s", 0.0) / r.frame_sets}}))
"""
CHILD_REPORT = HWM + r"""
import json, sys, time
from uavtrack.report import compute, load_run, table
t0 = time.perf_counter()
m = compute(load_run(sys.argv[1]))
table(m)
print(json.dumps({"report_s": time.perf_counter() - t0, "peak_rss_mib": hwm()}))
"""


def plain_copy(src: Path, dst: Path) -> Path:
    """``src`` with every image re-encoded as a plain baseline JPEG (quality 90, 4:4:4 for colour,
    no restart markers), everything else copied."""
    import cv2
    import numpy as np

    from uavtrack.adapters import foxglove as fg
    from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments, read_messages_fast, read_metadata
    from uavtrack.logformat import image_from_message

    if dst.exists() and dst.stat().st_mtime >= src.stat().st_mtime:
        return dst
    w = McapLogWriter(dst)
    for name, data in read_attachments(src).items():
        w.attach(name, data, "application/toml")
    for name, values in read_metadata(src).items():
        w.metadata(name, values)
    for m in read_messages_fast(src, None):
        im = image_from_message(m) if m.topic.endswith("/image") else None
        if im is None:
            w.write_copy(m)
            continue
        img = cv2.imdecode(np.frombuffer(im.jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
        params = [cv2.IMWRITE_JPEG_QUALITY, 90]
        if img.ndim == 3:
            params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
        w.write_proto(m.topic, fg.compressed_image(im.t_ns, im.camera, cv2.imencode(".jpg", img, params)[1].tobytes()),
                      m.log_time_ns)
    w.close()
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--durations", default="60,600")
    ap.add_argument("--backends", default="ekf,graph")
    ap.add_argument("--scenario", default="cruise")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plain-jpeg", action="store_true", help="replay copies whose JPEGs have no restart markers")
    args = ap.parse_args(argv)
    results = []
    for d in [float(x) for x in args.durations.split(",")]:
        name = args.scenario  # cruise (Lissajous) runs for any length
        log = ensure_log(name, d, args.seed)
        if args.plain_jpeg:
            log = plain_copy(log, log.with_name(log.stem + "_plain.mcap"))
        for b in args.backends.split(","):
            out = OUT / f"replay_{name}_{d:g}_{b}{'_plain' if args.plain_jpeg else ''}.mcap"
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", CHILD, str(log), str(out), b], capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(p.stderr[-2000:])
            r = json.loads(p.stdout.strip().splitlines()[-1])
            q = subprocess.run([sys.executable, "-c", CHILD_REPORT, str(out)], capture_output=True, text=True)
            rep = json.loads(q.stdout.strip().splitlines()[-1]) if q.returncode == 0 else {"error": q.stderr[-500:]}
            results.append({"scenario": name, "duration_s": d, "backend": b, "plain_jpeg": args.plain_jpeg, **r, "report": rep,
                            "process_wall_s": time.perf_counter() - t0, "log_mib": Path(log).stat().st_size / 2**20})
            print(json.dumps(results[-1]), file=sys.stderr)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
