"""The run topics' JSON encoding: the fast path equals the reference (_clean, then json.dumps)."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from uavtrack.logformat.runlog import _clean, encode_json

_leaf = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**40, 2**40), st.booleans(), st.none(),
    st.text(max_size=5), st.binary(max_size=5),
    st.floats(allow_nan=True, allow_infinity=True).map(np.float64),
    st.integers(-1000, 1000).map(np.int64), st.booleans().map(np.bool_),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4).map(lambda v: np.array(v, float)),
    st.lists(st.integers(-9, 9), max_size=4).map(lambda v: np.array(v, np.int64)))
_obj = st.recursive(_leaf, lambda kids: st.one_of(
    st.lists(kids, max_size=4), st.lists(kids, max_size=3).map(tuple),
    st.dictionaries(st.text(max_size=4), kids, max_size=4)), max_leaves=20)


def _reference(obj) -> bytes:  # noqa: ANN001
    return json.dumps(_clean(obj), separators=(",", ":")).encode()


@given(_obj)
@example(obj=[np.inf, np.False_])  # a non-finite number beside a numpy bool: the cleaning path
def test_fast_json_equals_the_cleaned_encoding(obj) -> None:  # noqa: ANN001
    out = encode_json(obj)
    assert out == _reference(obj)
    json.loads(out)  # and it is strict JSON (no NaN / Infinity tokens)
