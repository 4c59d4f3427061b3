"""Decoder operations shared by the detection, map and motion heads.

- `Attention`: multi-head attention (nn.MultiheadAttention's maths on `scaled_dot_product_attention`) that
  accepts per-query key masks and additive biases; a query with no key to attend to outputs zeros.
- `RangeAdaptiveRadarAttention`: SpaRC-AD's equation 1,
  `softmax(q k^T / sqrt(d) - alpha * ||p_q - p_k|| / r_max) v` over the radar points within `r_max`,
  with one learnable alpha per head. The distance is given by the caller: the 3D distance to the box
  centre for detection queries, `polyline_distance` (equations 2-3) for map queries.
- `DeformableAggregation`: Sparse4D's deformable feature aggregation: keypoints projected into every
  camera and FPN level, sampled bilinearly as `grid_sample(align_corners=False)` does (`FeatureMaps`),
  weighted by a softmax over camera x level x keypoint per channel group.
- `InstanceAttention` (temporal and self attention), `FFN`.
- `torch_threads`: a block of operations on a given number of torch threads.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn
from torch.nn import functional as F

NEAR_PLANE = 0.1


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run torch's CPU operations on `threads` threads inside the block, then restore the count.

    The count is process-wide (it resizes torch's thread pool), so this is not for blocks that run at the
    same time in several Python threads.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class Attention(nn.Module):
    """Multi-head attention with q/k/v/output projections.

    mask: bool, True where a query may attend to a key, broadcastable to (B, heads, Q, K); bias: additive
    logits broadcastable to the same shape. Rows whose mask is all False give zeros.
    """

    def __init__(self, dims: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dims, dims)
        self.k = nn.Linear(dims, dims)
        self.v = nn.Linear(dims, dims)
        self.out = nn.Linear(dims, dims)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.view(b, n, self.heads, c // self.heads).transpose(1, 2)

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        mask: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        q, k, v = self.split(self.q(query)), self.split(self.k(key)), self.split(self.v(value))
        empty = None
        if mask is not None:
            empty = ~mask.any(dim=-1, keepdim=True)
            mask = mask | empty
            masked = torch.zeros(mask.shape, dtype=q.dtype, device=q.device).masked_fill(~mask, -math.inf)
            bias = masked if bias is None else bias + masked
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        if empty is not None:
            out = out.masked_fill(empty, 0.0)
        b, _, n, _ = out.shape
        return self.out(out.transpose(1, 2).reshape(b, n, -1))


class InstanceAttention(nn.Module):
    """Attention between instance sets with positional embeddings added to queries and keys; residual."""

    def __init__(self, dims: int, heads: int) -> None:
        super().__init__()
        self.attn = Attention(dims, heads)

    def forward(
        self,
        feat: torch.Tensor,
        embed: torch.Tensor,
        key: torch.Tensor,
        key_embed: torch.Tensor,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """feat/embed (B, N, C); key/key_embed (B, M, C); key_mask (B, M) True for valid keys."""
        mask = None if key_mask is None else key_mask[:, None, None, :]
        return feat + self.attn(feat + embed, key + key_embed, key, mask=mask)


class FFN(nn.Module):
    """Two-layer feed-forward network with a residual connection."""

    def __init__(self, dims: int, ratio: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(dims, dims * ratio), nn.ReLU(inplace=True), nn.Linear(dims * ratio, dims)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


def pair_indices(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The True entries of mask (B, N, P) as flat indices: (pair, row, column), each (E,), with pair into
    mask.view(-1), row = b * N + n into (B * N, ...) and column = b * P + p into (B * P, ...).

    In nonzero's order (row-major), so sums over the pairs run as before; gathering with these and
    `index_select` costs a fraction of advanced indexing with nonzero's (b, n, p) triples.
    """
    n, p = mask.shape[1:]
    pair = mask.reshape(-1).nonzero().squeeze(1)
    row = pair // p
    return pair, row, row // n * p + pair % p


def segment_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    segment: torch.Tensor,
    bias: torch.Tensor,
    num_segments: int,
) -> torch.Tensor:
    """Softmax attention over sparse (query, key) pairs.

    q (E, h, d), k (E, h, d), v (E, h, d) for each pair, segment (E,) the query each pair belongs to, bias
    (E, h) added to the logits. Returns (num_segments, h, d); a query without pairs gets zeros.
    """
    logits = (q * k).sum(-1) / math.sqrt(q.shape[-1]) + bias
    peak = logits.new_full((num_segments, logits.shape[1]), -math.inf)
    peak = peak.scatter_reduce(0, segment[:, None].expand_as(logits), logits.detach(), "amax")
    e = (logits - peak.index_select(0, segment)).exp()
    total = e.new_zeros(num_segments, e.shape[1]).index_add(0, segment, e)
    weights = e / total.index_select(0, segment)
    return v.new_zeros(num_segments, *v.shape[1:]).index_add(0, segment, weights[..., None] * v)


class RangeAdaptiveRadarAttention(nn.Module):
    """Queries aggregate the radar points within `r_max`, penalised by distance (SpaRC-AD eq. 1).

    `distance` (B, N, P) is ||p_q - p_k|| for boxes or the point-to-polyline distance for map elements.
    Only the (query, point) pairs within r_max are computed, as a segment softmax per query and head.
    Post-norm residual: LayerNorm(feat + W_o Attn(feat + embed, radar, radar)); a query with no radar point
    in range gets no attention term.
    """

    def __init__(self, dims: int, heads: int, r_max: float) -> None:
        super().__init__()
        self.heads, self.r_max = heads, r_max
        self.q = nn.Linear(dims, dims)
        self.k = nn.Linear(dims, dims)
        self.v = nn.Linear(dims, dims)
        self.out = nn.Linear(dims, dims)
        self.alpha = nn.Parameter(torch.logspace(0.0, math.log10(8.0), heads))
        self.norm = nn.LayerNorm(dims)

    def forward(
        self,
        feat: torch.Tensor,
        embed: torch.Tensor,
        radar_feat: torch.Tensor,
        radar_mask: torch.Tensor,
        distance: torch.Tensor,
    ) -> torch.Tensor:
        b, n, c = feat.shape
        h, p = self.heads, distance.shape[-1]
        pair, segment, point = pair_indices((distance <= self.r_max) & radar_mask[:, None, :])
        q = self.q(feat + embed).view(b * n, h, c // h).index_select(0, segment)
        k = self.k(radar_feat).view(b * p, h, c // h).index_select(0, point)
        v = self.v(radar_feat).view(b * p, h, c // h).index_select(0, point)
        bias = -self.alpha[None] * (distance.reshape(-1).index_select(0, pair) / self.r_max)[:, None]
        out = segment_attention(q, k, v, segment, bias, b * n).view(b, n, c)
        has_points = torch.zeros(b * n, dtype=torch.bool, device=feat.device).index_fill_(0, segment, True)
        attended = torch.where(has_points.view(b, n, 1), self.out(out), torch.zeros_like(feat))
        return self.norm(feat + attended)


def polyline_distance(
    points: torch.Tensor, polylines: torch.Tensor, max_distance: float = math.inf
) -> torch.Tensor:
    """Minimum distance from each point to each polyline's segments (SpaRC-AD eqs. 2-3).

    points (B, P, 2); polylines (B, N, K, 2). Returns (B, N, P). For each segment p_i -> p_{i+1},
    t = clamp((p_r - p_i).(p_{i+1} - p_i) / ||p_{i+1} - p_i||^2, 0, 1) and the distance is
    ||p_r - (p_i + t (p_{i+1} - p_i))||; a zero-length segment is its end point. Pairs whose point lies
    outside the polyline's bounding box grown by `max_distance` are farther than that and get infinity
    without being computed.
    """
    lo = polylines.amin(dim=2)[:, :, None] - max_distance
    hi = polylines.amax(dim=2)[:, :, None] + max_distance
    near = ((points[:, None] >= lo) & (points[:, None] <= hi)).all(dim=-1)
    b, n, k, _ = polylines.shape
    p = points.shape[1]
    pair, line_index, point_index = pair_indices(near)
    line = polylines.reshape(b * n, k, 2).index_select(0, line_index)
    point = points.reshape(b * p, 2).index_select(0, point_index)
    ax, ay = line[:, :-1, 0], line[:, :-1, 1]
    abx, aby = line[:, 1:, 0] - ax, line[:, 1:, 1] - ay
    rx, ry = point[:, 0, None] - ax, point[:, 1, None] - ay
    t = ((rx * abx + ry * aby) / (abx * abx + aby * aby).clamp_min(1e-12)).clamp(0.0, 1.0)
    dx, dy = rx - t * abx, ry - t * aby
    distance = points.new_full((b * n * p,), math.inf)
    return distance.index_copy_(0, pair, (dx * dx + dy * dy).amin(dim=1).sqrt()).view(b, n, p)


def project_points(
    points: torch.Tensor, projection: torch.Tensor, image_wh: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego-frame points into every camera.

    points (B, ..., 3); projection (B, M, 4, 4) ego -> pixel (K @ ego2cam). Returns the grid_sample
    coordinates (B, M, ..., 2) for `align_corners=False` (pixel centres at integer pixel coordinates, as the
    rig's OpenCV cameras) and visibility (B, M, ...): in front of the camera and inside the image.
    Invisible points get coordinates outside [-1, 1], so they sample zeros.
    """
    b = points.shape[0]
    rest = points.shape[1:-1]
    flat = points.reshape(b, -1, 3)
    homo = torch.cat([flat, torch.ones_like(flat[..., :1])], dim=-1)
    cam = torch.einsum("bmij,blj->bmli", projection, homo)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp_min(NEAR_PLANE)[..., None]
    wh = torch.tensor(image_wh, dtype=points.dtype, device=points.device)
    grid = (uv + 0.5) / wh * 2.0 - 1.0
    valid = (depth > NEAR_PLANE) & (grid.abs() <= 1.0).all(dim=-1)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))
    m = projection.shape[1]
    return grid.view(b, m, *rest, 2), valid.view(b, m, *rest)


class FeatureMaps:
    """FPN levels of every camera as one table of channels-last rows, for bilinear sampling by gathering.

    A keypoint lands in one or two of the six cameras, so sampling only the visible (camera, point)
    pairs, as weighted sums of rows (`embedding_bag` with per-sample weights: gather, weight and reduce in
    one kernel), is what makes the aggregation cheap on a CPU. The bilinear weights are those of
    `grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)`. `rows` (R, C) holds every
    level's pixels, level after level, image after image, row after row; given, the maps are views of it.
    """

    def __init__(self, maps: list[torch.Tensor], rows: torch.Tensor | None = None) -> None:
        self.maps = maps
        device = maps[0].device
        self.heights = torch.tensor([m.shape[-2] for m in maps], device=device)
        self.widths = torch.tensor([m.shape[-1] for m in maps], device=device)
        cells = torch.tensor([m.shape[0] * m.shape[-2] * m.shape[-1] for m in maps], device=device)
        self.offsets = torch.cumsum(cells, 0) - cells
        if rows is None:
            c = maps[0].shape[1]
            rows = torch.cat([m.permute(0, 2, 3, 1).reshape(-1, c) for m in maps])
        self.rows = rows

    def with_rows(self, rows: torch.Tensor) -> FeatureMaps:
        """The same levels with the pixels of rows (R, C), the maps views of it (channels-last)."""
        maps = []
        for fmap, start in zip(self.maps, self.offsets.tolist(), strict=True):
            n, _, h, w = fmap.shape
            maps.append(rows[start : start + n * h * w].view(n, h, w, -1).permute(0, 3, 1, 2))
        return FeatureMaps(maps, rows)

    def add_rows(self, index: torch.Tensor, values: torch.Tensor, inplace: bool = False) -> FeatureMaps:
        """The maps with values (E, C) added to rows index (E,). With `inplace` (no autograd) the addition
        goes into these rows, without a copy of the table; only the returned maps are then current."""
        if not inplace:
            return self.with_rows(self.rows.index_add(0, index, values))
        self.rows.index_add_(0, index, values)
        return self.with_rows(self.rows)

    def corners(self, image: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (V, L, 4) and bilinear weights (V, L, 4) on every level of grid_sample coordinates
        grid (V, 2) in images image (V,); corners outside the image get weight 0.

        Corners in the order (x0, y0), (x1, y0), (x0, y1), (x1, y1). Worked out per axis on (V, L)
        tensors and combined only at the end: the (V, L, 4) tensors are the costly part.
        """
        wx0, wx1, px0, px1 = _axis_neighbours(grid[:, 0], self.widths)
        wy0, wy1, py0, py1 = _axis_neighbours(grid[:, 1], self.heights)
        first = self.offsets + image[:, None] * (self.heights * self.widths)  # (V, L) first row of the image
        row0, row1 = first + py0 * self.widths, first + py1 * self.widths
        index = torch.stack([row0 + px0, row0 + px1, row1 + px0, row1 + px1], dim=-1)
        bilinear = torch.stack([wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1], dim=-1)
        return index, bilinear

    def weighted_rows(
        self, index: torch.Tensor, weights: torch.Tensor, offsets: torch.Tensor | None
    ) -> torch.Tensor:
        """Sums of table rows index (E,) or (V, R) weighted per group by weights (groups, E) or
        (groups, V, R); bags start at `offsets` (1-D index) or are the rows (2-D index). Returns (bags, C).

        One `embedding_bag` over the rows viewed as (R * groups, C / groups), where row r's group g is
        row r * groups + g: a bag per (group, bag), without a per-group copy of the table.
        """
        groups = len(weights)
        r, c = self.rows.shape
        table = self.rows.view(r * groups, c // groups)
        group = torch.arange(groups, device=index.device).view(-1, *[1] * index.dim())
        grouped = (index * groups + group).flatten(0, 1)  # (G * E,) or (G * V, R)
        if offsets is not None:
            offsets = (offsets + group * len(index)).flatten()
        weights = weights.reshape(grouped.shape)
        out = F.embedding_bag(grouped, table, offsets, mode="sum", per_sample_weights=weights)
        bags = out.shape[0] // groups
        return out.view(groups, bags, c // groups).transpose(0, 1).reshape(bags, c)

    def sample_corners(self, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """Features (V, L, C) on every level, from the corner rows and bilinear weights (V, L, 4) that
        `corners` gives for grid_sample coordinates in given images."""
        v, lv = index.shape[:2]
        out = self.weighted_rows(index.view(v * lv, 4), weight.view(1, v * lv, 4), None)
        return out.view(v, lv, self.rows.shape[1])


def _axis_neighbours(
    coord: torch.Tensor, size: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Along one axis, grid_sample coordinates coord (V,) on levels of size (L,) pixels: the weights of the
    lower and upper neighbouring pixel (0 outside the image) and their indices clamped into it, (V, L)."""
    x = (coord[:, None] + 1) * (size / 2) - 0.5
    low = torch.floor(x)
    frac = x - low
    last = size - 1
    w_low = (1 - frac) * ((low >= 0) & (low <= last))
    w_high = frac * ((low >= -1) & (low < last))
    pixel = low.long()
    return (
        w_low,
        w_high,
        torch.minimum(pixel.clamp_min(0), last),
        torch.minimum((pixel + 1).clamp_min(0), last),
    )


class DeformableAggregation(nn.Module):
    """Sparse4D deformable aggregation of multi-camera, multi-level features at instance keypoints; residual.

    Keypoints a camera does not see contribute nothing (grid_sample's zero padding); their softmax weight
    is kept, as in Sparse4D.
    """

    def __init__(self, dims: int, groups: int, num_cams: int, num_levels: int, num_points: int) -> None:
        super().__init__()
        self.groups, self.num_cams = groups, num_cams
        self.num_levels, self.num_points = num_levels, num_points
        self.weights = nn.Linear(dims, groups * num_cams * num_levels * num_points)
        self.out = nn.Linear(dims, dims)

    def forward(
        self,
        feat: torch.Tensor,
        embed: torch.Tensor,
        keypoints: torch.Tensor,
        features: FeatureMaps,
        projection: torch.Tensor,
        image_wh: tuple[int, int],
    ) -> torch.Tensor:
        """feat/embed (B, N, C); keypoints (B, N, K, 3) in the ego frame."""
        b, n, k, _ = keypoints.shape
        m, lv, g = self.num_cams, self.num_levels, self.groups
        c = feat.shape[-1]
        # Softmax over camera x keypoint x level for each group; levels innermost, so that the weights of
        # one visible (camera, keypoint) pair are contiguous.
        weights = self.weights(feat + embed).view(b * n, g, m * k * lv).softmax(dim=-1)
        grid, visible = project_points(keypoints, projection, image_wh)
        # Ordered by instance, so that each instance's samples form one bag.
        bi, ni, mi, ki = visible.permute(0, 2, 1, 3).nonzero(as_tuple=True)
        index, bilinear = features.corners(bi * m + mi, grid[bi, mi, ni, ki])
        instance = bi * n + ni
        v = len(instance)
        # Each visible pair's level weights, a row of weights.view(-1, L), for every group: (G, V, L).
        groups = torch.arange(g, device=feat.device)[:, None]
        rows = (instance * g + groups) * (m * k) + mi * k + ki
        pair_weights = weights.view(-1, lv).index_select(0, rows.flatten()).view(g, v, lv)
        # (G, V, L, 4), group-major: one contiguous weight vector per group.
        sample_weights = (pair_weights[..., None] * bilinear).view(g, v * lv * 4)
        per_instance = torch.bincount(instance, minlength=b * n) * (lv * 4)
        offsets = torch.cumsum(per_instance, 0) - per_instance
        out = features.weighted_rows(index.flatten(), sample_weights, offsets)
        return feat + self.out(out.view(b, n, c))


def linear_relu_ln(dims: int, in_loops: int, out_loops: int, in_dims: int | None = None) -> list[nn.Module]:
    """Sparse4D's MLP building block: out_loops x (in_loops x (Linear, ReLU), LayerNorm)."""
    layers: list[nn.Module] = []
    width = in_dims or dims
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(width, dims), nn.ReLU(inplace=True)]
            width = dims
        layers.append(nn.LayerNorm(dims))
    return layers
