"""Benchmark: decoding only a band of MCU rows of an external camera's JPEG (the measurement behind
the plan for a faster replay). JSON out.

A baseline JPEG has one entropy-coded scan; with a restart interval of one MCU row
(``IMWRITE_JPEG_RST_INTERVAL`` = width / 8 for 4:4:4) every MCU row starts with its DC predictors
reset (ITU-T T.81, sec. F.1.2.3 / B.2.4.4), so a band of rows is a valid JPEG of its own: the
original headers with the frame height set to the band's, the band's restart intervals with their
RST markers renumbered from 0, and EOI. This script re-encodes the first frame of each external
camera of a recorded ``cruise`` log that way (q90, 4:4:4, as the recorder writes them), checks that the
band decodes to exactly the full decode's rows, and times the full decode against an 80-pixel band
(about a marker ROI's height at these ranges), band building included.

    python -m benchmarks.jpeg_band_decode [--rows 10] [--repeat 300]
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import timeit

import cv2
import numpy as np

from benchmarks.rig_tracking import ensure_log
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.adapters.recording import iter_frame_sets, load_rig_from_log


def split_scan(data: bytes) -> tuple[int, int, list[bytes]]:
    """(offset of the SOF segment, end of the headers, the scan's restart intervals)."""
    i, sof = 2, -1
    while True:
        if data[i] != 0xFF:
            raise ValueError("not a marker where one was expected")
        m, n = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
        if m in (0xC0, 0xC1):
            sof = i
        if m == 0xDA:
            break
        i += 2 + n
    end = i + 2 + n
    scan = data[end:data.rindex(b"\xff\xd9")]
    segs, start, k = [], 0, 0
    while True:
        j = scan.find(b"\xff", k)
        while j != -1 and not 0xD0 <= scan[j + 1] <= 0xD7:  # FF00 stuffing, not a marker
            j = scan.find(b"\xff", j + 2)
        if j == -1:
            segs.append(scan[start:])
            return sof, end, segs
        segs.append(scan[start:j])
        start = k = j + 2


def band_jpeg(data: bytes, sof: int, end: int, segs: list[bytes], r0: int, r1: int, mcu: int = 8) -> bytes:
    """A JPEG of MCU rows [r0, r1) (one restart interval per MCU row)."""
    head = bytearray(data[:end])
    struct.pack_into(">H", head, sof + 5, (r1 - r0) * mcu)  # SOF: precision (1 byte), then height
    parts = []
    for n, s in enumerate(segs[r0:r1]):
        parts.append(s)
        if n < r1 - r0 - 1:
            parts.append(bytes([0xFF, 0xD0 + n % 8]))
    return bytes(head) + b"".join(parts) + b"\xff\xd9"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=10, help="MCU rows in the band (8 px each)")
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    log = ensure_log("cruise", 60.0, 1)
    rig = load_rig_from_log(log)
    _, imgs = next(iter(iter_frame_sets(log, {c.name for c in rig.cameras})))
    out = []
    for cam in sorted(imgs):
        img = decode_jpeg(imgs[cam])
        w = img.shape[1]
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, cv2.IMWRITE_JPEG_RST_INTERVAL, w // 8])
        data = buf.tobytes()
        sof, end, segs = split_scan(data)
        r0 = len(segs) // 2 - args.rows // 2
        r1 = r0 + args.rows
        full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        band = cv2.imdecode(np.frombuffer(band_jpeg(data, sof, end, segs, r0, r1), np.uint8), cv2.IMREAD_COLOR)
        n = args.repeat
        t_full = min(timeit.repeat(lambda: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                                   number=n, repeat=3)) / n
        t_band = min(timeit.repeat(lambda: cv2.imdecode(np.frombuffer(band_jpeg(data, sof, end, segs, r0, r1), np.uint8),
                                                        cv2.IMREAD_COLOR), number=n, repeat=3)) / n
        t_split = min(timeit.repeat(lambda: split_scan(data), number=n, repeat=3)) / n
        out.append({"camera": cam, "size_bytes_recorded": len(imgs[cam]), "size_bytes_with_restarts": len(data),
                    "restart_intervals": len(segs), "band_rows_px": band.shape[0],
                    "band_equals_full_decode": bool(np.array_equal(band, full[r0 * 8:r1 * 8])),
                    "full_decode_ms": t_full * 1e3, "band_decode_ms": t_band * 1e3, "split_scan_ms": t_split * 1e3})
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
