"""Validation of a model on held-out episodes: losses, detection mAP / mAVE, map AP, and open-loop
planning L2 / collision rate / trajectory consistency (`eval.openloop` defines the metrics).

The held-out sequences are fixed by the run's seed: `validation_sequences` sequences of
`validation_length` consecutive agent ticks, the temporal memory carried through each. Detection and map
metrics use every query of the final decoder layer; planning uses the agent's own plan (the command's
best mode after collision rescoring). Consistency compares the plans of a sequence's first and last frame
when they lie a whole plan step (0.5 s) apart.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
import torch

from agent.sparcad.dataset import (
    PLAN_TICKS,
    FutureBoxes,
    Sample,
    SequenceRenderer,
    SequenceSampler,
    relative_pose,
)
from agent.sparcad.det_head import VX, VY, X, Y
from agent.sparcad.losses import compute_losses
from agent.sparcad.model import ModelOutput, SparcAdModel
from eval.openloop import (
    DetectionFrame,
    MapFrame,
    PlanningMetrics,
    detection_metrics,
    map_metrics,
    planning_metrics,
    trajectory_consistency,
)
from sim.types import EGO_LWH, EGO_REAR_AXLE_TO_CENTRE

if TYPE_CHECKING:
    from agent.sparcad.train import TrainConfig

# Held-out sequences are drawn with their own stream of sequence numbers.
VALIDATION_SEED = 7_777


def sequence_frames(
    model: SparcAdModel, renderer: SequenceRenderer, seed: int, sequences: int, length: int
) -> Iterator[tuple[int, Sample, ModelOutput]]:
    """(k, frame, the model's outputs on it) for each frame of sequences k = 0 .. sequences - 1 of `length`
    ticks, drawn uniformly at `seed` from the renderer's episodes, the temporal memory carried through
    each sequence; no depth is rendered or predicted."""
    sampler = SequenceSampler(renderer.logs.standing, length)
    with torch.no_grad():
        for k in range(sequences):
            samples = renderer.render(sampler.ref(seed, k), length, 1, with_depth=False)
            model.reset_memory()
            for sample in samples:
                yield k, sample, model(sample.inputs, with_depth=False)


def held_out_frames(
    model: SparcAdModel, renderer: SequenceRenderer, cfg: TrainConfig
) -> Iterator[tuple[Sample, ModelOutput]]:
    """Each frame of the sequences `validate` reads, with the model's outputs on it (`sequence_frames`)."""
    frames = sequence_frames(
        model, renderer, cfg.seed + VALIDATION_SEED, cfg.validation_sequences, cfg.validation_length
    )
    for _, sample, outputs in frames:
        yield sample, outputs


def _detections(outputs: ModelOutput) -> DetectionFrame:
    score, kind = outputs.det.logits[-1][0].sigmoid().max(dim=-1)
    boxes = outputs.det.anchors[-1][0]
    return DetectionFrame(
        centres=boxes[:, X : Y + 1].double().numpy(),
        velocity=boxes[:, VX : VY + 1].double().numpy(),
        kind=kind.numpy(),
        score=score.double().numpy(),
    )


def _map(outputs: ModelOutput, points: int) -> MapFrame:
    score, kind = outputs.map.logits[-1][0].sigmoid().max(dim=-1)
    polylines = outputs.map.anchors[-1][0].view(-1, points, 2)
    return MapFrame(points=polylines.double().numpy(), kind=kind.numpy(), score=score.double().numpy())


def plan_metrics(
    plans: list[np.ndarray], truths: list[np.ndarray], futures: list[FutureBoxes]
) -> PlanningMetrics:
    """Open-loop L2 and collision rate of the plans (S of them, (T, 2) each) against the expert's
    future (S, (T, 2)) and the agents' future boxes of each sample, with the ego's box."""
    return planning_metrics(
        np.array(plans),
        np.array(truths),
        np.ones((len(plans), len(plans[0])), dtype=bool),
        [f.centres for f in futures],
        [f.yaw for f in futures],
        [f.size for f in futures],
        [f.mask for f in futures],
        ego_size=(EGO_LWH[0], EGO_LWH[1]),
        ego_centre_offset=EGO_REAR_AXLE_TO_CENTRE,
    )


@torch.no_grad()
def validate(
    model: SparcAdModel, renderer: SequenceRenderer, cfg: TrainConfig, with_motion: bool = True
) -> dict[str, float]:
    """Metrics over the held-out sequences (plain floats, NaN where undefined)."""
    model_cfg = model.cfg
    model.eval()
    span = cfg.validation_length
    det_pred, det_true, map_pred, map_true = [], [], [], []
    plans, truths, futures = [], [], []
    lead_errors = []
    first_plans, last_plans, transforms = [], [], []
    loss_sum, loss_count = 0.0, 0
    # Held-out sequences are drawn uniformly, standing ticks included: the metrics describe the data as it is.
    sampler = SequenceSampler(renderer.logs.standing, span)
    for k in range(cfg.validation_sequences):
        ref = sampler.ref(cfg.seed + VALIDATION_SEED, k)
        samples = renderer.render(ref, span, 1)
        model.reset_memory()
        sequence_plans = []
        for sample in samples:
            outputs = model(sample.inputs, with_depth=True, with_motion=with_motion)
            loss_sum += float(
                compute_losses(outputs, sample.inputs.command, sample.targets, model_cfg)["total"]
            )
            loss_count += 1
            labels = sample.labels
            det_pred.append(_detections(outputs))
            det_true.append(
                DetectionFrame(
                    centres=labels.boxes[:, X : Y + 1],
                    velocity=labels.boxes[:, VX : VY + 1],
                    kind=labels.kinds,
                    score=np.ones(len(labels.kinds)),
                )
            )
            map_pred.append(_map(outputs, model_cfg.map_points))
            map_true.append(
                MapFrame(
                    points=labels.map_points, kind=labels.map_classes, score=np.ones(len(labels.map_classes))
                )
            )
            if with_motion:
                plan = model.decode(outputs, sample.inputs.command)[0].waypoints
                plans.append(plan)
                truths.append(labels.ego_future)
                futures.append(sample.future)
                sequence_plans.append(plan)
                if outputs.motion.lead is not None:
                    lead = outputs.motion.lead[0].numpy()
                    lead_errors.append(lead_error(lead, sample.targets.lead[0].numpy()))
        if with_motion and span - 1 == PLAN_TICKS:
            first_plans.append(sequence_plans[0])
            last_plans.append(sequence_plans[-1])
            transforms.append(relative_pose(samples[0].pose, samples[-1].pose))
    classes = list(range(model_cfg.num_classes))
    det = detection_metrics(det_pred, det_true, classes)
    mp = map_metrics(map_pred, map_true, list(range(model_cfg.num_map_classes)))
    metrics: dict[str, float] = {
        "loss": loss_sum / max(loss_count, 1),
        "det_mAP": float(det.mAP),
        "det_mAVE": float(det.mAVE),
        "map_mAP": float(mp.mAP),
        "frames": float(loss_count),
    }
    if with_motion and plans:
        planning = plan_metrics(plans, truths, futures)
        for horizon, value in planning.l2.items():
            metrics[f"plan_L2_{horizon:g}s"] = float(value)
        for horizon, value in planning.collision.items():
            metrics[f"plan_collision_{horizon:g}s"] = float(value)
        if first_plans:
            tpc = trajectory_consistency(np.array(first_plans), np.array(last_plans), np.array(transforms), 1)
            for horizon, value in tpc.items():
                metrics[f"plan_TPC_{horizon:g}s"] = float(value)
    if lead_errors:
        gap, speed = np.array(lead_errors).T
        metrics["lead_gap_MAE"] = float(np.mean(gap))
        metrics["lead_speed_MAE"] = float(np.nanmean(speed)) if np.isfinite(speed).any() else float("nan")
    return metrics


def lead_error(lead: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """Absolute gap error (m) and, where an actor leads, speed error (m/s; NaN where none) of a lead
    prediction (2,) against anchors.lead_label (3,)."""
    speed = abs(float(lead[1] - gt[1])) if gt[2] > 0 else float("nan")
    return abs(float(lead[0] - gt[0])), speed
