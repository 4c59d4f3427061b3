"""Observation -> model input tensors.

Images are normalised with the ImageNet mean and std (RGB, mmdet's values) and resized with their
intrinsics when the rig's size differs from the config's. The radar point array keeps the seven fields the
encoder reads (radar_encoder.RADAR_FEATURES); radar points are taken in the ego frame, ego-motion
compensated and accumulated over the rig's sweeps (how nuScenes multi-sweep loading gives them). Beyond
`radar_max_points` the newest sweeps and then the nearest points are kept. With radar off the radar
fields of the Observation are never read.

The temporal inputs say how the ego moved since the previous frame (`prev2cur`, 4x4, previous ego frame to
current) and whether the sample continues the previous one. The agent dead-reckons `prev2cur` from speed
and yaw rate (`ego_motion`), the only ego motion an Observation carries; training can use true poses.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch.nn import functional as F

from agent.sparcad.config import ModelConfig
from agent.sparcad.radar_encoder import RADAR_FEATURES
from sim.types import Command, Observation

IMAGE_MEAN = (123.675, 116.28, 103.53)
IMAGE_STD = (58.395, 57.12, 57.375)
_IMAGE_MEAN = torch.tensor(IMAGE_MEAN)[:, None, None]
_IMAGE_STD = torch.tensor(IMAGE_STD)[:, None, None]
# Bench2Drive's six commands onto the planner's three (right, left, straight), SparseDrive's order.
COMMAND_INDEX = {
    Command.RIGHT: 0,
    Command.CHANGE_LANE_RIGHT: 0,
    Command.LEFT: 1,
    Command.CHANGE_LANE_LEFT: 1,
    Command.STRAIGHT: 2,
    Command.LANE_FOLLOW: 2,
}


@dataclass
class Inputs:
    """One batch. images (B, M, 3, H, W) normalised; intrinsics (B, M, 3, 3); projection (B, M, 4, 4) ego to
    pixel; radar (B, P, 7) and radar_mask (B, P), None with radar off; command (B,) in 0..2;
    continues (B,) bool; prev2cur (B, 4, 4); dt (B,) seconds since the previous frame; ego_status (B, 4)
    speed (m/s), longitudinal and lateral acceleration (m/s^2), yaw rate (rad/s)."""

    images: torch.Tensor
    intrinsics: torch.Tensor
    projection: torch.Tensor
    radar: torch.Tensor | None
    radar_mask: torch.Tensor | None
    command: torch.Tensor
    continues: torch.Tensor
    prev2cur: torch.Tensor
    dt: torch.Tensor
    ego_status: torch.Tensor

    @property
    def image_wh(self) -> tuple[int, int]:
        return int(self.images.shape[-1]), int(self.images.shape[-2])

    def to(self, device: torch.device | str) -> Inputs:
        return Inputs(**{f.name: _to(getattr(self, f.name), device) for f in fields(self)})


def _to(value: torch.Tensor | None, device: torch.device | str) -> torch.Tensor | None:
    return None if value is None else value.to(device)


def ego_motion(speed: float, yaw_rate: float, dt: float) -> np.ndarray:
    """(4, 4) previous-ego-frame -> current-ego-frame transform for motion along a circular arc."""
    dyaw = yaw_rate * dt
    dist = speed * dt
    if abs(dyaw) > 1e-6:
        radius = dist / dyaw
        dx, dy = radius * np.sin(dyaw), radius * (1 - np.cos(dyaw))
    else:
        dx, dy = dist, 0.0
    c, s = np.cos(dyaw), np.sin(dyaw)
    cur2prev = np.array([[c, -s, 0.0, dx], [s, c, 0.0, dy], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return np.linalg.inv(cur2prev)


def radar_array(obs: Observation, max_points: int) -> np.ndarray:
    """(P, 7) float32 radar points in the encoder's field order, at most max_points."""
    if obs.radar_points is None or len(obs.radar_points) == 0:
        return np.zeros((0, len(RADAR_FEATURES)), dtype=np.float32)
    missing = [name for name in RADAR_FEATURES if name not in obs.radar_fields]
    if missing:
        raise ValueError(f"Observation.radar_fields lacks {missing} (has {list(obs.radar_fields)})")
    points = np.asarray(obs.radar_points)[:, [obs.radar_fields.index(name) for name in RADAR_FEATURES]]
    if len(points) > max_points:
        order = np.lexsort((np.hypot(points[:, 0], points[:, 1]), np.abs(points[:, 6])))
        points = points[order[:max_points]]
    return points.astype(np.float32)


def _images(obs: Observation, size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    if obs.images is None or obs.cam_intrinsics is None or obs.cam2ego is None:
        raise ValueError("the SpaRC-AD agent needs camera images, intrinsics and cam2ego in the Observation")
    pixels = torch.from_numpy(np.ascontiguousarray(obs.images))  # (M, H, W, 3)
    intrinsics = np.array(obs.cam_intrinsics, dtype=np.float64)
    m, h, w, _ = pixels.shape
    if (h, w) == tuple(size):
        return _normalised_rows(pixels if pixels.dtype == torch.uint8 else pixels.float()), intrinsics
    sy, sx = size[0] / h, size[1] / w
    images = F.interpolate(
        pixels.permute(0, 3, 1, 2).float(), size=size, mode="bilinear", align_corners=False, antialias=True
    )
    intrinsics[:, 0, 0] *= sx
    intrinsics[:, 1, 1] *= sy
    intrinsics[:, 0, 2] = (intrinsics[:, 0, 2] + 0.5) * sx - 0.5
    intrinsics[:, 1, 2] = (intrinsics[:, 1, 2] + 0.5) * sy - 0.5
    return (images - _IMAGE_MEAN).div_(_IMAGE_STD), intrinsics


def _normalised_rows(pixels: torch.Tensor) -> torch.Tensor:
    """(M, H, W, 3) pixels -> (M, 3, H, W) normalised floats (a channels-last view).

    Each image row is one run of W x 3 values against the mean and std repeated W times: per value the
    same arithmetic as broadcasting against (3, 1, 1), but over a contiguous run rather than a run of 3,
    several times faster. A uint8 minus the float mean converts on the fly: one pass over the pixels fewer.
    """
    m, h, w, c = pixels.shape
    mean, std = _IMAGE_MEAN.flatten().repeat(w), _IMAGE_STD.flatten().repeat(w)
    return (pixels.view(m * h, w * c) - mean).div_(std).view(m, h, w, c).permute(0, 3, 1, 2)


def projection_matrices(intrinsics: np.ndarray, cam2ego: np.ndarray) -> np.ndarray:
    """(M, 4, 4) ego -> pixel: K (padded to 4x4) @ inverse(cam2ego)."""
    k4 = np.tile(np.eye(4), (len(intrinsics), 1, 1))
    k4[:, :3, :3] = intrinsics
    return k4 @ np.linalg.inv(cam2ego)


def observation_to_inputs(
    obs: Observation, cfg: ModelConfig, prev2cur: np.ndarray, continues: bool, dt: float
) -> Inputs:
    """A batch of one from an Observation (CPU tensors)."""
    images, intrinsics = _images(obs, cfg.image_size)
    if len(images) != cfg.num_cams:
        raise ValueError(f"the model expects {cfg.num_cams} cameras, the Observation has {len(images)}")
    projection = projection_matrices(intrinsics, np.asarray(obs.cam2ego, dtype=np.float64))
    radar = radar_mask = None
    if cfg.radar:
        points = radar_array(obs, cfg.radar_max_points)
        if len(points):
            radar, radar_mask = torch.from_numpy(points)[None], torch.ones(1, len(points), dtype=torch.bool)
        else:
            radar, radar_mask = no_radar(1)
    return Inputs(
        images=images[None],
        intrinsics=torch.from_numpy(intrinsics).float()[None],
        projection=torch.from_numpy(projection).float()[None],
        radar=radar,
        radar_mask=radar_mask,
        command=torch.tensor([COMMAND_INDEX[Command(obs.command)]]),
        continues=torch.tensor([continues]),
        prev2cur=torch.from_numpy(prev2cur).float()[None],
        dt=torch.tensor([dt], dtype=torch.float32),
        ego_status=torch.tensor([ego_status_vector(obs.speed, obs.imu)], dtype=torch.float32),
    )


def no_radar(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Radar (batch, 1, 7) and mask (batch, 1) for samples without radar returns: one masked placeholder
    point keeps every radar tensor non-empty."""
    return torch.zeros(batch, 1, len(RADAR_FEATURES)), torch.zeros(batch, 1, dtype=torch.bool)


def without_radar(inputs: Inputs) -> Inputs:
    """The inputs with every sample's radar replaced by the placeholder of `no_radar`, as when no radar
    returns (an ablation: a radar model that sees no radar)."""
    if inputs.radar is None or inputs.radar_mask is None:
        raise ValueError("these inputs carry no radar to take away (made for a camera-only model)")
    radar, radar_mask = no_radar(inputs.radar.shape[0])
    return replace(inputs, radar=radar.to(inputs.radar.device), radar_mask=radar_mask.to(inputs.radar.device))


def ego_status_vector(speed: float, imu: np.ndarray) -> list[float]:
    """(4,) speed, longitudinal and lateral acceleration, yaw rate: what the CAN bus and IMU report."""
    return [float(speed), float(imu[0]), float(imu[1]), float(imu[2])]


def collate(batch: list[Inputs]) -> Inputs:
    """Stack batches, padding the radar points to the longest."""
    radar = radar_mask = None
    if batch[0].radar is not None:
        longest = max(int(item.radar.shape[1]) for item in batch if item.radar is not None)
        radar = torch.cat([F.pad(item.radar, (0, 0, 0, longest - item.radar.shape[1])) for item in batch])
        radar_mask = torch.cat(
            [F.pad(item.radar_mask, (0, longest - item.radar_mask.shape[1])) for item in batch]
        )
    stacked = {
        f.name: torch.cat([getattr(item, f.name) for item in batch])
        for f in fields(Inputs)
        if f.name not in ("radar", "radar_mask")
    }
    return Inputs(radar=radar, radar_mask=radar_mask, **stacked)
