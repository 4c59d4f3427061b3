"""Trajectory-to-control: the PID tracker Bench2Drive's learned agents (UniAD, VAD, SparseDrive) use."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from sim.geometry import local_to_world, world_to_local
from sim.types import Control, EgoState


@dataclass(frozen=True)
class TrackerGains:
    """Bench2Drive's PID configuration (REFERENCE.md section 3)."""

    turn_kp: float = 0.75
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_window: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 40
    max_throttle: float = 0.75
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    clip_delta: float = 0.25
    aim_dist: float = 4.0
    angle_thresh: float = 0.3
    dist_thresh: float = 10.0


class PID:
    """Bench2Drive's PIDController: the integral is the mean of a sliding window of errors."""

    def __init__(self, kp: float, ki: float, kd: float, window: int) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self._errors: deque[float] = deque([0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self._errors.append(error)
        integral = float(np.mean(self._errors))
        derivative = self._errors[-1] - self._errors[-2]
        return self.kp * error + self.ki * integral + self.kd * derivative


class PIDTracker:
    """Follows a Plan's waypoints. Stateful (PID windows): one per route."""

    def __init__(self, gains: TrackerGains = TrackerGains()) -> None:
        self.gains = gains
        self._turn = PID(gains.turn_kp, gains.turn_ki, gains.turn_kd, gains.turn_window)
        self._speed = PID(gains.speed_kp, gains.speed_ki, gains.speed_kd, gains.speed_window)

    def track(self, waypoints: np.ndarray, ego: EgoState, target: np.ndarray | None = None) -> Control:
        """Control for ego-frame waypoints (6, 2) at 0.5 s spacing, relative to `ego` now.

        target: the route target point (2,) in the same frame, Bench2Drive's `local_command_xy`. When
        given, the tracker steers at it instead of the plan's aim point, as Bench2Drive's PID does,
        if that needs the smaller angle, or if the plan's last segment points more than
        `angle_thresh` (x 90 degrees) away from it while it is less than `dist_thresh` ahead: its
        filter for outlier plans."""
        g = self.gains
        pairs = len(waypoints) - 1
        desired_speed = float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)) * 2.0 / pairs)
        midpoints = np.linalg.norm((waypoints[1:] + waypoints[:-1]) / 2.0, axis=1)
        # As Bench2Drive: the start of the first pair whose midpoint is nearest aim_dist.
        aim = waypoints[0]
        best = 1e5
        for i in range(pairs):
            if abs(g.aim_dist - best) > abs(g.aim_dist - midpoints[i]):
                aim = waypoints[i]
                best = midpoints[i]
        angle = _heading(aim)
        if target is not None:
            angle_target = _heading(target)
            angle_last = _heading(waypoints[-1] - waypoints[-2])
            outlier = abs(angle_target - angle_last) > g.angle_thresh and target[0] < g.dist_thresh
            if abs(angle_target) < abs(angle) or outlier:
                angle = angle_target
        steer = float(np.clip(self._turn.step(angle), -1.0, 1.0))
        speed = ego.speed
        brake = desired_speed < g.brake_speed or (speed / max(desired_speed, 1e-6)) > g.brake_ratio
        delta = float(np.clip(desired_speed - speed, 0.0, g.clip_delta))
        throttle = float(np.clip(self._speed.step(delta), 0.0, g.max_throttle))
        if brake:
            return Control(steer=steer, throttle=0.0, brake=1.0)
        return Control(steer=steer, throttle=throttle, brake=0.0)


def _heading(xy: np.ndarray) -> float:
    """The direction of an ego-frame point, in units of 90 degrees (left positive)."""
    return float(np.degrees(np.arctan2(xy[1], xy[0])) / 90.0)


def reframe_waypoints(waypoints: np.ndarray, planned_at: EgoState, now: EgoState) -> np.ndarray:
    """Move ego-frame waypoints planned at one pose into the ego frame of a later pose."""
    world = local_to_world(waypoints, planned_at.x, planned_at.y, planned_at.yaw)
    return world_to_local(world, now.x, now.y, now.yaw)
