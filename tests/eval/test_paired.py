"""The paired route-by-route difference of two agents' driving scores."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from eval.paired import paired_difference


def test_hand_computed_interval():
    # Differences 1, 2, 3, 4: mean 2.5, sample sd sqrt(5/3), t(0.975, 3 dof) = 3.182446305.
    first = {"a": 11.0, "b": 12.0, "c": 13.0, "d": 14.0}
    second = dict.fromkeys(first, 10.0)
    result = paired_difference(first, second)
    half = 3.182446305 * math.sqrt(5 / 3) / 2
    assert result.routes == 4
    assert result.mean == pytest.approx(2.5)
    assert (result.low, result.high) == pytest.approx((2.5 - half, 2.5 + half))
    assert (result.first_higher, result.second_higher) == (4, 0)


def test_only_common_routes_count_and_ties_favour_neither():
    first = {"a": 50.0, "b": 70.0, "c": 30.0, "only_first": 100.0}
    second = {"a": 50.0, "b": 60.0, "c": 40.0, "only_second": 0.0}
    result = paired_difference(first, second)
    assert result.routes == 3
    assert result.mean == pytest.approx(0.0)
    assert (result.first_higher, result.second_higher) == (1, 1)


def test_equal_differences_give_a_zero_width_interval():
    result = paired_difference({"a": 3.0, "b": 8.0}, {"a": 1.0, "b": 6.0})
    assert result.low == result.mean == result.high == pytest.approx(2.0)


@given(st.lists(st.floats(0, 100), min_size=2, max_size=30), st.floats(-20, 20))
def test_swapping_the_agents_mirrors_the_interval(scores, shift):
    first = {str(i): s for i, s in enumerate(scores)}
    second = {str(i): s + shift * (i % 3) for i, s in enumerate(scores)}
    forward, backward = paired_difference(first, second), paired_difference(second, first)
    assert forward.mean == pytest.approx(-backward.mean, abs=1e-9)
    assert (forward.low, forward.high) == pytest.approx((-backward.high, -backward.low), abs=1e-9)
    assert forward.low <= forward.mean + 1e-9 <= forward.high + 2e-9


def test_wider_confidence_gives_a_wider_interval():
    rng = np.random.default_rng(0)
    first = {str(i): float(v) for i, v in enumerate(rng.uniform(0, 100, 20))}
    second = {str(i): float(v) for i, v in enumerate(rng.uniform(0, 100, 20))}
    narrow, wide = paired_difference(first, second, 0.8), paired_difference(first, second, 0.99)
    assert wide.low < narrow.low < narrow.high < wide.high


@pytest.mark.parametrize(
    ("first", "second", "confidence", "message"),
    [
        ({"a": 1.0}, {"a": 2.0}, 0.95, "two routes scored by both"),
        ({"a": 1.0, "b": 2.0}, {"c": 2.0, "d": 1.0}, 0.95, "got 0"),
        ({"a": 1.0, "b": 2.0}, {"a": 2.0, "b": 1.0}, 1.0, "confidence must lie in"),
    ],
)
def test_bad_input_is_refused(first, second, confidence, message):
    with pytest.raises(ValueError, match=message):
        paired_difference(first, second, confidence)
