"""Scenario types: for each, its parameters (range and default) and the builder of its Scene.

Builders lay out the road, place the ego and the scripted actors, and fill the background traffic,
all from the spec and a seeded generator, so a spec and seed always give the same Scene.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from scenarios.behaviours import (
    Blocker,
    CrossingPedestrian,
    CutIn,
    EmergencyApproach,
    FollowPath,
    HardBrake,
    OvertakeZone,
    PathActor,
    RampMerge,
    StaticProps,
)
from sim.backends.base import FlowSpec, PlacedActor, SpawnSpec, TrafficSpec
from sim.roads import (
    MapData,
    RoadLayout,
    Section,
    corridor,
    four_way_junction,
    highway_with_exit,
    highway_with_merge,
)
from sim.route import Leg, Route, build_route, lane_path
from sim.scene import Behaviour, Scene
from sim.types import ACTOR_SIZE, EGO_LWH, EGO_REAR_AXLE_TO_CENTRE, ActorKind, EgoState, WorldState

if TYPE_CHECKING:
    from scenarios.schema import ScenarioSpec

JAM_SPACING = 8.0  # m per vehicle per lane at density 1
Key = tuple[str, str, int]


@dataclass(frozen=True)
class ScenarioType:
    """params: name -> (low, high, default); road: road field -> (low, high) where the type's layout
    needs narrower bounds than RoadSpec's (a cut-in queue needs a second lane); unused_road: the road
    fields the builder never reads (its layout is fixed there), so a sweep over one is refused."""

    name: str
    builder: Callable[..., Scene]
    params: dict[str, tuple[float, float, float]]
    backend: str = "highway"
    road: dict[str, tuple[float, float]] = field(default_factory=dict)
    unused_road: frozenset[str] = frozenset()


# Junctions and ramps have a fixed geometry: no curve, arms and ramps of fixed lengths.
FIXED_GEOMETRY = frozenset({"curve_radius", "length"})


# --------------------------------------------------------------------------------------------
# helpers


def scene_rng(spec: ScenarioSpec) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([spec.seed, zlib.crc32(spec.route_id.encode())]))


def _sections(spec: ScenarioSpec, length: float) -> tuple[Section, ...]:
    radius = spec.road.curve_radius
    if radius is None:
        return (Section(length),)
    third = length / 3
    angle = third / radius
    return (Section(third), Section(third, radius, angle), Section(third))


def _lane_path_points(layout_map: MapData, keys: list[Key]) -> np.ndarray:
    pts = [layout_map.lanes[layout_map.lane_index[k]].points for k in keys]
    return np.concatenate(pts)


def _keys_along(layout: RoadLayout, index: int, backward: bool = False, prefix: str = "c") -> list[Key]:
    nodes = sorted(
        {
            s.start_node
            for s in layout.specs
            if s.start_node.startswith(prefix) and not s.start_node.endswith("~")
        }
    )
    count = len(nodes)
    if backward:
        return [(f"{prefix}{k + 1}~", f"{prefix}{k}~", index) for k in reversed(range(count))]
    return [(f"{prefix}{k}", f"{prefix}{k + 1}", index) for k in range(count)]


def _ego_at(route: Route, station: float, speed: float = 0.0) -> EgoState:
    """Ego with its rear axle on the route at `station` (the box centre 1.4 m further on)."""
    i = int(np.searchsorted(route.stations, station))
    i = min(i, len(route.waypoints) - 1)
    x, y = route.waypoints[i]
    return EgoState(x=float(x), y=float(y), yaw=float(route.headings[i]), speed=speed)


def _fill_lane(
    rng: np.random.Generator,
    keys: list[Key],
    lane_lengths: list[float],
    density: float,
    speed: float,
    keep_out: list[tuple[float, float]],
    kind_mix: bool = True,
) -> list[SpawnSpec]:
    """Background vehicles along consecutive lanes, jittered, avoiding keep-out intervals of the
    chain's cumulative station."""
    total = float(sum(lane_lengths))
    n = int(density * total / JAM_SPACING)
    if n == 0:
        return []
    base = np.linspace(0.0, total, n, endpoint=False) + rng.uniform(0, total / n, size=n) * 0.6
    out = []
    starts = np.concatenate([[0.0], np.cumsum(lane_lengths)])
    last = -np.inf
    for s in np.sort(base):
        if any(lo <= s <= hi for lo, hi in keep_out) or s - last < 9.0:
            continue
        k = int(np.searchsorted(starts, s, side="right") - 1)
        k = min(k, len(keys) - 1)
        kind = ActorKind.TRUCK if kind_mix and rng.uniform() < 0.1 else ActorKind.CAR
        target = speed * rng.uniform(0.9, 1.1)
        out.append(SpawnSpec(keys[k], float(s - starts[k]), target, target, kind))
        last = s
    return out


def _lengths(layout_map: MapData, keys: list[Key]) -> list[float]:
    return [layout_map.lanes[layout_map.lane_index[k]].length for k in keys]


def _scene(
    spec: ScenarioSpec,
    layout: RoadLayout,
    route: Route,
    ego: EgoState,
    traffic: TrafficSpec,
    behaviours: list[Behaviour],
    speed_limit: float,
) -> Scene:
    return Scene(
        route_id=spec.route_id,
        scenario_type=spec.type,
        scenario_name=spec.scenario_name,
        town=spec.town,
        weather_id=spec.weather_id,
        layout=layout,
        map=layout.map_data(),
        route=route,
        ego_start=ego,
        traffic=traffic,
        behaviours=tuple(behaviours),
        weather=spec.weather.to_weather(),
        backend=spec.backend,
        seed=spec.seed,
        speed_limit=speed_limit,
    )


def _props_along(
    path: np.ndarray, stations: np.ndarray, ids: list[int], kind: ActorKind, lateral: float = 0.0
) -> list[PlacedActor]:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for actor_id, s in zip(ids, stations, strict=True):
        x = np.interp(s, s_path, path[:, 0])
        y = np.interp(s, s_path, path[:, 1])
        i = max(1, min(int(np.searchsorted(s_path, s)), len(path) - 1))
        d = path[i] - path[i - 1]
        yaw = float(np.arctan2(d[1], d[0]))
        nx, ny = -np.sin(yaw), np.cos(yaw)
        out.append(
            PlacedActor(
                actor_id, kind, float(x + lateral * nx), float(y + lateral * ny), yaw, 0.0, ACTOR_SIZE[kind]
            )
        )
    return out


# --------------------------------------------------------------------------------------------
# corridor scenarios


def _corridor_layout(
    spec: ScenarioSpec,
    default_lanes: int,
    default_speed: float,
    length: float,
    backward: int = 0,
    parking: bool = False,
) -> RoadLayout:
    return corridor(
        spec.route_id,
        _sections(spec, length),
        lanes_forward=spec.road.lanes or default_lanes,
        lanes_backward=backward,
        lane_width=spec.road.lane_width,
        speed_limit=spec.road.speed_limit or default_speed,
        parking_right=parking,
    )


def build_static_cut_in(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 220.0
    layout = _corridor_layout(spec, 2, 13.9, length + 20)
    m = layout.map_data()
    lanes = spec.road.lanes or 2
    ego_lane = max(0, lanes - 2)
    queue_lane = ego_lane + 1
    route = build_route(m, spec.route_id, lane_path(m, _keys_along(layout, ego_lane), 5.0, length))
    ego = _ego_at(route, 5.0)
    queue_keys = _keys_along(layout, queue_lane)
    queue_path = _lane_path_points(m, queue_keys)
    ego_path = _lane_path_points(m, _keys_along(layout, ego_lane))
    cut_s = float(rng.uniform(0.45, 0.6) * length)
    behaviours: list[Behaviour] = []
    queue = [cut_s - 16.0, cut_s - 8.0, cut_s + 8.0, cut_s + 16.0]
    behaviours.append(StaticProps(_props_along(queue_path, np.array(queue), [11, 12, 13, 14], ActorKind.CAR)))
    cutter = PathActor(1, ActorKind.CAR, queue_path, s=cut_s, v=0.0, target_v=0.0)
    behaviours.append(
        CutIn(
            cutter,
            route,
            ego_path,
            spec.param("trigger_distance") * spec.trigger_scale,
            spec.param("cut_speed"),
        )
    )
    speed = (spec.road.speed_limit or 13.9) * spec.traffic.speed_factor
    vehicles = _fill_lane(
        rng,
        _keys_along(layout, ego_lane),
        _lengths(m, _keys_along(layout, ego_lane)),
        spec.traffic.density * 0.5,
        speed,
        [(0.0, 60.0)],
    )
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, lane_change=False),
        behaviours,
        spec.road.speed_limit or 13.9,
    )


def build_highway_cut_in(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    lanes = spec.road.lanes or 2
    limit = spec.road.speed_limit or 22.0
    before, ramp_length = 150.0, 100.0
    layout = highway_with_merge(
        spec.route_id,
        before,
        90.0,
        150.0,
        lanes=lanes,
        lane_width=max(spec.road.lane_width, 3.5),
        speed_limit=limit,
    )
    m = layout.map_data()
    right = lanes - 1
    keys = [("c0", "c1", right), ("c1", "c2", right), ("c2", "c3", right)]
    route = build_route(m, spec.route_id, lane_path(m, keys, 10.0, 120.0))
    ego = _ego_at(route, 0.0, speed=0.0)
    ramp = _lane_path_points(m, [("r0", "r1", 0), ("r1", "c2", lanes)])
    ego_lane_path = _lane_path_points(m, keys)
    merger = PathActor(1, ActorKind.CAR, ramp, s=20.0, v=0.0, target_v=0.0)
    # The merger starts so that it reaches the end of the ramp about when the ego passes it.
    release_station = before - 10.0 - spec.param("trigger_distance") * spec.trigger_scale - 50.0
    behaviours: list[Behaviour] = [
        RampMerge(
            merger,
            route,
            ego_lane_path,
            release_station=release_station,
            merge_speed=limit * 0.8 + spec.param("speed_diff"),
            change_at=ramp_length + 30.0,
        )
    ]
    speed = limit * spec.traffic.speed_factor
    vehicles = []
    for lane in range(lanes - 1):
        lk = [("c0", "c1", lane), ("c1", "c2", lane), ("c2", "c3", lane)]
        vehicles += _fill_lane(rng, lk, _lengths(m, lk), spec.traffic.density, speed, [])
    return _scene(spec, layout, route, ego, TrafficSpec(tuple(vehicles), spec.seed), behaviours, limit)


def build_hard_break(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 250.0
    limit = spec.road.speed_limit or 16.7
    layout = _corridor_layout(spec, 2, limit, length + 40)
    m = layout.map_data()
    lanes = spec.road.lanes or 2
    ego_lane = lanes - 1
    keys = _keys_along(layout, ego_lane)
    route = build_route(m, spec.route_id, lane_path(m, keys, 5.0, length))
    ego = _ego_at(route, 5.0)
    path = _lane_path_points(m, keys)
    cruise = limit * 0.8
    headway = spec.param("headway")
    if np.isfinite(headway):
        # Already following: ego and lead at the cruise speed, `headway` s of bumper gap apart.
        ego = _ego_at(route, 5.0, speed=cruise)
        stations = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        s_ego = float(stations[np.argmin(np.linalg.norm(path - ego.xy, axis=1))])
        gap = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2 + headway * cruise + ACTOR_SIZE[ActorKind.CAR][0] / 2
        lead = PathActor(1, ActorKind.CAR, path, s=s_ego + gap, v=cruise, target_v=cruise, accel=1.5)
    else:
        lead = PathActor(1, ActorKind.CAR, path, s=40.0, v=0.0, target_v=cruise, accel=1.5)
    behaviours: list[Behaviour] = [
        _TimedHardBrake(lead, spec.param("trigger_time") / spec.trigger_scale, spec.param("decel"))
    ]
    vehicles = []
    for lane in range(lanes - 1):
        lk = _keys_along(layout, lane)
        vehicles += _fill_lane(
            rng, lk, _lengths(m, lk), spec.traffic.density, limit * spec.traffic.speed_factor, []
        )
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, lane_change=False),
        behaviours,
        limit,
    )


class _TimedHardBrake(HardBrake):
    """HardBreakRoute: the lead car brakes at a given time after the start."""

    def __init__(self, actor: PathActor, trigger_time: float, decel: float) -> None:
        super().__init__(actor, trigger_distance=-1.0, decel=decel, stop_time=2.5)
        self.trigger_time = trigger_time

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        if self.triggered_at is None and world.time >= self.trigger_time:
            self.trigger_distance = np.inf
        return super().step(world, dt)


def build_hazard_side_lane(spec: ScenarioSpec, two_ways: bool = False) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 240.0
    limit = spec.road.speed_limit or 13.9
    lanes = 1 if two_ways else (spec.road.lanes or 2)
    layout = _corridor_layout(spec, lanes, limit, length + 40, backward=1 if two_ways else 0)
    m = layout.map_data()
    ego_lane = lanes - 1
    keys = _keys_along(layout, ego_lane)
    route = build_route(m, spec.route_id, lane_path(m, keys, 5.0, length))
    ego = _ego_at(route, 5.0)
    path = _lane_path_points(m, keys)
    s0 = float(rng.uniform(90.0, 110.0))
    offset = -(spec.road.lane_width / 2 - 0.7)
    normals = _normals(path)
    side_path = path + offset * normals
    speed = spec.param("bicycle_speed")
    cyclists = [
        PathActor(1, ActorKind.BICYCLE, side_path, s=s0, v=speed, target_v=speed, keep_gap=False),
        PathActor(2, ActorKind.BICYCLE, side_path, s=s0 + 6.0, v=speed, target_v=speed, keep_gap=False),
    ]
    behaviours: list[Behaviour] = [
        FollowPath(cyclists),
        OvertakeZone(
            route,
            s0 - 5.0,
            s0 + 6.0,
            timeout=spec.param("timeout"),
            opposite_lane=two_ways,
            obstacles=tuple(cyclists),
        ),
    ]
    vehicles, flows = _side_traffic(spec, rng, layout, m, lanes, two_ways, limit)
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, flows=tuple(flows)),
        behaviours,
        limit,
    )


def _normals(path: np.ndarray) -> np.ndarray:
    d = np.gradient(path, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.stack([-np.sin(h), np.cos(h)], axis=1)


def _side_traffic(
    spec: ScenarioSpec,
    rng: np.random.Generator,
    layout: RoadLayout,
    m: MapData,
    lanes: int,
    two_ways: bool,
    limit: float,
) -> tuple[list[SpawnSpec], list[FlowSpec]]:
    """Traffic beside an obstacle: the oncoming lane (two-way) or the other same-direction lanes."""
    speed = limit * spec.traffic.speed_factor
    vehicles: list[SpawnSpec] = []
    flows: list[FlowSpec] = []
    if two_ways:
        back = _keys_along(layout, 0, backward=True)
        gap = spec.param("oncoming_gap")
        headway = gap / max(speed, 1.0)
        flows.append(FlowSpec(back[0], headway, speed, jitter=headway * 0.5 * spec.traffic.density))
        lens = _lengths(m, back)
        total = sum(lens)
        s = float(rng.uniform(0, gap))
        starts = np.concatenate([[0.0], np.cumsum(lens)])
        while s < total - 5:
            k = min(int(np.searchsorted(starts, s, side="right") - 1), len(back) - 1)
            vehicles.append(SpawnSpec(back[k], float(s - starts[k]), speed, speed))
            s += gap * rng.uniform(0.8, 1.2)
    else:
        for lane in range(lanes - 1):
            lk = _keys_along(layout, lane)
            vehicles += _fill_lane(rng, lk, _lengths(m, lk), spec.traffic.density, speed, [])
    return vehicles, flows


def build_construction_two_ways(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 250.0
    limit = spec.road.speed_limit or 11.1
    layout = _corridor_layout(spec, 1, limit, length + 40, backward=1)
    m = layout.map_data()
    keys = _keys_along(layout, 0)
    route = build_route(m, spec.route_id, lane_path(m, keys, 5.0, length))
    ego = _ego_at(route, 5.0)
    path = _lane_path_points(m, keys)
    s0 = float(rng.uniform(95.0, 115.0))
    zone = spec.param("zone_length")
    taper = np.linspace(s0, s0 + zone, 8)
    w = spec.road.lane_width
    props = _props_along(path, taper, list(range(20, 28)), ActorKind.CONE, lateral=-w / 2 + 0.4)
    props += _props_along(path, taper[1:-1], list(range(30, 36)), ActorKind.CONE, lateral=0.5)
    props += _props_along(path, np.array([s0 + 2.0]), [40], ActorKind.BARRIER, lateral=0.0)
    props += _props_along(path, np.array([s0 + zone / 2]), [41], ActorKind.STATIC, lateral=0.0)
    behaviours: list[Behaviour] = [
        StaticProps(props),
        OvertakeZone(route, s0 - 3.0, s0 + zone + 3.0, timeout=spec.param("timeout"), opposite_lane=True),
    ]
    vehicles, flows = _side_traffic(spec, rng, layout, m, 1, True, limit)
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, flows=tuple(flows)),
        behaviours,
        limit,
    )


def build_parking_exit(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 160.0
    limit = spec.road.speed_limit or 11.1
    lanes = spec.road.lanes or 2
    layout = _corridor_layout(spec, lanes, limit, length + 60, parking=True)
    m = layout.map_data()
    park_keys = _keys_along(layout, lanes)
    drive_keys = _keys_along(layout, lanes - 1)
    start_s = 30.0
    legs = [
        Leg(m.lane_index[park_keys[0]], start_s - EGO_REAR_AXLE_TO_CENTRE, start_s + 1.0, change_length=9.0)
    ]
    legs += lane_path(m, [k for k in drive_keys], 0.0, None)
    legs[-1] = Leg(legs[-1].lane, legs[-1].s_from, min(legs[-1].s_to, length))
    route = build_route(m, spec.route_id, legs)
    ego = _ego_at(route, 0.0)
    park_path = _lane_path_points(m, park_keys)
    gap = spec.param("gap_front")
    car = ACTOR_SIZE[ActorKind.CAR][0]
    centre = start_s + EGO_LWH[0] / 2 - EGO_REAR_AXLE_TO_CENTRE - 0.0
    stations = [centre + EGO_LWH[0] / 2 + gap + car / 2, centre - EGO_LWH[0] / 2 - 1.5 - car / 2]
    stations += [stations[0] + car + 1.5 + k * (car + 1.5) for k in range(3)]
    props = _props_along(park_path, np.array(stations), [11, 12, 13, 14, 15], ActorKind.CAR)
    speed = limit * spec.traffic.speed_factor
    headway = spec.param("flow_gap") / max(speed, 1.0)
    flows = [FlowSpec(drive_keys[0], headway, speed, jitter=headway * 0.5)]
    vehicles = []
    for lane in range(lanes):
        lk = _keys_along(layout, lane)
        vehicles += _fill_lane(
            rng, lk, _lengths(m, lk), spec.traffic.density * 0.7, speed, [(start_s - 12.0, start_s + 10.0)]
        )
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, flows=tuple(flows)),
        [StaticProps(props)],
        limit,
    )


def build_parking_crossing_pedestrian(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 200.0
    limit = spec.road.speed_limit or 11.1
    layout = _corridor_layout(spec, 1, limit, length + 40, backward=1, parking=True)
    m = layout.map_data()
    lanes = spec.road.lanes or 1
    keys = _keys_along(layout, lanes - 1)
    route = build_route(m, spec.route_id, lane_path(m, keys, 5.0, length))
    ego = _ego_at(route, 5.0)
    park_path = _lane_path_points(m, _keys_along(layout, lanes))
    s0 = float(rng.uniform(100.0, 120.0))
    car = ACTOR_SIZE[ActorKind.CAR][0]
    parked = [s0 - 3.5 - k * (car + 1.2) for k in range(4)] + [s0 + 3.5 + k * (car + 1.2) for k in range(3)]
    props = _props_along(park_path, np.array(parked), list(range(11, 18)), ActorKind.CAR)
    path = _lane_path_points(m, keys)
    normals = _normals(park_path)
    i = int(
        np.argmin(
            np.abs(np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(park_path, axis=0), axis=1))]) - s0)
        )
    )
    start = park_path[i] - normals[i] * (spec.road.lane_width / 2 + 1.0)
    end = park_path[i] + normals[i] * (spec.road.lane_width * 3.0)
    ped = PathActor(
        1, ActorKind.PEDESTRIAN, np.stack([start, end]), s=0.0, v=0.0, target_v=0.0, accel=2.0, keep_gap=False
    )
    crossing_point = path[int(np.argmin(np.linalg.norm(path - park_path[i], axis=1)))]
    behaviours: list[Behaviour] = [
        StaticProps(props),
        CrossingPedestrian(
            ped, crossing_point, spec.param("trigger_distance") * spec.trigger_scale, spec.param("walk_speed")
        ),
    ]
    back = _keys_along(layout, 0, backward=True)
    vehicles = _fill_lane(
        rng, back, _lengths(m, back), spec.traffic.density * 0.5, limit * spec.traffic.speed_factor, []
    )
    return _scene(spec, layout, route, ego, TrafficSpec(tuple(vehicles), spec.seed), behaviours, limit)


def build_yield_to_emergency(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    length = spec.road.length or 300.0
    limit = spec.road.speed_limit or 16.7
    lanes = spec.road.lanes or 3
    layout = _corridor_layout(spec, lanes, limit, length + 120)
    m = layout.map_data()
    ego_lane = min(1, lanes - 1)
    keys = _keys_along(layout, ego_lane)
    route = build_route(m, spec.route_id, lane_path(m, keys, 60.0, 60.0 + length))
    ego = _ego_at(route, 0.0)
    path = _lane_path_points(m, keys)
    ev_speed = spec.param("ev_speed")
    ev = PathActor(
        1, ActorKind.EMERGENCY, path, s=5.0, v=ev_speed * 0.6, target_v=ev_speed, accel=3.0, light_on=True
    )
    behaviours: list[Behaviour] = [EmergencyApproach(ev, route, duration=spec.param("duration"))]
    vehicles = []
    for lane in range(lanes):
        if lane == ego_lane:
            continue
        lk = _keys_along(layout, lane)
        vehicles += _fill_lane(
            rng,
            lk,
            _lengths(m, lk),
            spec.traffic.density * 0.6,
            limit * spec.traffic.speed_factor,
            [(40.0, 90.0)],
        )
    lk = _keys_along(layout, ego_lane)
    vehicles += _fill_lane(
        rng,
        lk,
        _lengths(m, lk),
        spec.traffic.density * 0.4,
        limit * spec.traffic.speed_factor,
        [(0.0, 140.0)],
    )
    return _scene(spec, layout, route, ego, TrafficSpec(tuple(vehicles), spec.seed), behaviours, limit)


def build_sequential_lane_change(spec: ScenarioSpec) -> Scene:
    rng = scene_rng(spec)
    lanes = spec.road.lanes or 3
    limit = spec.road.speed_limit or 22.0
    before = (spec.road.length or 260.0) - 100.0
    layout = highway_with_exit(
        spec.route_id,
        before,
        120.0,
        lanes=lanes,
        lane_width=max(spec.road.lane_width, 3.5),
        speed_limit=limit,
    )
    m = layout.map_data()
    spacing = (before - 40.0) / max(lanes, 1)
    legs = [Leg(m.lane_index[("c0", "c1", 0)], 5.0, 20.0)]
    for lane in range(1, lanes):
        legs.append(Leg(m.lane_index[("c0", "c1", lane)], 0.0, 20.0 + lane * spacing))
    legs[-1] = Leg(legs[-1].lane, 0.0, before)
    legs.append(Leg(m.lane_index[("c1", "c2", lanes - 1)], 0.0, 5.0))
    legs.append(Leg(m.lane_index[("c1", "c2", lanes)], 0.0, 60.0))
    legs += lane_path(m, [("c2", "x1", lanes), ("x1", "x2", 0)], 0.0, 40.0)
    route = build_route(m, spec.route_id, legs)
    ego = _ego_at(route, 0.0)
    speed = limit * spec.traffic.speed_factor
    vehicles = []
    for lane in range(lanes):
        lk = [("c0", "c1", lane), ("c1", "c2", lane), ("c2", "c3", lane)]
        vehicles += _fill_lane(
            rng,
            lk,
            _lengths(m, lk),
            spec.traffic.density * 0.6,
            speed * (1.0 - 0.08 * lane),
            [(0.0, 30.0)] if lane == 0 else [],
        )
    return _scene(
        spec, layout, route, ego, TrafficSpec(tuple(vehicles), spec.seed, lane_change=False), [], limit
    )


def _junction(spec: ScenarioSpec, limit: float) -> RoadLayout:
    return four_way_junction(
        spec.route_id,
        arm_length=110.0,
        lanes=spec.road.lanes or 1,
        lane_width=spec.road.lane_width,
        speed_limit=limit,
    )


def build_junction_left_turn(spec: ScenarioSpec) -> Scene:
    limit = spec.road.speed_limit or 11.1
    layout = _junction(spec, limit)
    m = layout.map_data()
    keys = [("o3", "i3", 0), ("i3", "i2~", 0), ("i2~", "o2~", 0)]
    route = build_route(m, spec.route_id, lane_path(m, keys, 40.0, 60.0))
    ego = _ego_at(route, 0.0)
    speed = limit * spec.traffic.speed_factor
    gap = spec.param("oncoming_gap")
    headway = gap / max(speed, 1.0)
    # One conflicting flow: highway-env does not regulate crossing flows against each other.
    flows = [FlowSpec(("o1", "i1", 0), headway, speed, destination="o3~", jitter=headway * 0.6)]
    rng = scene_rng(spec)
    vehicles = [
        SpawnSpec(("o1", "i1", 0), float(s), speed, speed, destination="o3~")
        for s in np.arange(rng.uniform(0, gap), 105.0, gap)
    ]
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec(tuple(vehicles), spec.seed, flows=tuple(flows), lane_change=False),
        [],
        limit,
    )


def build_blocked_intersection(spec: ScenarioSpec) -> Scene:
    limit = spec.road.speed_limit or 11.1
    layout = _junction(spec, limit)
    m = layout.map_data()
    keys = [("o3", "i3", 0), ("i3", "i0~", 0), ("i0~", "o0~", 0)]
    route = build_route(m, spec.route_id, lane_path(m, keys, 40.0, 70.0))
    ego = _ego_at(route, 0.0)
    path = _lane_path_points(m, keys[1:])
    turn_len = m.lanes[m.lane_index[keys[1]]].length
    blocker = PathActor(
        1, ActorKind.CAR, path, s=turn_len + spec.param("blocker_offset"), v=0.0, target_v=0.0
    )
    behaviours: list[Behaviour] = [
        Blocker(blocker, release_speed=limit * 0.8, wait_time=spec.param("wait_time"))
    ]
    speed = limit * spec.traffic.speed_factor
    flows = [
        FlowSpec(("o1", "i1", 0), 12.0 / max(spec.traffic.density, 0.1), speed, destination="o3~", jitter=3.0)
    ]
    return _scene(
        spec,
        layout,
        route,
        ego,
        TrafficSpec((), spec.seed, flows=tuple(flows), lane_change=False),
        behaviours,
        limit,
    )


SCENARIO_TYPES: dict[str, ScenarioType] = {
    t.name: t
    for t in [
        ScenarioType(
            "StaticCutIn",
            build_static_cut_in,
            {"trigger_distance": (6.0, 40.0, 22.0), "cut_speed": (2.0, 12.0, 6.0)},
            road={"lanes": (2, 5)},  # the queue stands in the lane beside the ego's
        ),
        ScenarioType(
            "HighwayCutIn",
            build_highway_cut_in,
            {"trigger_distance": (5.0, 60.0, 25.0), "speed_diff": (-8.0, 8.0, 0.0)},
            unused_road=FIXED_GEOMETRY,
        ),
        ScenarioType(
            "HardBreakRoute",
            build_hard_break,
            # headway: none (inf) starts ego and lead from rest 35 m apart; a finite one starts both
            # at speed that many seconds apart, and a short trigger_time brakes before the ego adapts.
            {"trigger_time": (0.5, 30.0, 14.0), "decel": (3.0, 9.0, 6.0), "headway": (0.3, 4.0, np.inf)},
        ),
        ScenarioType(
            "HazardAtSideLane",
            build_hazard_side_lane,
            {"bicycle_speed": (1.0, 6.0, 3.0), "timeout": (30.0, 180.0, 120.0)},
        ),
        ScenarioType(
            "HazardAtSideLaneTwoWays",
            lambda spec: build_hazard_side_lane(spec, two_ways=True),
            {
                "bicycle_speed": (1.0, 6.0, 3.0),
                "timeout": (30.0, 180.0, 120.0),
                "oncoming_gap": (15.0, 300.0, 130.0),
            },
            road={"lanes": (1, 1)},  # the hazard is placed for one lane each way
        ),
        ScenarioType(
            "ConstructionObstacleTwoWays",
            build_construction_two_ways,
            {
                "zone_length": (6.0, 30.0, 14.0),
                "timeout": (30.0, 180.0, 120.0),
                "oncoming_gap": (15.0, 300.0, 130.0),
            },
            road={"lanes": (1, 1)},  # the zone is placed for one lane each way
        ),
        ScenarioType(
            "ParkingExit",
            build_parking_exit,
            {"gap_front": (4.0, 10.0, 5.5), "flow_gap": (20.0, 200.0, 60.0)},
        ),
        ScenarioType(
            "ParkingCrossingPedestrian",
            build_parking_crossing_pedestrian,
            {"trigger_distance": (8.0, 50.0, 22.0), "walk_speed": (0.6, 3.0, 1.4)},
        ),
        ScenarioType(
            "YieldToEmergencyVehicle",
            build_yield_to_emergency,
            {"ev_speed": (12.0, 30.0, 22.0), "duration": (10.0, 60.0, 25.0)},
        ),
        # The exit starts 100 m before the route's end; the lane changes need more than 20 m before it.
        ScenarioType(
            "SequentialLaneChange",
            build_sequential_lane_change,
            {},
            road={"length": (125.0, 400.0)},
            unused_road=frozenset({"curve_radius"}),  # a straight highway with its exit
        ),
        ScenarioType(
            "NonSignalizedJunctionLeftTurn",
            build_junction_left_turn,
            {"oncoming_gap": (10.0, 200.0, 80.0)},
            unused_road=FIXED_GEOMETRY,
        ),
        ScenarioType(
            "BlockedIntersection",
            build_blocked_intersection,
            {"blocker_offset": (-6.0, 15.0, 4.0), "wait_time": (1.0, 20.0, 4.0)},
            road={"lanes": (1, 1)},  # the route turns right from lane 0, the outermost only with one lane
            unused_road=FIXED_GEOMETRY,
        ),
    ]
}


def build(spec: ScenarioSpec) -> Scene:
    """The Scene of a validated ScenarioSpec."""
    return SCENARIO_TYPES[spec.type].builder(spec)


# Types that need the SUMO backend (signalised junctions, pedestrians on crossings).
from scenarios.signalized import SIGNALIZED_TYPES  # noqa: E402

SCENARIO_TYPES.update({t.name: t for t in SIGNALIZED_TYPES})
