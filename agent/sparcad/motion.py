"""Motion and planning head (SparseDrive), with the ego query from the radar-enriched image features.

Queries: the `motion_agents` most confident detection instances plus one ego instance, whose feature is the
average pool of the front camera's stride-32 FPN map (after frustum fusion, so radar-enriched), plus an
embedding of the ego status when `cfg.ego_status`, and whose anchor is the ego box. Each layer runs
`motion_ops`: temporal attention to the queue of past frames' queries (warped like boxes), agent-agent
self-attention (ego included), agent-map cross-attention to the `motion_map` most confident map instances,
and the ego's cross-attention to every camera's stride-32 features; with `ego_radar` (ours, radar configs)
the ego query's range-adaptive aggregation of the radar points within the perception range; FFN and norms
between. With `cfg.lead_head` (ours) the ego query after the layers also regresses the lead actor's gap and
speed (anchors.lead_label).

Outputs: for each agent `forecast_modes` trajectories of `forecast_steps` at 0.5 s (ego-frame offsets from
the agent's centre) with mode logits; for the ego `plan_modes` plans of `plan_steps` for each of the 3
commands (right, left, straight) with mode logits. Each trajectory is its mode's anchor (rotated by the
agent's yaw for agents) plus the cumulative sum of predicted residual steps, so the modes start apart and
winner-take-all has distinct modes to choose between from the first step. Mode queries add an
embedding of the mode's anchor trajectory (agent anchors rotated by the agent's yaw).

`rescore_plans` is SparseDrive's collision-aware rescoring: an ego mode whose boxes along the plan overlap
a confident agent's box along its most likely forecast at the same step is pushed below every safe mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agent.sparcad.config import ModelConfig
from agent.sparcad.decoder import HeadOutput, Scene
from agent.sparcad.det_head import COS, SIN, X, Y, decode_boxes, encode_boxes, warp_boxes
from agent.sparcad.instance_bank import Frame, TemporalQueue
from agent.sparcad.ops import FFN, Attention, InstanceAttention, RangeAdaptiveRadarAttention, linear_relu_ln
from sim.types import EGO_LWH, EGO_REAR_AXLE_TO_CENTRE

EGO_DIM_SCALE = 1.1
EGO_STATUS_DIMS = 4
# Ego status scaled to order one: speed by 10 m/s, accelerations by 3 m/s^2, yaw rate by 0.3 rad/s.
EGO_STATUS_SCALE = (0.1, 1 / 3, 1 / 3, 1 / 0.3)

# The lead head's output units, also its loss's: they bring the gap and speed errors to the size of the
# plan's L1 in metres.
LEAD_GAP_SCALE = 10.0
LEAD_SPEED_SCALE = 5.0


@dataclass
class MotionOutput:
    """agent_index (B, K) into the detection instances; motion_cls (B, K, modes); motion_reg
    (B, K, modes, T_f, 2); plan_cls (B, 3, modes); plan_reg (B, 3, modes, T_p, 2), ego frame; lead (B, 2)
    the lead actor's gap (m) and speed (m/s) with `cfg.lead_head`, else None; ego (B, C) the ego query after
    the motion layers, before the ego status is added again for the plan modes."""

    agent_index: torch.Tensor
    motion_cls: torch.Tensor
    motion_reg: torch.Tensor
    plan_cls: torch.Tensor
    plan_reg: torch.Tensor
    lead: torch.Tensor | None = None
    ego: torch.Tensor | None = None


def ego_box() -> np.ndarray:
    """(1, 11) the ego's own box in the ego frame, at rest."""
    length, width, height = EGO_LWH
    return encode_boxes(
        np.array([[EGO_REAR_AXLE_TO_CENTRE, 0.0, height / 2]]),
        np.array([EGO_LWH]),
        np.zeros(1),
        np.zeros((1, 2)),
    )


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return x.gather(1, index.view(*index.shape, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:]))


class MotionPlanningHead(nn.Module):
    def __init__(self, cfg: ModelConfig, motion_anchors: np.ndarray, plan_anchors: np.ndarray) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dims
        self.register_buffer("motion_anchor", torch.tensor(motion_anchors, dtype=torch.float32))
        self.register_buffer("plan_anchor", torch.tensor(plan_anchors, dtype=torch.float32))
        self.register_buffer("ego_anchor", torch.tensor(ego_box(), dtype=torch.float32), persistent=False)
        self.ego_feature = nn.Sequential(*linear_relu_ln(c, 1, 1))
        if cfg.ego_status:
            self.ego_status_encoder = nn.Sequential(*linear_relu_ln(c, 1, 1, EGO_STATUS_DIMS))
        self.camera_embed = nn.Parameter(torch.randn(cfg.num_cams, c) * 0.02)
        self.layer_ops = cfg.motion_layer_ops
        self.layers = nn.ModuleList(
            nn.ModuleList(self._make_op(op) for op in self.layer_ops) for _ in range(cfg.motion_layers)
        )
        self.mode_encoder = nn.Sequential(*linear_relu_ln(c, 1, 2, cfg.forecast_steps * 2))
        self.plan_encoder = nn.Sequential(*linear_relu_ln(c, 1, 2, cfg.plan_steps * 2))
        self.motion_cls = nn.Sequential(*linear_relu_ln(c, 1, 2), nn.Linear(c, 1))
        self.motion_reg = nn.Sequential(*linear_relu_ln(c, 2, 2), nn.Linear(c, cfg.forecast_steps * 2))
        self.plan_cls = nn.Sequential(*linear_relu_ln(c, 1, 2), nn.Linear(c, 1))
        self.plan_reg = nn.Sequential(*linear_relu_ln(c, 2, 2), nn.Linear(c, cfg.plan_steps * 2))
        if cfg.lead_head:
            self.lead = nn.Sequential(*linear_relu_ln(c, 1, 2), nn.Linear(c, 2))
        self.queue = TemporalQueue(cfg.queue_length)

    def _make_op(self, op: str) -> nn.Module:
        c, heads = self.cfg.embed_dims, self.cfg.num_heads
        if op == "norm":
            return nn.LayerNorm(c)
        if op == "ffn":
            return FFN(c, self.cfg.ffn_ratio)
        if op == "ego_cross":
            return Attention(c, heads)
        if op == "ego_radar":
            return RangeAdaptiveRadarAttention(c, heads, self.cfg.perception_range)
        return InstanceAttention(c, heads)

    def reset(self) -> None:
        self.queue.reset()

    def forward(
        self, det: HeadOutput, map_out: HeadOutput, scene: Scene, box_encoder: nn.Module
    ) -> MotionOutput:
        cfg = self.cfg
        stride32 = scene.features.maps[-1]
        bm, c, h, w = stride32.shape
        b = bm // cfg.num_cams
        maps = stride32.view(b, cfg.num_cams, c, h, w)

        confidence = det.logits[-1].detach().sigmoid().amax(dim=-1)
        agent_index = confidence.topk(cfg.motion_agents, dim=1).indices
        agent_feat, agent_embed = _gather(det.feat, agent_index), _gather(det.embed, agent_index)
        agent_box = _gather(det.anchors[-1], agent_index)
        map_conf = map_out.logits[-1].detach().sigmoid().amax(dim=-1)
        map_index = map_conf.topk(cfg.motion_map, dim=1).indices
        map_feat, map_embed = _gather(map_out.feat, map_index), _gather(map_out.embed, map_index)

        ego_feat = self.ego_feature(maps[:, cfg.front_camera].mean(dim=(-2, -1)))[:, None]
        status_embed = None
        if cfg.ego_status:
            status = scene.ego_status * scene.ego_status.new_tensor(EGO_STATUS_SCALE)
            status_embed = self.ego_status_encoder(status)
            if scene.ego_status_known is not None:
                status_embed = status_embed * scene.ego_status_known[:, None].to(status_embed)
            ego_feat = ego_feat + status_embed[:, None]
        ego_anchor = self.ego_anchor[None].expand(b, -1, -1)
        tokens = (maps.flatten(3).transpose(2, 3) + self.camera_embed[None, :, None]).reshape(b, -1, c)

        query = torch.cat([agent_feat, ego_feat], dim=1)
        query_box = torch.cat([agent_box, ego_anchor], dim=1)
        pos = torch.cat([agent_embed, box_encoder(ego_anchor)], dim=1)
        memory = self.queue.advance(scene.continues, scene.prev2cur, scene.dt, warp_boxes)
        memory_embed = None if memory is None else box_encoder(memory.anchor)
        radar_range = None
        if scene.radar_xyz is not None and "ego_radar" in self.layer_ops:
            # From the ego frame's origin (the rear axle), as the lead label and the plans measure.
            radar_range = torch.linalg.vector_norm(scene.radar_xyz[..., :2], dim=-1)[:, None]  # (B, 1, P)
        for modules in self.layers:
            for op, module in zip(self.layer_ops, modules, strict=True):
                if op == "temporal":
                    if memory is not None:
                        query = module(query, pos, memory.feat, memory_embed, memory.mask)
                elif op == "agent_agent":
                    query = module(query, pos, query, pos)
                elif op == "agent_map":
                    query = module(query, pos, map_feat, map_embed)
                elif op == "ego_cross":
                    ego = query[:, -1:]
                    ego = ego + module(ego + pos[:, -1:], tokens, tokens)
                    query = torch.cat([query[:, :-1], ego], dim=1)
                elif op == "ego_radar":
                    ego = module(query[:, -1:], pos[:, -1:], scene.radar_feat, scene.radar_mask, radar_range)
                    query = torch.cat([query[:, :-1], ego], dim=1)
                else:
                    query = module(query)
        self.queue.push(
            Frame(
                feat=query.detach(),
                anchor=query_box.detach(),
                confidence=query.new_zeros(query.shape[:2]),
                valid=torch.ones(b, dtype=torch.bool, device=query.device),
            )
        )

        agents, ego = query[:, :-1], query[:, -1]
        lead = self.lead(ego) * ego.new_tensor([LEAD_GAP_SCALE, LEAD_SPEED_SCALE]) if cfg.lead_head else None
        sin, cos = agent_box[..., SIN, None, None], agent_box[..., COS, None, None]
        anchor = self.motion_anchor[None, None]
        rotated = torch.stack(
            [cos * anchor[..., 0] - sin * anchor[..., 1], sin * anchor[..., 0] + cos * anchor[..., 1]], dim=-1
        )
        mode_query = agents[:, :, None] + self.mode_encoder(rotated.flatten(-2))
        k, modes = agents.shape[1], cfg.forecast_modes
        motion_cls = self.motion_cls(mode_query)[..., 0]
        steps = self.motion_reg(mode_query).view(b, k, modes, cfg.forecast_steps, 2)
        motion_reg = rotated + steps.cumsum(dim=-2)
        if status_embed is not None:
            # Again after the layers: the shortest path from the ego's speed to the choice of mode.
            ego = ego + status_embed
        plan_query = ego[:, None, None] + self.plan_encoder(self.plan_anchor.flatten(-2))[None]
        plan_cls = self.plan_cls(plan_query)[..., 0]
        plan_steps = self.plan_reg(plan_query).view(b, cfg.num_commands, cfg.plan_modes, cfg.plan_steps, 2)
        plan_reg = self.plan_anchor[None] + plan_steps.cumsum(dim=-2)
        return MotionOutput(agent_index, motion_cls, motion_reg, plan_cls, plan_reg, lead, query[:, -1])


def _headings(traj: torch.Tensor, start: torch.Tensor, still: float = 0.1) -> torch.Tensor:
    """Yaw (..., T) along trajectories (..., T, 2) leaving start (..., 3) = (x, y, yaw); a step shorter than
    `still` metres keeps the previous heading."""
    prev = torch.cat([start[..., None, :2], traj[..., :-1, :]], dim=-2)
    step = traj - prev
    yaw = torch.atan2(step[..., 1], step[..., 0])
    moving = torch.linalg.vector_norm(step, dim=-1) > still
    out = []
    last = start[..., 2]
    for t in range(traj.shape[-2]):
        last = torch.where(moving[..., t], yaw[..., t], last)
        out.append(last)
    return torch.stack(out, dim=-1)


def box_corners(
    centre: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor
) -> torch.Tensor:
    """(..., 4, 2) corners of oriented boxes, counter-clockwise from front-left (as sim.geometry)."""
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    lx = torch.tensor([1.0, -1.0, -1.0, 1.0], device=centre.device) * (length / 2)[..., None]
    ly = torch.tensor([1.0, 1.0, -1.0, -1.0], device=centre.device) * (width / 2)[..., None]
    return torch.stack(
        [centre[..., 0, None] + c * lx - s * ly, centre[..., 1, None] + s * lx + c * ly], dim=-1
    )


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether convex quadrilaterals a and b (..., 4, 2), broadcast together, overlap (separating axes).

    Each polygon's axes and its projections onto them are worked out before broadcasting (the ego's plans
    against every agent would repeat them for each pair); only the cross projections are pairwise.
    """
    separated = None
    for poly in (a, b):
        edges = torch.roll(poly, -1, dims=-2) - poly
        axes = torch.stack([-edges[..., 1], edges[..., 0]], dim=-1)
        proj_a = torch.einsum("...kd,...md->...km", axes, a)
        proj_b = torch.einsum("...kd,...md->...km", axes, b)
        gap = ((proj_a.amin(-1) > proj_b.amax(-1)) | (proj_b.amin(-1) > proj_a.amax(-1))).any(dim=-1)
        separated = gap if separated is None else separated | gap
    return ~separated


def rescore_plans(
    motion: MotionOutput, agent_boxes: torch.Tensor, agent_score: torch.Tensor, threshold: float
) -> torch.Tensor:
    """Plan mode scores (B, 3, modes) in 0..1, minus 1 for every mode that collides with a confident agent.

    agent_boxes (B, K, 11) and agent_score (B, K) of the motion agents. The ego box (scaled by 1.1 like
    SparseDrive) rides each plan, its centre ahead of the rear axle along the plan's heading; each agent's
    box rides its most likely forecast; both are compared at the plan's steps.
    """
    steps = motion.plan_reg.shape[-2]
    plans = motion.plan_reg
    b = plans.shape[0]
    ego_start = plans.new_zeros(b, 1, 1, 3)
    ego_yaw = _headings(plans, ego_start.expand(*plans.shape[:3], 3))
    heading = torch.stack([torch.cos(ego_yaw), torch.sin(ego_yaw)], dim=-1)
    ego_centre = plans + EGO_REAR_AXLE_TO_CENTRE * heading
    ego_len = torch.full_like(ego_yaw, EGO_LWH[0] * EGO_DIM_SCALE)
    ego_wid = torch.full_like(ego_yaw, EGO_LWH[1] * EGO_DIM_SCALE)
    ego = box_corners(ego_centre, ego_yaw, ego_len, ego_wid)  # (B, 3, M, T, 4, 2)

    best = motion.motion_cls.argmax(dim=-1)
    traj = motion.motion_reg.gather(
        2, best[..., None, None, None].expand(-1, -1, 1, *motion.motion_reg.shape[-2:])
    )[:, :, 0, :steps]
    boxes = decode_boxes(agent_boxes)
    centre = agent_boxes[..., X : Y + 1]
    start = torch.cat([centre, boxes["yaw"][..., None]], dim=-1)
    positions = centre[:, :, None] + traj
    agent_yaw = _headings(positions, start)
    lwh = boxes["lwh"][:, :, None].expand(-1, -1, steps, -1)
    agent = box_corners(positions, agent_yaw, lwh[..., 0], lwh[..., 1])  # (B, K, T, 4, 2)

    hit = boxes_overlap(ego[:, :, :, None], agent[:, None, None])  # (B, 3, M, K, T)
    hit = hit & (agent_score > threshold)[:, None, None, :, None]
    collides = hit.flatten(-2).any(dim=-1)
    return motion.plan_cls.sigmoid() - collides.to(plans.dtype)
