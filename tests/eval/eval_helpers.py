"""Builders for the eval tests: maps, routes, metas and hand-made WorldStates."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from eval.infractions import RouteMeta, default_save_name
from eval.monitors import RouteMonitor
from sim.roads import MapData, Section, corridor
from sim.route import Route, build_route, lane_path
from sim.types import DT, EGO_REAR_AXLE_TO_CENTRE, ActorArray, ActorKind, ActorRow, EgoState, WorldState

ROUTE_ID = "RouteScenario_1_rep0"
LANE_Y = -1.75  # centre of forward lane 0 of a corridor heading east


def straight_map(length: float = 200.0, lanes_backward: int = 0, parking: bool = False) -> MapData:
    return corridor(
        "straight", (Section(length),), lanes_forward=1, lanes_backward=lanes_backward, parking_right=parking
    ).map_data()


def straight_route(map_data: MapData, length: float, route_id: str = ROUTE_ID) -> Route:
    return build_route(map_data, route_id, lane_path(map_data, [("c0", "c1", 0)], 0.0, length))


def make_meta(
    route_id: str = ROUTE_ID,
    index: int = 0,
    scenario_type: str = "ParkingExit",
    junction_completion: float | None = None,
) -> RouteMeta:
    scenario_name = f"{scenario_type}_1"
    return RouteMeta(
        index=index,
        route_id=route_id,
        scenario_name=scenario_name,
        scenario_type=scenario_type,
        town_name="Town12",
        weather_id="1",
        save_name=default_save_name(route_id, "Town12", scenario_name, "1"),
        junction_completion=junction_completion,
    )


def ego_centred(cx: float, cy: float, yaw: float = 0.0, speed: float = 0.0, **kw: float) -> EgoState:
    """An ego whose bounding-box centre is at (cx, cy)."""
    return EgoState(
        cx - EGO_REAR_AXLE_TO_CENTRE * math.cos(yaw),
        cy - EGO_REAR_AXLE_TO_CENTRE * math.sin(yaw),
        yaw,
        speed,
        **kw,
    )


def car(
    actor_id: int, x: float, y: float, kind: ActorKind = ActorKind.CAR, yaw: float = 0.0, speed: float = 0.0
):
    return ActorRow(
        actor_id,
        kind,
        (x, y, 0.75),
        yaw,
        {
            ActorKind.CAR: (4.6, 1.9, 1.5),
            ActorKind.PEDESTRIAN: (0.5, 0.5, 1.8),
            ActorKind.CONE: (0.4, 0.4, 0.7),
        }[kind],
        (speed * math.cos(yaw), speed * math.sin(yaw)),
    )


def world(
    map_data: MapData,
    tick: int,
    ego: EgoState,
    actors: list[ActorRow] | None = None,
    lights: np.ndarray | None = None,
    **kw: object,
) -> WorldState:
    """The world at `tick` (time tick * DT; the first update is tick 1, as CARLA's first is 0.05 s)."""
    if lights is None:
        lights = np.zeros(len(map_data.stop_lines), dtype=np.int8)
    return WorldState(
        time=tick * DT,
        tick=tick,
        ego=ego,
        actors=ActorArray.from_rows(actors or []),
        lights=lights,
        map=map_data,
        **kw,
    )


def drive(
    monitor: RouteMonitor,
    map_data: MapData,
    ego_at: Callable[[int], EgoState],
    actors_at: Callable[[int], list[ActorRow]] | None = None,
    max_ticks: int = 5000,
    **kw: object,
) -> int:
    """Update the monitor with ego_at(tick) for tick = 1, 2, ... until it is done; return the last tick."""
    for tick in range(1, max_ticks + 1):
        actors = actors_at(tick) if actors_at is not None else None
        monitor.update(world(map_data, tick, ego_at(tick), actors, **kw))
        if monitor.done:
            return tick
    raise AssertionError(f"route did not end in {max_ticks} ticks")
