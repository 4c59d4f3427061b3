"""Decoder operations against brute-force references: radar attention, polyline distance, sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point
from sparcad_helpers import camera_geometry, tiny_config
from torch.nn import functional as F

from agent.sparcad.anchors import default_anchors
from agent.sparcad.det_head import DetectionHead
from agent.sparcad.fusion import add_splat
from agent.sparcad.motion import box_corners, boxes_overlap
from agent.sparcad.ops import (
    Attention,
    DeformableAggregation,
    FeatureMaps,
    RangeAdaptiveRadarAttention,
    polyline_distance,
    project_points,
    segment_attention,
)
from agent.sparcad.radar_encoder import hilbert_code, morton_code, serialize


def brute_force_radar_attention(op, feat, embed, radar_feat, radar_mask, distance):
    """Eq. 1 with loops over batch, query and head: softmax(q k / sqrt(d) - alpha ||p_q - p_k|| / r_max) v."""
    b, n, c = feat.shape
    h = op.heads
    d = c // h
    q = op.q(feat + embed)
    k = op.k(radar_feat)
    v = op.v(radar_feat)
    out = torch.zeros_like(feat)
    for bi in range(b):
        for ni in range(n):
            keys = [
                p for p in range(radar_feat.shape[1]) if radar_mask[bi, p] and distance[bi, ni, p] <= op.r_max
            ]
            if not keys:
                continue
            heads = []
            for hi in range(h):
                sl = slice(hi * d, (hi + 1) * d)
                logits = torch.stack(
                    [
                        q[bi, ni, sl] @ k[bi, p, sl] / math.sqrt(d)
                        - op.alpha[hi] * distance[bi, ni, p] / op.r_max
                        for p in keys
                    ]
                )
                w = logits.softmax(0)
                heads.append(sum(w[j] * v[bi, p, sl] for j, p in enumerate(keys)))
            out[bi, ni] = op.out(torch.cat(heads))
    return op.norm(feat + out)


def test_radar_attention_matches_brute_force():
    torch.manual_seed(0)
    op = RangeAdaptiveRadarAttention(16, 4, r_max=3.0)
    with torch.no_grad():
        op.alpha.copy_(torch.tensor([0.5, 1.0, 4.0, 10.0]))
    b, n, p = 2, 7, 11
    feat, embed = torch.randn(b, n, 16), torch.randn(b, n, 16)
    radar = torch.randn(b, p, 16)
    mask = torch.rand(b, p) > 0.2
    query_pos, point_pos = torch.rand(b, n, 3) * 6, torch.rand(b, p, 3) * 6
    distance = torch.linalg.vector_norm(query_pos[:, :, None] - point_pos[:, None], dim=-1)
    distance[0, 0] = 10.0  # a query with no point in range keeps its feature
    got = op(feat, embed, radar, mask, distance)
    want = brute_force_radar_attention(op, feat, embed, radar, mask, distance)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got[0, 0], op.norm(feat[0, 0]))


def test_radar_attention_alpha_learns():
    torch.manual_seed(1)
    op = RangeAdaptiveRadarAttention(16, 4, r_max=5.0)
    distance = torch.rand(1, 5, 9) * 5
    op(
        torch.randn(1, 5, 16),
        torch.zeros(1, 5, 16),
        torch.randn(1, 9, 16),
        torch.ones(1, 9, dtype=torch.bool),
        distance,
    ).sum().backward()
    assert op.alpha.grad is not None and op.alpha.grad.abs().sum() > 0


def test_polyline_distance_matches_shapely():
    rng = np.random.default_rng(0)
    lines = rng.uniform(-10, 10, (2, 5, 6, 2))
    lines[0, 0, 2] = lines[0, 0, 3]  # a zero-length segment
    points = rng.uniform(-12, 12, (2, 40, 2))
    got = polyline_distance(torch.tensor(points), torch.tensor(lines)).numpy()
    for b in range(2):
        for n in range(5):
            line = LineString(lines[b, n])
            want = [line.distance(Point(*p)) for p in points[b]]
            np.testing.assert_allclose(got[b, n], want, atol=1e-9)
    near = polyline_distance(torch.tensor(points), torch.tensor(lines), max_distance=2.0).numpy()
    within = got <= 2.0
    np.testing.assert_allclose(near[within], got[within])
    assert np.all(near[~within] > 2.0)


def test_segment_attention_equals_dense_masked_attention():
    torch.manual_seed(2)
    q, k, v = torch.randn(5, 2, 4), torch.randn(9, 2, 4), torch.randn(9, 2, 4)
    mask = torch.rand(5, 9) > 0.5
    mask[3] = False
    qi, ki = mask.nonzero(as_tuple=True)
    bias = torch.randn(5, 9, 2)
    got = segment_attention(q[qi], k[ki], v[ki], qi, bias[qi, ki], 5)
    logits = torch.einsum("qhd,khd->hqk", q, k) / 2.0 + bias.permute(2, 0, 1)
    w = logits.masked_fill(~mask, -math.inf).softmax(-1).nan_to_num(0.0)
    torch.testing.assert_close(got, torch.einsum("hqk,khd->qhd", w, v))
    assert torch.all(got[3] == 0)


def test_attention_with_fully_masked_rows_gives_zeros_before_projection():
    torch.manual_seed(3)
    attn = Attention(8, 2)
    mask = torch.ones(1, 1, 3, 4, dtype=torch.bool)
    mask[..., 1, :] = False
    out = attn(torch.randn(1, 3, 8), torch.randn(1, 4, 8), torch.randn(1, 4, 8), mask=mask)
    torch.testing.assert_close(out[0, 1], attn.out.bias)
    assert torch.isfinite(out).all()


def test_feature_sampling_matches_grid_sample():
    torch.manual_seed(4)
    maps = [torch.randn(3, 8, 5, 9), torch.randn(3, 8, 3, 4)]
    grid = torch.rand(20, 2) * 2.4 - 1.2  # some outside the image: zero padding
    image = torch.randint(0, 3, (20,))
    features = FeatureMaps(maps)
    sampled = features.sample_corners(*features.corners(image, grid))
    for level, fmap in enumerate(maps):
        want = F.grid_sample(fmap[image], grid[:, None, None], align_corners=False)[:, :, 0, 0]
        torch.testing.assert_close(sampled[:, level], want)


def reference_deformable(op, feat, embed, keypoints, maps, projection, image_wh):
    """Sparse4D's aggregation written with grid_sample over every camera, level and keypoint."""
    b, n, k, _ = keypoints.shape
    m, lv, g = op.num_cams, op.num_levels, op.groups
    c = feat.shape[-1]
    w = op.weights(feat + embed).view(b, n, g, m * k * lv).softmax(-1).view(b, n, g, m, k, lv)
    grid, _ = project_points(keypoints, projection, image_wh)
    out = torch.zeros(b, n, g, c // g)
    for level, fmap in enumerate(maps):
        s = F.grid_sample(fmap, grid.flatten(0, 1), align_corners=False).view(b, m, g, c // g, n, k)
        out += torch.einsum("bmgcnk,bngmk->bngc", s, w[..., level])
    return feat + op.out(out.view(b, n, c))


def test_deformable_aggregation_matches_grid_sample_reference():
    torch.manual_seed(5)
    h, w = 32, 64
    intrinsics, cam2ego = camera_geometry(h, w)
    k4 = np.tile(np.eye(4), (6, 1, 1))
    k4[:, :3, :3] = intrinsics
    projection = torch.tensor(k4 @ np.linalg.inv(cam2ego)).float()[None].repeat(2, 1, 1, 1)
    maps = [torch.randn(12, 16, h // s, w // s) for s in (4, 8, 16, 32)]
    op = DeformableAggregation(16, 4, 6, 4, 5)
    feat, embed = torch.randn(2, 9, 16), torch.randn(2, 9, 16)
    keypoints = torch.randn(2, 9, 5, 3) * torch.tensor([15.0, 15.0, 1.0])
    got = op(feat, embed, keypoints, FeatureMaps(maps), projection, (w, h))
    want = reference_deformable(op, feat, embed, keypoints, maps, projection, (w, h))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)


def test_projection_visibility():
    intrinsics, cam2ego = camera_geometry(64, 192)
    k4 = np.tile(np.eye(4), (6, 1, 1))
    k4[:, :3, :3] = intrinsics
    projection = torch.tensor(k4 @ np.linalg.inv(cam2ego)).float()[None]
    points = torch.tensor([[[20.0, 0.0, 1.6], [-20.0, 0.0, 1.6]]])
    grid, visible = project_points(points, projection, (192, 64))
    assert visible[0, 0, 0] and not visible[0, 0, 1]  # front camera sees ahead, not behind
    assert visible[0, 3, 1] and not visible[0, 3, 0]  # back camera the other way
    torch.testing.assert_close(grid[0, 0, 0], torch.tensor([1 / 192, 1 / 64]), atol=1e-5, rtol=0)


def test_splat_adds_the_mean_of_what_reaches_each_cell():
    base = [torch.randn(2, 3, 6, 8), torch.randn(2, 3, 3, 4)]
    features = FeatureMaps(base)
    grid = torch.rand(30, 2) * 1.8 - 0.9
    image = torch.randint(0, 2, (30,))
    corners = features.corners(image, grid)
    ones = add_splat(features, torch.ones(30, 2, 3), *corners).maps
    twos = add_splat(features, torch.full((30, 2, 3), 2.0), *corners).maps
    for level in range(2):
        added = ones[level] - base[level]
        reached = added.abs() > 1e-6
        assert reached.any() and not reached.all()
        torch.testing.assert_close(added[reached], torch.ones(int(reached.sum())))
        torch.testing.assert_close(twos[level] - base[level], 2 * added)


def test_hilbert_code_walks_adjacent_cells():
    bits = 3
    side = 1 << bits
    cells = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    codes = hilbert_code(cells, bits)
    assert sorted(codes.tolist()) == list(range(side**3))
    walk = cells[np.argsort(codes)]
    assert np.all(np.abs(np.diff(walk, axis=0)).sum(axis=1) == 1)


def test_morton_code_interleaves_bits():
    assert morton_code(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 0], [1, 1, 1]]), 2).tolist() == [
        1,
        2,
        4,
        9,
        7,
    ]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(*[st.integers(0, 1023)] * 3), min_size=1, max_size=40))
def test_morton_code_matches_bitwise_interleaving(cells):
    grid = np.array(cells)
    want = [
        sum(((int(c[axis]) >> b) & 1) << (3 * b + axis) for b in range(10) for axis in range(3)) for c in grid
    ]
    assert morton_code(grid).tolist() == want


def test_morton_code_refuses_more_bits_than_its_table_and_coordinates_outside_the_grid():
    with pytest.raises(ValueError, match="bits must be 1 to 10"):
        morton_code(np.zeros((1, 3), int), 11)
    with pytest.raises(ValueError, match=r"must lie in \[0, 4\), got 0 to 4"):
        morton_code(np.array([[4, 0, 0]]), 2)
    with pytest.raises(ValueError, match=r"got -1 to 0"):
        morton_code(np.array([[-1, 0, 0]]))


@pytest.mark.parametrize("order", ["z", "z-trans", "hilbert", "hilbert-trans"])
def test_serialize_puts_padding_last(order):
    xyz = torch.randn(2, 10, 3) * 20
    mask = torch.rand(2, 10) > 0.4
    (perm,) = serialize(xyz, mask, (order,), 0.5)
    for b in range(2):
        assert sorted(perm[b].tolist()) == list(range(10))
        assert mask[b, perm[b]].tolist() == sorted(mask[b].tolist(), reverse=True)


def test_box_radar_distance_is_the_vector_norm():
    cfg = tiny_config()
    head = DetectionHead(cfg, default_anchors(cfg).det)
    anchor = torch.randn(2, 9, 11) * 30
    radar_xyz = torch.randn(2, 13, 3) * 30
    want = torch.linalg.vector_norm(anchor[:, :, None, :3] - radar_xyz[:, None], dim=-1)
    torch.testing.assert_close(head.radar_distance(anchor, radar_xyz), want, atol=1e-5, rtol=1e-6)


def test_splat_in_place_equals_the_copy():
    base = [torch.randn(2, 3, 6, 8), torch.randn(2, 3, 3, 4)]
    grid = torch.rand(30, 2) * 1.8 - 0.9
    image = torch.randint(0, 2, (30,))
    values = torch.randn(30, 2, 3)
    corners = FeatureMaps(base).corners(image, grid)
    copied = add_splat(FeatureMaps(base), values, *corners)
    features = FeatureMaps(base)
    in_place = add_splat(features, values, *corners, inplace=True)
    assert in_place.rows is features.rows
    for a, b in zip(in_place.maps, copied.maps, strict=True):
        assert torch.equal(a, b)


def reference_boxes_overlap(a, b):
    """Separating axes on the broadcast pairs."""
    a, b = torch.broadcast_tensors(a, b)
    separated = torch.zeros(a.shape[:-2], dtype=torch.bool)
    for poly in (a, b):
        edges = torch.roll(poly, -1, dims=-2) - poly
        axes = torch.stack([-edges[..., 1], edges[..., 0]], dim=-1)
        proj_a = torch.einsum("...kd,...md->...km", axes, a)
        proj_b = torch.einsum("...kd,...md->...km", axes, b)
        separated |= ((proj_a.amin(-1) > proj_b.amax(-1)) | (proj_b.amin(-1) > proj_a.amax(-1))).any(-1)
    return ~separated


def test_boxes_overlap_matches_the_broadcast_pairs():
    torch.manual_seed(6)
    ego = box_corners(
        torch.randn(3, 1, 5, 2) * 4,
        torch.randn(3, 1, 5),
        torch.full((3, 1, 5), 5.0),
        torch.full((3, 1, 5), 2.0),
    )
    agents = box_corners(
        torch.randn(1, 7, 5, 2) * 4, torch.randn(1, 7, 5), torch.rand(1, 7, 5) * 5, torch.rand(1, 7, 5) * 2
    )
    got = boxes_overlap(ego, agents)
    want = reference_boxes_overlap(ego, agents)
    assert got.shape == (3, 7, 5) and got.any() and not got.all()
    assert torch.equal(got, want)


def test_deformable_aggregation_without_visible_keypoints_adds_the_output_bias():
    intrinsics, cam2ego = camera_geometry(32, 64)
    k4 = np.tile(np.eye(4), (6, 1, 1))
    k4[:, :3, :3] = intrinsics
    projection = torch.tensor(k4 @ np.linalg.inv(cam2ego)).float()[None]
    maps = [torch.randn(6, 16, 32 // s, 64 // s) for s in (4, 8, 16, 32)]
    op = DeformableAggregation(16, 4, 6, 4, 5)
    feat, embed = torch.randn(1, 3, 16), torch.randn(1, 3, 16)
    overhead = torch.tensor([0.0, 0.0, 100.0]).expand(1, 3, 5, 3)  # straight up: no camera sees it
    got = op(feat, embed, overhead, FeatureMaps(maps), projection, (64, 32))
    torch.testing.assert_close(got, feat + op.out.bias)
