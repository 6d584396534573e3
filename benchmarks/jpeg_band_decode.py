"""Benchmark: decoding only a region of an external camera's JPEG (``uavtrack.adapters.jpeg``), the
rig worker's decoding. JSON out.

The recorder writes JPEGs whose restart intervals tile each MCU row (16 MCUs, 128 px at 640 px);
a rectangle of intervals is then a JPEG of its own (see the module). For the first frame of each
external camera of a recorded ``cruise`` log this measures: the size against the same image with
no restart markers and with one interval per row; the time to decode the whole image, to find
the intervals (``JpegImage`` construction), and to decode a marker-sized region (``--roi`` WxH px,
centred) and a full-width band of the same height; and checks both against the full decode. Then
the same image as a plain JPEG (4:4:4 and 4:2:0, no restart markers), a region at the top, middle
and bottom decoded through libjpeg-turbo's partial decompression (``uavtrack.adapters.libjpeg``).

    python -m benchmarks.jpeg_band_decode [--roi 128x96] [--repeat 300]
"""

from __future__ import annotations

import argparse
import json
import sys
import timeit

import cv2
import numpy as np

from benchmarks.rig_tracking import ensure_log
from uavtrack.adapters.jpeg import JpegImage, encode_jpeg, restart_interval
from uavtrack.adapters.libjpeg import region_decoder
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roi", default="128x96", help="region size WxH [px]")
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args(argv)
    rw, rh = (int(v) for v in args.roi.split("x"))
    cv2.setNumThreads(1)
    log = ensure_log("cruise", 60.0, 1)
    rig = load_rig_from_log(log)
    imgs = next(iter(frame_sets_of(log, rig))).items
    n = args.repeat
    regions = region_decoder()

    def best(f) -> float:  # noqa: ANN001
        return min(timeit.repeat(f, number=n, repeat=3)) / n * 1e3

    out = []
    for cam in sorted(imgs):
        data = imgs[cam]
        full = decode_jpeg(data)
        h, w = full.shape[:2]
        base = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
        plain = cv2.imencode(".jpg", full, base)[1]
        per_row = cv2.imencode(".jpg", full, base + [cv2.IMWRITE_JPEG_RST_INTERVAL, w // 8])[1]
        x0, y0 = (w - rw) // 2, (h - rh) // 2
        j = JpegImage(data)
        roi = j.crop(x0, y0, x0 + rw, y0 + rh)
        band = JpegImage(data).crop(0, y0, w, y0 + rh)
        out.append({
            "camera": cam, "size_bytes": len(data), "size_bytes_no_restarts": len(plain),
            "size_bytes_one_interval_per_row": len(per_row), "restart_interval_mcus": restart_interval(w),
            "region_px": [rw, rh], "banded": j.banded,
            "region_equals_full_decode": bool(np.array_equal(roi, full[y0:y0 + rh, x0:x0 + rw])),
            "band_equals_full_decode": bool(np.array_equal(band, full[y0:y0 + rh])),
            "full_decode_ms": best(lambda: decode_jpeg(data)),
            "find_intervals_ms": best(lambda: JpegImage(data)),
            "region_decode_ms": best(lambda: JpegImage(data).crop(x0, y0, x0 + rw, y0 + rh)),
            "full_width_band_decode_ms": best(lambda: JpegImage(data).crop(0, y0, w, y0 + rh)),
        })
        # the same image as cameras write it (no restart markers), decoded by regions through
        # libjpeg-turbo's partial decompression (uavtrack.adapters.libjpeg): the region at the top,
        # middle and bottom of the frame, since the rows above it are still entropy-decoded
        if regions is None:
            continue
        for sampling in ("444", "420"):
            pj = encode_jpeg(full, 90, sampling, restart=False)
            pfull = decode_jpeg(pj)
            JpegImage(pj, regions)  # admits the header (decoded whole once)
            plain = {"size_bytes": len(pj), "full_decode_ms": best(lambda: decode_jpeg(pj))}
            for where, yy in (("top", 0), ("middle", y0), ("bottom", h - rh)):
                sub = JpegImage(pj, regions).crop(x0, yy, x0 + rw, yy + rh)
                plain[f"region_{where}_equals_full_decode"] = bool(np.array_equal(sub, pfull[yy:yy + rh, x0:x0 + rw]))
                plain[f"region_{where}_decode_ms"] = best(lambda: JpegImage(pj, regions).crop(x0, yy, x0 + rw, yy + rh))
            out[-1][f"plain_{sampling}"] = plain
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
