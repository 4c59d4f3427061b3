"""Instance bank (Sparse4D v3 / SparseDrive): learnable anchors plus temporal instances over a frame queue.

Each frame the head starts from the learnable anchor table with zero instance features (Sparse4D's
default). After the head, the `num_temporal` most confident instances are pushed into a queue of the last
`queue_length` frames. At the next frame every queued frame is warped into the new ego frame (by the ego
motion and, for boxes, by the instances' own velocity over the time step); the whole queue is the key set
of the decoder's temporal attention, and after the first (single-frame) decoder layer the newest frame's
instances replace the least confident current ones (Sparse4D's `update`). The confidence of a carried
instance decays by `confidence_decay` per frame unless it is re-confirmed.

The queue is per sample: `continues[b]` False (a new route, or a time gap over `max_time_gap`) drops that
sample's history; the others keep theirs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

Warp = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class Frame:
    """One queued frame: features (B, K, C), anchors (B, K, D) in the current ego frame, confidence
    (B, K) and which samples it is valid for (B,)."""

    feat: torch.Tensor
    anchor: torch.Tensor
    confidence: torch.Tensor
    valid: torch.Tensor


@dataclass
class Memory:
    """What the decoder sees of the past: the queue concatenated, and the newest frame (the seed)."""

    feat: torch.Tensor
    anchor: torch.Tensor
    mask: torch.Tensor
    seed: Frame


class TemporalQueue:
    """Frames of instances, newest last, warped into the current ego frame at each step."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.frames: list[Frame] = []

    def reset(self) -> None:
        self.frames = []

    def advance(
        self, continues: torch.Tensor, prev2cur: torch.Tensor, dt: torch.Tensor, warp: Warp
    ) -> Memory | None:
        """Warp the queue into the current frame and return it, or None when no sample has history."""
        if not self.frames or self.frames[-1].feat.shape[0] != continues.shape[0]:
            self.reset()
            return None
        self.frames = [
            Frame(f.feat, warp(f.anchor, prev2cur, dt), f.confidence, f.valid & continues)
            for f in self.frames
        ]
        if not bool(self.frames[-1].valid.any()):
            self.reset()
            return None
        feat = torch.cat([f.feat for f in self.frames], dim=1)
        anchor = torch.cat([f.anchor for f in self.frames], dim=1)
        mask = torch.cat([f.valid[:, None].expand(-1, f.feat.shape[1]) for f in self.frames], dim=1)
        return Memory(feat, anchor, mask, self.frames[-1])

    def push(self, frame: Frame) -> None:
        self.frames = [*self.frames, frame][-self.length :]


class InstanceBank(nn.Module):
    """Learnable anchors (N, D) and the temporal queue of the `num_temporal` most confident instances."""

    def __init__(
        self, anchors: np.ndarray, dims: int, num_temporal: int, queue_length: int, decay: float
    ) -> None:
        super().__init__()
        self.anchor = nn.Parameter(torch.tensor(anchors, dtype=torch.float32).reshape(len(anchors), -1))
        self.dims, self.num_temporal, self.decay = dims, num_temporal, decay
        self.queue = TemporalQueue(queue_length)

    def reset(self) -> None:
        self.queue.reset()

    def initial(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero instance features (B, N, C) and the anchor table (B, N, D)."""
        anchor = self.anchor[None].expand(batch, -1, -1)
        return anchor.new_zeros(batch, anchor.shape[1], self.dims), anchor

    def memory(
        self, continues: torch.Tensor, prev2cur: torch.Tensor, dt: torch.Tensor, warp: Warp
    ) -> Memory | None:
        return self.queue.advance(continues, prev2cur, dt, warp)

    def merge(
        self, feat: torch.Tensor, anchor: torch.Tensor, logits: torch.Tensor, memory: Memory
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Seed instances first, then the most confident (N - K) current ones; per sample with history."""
        k = self.num_temporal
        confidence = logits.detach().sigmoid().amax(dim=-1)
        top = confidence.topk(feat.shape[1] - k, dim=1).indices
        keep_feat = feat.gather(1, top[..., None].expand(-1, -1, feat.shape[-1]))
        keep_anchor = anchor.gather(1, top[..., None].expand(-1, -1, anchor.shape[-1]))
        merged_feat = torch.cat([memory.seed.feat, keep_feat], dim=1)
        merged_anchor = torch.cat([memory.seed.anchor, keep_anchor], dim=1)
        valid = memory.seed.valid[:, None, None]
        return torch.where(valid, merged_feat, feat), torch.where(valid, merged_anchor, anchor)

    def cache(
        self, feat: torch.Tensor, anchor: torch.Tensor, logits: torch.Tensor, memory: Memory | None
    ) -> None:
        """Push the `num_temporal` most confident final instances (detached) into the queue."""
        k = self.num_temporal
        confidence = logits.detach().sigmoid().amax(dim=-1)
        if memory is not None:
            carried = torch.maximum(confidence[:, :k], memory.seed.confidence * self.decay)
            carried = torch.where(memory.seed.valid[:, None], carried, confidence[:, :k])
            confidence = torch.cat([carried, confidence[:, k:]], dim=1)
        conf, top = confidence.topk(k, dim=1)
        self.queue.push(
            Frame(
                feat=feat.detach().gather(1, top[..., None].expand(-1, -1, feat.shape[-1])),
                anchor=anchor.detach().gather(1, top[..., None].expand(-1, -1, anchor.shape[-1])),
                confidence=conf,
                valid=torch.ones(feat.shape[0], dtype=torch.bool, device=feat.device),
            )
        )
