"""Region decoding of plain baseline JPEGs through libjpeg-turbo (uavtrack.adapters.libjpeg):
exact against OpenCV's whole decode for every chroma sampling, only after a whole decode has
read the header, safe on damaged data, and the rig tracker gives the same estimates from it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavtrack.adapters.jpeg import JpegImage, canonical_header, decoded_jpeg, encode_jpeg
from uavtrack.adapters.libjpeg import region_decoder
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log
from uavtrack.tracking import RigTracker

DEC = region_decoder()
pytestmark = pytest.mark.skipif(DEC is None, reason="no libjpeg-turbo with partial decompression here")


def _image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Colour gradients plus noise: content in every block and in both chroma planes."""
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)), ((x + 2 * y) % 256)], axis=-1)
    return np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8)


def _plain(img: np.ndarray, sampling: str) -> bytes:
    return encode_jpeg(img, 90, sampling, restart=False)


def _admitted(data: bytes) -> JpegImage:
    JpegImage(data, DEC)  # the first image with a header is decoded whole, and its header trusted
    j = JpegImage(data, DEC)
    assert j.by_regions and not j.banded
    return j


@settings(max_examples=60, deadline=None)
@given(h=st.integers(9, 140), w=st.integers(9, 300), sampling=st.sampled_from(["444", "422", "420"]),
       seed=st.integers(0, 2**16), box=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
def test_a_region_of_a_plain_jpeg_decodes_to_exactly_the_whole_decode(h: int, w: int, sampling: str, seed: int,
                                                                      box) -> None:
    """Any rectangle, on images whose size is not a multiple of the MCU, with fancy chroma
    upsampling across the region's edges (4:2:0, 4:2:2)."""
    data = _plain(_image(np.random.default_rng(seed), h, w), sampling)
    full = decode_jpeg(data)
    j = _admitted(data)
    assert j.shape == (h, w, 3)
    xa, xb = sorted((int(box[0] * (w - 1)), int(box[1] * (w - 1)) + 1))
    ya, yb = sorted((int(box[2] * (h - 1)), int(box[3] * (h - 1)) + 1))
    xb, yb = max(xb, xa + 1), max(yb, ya + 1)
    crop = j.crop(xa, ya, xb, yb)
    assert crop is not None and np.array_equal(crop, full[ya:yb, xa:xb])
    assert j._full is None  # nothing decoded whole


def test_an_unseen_header_is_decoded_whole_first_and_comments_do_not_matter() -> None:
    rng = np.random.default_rng(1)
    data = _plain(_image(rng, 64, 96), "420")
    head, start, h, w = canonical_header(data)
    assert (h, w) == (64, 96) and data[start - 14:start - 12] == b"\xff\xda"
    fresh = _plain(_image(rng, 64, 96), "420")
    q = encode_jpeg(_image(rng, 64, 96), 75, "420", restart=False)  # other quantisation tables
    assert canonical_header(q)[0] != head
    if not DEC.trusted(canonical_header(q)[0]):
        first = JpegImage(q, DEC)
        assert not first.by_regions and first._full is not None
    assert JpegImage(q, DEC).by_regions
    # a COM and an APP1 segment (a camera's stamp, EXIF) leave the header libjpeg reads unchanged
    JpegImage(fresh, DEC)
    tagged = fresh[:2] + b"\xff\xfe\x00\x07frame" + b"\xff\xe1\x00\x06Exif" + fresh[2:]
    assert canonical_header(tagged)[0] == canonical_header(fresh)[0]
    j = JpegImage(tagged, DEC)
    assert j.by_regions and np.array_equal(j.crop(3, 20, 90, 50), decode_jpeg(fresh)[20:50, 3:90])


def test_other_files_are_not_decoded_by_regions() -> None:
    img = _image(np.random.default_rng(2), 48, 80)
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert canonical_header(prog) is None
    for _ in range(2):
        j = JpegImage(prog, DEC)
        assert not j.by_regions and np.array_equal(j.crop(1, 2, 30, 40), decode_jpeg(prog)[2:40, 1:30])
    for bad in (b"", b"not a jpeg", b"\xff\xd8\xff\xc0\x00", prog[:20]):
        assert canonical_header(bad) is None
    banded = encode_jpeg(img, 90, "444")  # the recorder's restart intervals keep their own path
    assert JpegImage(banded, DEC).banded and not JpegImage(banded, DEC).by_regions


def test_damaged_or_cut_scans_give_none_or_pixels_and_the_decoder_keeps_working() -> None:
    rng = np.random.default_rng(4)
    data = _plain(_image(rng, 128, 128), "420")
    full = decode_jpeg(data)
    _admitted(data)
    head, start, _, _ = canonical_header(data)
    n_none = 0
    for _ in range(60):
        bad = bytearray(data)
        for p in rng.integers(start, len(bad), 4):  # the scan only: the header stays trusted
            bad[p] ^= 1 << int(rng.integers(0, 8))
        j = JpegImage(bytes(bad), DEC)
        c = j.crop(10, 60, 120, 90)
        n_none += c is None
        # most flipped bits still read as valid codes (JPEG has no checksum): then the region is what
        # a whole decode of the same bytes gives; the ones libjpeg notices (a bad code, a marker)
        # give None instead of the grey it would fill in
        whole = decode_jpeg(bytes(bad))
        assert c is None or (whole is not None and np.array_equal(c, whole[60:90, 10:120]))
    assert n_none >= 1
    cut = JpegImage(data[: start + (len(data) - start) // 3], DEC)
    assert cut.by_regions and cut.crop(0, 100, 128, 128) is None  # rows that are not in the file
    assert np.array_equal(cut.crop(0, 0, 128, 16), full[:16])  # rows that are
    j = JpegImage(data, DEC)  # a region outside the image (a rig file whose size is not the image's)
    assert j.crop(100, 0, 140, 20) is None and j.crop(0, 120, 20, 130) is None and j.crop(5, 5, 5, 9) is None
    assert not DEC.broken and np.array_equal(JpegImage(data, DEC).crop(7, 7, 99, 99), full[7:99, 7:99])


def test_tracker_estimates_are_the_same_from_region_decoded_plain_jpegs(cruise_log) -> None:
    """The recorder's frames re-encoded as cameras write them (plain, 4:2:0)."""
    rig = load_rig_from_log(cruise_log)
    a, b = RigTracker(rig), RigTracker(rig)
    for k, (t, jpegs, stamps) in enumerate(frame_sets_of(cruise_log, rig)):
        if k >= 40:
            break
        plain = {c: _plain(decode_jpeg(d), "420") for c, d in jpegs.items()}
        lazy = {c: JpegImage(d, DEC) for c, d in plain.items()}
        ea = a.process(t, {c: decoded_jpeg(d) for c, d in plain.items()}, stamps)  # whole, its sampling known
        eb = b.process(t, lazy, stamps)
        assert ea.valid == eb.valid and ea.mode == eb.mode
        assert np.array_equal(ea.T_world_body, eb.T_world_body) and np.array_equal(ea.cov, eb.cov)
        if k > 0:  # after the first (full-frame, header-admitting) set only the ROIs are decoded
            assert all(j.by_regions and j._full is None for j in lazy.values())
