"""JPEG encoding with one restart interval per MCU row, and decoding such a JPEG by bands of rows.

A baseline JPEG is one entropy-coded scan; nothing in it can be decoded without everything before
it. With a restart interval (DRI) of one MCU row, every MCU row starts with its DC predictors
reset and byte-aligned after an RST marker (ITU-T T.81, sec. B.2.4.4 and F.1.2.3), so the rows
[r0, r1) are a valid JPEG of their own: the original headers with the frame height set to the
band's, those rows' restart intervals with their RST markers renumbered from RST0, and EOI. With
4:4:4 (or one-component) sampling no decoding step crosses an 8-pixel block row (no chroma
upsampling), so the band decodes to exactly the full decode's rows (checked by
``tests/test_jpeg_band.py`` and ``python -m benchmarks.jpeg_band_decode``): the rig tracker then
decodes only the rows of its search regions (~0.2 ms for an 80-pixel band of a 640x480 image
against ~1.35 ms for the whole image). Any other layout (no restart markers, subsampled chroma,
progressive, damaged markers) falls back to decoding the whole image.

:class:`JpegImage` is what the tracker is handed instead of a decoded array; the OpenCV calls sit
here (``cv2.imencode`` / ``cv2.imdecode``).
"""

from __future__ import annotations

import re
import struct
import time

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters.opencv import decode_jpeg

SAMPLING = {"444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, "422": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
            "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420}
_MCU_W = {"444": 8, "422": 16, "420": 16}
_RST = re.compile(rb"\xff[\xd0-\xd7]")  # in entropy-coded data 0xFF is followed by 0x00 or a marker
_SOF_BASELINE = (0xC0, 0xC1)  # Huffman, sequential (baseline / extended)


def encode_jpeg(img: NDArray[np.uint8], quality: int = 90, sampling: str = "444") -> bytes:
    """JPEG of an image (BGR or grey) with a restart interval of one MCU row (+0.3-0.8 % size on
    the recorded cameras, ``benchmarks/results/jpeg_band_decode.json``); decoders that ignore
    restart markers decode it exactly as without them."""
    mcu_w = 8 if img.ndim == 2 else _MCU_W[sampling]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_RST_INTERVAL, -(-img.shape[1] // mcu_w)]
    if img.ndim == 3:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, SAMPLING[sampling]]
    ok, buf = cv2.imencode(".jpg", img, params)
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _row_layout(data: bytes) -> tuple[int, int, int, int, list[bytes]] | None:
    """(SOF offset, end of headers, height, width, entropy-coded segment per MCU row), or None when
    the JPEG cannot be decoded by rows exactly (see the module docstring)."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i, n_data = 2, len(data)
    sof = dri = -1
    h = w = 0
    try:
        while True:
            while data[i] == 0xFF and data[i + 1] == 0xFF:  # fill bytes
                i += 1
            if data[i] != 0xFF:
                return None
            m = data[i + 1]
            ln = struct.unpack_from(">H", data, i + 2)[0]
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
            i += 2 + ln
            if i >= n_data:
                return None
    except (IndexError, struct.error):
        return None
    rows = -(-h // 8)
    if h == 0 or w == 0 or dri != -(-w // 8) or not data.endswith(b"\xff\xd9"):
        return None
    scan = data[end:-2]
    marks = [mm.start() for mm in _RST.finditer(scan)]
    if len(marks) != rows - 1 or any(scan[p + 1] != 0xD0 + k % 8 for k, p in enumerate(marks)):
        return None
    starts = [0] + [p + 2 for p in marks]
    stops = marks + [len(scan)]
    return sof, end, h, w, [scan[a:b] for a, b in zip(starts, stops)]


class JpegImage:
    """A JPEG decoded lazily: :meth:`crop` decodes only the MCU rows the region needs when the
    file allows it (:attr:`banded`), :meth:`array` the whole image (once). ``decode_ms`` adds up
    the decoding time spent so far. A damaged band or image gives None, never an exception."""

    def __init__(self, data: bytes):
        t0 = time.perf_counter()
        self.data = data
        self._layout = _row_layout(data)
        self._full: NDArray[np.uint8] | None = None
        self._decoded = False
        self.decode_ms = (time.perf_counter() - t0) * 1e3  # the header and marker scan count as decoding
        if self._layout is not None:
            _, _, h, w, _ = self._layout
            self.shape: tuple[int, ...] = (h, w, 3)
        else:
            self._decode_all()
            self.shape = self._full.shape if self._full is not None else (0, 0, 0)

    @property
    def banded(self) -> bool:
        return self._layout is not None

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
        """Pixels [y0:y1, x0:x1] (already clipped to the image) as (y1 - y0, x1 - x0, 3) BGR."""
        if self._layout is None or self._decoded:
            full = self.array()
            return None if full is None else full[y0:y1, x0:x1]
        sof, end, h, w, segs = self._layout
        r0, r1 = y0 // 8, -(-y1 // 8)
        head = bytearray(self.data[:end])
        struct.pack_into(">H", head, sof + 5, min(r1 * 8, h) - r0 * 8)
        parts = [bytes(head)]
        for k, s in enumerate(segs[r0:r1]):
            if k:
                parts.append(bytes((0xFF, 0xD0 + (k - 1) % 8)))
            parts.append(s)
        parts.append(b"\xff\xd9")
        t0 = time.perf_counter()
        band = decode_jpeg(b"".join(parts))
        self.decode_ms += (time.perf_counter() - t0) * 1e3
        if band is None or band.ndim != 3 or band.shape[0] != min(r1 * 8, h) - r0 * 8 or band.shape[1] != w:
            return None
        return band[y0 - r0 * 8:y1 - r0 * 8, x0:x1]
