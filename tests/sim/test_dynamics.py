"""Kinematic bicycle against analytic motion."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.dynamics import BicycleParams, step_bicycle
from sim.types import DT, Control, EgoState


def drive(
    ego: EgoState, control: Control, seconds: float, params: BicycleParams = BicycleParams()
) -> EgoState:
    for _ in range(int(round(seconds / DT))):
        ego = step_bicycle(ego, control, DT, params)
    return ego


def test_coasting_without_resistance_keeps_speed_and_heading():
    params = BicycleParams(drag=0.0, rolling=0.0)
    ego = drive(EgoState(0.0, 0.0, 0.3, 10.0), Control(), 5.0, params)
    assert ego.speed == pytest.approx(10.0)
    assert ego.x == pytest.approx(50.0 * np.cos(0.3))
    assert ego.y == pytest.approx(50.0 * np.sin(0.3))
    assert ego.time == pytest.approx(5.0)


def test_full_brake_stops_in_the_analytic_distance():
    params = BicycleParams(drag=0.0, rolling=0.0)
    ego = drive(EgoState(0.0, 0.0, 0.0, 16.0), Control(brake=1.0), 4.0, params)
    # v^2 / (2 a) = 256 / 16 = 16 m; speed never goes negative.
    assert ego.speed == 0.0
    assert ego.x == pytest.approx(16.0, abs=0.05)


def test_throttle_from_standstill_matches_linear_speed_law():
    params = BicycleParams(drag=0.0, rolling=0.0, top_speed=1e9)
    ego = drive(EgoState(0.0, 0.0, 0.0, 0.0), Control(throttle=0.5), 2.0, params)
    assert ego.speed == pytest.approx(0.5 * params.max_accel * 2.0)
    assert ego.x == pytest.approx(0.5 * 0.5 * params.max_accel * 4.0, rel=1e-3)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.02, 0.3), st.floats(3.0, 15.0))
def test_constant_steer_drives_the_kinematic_circle(steer, speed):
    params = BicycleParams(drag=0.0, rolling=0.0, steer_tau=1e-6)
    ego = EgoState(0.0, 0.0, 0.0, speed, steer=steer * params.max_steer)
    radius = params.wheelbase / np.tan(steer * params.max_steer)
    for _ in range(200):
        ego = step_bicycle(ego, Control(steer=steer), DT, params)
        # Every point stays on the circle of radius L / tan(delta) centred at (0, R).
        assert np.hypot(ego.x, ego.y - radius) == pytest.approx(radius, rel=1e-6)
    assert ego.yaw_rate == pytest.approx(speed / radius, rel=1e-6)
    assert ego.lat_accel == pytest.approx(speed**2 / radius, rel=1e-6)


def test_steering_lag_is_first_order():
    params = BicycleParams(steer_tau=0.1)
    ego = EgoState(0.0, 0.0, 0.0, 5.0)
    ego = drive(ego, Control(steer=1.0), 0.1, params)
    assert ego.steer == pytest.approx(params.max_steer * (1 - np.exp(-1.0)), rel=1e-6)
