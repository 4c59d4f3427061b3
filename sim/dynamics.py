"""Kinematic bicycle model of the ego, referenced at the rear axle, driven by a Control."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sim.types import EGO_WHEELBASE, Control, EgoState


@dataclass(frozen=True)
class BicycleParams:
    """Ego vehicle parameters (Lincoln MKZ-like).

    max_steer: front wheel angle at |steer| = 1 (CARLA's MKZ: 70 deg); steer_tau: first-order lag
    of the wheel angle; max_accel: full-throttle acceleration at standstill, falling linearly to
    zero at top_speed; max_decel: full-brake deceleration; drag: quadratic drag (1/m); rolling:
    constant rolling resistance (m/s^2).
    """

    wheelbase: float = EGO_WHEELBASE
    max_steer: float = np.deg2rad(70.0)
    steer_tau: float = 0.1
    max_accel: float = 5.0
    top_speed: float = 45.0
    max_decel: float = 8.0
    drag: float = 3.0e-4
    rolling: float = 0.1


def step_bicycle(
    ego: EgoState, control: Control, dt: float, params: BicycleParams = BicycleParams()
) -> EgoState:
    """Advance the ego by dt. Pure: returns a new EgoState.

    The wheel angle follows the command with a first-order lag; the speed integrates the net
    acceleration and never goes below zero (no reverse gear); the pose integrates the exact arc
    for the step's mean speed and wheel angle.
    """
    target = control.steer * params.max_steer
    alpha = 1.0 - np.exp(-dt / params.steer_tau)
    steer = ego.steer + alpha * (target - ego.steer)
    v = max(ego.speed, 0.0)
    engine = control.throttle * params.max_accel * max(0.0, 1.0 - v / params.top_speed)
    resist = params.drag * v * v + (params.rolling if v > 0 else 0.0)
    brake = control.brake * params.max_decel
    accel = engine - resist - brake
    new_v = v + accel * dt
    if new_v < 0.0:
        new_v = 0.0
    accel = (new_v - v) / dt
    mean_v = 0.5 * (v + new_v)
    mean_steer = 0.5 * (ego.steer + steer)
    yaw_rate = mean_v * np.tan(mean_steer) / params.wheelbase
    dyaw = yaw_rate * dt
    dist = mean_v * dt
    if abs(dyaw) > 1e-9:
        radius = dist / dyaw
        dx = radius * (np.sin(ego.yaw + dyaw) - np.sin(ego.yaw))
        dy = -radius * (np.cos(ego.yaw + dyaw) - np.cos(ego.yaw))
    else:
        dx = dist * np.cos(ego.yaw + 0.5 * dyaw)
        dy = dist * np.sin(ego.yaw + 0.5 * dyaw)
    return replace(
        ego,
        x=ego.x + dx,
        y=ego.y + dy,
        yaw=float((ego.yaw + dyaw + np.pi) % (2 * np.pi) - np.pi),
        speed=float(new_v),
        accel=float(accel),
        lat_accel=float(mean_v * yaw_rate),
        yaw_rate=float(yaw_rate),
        steer=float(steer),
        time=ego.time + dt,
    )
