"""The Simulation: ego dynamics, scripted behaviours and background traffic at 20 Hz."""

from __future__ import annotations

import copy

from sim.backends import make_backend
from sim.backends.base import PlacedActor, TrafficBackend
from sim.dynamics import BicycleParams, step_bicycle
from sim.scene import Behaviour, Scene
from sim.types import DT, EGO_LWH, ActorKind, Control, EgoState, WorldState


class Simulation:
    """Steps one Scene. `reset` returns the first WorldState; `step(control)` the next one. Each reset
    starts from fresh copies of the scene's scripted behaviours, which keep state as they run, so a
    second episode replays the first rather than continuing from its end."""

    def __init__(
        self, scene: Scene, backend: TrafficBackend | None = None, params: BicycleParams = BicycleParams()
    ) -> None:
        self.scene = scene
        self.backend = backend if backend is not None else make_backend(scene.backend)
        self.params = params
        self.behaviours: tuple[Behaviour, ...] = ()  # the running copies, made by reset
        self._world: WorldState | None = None

    def reset(self) -> WorldState:
        scene = self.scene
        self.backend.reset(scene.layout, scene.map, scene.traffic, scene.ego_start)
        ego = scene.ego_start
        placed = [_ego_actor(ego)]
        world0 = self._assemble(0, ego, events=(), wrong_lane=False, scripted=())
        # Only copies run, so the scene's own behaviours stay as built.
        self.behaviours = copy.deepcopy(scene.behaviours)
        scripted = []
        for behaviour in self.behaviours:
            scripted += behaviour.step(world0, 0.0)
        self.backend.place(placed + scripted)
        self._world = self._assemble(
            0, ego, events=(), wrong_lane=False, scripted=tuple(a.id for a in scripted)
        )
        return self._world

    def state(self) -> WorldState:
        if self._world is None:
            raise RuntimeError("Simulation.step called before reset")
        return self._world

    def step(self, control: Control) -> WorldState:
        world = self.state()
        ego = step_bicycle(world.ego, control, DT, self.params)
        scripted: list[PlacedActor] = []
        events = []
        for behaviour in self.behaviours:
            scripted += behaviour.step(world, DT)
            events += behaviour.drain_events()
        self.backend.place([_ego_actor(ego)] + scripted)
        self.backend.step(DT)
        wrong_lane = any(b.wrong_lane_allowed for b in self.behaviours)
        self._world = self._assemble(
            world.tick + 1, ego, tuple(events), wrong_lane, tuple(a.id for a in scripted)
        )
        return self._world

    def _assemble(
        self, tick: int, ego: EgoState, events: tuple, wrong_lane: bool, scripted: tuple
    ) -> WorldState:
        return WorldState(
            time=tick * DT,
            tick=tick,
            ego=ego,
            actors=self.backend.actors(),
            lights=self.backend.lights(),
            map=self.scene.map,
            weather=self.scene.weather,
            wrong_lane_allowed=wrong_lane,
            events=events,
            scripted_ids=scripted,
        )

    def close(self) -> None:
        self.backend.close()


def _ego_actor(ego: EgoState) -> PlacedActor:
    centre = ego.box_centre
    return PlacedActor(
        id=0,
        kind=ActorKind.CAR,
        x=float(centre[0]),
        y=float(centre[1]),
        yaw=ego.yaw,
        speed=ego.speed,
        lwh=EGO_LWH,
    )
