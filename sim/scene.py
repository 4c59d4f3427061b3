"""A Scene: everything needed to simulate one route, built by `scenarios.build`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from sim.backends.base import PlacedActor, TrafficSpec
from sim.roads import MapData, RoadLayout
from sim.route import Route
from sim.types import EgoState, ScenarioEvent, Weather, WorldState


class Behaviour(Protocol):
    """A scripted part of a scenario. It owns some actors and moves them every tick.

    `step` receives the world of the current tick and returns the actors it controls, placed for
    the next tick; `events` are infractions it detected (scenario timeout, failing to yield), and
    `wrong_lane_allowed` says whether the ego may use the opposite lane right now.
    """

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        """Advance the scripted actors by dt."""

    def drain_events(self) -> list[ScenarioEvent]:
        """Infractions detected since the last call."""

    @property
    def wrong_lane_allowed(self) -> bool:
        """Whether the ego may drive in the opposite lane now."""


@dataclass(frozen=True)
class Scene:
    """One route ready to simulate.

    scenario_type: a Bench2Drive scenario type name (decides the abilities); speed_limit: m/s of
    the route, used for the route timeout.
    """

    route_id: str
    scenario_type: str
    scenario_name: str
    town: str
    weather_id: str
    layout: RoadLayout
    map: MapData
    route: Route
    ego_start: EgoState
    traffic: TrafficSpec
    behaviours: tuple[Behaviour, ...]
    weather: Weather
    backend: str
    seed: int
    speed_limit: float
