"""bench/lead_probe.py: the ridge probe recovers a linear map, the radar rule reads the band as the label."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from agent.sparcad.anchors import EGO_FRONT, LEAD_HALF_WIDTH, LEAD_RANGE  # noqa: E402
from bench.lead_probe import (  # noqa: E402
    choose_penalty,
    mae,
    pair_summary,
    radar_rule_gap,
    ridge_fit,
    ridge_predict,
)


def test_ridge_recovers_a_linear_map_and_cross_validation_keeps_the_penalty_small():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 5)) * [1.0, 10.0, 0.1, 3.0, 1.0] + 7.0
    y = x @ np.array([2.0, -0.5, 30.0, 0.0, 1.0]) + 4.0
    penalty = choose_penalty(x, y, np.arange(300) // 6)
    assert penalty == 0.1
    test = rng.normal(size=(50, 5)) + 7.0
    expected = test @ np.array([2.0, -0.5, 30.0, 0.0, 1.0]) + 4.0
    assert ridge_predict(ridge_fit(x, y, 1e-9), test) == pytest.approx(expected, rel=1e-6)


def test_radar_rule_takes_the_nearest_return_in_the_band():
    points = np.zeros((4, 7))
    points[:, :2] = [
        [EGO_FRONT + 12.0, 0.3],  # in the band
        [EGO_FRONT + 5.0, LEAD_HALF_WIDTH + 0.2],  # nearer, beside the band
        [EGO_FRONT - 1.0, 0.0],  # behind the front
        [EGO_FRONT + 30.0, -0.5],
    ]
    assert radar_rule_gap(points) == pytest.approx(12.0)
    assert radar_rule_gap(points[1:3]) == LEAD_RANGE


def test_mae_over_all_frames_and_those_with_a_lead():
    lead = np.array([[10.0, 0.0, 1.0], [40.0, 0.0, 0.0]])
    assert mae(np.array([12.0, 37.0]), lead[:, 0], lead) == (pytest.approx(2.5), pytest.approx(2.0))


def test_pair_summary_pairs_radar_rows_with_the_camera_row_after_them():
    errors = [4.0, 7.0, 5.0, 6.0, 6.0, 6.5]  # C+R, C per pair: differences -3, -1, -0.5
    rows = [{"ego_probe": (e, e)} for e in errors]
    summary = pair_summary(rows)
    assert summary["pairs"] == 3 and summary["radar_lower"] == 3
    assert summary["mean"] == pytest.approx(-1.5)
    assert (summary["radar_mean"], summary["camera_mean"]) == (pytest.approx(5.0), pytest.approx(6.5))
    assert summary["low"] < -1.5 < summary["high"]
    assert pair_summary(rows[:2]) is None
