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
from sim.types import ActorArray, ActorKind, EgoState, LightState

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
class PedestrianSpec:
    """A pedestrian walking from `start` to `end` (world xy, on or next to the walkable network: the
    sidewalks and crossings) at `speed`: it sets off at `depart` s or, when `trigger_distance` is set,
    once the ego is that close to `start`. Only the SUMO backend models pedestrians."""

    start: tuple[float, float]
    end: tuple[float, float]
    speed: float = 1.3
    depart: float = 0.0
    trigger_distance: float | None = None


@dataclass(frozen=True)
class SignalPhase:
    """One phase of a signal plan: its duration and a LightState per map stop line (the states of
    stop lines without a signal are ignored)."""

    duration: float
    states: tuple[LightState, ...]


@dataclass(frozen=True)
class SignalPlan:
    """A fixed-time program for the traffic lights of a map, repeated; `offset` is the time into the
    cycle at simulation time 0."""

    phases: tuple[SignalPhase, ...]
    offset: float = 0.0

    @property
    def cycle(self) -> float:
        return sum(p.duration for p in self.phases)

    def phase_at(self, time: float) -> tuple[int, float]:
        """The phase running at `time` and the seconds it has left."""
        t = (time + self.offset) % self.cycle
        for k, phase in enumerate(self.phases):
            if t < phase.duration:
                return k, phase.duration - t
            t -= phase.duration
        return len(self.phases) - 1, 0.0

    def states_at(self, time: float) -> np.ndarray:
        """(S,) LightState per stop line at `time`."""
        return np.array(self.phases[self.phase_at(time)[0]].states, dtype=np.int8)

    @staticmethod
    def two_phase(
        map_data: MapData,
        green: tuple[float, float] = (20.0, 20.0),
        yellow: float = 3.0,
        all_red: float = 2.0,
        offset: float = 0.0,
    ) -> SignalPlan:
        """The usual plan of a crossroads: the signalised stop lines whose lanes run east-west (within
        45 degrees) are green first, then those running north-south, each followed by yellow and an
        all-red clearance. Stop lines without a signal stay OFF."""
        stops = map_data.stop_lines
        axis = [abs(np.cos(map_data.lanes[stop.lane].headings[-1])) >= np.sqrt(0.5) for stop in stops]

        def states(go: bool, light: LightState) -> tuple[LightState, ...]:
            return tuple(
                LightState.OFF if not stop.signal else light if a == go else LightState.RED
                for stop, a in zip(stops, axis, strict=True)
            )

        red = tuple(LightState.RED if stop.signal else LightState.OFF for stop in stops)
        phases = []
        for go, duration in ((True, green[0]), (False, green[1])):
            phases += [
                SignalPhase(duration, states(go, LightState.GREEN)),
                SignalPhase(yellow, states(go, LightState.YELLOW)),
                SignalPhase(all_red, red),
            ]
        return SignalPlan(tuple(phases), offset)


@dataclass(frozen=True)
class TrafficSpec:
    """Background traffic: vehicles present at the start and flows. `seed` drives the backend's own
    randomness (IDM parameters, route choices, flow jitter). `pedestrians` and `signals` (the traffic
    lights' program; None: `SignalPlan.two_phase` where the map has signals) need the SUMO backend."""

    vehicles: tuple[SpawnSpec, ...]
    seed: int
    flows: tuple[FlowSpec, ...] = ()
    lane_change: bool = True
    pedestrians: tuple[PedestrianSpec, ...] = ()
    signals: SignalPlan | None = None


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
