"""Row-band JPEG decoding (uavtrack.adapters.jpeg): exact against the full decode, safe on other and
damaged JPEGs, and the rig tracker gives the same estimates from lazily decoded frames."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import cv2

from uavtrack.adapters.jpeg import JpegImage, encode_jpeg, restart_interval
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log
from uavtrack.tracking import RigTracker


def _image(rng: np.random.Generator, h: int, w: int, grey: bool = False) -> np.ndarray:
    """Smooth colour gradients plus noise: content in every block, like a rendered frame."""
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)), ((x + y) % 256)], axis=-1)
    img = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
    return img[:, :, 1].copy() if grey else img


@given(h=st.integers(9, 120), w=st.integers(9, 400), grey=st.booleans(), seed=st.integers(0, 2**16),
       box=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
def test_a_region_decodes_to_exactly_the_full_decode(h: int, w: int, grey: bool, seed: int, box) -> None:
    """Regions cutting restart intervals anywhere, on images whose rows hold one or many intervals
    (a 400-px row: 50 MCUs, 10 intervals of 5) and whose size is not a multiple of 8."""
    data = encode_jpeg(_image(np.random.default_rng(seed), h, w, grey), 90, "444")
    full = decode_jpeg(data)
    img = JpegImage(data)
    assert img.banded and img.shape == (h, w, 3)
    assert img._layout.per_row == -(-w // 8) // restart_interval(w)
    xa, xb = sorted((int(box[0] * (w - 1)), int(box[1] * (w - 1)) + 1))
    ya, yb = sorted((int(box[2] * (h - 1)), int(box[3] * (h - 1)) + 1))
    crop = img.crop(xa, ya, max(xb, xa + 1), max(yb, ya + 1))
    assert np.array_equal(crop, full[ya:max(yb, ya + 1), xa:max(xb, xa + 1)])


def test_other_layouts_fall_back_to_the_whole_image() -> None:
    img = _image(np.random.default_rng(3), 64, 160)
    plain = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()  # no restart markers
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    # 20 MCUs a row: intervals of 3 do not tile the rows
    untiled = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_RST_INTERVAL, 3, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])[1].tobytes()
    for data in (plain, prog, untiled, encode_jpeg(img, 90, "420"), encode_jpeg(img, 90, "422")):
        j = JpegImage(data)
        assert not j.banded
        assert np.array_equal(j.crop(5, 9, 40, 33), decode_jpeg(data)[9:33, 5:40])


def test_damaged_jpegs_give_none_or_pixels_never_an_exception() -> None:
    rng = np.random.default_rng(4)
    data = encode_jpeg(_image(rng, 96, 96), 90, "444")
    assert JpegImage(data[: len(data) // 2]).banded is False  # cut: no EOI, rows missing
    for _ in range(50):
        bad = bytearray(data)
        for p in rng.integers(0, len(bad), 3):
            bad[p] ^= 1 << int(rng.integers(0, 8))
        j = JpegImage(bytes(bad))
        for c in (j.crop(0, 40, 96, 60), j.array()):
            assert c is None or c.dtype == np.uint8
    assert JpegImage(b"").shape[0] == 0 and JpegImage(b"not a jpeg").array() is None


def test_tracker_estimates_are_the_same_from_lazily_decoded_frames(cruise_log) -> None:
    rig = load_rig_from_log(cruise_log)
    names = {c.name for c in rig.cameras}
    a, b = RigTracker(rig), RigTracker(rig)
    n_banded = 0
    for k, (t, jpegs, stamps) in enumerate(frame_sets_of(cruise_log, rig)):
        if k >= 60:
            break
        lazy = {c: JpegImage(d) for c, d in jpegs.items()}
        n_banded += sum(j.banded for j in lazy.values())
        ea = a.process(t, {c: decode_jpeg(d) for c, d in jpegs.items()}, stamps)
        eb = b.process(t, lazy, stamps)
        assert ea.valid == eb.valid and ea.mode == eb.mode
        assert np.array_equal(ea.T_world_body, eb.T_world_body) and np.array_equal(ea.cov, eb.cov)
        # after the first (full-frame) set only the ROI rows are decoded
        if k > 0:
            assert all(j._full is None for j in lazy.values())
    assert n_banded == 60 * len(names)  # the recorder writes row-decodable JPEGs


@pytest.mark.parametrize("sampling", ["444", "420"])
def test_encoded_jpegs_decode_like_plain_ones(sampling: str) -> None:
    """The restart markers change the file, not the pixels."""
    img = _image(np.random.default_rng(5), 48, 72)
    plain = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                       {"444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
                                        "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420}[sampling]])[1].tobytes()
    assert np.array_equal(decode_jpeg(encode_jpeg(img, 90, sampling)), decode_jpeg(plain))
