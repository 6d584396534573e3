"""Decoding a region of a plain baseline JPEG with libjpeg-turbo's partial decompression.

A JPEG without restart markers is one entropy-coded scan: no byte of it can be decoded without
every byte before it (ITU-T T.81, sec. F.1.2). What can be skipped is everything that is not
entropy decoding: libjpeg-turbo's ``jpeg_skip_scanlines`` Huffman-decodes the rows above a
region without the inverse DCT, upsampling or colour conversion, ``jpeg_crop_scanline`` limits
those to the region's iMCU columns, and decoding stops after the region's last row
(libjpeg-turbo's libjpeg.txt, "Partial image decompression"). On our 640 x 480 frames a 128 x 96
region in the middle costs a quarter (4:4:4) to a half (4:2:0) of a whole decode, less near the top
(``python -m benchmarks.jpeg_band_decode``).

OpenCV links its own libjpeg without exposing these calls; the library used here is the
libjpeg-turbo that Pillow's wheels bundle (``pillow.libs/libjpeg-*.so.62``,
``PIL/.dylibs/libjpeg*.dylib``; Pillow comes with matplotlib), else the system's
``libjpeg.so.62`` if it is libjpeg-turbo (has ``jpeg_skip_scanlines``). None found (Windows
wheels link it statically): :func:`region_decoder` returns None and the caller decodes whole
images as before.

**Errors.** libjpeg reports a fatal error by calling ``error_exit``, which must not return; from
Python it cannot unwind the C stack (setjmp / longjmp), so this adapter never lets libjpeg meet
a fatal error. The only fatal errors libjpeg raises while decoding a baseline scan come from the
headers (tables, frame, scan) and from the calling sequence: damaged entropy-coded data only
raises warnings and decodes as grey (checked in libjpeg-turbo 3.x's ``jdhuff.c``, ``jdmarker.c``,
``jdapistd.c``). So :class:`RegionDecoder` hands libjpeg only a header byte-identical (without
its APPn / COM segments) to one that OpenCV has decoded before in this process (:meth:`trust`),
followed by the frame's own scan; a region whose decoding raised any warning gives None (the
caller counts a corrupt region). Should ``error_exit`` ever be reached anyway, the decoder marks
itself broken and every later call returns None (whole-image decoding takes over).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import glob
import os
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

JPEG_LIB_VERSION = 62  # the libjpeg 6.2 ABI libjpeg-turbo builds by default (soname .so.62)
TRUSTED_MAX = 64  # headers kept (a camera keeps one; a log's few cameras, a handful)
JCS_EXT_BGR = 8  # libjpeg-turbo's colour-space extension: B, G, R bytes per pixel


class _ErrorMgr(ctypes.Structure):
    """``struct jpeg_error_mgr`` (jpeglib.h)."""
    _fields_ = [("error_exit", ctypes.c_void_p), ("emit_message", ctypes.c_void_p),
                ("output_message", ctypes.c_void_p), ("format_message", ctypes.c_void_p),
                ("reset_error_mgr", ctypes.c_void_p), ("msg_code", ctypes.c_int),
                ("msg_parm", ctypes.c_char * 80), ("trace_level", ctypes.c_int),
                ("num_warnings", ctypes.c_long), ("jpeg_message_table", ctypes.c_void_p),
                ("last_jpeg_message", ctypes.c_int), ("addon_message_table", ctypes.c_void_p),
                ("first_addon_message", ctypes.c_int), ("last_addon_message", ctypes.c_int)]


_i, _u, _p = ctypes.c_int, ctypes.c_uint, ctypes.c_void_p


class _Decompress(ctypes.Structure):
    """``struct jpeg_decompress_struct`` for JPEG_LIB_VERSION 62 (jpeglib.h; 632 bytes on LP64)."""
    _fields_ = [("err", ctypes.POINTER(_ErrorMgr)), ("mem", _p), ("progress", _p), ("client_data", _p),
                ("is_decompressor", _i), ("global_state", _i), ("src", _p),
                ("image_width", _u), ("image_height", _u), ("num_components", _i), ("jpeg_color_space", _i),
                ("out_color_space", _i), ("scale_num", _u), ("scale_denom", _u), ("output_gamma", ctypes.c_double),
                ("buffered_image", _i), ("raw_data_out", _i), ("dct_method", _i), ("do_fancy_upsampling", _i),
                ("do_block_smoothing", _i), ("quantize_colors", _i), ("dither_mode", _i),
                ("two_pass_quantize", _i), ("desired_number_of_colors", _i), ("enable_1pass_quant", _i),
                ("enable_external_quant", _i), ("enable_2pass_quant", _i),
                ("output_width", _u), ("output_height", _u), ("out_color_components", _i),
                ("output_components", _i), ("rec_outbuf_height", _i), ("actual_number_of_colors", _i),
                ("colormap", _p), ("output_scanline", _u), ("input_scan_number", _i), ("input_iMCU_row", _u),
                ("output_scan_number", _i), ("output_iMCU_row", _u), ("coef_bits", _p),
                ("quant_tbl_ptrs", _p * 4), ("dc_huff_tbl_ptrs", _p * 4), ("ac_huff_tbl_ptrs", _p * 4),
                ("data_precision", _i), ("comp_info", _p), ("progressive_mode", _i), ("arith_code", _i),
                ("arith_dc_L", ctypes.c_uint8 * 16), ("arith_dc_U", ctypes.c_uint8 * 16),
                ("arith_ac_K", ctypes.c_uint8 * 16), ("restart_interval", _u), ("saw_JFIF_marker", _i),
                ("JFIF_major_version", ctypes.c_uint8), ("JFIF_minor_version", ctypes.c_uint8),
                ("density_unit", ctypes.c_uint8), ("X_density", ctypes.c_uint16), ("Y_density", ctypes.c_uint16),
                ("saw_Adobe_marker", _i), ("Adobe_transform", ctypes.c_uint8), ("CCIR601_sampling", _i),
                ("marker_list", _p), ("max_h_samp_factor", _i), ("max_v_samp_factor", _i),
                ("min_DCT_scaled_size", _i), ("total_iMCU_rows", _u), ("sample_range_limit", _p),
                ("comps_in_scan", _i), ("cur_comp_info", _p * 4), ("MCUs_per_row", _u), ("MCU_rows_in_scan", _u),
                ("blocks_in_MCU", _i), ("MCU_membership", _i * 10), ("Ss", _i), ("Se", _i), ("Ah", _i), ("Al", _i),
                ("unread_marker", _i), ("modules", _p * 11)]


_ERROR_EXIT = ctypes.CFUNCTYPE(None, ctypes.c_void_p)
_OUTPUT_MESSAGE = ctypes.CFUNCTYPE(None, ctypes.c_void_p)


def _candidates() -> Iterator[str]:
    try:
        import PIL
        base = os.path.dirname(PIL.__file__)
        yield from sorted(glob.glob(os.path.join(base, "..", "pillow.libs", "libjpeg*.so.62*")))
        yield from sorted(glob.glob(os.path.join(base, ".dylibs", "libjpeg.62*.dylib")))
    except ImportError:
        pass
    found = ctypes.util.find_library("jpeg")
    if found:
        yield found
    yield "libjpeg.so.62"


def _load() -> ctypes.CDLL | None:
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        if all(hasattr(lib, f) for f in ("jpeg_skip_scanlines", "jpeg_crop_scanline", "jpeg_mem_src",
                                         "jpeg_CreateDecompress")):
            _declare(lib)
            return lib
    return None


def _declare(lib: ctypes.CDLL) -> None:
    D = ctypes.POINTER(_Decompress)
    lib.jpeg_std_error.argtypes, lib.jpeg_std_error.restype = [ctypes.POINTER(_ErrorMgr)], ctypes.c_void_p
    lib.jpeg_CreateDecompress.argtypes, lib.jpeg_CreateDecompress.restype = [D, _i, ctypes.c_size_t], None
    lib.jpeg_destroy_decompress.argtypes, lib.jpeg_destroy_decompress.restype = [D], None
    lib.jpeg_abort_decompress.argtypes, lib.jpeg_abort_decompress.restype = [D], None
    lib.jpeg_mem_src.argtypes, lib.jpeg_mem_src.restype = [D, ctypes.c_char_p, ctypes.c_ulong], None
    lib.jpeg_read_header.argtypes, lib.jpeg_read_header.restype = [D, _i], _i
    lib.jpeg_start_decompress.argtypes, lib.jpeg_start_decompress.restype = [D], _i
    lib.jpeg_crop_scanline.argtypes = [D, ctypes.POINTER(_u), ctypes.POINTER(_u)]
    lib.jpeg_crop_scanline.restype = None
    lib.jpeg_skip_scanlines.argtypes, lib.jpeg_skip_scanlines.restype = [D, _u], _u
    lib.jpeg_read_scanlines.argtypes, lib.jpeg_read_scanlines.restype = [D, ctypes.c_void_p, _u], _u


class RegionDecoder:
    """Decodes rectangles of plain baseline JPEGs (colour, any chroma sampling) through
    libjpeg-turbo's partial decompression, to the pixels a whole decode gives there. One per
    process (not thread-safe); :meth:`trust` a header before its images are decoded here."""

    def __init__(self, lib: ctypes.CDLL):
        self._lib = lib
        self._err = _ErrorMgr()
        lib.jpeg_std_error(ctypes.byref(self._err))
        self.broken = False
        self._error_exit = _ERROR_EXIT(self._on_error)  # kept referenced: libjpeg holds the pointers
        self._output_message = _OUTPUT_MESSAGE(lambda _c: None)  # warnings are counted, not printed
        self._err.error_exit = ctypes.cast(self._error_exit, ctypes.c_void_p)
        self._err.output_message = ctypes.cast(self._output_message, ctypes.c_void_p)
        self._c = _Decompress()
        self._c.err = ctypes.pointer(self._err)
        lib.jpeg_CreateDecompress(ctypes.byref(self._c), JPEG_LIB_VERSION, ctypes.sizeof(_Decompress))
        self._trusted: dict[bytes, None] = {}  # insertion-ordered: the oldest go first past TRUSTED_MAX
        self._read_scanlines = lib.jpeg_read_scanlines

    def _on_error(self, _cinfo: int) -> None:
        self.broken = True

    def __del__(self) -> None:
        if not getattr(self, "broken", True):
            self._lib.jpeg_destroy_decompress(ctypes.byref(self._c))

    def trusted(self, header: bytes) -> bool:
        return header in self._trusted

    def trust(self, header: bytes) -> None:
        """Admit a canonical header (:func:`uavtrack.adapters.jpeg.canonical_header`) whose image a
        full decoder read."""
        if len(self._trusted) >= TRUSTED_MAX:
            del self._trusted[next(iter(self._trusted))]
        self._trusted[header] = None

    def decode(self, header: bytes, scan: memoryview | bytes, x0: int, y0: int, x1: int,
               y1: int) -> NDArray[np.uint8] | None:
        """Pixels [y0:y1, x0:x1] as (y1 - y0, x1 - x0, 3) BGR of the JPEG ``header`` (trusted,
        :func:`uavtrack.adapters.jpeg.canonical_header`) + ``scan`` (the frame's bytes from its
        scan data on); None if the decoder is broken, the header not trusted, the region not
        inside the image, or its decoding met damaged data."""
        if self.broken or header not in self._trusted:
            return None
        lib, c, ref = self._lib, self._c, ctypes.byref(self._c)
        buf = header + bytes(scan)
        self._err.num_warnings = 0
        lib.jpeg_mem_src(ref, buf, len(buf))
        lib.jpeg_read_header(ref, 1)
        if not (0 <= x0 < x1 <= c.image_width and 0 <= y0 < y1 <= c.image_height):
            lib.jpeg_abort_decompress(ref)  # libjpeg's crop would raise a fatal error: not asked
            return None
        c.out_color_space = JCS_EXT_BGR
        lib.jpeg_start_decompress(ref)
        if self.broken or c.output_components != 3:
            lib.jpeg_abort_decompress(ref)
            return None
        W = c.output_width
        # with subsampled chroma, one iMCU column each side: fancy upsampling at a crop's edge sees no
        # neighbour and would differ from the whole decode there (jpeg_skip_scanlines keeps the
        # rows above exact: no row margin; tests/test_libjpeg.py)
        pad = 8 * c.max_h_samp_factor if c.max_h_samp_factor > 1 else 0
        cx0, cx1 = max(0, x0 - pad), min(W, x1 + pad)
        xo, wd = _u(cx0), _u(cx1 - cx0)
        lib.jpeg_crop_scanline(ref, ctypes.byref(xo), ctypes.byref(wd))
        if y0 and lib.jpeg_skip_scanlines(ref, y0) != y0:
            lib.jpeg_abort_decompress(ref)
            return None
        out = np.empty((y1 - y0, wd.value, 3), np.uint8)
        n = y1 - y0
        rows = (out.ctypes.data + np.arange(n, dtype=np.uintp) * out.strides[0]).astype(np.uintp)
        base, step, read = rows.ctypes.data, rows.itemsize, self._read_scanlines
        done = 0
        while done < n:  # libjpeg gives rec_outbuf_height rows (1 or 2) a call
            got = read(ref, base + done * step, n - done)
            if got == 0:
                break
            done += got
        lib.jpeg_abort_decompress(ref)
        if self.broken or done < n or self._err.num_warnings:
            return None
        return out[:, x0 - xo.value:x1 - xo.value]


@functools.cache
def region_decoder() -> RegionDecoder | None:
    """This process's decoder (made on first use), or None without a usable libjpeg-turbo."""
    lib = _load()
    dec = RegionDecoder(lib) if lib is not None else None
    return dec if dec is not None and not dec.broken else None
