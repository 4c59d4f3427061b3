"""Training losses (SparseDrive's, with its weights in `ModelConfig.loss_weights`).

- Detection, every decoder layer: Hungarian matching (scipy) on focal classification cost + weighted box
  L1 cost; sigmoid focal loss on all queries, box L1 on the matched ones.
- Map, every decoder layer: Hungarian matching on focal cost + point L1 cost, each ground-truth polyline
  taken in whichever direction is closer (MapTR's permutation equivalence, reduced to the two directions);
  focal loss and point L1.
- Motion: the motion agents matched to ground truth by the final detection layer's assignment;
  winner-take-all over modes by average displacement, focal loss on the mode logits, L1 on the winner.
- Planning: the same over the ego's modes of the sample's command.
- Depth: L1 between the depth head and the rendered depth, min-pooled to each of the first three levels.

Focal and L1 sums are normalised by the number of ground-truth instances (at least 1), as Sparse4D.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import torch
from scipy.optimize import linear_sum_assignment
from torch.nn import functional as F

from agent.sparcad.config import ModelConfig
from agent.sparcad.motion import LEAD_GAP_SCALE, LEAD_SPEED_SCALE, MotionOutput

if TYPE_CHECKING:
    from agent.sparcad.model import ModelOutput

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
# Box L1 weights: centre twice the rest (Sparse4D's reg_weights).
BOX_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)


@dataclass
class Targets:
    """Ground truth of a batch, ego frame. Per-sample lists where counts vary:

    boxes (N, 11) encoded by det_head.encode_boxes; labels (N,) ActorKind; agent_future (N, T_f, 2)
    offsets of each box centre from its current position at 0.5 s steps, agent_future_mask (N, T_f);
    map_points (M, P, 2), map_labels (M,) map_head.MAP_CLASSES. Batched: ego_future (B, T_p, 2) rear-axle
    positions at 0.5 s, ego_future_mask (B, T_p); depth (B, cams, H, W) metres, 0 where unknown, or None;
    lead (B, 3) anchors.lead_label (gap, speed, present), or None.
    """

    boxes: list[torch.Tensor]
    labels: list[torch.Tensor]
    agent_future: list[torch.Tensor]
    agent_future_mask: list[torch.Tensor]
    map_points: list[torch.Tensor]
    map_labels: list[torch.Tensor]
    ego_future: torch.Tensor
    ego_future_mask: torch.Tensor
    depth: torch.Tensor | None = None
    lead: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> Targets:
        values = {}
        for f in fields(self):
            v = getattr(self, f.name)
            values[f.name] = (
                [t.to(device) for t in v] if isinstance(v, list) else (None if v is None else v.to(device))
            )
        return Targets(**values)


def _focal(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Summed sigmoid focal loss (alpha 0.25, gamma 2) of logits against a 0/1 target of the same shape."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = FOCAL_ALPHA * target + (1 - FOCAL_ALPHA) * (1 - target)
    return (alpha_t * (1 - p_t) ** FOCAL_GAMMA * ce).sum()


def focal_cost(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """(N, G) classification cost of each query for each ground truth (Sparse4D / DETR focal cost)."""
    p = logits.sigmoid()
    neg = -(1 - p + 1e-8).log() * (1 - FOCAL_ALPHA) * p.pow(FOCAL_GAMMA)
    pos = -(p + 1e-8).log() * FOCAL_ALPHA * (1 - p).pow(FOCAL_GAMMA)
    return (pos - neg)[:, labels]


def _assign(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    rows, cols = linear_sum_assignment(cost.detach().cpu().numpy())
    device = cost.device
    return torch.as_tensor(rows, device=device), torch.as_tensor(cols, device=device)


def _one_hot(
    n: int, classes: int, rows: torch.Tensor, labels: torch.Tensor, like: torch.Tensor
) -> torch.Tensor:
    target = like.new_zeros(n, classes)
    target[rows, labels] = 1.0
    return target


def match_boxes(
    logits: torch.Tensor, boxes: torch.Tensor, gt: torch.Tensor, labels: torch.Tensor, cfg: ModelConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Hungarian assignment of queries (N,) to ground-truth boxes (G,): (query rows, gt cols)."""
    w = boxes.new_tensor(BOX_WEIGHTS)
    with torch.no_grad():
        cost = cfg.loss_weights.det_cls * focal_cost(logits, labels) + cfg.loss_weights.det_box * torch.cdist(
            boxes * w, gt * w, p=1
        )
    return _assign(cost)


def _map_point_cost(points: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean point L1 (N, G) with each gt in its better direction, and whether that is reversed (N, G)."""
    n, p = points.shape[:2]
    flat = points.reshape(n, -1)
    forward = torch.cdist(flat, gt.reshape(len(gt), -1), p=1) / p
    backward = torch.cdist(flat, gt.flip(1).reshape(len(gt), -1), p=1) / p
    return torch.minimum(forward, backward), backward < forward


def detection_loss(
    logits: list[torch.Tensor], anchors: list[torch.Tensor], targets: Targets, cfg: ModelConfig
) -> tuple[torch.Tensor, torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Summed over layers and samples; returns (cls, box, final-layer assignments per sample)."""
    cls_loss = logits[0].new_zeros(())
    box_loss = logits[0].new_zeros(())
    w = logits[0].new_tensor(BOX_WEIGHTS)
    final: list[tuple[torch.Tensor, torch.Tensor]] = []
    for layer_logits, layer_boxes in zip(logits, anchors, strict=True):
        final = []
        for b in range(layer_logits.shape[0]):
            gt, labels = targets.boxes[b], targets.labels[b]
            norm = max(len(gt), 1)
            if len(gt):
                rows, cols = match_boxes(layer_logits[b], layer_boxes[b], gt, labels, cfg)
                box_loss = box_loss + ((layer_boxes[b, rows] - gt[cols]).abs() * w).sum() / norm
            else:
                rows = cols = labels.new_zeros(0)
            final.append((rows, cols))
            target = _one_hot(layer_logits.shape[1], cfg.num_classes, rows, labels[cols], layer_logits)
            cls_loss = cls_loss + _focal(layer_logits[b], target) / norm
    return cfg.loss_weights.det_cls * cls_loss, cfg.loss_weights.det_box * box_loss, final


def map_loss(
    logits: list[torch.Tensor], anchors: list[torch.Tensor], targets: Targets, cfg: ModelConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    cls_loss = logits[0].new_zeros(())
    pts_loss = logits[0].new_zeros(())
    for layer_logits, layer_points in zip(logits, anchors, strict=True):
        b_size, n = layer_logits.shape[:2]
        points = layer_points.view(b_size, n, cfg.map_points, 2)
        for b in range(b_size):
            gt, labels = targets.map_points[b], targets.map_labels[b]
            norm = max(len(gt), 1)
            rows = cols = labels.new_zeros(0)
            if len(gt):
                with torch.no_grad():
                    pts_cost, _ = _map_point_cost(points[b], gt)
                    cost = cfg.loss_weights.map_cls * focal_cost(layer_logits[b], labels)
                    cost = cost + cfg.loss_weights.map_pts * pts_cost
                rows, cols = _assign(cost)
                matched = points[b, rows]
                forward = (matched - gt[cols]).abs().sum(-1).mean(-1)
                backward = (matched - gt[cols].flip(1)).abs().sum(-1).mean(-1)
                pts_loss = pts_loss + torch.minimum(forward, backward).sum() / norm
            target = _one_hot(n, cfg.num_map_classes, rows, labels[cols], layer_logits)
            cls_loss = cls_loss + _focal(layer_logits[b], target) / norm
    return cfg.loss_weights.map_cls * cls_loss, cfg.loss_weights.map_pts * pts_loss


def _winner_take_all(
    cls: torch.Tensor, reg: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """cls (A, M), reg (A, M, T, 2), gt (A, T, 2), mask (A, T): summed focal and winner L1 over A."""
    m = mask.to(reg.dtype)
    steps = m.sum(-1).clamp_min(1.0)
    ade = (torch.linalg.vector_norm(reg - gt[:, None], dim=-1) * m[:, None]).sum(-1) / steps[:, None]
    best = ade.detach().argmin(dim=-1)
    target = F.one_hot(best, cls.shape[-1]).to(cls.dtype)
    winner = reg[torch.arange(len(best), device=reg.device), best]
    l1 = ((winner - gt).abs().sum(-1) * m).sum(-1) / steps
    return _focal(cls, target), l1.sum()


def motion_loss(
    motion: MotionOutput,
    assignments: list[tuple[torch.Tensor, torch.Tensor]],
    num_queries: int,
    targets: Targets,
    cfg: ModelConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    cls_loss = motion.motion_cls.new_zeros(())
    reg_loss = motion.motion_cls.new_zeros(())
    for b, (rows, cols) in enumerate(assignments):
        gt_of_query = torch.full((num_queries,), -1, dtype=torch.long, device=rows.device)
        gt_of_query[rows] = cols
        gt_index = gt_of_query[motion.agent_index[b]]
        keep = gt_index >= 0
        if keep.any():
            gt = gt_index[keep]
            mask = targets.agent_future_mask[b][gt]
            cls, reg = _winner_take_all(
                motion.motion_cls[b, keep], motion.motion_reg[b, keep], targets.agent_future[b][gt], mask
            )
            norm = max(len(targets.boxes[b]), 1)
            cls_loss = cls_loss + cls / norm
            reg_loss = reg_loss + reg / norm
    return cfg.loss_weights.motion_cls * cls_loss, cfg.loss_weights.motion_reg * reg_loss


def planning_loss(
    motion: MotionOutput, command: torch.Tensor, targets: Targets, cfg: ModelConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    batch = torch.arange(len(command), device=command.device)
    cls, reg = _winner_take_all(
        motion.plan_cls[batch, command],
        motion.plan_reg[batch, command],
        targets.ego_future,
        targets.ego_future_mask,
    )
    return cfg.loss_weights.plan_cls * cls / len(command), cfg.loss_weights.plan_reg * reg / len(command)


# Not in ModelConfig.loss_weights, whose fields every checkpoint header written before the lead head fixes.
LEAD_WEIGHT = 0.5


def lead_loss(lead: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """lead (B, 2) predicted gap and speed; gt (B, 3) anchors.lead_label. L1 on the gap always (capped
    at the range when no actor leads), on the speed where one does (both averaged over the batch, so the
    speed term weighs more in batches with more leads); weighted by LEAD_WEIGHT."""
    gap = (lead[:, 0] - gt[:, 0]).abs() / LEAD_GAP_SCALE
    speed = (lead[:, 1] - gt[:, 1]).abs() * gt[:, 2] / LEAD_SPEED_SCALE
    return LEAD_WEIGHT * (gap + speed).mean()


def depth_loss(depth: list[torch.Tensor], gt: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """L1 on each level; the ground truth is min-pooled (nearest surface) over each feature cell."""
    gt = gt.flatten(0, 1)
    far = torch.where(gt > 0, gt, torch.full_like(gt, float("inf")))
    loss = gt.new_zeros(())
    for pred in depth:
        pooled = -F.adaptive_max_pool2d(-far[:, None], pred.shape[-2:])[:, 0]
        valid = torch.isfinite(pooled) & (pooled < cfg.max_depth)
        if valid.any():
            loss = loss + (pred[valid] - pooled[valid]).abs().mean()
    return cfg.loss_weights.depth * loss


def compute_losses(
    outputs: ModelOutput, command: torch.Tensor, targets: Targets, cfg: ModelConfig
) -> dict[str, torch.Tensor]:
    """All weighted loss terms and their sum under 'total'; no motion or planning terms when the outputs
    have no motion head (the perception stage)."""
    losses: dict[str, torch.Tensor] = {}
    losses["det_cls"], losses["det_box"], assignment = detection_loss(
        outputs.det.logits, outputs.det.anchors, targets, cfg
    )
    losses["map_cls"], losses["map_pts"] = map_loss(outputs.map.logits, outputs.map.anchors, targets, cfg)
    if outputs.motion is not None:
        num_queries = outputs.det.logits[-1].shape[1]
        losses["motion_cls"], losses["motion_reg"] = motion_loss(
            outputs.motion, assignment, num_queries, targets, cfg
        )
        losses["plan_cls"], losses["plan_reg"] = planning_loss(outputs.motion, command, targets, cfg)
        if outputs.motion.lead is not None and targets.lead is not None:
            losses["lead"] = lead_loss(outputs.motion.lead, targets.lead)
    if outputs.depth is not None and targets.depth is not None:
        losses["depth"] = depth_loss(outputs.depth, targets.depth, cfg)
    losses["total"] = torch.stack(list(losses.values())).sum()
    return losses
