"""The lead label (the nearest actor ahead in the ego's band) and its loss, against hand-computed values and
a brute force over box corners."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.sparcad.anchors import EGO_FRONT, LEAD_HALF_WIDTH, LEAD_RANGE, lead_label
from agent.sparcad.det_head import encode_boxes
from agent.sparcad.losses import LEAD_WEIGHT, lead_loss
from agent.sparcad.train import TrainConfig
from agent.sparcad.validation import lead_error


def _boxes(rows: list[tuple[float, float, float, float, float, float]]) -> np.ndarray:
    """rows of (x, y, length, width, yaw, vx) -> encoded boxes."""
    a = np.array(rows, dtype=np.float64).reshape(-1, 6)
    lwh = np.column_stack([a[:, 2], a[:, 3], np.full(len(a), 1.5)])
    return encode_boxes(
        np.column_stack([a[:, :2], np.zeros(len(a))]), lwh, a[:, 4], np.column_stack([a[:, 5], 0 * a[:, 5]])
    )


def test_the_nearest_actor_in_the_band_leads():
    boxes = _boxes(
        [
            (30.0, 0.5, 4.0, 2.0, 0.0, 8.0),  # in the band, farther
            (10.0, 3.5, 4.0, 2.0, 0.0, 3.0),  # nearer, next lane
            (20.0, -1.0, 4.0, 2.0, 0.0, 6.0),  # in the band, nearest
            (-8.0, 0.0, 4.0, 2.0, 0.0, 9.0),  # behind
        ]
    )
    gap, speed, present = lead_label(boxes)
    assert gap == pytest.approx(20.0 - 2.0 - EGO_FRONT)
    assert (speed, present) == (pytest.approx(6.0), 1.0)


def test_a_crossing_box_counts_with_its_width_along_the_heading():
    # A car across the road whose length reaches 1 m into the band; along the heading it is 2 m wide.
    boxes = _boxes([(15.0, LEAD_HALF_WIDTH + 1.5, 5.0, 2.0, np.pi / 2, 0.0)])
    gap, speed, present = lead_label(boxes)
    assert gap == pytest.approx(15.0 - 1.0 - EGO_FRONT)
    assert present == 1.0


def test_no_lead_gives_the_range():
    far_or_aside = _boxes([(60.0, 0.0, 4.0, 2.0, 0.0, 5.0), (10.0, -4.0, 4.0, 2.0, 0.0, 5.0)])
    assert lead_label(far_or_aside).tolist() == [LEAD_RANGE, 0.0, 0.0]
    assert lead_label(np.zeros((0, 11))).tolist() == [LEAD_RANGE, 0.0, 0.0]


def _brute_force_lead(rows: np.ndarray) -> tuple[float, float, float]:
    best = None
    for x, y, length, width, yaw, vx in rows:
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        corners = local @ rot.T + [x, y]
        in_band = corners[:, 1].min() < LEAD_HALF_WIDTH and corners[:, 1].max() > -LEAD_HALF_WIDTH
        rear = corners[:, 0].min() - EGO_FRONT
        if x > EGO_FRONT and in_band and rear < LEAD_RANGE and (best is None or rear < best[0]):
            best = (rear, vx)
    if best is None:
        return LEAD_RANGE, 0.0, 0.0
    return max(best[0], 0.0), best[1], 1.0


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-20, 60),
            st.floats(-8, 8),
            st.floats(0.5, 12),
            st.floats(0.5, 3),
            st.floats(-np.pi, np.pi),
            st.floats(-5, 20),
        ),
        max_size=8,
    )
)
def test_lead_label_matches_a_brute_force_over_box_corners(rows):
    got = lead_label(_boxes(rows))
    assert got == pytest.approx(_brute_force_lead(np.array(rows).reshape(-1, 6)), abs=1e-6)


def test_lead_loss_by_hand():
    pred = torch.tensor([[12.0, 3.0], [35.0, 7.0]])
    gt = torch.tensor([[10.0, 5.0, 1.0], [40.0, 0.0, 0.0]])
    # Gap errors 2 and 5 m over 10 m; the speed error 2 m/s over 5 m/s counts only where an actor leads.
    expected = LEAD_WEIGHT * ((0.2 + 0.4) + 0.5) / 2
    assert lead_loss(pred, gt).item() == pytest.approx(expected)


def test_lead_error_counts_the_speed_only_where_an_actor_leads():
    assert lead_error(np.array([12.0, 3.0]), np.array([10.0, 5.0, 1.0])) == (2.0, 2.0)
    gap, speed = lead_error(np.array([35.0, 3.0]), np.array([LEAD_RANGE, 0.0, 0.0]))
    assert gap == pytest.approx(5.0) and np.isnan(speed)


@pytest.mark.parametrize("radar", [True, False])
def test_the_training_options_reach_the_model_config(radar):
    plain = TrainConfig(data="d", radar=radar).model_config()
    ours = TrainConfig(data="d", radar=radar, lead_head=True, ego_radar=True).model_config()
    assert not plain.lead_head and "ego_radar" not in plain.motion_layer_ops
    assert ours.lead_head and ("ego_radar" in ours.motion_layer_ops) == radar
