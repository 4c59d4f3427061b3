"""Planar geometry: oriented boxes, polygon overlap (separating axes), frame transforms."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def box_corners(centre: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners (N, 4, 2) of oriented boxes, counter-clockwise from front-left.

    centre: (N, 2); yaw, length, width: (N,).
    """
    centre = np.atleast_2d(centre)
    yaw = np.atleast_1d(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    hl = np.atleast_1d(length)[:, None] / 2
    hw = np.atleast_1d(width)[:, None] / 2
    local_x = np.array([1.0, -1.0, -1.0, 1.0])[None] * hl
    local_y = np.array([1.0, 1.0, -1.0, -1.0])[None] * hw
    x = centre[:, 0:1] + c[:, None] * local_x - s[:, None] * local_y
    y = centre[:, 1:2] + s[:, None] * local_x + c[:, None] * local_y
    return np.stack([x, y], axis=-1)


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Whether convex quadrilaterals overlap (separating axis theorem), vectorised.

    corners_a: (4, 2) one box against corners_b (N, 4, 2), or (N, 4, 2) pairwise with (N, 4, 2).
    Returns (N,) bool; touching edges count as overlap.
    """
    b = corners_b if corners_b.ndim == 3 else corners_b[None]
    a = np.broadcast_to(corners_a, b.shape) if corners_a.ndim == 2 else corners_a
    separated = np.zeros(len(b), dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=1) - poly  # (N, 4, 2)
        axes = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (N, 4, 2)
        proj_a = np.einsum("nkd,nmd->nkm", axes, a)
        proj_b = np.einsum("nkd,nmd->nkm", axes, b)
        gap = (proj_a.min(axis=2) > proj_b.max(axis=2)) | (proj_b.min(axis=2) > proj_a.max(axis=2))
        separated |= gap.any(axis=1)
    return ~separated


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P,) bool: points (P, 2) inside a simple polygon (V, 2), by ray casting."""
    x, y = points[:, 0:1], points[:, 1:2]
    xa, ya = polygon[:, 0][None], polygon[:, 1][None]
    xb, yb = np.roll(polygon[:, 0], -1)[None], np.roll(polygon[:, 1], -1)[None]
    crosses = (ya > y) != (yb > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = xa + (y - ya) * (xb - xa) / (yb - ya)
    return (np.sum(crosses & (x < x_cross), axis=1) % 2) == 1


def world_to_local(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Points (N, 2) from the world frame into a frame at (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.atleast_2d(points) - np.array([x, y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def local_to_world(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Points (N, 2) from a frame at (x, y, yaw) into the world frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.atleast_2d(points)
    return np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], axis=1)


def resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline (K, 2) at a fixed arc-length step; keeps both ends."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, pts = s[keep], points[keep]
    n = max(2, int(np.floor(s[-1] / step)) + 1)
    targets = np.linspace(0.0, (n - 1) * step, n)
    if s[-1] - targets[-1] > 1e-6:
        targets = np.append(targets, s[-1])
    return np.stack([np.interp(targets, s, pts[:, 0]), np.interp(targets, s, pts[:, 1])], axis=1)
