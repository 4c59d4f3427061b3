"""Open-loop metrics: hand-computed detection/map AP, L2, collision and TPC values, and their invariances."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from eval.openloop import (
    DetectionFrame,
    MapFrame,
    average_precision_area,
    average_precision_nuscenes,
    chamfer_distance,
    detection_metrics,
    ego_motion_transform,
    greedy_match,
    map_metrics,
    oriented_boxes_overlap,
    plan_headings,
    planning_metrics,
    trajectory_consistency,
)

# --------------------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------------------


def det(
    centres: list, kinds: list, scores: list | None = None, velocity: list | None = None
) -> DetectionFrame:
    n = len(kinds)
    return DetectionFrame(
        centres=np.asarray(centres, float).reshape(n, 2),
        velocity=np.zeros((n, 2)) if velocity is None else np.asarray(velocity, float).reshape(n, 2),
        kind=np.asarray(kinds, int),
        score=None if scores is None else np.asarray(scores, float),
    )


def test_perfect_predictions_give_map_one_and_no_velocity_error():
    truths = [det([[10, 0], [0, 5]], [0, 1]), det([[-3, 4]], [0])]
    preds = [det([[10, 0], [0, 5]], [0, 1], [0.9, 0.8]), det([[-3, 4]], [0], [0.7])]
    m = detection_metrics(preds, truths, classes=[0, 1])
    assert m.mAP == pytest.approx(1.0)
    assert m.per_class_ap == {0: pytest.approx(1.0), 1: pytest.approx(1.0)}
    assert m.mAVE == pytest.approx(0.0)
    assert m.num_truths == {0: 2, 1: 1}


def test_prediction_one_and_a_half_metres_off_matches_only_at_two_and_four_metres():
    truths = [det([[10, 0]], [0])]
    preds = [det([[10, 1.5]], [0], [0.9])]
    # One prediction, one truth: at 0.5 and 1 m it is a false positive (PR curve (0, 0): AP 0); at 2 and 4 m a
    # true positive (PR (1, 1), the devkit prepends (0, 1): precision 1 at every recall, AP (0.9 / 0.9) = 1).
    flags = [greedy_match([np.array([[1.5]])], [np.array([0.9])], th)[0].tolist() for th in (0.5, 1, 2, 4)]
    assert flags == [[False], [False], [True], [True]]
    m = detection_metrics(preds, truths, classes=[0])
    assert m.per_class_ap[0] == pytest.approx((0 + 0 + 1 + 1) / 4)
    assert m.mAP == pytest.approx(0.5)


def test_duplicate_prediction_is_a_false_positive():
    truths = [det([[0, 0], [20, 0], [40, 0]], [0, 0, 0])]
    # 0.9 on A, 0.8 a duplicate of A (A is taken, B and C are > 4 m away), 0.7 on B, nothing on C.
    preds = [det([[0, 0], [0.1, 0], [20, 0]], [0, 0, 0], [0.9, 0.8, 0.7])]
    # TP, FP, TP: recall (1/3, 1/3, 2/3), precision (1, 1/2, 2/3), (0, 1) prepended. At recall r = k/100,
    # from k = 11 (the devkit drops the 0.10 bin): k = 11..33 -> 1; k = 34..66 -> linear from (1/3, 1/2)
    # to (2/3, 2/3), i.e. 1/2 + (r - 1/3) / 2; k >= 67 -> 0 (np.interp's right=0).
    # sum(max(p - 0.1, 0)) = 23 * 0.9 + (33 * 0.4 + (16.5 - 11) / 2) = 36.65 over 90 points, / 0.9.
    expected = 36.65 / 90 / 0.9
    assert average_precision_nuscenes(np.array([True, False, True]), 3) == pytest.approx(expected)
    m = detection_metrics(preds, truths, classes=[0])
    assert m.per_class_ap[0] == pytest.approx(expected)


def test_class_mismatch_never_matches():
    truths = [det([[5, 5]], [0])]
    preds = [det([[5, 5]], [1], [0.99])]
    m = detection_metrics(preds, truths, classes=[0, 1])
    assert m.per_class_ap[0] == pytest.approx(0.0)
    assert math.isnan(m.per_class_ap[1])  # no ground truth of class 1: skipped, not zero
    assert m.mAP == pytest.approx(0.0)
    assert math.isnan(m.mAVE)


def test_velocity_error_hand_computed():
    truths = [
        det([[0, 0], [10, 0]], [0, 1], velocity=[[1, 0], [0, 0]]),
        det([[0, 10], [30, 30]], [1, 2], velocity=[[0, 0], [0, 0]]),
    ]
    preds = [
        det([[0.5, 0], [10, 0]], [0, 1], [0.9, 0.8], velocity=[[1, 2], [3, 4]]),
        det([[0, 11], [30, 35]], [1, 2], [0.7, 0.6], velocity=[[0, 1], [9, 9]]),
    ]
    m = detection_metrics(preds, truths, classes=[0, 1, 2])
    assert m.per_class_ave[0] == pytest.approx(2.0)  # |(1, 2) - (1, 0)|
    assert m.per_class_ave[1] == pytest.approx((5.0 + 1.0) / 2)  # |(3, 4)| and |(0, 1)|
    assert math.isnan(m.per_class_ave[2])  # 5 m off: no TP at 2 m, left out of mAVE
    assert m.mAVE == pytest.approx((2.0 + 3.0) / 2)
    assert m.per_class_ap[2] == pytest.approx(0.0)


def test_unknown_truth_velocity_is_left_out_of_ave():
    truths = [det([[0, 0], [9, 0]], [0, 0], velocity=[[np.nan, np.nan], [0, 0]])]
    preds = [det([[0, 0], [9, 0]], [0, 0], [0.9, 0.8], velocity=[[5, 5], [0, 2]])]
    assert detection_metrics(preds, truths, classes=[0]).mAVE == pytest.approx(2.0)


def test_detection_empty_inputs():
    empty = det(np.zeros((0, 2)), [], [])
    m = detection_metrics([], [], classes=[0, 1])
    assert math.isnan(m.mAP) and math.isnan(m.mAVE) and m.num_truths == {0: 0, 1: 0}
    m = detection_metrics([empty], [det([[1, 1]], [0])], classes=[0])
    assert m.per_class_ap[0] == pytest.approx(0.0) and m.mAP == pytest.approx(0.0) and math.isnan(m.mAVE)
    m = detection_metrics([det([[1, 1]], [0], [0.5])], [det(np.zeros((0, 2)), [])], classes=[0])
    assert math.isnan(m.mAP)
    is_tp, frame, pred, truth = greedy_match([], [], 1.0)
    assert len(is_tp) == len(frame) == len(pred) == len(truth) == 0


def test_predictions_need_scores_and_matching_frame_counts():
    with pytest.raises(ValueError):
        detection_metrics([det([[0, 0]], [0])], [det([[0, 0]], [0])], classes=[0])
    with pytest.raises(ValueError):
        detection_metrics([], [det([[0, 0]], [0])], classes=[0])


def test_matching_spans_frames_in_global_score_order():
    # The frame-1 prediction has the highest score, so it comes first in the PR curve: TP, FP, TP.
    truths = [det([[0, 0], [50, 0]], [0, 0]), det([[0, 0]], [0])]
    preds = [det([[0, 0], [90, 0]], [0, 0], [0.5, 0.8]), det([[0, 0]], [0], [0.9])]
    expected = 36.65 / 90 / 0.9  # as in the duplicate test: TP, FP, TP of three truths
    assert detection_metrics(preds, truths, classes=[0]).mAP == pytest.approx(expected)


# --------------------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------------------

LINE = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])


def test_chamfer_distance_of_a_shifted_polyline():
    shifted = LINE + [0.9, 0.4]
    # Each direction: two points 0.1 along and 0.4 across (hypot 0.1, 0.4), one 0.9 along (hypot 0.9, 0.4).
    expected = (2 * math.hypot(0.1, 0.4) + math.hypot(0.9, 0.4)) / 3
    assert chamfer_distance(shifted[None], LINE[None])[0, 0] == pytest.approx(expected)
    assert expected == pytest.approx(0.60317, abs=1e-5)
    assert chamfer_distance(LINE[None], shifted[None])[0, 0] == pytest.approx(expected)


def test_map_ap_with_a_shifted_polyline():
    truths = [MapFrame(points=LINE[None], kind=np.array([0]))]
    preds = [MapFrame(points=(LINE + [0.9, 0.4])[None], kind=np.array([0]), score=np.array([0.8]))]
    m = map_metrics(preds, truths, classes=[0, 1])
    # Chamfer 0.603: a false positive at 0.5 m (AP 0), a true positive at 1.0 and 1.5 m (AP 1).
    assert m.per_class_ap[0] == pytest.approx(2 / 3)
    assert math.isnan(m.per_class_ap[1])
    assert m.mAP == pytest.approx(2 / 3)
    assert m.num_truths == {0: 1, 1: 0}


def test_map_area_ap_hand_computed():
    # TP, FP, TP of two truths: recall (.5, .5, 1), precision (1, .5, 2/3); envelope 1 up to recall .5 and
    # 2/3 up to 1: area .5 * 1 + .5 * 2/3. No 0.1 clipping, unlike nuScenes.
    assert average_precision_area(np.array([True, False, True]), 2) == pytest.approx(0.5 + 1 / 3)
    truths = [MapFrame(points=np.stack([LINE, LINE + [0, 20]]), kind=np.array([0, 0]))]
    preds = [
        MapFrame(
            points=np.stack([LINE, LINE + [0, 10], LINE + [0, 20]]),
            kind=np.array([0, 0, 0]),
            score=np.array([0.9, 0.8, 0.7]),
        )
    ]
    assert map_metrics(preds, truths, classes=[0]).mAP == pytest.approx(5 / 6)
    assert average_precision_area(np.zeros(0, dtype=bool), 2) == 0.0
    assert math.isnan(average_precision_area(np.zeros(0, dtype=bool), 0))


def test_map_empty_frames():
    none = MapFrame(points=np.zeros((0, 3, 2)), kind=np.zeros(0, int), score=np.zeros(0))
    truths = [MapFrame(points=LINE[None], kind=np.array([2]))]
    assert map_metrics([none], truths, classes=[2]).mAP == pytest.approx(0.0)
    assert math.isnan(map_metrics([none], [none], classes=[2]).mAP)


# --------------------------------------------------------------------------------------------------------
# Planning
# --------------------------------------------------------------------------------------------------------

T = 6


def no_agents(samples: int) -> dict:
    return {
        "agent_centres": [np.zeros((0, T, 2))] * samples,
        "agent_yaw": [np.zeros((0, T))] * samples,
        "agent_size": [np.zeros((0, 2))] * samples,
        "agent_mask": [np.zeros((0, T), bool)] * samples,
    }


EGO = {"ego_size": (4.0, 2.0), "ego_centre_offset": 1.0}


def test_l2_hand_computed_with_mask():
    truths = np.zeros((2, T, 2))
    plans = truths.copy()
    plans[0, :, 1] = [1, 1, 2, 2, 3, 3]
    plans[1, :, 1] = 2.0
    mask = np.ones((2, T), bool)
    mask[1] = [True, False, True, True, False, False]
    m = planning_metrics(plans, truths, mask, **no_agents(2), **EGO)
    # 1 s: (mean(1, 1) + 2) / 2; 2 s: (mean(1, 1, 2, 2) + mean(2, 2, 2)) / 2; 3 s: (2 + 2) / 2.
    assert m.l2 == {1.0: pytest.approx(1.5), 2.0: pytest.approx(1.75), 3.0: pytest.approx(2.0)}
    assert m.l2_avg == pytest.approx((1.5 + 1.75 + 2.0) / 3)
    assert m.collision == {1.0: 0.0, 2.0: 0.0, 3.0: 0.0}
    assert m.num_samples == 2


def test_l2_sample_without_valid_steps_is_left_out():
    truths = np.zeros((2, T, 2))
    plans = np.ones((2, T, 2))
    plans[1] = 100.0
    mask = np.ones((2, T), bool)
    mask[1, :2] = False  # no valid step within 1 s
    m = planning_metrics(plans, truths, mask, **no_agents(2), **EGO)
    assert m.l2[1.0] == pytest.approx(math.sqrt(2))
    assert m.l2[2.0] == pytest.approx((math.sqrt(2) + 100 * math.sqrt(2)) / 2)


def straight_plan() -> np.ndarray:
    """Rear axle at x = 2, 4, ..., 12: heading 0, ego box centre 1 m ahead, x from 2t + 1 to 2t + 5."""
    return np.stack([2.0 * np.arange(1, T + 1), np.zeros(T)], axis=-1)


def agent_on_plan_at_step_two() -> dict:
    centres = np.tile([7.0, 10.0], (1, T, 1))
    centres[0, 2] = [7.0, 0.0]  # on the ego box centre at step 2 only
    return {
        "agent_centres": [centres],
        "agent_yaw": [np.zeros((1, T))],
        "agent_size": [np.array([[2.0, 1.0]])],
        "agent_mask": [np.ones((1, T), bool)],
    }


def test_collision_rate_per_horizon_hand_computed():
    plans = straight_plan()[None]
    truths = plans + [0.0, -20.0]  # the logged path stays clear of the agent
    mask = np.ones((1, T), bool)
    m = planning_metrics(plans, truths, mask, **agent_on_plan_at_step_two(), **EGO)
    # Collides at step 2 only: 1 s (steps 0, 1) 0 %; 2 s (steps 0..3) 1/4; 3 s (steps 0..5) 1/6.
    assert m.collision == {1.0: pytest.approx(0.0), 2.0: pytest.approx(25.0), 3.0: pytest.approx(100 / 6)}
    assert m.collision_avg == pytest.approx((0 + 25 + 100 / 6) / 3)

    # A second sample with no agents halves every rate.
    agents = agent_on_plan_at_step_two()
    for key, value in no_agents(1).items():
        agents[key] = agents[key] + value
    m2 = planning_metrics(
        np.concatenate([plans, plans]),
        np.concatenate([truths, truths]),
        np.ones((2, T), bool),
        **agents,
        **EGO,
    )
    assert m2.collision == {1.0: pytest.approx(0.0), 2.0: pytest.approx(12.5), 3.0: pytest.approx(100 / 12)}


def test_collision_ignores_invalid_agents_and_masked_steps():
    plans = straight_plan()[None]
    truths = plans + [0.0, -20.0]
    agents = agent_on_plan_at_step_two()
    agents["agent_mask"] = [np.array([[True, True, False, True, True, True]])]
    assert planning_metrics(plans, truths, np.ones((1, T), bool), **agents, **EGO).collision[3.0] == 0.0
    mask = np.array([[True, True, False, True, True, True]])
    m = planning_metrics(plans, truths, mask, **agent_on_plan_at_step_two(), **EGO)
    assert m.collision[3.0] == 0.0


def test_collision_where_the_logged_path_collides_too_is_not_counted():
    plans = straight_plan()[None]
    mask = np.ones((1, T), bool)
    m = planning_metrics(plans, plans.copy(), mask, **agent_on_plan_at_step_two(), **EGO)
    assert m.collision[3.0] == 0.0
    m = planning_metrics(
        plans, plans.copy(), mask, **agent_on_plan_at_step_two(), **EGO, exclude_truth_collisions=False
    )
    assert m.collision[3.0] == pytest.approx(100 / 6)


def test_ego_box_turns_with_the_plan():
    plans = np.stack([np.zeros(T), 2.0 * np.arange(1, T + 1)], axis=-1)[None]  # straight up +y: heading pi/2
    truths = plans + [-30.0, 0.0]
    mask = np.ones((1, T), bool)

    def agents_at(x: float) -> dict:
        centres = np.tile([x, 50.0], (1, T, 1))
        centres[0, 2] = [x, 7.0]  # the ego box at step 2: centre (0, 7), x in [-1, 1], y in [5, 9]
        return {
            "agent_centres": [centres],
            "agent_yaw": [np.zeros((1, T))],
            "agent_size": [np.array([[1.0, 1.0]])],
            "agent_mask": [np.ones((1, T), bool)],
        }

    # An agent at x in [1.1, 2.1] clears the turned box (an unturned one, x in [-1, 3], would hit it);
    # one at x in [0.9, 1.9] hits it.
    assert planning_metrics(plans, truths, mask, **agents_at(1.6), **EGO).collision[3.0] == 0.0
    assert planning_metrics(plans, truths, mask, **agents_at(1.4), **EGO).collision[3.0] == pytest.approx(
        100 / 6
    )


def test_plan_headings_follow_motion_and_hold_through_short_steps():
    assert plan_headings(np.array([[1.0, 0], [1, 1], [1, 1.05], [1, 1.05]])) == pytest.approx(
        [0, math.pi / 2, math.pi / 2, math.pi / 2]
    )
    assert plan_headings(np.array([[0, 0.05], [0, 1.05], [-1, 1.05]])) == pytest.approx(
        [0, math.pi / 2, math.pi]
    )
    assert plan_headings(np.zeros((2, 3, 2))) == pytest.approx(np.zeros((2, 3)))


def test_horizon_beyond_the_plan_is_rejected():
    with pytest.raises(ValueError):
        planning_metrics(
            np.zeros((1, 4, 2)), np.zeros((1, 4, 2)), np.ones((1, 4), bool), **no_agents(1), **EGO
        )


def corners(centre: np.ndarray, yaw: float, size: np.ndarray) -> list:
    c, s = math.cos(yaw), math.sin(yaw)
    half = np.asarray(size) / 2
    local = [(half[0], half[1]), (-half[0], half[1]), (-half[0], -half[1]), (half[0], -half[1])]
    return [(centre[0] + c * u - s * v, centre[1] + s * u + c * v) for u, v in local]


coord = st.floats(-6, 6, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
extent = st.floats(0.2, 5, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(coord, coord, angle, extent, extent, coord, coord, angle, extent, extent)
def test_separating_axis_test_agrees_with_shapely(xa, ya, yawa, la, wa, xb, yb, yawb, lb, wb):
    a = Polygon(corners(np.array([xa, ya]), yawa, np.array([la, wa])))
    b = Polygon(corners(np.array([xb, yb]), yawb, np.array([lb, wb])))
    gap, shared = a.distance(b), a.intersection(b).area
    assume(gap > 1e-6 or shared > 1e-6)  # leave out boxes that (nearly) touch
    hit = oriented_boxes_overlap(
        np.array([xa, ya]), yawa, np.array([la, wa]), np.array([xb, yb]), yawb, [lb, wb]
    )
    assert bool(hit) == (shared > 1e-6)


@settings(max_examples=100, deadline=None)
@given(coord, coord, angle, coord, coord, angle, extent, extent)
def test_overlap_is_symmetric_when_the_ego_and_the_agent_swap(xa, ya, yawa, xb, yb, yawb, length, width):
    size = np.array([length, width])
    ab = oriented_boxes_overlap(np.array([xa, ya]), yawa, size, np.array([xb, yb]), yawb, size)
    ba = oriented_boxes_overlap(np.array([xb, yb]), yawb, size, np.array([xa, ya]), yawa, size)
    assert bool(ab) == bool(ba)


def test_overlap_broadcasts_over_steps_and_agents():
    ego = np.zeros((1, 3, 2))
    agents = np.array([[[0.5, 0], [3, 0], [0, 1.4]], [[9, 9], [9, 9], [0, 0]]])  # (2 agents, 3 steps, 2)
    hit = oriented_boxes_overlap(ego, np.zeros((1, 3)), [2.0, 2.0], agents, np.zeros((2, 3)), [[1, 1]])
    assert hit.tolist() == [[True, False, True], [False, False, True]]


def rigid(points: np.ndarray, yaw: float, shift: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return points @ np.array([[c, s], [-s, c]]) + shift


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), angle, coord, coord)
def test_l2_is_invariant_to_a_common_rigid_transform(seed, yaw, dx, dy):
    rng = np.random.default_rng(seed)
    plans, truths = rng.normal(0, 5, (2, 3, T, 2))
    mask = rng.random((3, T)) > 0.3
    base = planning_metrics(plans, truths, mask, **no_agents(3), **EGO)
    shift = np.array([dx, dy])
    moved = planning_metrics(rigid(plans, yaw, shift), rigid(truths, yaw, shift), mask, **no_agents(3), **EGO)
    for h, value in base.l2.items():
        if math.isnan(value):
            assert math.isnan(moved.l2[h])
        else:
            assert moved.l2[h] == pytest.approx(value, rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------------------------------------------
# Trajectory consistency
# --------------------------------------------------------------------------------------------------------


def previous_plan_matching(cur: np.ndarray, prev2cur: np.ndarray, k: int, offset: np.ndarray) -> np.ndarray:
    """A previous-frame plan whose steps k.. land, in the current frame, on cur[:T - k] + offset."""
    cur2prev = np.linalg.inv(prev2cur)
    prev = np.full_like(cur, 99.0)  # steps before k have no counterpart in the current plan
    target = cur[: len(cur) - k] + offset
    prev[k:] = target @ cur2prev[:2, :2].T + cur2prev[:2, 2]
    return prev


def test_tpc_zero_when_the_moved_previous_plan_coincides():
    rng = np.random.default_rng(3)
    cur = np.cumsum(rng.normal([2, 0], 0.5, (T, 2)), axis=0)
    prev2cur = ego_motion_transform(1.3, 0.4, 0.2)
    prev = previous_plan_matching(cur, prev2cur, 1, np.zeros(2))
    tpc = trajectory_consistency(prev[None], cur[None], prev2cur[None])
    assert tpc == {
        1.0: pytest.approx(0.0, abs=1e-9),
        2.0: pytest.approx(0.0, abs=1e-9),
        3.0: pytest.approx(0.0, abs=1e-9),
    }
    # The repo's 4x4 prev2cur gives the same.
    full = np.eye(4)
    full[np.ix_([0, 1, 3], [0, 1, 3])] = prev2cur
    assert trajectory_consistency(prev[None], cur[None], full[None])[3.0] == pytest.approx(0.0, abs=1e-9)


def test_tpc_hand_computed_offsets():
    cur = np.stack([2.0 * np.arange(1, T + 1), np.zeros(T)], axis=-1)
    prev2cur = ego_motion_transform(2.0, 0.0, 0.1)
    prev = previous_plan_matching(cur, prev2cur, 1, np.array([0.3, -0.4]))
    tpc = trajectory_consistency(prev[None], cur[None], prev2cur[None])
    assert tpc == {1.0: pytest.approx(0.5), 2.0: pytest.approx(0.5), 3.0: pytest.approx(0.5)}

    # Offsets 1..5 m on the five overlapping steps (current steps 0..4; step 5, at 3 s, has no counterpart).
    prev = previous_plan_matching(cur, prev2cur, 1, np.stack([np.arange(1.0, T), np.zeros(T - 1)], axis=-1))
    tpc = trajectory_consistency(prev[None], cur[None], prev2cur[None])
    assert tpc == {1.0: pytest.approx(1.5), 2.0: pytest.approx(2.5), 3.0: pytest.approx(3.0)}

    # Two samples: the mean over samples.
    both = trajectory_consistency(
        np.stack([prev, prev]), np.stack([cur, cur + [0, 1]]), np.stack([prev2cur] * 2)
    )
    other = np.hypot(np.arange(1.0, 3.0), 1.0).mean()
    assert both[1.0] == pytest.approx((1.5 + other) / 2)


def test_tpc_with_no_shift_and_identity_is_momads_released_computation():
    rng = np.random.default_rng(5)
    prev, cur = rng.normal(0, 3, (2, 4, T, 2))
    tpc = trajectory_consistency(prev, cur, np.tile(np.eye(3), (4, 1, 1)), step_offset=0)
    per_step = np.linalg.norm(prev - cur, axis=-1).mean(axis=0)  # MomAD: per-step mean, then the running mean
    assert tpc[1.0] == pytest.approx(per_step[:2].mean())
    assert tpc[3.0] == pytest.approx(per_step.mean())


def test_tpc_without_overlap_or_samples_is_nan():
    plans = np.zeros((1, T, 2))
    assert all(math.isnan(v) for v in trajectory_consistency(plans, plans, np.eye(3)[None], T).values())
    empty = np.zeros((0, T, 2))
    assert all(math.isnan(v) for v in trajectory_consistency(empty, empty, np.zeros((0, 3, 3))).values())


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 20), st.floats(-0.5, 0.5), st.integers(1, 3))
def test_tpc_zero_for_constant_speed_and_turn_rate_with_the_matching_ego_motion(speed, yaw_rate, k):
    dt = 0.5

    def arc(t: np.ndarray) -> np.ndarray:
        turn = yaw_rate * t  # sin(wt)/w and (1 - cos(wt))/w without the division
        return (
            speed
            * t[:, None]
            * np.stack([np.sinc(turn / np.pi), np.sin(turn / 2) * np.sinc(turn / (2 * np.pi))], axis=-1)
        )

    plan = arc(dt * np.arange(1, T + 1))
    (dx, dy), dyaw = arc(np.array([k * dt]))[0], yaw_rate * k * dt
    tpc = trajectory_consistency(plan[None], plan[None], ego_motion_transform(dx, dy, dyaw)[None], k, dt)
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in tpc.values())
