"""The one frame-set rule (uavtrack/framesets.py) on its own: the worker-equals-one-process tests
rest on it."""

from __future__ import annotations

from hypothesis import given, strategies as st

from uavtrack.framesets import FrameSetGrouper, group_frame_sets

CAMS = ("ext1", "ext2", "ext3")


def ti(sets):
    """(time, items) of each set."""
    return [(fs.t_ns, fs.items) for fs in sets]


def test_a_set_is_complete_when_every_camera_is_in() -> None:
    g = FrameSetGrouper(CAMS)
    assert g.add("ext1", 10, "a") == [] and g.add("ext2", 10, "b") == []
    assert ti(g.add("ext3", 10, "c")) == [(10, {"ext1": "a", "ext2": "b", "ext3": "c"})]
    assert g.flush() == []


def test_a_newer_stamp_closes_the_pending_set() -> None:
    g = FrameSetGrouper(CAMS)
    g.add("ext1", 10, "a")
    g.add("ext2", 10, "b")
    assert ti(g.add("ext1", 20, "a2")) == [(10, {"ext1": "a", "ext2": "b"})]  # ext3 dropped its frame
    assert ti(g.flush()) == [(20, {"ext1": "a2"})]


def test_an_older_stamp_closes_it_too() -> None:
    """Out-of-order stamps are not merged into the pending set."""
    g = FrameSetGrouper(CAMS)
    g.add("ext1", 20, "a")
    assert ti(g.add("ext2", 10, "b")) == [(20, {"ext1": "a"})]


def test_onboard_image_at_or_after_the_set_closes_it_before_is_ignored() -> None:
    g = FrameSetGrouper(CAMS)
    g.add("ext1", 10, "a")
    assert g.before_onboard(9) == []
    assert ti(g.before_onboard(10)) == [(10, {"ext1": "a"})]
    assert g.before_onboard(11) == []  # nothing pending


def test_a_repeated_camera_in_one_set_keeps_the_last_image() -> None:
    g = FrameSetGrouper(CAMS)
    g.add("ext1", 10, "a")
    g.add("ext1", 10, "a'")
    assert ti(g.flush()) == [(10, {"ext1": "a'"})]


def test_group_frame_sets_follows_the_grouper_and_skips_other_cameras() -> None:
    stream = [("ext1", 0, 1), ("ext2", 0, 2), ("down", 0, 9), ("ext3", 0, 3), ("ext1", 33, 4), ("other", 33, 0),
              ("ext2", 33, 5), ("ext3", 33, 6)]
    assert ti(group_frame_sets(stream, CAMS, "down")) == [(0, {"ext1": 1, "ext2": 2}), (0, {"ext3": 3}),
                                                            (33, {"ext1": 4, "ext2": 5, "ext3": 6})]


@given(st.lists(st.tuples(st.sampled_from(CAMS + ("down",)), st.integers(0, 5)), max_size=40))
def test_every_image_is_in_exactly_one_set_of_its_own_stamp(items) -> None:
    """Property: whatever the interleaving, each external image lands in one set (unless a later
    image of the same camera and stamp replaced it), every set holds one stamp, sets come out in
    input order, and no set is empty."""
    stream = [(c, t, k) for k, (c, t) in enumerate(items)]
    sets = [(fs.t_ns, fs.items) for fs in group_frame_sets(stream, CAMS, "down")]
    seen = [k for _, s in sets for k in s.values()]
    assert len(seen) == len(set(seen))
    ext = [(c, t, k) for c, t, k in stream if c != "down"]
    assert set(seen) <= {k for _, _, k in ext}
    for t, s in sets:
        assert s and all(stream[k][1] == t and stream[k][0] == cam for cam, k in s.items())
    firsts = [min(s.values()) for _, s in sets]
    assert firsts == sorted(firsts)
    # an image is missing only where a later one of the same camera replaced it inside one set
    missing = {k for _, _, k in ext} - set(seen)
    for k in missing:
        c, t = stream[k][0], stream[k][1]
        assert any(s.get(c, -1) > k and ts == t for ts, s in sets)


def test_cameras_with_known_offsets_form_one_set_per_exposure() -> None:
    """Offsets 0 / 5 / 11 ms with +-1 ms jitter: one set per exposure, each image with its own
    stamp, the set at their mean; a camera that dropped a frame leaves a set of two."""
    ms = 1_000_000
    g = FrameSetGrouper(CAMS, {"ext1": 0, "ext2": 5 * ms, "ext3": 11 * ms}, tolerance_ns=16 * ms)
    out = []
    for k in range(4):
        t0 = k * 33 * ms
        for cam, off, jit in (("ext1", 0, 1), ("ext2", 5, -1), ("ext3", 11, 0)):
            if k == 2 and cam == "ext2":
                continue  # dropped
            out += g.add(cam, t0 + (off + jit) * ms, (cam, k))
    out += g.flush()
    assert [sorted(fs.items) for fs in out] == [list(CAMS), list(CAMS), ["ext1", "ext3"], list(CAMS)]
    assert out[0].stamps == {"ext1": 1 * ms, "ext2": 4 * ms, "ext3": 11 * ms} and out[0].t_ns == 16 * ms // 3
    assert all(fs.items[c][1] == k for k, fs in enumerate(out) for c in fs.items)


def test_a_camera_repeating_inside_the_tolerance_starts_a_new_set() -> None:
    ms = 1_000_000
    g = FrameSetGrouper(CAMS, {"ext1": 0, "ext2": 0, "ext3": 0}, tolerance_ns=16 * ms)
    g.add("ext1", 0, "a")
    assert ti(g.add("ext1", 10 * ms, "b")) == [(0, {"ext1": "a"})]
