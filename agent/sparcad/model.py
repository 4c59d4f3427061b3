"""The SpaRC-AD model: image encoder, radar encoder and frustum fusion, detection and map decoders, motion
and planning head; and the decoding of its outputs into plans, boxes, polylines and forecasts.

With `cfg.radar` False the radar encoder, the frustum fusion and every radar decoder operation are not
built and `Inputs.radar` is never read: the camera-only SparseDrive-style baseline from the same code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agent.sparcad.anchors import AnchorTables, default_anchors
from agent.sparcad.backbone import DepthHead, ImageEncoder
from agent.sparcad.config import ModelConfig
from agent.sparcad.decoder import HeadOutput, Scene
from agent.sparcad.det_head import DetectionHead, decode_boxes
from agent.sparcad.fusion import FrustumFusion
from agent.sparcad.inputs import Inputs
from agent.sparcad.map_head import MapHead
from agent.sparcad.motion import MotionOutput, MotionPlanningHead, rescore_plans
from agent.sparcad.ops import torch_threads
from agent.sparcad.radar_encoder import RadarEncoder

DET_ANCHORS = "det_head.bank.anchor"
MAP_ANCHORS = "map_head.bank.anchor"
MOTION_ANCHORS = "motion_head.motion_anchor"
PLAN_ANCHORS = "motion_head.plan_anchor"


@dataclass
class ModelOutput:
    det: HeadOutput
    map: HeadOutput
    motion: MotionOutput | None
    depth: list[torch.Tensor] | None


@dataclass
class Prediction:
    """One sample's decoded outputs (numpy, ego frame).

    waypoints (6, 2): the chosen plan; plan_scores (3, modes) after collision rescoring (unless decode's
    rescore is False); detections: the motion agents above the score threshold: xyz, lwh, yaw, velocity,
    score, kind, mode_scores (D, modes); forecasts (D, modes, T_f, 2) positions; map_polylines: points
    (L, P, 2), kind (L,), score (L,).
    """

    waypoints: np.ndarray
    plan_scores: np.ndarray
    detections: dict[str, np.ndarray]
    forecasts: np.ndarray
    map_polylines: dict[str, np.ndarray]


class SparcAdModel(nn.Module):
    def __init__(self, cfg: ModelConfig, anchors: AnchorTables | None = None) -> None:
        super().__init__()
        anchors = anchors or default_anchors(cfg)
        anchors.check(cfg)
        self.cfg = cfg
        self.anchor_source = anchors.source
        c = cfg.embed_dims
        self.image_encoder = ImageEncoder(cfg.backbone_depth, cfg.backbone_width, c, cfg.fpn_separable)
        self.depth_head = DepthHead(c, cfg.depth_levels)
        if cfg.radar:
            self.radar_encoder = RadarEncoder(
                c,
                cfg.num_heads,
                cfg.radar_blocks,
                cfg.radar_window,
                cfg.radar_voxel,
                cfg.radar_orders,
                cfg.ffn_ratio,
            )
            self.fusion = FrustumFusion(c, cfg.num_heads, cfg.num_cams, 4, cfg.ffn_ratio)
        self.det_head = DetectionHead(cfg, anchors.det)
        self.map_head = MapHead(cfg, anchors.map)
        self.motion_head = MotionPlanningHead(cfg, anchors.motion, anchors.plan)

    def reset_memory(self) -> None:
        """Forget the temporal state (a new route)."""
        self.det_head.reset()
        self.map_head.reset()
        self.motion_head.reset()

    def anchor_tables(self) -> AnchorTables:
        state = self.state_dict()
        cfg = self.cfg
        return AnchorTables(
            det=state[DET_ANCHORS].detach().cpu().numpy(),
            map=state[MAP_ANCHORS].detach().cpu().numpy().reshape(cfg.num_map_anchors, cfg.map_points, 2),
            motion=state[MOTION_ANCHORS].cpu().numpy(),
            plan=state[PLAN_ANCHORS].cpu().numpy(),
            source=self.anchor_source,
        )

    def forward(
        self,
        inputs: Inputs,
        with_depth: bool | None = None,
        with_motion: bool = True,
        ego_status_known: torch.Tensor | None = None,
    ) -> ModelOutput:
        """Run every part. Depth is predicted when training unless `with_depth` says otherwise; the motion
        and planning head is skipped with `with_motion` False (the perception stage of training).
        `ego_status_known` (B,) bool hides the ego status from the planner where False (training's
        ego-status dropout); None shows it to every sample."""
        cfg = self.cfg
        b, m = inputs.images.shape[:2]
        images = inputs.images.flatten(0, 1).contiguous(memory_format=torch.channels_last)
        features = self.image_encoder(images)
        depth = None
        if self.training if with_depth is None else with_depth:
            focal = inputs.intrinsics[..., 0, 0].flatten()
            depth = self.depth_head(features.maps[: cfg.depth_levels], focal)
        radar_feat = radar_xyz = radar_mask = None
        if cfg.radar:
            if inputs.radar is None or inputs.radar_mask is None:
                raise ValueError("this model uses radar but the inputs have no radar points")
            radar_xyz, radar_mask = inputs.radar[..., :3], inputs.radar_mask
            radar_feat = self.radar_encoder(inputs.radar, radar_mask)
            radar_feat, features = self.fusion(
                radar_feat, radar_xyz, radar_mask, features, inputs.projection, inputs.image_wh
            )
        scene = Scene(
            features=features,
            projection=inputs.projection,
            image_wh=inputs.image_wh,
            radar_feat=radar_feat,
            radar_xyz=radar_xyz,
            radar_mask=radar_mask,
            continues=inputs.continues,
            prev2cur=inputs.prev2cur,
            dt=inputs.dt,
            ego_status=inputs.ego_status,
            ego_status_known=ego_status_known,
            threads=torch.get_num_threads(),
        )
        motion = None
        # One thread for the heads makes the outputs the same at any thread count: MKL's matrix product
        # (torch 2.13, MKL 2024.2) rounds differently on two threads than on one for 5 to 11 rows (the
        # motion head's top-10 map instances), and more of the heads' operations differ at four. They are
        # thousands of small operations, which a second thread hardly speeds up. Their deformable
        # aggregation, whose operations gave the same bits on 1 to 16 threads, and the encoders run on the
        # caller's threads (docs/model.md, Devices). Backward passes run on the caller's threads.
        with torch_threads(1):
            det = self.det_head(scene)
            map_out = self.map_head(scene)
            if with_motion:
                motion = self.motion_head(det, map_out, scene, self.det_head.encoder)
        return ModelOutput(det=det, map=map_out, motion=motion, depth=depth)

    @torch.no_grad()
    def decode(self, outputs: ModelOutput, command: torch.Tensor, rescore: bool = True) -> list[Prediction]:
        """Plans for each sample's command (after collision rescoring), boxes, forecasts and polylines.

        rescore False chooses each plan by the planner's mode scores alone, without SparseDrive's
        collision-aware rescoring (an ablation: `bench/rescoring.py`); plan_scores are then those scores.
        """
        cfg = self.cfg
        motion = outputs.motion
        if motion is None:
            raise ValueError("decode needs the motion head's outputs (forward with with_motion=True)")
        det_score, det_kind = outputs.det.logits[-1].sigmoid().max(dim=-1)
        index = motion.agent_index
        agent_boxes = outputs.det.anchors[-1].gather(1, index[..., None].expand(-1, -1, 11))
        agent_score, agent_kind = det_score.gather(1, index), det_kind.gather(1, index)
        plan_scores = (
            rescore_plans(motion, agent_boxes, agent_score, cfg.score_threshold)
            if rescore
            else motion.plan_cls.sigmoid()
        )
        batch = torch.arange(len(command), device=command.device)
        best = plan_scores[batch, command].argmax(dim=-1)
        waypoints = motion.plan_reg[batch, command, best]
        boxes = decode_boxes(agent_boxes)
        forecasts = agent_boxes[:, :, None, None, :2] + motion.motion_reg
        mode_scores = motion.motion_cls.softmax(dim=-1)
        map_score, map_kind = outputs.map.logits[-1].sigmoid().max(dim=-1)
        points = outputs.map.anchors[-1].view(len(command), -1, cfg.map_points, 2)
        predictions = []
        for b in range(len(command)):
            keep = agent_score[b] > cfg.score_threshold
            keep_map = map_score[b] > cfg.score_threshold
            detections = {name: value[b][keep].cpu().numpy() for name, value in boxes.items()}
            detections.update(
                score=agent_score[b][keep].cpu().numpy(),
                kind=agent_kind[b][keep].cpu().numpy(),
                mode_scores=mode_scores[b][keep].cpu().numpy(),
            )
            predictions.append(
                Prediction(
                    waypoints=waypoints[b].double().cpu().numpy(),
                    plan_scores=plan_scores[b].cpu().numpy(),
                    detections=detections,
                    forecasts=forecasts[b][keep].cpu().numpy(),
                    map_polylines={
                        "points": points[b][keep_map].cpu().numpy(),
                        "kind": map_kind[b][keep_map].cpu().numpy(),
                        "score": map_score[b][keep_map].cpu().numpy(),
                    },
                )
            )
        return predictions
