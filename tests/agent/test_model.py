"""Shapes of every part, radar off, gradients, temporal state and overfitting a fixed batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from sparcad_helpers import synthetic_inputs, synthetic_observation, synthetic_targets, tiny_config
from torch.nn import functional as F

from agent.sparcad import backbone
from agent.sparcad.backbone import FPN, DepthHead, ResNet, add_upsampled
from agent.sparcad.config import EGO_RADAR_LAYER, _layers, paper, small
from agent.sparcad.det_head import DetectionHead, decode_boxes, encode_boxes, warp_boxes
from agent.sparcad.fusion import FrustumFusion
from agent.sparcad.inputs import COMMAND_INDEX, ego_motion, observation_to_inputs, without_radar
from agent.sparcad.losses import compute_losses
from agent.sparcad.map_head import warp_polylines
from agent.sparcad.model import SparcAdModel
from agent.sparcad.motion import MotionOutput, rescore_plans
from agent.sparcad.ops import FeatureMaps, RangeAdaptiveRadarAttention, torch_threads
from agent.sparcad.radar_encoder import RadarEncoder
from sim.types import Command


@pytest.mark.parametrize(("depth", "channels"), [(18, (8, 16, 32, 64)), (50, (32, 64, 128, 256))])
def test_resnet_and_fpn_levels(depth, channels):
    backbone = ResNet(depth, 8)
    feats = backbone(torch.randn(2, 3, 64, 96))
    assert [f.shape[1] for f in feats] == list(channels)
    assert [f.shape[-2:] for f in feats] == [(16, 24), (8, 12), (4, 6), (2, 3)]  # strides 4, 8, 16, 32
    for separable in (False, True):
        levels = FPN(backbone.out_channels, 16, separable)(feats).maps
        assert [tuple(f.shape) for f in levels] == [(2, 16, 64 // s, 96 // s) for s in (4, 8, 16, 32)]
    depth_maps = DepthHead(16, 3)(levels, torch.tensor([100.0, 200.0]))
    assert [tuple(d.shape) for d in depth_maps] == [(2, 16, 24), (2, 8, 12), (2, 4, 6)]
    assert all((d > 0).all() for d in depth_maps)


def test_radar_encoder_and_fusion_shapes(cfg):
    inputs = synthetic_inputs(cfg, batch=2)
    mask = inputs.radar_mask.clone()
    mask[1, -10:] = False
    enc = RadarEncoder(32, 4, 2, 16, 0.5, ("z", "hilbert"), 2)
    feat = enc(inputs.radar, mask)
    assert feat.shape == (*inputs.radar.shape[:2], 32)
    assert torch.all(feat[1, -10:] == 0)
    maps = [torch.randn(12, 32, -(-64 // s), -(-176 // s)) for s in (4, 8, 16, 32)]
    fusion = FrustumFusion(32, 4, 6, 4, 2)
    fused, enriched = fusion(
        feat, inputs.radar[..., :3], mask, FeatureMaps(maps), inputs.projection, inputs.image_wh
    )
    assert fused.shape == feat.shape
    assert [e.shape for e in enriched.maps] == [m.shape for m in maps]
    assert any((e != m).any() for e, m in zip(enriched.maps, maps, strict=True))  # radar reached the images


def test_padding_points_do_not_change_the_result(cfg):
    inputs = synthetic_inputs(cfg)
    enc = RadarEncoder(32, 4, 2, 16, 0.5, ("z", "hilbert"), 2).eval()
    padded = torch.cat([inputs.radar, torch.randn(1, 7, 7) * 30], dim=1)
    mask = torch.cat([inputs.radar_mask, torch.zeros(1, 7, dtype=torch.bool)], dim=1)
    with torch.no_grad():
        torch.testing.assert_close(
            enc(padded, mask)[:, : inputs.radar.shape[1]], enc(inputs.radar, inputs.radar_mask)
        )


def test_radar_encoder_and_fusion_treat_each_sample_alone(cfg):
    """A batch of two gives each sample what it gets alone: the flat row indices of the serialised blocks
    and of the fusion's (image, point) pairs must not mix samples."""
    inputs = synthetic_inputs(cfg, batch=2)
    mask = inputs.radar_mask.clone()
    mask[0, -5:] = False
    torch.manual_seed(0)
    enc = RadarEncoder(32, 4, 2, 16, 0.5, ("z", "hilbert"), 2).eval()
    fusion = FrustumFusion(32, 4, 6, 4, 2).eval()
    maps = [torch.randn(12, 32, -(-64 // s), -(-176 // s)) for s in (4, 8, 16, 32)]

    def run(rows, images):
        xyz = inputs.radar[rows, ..., :3]
        with torch.no_grad():
            feat = enc(inputs.radar[rows], mask[rows])
            fused, enriched = fusion(
                feat,
                xyz,
                mask[rows],
                FeatureMaps([m[images] for m in maps]),
                inputs.projection[rows],
                inputs.image_wh,
            )
        return feat, fused, enriched.maps

    batched = run(slice(0, 2), slice(0, 12))
    for b in range(2):
        alone = run(slice(b, b + 1), slice(6 * b, 6 * b + 6))
        torch.testing.assert_close(batched[0][b : b + 1], alone[0])
        torch.testing.assert_close(batched[1][b : b + 1], alone[1])
        for got, want in zip(batched[2], alone[2], strict=True):
            torch.testing.assert_close(got[6 * b : 6 * b + 6], want)


@pytest.mark.parametrize("radar", [True, False])
def test_model_output_shapes(radar):
    cfg = tiny_config(radar)
    torch.manual_seed(0)
    model = SparcAdModel(cfg)
    inputs = synthetic_inputs(cfg, batch=2)
    out = model(inputs, with_depth=True)
    n, m, layers = cfg.num_det_anchors, cfg.num_map_anchors, cfg.decoder_layers
    assert len(out.det.anchors) == len(out.det.logits) == layers
    assert all(a.shape == (2, n, 11) for a in out.det.anchors)
    assert all(c.shape == (2, n, cfg.num_classes) for c in out.det.logits)
    assert all(a.shape == (2, m, cfg.map_points * 2) for a in out.map.anchors)
    assert all(c.shape == (2, m, cfg.num_map_classes) for c in out.map.logits)
    k = cfg.motion_agents
    assert out.motion.motion_cls.shape == (2, k, cfg.forecast_modes)
    assert out.motion.motion_reg.shape == (2, k, cfg.forecast_modes, cfg.forecast_steps, 2)
    assert out.motion.plan_cls.shape == (2, 3, cfg.plan_modes)
    assert out.motion.plan_reg.shape == (2, 3, cfg.plan_modes, cfg.plan_steps, 2)
    assert [d.shape for d in out.depth] == [(12, 64 // s, 176 // s) for s in (4, 8, 16)]
    predictions = model.decode(out, inputs.command)
    assert len(predictions) == 2
    for p in predictions:
        assert p.waypoints.shape == (6, 2) and np.isfinite(p.waypoints).all()
        assert p.forecasts.shape[1:] == (cfg.forecast_modes, cfg.forecast_steps, 2)
        assert p.map_polylines["points"].shape[1:] == (cfg.map_points, 2)


def test_paper_config_builds_the_published_sizes():
    cfg = paper()
    model = SparcAdModel(cfg)
    assert model.det_head.bank.anchor.shape == (900, 11)
    assert model.map_head.bank.anchor.shape == (100, 40)
    assert model.image_encoder.backbone.out_channels == (256, 512, 1024, 2048)
    assert len(model.det_head.layers) == 6 and cfg.radar_sweeps == 6 and cfg.embed_dims == 256


class Poison:
    """Raises on any use: stands for a radar tensor that must not be touched."""

    def __getattr__(self, name):
        raise AssertionError(f"radar input touched ({name})")

    def __getitem__(self, key):
        raise AssertionError("radar input touched (indexing)")


def test_radar_off_never_touches_radar():
    cfg = dataclasses.replace(tiny_config(False), motion_ops=EGO_RADAR_LAYER)
    model = SparcAdModel(cfg)
    assert not [name for name, _ in model.named_parameters() if "radar" in name or "fusion" in name]
    assert all("radar" not in ops for layer in (cfg.layer_ops("det"), cfg.layer_ops("map")) for ops in layer)
    assert "ego_radar" not in cfg.motion_layer_ops
    assert not [m for m in model.modules() if isinstance(m, RangeAdaptiveRadarAttention)]
    inputs = dataclasses.replace(synthetic_inputs(cfg), radar=Poison(), radar_mask=Poison())
    model.decode(model(inputs), inputs.command)
    obs = dataclasses.replace(synthetic_observation(cfg), radar_points=Poison(), radar_fields=Poison())
    assert observation_to_inputs(obs, cfg, np.eye(4), False, 0.0).radar is None


def test_without_radar_equals_an_observation_with_no_radar_points():
    cfg = tiny_config(True)
    obs = synthetic_observation(cfg)
    assert len(obs.radar_points) > 0
    empty = dataclasses.replace(obs, radar_points=np.zeros((0, len(obs.radar_fields))))
    taken_away = without_radar(observation_to_inputs(obs, cfg, np.eye(4), False, 0.0))
    never_had = observation_to_inputs(empty, cfg, np.eye(4), False, 0.0)
    for f in dataclasses.fields(taken_away):
        assert torch.equal(getattr(taken_away, f.name), getattr(never_had, f.name)), f.name
    with pytest.raises(ValueError, match="no radar"):
        without_radar(synthetic_inputs(tiny_config(False)))


def test_radar_changes_the_plan():
    cfg = tiny_config(True)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    inputs = synthetic_inputs(cfg)
    moved = dataclasses.replace(inputs, radar=inputs.radar + torch.tensor([1.0, 0, 0, 0, 0, 0, 0]))
    with torch.no_grad():
        a, b = model(inputs), model(moved)
    assert not torch.allclose(a.motion.plan_reg, b.motion.plan_reg)


def test_hidden_ego_status_reaches_no_sample_it_is_hidden_from():
    cfg = tiny_config(True)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    inputs = synthetic_inputs(cfg, batch=2)
    faster = dataclasses.replace(inputs, ego_status=inputs.ego_status + torch.tensor([5.0, 1.0, 0.5, 0.2]))
    known = torch.tensor([False, True])
    with torch.no_grad():
        shown = model(inputs).motion.plan_reg
        base = model(inputs, ego_status_known=known).motion
        changed = model(faster, ego_status_known=known).motion
        everyone = model(inputs, ego_status_known=torch.tensor([True, True])).motion.plan_reg
    # Hidden: the plan and its scores cannot see the status; shown: the status moves them, and a mask of
    # all True is the same as no mask.
    assert torch.equal(base.plan_reg[0], changed.plan_reg[0]) and torch.equal(
        base.plan_cls[0], changed.plan_cls[0]
    )
    assert not torch.allclose(base.plan_reg[1], changed.plan_reg[1])
    assert torch.equal(everyone, shown) and torch.equal(base.plan_reg[1], shown[1])


def _with_clutter(inputs, count=400):
    """Radar points everywhere too, so every query has points in range whatever the weights do."""
    g = torch.Generator().manual_seed(0)
    clutter = torch.zeros(1, count, 7)
    clutter[..., :2] = torch.rand(1, count, 2, generator=g) * 100 - 50
    radar = torch.cat([inputs.radar, clutter], dim=1)
    return dataclasses.replace(inputs, radar=radar, radar_mask=torch.ones(radar.shape[:2], dtype=torch.bool))


def _two_frames(model, cfg):
    """Run a first frame (filling the temporal queues), return the second frame's outputs and inputs."""
    model(_with_clutter(synthetic_inputs(cfg, seed=0)))
    second = dataclasses.replace(
        _with_clutter(synthetic_inputs(cfg, seed=1)),
        continues=torch.tensor([True]),
        prev2cur=torch.from_numpy(ego_motion(5.0, 0.1, 0.1)).float()[None],
        dt=torch.tensor([0.1]),
    )
    return model(second, with_depth=True), second


@pytest.mark.parametrize("ours", [False, True])
def test_gradients_reach_every_parameter(ours):
    cfg = tiny_config(True)
    if ours:  # the lead head and the ego's radar aggregation
        cfg = dataclasses.replace(cfg, lead_head=True, motion_ops=EGO_RADAR_LAYER)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).train()
    out, inputs = _two_frames(model, cfg)
    losses = compute_losses(out, inputs.command, synthetic_targets(cfg, seed=1), cfg)
    assert ("lead" in losses) == ours
    losses["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_temporal_state_changes_outputs_and_resets():
    cfg = tiny_config(True)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    with torch.no_grad():
        with_memory, inputs = _two_frames(model, cfg)
        model.reset_memory()
        fresh = model(inputs)
        again = model(dataclasses.replace(inputs, continues=torch.tensor([False])))
    assert not torch.allclose(with_memory.det.anchors[-1], fresh.det.anchors[-1])
    torch.testing.assert_close(fresh.det.anchors[-1], again.det.anchors[-1])
    assert len(model.det_head.bank.queue.frames) == 1  # history dropped, this frame kept


def test_queue_keeps_three_frames():
    cfg = tiny_config(True)
    model = SparcAdModel(cfg).eval()
    inputs = dataclasses.replace(
        synthetic_inputs(cfg), continues=torch.tensor([True]), dt=torch.tensor([0.1])
    )
    with torch.no_grad():
        for _ in range(5):
            model(inputs)
    assert len(model.det_head.bank.queue.frames) == cfg.queue_length
    assert len(model.motion_head.queue.frames) == cfg.queue_length


@pytest.mark.parametrize("layers", [1, 2])
def test_the_queue_carries_seed_confidences_only_where_the_seeds_were_merged(layers):
    """The cache raises the first num_temporal instances' confidence to their seeds' decayed one because
    the merge put the seeds there; a one-layer decoder does not merge, so nothing is carried."""
    cfg = dataclasses.replace(
        tiny_config(True), det_ops=_layers(layers), map_ops=_layers(layers), confidence_decay=1.0
    )
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    first = synthetic_inputs(cfg)
    second = dataclasses.replace(first, continues=torch.tensor([True]), dt=torch.tensor([0.1]))
    with torch.no_grad():
        model(first)
        seed = model.det_head.bank.queue.frames[-1].confidence
        logits = model(second).det.logits[-1]
    current = logits.sigmoid().amax(dim=-1)
    k = cfg.num_det_temporal
    if layers > 1:  # seeds lead: with decay 1 each keeps at least its last confidence
        current = torch.cat([torch.maximum(current[:, :k], seed), current[:, k:]], dim=1)
    expected = current.topk(k, dim=1).values
    torch.testing.assert_close(model.det_head.bank.queue.frames[-1].confidence, expected, rtol=0, atol=0)


def test_box_warp_follows_ego_motion_and_velocity():
    box = torch.tensor(
        encode_boxes(
            np.array([[10.0, 2.0, 0.7]]), np.array([[4.6, 1.9, 1.5]]), np.array([0.3]), np.array([[2.0, 0.0]])
        )
    ).float()[None]
    prev2cur = torch.from_numpy(ego_motion(10.0, 0.0, 0.5)).float()[None]  # ego drove 5 m straight
    warped = decode_boxes(warp_boxes(box, prev2cur, torch.tensor([0.5])))
    torch.testing.assert_close(warped["xyz"][0, 0], torch.tensor([10.0 + 1.0 - 5.0, 2.0, 0.7]))
    turn = torch.from_numpy(ego_motion(0.0, 1.0, 0.5)).float()[None]  # ego turned 0.5 rad in place
    warped = decode_boxes(warp_boxes(box, turn, torch.tensor([0.0])))
    torch.testing.assert_close(warped["yaw"][0, 0], torch.tensor(0.3 - 0.5))
    line = torch.tensor([[[0.0, 0.0, 10.0, 0.0]]])
    torch.testing.assert_close(
        warp_polylines(line, prev2cur, torch.tensor([0.5])), torch.tensor([[[-5.0, 0, 5, 0]]])
    )


def test_commands_map_onto_three():
    assert COMMAND_INDEX[Command.LEFT] == COMMAND_INDEX[Command.CHANGE_LANE_LEFT] == 1
    assert COMMAND_INDEX[Command.RIGHT] == COMMAND_INDEX[Command.CHANGE_LANE_RIGHT] == 0
    assert COMMAND_INDEX[Command.STRAIGHT] == COMMAND_INDEX[Command.LANE_FOLLOW] == 2


def test_small_model_overfits_a_fixed_batch():
    cfg = tiny_config(True)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).train()
    inputs, targets = synthetic_inputs(cfg), synthetic_targets(cfg)
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3, foreach=True)
    first = None
    # The loss first falls below a tenth at about step 110; where exactly moves with float rounding.
    for _ in range(300):
        model.reset_memory()
        loss = compute_losses(model(inputs), inputs.command, targets, cfg)["total"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        first = first or loss.item()
        if loss.item() < first / 10:
            break
    assert loss.item() < first / 10


def test_folding_batchnorm_keeps_the_outputs():
    torch.manual_seed(0)
    model = SparcAdModel(tiny_config(False)).train()
    images = torch.randn(6, 3, 64, 176)
    model.image_encoder(images)  # move the running statistics away from their initial values
    model.eval()
    with torch.no_grad():
        before = model.image_encoder(images)
        model.image_encoder.fold_batchnorm()
        after = model.image_encoder(images)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    for a, b in zip(before.maps, after.maps, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_rescoring_demotes_plans_that_hit_a_confident_agent():
    t = torch.arange(1, 7, dtype=torch.float32) * 0.5
    straight = torch.stack([t * 8.0, torch.zeros(6)], dim=-1)  # drives through the parked car at x = 16
    aside = torch.stack([t * 8.0, t * 4.0], dim=-1)  # swerves left well clear of it
    plan_reg = torch.stack([straight, aside])[None, None].expand(1, 3, 2, 6, 2)
    plan_cls = torch.tensor([3.0, 0.0]).expand(1, 3, 2)
    car = torch.tensor(
        encode_boxes(
            np.array([[16.0, 0.0, 0.75]]), np.array([[4.6, 1.9, 1.5]]), np.zeros(1), np.zeros((1, 2))
        )
    ).float()[None]
    motion = MotionOutput(
        agent_index=torch.zeros(1, 1, dtype=torch.long),
        motion_cls=torch.zeros(1, 1, 6),
        motion_reg=torch.zeros(1, 1, 6, 12, 2),  # the car stays where it is
        plan_cls=plan_cls,
        plan_reg=plan_reg,
    )
    scores = rescore_plans(motion, car, torch.tensor([[0.9]]), 0.3)
    assert (scores[0, :, 1] > scores[0, :, 0]).all()
    unsure = rescore_plans(motion, car, torch.tensor([[0.1]]), 0.3)
    assert (unsure[0, :, 0] > unsure[0, :, 1]).all()


def test_decode_without_rescoring_takes_the_planners_best_mode():
    """decode(rescore=False) chooses by the plan classifier alone; with the rescoring the choice follows
    rescore_plans. The classifier's favourite mode is made to drive into the first motion agent, which
    stands still and counts as confident (threshold 0, below every sigmoid score); the other modes run far
    from every agent."""
    cfg = dataclasses.replace(tiny_config(True), score_threshold=0.0)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    inputs = synthetic_inputs(cfg, batch=1)
    with torch.no_grad():
        outputs = model(inputs)
    motion, command = outputs.motion, int(inputs.command[0])
    agents = outputs.det.anchors[-1].gather(1, motion.agent_index[..., None].expand(-1, -1, 11))
    plan_reg = torch.full_like(motion.plan_reg, 1000.0)
    plan_reg[:, :, :, :, 1] += torch.arange(cfg.plan_modes, dtype=plan_reg.dtype)[:, None] * 100.0
    plan_reg[0, command, 0] = agents[0, 0, :2]  # every step on the agent's centre
    plan_cls = torch.zeros_like(motion.plan_cls)
    plan_cls[0, command] = torch.linspace(3.0, -3.0, cfg.plan_modes)  # mode 0 first, then 1, 2, ...
    motion = dataclasses.replace(
        motion, plan_reg=plan_reg, plan_cls=plan_cls, motion_reg=torch.zeros_like(motion.motion_reg)
    )
    outputs = dataclasses.replace(outputs, motion=motion)
    without = model.decode(outputs, inputs.command, rescore=False)[0]
    with_rescoring = model.decode(outputs, inputs.command)[0]
    np.testing.assert_array_equal(without.waypoints, plan_reg[0, command, 0].double().numpy())
    np.testing.assert_array_equal(without.plan_scores, plan_cls[0].sigmoid().numpy())
    np.testing.assert_array_equal(with_rescoring.waypoints, plan_reg[0, command, 1].double().numpy())
    assert with_rescoring.plan_scores[command, 0] < 0 < with_rescoring.plan_scores[command, 1]


def reference_corners(self, image, grid):
    """FeatureMaps.corners written one corner at a time."""
    h, w = self.heights.to(grid.dtype), self.widths.to(grid.dtype)
    x = (grid[:, 0, None] + 1) * (w / 2) - 0.5
    y = (grid[:, 1, None] + 1) * (h / 2) - 0.5
    index, weight = [], []
    for dy in (0, 1):
        for dx in (0, 1):
            cx, cy = torch.floor(x) + dx, torch.floor(y) + dy
            inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
            weight.append((1 - (x - cx).abs()) * (1 - (y - cy).abs()) * inside)
            col = torch.minimum(cx.clamp_min(0), w - 1).long()
            row = torch.minimum(cy.clamp_min(0), h - 1).long()
            index.append(self.offsets + (image[:, None] * self.heights + row) * self.widths + col)
    return torch.stack(index, dim=-1), torch.stack(weight, dim=-1)


def reference_box_distance(self, anchor, radar_xyz):
    return torch.linalg.vector_norm(anchor[:, :, None, :3] - radar_xyz[:, None], dim=-1)


def reference_add_upsampled(fine, coarse):
    return fine + F.interpolate(coarse, size=fine.shape[-2:], mode="nearest")


@pytest.mark.parametrize("shape", [(2, 4, 6, 10), (2, 4, 5, 9)])
def test_fpn_upsampling_matches_interpolate(shape):
    fine = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    coarse = torch.randn(2, 4, 3, 5).contiguous(memory_format=torch.channels_last)
    want = reference_add_upsampled(fine, coarse)
    got = add_upsampled(fine, coarse)
    assert got is fine  # added in place
    torch.testing.assert_close(got, want, atol=0, rtol=0)


def _float64(inputs):
    """The same inputs with every floating-point tensor in float64."""
    tensors = {f.name: getattr(inputs, f.name) for f in dataclasses.fields(inputs)}
    floats = {k: v for k, v in tensors.items() if isinstance(v, torch.Tensor) and v.is_floating_point()}
    return dataclasses.replace(inputs, **{k: v.double() for k, v in floats.items()})


@pytest.mark.parametrize("radar", [True, False])
def test_inference_matches_the_straightforward_reference(radar, monkeypatch):
    """The `small` agent's model over consecutive synthetic frames (temporal queues in use), against the same
    model with the straightforward forms of the fast paths: bilinear corners one by one, FPN upsampling by
    F.interpolate, box-to-radar distances as a vector norm. In float64: in float32 the untrained forecast
    layers amplify the rounding differences of the two forms by an amount that depends on the CPU's
    kernels (1.4e-4 on forecasts of up to 420 on an AMD EPYC, past a 1e-4 tolerance that held on the
    first machine); in float64 they differed by at most 3e-13 there, so the check is about the algorithm
    and can be tight."""
    cfg = small(radar)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    model.image_encoder.fold_batchnorm()
    model.double()
    observations = [synthetic_observation(cfg, seed=i, timestamp=0.1 * i) for i in range(3)]
    inputs = [
        _float64(observation_to_inputs(obs, cfg, ego_motion(5.0, 0.02, 0.1), i > 0, 0.1 if i else 0.0))
        for i, obs in enumerate(observations)
    ]

    def run():
        model.reset_memory()
        with torch.inference_mode():
            return [model(item) for item in inputs]

    fast = run()
    monkeypatch.setattr(FeatureMaps, "corners", reference_corners)
    monkeypatch.setattr(backbone, "add_upsampled", reference_add_upsampled)
    monkeypatch.setattr(DetectionHead, "radar_distance", reference_box_distance)
    reference = run()
    for got, want in zip(fast, reference, strict=True):
        pairs = {
            "boxes": (got.det.anchors[-1], want.det.anchors[-1]),
            "box logits": (got.det.logits[-1], want.det.logits[-1]),
            "polylines": (got.map.anchors[-1], want.map.anchors[-1]),
            "polyline logits": (got.map.logits[-1], want.map.logits[-1]),
            "plans": (got.motion.plan_reg, want.motion.plan_reg),
            "plan scores": (got.motion.plan_cls, want.motion.plan_cls),
            "forecasts": (got.motion.motion_reg, want.motion.motion_reg),
            "forecast scores": (got.motion.motion_cls, want.motion.motion_cls),
        }
        for name, (a, b) in pairs.items():
            assert a.dtype == torch.float64, name
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10, msg=lambda m, name=name: f"{name}: {m}")
        assert torch.equal(got.motion.agent_index, want.motion.agent_index)


@pytest.mark.parametrize(("radar", "separable"), [(True, True), (False, True), (True, False)])
def test_inference_fast_paths_equal_the_autograd_path(radar, separable):
    """Without autograd the FPN writes its pointwise convolutions straight into the sampling table and the
    frustum fusion splats into it in place: bit for bit the outputs of the path autograd takes."""
    cfg = dataclasses.replace(tiny_config(radar), fpn_separable=separable)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    inputs = synthetic_inputs(cfg, batch=2)
    with torch.inference_mode():
        fast = model(inputs)
    model.reset_memory()
    slow = model(inputs)
    for got, want in ((fast.det, slow.det), (fast.map, slow.map)):
        for a, b in zip(got.anchors + got.logits, want.anchors + want.logits, strict=True):
            assert torch.equal(a, b)
    for name in ("motion_cls", "motion_reg", "plan_cls", "plan_reg"):
        assert torch.equal(getattr(fast.motion, name), getattr(slow.motion, name))


@pytest.mark.parametrize("radar", [True, False])
def test_outputs_do_not_depend_on_the_thread_count(radar):
    """A results file must not change with the cores of the machine: the `small` model's outputs on 2 and
    4 threads equal those on one, bit for bit (its motion head keeps the top 10 map instances, a row count
    at which MKL's product rounds differently on two threads)."""
    cfg = small(radar)
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    inputs = synthetic_inputs(cfg, batch=1)
    outputs = {}
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2, 4):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                outputs[threads] = model(inputs)
            model.reset_memory()
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(previous)
    want = outputs[1]
    for threads in (2, 4):
        got = outputs[threads]
        for head in ("det", "map"):
            mine, theirs = getattr(got, head), getattr(want, head)
            for a, b in zip(mine.anchors + mine.logits, theirs.anchors + theirs.logits, strict=True):
                assert torch.equal(a, b), (threads, head)
        for name in ("motion_cls", "motion_reg", "plan_cls", "plan_reg"):
            assert torch.equal(getattr(got.motion, name), getattr(want.motion, name)), (threads, name)


def test_torch_threads_restores_the_count_after_an_error():
    previous = torch.get_num_threads()
    with pytest.raises(RuntimeError), torch_threads(2):
        assert torch.get_num_threads() == 2
        raise RuntimeError
    assert torch.get_num_threads() == previous


def test_images_are_normalised_as_floats():
    cfg = tiny_config(False)
    obs = synthetic_observation(cfg)
    images = observation_to_inputs(obs, cfg, np.eye(4), False, 0.0).images[0]
    mean = torch.tensor([123.675, 116.28, 103.53])[:, None, None]
    std = torch.tensor([58.395, 57.12, 57.375])[:, None, None]
    want = (torch.from_numpy(obs.images).permute(0, 3, 1, 2).float() - mean) / std
    assert images.dtype == torch.float32
    assert torch.equal(images, want)
    as_floats = dataclasses.replace(obs, images=obs.images.astype(np.float64))
    assert torch.equal(observation_to_inputs(as_floats, cfg, np.eye(4), False, 0.0).images[0], want)
