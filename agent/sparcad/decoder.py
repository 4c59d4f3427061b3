"""The sparse decoder shared by the detection and map heads (SparseDrive's Sparse4DHead).

Each of the N layers runs a configurable sequence of operations on the instance features:

- `radar`: range-adaptive radar aggregation (with its own residual and LayerNorm), skipped with radar off;
- `temporal`: attention to the instance bank's queue of past frames (skipped when there is none);
- `self`: self-attention among the instances;
- `deformable`: deformable aggregation of the image features at the instances' keypoints;
- `ffn`, `norm`;
- `refine`: the head's refinement of the anchors and classification (one prediction per layer).

After the first layer's refinement the temporal instances are merged in (instance_bank.InstanceBank.merge).
The subclasses say what an anchor is: its encoder, keypoints, radar distance, refinement and warp.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agent.sparcad.config import ModelConfig
from agent.sparcad.instance_bank import InstanceBank
from agent.sparcad.ops import (
    FFN,
    DeformableAggregation,
    FeatureMaps,
    InstanceAttention,
    RangeAdaptiveRadarAttention,
    torch_threads,
)

NUM_LEVELS = 4


@dataclass
class Scene:
    """Everything the heads read: the FPN levels of every camera, ego->pixel projections (B, M, 4, 4), the
    image size (W, H), radar features (B, P, C), positions (B, P, 3) and mask (B, P) or None with radar off,
    the temporal inputs: continues (B,), prev2cur (B, 4, 4), dt (B,); ego_status (B, 4) and
    ego_status_known (B,) bool, None when every sample's status is shown; and the torch threads the
    deformable aggregation runs on (the rest of the heads runs on one: ops.torch_threads)."""

    features: FeatureMaps
    projection: torch.Tensor
    image_wh: tuple[int, int]
    radar_feat: torch.Tensor | None
    radar_xyz: torch.Tensor | None
    radar_mask: torch.Tensor | None
    continues: torch.Tensor
    prev2cur: torch.Tensor
    dt: torch.Tensor
    ego_status: torch.Tensor
    ego_status_known: torch.Tensor | None
    threads: int


@dataclass
class HeadOutput:
    """Final instance features and anchor embeddings (B, N, C); per-layer anchors and class logits."""

    feat: torch.Tensor
    embed: torch.Tensor
    anchors: list[torch.Tensor]
    logits: list[torch.Tensor]


class DeformableOp(nn.Module):
    """Keypoint generation for the head's anchors followed by deformable aggregation."""

    def __init__(self, keypoints: nn.Module, aggregation: DeformableAggregation) -> None:
        super().__init__()
        self.keypoints = keypoints
        self.aggregation = aggregation

    def forward(
        self, feat: torch.Tensor, embed: torch.Tensor, anchor: torch.Tensor, scene: Scene
    ) -> torch.Tensor:
        points = self.keypoints(feat, anchor)
        with torch_threads(scene.threads):
            return self.aggregation(feat, embed, points, scene.features, scene.projection, scene.image_wh)


class SparseHead(nn.Module, ABC):
    """Anchors + instance bank + N decoder layers. Subclasses define the anchor-specific parts."""

    kind = ""  # "det" or "map": which of the config's layer layouts
    num_keypoints = 0  # keypoints per instance for the deformable aggregation

    def __init__(self, cfg: ModelConfig, anchors: np.ndarray, num_temporal: int, r_max: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.r_max = r_max
        self.layer_ops = cfg.layer_ops(self.kind)
        self.bank = InstanceBank(
            anchors, cfg.embed_dims, num_temporal, cfg.queue_length, cfg.confidence_decay
        )
        self.encoder = self.make_encoder()
        self.layers = nn.ModuleList(nn.ModuleList(self._make_op(op) for op in ops) for ops in self.layer_ops)

    def _make_op(self, op: str) -> nn.Module:
        c, heads = self.cfg.embed_dims, self.cfg.num_heads
        if op == "radar":
            return RangeAdaptiveRadarAttention(c, heads, self.r_max)
        if op in ("temporal", "self"):
            return InstanceAttention(c, heads)
        if op == "norm":
            return nn.LayerNorm(c)
        if op == "ffn":
            return FFN(c, self.cfg.ffn_ratio)
        if op == "deformable":
            keypoints = self.make_keypoints()
            aggregation = DeformableAggregation(
                c, self.cfg.weight_groups, self.cfg.num_cams, NUM_LEVELS, self.num_keypoints
            )
            return DeformableOp(keypoints, aggregation)
        return self.make_refine()

    @abstractmethod
    def make_encoder(self) -> nn.Module:
        """Anchor (B, N, D) -> anchor embedding (B, N, C)."""

    @abstractmethod
    def make_keypoints(self) -> nn.Module:
        """Module (feat (B, N, C), anchor (B, N, D)) -> keypoints (B, N, num_keypoints, 3), ego frame."""

    @abstractmethod
    def make_refine(self) -> nn.Module:
        """Module (feat, embed, anchor) -> (refined anchor, class logits (B, N, classes))."""

    @abstractmethod
    def radar_distance(self, anchor: torch.Tensor, radar_xyz: torch.Tensor) -> torch.Tensor:
        """(B, N, P) distance from each instance to each radar point."""

    @abstractmethod
    def warp(self, anchor: torch.Tensor, prev2cur: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        """Anchors of the previous frame moved into the current ego frame."""

    def reset(self) -> None:
        self.bank.reset()

    def forward(self, scene: Scene) -> HeadOutput:
        batch = scene.prev2cur.shape[0]
        feat, anchor = self.bank.initial(batch)
        memory = self.bank.memory(scene.continues, scene.prev2cur, scene.dt, self.warp)
        memory_embed = None if memory is None else self.encoder(memory.anchor)
        embed = self.encoder(anchor)
        anchors, logits = [], []
        # The first layer's refinement puts the queue's seeds first (every layer ends with one); a
        # single layer does not merge, and then the cache must not assume seeds lead the instances.
        merges = memory is not None and len(self.layer_ops) > 1
        for index, (ops, modules) in enumerate(zip(self.layer_ops, self.layers, strict=True)):
            for op, module in zip(ops, modules, strict=True):
                if op == "radar":
                    assert scene.radar_feat is not None and scene.radar_xyz is not None
                    distance = self.radar_distance(anchor.detach(), scene.radar_xyz)
                    feat = module(feat, embed, scene.radar_feat, scene.radar_mask, distance)
                elif op == "temporal":
                    if memory is not None:
                        feat = module(feat, embed, memory.feat, memory_embed, memory.mask)
                elif op == "self":
                    feat = module(feat, embed, feat, embed)
                elif op in ("norm", "ffn"):
                    feat = module(feat)
                elif op == "deformable":
                    feat = module(feat, embed, anchor, scene)
                else:
                    anchor, layer_logits = module(feat, embed, anchor)
                    anchors.append(anchor)
                    logits.append(layer_logits)
                    if index == 0 and merges:
                        feat, anchor = self.bank.merge(feat, anchor, layer_logits, memory)
                    embed = self.encoder(anchor)
        self.bank.cache(feat, anchor, logits[-1], memory if merges else None)
        return HeadOutput(feat=feat, embed=embed, anchors=anchors, logits=logits)
