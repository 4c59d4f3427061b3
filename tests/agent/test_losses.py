"""Losses: matching recovers a permutation, perfect predictions cost nothing, polylines match both ways."""

from __future__ import annotations

import pytest
import torch
from sparcad_helpers import synthetic_targets

from agent.sparcad.losses import _winner_take_all, depth_loss, detection_loss, map_loss, match_boxes


def test_hungarian_matching_recovers_a_permutation(cfg):
    targets = synthetic_targets(cfg)
    gt, labels = targets.boxes[0], targets.labels[0]
    order = torch.tensor([2, 0, 3, 1])
    boxes = torch.zeros(10, 11)
    boxes[[5, 1, 7, 3]] = gt[order]
    logits = torch.full((10, cfg.num_classes), -4.0)
    rows, cols = match_boxes(logits, boxes, gt, labels, cfg)
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {5: 2, 1: 0, 7: 3, 3: 1}


def test_perfect_detections_have_no_box_loss_and_low_class_loss(cfg):
    targets = synthetic_targets(cfg)
    gt = targets.boxes[0]
    boxes = torch.randn(1, 12, 11) * 30
    boxes[0, :4] = gt
    good = torch.full((1, 12, cfg.num_classes), -9.0)
    good[0, :4, 0] = 9.0
    cls, box, assignment = detection_loss([good], [boxes], targets, cfg)
    assert box.item() < 1e-6 and cls.item() < 1e-3
    assert sorted(assignment[0][0].tolist()) == [0, 1, 2, 3]
    bad_cls, _, _ = detection_loss([torch.zeros_like(good)], [boxes], targets, cfg)
    assert bad_cls > 100 * cls


def test_map_points_match_in_either_direction(cfg):
    targets = synthetic_targets(cfg)
    lines = targets.map_points[0]
    points = torch.randn(1, 6, cfg.map_points * 2) * 20
    points[0, :4] = lines.flip(1).reshape(4, -1)  # every line predicted back to front
    logits = torch.full((1, 6, cfg.num_map_classes), -9.0)
    logits[0, torch.arange(4), targets.map_labels[0]] = 9.0
    _, pts = map_loss([logits], [points], targets, cfg)
    assert pts.item() < 1e-5


def test_winner_take_all_picks_the_closest_mode():
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    reg = torch.stack([gt[0] + 5, gt[0] + 0.1, gt[0] - 3])[None]
    cls = torch.tensor([[0.0, -5.0, 0.0]])
    focal, l1 = _winner_take_all(cls, reg, gt, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(l1, torch.tensor(0.2))
    focal_good, _ = _winner_take_all(
        torch.tensor([[-5.0, 5.0, -5.0]]), reg, gt, torch.ones(1, 2, dtype=torch.bool)
    )
    assert focal_good < focal


def test_depth_loss_uses_the_nearest_surface_per_cell(cfg):
    gt = torch.zeros(1, 1, 8, 8)
    gt[..., :4, :4] = 10.0
    gt[..., 0, 0] = 4.0  # the nearest surface wins the cell
    pred = [torch.full((1, 2, 2), 4.0)]
    pred[0][0, 0, 1] = 10.0
    pred[0][0, 1, 0] = 99.0  # no ground truth there: ignored
    assert depth_loss(pred, gt, cfg).item() == 0.0
    gt[..., 4:, 4:] = 20.0  # a second cell with ground truth, 16 m beyond the prediction of 4
    pred[0][0, 0, 0] = 1.0  # 3 m short of the nearest surface, 4
    weight = cfg.loss_weights.depth
    assert depth_loss(pred, gt, cfg).item() == pytest.approx(weight * (3.0 + 16.0) / 2)
    gt[..., 4:, 4:] = cfg.max_depth + 1.0  # beyond the depth range: not a label
    assert depth_loss(pred, gt, cfg).item() == pytest.approx(weight * 3.0)
