"""The score threshold that bench/rescoring.py calibrates, on hand-built frames."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.rescoring import precision_threshold  # noqa: E402


def test_threshold_keeps_the_longest_prefix_that_is_precise_enough():
    # Two frames. In score order: 0.9 true, 0.8 false, 0.7 true, 0.6 false, 0.5 false.
    # Precision of the prefixes: 1, 1/2, 2/3, 2/4, 2/5; at 0.5 the longest is the first four.
    scores = [np.array([0.9, 0.6, 0.5]), np.array([0.8, 0.7])]
    distances = [
        np.array([[0.5], [9.0], [9.0]]),  # the 0.9 agent lies on the frame's one labelled agent
        np.array([[9.0, 9.0], [9.0, 1.0]]),  # the 0.7 agent on the second of two
    ]
    threshold, kept, true = precision_threshold(scores, distances, 0.5)
    assert (kept, true) == (4, 2)
    assert threshold == pytest.approx(0.55, abs=1e-6)  # between the last kept, 0.6, and the first dropped
    threshold, kept, true = precision_threshold(scores, distances, 0.9)
    assert (kept, true) == (1, 1)
    assert threshold == pytest.approx(0.85, abs=1e-6)


def test_a_matched_truth_is_not_matched_twice_and_nothing_precise_keeps_none():
    # Both agents lie on the same labelled agent: the higher-scored one takes it, the other is false.
    scores = [np.array([0.4, 0.3])]
    distances = [np.array([[0.1], [0.2]])]
    assert precision_threshold(scores, distances, 0.75) == (pytest.approx(0.35, abs=1e-6), 1, 1)
    assert precision_threshold([np.array([0.4])], [np.array([[5.0]])], 0.5) == (1.0, 0, 0)


def test_no_cut_between_equal_scores_and_all_kept_gives_zero():
    # In score order: 0.5 true, 0.4 true, 0.4 false, 0.3 false. At precision 0.9 the first two would do,
    # but a threshold cannot keep one 0.4 and drop the other: only the 0.5 is kept.
    scores = [np.array([0.5, 0.4]), np.array([0.4, 0.3])]
    distances = [np.array([[0.1, 9.0], [9.0, 0.1]]), np.array([[9.0], [9.0]])]
    threshold, kept, true = precision_threshold(scores, distances, 0.9)
    assert (kept, true) == (1, 1)
    assert 0.4 < threshold < 0.5
    threshold, kept, true = precision_threshold([np.array([0.7, 0.2])], [np.array([[0.0], [0.5]])], 0.5)
    assert (threshold, kept, true) == (pytest.approx(0.1, abs=1e-6), 2, 1)
