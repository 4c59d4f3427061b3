"""The traffic backend interface every simulator (highway-env, SUMO) implements.

A backend owns the background traffic. The ego and scripted actors are ours: the Simulation
writes their states into the backend every tick (`place`) so the background traffic reacts to
them, and reads every actor back as one ActorArray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sim.roads import MapData, RoadLayout
from sim.types import ActorArray, ActorKind, EgoState

LaneKey = tuple[str, str, int]


@dataclass(frozen=True)
class SpawnSpec:
    """One background vehicle: its lane, station, initial and target speed, kind, and the node it
    drives to (None: it picks its way at random, seeded)."""

    lane: LaneKey
    station: float
    speed: float
    target_speed: float
    kind: ActorKind = ActorKind.CAR
    destination: str | None = None


@dataclass(frozen=True)
class FlowSpec:
    """A source of background vehicles at the start of `lane`: one every `headway` seconds
    (jittered by up to `jitter` s, seeded) when the entry is clear, from `start` to `stop` s."""

    lane: LaneKey
    headway: float
    speed: float
    kind: ActorKind = ActorKind.CAR
    destination: str | None = None
    jitter: float = 0.0
    start: float = 0.0
    stop: float = 1e9


@dataclass(frozen=True)
class TrafficSpec:
    """Background traffic: vehicles present at the start and flows. `seed` drives the backend's own
    randomness (IDM parameters, route choices, flow jitter)."""

    vehicles: tuple[SpawnSpec, ...]
    seed: int
    flows: tuple[FlowSpec, ...] = ()
    lane_change: bool = True


@dataclass(frozen=True)
class PlacedActor:
    """An actor whose state the Simulation sets each tick (ego or scripted)."""

    id: int
    kind: ActorKind
    x: float
    y: float
    yaw: float
    speed: float
    lwh: tuple[float, float, float]
    light_on: bool = False


class TrafficBackend(Protocol):
    """Background traffic simulator. One instance drives one route."""

    def reset(self, layout: RoadLayout, map_data: MapData, traffic: TrafficSpec, ego: EgoState) -> None:
        """Build the road network and spawn background traffic."""

    def place(self, actors: list[PlacedActor]) -> None:
        """Write externally controlled actors (the ego first, id 0) for the coming step."""

    def step(self, dt: float) -> None:
        """Advance the background traffic by dt seconds."""

    def actors(self) -> ActorArray:
        """All actors other than the ego, background and placed, at the current time."""

    def lights(self) -> np.ndarray:
        """(S,) LightState per stop line of the map."""

    def close(self) -> None:
        """Release the simulator."""
