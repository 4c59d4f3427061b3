"""Map head: polyline anchors of `map_points` (x, y) points on the ground, SparseDrive's map decoder.

Keypoints for the deformable aggregation are the polyline's own points (z = 0); radar aggregation uses
the minimum point-to-segment distance to the polyline (SpaRC-AD eqs. 2-3). Classes are SparseDrive's
three map element types in its order, the order of the sensor labels (`sensors.observation.MapClass`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from agent.sparcad.config import ModelConfig
from agent.sparcad.decoder import SparseHead
from agent.sparcad.det_head import FOCAL_PRIOR
from agent.sparcad.ops import linear_relu_ln, polyline_distance

MAP_CLASSES = ("crossing", "divider", "boundary")


class PolylineEncoder(nn.Module):
    """SparseDrive's SparsePoint3DEncoder: the flattened points through Linear-ReLU-LN layers."""

    def __init__(self, points: int, dims: int) -> None:
        super().__init__()
        self.net = nn.Sequential(*linear_relu_ln(dims, 1, 2, points * 2))

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return self.net(anchor)


class PolylineKeypoints(nn.Module):
    """The polyline's points, lifted to the ground plane."""

    def forward(self, feat: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        b, n, _ = anchor.shape
        points = anchor.view(b, n, -1, 2)
        return torch.cat([points, torch.zeros_like(points[..., :1])], dim=-1)


class PolylineRefine(nn.Module):
    """Residual refinement of every point and the class logits."""

    def __init__(self, dims: int, points: int, num_classes: int) -> None:
        super().__init__()
        self.reg = nn.Sequential(*linear_relu_ln(dims, 2, 2), nn.Linear(dims, points * 2))
        self.cls = nn.Sequential(*linear_relu_ln(dims, 1, 2), nn.Linear(dims, num_classes))
        nn.init.constant_(self.cls[-1].bias, -math.log((1 - FOCAL_PRIOR) / FOCAL_PRIOR))

    def forward(
        self, feat: torch.Tensor, embed: torch.Tensor, anchor: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return anchor + self.reg(feat + embed), self.cls(feat)


def warp_polylines(anchor: torch.Tensor, prev2cur: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Static polylines (B, N, 2P) moved into the current ego frame; dt is unused (the map does not move)."""
    b, n, _ = anchor.shape
    points = anchor.view(b, n, -1, 2)
    rot, trans = prev2cur[:, None, None, :2, :2], prev2cur[:, None, None, :2, 3]
    return ((rot @ points[..., None])[..., 0] + trans).reshape(b, n, -1)


class MapHead(SparseHead):
    """SparseDrive's map decoder with radar aggregation by point-to-polyline distance."""

    kind = "map"

    def __init__(self, cfg: ModelConfig, anchors: np.ndarray) -> None:
        self.num_keypoints = cfg.map_points
        super().__init__(cfg, anchors.reshape(len(anchors), -1), cfg.num_map_temporal, cfg.radar_map_range)

    def make_encoder(self) -> nn.Module:
        return PolylineEncoder(self.cfg.map_points, self.cfg.embed_dims)

    def make_keypoints(self) -> nn.Module:
        return PolylineKeypoints()

    def make_refine(self) -> nn.Module:
        return PolylineRefine(self.cfg.embed_dims, self.cfg.map_points, self.cfg.num_map_classes)

    def radar_distance(self, anchor: torch.Tensor, radar_xyz: torch.Tensor) -> torch.Tensor:
        b, n, _ = anchor.shape
        return polyline_distance(radar_xyz[..., :2], anchor.view(b, n, -1, 2), self.r_max)

    def warp(self, anchor: torch.Tensor, prev2cur: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        return warp_polylines(anchor, prev2cur, dt)
