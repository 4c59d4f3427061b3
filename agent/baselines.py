"""Sanity-check baselines for the scoring: standing still and driving on at constant velocity."""

from __future__ import annotations

import numpy as np

from agent.base import RouteInfo
from sim.types import PLAN_DT, PLAN_STEPS, Control, Observation, Plan


class StopAgent:
    """Never moves: full brake. Scores near zero (route completion only from the start)."""

    privileged = False
    uses_sensors = False

    def reset(self, route_info: RouteInfo) -> None:
        return None

    def act(self, obs: Observation) -> Plan:
        return Plan(waypoints=np.zeros((PLAN_STEPS, 2)), control=Control(brake=1.0))


class ConstantVelocityAgent:
    """Keeps its current speed (at least `min_speed`, to get going) straight ahead."""

    privileged = False
    uses_sensors = False

    def __init__(self, min_speed: float = 6.0) -> None:
        self.min_speed = min_speed

    def reset(self, route_info: RouteInfo) -> None:
        return None

    def act(self, obs: Observation) -> Plan:
        speed = max(obs.speed, self.min_speed)
        t = PLAN_DT * np.arange(1, PLAN_STEPS + 1)
        return Plan(waypoints=np.stack([speed * t, np.zeros(PLAN_STEPS)], axis=1))
