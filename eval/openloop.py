"""Open-loop metrics for validating a trained SpaRC-AD / SparseDrive model on logged frames.

Pure numpy, so they run anywhere the logs are; every function takes arrays in the BEV ego frame (x forward,
y left, metres, yaw counter-clockwise from +x) and returns plain floats. What each metric follows:

Detection (`detection_metrics`): nuScenes, `nuscenes/eval/detection/algo.py` (nutonomy/nuscenes-devkit),
centre-distance matching. Per class and distance threshold the predictions of all frames are sorted by
descending score (ties: earlier frame and index first; the devkit takes the later) and each takes the nearest
not yet taken ground truth of its class in its frame if that is closer than the threshold (strict `<`, as
`accumulate`), else it is a false positive. The PR curve is resampled at 101 recalls with `np.interp(...,
right=0)` after the devkit's corner cases (no predictions: one point (0.01, 0); a first recall above 0: a
point (0, first precision) prepended), and `calc_ap` keeps the points above recall 0.10 (from index
`round(100 * min_recall) + 1`, 90 points: the devkit's "+1 to exclude the min recall bin"; an older
version kept that bin) and returns mean(max(p - 0.1, 0)) / 0.9.
Class AP is the mean over thresholds; mAP the mean over the classes with at least one ground truth (classes
without one get NaN, as from the devkit's `accumulate`, and are skipped). AVE is simplified: the nan-mean
velocity L2 error of the true positives matched at `tp_threshold` (the devkit averages the cumulative mean of
the errors over the recall range from 10% to the highest recall reached, and scores a class without matches
1.0); mAVE is the mean over classes with at least one true positive, NaN when none has one. nuScenes' class
ranges and lidar-point filters are not applied: filter before calling.

Map (`map_metrics`): MapTR (hustvl/MapTR, `tpfp_chamfer` / `custom_polyline_score`). The Chamfer distance of
two polylines is the mean of the two directed mean nearest-point distances between their points (the points
are used as given: MapTR first resamples every line to a fixed number of points, do that before calling).
Matching is the detection matcher above with Chamfer distance (a match needs distance < threshold); MapTR
instead gives each prediction only its nearest ground truth and makes it a false positive if that one is
taken, which differs only where two ground truths of a class lie within a threshold of one prediction. AP is
MapTR's (mmdet `average_precision`, mode 'area', VOC 2010+): the area under the precision envelope (the
running maximum from the right) over the raw recalls, with no 101-point resampling and no 0.1 clipping.

Planning (`planning_metrics`): VAD (hustvl/VAD, `VAD.compute_planner_metric_stp3` and
`planner/metric_stp3.py`; SparseDrive and MomAD reuse the same averaging). L2 at horizon h: for each sample
the mean L2 over its valid steps up to h, then the mean over the samples with a valid step (VAD drops any
sample whose future is incomplete, which mask=all-True reproduces). Collision at h, in percent: the ego box
(`ego_size` = length, width) is placed at each plan point with its centre `ego_centre_offset` metres ahead
along its heading (plans are rear-axle points; VAD and UniAD use 4.084 x 1.85 m and 0.5 m), and a step
collides when the box overlaps any valid agent box at that step (a separating-axis test, touching counts as
overlap, like shapely's `intersects` in SparseDrive); averaged over samples and steps like L2. As in VAD's
`obj_box_col`, a step where the ground-truth trajectory's box collides too is counted as no collision
(`exclude_truth_collisions`; such steps stay in the denominator). Heading is not VAD's: VAD keeps the ego box
axis-aligned and SparseDrive uses central differences (pi/2 in its lateral-x frame when the plan moves
under 0.5 m); here it is the direction of the step from the previous plan point (from the origin for the
first), the previous heading kept when the step is shorter than 0.1 m, heading 0 before any such step. The
"avg" values are the means over the horizons (VAD: 1, 2, 3 s).

Consistency (`trajectory_consistency`): MomAD's TPC ("Don't Shake the Wheel", CVPR 2025). The code the
MomAD README names as TPC (`planning_eval_roboAD*.py`, `compute_Consist`) takes the per-step L2 between the
current plan and the previous frame's plan as they stand, with no ego-motion transform and no time shift,
averaged over steps up to the horizon like L2. That compares points of different times in different frames;
this module first moves the previous plan into the current ego frame (`prev2cur`) and shifts it by the frame
interval, comparing previous steps k..T-1 with current steps 0..T-1-k (k = `step_offset`). With k = 0 and
identity transforms it is exactly MomAD's released computation.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

NUSCENES_MIN_RECALL = 0.1
NUSCENES_MIN_PRECISION = 0.1
HEADING_MIN_STEP = 0.1  # m: shorter plan steps keep the previous heading


# ---------------------------------------------------------------------------------------------------------
# Inputs and results
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectionFrame:
    """The boxes of one frame (predicted or ground truth), BEV ego frame.

    centres: (N, 2) xy metres; velocity: (N, 2) m/s (NaN where unknown: left out of AVE); kind: (N,) int
    class; score: (N,) confidence, required for predictions, ignored (may be None) for ground truth.
    """

    centres: np.ndarray
    velocity: np.ndarray
    kind: np.ndarray
    score: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.kind)
        if np.shape(self.centres) != (n, 2) or np.shape(self.velocity) != (n, 2):
            raise ValueError(f"DetectionFrame: centres and velocity must be ({n}, 2)")
        if self.score is not None and np.shape(self.score) != (n,):
            raise ValueError(f"DetectionFrame: score must be ({n},)")


@dataclass(frozen=True)
class DetectionMetrics:
    """nuScenes-style detection result.

    per_class_ap / per_class_ave: class -> value, NaN where the class has no ground truth (AP) or no true
    positive at tp_threshold (AVE); num_truths: class -> ground-truth count.
    """

    mAP: float
    mAVE: float
    per_class_ap: dict[int, float]
    per_class_ave: dict[int, float]
    num_truths: dict[int, int]


@dataclass(frozen=True)
class MapFrame:
    """The map polylines of one frame, BEV ego frame.

    points: (L, P, 2) metres, P points per line; kind: (L,) int class; score: (L,) confidence, required
    for predictions, ignored (may be None) for ground truth.
    """

    points: np.ndarray
    kind: np.ndarray
    score: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.kind)
        shape = np.shape(self.points)
        if len(shape) != 3 or shape[0] != n or shape[2] != 2:
            raise ValueError(f"MapFrame: points must be ({n}, P, 2), got {shape}")
        if self.score is not None and np.shape(self.score) != (n,):
            raise ValueError(f"MapFrame: score must be ({n},)")


@dataclass(frozen=True)
class MapMetrics:
    """MapTR-style map result. per_class_ap: class -> AP (mean over thresholds), NaN without ground truth;
    num_truths: class -> ground-truth line count."""

    mAP: float
    per_class_ap: dict[int, float]
    num_truths: dict[int, int]


@dataclass(frozen=True)
class PlanningMetrics:
    """VAD-style open-loop planning result. l2: horizon (s) -> metres; collision: horizon (s) -> percent;
    l2_avg / collision_avg: means over the horizons; num_samples: samples with at least one valid step."""

    l2: dict[float, float]
    collision: dict[float, float]
    l2_avg: float
    collision_avg: float
    num_samples: int


# ---------------------------------------------------------------------------------------------------------
# Matching and average precision
# ---------------------------------------------------------------------------------------------------------


def greedy_match(
    distances: Sequence[np.ndarray], scores: Sequence[np.ndarray], threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """nuScenes `accumulate` matching over frames.

    distances[f]: (n_pred_f, n_truth_f) for frame f; scores[f]: (n_pred_f,). All predictions are visited in
    descending score (ties: earlier frame / index first); each takes the nearest untaken truth of its frame
    when that is closer than `threshold`. Returns, in visiting order, (is_tp (M,) bool, frame (M,),
    pred index (M,), matched truth index (M,), -1 for false positives).
    """
    sizes = [len(s) for s in scores]
    if not sum(sizes):
        empty = np.zeros(0, dtype=np.int64)
        return np.zeros(0, dtype=bool), empty, empty, empty
    frame = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    index = np.arange(len(frame), dtype=np.int64) - np.repeat(np.cumsum([0, *sizes[:-1]]), sizes).astype(
        np.int64
    )
    all_scores = np.concatenate([np.asarray(s, float).reshape(-1) for s in scores])
    order = np.argsort(-all_scores, kind="stable")
    taken = [np.zeros(np.shape(d)[1], dtype=bool) for d in distances]
    is_tp = np.zeros(len(order), dtype=bool)
    truth = np.full(len(order), -1, dtype=np.int64)
    for k, i in enumerate(order):
        f, p = frame[i], index[i]
        if not len(taken[f]):
            continue
        row = np.where(taken[f], np.inf, distances[f][p])
        j = int(np.argmin(row))
        if row[j] < threshold:
            taken[f][j] = True
            is_tp[k] = True
            truth[k] = j
    return is_tp, frame[order], index[order], truth


def average_precision_nuscenes(
    is_tp: np.ndarray,
    num_truths: int,
    min_recall: float = NUSCENES_MIN_RECALL,
    min_precision: float = NUSCENES_MIN_PRECISION,
) -> float:
    """nuScenes `accumulate` + `calc_ap` from the TP flags in descending-score order; NaN without truths."""
    if num_truths == 0:
        return float("nan")
    is_tp = np.asarray(is_tp, dtype=bool)
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    if len(tp) == 0:
        rec, prec = np.array([0.01]), np.array([0.0])
    else:
        prec = tp / (tp + fp)
        rec = tp / float(num_truths)
    if rec[0] != 0:
        rec = np.append(0.0, rec)
        prec = np.append(prec[0], prec)
    prec = np.interp(np.linspace(0.0, 1.0, 101), rec, prec, right=0)
    prec = prec[round(100 * min_recall) + 1 :] - min_precision
    return float(np.mean(np.maximum(prec, 0.0))) / (1.0 - min_precision)


def average_precision_area(is_tp: np.ndarray, num_truths: int) -> float:
    """VOC/MapTR AP (mmdet `average_precision`, mode 'area') from the TP flags in descending-score order:
    the area under the precision envelope over the raw recalls. NaN without truths, 0 without predictions."""
    if num_truths == 0:
        return float("nan")
    is_tp = np.asarray(is_tp, dtype=bool)
    if len(is_tp) == 0:
        return 0.0
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    rec = np.concatenate([[0.0], tp / num_truths, [1.0]])
    prec = np.concatenate([[0.0], tp / np.maximum(tp + fp, np.finfo(float).eps), [0.0]])
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    step = np.flatnonzero(rec[1:] != rec[:-1])
    return float(np.sum((rec[step + 1] - rec[step]) * prec[step + 1]))


def _mean_or_nan(values: Sequence[float]) -> float:
    finite = [v for v in values if not np.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _check_frames(
    predictions: Sequence[DetectionFrame | MapFrame], truths: Sequence[DetectionFrame | MapFrame]
) -> None:
    if len(predictions) != len(truths):
        raise ValueError(f"{len(predictions)} prediction frames but {len(truths)} ground-truth frames")
    for frame in predictions:
        if frame.score is None:
            raise ValueError("predicted frames need scores")


# ---------------------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------------------


def _class_selection(
    predictions: Sequence[DetectionFrame] | Sequence[MapFrame],
    truths: Sequence[DetectionFrame] | Sequence[MapFrame],
    cls: int,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], int]:
    """Per frame, which predictions and truths are of class `cls`, the predictions' scores, and the
    number of truths of that class."""
    pred_sel = [np.asarray(p.kind) == cls for p in predictions]
    truth_sel = [np.asarray(t.kind) == cls for t in truths]
    scores = [np.asarray(p.score, float)[s] for p, s in zip(predictions, pred_sel, strict=True)]
    return pred_sel, truth_sel, scores, int(sum(s.sum() for s in truth_sel))


def detection_metrics(
    predictions: Sequence[DetectionFrame],
    truths: Sequence[DetectionFrame],
    classes: Sequence[int],
    thresholds: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
    tp_threshold: float = 2.0,
) -> DetectionMetrics:
    """nuScenes mAP (centre distance, metres) and a simplified mAVE (module docstring) over paired frames."""
    _check_frames(predictions, truths)
    per_class_ap: dict[int, float] = {}
    per_class_ave: dict[int, float] = {}
    num_truths: dict[int, int] = {}
    for cls in classes:
        pred_sel, truth_sel, scores, npos = _class_selection(predictions, truths, cls)
        num_truths[cls] = npos
        if npos == 0:
            logger.debug("class %d has no ground truth: left out of mAP and mAVE", cls)
            per_class_ap[cls] = per_class_ave[cls] = float("nan")
            continue
        pred_xy = [np.asarray(p.centres, float)[s] for p, s in zip(predictions, pred_sel, strict=True)]
        truth_xy = [np.asarray(t.centres, float)[s] for t, s in zip(truths, truth_sel, strict=True)]
        distances = [
            np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
            for a, b in zip(pred_xy, truth_xy, strict=True)
        ]
        aps = [average_precision_nuscenes(greedy_match(distances, scores, th)[0], npos) for th in thresholds]
        per_class_ap[cls] = float(np.mean(aps))
        is_tp, frame, pred, truth = greedy_match(distances, scores, tp_threshold)
        errors = []
        for f, p, t in zip(frame[is_tp], pred[is_tp], truth[is_tp], strict=True):
            v_pred = np.asarray(predictions[f].velocity, float)[pred_sel[f]][p]
            v_true = np.asarray(truths[f].velocity, float)[truth_sel[f]][t]
            errors.append(float(np.linalg.norm(v_pred - v_true)))
        per_class_ave[cls] = _mean_or_nan(errors)
    return DetectionMetrics(
        mAP=_mean_or_nan(list(per_class_ap.values())),
        mAVE=_mean_or_nan(list(per_class_ave.values())),
        per_class_ap=per_class_ap,
        per_class_ave=per_class_ave,
        num_truths=num_truths,
    )


# ---------------------------------------------------------------------------------------------------------
# Map
# ---------------------------------------------------------------------------------------------------------


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """MapTR's symmetric Chamfer distance: a (..., Na, P, 2), b (..., Nb, Q, 2) -> (..., Na, Nb), the mean of
    the two directed mean nearest-point distances. For single lines pass (1, P, 2) and (1, Q, 2)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    d = np.linalg.norm(a[..., :, None, :, None, :] - b[..., None, :, None, :, :], axis=-1)  # (Na, Nb, P, Q)
    return (d.min(axis=-1).mean(axis=-1) + d.min(axis=-2).mean(axis=-1)) / 2.0


def map_metrics(
    predictions: Sequence[MapFrame],
    truths: Sequence[MapFrame],
    classes: Sequence[int],
    thresholds: Sequence[float] = (0.5, 1.0, 1.5),
) -> MapMetrics:
    """MapTR-style map mAP (Chamfer distance, metres; area AP, module docstring) over paired frames."""
    _check_frames(predictions, truths)
    per_class_ap: dict[int, float] = {}
    num_truths: dict[int, int] = {}
    for cls in classes:
        pred_sel, truth_sel, scores, npos = _class_selection(predictions, truths, cls)
        num_truths[cls] = npos
        if npos == 0:
            logger.debug("map class %d has no ground truth: left out of mAP", cls)
            per_class_ap[cls] = float("nan")
            continue
        distances = []
        for p, t, ps, ts in zip(predictions, truths, pred_sel, truth_sel, strict=True):
            pp, tt = np.asarray(p.points, float)[ps], np.asarray(t.points, float)[ts]
            distances.append(
                chamfer_distance(pp, tt) if len(pp) and len(tt) else np.zeros((len(pp), len(tt)))
            )
        aps = [average_precision_area(greedy_match(distances, scores, th)[0], npos) for th in thresholds]
        per_class_ap[cls] = float(np.mean(aps))
    return MapMetrics(
        mAP=_mean_or_nan(list(per_class_ap.values())), per_class_ap=per_class_ap, num_truths=num_truths
    )


# ---------------------------------------------------------------------------------------------------------
# Planning
# ---------------------------------------------------------------------------------------------------------


def _horizon_steps(horizons: Sequence[float], dt: float, num_steps: int) -> list[int]:
    steps = []
    for h in horizons:
        n = int(round(h / dt))
        if n < 1 or n > num_steps or abs(n * dt - h) > 1e-6:
            raise ValueError(f"horizon {h} s is not a whole number of {dt} s steps within {num_steps} steps")
        steps.append(n)
    return steps


def _horizon_means(values: np.ndarray, valid: np.ndarray, steps: Sequence[int]) -> tuple[list[float], int]:
    """values/valid (S, T): per horizon, the mean over samples of each sample's mean over its valid steps up
    to the horizon (samples without one left out); also the number of samples with any valid step."""
    out = []
    for n in steps:
        count = valid[:, :n].sum(axis=1)
        total = np.where(valid[:, :n], values[:, :n], 0.0).sum(axis=1)
        keep = count > 0
        out.append(float(np.mean(total[keep] / count[keep])) if keep.any() else float("nan"))
    return out, int(valid.any(axis=1).sum())


def plan_headings(plans: np.ndarray, min_step: float = HEADING_MIN_STEP) -> np.ndarray:
    """plans (..., T, 2) -> headings (..., T): the direction of each step from the previous point (the origin
    before the first), the previous heading kept for steps shorter than `min_step`, 0 before any longer."""
    plans = np.asarray(plans, float)
    prev = np.concatenate([np.zeros_like(plans[..., :1, :]), plans[..., :-1, :]], axis=-2)
    step = plans - prev
    moving = np.linalg.norm(step, axis=-1) >= min_step
    heading = np.arctan2(step[..., 1], step[..., 0])
    last = np.maximum.accumulate(np.where(moving, np.arange(plans.shape[-2]), -1), axis=-1)
    return np.where(last >= 0, np.take_along_axis(heading, np.maximum(last, 0), axis=-1), 0.0)


def _box_axes(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)], axis=-2)  # (..., 2, 2)


def oriented_boxes_overlap(
    centre_a: np.ndarray,
    yaw_a: np.ndarray,
    size_a: np.ndarray,
    centre_b: np.ndarray,
    yaw_b: np.ndarray,
    size_b: np.ndarray,
) -> np.ndarray:
    """Separating-axis test of 2-D oriented boxes, broadcast over leading dims: centres (..., 2), yaws (...),
    sizes (..., 2) as (length along the heading, width) -> (...) bool, True where they overlap or touch."""
    ca, cb = np.asarray(centre_a, float), np.asarray(centre_b, float)
    ya, yb = np.asarray(yaw_a, float), np.asarray(yaw_b, float)
    sa, sb = np.asarray(size_a, float), np.asarray(size_b, float)
    shape = np.broadcast_shapes(
        ca.shape[:-1], ya.shape, sa.shape[:-1], cb.shape[:-1], yb.shape, sb.shape[:-1]
    )
    axes_a = np.broadcast_to(_box_axes(ya), (*shape, 2, 2))
    axes_b = np.broadcast_to(_box_axes(yb), (*shape, 2, 2))
    axes = np.concatenate([axes_a, axes_b], axis=-2)  # (..., 4, 2): the candidate separating axes

    def radius(box_axes: np.ndarray, size: np.ndarray) -> np.ndarray:
        dots = np.abs(np.einsum("...mj,...kj->...mk", axes, box_axes))  # (..., 4 axes, 2 box axes)
        return np.sum(dots * np.broadcast_to(size / 2.0, (*shape, 2))[..., None, :], axis=-1)

    gap = np.abs(np.einsum("...mj,...j->...m", axes, np.broadcast_to(cb - ca, (*shape, 2))))
    return ~np.any(gap > radius(axes_a, sa) + radius(axes_b, sb), axis=-1)


def _ego_collisions(
    path: np.ndarray,
    centres: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    valid: np.ndarray,
    ego_size: np.ndarray,
    ego_centre_offset: float,
) -> np.ndarray:
    """path (T, 2) rear-axle points; agents' centres (N, T, 2), yaw (N, T), size (N, 2), valid (N, T).

    Returns (T,) bool: the ego box at the step overlaps a valid agent box.
    """
    if len(centres) == 0:
        return np.zeros(len(path), dtype=bool)
    heading = plan_headings(path)
    ego_centre = path + ego_centre_offset * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    hit = oriented_boxes_overlap(ego_centre[None], heading[None], ego_size, centres, yaw, size[:, None, :])
    return np.any(hit & valid, axis=0)


def planning_metrics(
    plans: np.ndarray,
    truths: np.ndarray,
    mask: np.ndarray,
    agent_centres: Sequence[np.ndarray],
    agent_yaw: Sequence[np.ndarray],
    agent_size: Sequence[np.ndarray],
    agent_mask: Sequence[np.ndarray],
    ego_size: tuple[float, float],
    ego_centre_offset: float,
    dt: float = 0.5,
    horizons: Sequence[float] = (1.0, 2.0, 3.0),
    *,
    exclude_truth_collisions: bool = True,
) -> PlanningMetrics:
    """VAD open-loop L2 (m) and collision rate (%) per horizon (module docstring).

    plans, truths (S, T, 2) rear-axle points, step t at (t + 1) * dt s; mask (S, T) valid truth steps; per
    sample s the agents' box centres (N_s, T, 2), yaw (N_s, T), size (N_s, 2) length/width and validity
    (N_s, T); ego_size (length, width) m; the ego box centre lies ego_centre_offset m ahead of the plan point.
    """
    plans = np.asarray(plans, float)
    truths = np.asarray(truths, float)
    mask = np.asarray(mask, dtype=bool)
    if plans.shape != truths.shape or plans.shape[:2] != mask.shape or plans.shape[-1:] != (2,):
        raise ValueError(f"plans {plans.shape}, truths {truths.shape} and mask {mask.shape} disagree")
    num_samples, num_steps = mask.shape
    if not len(agent_centres) == len(agent_yaw) == len(agent_size) == len(agent_mask) == num_samples:
        raise ValueError("agent lists need one entry per sample")
    steps = _horizon_steps(horizons, dt, num_steps)
    ego = np.asarray(ego_size, float)

    collide = np.zeros((num_samples, num_steps), dtype=bool)
    for s in range(num_samples):
        centres = np.asarray(agent_centres[s], float).reshape(-1, num_steps, 2)
        yaw = np.asarray(agent_yaw[s], float).reshape(-1, num_steps)
        size = np.asarray(agent_size[s], float).reshape(-1, 2)
        valid = np.asarray(agent_mask[s], dtype=bool).reshape(-1, num_steps)
        collide[s] = _ego_collisions(plans[s], centres, yaw, size, valid, ego, ego_centre_offset)
        if exclude_truth_collisions and collide[s].any():
            collide[s] &= ~_ego_collisions(truths[s], centres, yaw, size, valid, ego, ego_centre_offset)

    l2, counted = _horizon_means(np.linalg.norm(plans - truths, axis=-1), mask, steps)
    collision, _ = _horizon_means(collide.astype(float) * 100.0, mask, steps)
    return PlanningMetrics(
        l2=dict(zip((float(h) for h in horizons), l2, strict=True)),
        collision=dict(zip((float(h) for h in horizons), collision, strict=True)),
        l2_avg=_mean_or_nan(l2),
        collision_avg=_mean_or_nan(collision),
        num_samples=counted,
    )


# ---------------------------------------------------------------------------------------------------------
# Consistency
# ---------------------------------------------------------------------------------------------------------


def ego_motion_transform(dx: np.ndarray, dy: np.ndarray, dyaw: np.ndarray) -> np.ndarray:
    """The previous -> current ego-frame transform (..., 3, 3) when the ego moved by (dx, dy) and turned by
    dyaw, all measured in the previous ego frame (the inverse of the current pose in the previous frame)."""
    dx, dy, dyaw = np.broadcast_arrays(*(np.asarray(v, float) for v in (dx, dy, dyaw)))
    c, s = np.cos(dyaw), np.sin(dyaw)
    out = np.zeros((*dx.shape, 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, s, -s, c
    out[..., 0, 2] = -(c * dx + s * dy)
    out[..., 1, 2] = s * dx - c * dy
    out[..., 2, 2] = 1.0
    return out


def _planar(transform: np.ndarray) -> np.ndarray:
    """(S, 3, 3) as given, or the x/y/yaw part of (S, 4, 4) transforms (the repo's prev2cur)."""
    transform = np.asarray(transform, float)
    if transform.shape[-2:] == (4, 4):
        return transform[..., [0, 1, 3], :][..., :, [0, 1, 3]]
    if transform.shape[-2:] != (3, 3):
        raise ValueError(f"prev2cur must be (S, 3, 3) or (S, 4, 4), got {transform.shape}")
    return transform


def trajectory_consistency(
    prev_plans: np.ndarray,
    cur_plans: np.ndarray,
    prev2cur: np.ndarray,
    step_offset: int = 1,
    dt: float = 0.5,
    horizons: Sequence[float] = (1.0, 2.0, 3.0),
) -> dict[float, float]:
    """TPC (m) per horizon: the L2 between the current plan and the previous frame's plan moved into the
    current ego frame, over the steps both cover (module docstring).

    prev_plans, cur_plans (S, T, 2); prev2cur (S, 3, 3) homogeneous 2-D (or (S, 4, 4)) previous -> current
    ego frame; step_offset k: frames are k plan steps apart. Horizons count in the current plan's time:
    TPC at h is, per sample, the mean L2 over current steps i (time (i + 1) * dt) with i < T - k and
    (i + 1) * dt <= h, then the mean over samples; a horizon past T - k steps uses all T - k overlapping
    steps, and NaN where nothing overlaps (k >= T) or S = 0.
    """
    prev_plans = np.asarray(prev_plans, float)
    cur_plans = np.asarray(cur_plans, float)
    if prev_plans.shape != cur_plans.shape or prev_plans.shape[-1:] != (2,) or prev_plans.ndim != 3:
        raise ValueError(f"prev_plans {prev_plans.shape} and cur_plans {cur_plans.shape} must be (S, T, 2)")
    if step_offset < 0:
        raise ValueError("step_offset must be >= 0")
    num_samples, num_steps, _ = cur_plans.shape
    transform = _planar(prev2cur)
    if transform.shape[0] != num_samples:
        raise ValueError(f"prev2cur has {transform.shape[0]} transforms for {num_samples} samples")
    steps = _horizon_steps(horizons, dt, num_steps)
    overlap = num_steps - step_offset
    if overlap <= 0 or num_samples == 0:
        return {float(h): float("nan") for h in horizons}
    moved = np.einsum("sij,stj->sti", transform[:, :2, :2], prev_plans) + transform[:, None, :2, 2]
    error = np.linalg.norm(moved[:, step_offset:] - cur_plans[:, :overlap], axis=-1)  # (S, overlap)
    return {float(h): float(error[:, : min(n, overlap)].mean()) for h, n in zip(horizons, steps, strict=True)}
