"""An agent for the sweep tests: the expert, except on routes whose id contains a marker, where it
fails in a chosen way a few ticks in (raises, returns NaN, hangs, or kills its own process)."""

from __future__ import annotations

import os
import time

import numpy as np

from agent.base import RouteInfo
from agent.expert import ExpertAgent
from sim.types import PLAN_STEPS, Observation, Plan

FAULT_TICK = 5


class FaultyExpert:
    privileged = True
    uses_sensors = False

    def __init__(self, faults: tuple[tuple[str, str], ...] = ()) -> None:
        """faults: (route id marker, mode) pairs; mode is raise, nan, hang or die."""
        self.expert = ExpertAgent()
        self.faults = faults
        self.mode: str | None = None
        self.ticks = 0

    def reset(self, route_info: RouteInfo) -> None:
        self.expert.reset(route_info)
        self.mode = next((mode for marker, mode in self.faults if marker in route_info.route_id), None)
        self.ticks = 0

    def act(self, obs: Observation) -> Plan:
        self.ticks += 1
        if self.mode is not None and self.ticks >= FAULT_TICK:
            if self.mode == "raise":
                raise RuntimeError("injected agent failure")
            if self.mode == "nan":
                return Plan(waypoints=np.full((PLAN_STEPS, 2), np.nan))
            if self.mode == "hang":
                time.sleep(3600)
            if self.mode == "die":
                os._exit(3)
        return self.expert.act(obs)
