"""Radar encoder: per-point embedding and Point Transformer v3-style serialized window attention.

Each point's (x, y, z, rcs, vx_comp, vy_comp, time_offset) is embedded by an MLP. The points are then
serialised along space-filling curves of their voxelised coordinates (z-order / Morton and Hilbert codes,
each also with x and y swapped, "trans", as PTv3), one order per block in turn, cut into windows of
`window` consecutive points and processed by pre-norm self-attention + MLP blocks inside each window.
PTv3's sparse-convolution positional encoding becomes a depthwise 1D convolution along the serialised
order (neighbours on the curve are neighbours in space). Padding points (mask False) sort to the end,
are masked as keys and come out as zeros.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from agent.sparcad.ops import Attention

RADAR_FEATURES = ("x", "y", "z", "rcs", "vx_comp", "vy_comp", "time_offset")
# Typical magnitudes of the features above (m, m, m, dBsm, m/s, m/s, s).
FEATURE_SCALE = (50.0, 50.0, 5.0, 20.0, 10.0, 10.0, 0.5)
GRID_BITS = 10
PAD_CODE = 1 << 62


def _spread_bits(bits: int) -> np.ndarray:
    """(2**bits,) int64: value v with its bit b moved to bit 3 b, the other bits zero."""
    values = np.arange(1 << bits, dtype=np.int64)
    spread = np.zeros_like(values)
    for b in range(bits):
        spread |= ((values >> b) & 1) << (3 * b)
    return spread


# A lookup table makes a Morton code three gathers instead of 3 x GRID_BITS passes over the points (for a
# step's 210 points about 0.15 against 0.015 ms, its range check included).
_SPREAD = _spread_bits(GRID_BITS)


def morton_code(grid: np.ndarray, bits: int = GRID_BITS) -> np.ndarray:
    """Z-order code of integer voxel coordinates grid (..., 3) in [0, 2**bits): x, y, z bits interleaved."""
    if not 0 < bits <= GRID_BITS:
        raise ValueError(f"bits must be 1 to {GRID_BITS}, got {bits}")
    grid = grid.astype(np.int64)
    if grid.size and (grid.min() < 0 or grid.max() >= 1 << bits):
        raise ValueError(f"voxel coordinates must lie in [0, {1 << bits}), got {grid.min()} to {grid.max()}")
    return _SPREAD[grid[..., 0]] | (_SPREAD[grid[..., 1]] << 1) | (_SPREAD[grid[..., 2]] << 2)


def hilbert_code(grid: np.ndarray, bits: int = GRID_BITS) -> np.ndarray:
    """3D Hilbert index of integer voxel coordinates grid (..., 3) in [0, 2**bits) (Skilling's algorithm)."""
    x = [grid[..., i].astype(np.int64) for i in range(3)]
    q = 1 << (bits - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            bit = (x[i] & q) != 0
            x[0] = np.where(bit, x[0] ^ p, x[0])
            t = np.where(bit, 0, (x[0] ^ x[i]) & p)
            x[0] ^= t
            x[i] ^= t
        q >>= 1
    for i in range(1, 3):
        x[i] ^= x[i - 1]
    t = np.zeros_like(x[0])
    q = 1 << (bits - 1)
    while q > 1:
        t = np.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    code = np.zeros_like(x[0])
    for b in range(bits):
        for i in range(3):
            code |= (((x[i] ^ t) >> b) & 1) << (3 * b + 2 - i)
    return code


def serialize(
    xyz: torch.Tensor, mask: torch.Tensor, orders: tuple[str, ...], voxel: float
) -> list[torch.Tensor]:
    """For each order name, the permutation (B, P) sorting the points along that curve, padding last.

    Computed with numpy on the CPU (a few hundred integer operations on at most a few thousand points).
    """
    half = 1 << (GRID_BITS - 1)
    points = xyz.detach().cpu().numpy()
    valid = mask.cpu().numpy()
    grid = np.clip(np.floor(points / voxel).astype(np.int64) + half, 0, (1 << GRID_BITS) - 1)
    perms = []
    for name in orders:
        g = grid[..., [1, 0, 2]] if name.endswith("-trans") else grid
        code = hilbert_code(g) if name.startswith("hilbert") else morton_code(g)
        code = np.where(valid, code, PAD_CODE)
        perms.append(torch.from_numpy(np.argsort(code, axis=1, kind="stable")).to(xyz.device))
    return perms


class SerializedAttentionBlock(nn.Module):
    """Positional encoding along the curve, then window self-attention and an MLP (pre-norm)."""

    def __init__(self, dims: int, heads: int, window: int, ratio: int) -> None:
        super().__init__()
        self.window = window
        self.cpe_conv = nn.Conv1d(dims, dims, 5, padding=2, groups=dims)
        self.cpe_proj = nn.Linear(dims, dims)
        self.cpe_norm = nn.LayerNorm(dims)
        self.norm1 = nn.LayerNorm(dims)
        self.attn = Attention(dims, heads)
        self.norm2 = nn.LayerNorm(dims)
        self.mlp = nn.Sequential(nn.Linear(dims, dims * ratio), nn.GELU(), nn.Linear(dims * ratio, dims))

    def forward(self, x: torch.Tensor, perm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, p, c = x.shape
        # Rows of the flattened (B * P, C) points in curve order: index_select and index_copy move whole
        # rows where gather and scatter would index every element.
        rows = (perm + torch.arange(b, device=x.device)[:, None] * p).flatten()
        xs = x.reshape(b * p, c).index_select(0, rows).view(b, p, c)
        ms = mask.gather(1, perm)
        xs = xs + self.cpe_norm(self.cpe_proj(self.cpe_conv(xs.transpose(1, 2)).transpose(1, 2)))
        pad = -p % self.window
        if pad:
            xs = torch.cat([xs, xs.new_zeros(b, pad, c)], dim=1)
            ms = torch.cat([ms, ms.new_zeros(b, pad)], dim=1)
        xw = xs.view(-1, self.window, c)
        mw = ms.view(-1, 1, 1, self.window)
        h = self.norm1(xw)
        xw = xw + self.attn(h, h, h, mask=mw)
        xw = xw + self.mlp(self.norm2(xw))
        xs = xw.view(b, -1, c)[:, :p] * ms[:, :p, None]
        return x.new_empty(b * p, c).index_copy_(0, rows, xs.reshape(b * p, c)).view(b, p, c)


class RadarEncoder(nn.Module):
    """(B, P, 7) radar points with mask (B, P) -> (B, P, C) point features (zeros at padding)."""

    def __init__(
        self,
        dims: int,
        heads: int,
        blocks: int,
        window: int,
        voxel: float,
        orders: tuple[str, ...],
        ratio: int,
    ) -> None:
        super().__init__()
        self.voxel, self.orders = voxel, orders
        self.register_buffer("scale", torch.tensor(FEATURE_SCALE), persistent=False)
        self.embed = nn.Sequential(
            nn.Linear(len(RADAR_FEATURES), dims), nn.LayerNorm(dims), nn.GELU(), nn.Linear(dims, dims)
        )
        self.blocks = nn.ModuleList(
            SerializedAttentionBlock(dims, heads, window, ratio) for _ in range(blocks)
        )

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.embed(points / self.scale) * mask[..., None]
        perms = serialize(points[..., :3], mask, self.orders[: len(self.blocks)], self.voxel)
        for i, block in enumerate(self.blocks):
            x = block(x, perms[i % len(perms)], mask)
        return x
