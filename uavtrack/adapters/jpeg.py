"""JPEG encoding with restart intervals that tile the MCU rows, and decoding a region of such a
JPEG on its own.

A baseline JPEG is one entropy-coded scan; nothing in it can be decoded without everything before
it. With a restart interval (DRI), every interval starts with its DC predictors reset and
byte-aligned after an RST marker (ITU-T T.81, sec. B.2.4.4 and F.1.2.3). When the intervals tile
every MCU row (:func:`restart_interval`: 16 MCUs, 128 px, on a 640-px image), a rectangle of
intervals, rows [r0, r1) by columns [c0, c1), is a valid JPEG of its own: the original headers
with the frame size set to the rectangle's, those intervals' data row by row with their RST
markers renumbered from RST0, and EOI. With 4:4:4 (or one-component) sampling no decoding step
crosses an 8-pixel block (no chroma upsampling), so the rectangle decodes to exactly the full
decode's pixels (checked by ``tests/test_jpeg_band.py``): the rig tracker then decodes only its
search regions (``python -m benchmarks.jpeg_band_decode``). Any other baseline layout (no restart
markers, as cameras write them; intervals not tiling the rows; subsampled chroma) decodes by
regions through libjpeg-turbo's partial decompression when a decoder is given
(:mod:`uavtrack.adapters.libjpeg`: the rows above a region are entropy-decoded only); what neither
handles (progressive, damaged headers) is decoded whole.

:class:`JpegImage` is what the tracker is handed instead of a decoded array; the OpenCV calls sit
here (``cv2.imencode`` / ``cv2.imdecode``).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters.libjpeg import RegionDecoder
from uavtrack.adapters.opencv import decode_jpeg

SAMPLING = {"444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, "422": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
            "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420}
_MCU_W = {"444": 8, "422": 16, "420": 16}
_SOF_BASELINE = (0xC0, 0xC1)  # Huffman, sequential (baseline / extended)
_LIBJPEG_READS = {0xC0, 0xC1, 0xC4, 0xDB, 0xDD, 0xDA, 0xE0, 0xEE}  # frame, tables, restart, scan, JFIF, Adobe
RESTART_MCUS_MAX = 16  # restart interval: the largest divisor of the MCUs per row up to this (128 px)


def restart_interval(width: int, mcu_w: int = 8) -> int:
    """MCUs per restart interval for an image ``width`` px wide: the largest divisor of the MCUs
    per row that is at most ``RESTART_MCUS_MAX``, so that intervals tile every row (640 px: 16
    MCUs, 5 intervals per row)."""
    n = -(-width // mcu_w)
    return max(d for d in range(1, min(n, RESTART_MCUS_MAX) + 1) if n % d == 0)


def encode_jpeg(img: NDArray[np.uint8], quality: int = 90, sampling: str = "444", restart: bool = True) -> bytes:
    """JPEG of an image (BGR or grey) with restart intervals that tile its MCU rows
    (:func:`restart_interval`; +1.2-1.8 % size on the recorded cameras against none,
    ``python -m benchmarks.jpeg_band_decode``); decoders that
    ignore restart markers decode it exactly as without them. ``restart=False``: a plain baseline
    JPEG, as most cameras write (the replay then decodes whole frames)."""
    mcu_w = 8 if img.ndim == 2 else _MCU_W[sampling]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if restart:
        params += [cv2.IMWRITE_JPEG_RST_INTERVAL, restart_interval(img.shape[1], mcu_w)]
    if img.ndim == 3:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, SAMPLING[sampling]]
    ok, buf = cv2.imencode(".jpg", img, params)
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


@dataclass(frozen=True)
class _Layout:
    sof: int  # offset of the SOF segment
    end: int  # end of the headers (start of the entropy-coded data)
    height: int
    width: int
    per_row: int  # restart intervals per MCU row
    interval_px: int  # width of one interval [px]
    starts: NDArray[np.int64]  # per interval (row-major): its entropy-coded bytes [start, stop) in the scan
    stops: NDArray[np.int64]


def _segments(data: bytes) -> Iterator[tuple[int, int, int]]:
    """The header segments of a JPEG, (offset, marker, length) each, from the first after SOI to
    SOS (the scan's header) included. ValueError for a file that is not a JPEG or is cut short;
    IndexError or struct.error may come from a damaged segment."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    i = 2
    while i < len(data):
        while data[i] == 0xFF and data[i + 1] == 0xFF:  # fill bytes
            i += 1
        if data[i] != 0xFF:
            raise ValueError("not a marker")
        m = data[i + 1]
        ln = struct.unpack_from(">H", data, i + 2)[0]
        yield i, m, ln
        if m == 0xDA:
            return
        i += 2 + ln
    raise ValueError("no scan")


def _layout(data: bytes) -> _Layout | None:
    """Where each restart interval's data is, or None when the JPEG cannot be decoded by regions
    exactly (see the module docstring)."""
    n_data = len(data)
    sof = dri = end = -1
    h = w = 0
    try:
        for i, m, ln in _segments(data):
            if m in _SOF_BASELINE:
                sof = i
                h, w, nc = struct.unpack_from(">HHB", data, i + 5)
                if nc not in (1, 3) or any(data[i + 11 + 3 * k] != 0x11 for k in range(nc)):
                    return None  # subsampled chroma: upsampling crosses block rows
            elif 0xC2 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):
                return None  # progressive, lossless, arithmetic: not banded
            elif m == 0xDD:
                dri = struct.unpack_from(">H", data, i + 4)[0]
            elif m == 0xDA:
                if sof < 0 or data[i + 4] != data[sof + 9]:
                    return None  # not one interleaved scan of all components
                end = i + 2 + ln
                break
    except (IndexError, ValueError, struct.error):
        return None
    if end < 0:
        return None
    rows, mcus = -(-h // 8), -(-w // 8)
    if h == 0 or w == 0 or dri <= 0 or mcus % dri or not data.endswith(b"\xff\xd9"):
        return None
    per_row = mcus // dri
    scan = np.frombuffer(data, np.uint8, count=n_data - 2 - end, offset=end)
    # RSTn markers: 0xFF then 0xD0..0xD7 (in entropy-coded data 0xFF is followed by 0x00 or a marker)
    marks = np.flatnonzero((scan[:-1] == 0xFF) & ((scan[1:] & 0xF8) == 0xD0))
    if len(marks) != rows * per_row - 1 or np.any(scan[marks + 1] != 0xD0 + np.arange(len(marks)) % 8):
        return None
    starts = np.concatenate([[0], marks + 2])
    stops = np.concatenate([marks, [len(scan)]])
    return _Layout(sof, end, h, w, per_row, dri * 8, starts + end, stops + end)


def chroma_subsampled(data: bytes) -> bool:
    """Whether a JPEG's chroma is 4:2:0 (the luma component sampled 2x2 against one-sample chroma
    components, read from its SOF segment); False for anything else or a damaged header."""
    try:
        for i, m, _ in _segments(data):
            if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):
                return data[i + 9] == 3 and data[i + 11] == 0x22 and data[i + 14] == 0x11 and data[i + 17] == 0x11
    except (IndexError, ValueError, struct.error):
        return False
    return False


def canonical_header(data: bytes) -> tuple[bytes, int, int, int] | None:
    """The header of a single-scan baseline Huffman JPEG as libjpeg reads it: every segment from
    SOI to the scan header (SOS) included, without the APPn / COM segments libjpeg skips
    (APP0 JFIF and APP14 Adobe kept), and where the scan's data starts, with the frame's height
    and width: ``(header, scan_start, height, width)``. None for anything else (progressive,
    arithmetic, lossless, a scan of fewer than all components, a damaged or cut header). What
    :class:`uavtrack.adapters.libjpeg.RegionDecoder` trusts and is handed."""
    parts, sof, n = [b"\xff\xd8"], -1, len(data)
    h = w = 0
    try:
        for i, m, ln in _segments(data):
            if ln < 2 or i + 2 + ln > n:
                return None
            if m in _SOF_BASELINE:
                if sof >= 0:
                    return None
                sof = i
                h, w, nc = struct.unpack_from(">HHB", data, i + 5)
                if data[i + 4] != 8 or nc not in (1, 3) or h == 0 or w == 0 or ln != 8 + 3 * nc:
                    return None
            elif (0xC2 <= m <= 0xCF and m != 0xC4) or m in (0xDC, 0xDE, 0xDF):
                return None  # progressive, lossless, arithmetic (and its DAC), hierarchical, DNL
            if m in _LIBJPEG_READS:
                parts.append(data[i:i + 2 + ln])
            elif not (0xE0 <= m <= 0xEF or m == 0xFE):
                return None  # anything else before the scan: leave it to a full decoder
            if m == 0xDA:
                if sof < 0 or data[i + 4] != data[sof + 9]:
                    return None
                return b"".join(parts), i + 2 + ln, h, w
    except (IndexError, ValueError, struct.error):
        return None
    return None


class JpegImage:
    """A JPEG decoded lazily: :meth:`crop` decodes only the restart intervals the region needs
    when the file allows it (:attr:`banded`), or, for a plain baseline JPEG and with a
    ``regions`` decoder (:mod:`uavtrack.adapters.libjpeg`) that has seen its header decode whole
    before, only the rows and columns the region needs (:attr:`by_regions`); :meth:`array` the
    whole image (once). ``decode_ms`` adds up the decoding time spent so far. A damaged band,
    region or image gives None, never an exception."""

    def __init__(self, data: bytes, regions: RegionDecoder | None = None):
        t0 = time.perf_counter()
        self.data = data
        self._layout = _layout(data)
        self._full: NDArray[np.uint8] | None = None
        self._decoded = False
        self.chroma_420 = chroma_subsampled(data)  # the model-based centroid compares chroma at half resolution
        self._regions: RegionDecoder | None = None
        self._head: tuple[bytes, int] | None = None
        if self._layout is not None:
            self.decode_ms = (time.perf_counter() - t0) * 1e3  # the header and marker scan count as decoding
            self.shape: tuple[int, ...] = (self._layout.height, self._layout.width, 3)
            return
        head = canonical_header(data) if regions is not None else None
        self.decode_ms = (time.perf_counter() - t0) * 1e3
        if head is not None and regions.trusted(head[0]):
            self._regions, self._head = regions, (head[0], head[1])
            self.shape = (head[2], head[3], 3)
            return
        self._decode_all()
        self.shape = self._full.shape if self._full is not None else (0, 0, 0)
        if head is not None and self._full is not None and self._full.shape[:2] == (head[2], head[3]):
            regions.trust(head[0])  # a full decoder read this header: later frames with it decode by regions

    @property
    def banded(self) -> bool:
        """Decoded by restart intervals (the recorder's JPEGs)."""
        return self._layout is not None

    @property
    def by_regions(self) -> bool:
        """Decoded by regions through libjpeg-turbo's partial decompression (plain JPEGs)."""
        return self._regions is not None

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def _decode_all(self) -> None:
        t0 = time.perf_counter()
        self._full = decode_jpeg(self.data)
        if self._full is not None and self._full.ndim != 3:
            self._full = None
        self._decoded = True
        self.decode_ms += (time.perf_counter() - t0) * 1e3

    def array(self) -> NDArray[np.uint8] | None:
        """The whole image (H, W, 3) BGR, or None if it does not decode."""
        if not self._decoded:
            self._decode_all()
        return self._full

    def crop(self, x0: int, y0: int, x1: int, y1: int) -> NDArray[np.uint8] | None:
        """Pixels [y0:y1, x0:x1] (already clipped to the image) as (y1 - y0, x1 - x0, 3) BGR:
        only the restart intervals that cover them are decoded, when the file allows it."""
        lay = self._layout
        if self._regions is not None and self._head is not None and not self._decoded:
            t0 = time.perf_counter()
            sub = self._regions.decode(self._head[0], memoryview(self.data)[self._head[1]:], x0, y0, x1, y1)
            self.decode_ms += (time.perf_counter() - t0) * 1e3
            return sub
        if lay is None or self._decoded:
            full = self.array()
            return None if full is None else full[y0:y1, x0:x1]
        r0, r1 = y0 // 8, -(-y1 // 8)
        c0, c1 = x0 // lay.interval_px, -(-x1 // lay.interval_px)
        bh = min(r1 * 8, lay.height) - r0 * 8
        bw = min(c1 * lay.interval_px, lay.width) - c0 * lay.interval_px
        head = bytearray(self.data[:lay.end])
        struct.pack_into(">HH", head, lay.sof + 5, bh, bw)  # SOF: precision (1 byte), height, width
        data, parts = self.data, [bytes(head)]
        k = 0
        for r in range(r0, r1):
            for j in range(r * lay.per_row + c0, r * lay.per_row + c1):
                if k:
                    parts.append(bytes((0xFF, 0xD0 + (k - 1) % 8)))
                parts.append(data[lay.starts[j]:lay.stops[j]])
                k += 1
        parts.append(b"\xff\xd9")
        t0 = time.perf_counter()
        band = decode_jpeg(b"".join(parts))
        self.decode_ms += (time.perf_counter() - t0) * 1e3
        if band is None or band.ndim != 3 or band.shape[:2] != (bh, bw):
            return None
        return band[y0 - r0 * 8:y1 - r0 * 8, x0 - c0 * lay.interval_px:x1 - c0 * lay.interval_px]


def decoded_jpeg(data: bytes) -> JpegImage | None:
    """A JPEG decoded whole now, kept as a :class:`JpegImage` (None if it does not decode): the
    tracker reads its chroma sampling from it (4:2:0 spreads colour edges,
    :func:`uavtrack.core.detect.segment_blobs`), as it does from the workers' lazily decoded ones."""
    img = JpegImage(data)
    return img if img.array() is not None else None

