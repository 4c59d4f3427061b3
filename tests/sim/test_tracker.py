"""Bench2Drive's PID tracker against hand-computed outputs."""

import numpy as np
import pytest

from sim.tracker import PID, PIDTracker, reframe_waypoints
from sim.types import EgoState


def straight(speed: float) -> np.ndarray:
    t = 0.5 * np.arange(1, 7)
    return np.stack([speed * t, np.zeros(6)], axis=1)


def test_pid_integral_is_the_window_mean():
    pid = PID(1.0, 1.0, 1.0, window=4)
    assert pid.step(1.0) == pytest.approx(1.0 + 0.25 + 1.0)
    assert pid.step(1.0) == pytest.approx(1.0 + 0.5 + 0.0)


def test_first_step_from_standstill_saturates_throttle():
    control = PIDTracker().track(straight(8.0), EgoState(0.0, 0.0, 0.0, 0.0))
    # delta = clip(8 - 0, 0, 0.25) = 0.25; 5*0.25 + 0.5*0.25/40 + 1*0.25 = 1.503 -> capped at 0.75.
    assert control.throttle == pytest.approx(0.75)
    assert control.brake == 0.0
    assert control.steer == pytest.approx(0.0)


def test_brakes_when_too_fast_or_told_to_stop():
    assert PIDTracker().track(straight(5.0), EgoState(0, 0, 0, 5.6)).brake == 1.0  # 5.6 / 5 > 1.1
    assert PIDTracker().track(straight(0.1), EgoState(0, 0, 0, 0.0)).brake == 1.0  # desired < 0.4
    assert PIDTracker().track(straight(5.0), EgoState(0, 0, 0, 5.4)).brake == 0.0


def test_steer_towards_the_aim_point_nearest_4_m():
    waypoints = np.array([[2.0, 0.0], [4.0, 1.0], [6.0, 2.0], [8.0, 3.0], [10.0, 4.0], [12.0, 5.0]])
    control = PIDTracker().track(waypoints, EgoState(0, 0, 0, 4.0))
    # Midpoint norms 3.04, 5.22, ...: pair 0's midpoint is nearest 4 m, so the aim is waypoint 0,
    # straight ahead.
    assert control.steer == pytest.approx(0.0)
    # Midpoint of pair 0 at 4.27 m wins again: aim (3, 1).
    left = np.array([[3.0, 1.0], [5.0, 2.0], [7.0, 3.0], [9.0, 4.0], [11.0, 5.0], [13.0, 6.0]])
    angle = np.degrees(np.arctan2(1.0, 3.0)) / 90.0
    expected = 0.75 * angle + 0.75 * angle / 40 + 0.3 * angle
    assert PIDTracker().track(left, EgoState(0, 0, 0, 4.0)).steer == pytest.approx(expected)


def test_reframe_waypoints_is_a_rigid_motion():
    waypoints = straight(5.0)
    before = EgoState(1.0, 2.0, 0.4, 5.0)
    after = EgoState(1.0 + np.cos(0.4), 2.0 + np.sin(0.4), 0.4, 5.0)
    moved = reframe_waypoints(waypoints, before, after)
    assert moved[:, 0] == pytest.approx(waypoints[:, 0] - 1.0)
    assert moved[:, 1] == pytest.approx(np.zeros(6), abs=1e-12)


def test_route_target_is_steered_at_when_it_needs_the_smaller_angle():
    left = np.array([[3.0, 1.0], [5.0, 2.0], [7.0, 3.0], [9.0, 4.0], [11.0, 5.0], [13.0, 6.0]])
    target = np.array([20.0, 2.0])
    angle = np.degrees(np.arctan2(2.0, 20.0)) / 90.0  # 0.063 against the plan's 0.205
    expected = 0.75 * angle + 0.75 * angle / 40 + 0.3 * angle
    assert PIDTracker().track(left, EgoState(0, 0, 0, 4.0), target).steer == pytest.approx(expected)
    # A target far to the side loses to the plan's aim point, (3, 1).
    plan_angle = np.degrees(np.arctan2(1.0, 3.0)) / 90.0
    wide = PIDTracker().track(left, EgoState(0, 0, 0, 4.0), np.array([20.0, 15.0]))
    assert wide.steer == pytest.approx(0.75 * plan_angle + 0.75 * plan_angle / 40 + 0.3 * plan_angle)


def test_route_target_overrides_a_plan_pointing_away_from_it_within_10_m():
    plan = straight(4.0)  # aim straight ahead: angle 0, the smaller one, so only the outlier rule can win
    near_left = np.array([5.0, 4.0])  # 0.43 (x 90 deg) from the plan's last segment, 5 m ahead
    angle = np.degrees(np.arctan2(4.0, 5.0)) / 90.0
    expected = 0.75 * angle + 0.75 * angle / 40 + 0.3 * angle
    assert PIDTracker().track(plan, EgoState(0, 0, 0, 4.0), near_left).steer == pytest.approx(expected)
    far_left = np.array([12.0, 9.6])  # the same direction, 12 m ahead: the plan is kept
    assert PIDTracker().track(plan, EgoState(0, 0, 0, 4.0), far_left).steer == pytest.approx(0.0)
    slight = np.array([5.0, 1.0])  # 0.126 away from the plan: not an outlier
    assert PIDTracker().track(plan, EgoState(0, 0, 0, 4.0), slight).steer == pytest.approx(0.0)
