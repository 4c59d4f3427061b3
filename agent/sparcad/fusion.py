"""Sparse frustum fusion (SpaRC): radar points meet the image features of the cameras that see them.

Both directions of the exchange:

1. Image to radar: every radar point is projected into every camera; the FPN features at its projection
   are sampled on every level (bilinear, as `grid_sample`), tagged with camera and level embeddings, and the
   point's feature cross-attends to these camera x level tokens (plus a learned null token, so a point no
   camera sees attends to something). The sampled FPN features serve directly as keys and values (the FPN
   output convolutions are their projection); the radar features now carry appearance.
2. Radar to image: the fused point features, through a per-level linear map, are splatted back,
   bilinearly, at their projections into every FPN level of every camera, averaged per cell and added, so
   image regions that radar hits carry range and Doppler for the deformable aggregation and the ego query.
"""

from __future__ import annotations

import torch
from torch import nn

from agent.sparcad.ops import FFN, FeatureMaps, pair_indices, project_points, segment_attention


def add_splat(
    features: FeatureMaps,
    values: torch.Tensor,
    index: torch.Tensor,
    weight: torch.Tensor,
    inplace: bool = False,
) -> FeatureMaps:
    """The feature maps (all levels) plus values (V, L, C) splatted at the corner rows index (V, L, 4) with
    the bilinear weights weight (V, L, 4) that `FeatureMaps.corners` gives, level by level.

    The splat is the adjoint of bilinear sampling, normalised: each value spreads over its four
    neighbouring cells with the bilinear weights and each cell reached gets the weighted mean of what
    reached it; the rest of the maps is unchanged. Returns new maps, channels-last; with `inplace` (no
    autograd), features itself with the values added into its rows.
    """
    c = values.shape[-1]
    cells, slot = torch.unique(index.flatten(), return_inverse=True)
    spread = (values[:, :, None, :] * weight[..., None]).view(-1, c)
    acc = values.new_zeros(len(cells), c).index_add(0, slot, spread)
    total = values.new_zeros(len(cells)).index_add(0, slot, weight.flatten())
    return features.add_rows(cells, acc / total.clamp_min(1e-6)[:, None], inplace)


class FrustumFusion(nn.Module):
    """Radar point features <-> multi-camera FPN features; returns both, updated."""

    def __init__(self, dims: int, heads: int, num_cams: int, num_levels: int, ffn_ratio: int) -> None:
        super().__init__()
        self.num_cams, self.num_levels, self.heads = num_cams, num_levels, heads
        self.camera_embed = nn.Parameter(torch.randn(num_cams, dims) * 0.02)
        self.level_embed = nn.Parameter(torch.randn(num_levels, dims) * 0.02)
        self.null_token = nn.Parameter(torch.randn(1, dims) * 0.02)
        self.q = nn.Linear(dims, dims)
        self.out = nn.Linear(dims, dims)
        self.norm1 = nn.LayerNorm(dims)
        self.ffn = FFN(dims, ffn_ratio)
        self.norm2 = nn.LayerNorm(dims)
        self.to_image = nn.Linear(dims, dims * num_levels)

    def forward(
        self,
        radar_feat: torch.Tensor,
        radar_xyz: torch.Tensor,
        radar_mask: torch.Tensor,
        features: FeatureMaps,
        projection: torch.Tensor,
        image_wh: tuple[int, int],
    ) -> tuple[torch.Tensor, FeatureMaps]:
        """radar_feat (B, P, C); radar_xyz (B, P, 3); features: FPN levels (B*M, C, h, w), without autograd
        updated in place (copying the whole table would cost more than the rest of the fusion)."""
        b, p, c = radar_feat.shape
        m, lv, h = self.num_cams, self.num_levels, self.heads
        grid, visible = project_points(radar_xyz, projection, image_wh)
        pair, image, point = pair_indices(visible & radar_mask[:, None, :])
        corners = features.corners(image, grid.reshape(-1, 2).index_select(0, pair))
        camera = self.camera_embed.index_select(0, image % m)[:, None]
        tokens = features.sample_corners(*corners) + camera + self.level_embed
        keys = torch.cat([tokens.view(-1, c), self.null_token.expand(b * p, c)]).view(-1, h, c // h)
        segment = torch.cat([point.repeat_interleave(lv), torch.arange(b * p, device=radar_feat.device)])
        query = self.q(radar_feat).view(b * p, h, c // h).index_select(0, segment)
        bias = keys.new_zeros(len(segment), h)
        fused = self.out(segment_attention(query, keys, keys, segment, bias, b * p).view(b, p, c))
        radar_feat = self.norm1(radar_feat + fused)
        radar_feat = self.norm2(self.ffn(radar_feat)) * radar_mask[..., None]
        values = self.to_image(radar_feat.view(b * p, c).index_select(0, point)).view(-1, lv, c)
        return radar_feat, add_splat(features, values, *corners, inplace=not torch.is_grad_enabled())
