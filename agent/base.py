"""The Agent protocol every driving agent implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from sim.roads import MapData
from sim.route import Route
from sim.types import Observation, Plan


@dataclass(frozen=True)
class RouteInfo:
    """What an agent is told when a route starts.

    route_waypoints: (K, 2) world-frame route (Bench2Drive hands agents the global plan);
    privileged agents additionally get the Route and the MapData.
    """

    route_id: str
    route_waypoints: np.ndarray
    seed: int
    route: Route | None = None
    map: MapData | None = None


@runtime_checkable
class Agent(Protocol):
    """A driving agent. `privileged` agents receive the WorldState in `Observation.privileged`;
    `uses_sensors` agents receive rendered cameras and radar."""

    privileged: bool
    uses_sensors: bool

    def reset(self, route_info: RouteInfo) -> None:
        """Start a new route: clear temporal state."""

    def act(self, obs: Observation) -> Plan:
        """Plan for the next 3 s from the observation."""
