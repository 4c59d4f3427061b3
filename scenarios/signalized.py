"""Scenario types that need the SUMO backend: signalised junctions and pedestrians on crossings.

Every type here is a four-way junction (`sim.roads.four_way_junction`, arms 0 east, 1 north,
2 west, 3 south) approached by the ego from the south arm, 50 m before its stop line. The traffic
lights follow Bench2Drive's set-ups: the lights the scenario cares about are frozen in the states
the CARLA scenario gives them (`TrafficLightFreezer`), expressed as a `SignalPlan`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from scenarios.behaviours import FollowPath, PathActor
from scenarios.library import FIXED_GEOMETRY, ScenarioType, _ego_at, _lane_path_points, _scene, scene_rng
from sim.backends.base import FlowSpec, PedestrianSpec, SignalPhase, SignalPlan, SpawnSpec, TrafficSpec
from sim.roads import MapData, RoadLayout, four_way_junction
from sim.route import build_route, lane_path
from sim.scene import Behaviour, Scene
from sim.types import ActorKind, LightState, WorldState

if TYPE_CHECKING:
    from scenarios.schema import ScenarioSpec
    from sim.backends.base import PlacedActor

EGO_ARM = 3
APPROACH = 50.0  # m from the ego's start to its stop line
FROZEN = 600.0  # s: a phase that lasts the whole route
Key = tuple[str, str, int]

G, Y, R = LightState.GREEN, LightState.YELLOW, LightState.RED


def _layout(spec: ScenarioSpec, limit: float, signalised: bool = True) -> RoadLayout:
    return four_way_junction(
        spec.route_id,
        arm_length=110.0,
        lanes=spec.road.lanes or 1,
        lane_width=spec.road.lane_width,
        speed_limit=limit,
        signalised=signalised,
    )


def _incoming(arm: int) -> Key:
    return (f"o{arm}", f"i{arm}", 0)


def _turn(a: int, b: int) -> list[Key]:
    """Lane keys from arm a's incoming lane through the junction to arm b's outgoing lane."""
    return [_incoming(a), (f"i{a}", f"i{b}~", 0), (f"i{b}~", f"o{b}~", 0)]


def _arm_plan(m: MapData, phases: list[tuple[float, dict[int, LightState]]]) -> SignalPlan:
    """A plan from per-arm light states (arms not named are red)."""
    arms = [int(m.lanes[stop.lane].key[0][1:]) for stop in m.stop_lines]
    return SignalPlan(
        tuple(SignalPhase(duration, tuple(states.get(arm, R) for arm in arms)) for duration, states in phases)
    )


def _ego_route(spec: ScenarioSpec, m: MapData, exit_arm: int, after: float = 60.0):
    length = m.lanes[m.lane_index[_incoming(EGO_ARM)]].length
    route = build_route(m, spec.route_id, lane_path(m, _turn(EGO_ARM, exit_arm), length - APPROACH, after))
    return route, _ego_at(route, 0.0)


def _flow(
    spec: ScenarioSpec,
    rng: np.random.Generator,
    m: MapData,
    arm: int,
    exit_arm: int,
    speed: float,
    gap: float,
) -> tuple[list[SpawnSpec], list[FlowSpec]]:
    """A flow from `arm` to `exit_arm` with gaps of `gap` to 2 x `gap` metres (Bench2Drive's
    ActorFlow source_dist_interval), already established along the arm at the start."""
    key = _incoming(arm)
    destination = f"o{exit_arm}~"
    length = m.lanes[m.lane_index[key]].length
    spawns = []
    s = float(rng.uniform(0.0, gap))
    while s < length - 15.0:
        spawns.append(SpawnSpec(key, s, speed, speed, destination=destination))
        s += gap * float(rng.uniform(1.0, 2.0))
    headway = gap / max(speed, 1.0)
    return spawns, [FlowSpec(key, headway, speed, destination=destination, jitter=headway)]


def _junction_flow_scene(spec: ScenarioSpec, exit_arm: int, source_arm: int, source_exit: int) -> Scene:
    """Bench2Drive's signalised JunctionLeftTurn / LeftTurnEnterFlow / RightTurn: the ego's light is
    red for `green_delay` s, then green; the flow's source light is green throughout; the others
    stay red."""
    limit = spec.road.speed_limit or 11.1
    layout = _layout(spec, limit)
    m = layout.map_data()
    route, ego = _ego_route(spec, m, exit_arm)
    spawns, flows = _flow(
        spec, scene_rng(spec), m, source_arm, source_exit, spec.param("flow_speed"), spec.param("flow_gap")
    )
    plan = _arm_plan(m, [(spec.param("green_delay"), {source_arm: G}), (FROZEN, {source_arm: G, EGO_ARM: G})])
    traffic = TrafficSpec(tuple(spawns), spec.seed, flows=tuple(flows), lane_change=False, signals=plan)
    return _scene(spec, layout, route, ego, traffic, [], limit)


def build_left_turn_enter_flow(spec: ScenarioSpec) -> Scene:
    """SignalizedJunctionLeftTurnEnterFlow: the ego turns left into the road that a flow from the
    opposite arm enters by turning right, and must merge into that flow."""
    return _junction_flow_scene(spec, exit_arm=2, source_arm=1, source_exit=2)


def build_left_turn(spec: ScenarioSpec) -> Scene:
    """SignalizedJunctionLeftTurn: the ego turns left across a flow coming straight from the
    opposite arm."""
    return _junction_flow_scene(spec, exit_arm=2, source_arm=1, source_exit=3)


def build_right_turn(spec: ScenarioSpec) -> Scene:
    """SignalizedJunctionRightTurn: the ego turns right into the road of a flow coming straight from
    its left, whose light is green as well."""
    return _junction_flow_scene(spec, exit_arm=0, source_arm=2, source_exit=0)


def build_red_light_turn(spec: ScenarioSpec) -> Scene:
    """VanillaSignalizedTurnEncounterRedLight: the ego turns left and meets a red light; cross
    traffic runs on its green until the ego's light turns green after `red_time` s."""
    limit = spec.road.speed_limit or 11.1
    layout = _layout(spec, limit)
    m = layout.map_data()
    route, ego = _ego_route(spec, m, exit_arm=2)
    red = spec.param("red_time")
    plan = _arm_plan(
        m,
        [
            (red - 5.0, {0: G, 2: G}),
            (3.0, {0: Y, 2: Y}),
            (2.0, {}),
            (FROZEN, {EGO_ARM: G, 1: G}),
        ],
    )
    rng = scene_rng(spec)
    speed = limit * spec.traffic.speed_factor
    gap = 30.0 / max(spec.traffic.density, 0.1)
    spawns, flows = [], []
    for arm, exit_arm in ((0, 2), (2, 0)):
        s, f = _flow(spec, rng, m, arm, exit_arm, speed, gap)
        spawns += s
        flows += f
    traffic = TrafficSpec(tuple(spawns), spec.seed, flows=tuple(flows), lane_change=False, signals=plan)
    return _scene(spec, layout, route, ego, traffic, [], limit)


class _RedLightRunner(FollowPath):
    """OppositeVehicleRunningRedLight's adversary: an emergency vehicle waits out of sight and, once
    the ego is `sync_time` s (or 12 m) from the conflict point, crosses at constant speed, running
    its red light."""

    def __init__(self, actor: PathActor, conflict: np.ndarray, speed: float, sync_time: float) -> None:
        super().__init__([actor])
        self.conflict = conflict
        self.speed = speed
        self.sync_time = sync_time
        self.triggered_at: float | None = None

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        actor = self.actors[0]
        if self.triggered_at is None:
            distance = float(np.linalg.norm(world.ego.box_centre - self.conflict))
            if distance <= 12.0 or distance <= max(world.ego.speed, 0.0) * self.sync_time:
                self.triggered_at = world.time
                actor.v = actor.target_v = self.speed
            else:
                return []
        return super().step(world, dt)


def build_opposite_red_light(spec: ScenarioSpec) -> Scene:
    """OppositeVehicleRunningRedLight: the ego drives straight on green; an emergency vehicle from the
    right runs its red light across the ego's path, timed to arrive with it."""
    limit = spec.road.speed_limit or 11.1
    layout = _layout(spec, limit)
    m = layout.map_data()
    route, ego = _ego_route(spec, m, exit_arm=1)
    path_keys = _turn(0, 2)
    path = _lane_path_points(m, path_keys)
    incoming = m.lanes[m.lane_index[path_keys[0]]]
    start = incoming.length - 30.0  # Bench2Drive's source_dist
    conflict = np.array([m.lanes[m.lane_index[_turn(EGO_ARM, 1)[1]]].points[0][0], path[0][1]])
    speed = spec.param("adversary_speed")
    adversary = PathActor(
        1, ActorKind.EMERGENCY, path, s=start, v=0.0, target_v=0.0, accel=6.0, keep_gap=False, light_on=True
    )
    behaviours: list[Behaviour] = [
        _RedLightRunner(adversary, conflict, speed, spec.param("sync_time") * spec.trigger_scale)
    ]
    plan = _arm_plan(m, [(FROZEN, {EGO_ARM: G})])
    rng = scene_rng(spec)
    spawns, flows = _flow(
        spec, rng, m, 1, 3, limit * spec.traffic.speed_factor, 40.0 / max(spec.traffic.density, 0.1)
    )
    traffic = TrafficSpec(tuple(spawns), spec.seed, flows=tuple(flows), lane_change=False, signals=plan)
    return _scene(spec, layout, route, ego, traffic, behaviours, limit)


def build_pedestrian_crossing(spec: ScenarioSpec) -> Scene:
    """PedestrianCrossing: a group of three pedestrians crosses the zebra crossing of the ego's arm,
    just before an unsignalised junction, as the ego approaches; vehicles give way to them."""
    limit = spec.road.speed_limit or 11.1
    layout = _layout(spec, limit, signalised=False)
    m = layout.map_data()
    route, ego = _ego_route(spec, m, exit_arm=1)
    lane = m.lanes[m.lane_index[_incoming(EGO_ARM)]]
    kerb = (spec.road.lanes or 1) * spec.road.lane_width + 1.0  # the sidewalks' centres
    y = float(lane.points[-1][1]) + 2.0  # a crossing lies 0 .. 3 m into the junction box
    trigger = spec.param("trigger_distance") * spec.trigger_scale
    speed = spec.param("walk_speed")
    pedestrians = tuple(
        PedestrianSpec(
            (kerb, y - 3.0 - 1.0 * k),
            (-kerb, y - 3.0),
            speed * (1.0 - 0.08 * k),
            trigger_distance=trigger + 1.0 * k,
        )
        for k in range(3)
    )
    rng = scene_rng(spec)
    speed_traffic = limit * spec.traffic.speed_factor
    spawns, flows = _flow(spec, rng, m, 1, 3, speed_traffic, 40.0 / max(spec.traffic.density, 0.1))
    traffic = TrafficSpec(
        tuple(spawns), spec.seed, flows=tuple(flows), lane_change=False, pedestrians=pedestrians
    )
    return _scene(spec, layout, route, ego, traffic, [], limit)


# Flow speed (m/s), the shorter flow gap (m; gaps run from it to twice it) and the ego's red time (s).
# Bench2Drive's flows run at 20 m/s, 25 to 50 m apart, and brake for an ego that noses in; SUMO's
# keep their right of way and our urban arms are limited to 11.1 m/s, so the default flow leaves
# gaps of 5 to 10 s, the ones a left turn from a standstill needs (its critical gap is 4 to 5 s).
_FLOW_PARAMS = {
    "flow_speed": (4.0, 20.0, 10.0),
    "flow_gap": (15.0, 100.0, 50.0),
    "green_delay": (0.0, 30.0, 5.0),
}


# Every signalised scene is the same four-way junction: fixed arms, no curve.
SIGNALIZED_TYPES = [
    ScenarioType(
        "SignalizedJunctionLeftTurnEnterFlow",
        build_left_turn_enter_flow,
        _FLOW_PARAMS,
        "sumo",
        unused_road=FIXED_GEOMETRY,
    ),
    ScenarioType(
        "SignalizedJunctionLeftTurn", build_left_turn, _FLOW_PARAMS, "sumo", unused_road=FIXED_GEOMETRY
    ),
    # The route turns right from lane 0, which is the outermost lane only on a one-lane road.
    ScenarioType(
        "SignalizedJunctionRightTurn",
        build_right_turn,
        _FLOW_PARAMS,
        "sumo",
        road={"lanes": (1, 1)},
        unused_road=FIXED_GEOMETRY,
    ),
    ScenarioType(
        "VanillaSignalizedTurnEncounterRedLight",
        build_red_light_turn,
        {"red_time": (6.0, 40.0, 14.0)},
        "sumo",
        unused_road=FIXED_GEOMETRY,
    ),
    ScenarioType(
        "OppositeVehicleRunningRedLight",
        build_opposite_red_light,
        {"adversary_speed": (8.0, 25.0, 16.7), "sync_time": (1.0, 4.0, 2.2)},
        "sumo",
        unused_road=FIXED_GEOMETRY,
    ),
    ScenarioType(
        "PedestrianCrossing",
        build_pedestrian_crossing,
        {"walk_speed": (0.6, 2.5, 1.3), "trigger_distance": (10.0, 60.0, 30.0)},
        "sumo",
        unused_road=FIXED_GEOMETRY,
    ),
]
