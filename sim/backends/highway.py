"""highway-env traffic backend.

Background vehicles are highway-env IDM/MOBIL vehicles on highway-env lanes made from the same
primitives as our MapData. The ego and scripted actors are written into highway-env each tick, so
the traffic reacts to them.

Stock highway-env's `Road` costs O(N^2) per tick: every neighbour query projects every vehicle
onto the lane, collisions are checked over all pairs and each vehicle's lane is searched over the
whole network. `IndexedRoad` keeps the same IDM/MOBIL decisions but answers neighbour queries from
a per-tick index of vehicles sorted by station on each lane, runs highway-env's collision handling
only for pairs whose swept bounding circles can touch (found by one vectorised distance test over all
pairs, not a Python loop), and updates lanes by looking at the current lane's neighbours first.
"""

from __future__ import annotations

import bisect
import logging
import math

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from sim.backends.base import PlacedActor, SpawnSpec, TrafficSpec
from sim.geometry import box_corners, boxes_overlap
from sim.roads import Arc, LaneKind, LaneSpec, MapData, RoadLayout
from sim.types import ACTOR_SIZE, ActorArray, ActorKind, EgoState, LightState

log = logging.getLogger(__name__)


def to_highway_lane(spec: LaneSpec) -> AbstractLane:
    """The highway-env lane for one of our lane primitives (identical geometry)."""
    shape = spec.shape
    forbidden = spec.kind == LaneKind.PARKING
    if isinstance(shape, Arc):
        start_phase = shape.start_phase
        return CircularLane(
            shape.centre,
            shape.radius,
            start_phase,
            start_phase + shape.angle,
            clockwise=shape.angle > 0,
            width=spec.width,
            line_types=spec.line_types,
            forbidden=forbidden,
            speed_limit=spec.speed_limit,
            priority=spec.priority,
        )
    end = shape.position(np.array([shape.length]))[0]
    return StraightLane(
        np.asarray(shape.start, dtype=float),
        end,
        width=spec.width,
        line_types=spec.line_types,
        forbidden=forbidden,
        speed_limit=spec.speed_limit,
        priority=spec.priority,
    )


def build_network(layout: RoadLayout) -> RoadNetwork:
    network = RoadNetwork()
    for spec in sorted(layout.specs, key=lambda s: s.key):
        network.add_lane(spec.start_node, spec.end_node, to_highway_lane(spec))
    return network


class PlacedVehicle(Vehicle):
    """A vehicle whose state the Simulation writes (ego or scripted actor); it never acts itself."""

    def act(self, action: dict | str | None = None) -> None:
        return None

    def step(self, dt: float) -> None:
        return None


def lane_coordinates(lane: AbstractLane, x: float, y: float) -> tuple[float, float]:
    """highway-env's `local_coordinates` on plain floats (the numpy version dominates a tick)."""
    if isinstance(lane, StraightLane):
        dx, dy = x - lane.start[0], y - lane.start[1]
        ux, uy = lane.direction[0], lane.direction[1]
        return dx * ux + dy * uy, -dx * uy + dy * ux
    if isinstance(lane, CircularLane):
        dx, dy = x - lane.center[0], y - lane.center[1]
        phi = math.atan2(dy, dx)
        phi = lane.start_phase + (phi - lane.start_phase + math.pi) % (2 * math.pi) - math.pi
        r = math.hypot(dx, dy)
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (lane.radius - r)
    s, lat = lane.local_coordinates(np.array([x, y]))
    return float(s), float(lat)


def lane_heading(lane: AbstractLane, s: float) -> float:
    if isinstance(lane, StraightLane):
        return float(lane.heading)
    if isinstance(lane, CircularLane):
        return lane.direction * s / lane.radius + lane.start_phase + math.pi / 2 * lane.direction
    return float(lane.heading_at(s))


def _not_zero(x: float, eps: float = 1e-2) -> float:
    if abs(x) > eps:
        return x
    return eps if x >= 0 else -eps


def _clip(x: float, low: float, high: float) -> float:
    return low if x < low else high if x > high else x


class IndexedIDMVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle with its per-tick arithmetic on floats.

    The decisions are highway-env's own (IDM acceleration, MOBIL lane changes, the pursuit steering
    controller, the kinematic step); only numpy calls on scalars are replaced by `math`, and the
    lane update looks at nearby lanes before the whole network.
    """

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = _clip(
            self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE
        )
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(self, front, rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front, rear))
        self.action = {"steering": steering, "acceleration": _clip(acceleration, -self.ACC_MAX, self.ACC_MAX)}

    def acceleration(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, rear_vehicle: Vehicle = None
    ) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0.0
        target = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            target = _clip(target, 0, ego_vehicle.lane.speed_limit)
        speed = ego_vehicle.speed
        acceleration = self.COMFORT_ACC_MAX * (1 - (max(speed, 0) / abs(_not_zero(target))) ** self.DELTA)
        if front_vehicle:
            lane = ego_vehicle.lane
            s_front = lane_coordinates(lane, front_vehicle.position[0], front_vehicle.position[1])[0]
            s_self = lane_coordinates(lane, ego_vehicle.position[0], ego_vehicle.position[1])[0]
            d = s_front - s_self
            h = ego_vehicle.heading
            fs, fh = front_vehicle.speed, front_vehicle.heading
            dv = (speed * math.cos(h) - fs * math.cos(fh)) * math.cos(h) + (
                speed * math.sin(h) - fs * math.sin(fh)
            ) * math.sin(h)
            ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
            d_star = self.DISTANCE_WANTED + speed * self.TIME_WANTED + speed * dv / (2 * math.sqrt(ab))
            acceleration -= self.COMFORT_ACC_MAX * (d_star / _not_zero(d)) ** 2
        return acceleration

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        lane = self.road.network.get_lane(target_lane_index)
        s, lat = lane_coordinates(lane, self.position[0], self.position[1])
        future_heading = lane_heading(lane, s + self.speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * lat
        heading_command = math.asin(_clip(lateral_speed_command / _not_zero(self.speed), -1, 1))
        heading_ref = future_heading + _clip(heading_command, -math.pi / 4, math.pi / 4)
        error = (heading_ref - self.heading + math.pi) % (2 * math.pi) - math.pi
        heading_rate_command = self.KP_HEADING * error
        slip = math.asin(_clip(self.LENGTH / 2 / _not_zero(self.speed) * heading_rate_command, -1, 1))
        return _clip(math.atan(2 * math.tan(slip)), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)

    def step(self, dt: float) -> None:
        self.timer += dt
        self.clip_actions()
        delta_f = self.action["steering"]
        beta = math.atan(0.5 * math.tan(delta_f))
        h = self.heading + beta
        self.position = self.position + np.array(
            [self.speed * math.cos(h) * dt, self.speed * math.sin(h) * dt]
        )
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading += self.speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed += self.action["acceleration"] * dt
        self.on_state_update()

    def follow_road(self) -> None:
        lane = self.road.network.get_lane(self.target_lane_index)
        if (
            lane_coordinates(lane, self.position[0], self.position[1])[0]
            > lane.length - AbstractLane.VEHICLE_LENGTH / 2
        ):
            super().follow_road()

    def on_state_update(self) -> None:
        road = self.road
        if road is None:
            return
        index = road.nearby_lane_index(self)  # type: ignore[attr-defined]
        if index is None:
            index = road.network.get_closest_lane_index(self.position, self.heading)
        self.lane_index = index
        self.lane = road.network.get_lane(index)


class IndexedRoad(Road):
    """highway-env Road with indexed neighbour queries and local collision checks."""

    def __init__(self, network: RoadNetwork, np_random: np.random.RandomState) -> None:
        super().__init__(network=network, vehicles=[], road_objects=[], np_random=np_random)
        self._lane_cache: dict[LaneIndex, tuple[list[float], list[Vehicle], np.ndarray]] = {}
        self._positions = np.zeros((0, 2))
        self._entities: list[Vehicle] = []
        self._rows: dict[int, int] = {}
        self._lanes = {}
        for _from, tos in network.graph.items():
            for _to, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    self._lanes[(_from, _to, i)] = lane
        self._nearby: dict[LaneIndex, list[LaneIndex]] = {
            index: self._nearby_lanes(index) for index in self._lanes
        }

    def _nearby_lanes(self, index: LaneIndex) -> list[LaneIndex]:
        _from, _to, i = index
        nearby = [index]
        nearby += [(_from, _to, j) for j in range(len(self.network.graph[_from][_to])) if j != i]
        nearby += [
            (_to, nxt, j) for nxt, lanes in self.network.graph.get(_to, {}).items() for j in range(len(lanes))
        ]
        return nearby

    def nearby_lane_index(self, vehicle: Vehicle) -> LaneIndex | None:
        """The closest lane among the vehicle's lane, its siblings and successors, if it is on one.

        "Closest" is highway-env's `distance_with_heading` (|lateral| + length excess + heading term).
        """
        current = getattr(vehicle, "lane_index", None)
        if current is None or current not in self._nearby:
            return None
        x, y = vehicle.position[0], vehicle.position[1]
        best, best_d = None, math.inf
        for index in self._nearby[current]:
            lane = self._lanes[index]
            s, lat = lane_coordinates(lane, x, y)
            if abs(lat) > lane.width_at(s) / 2 or not -Vehicle.LENGTH <= s < lane.length + Vehicle.LENGTH:
                continue
            angle = abs((vehicle.heading - lane_heading(lane, s) + math.pi) % (2 * math.pi) - math.pi)
            d = abs(lat) + max(s - lane.length, 0) + max(0 - s, 0) + 1.0 * angle
            if d < best_d:
                best, best_d = index, d
        return best

    def refresh_index(self) -> None:
        """Snapshot positions; the lane index is rebuilt lazily per lane during this tick."""
        self._entities = self.vehicles + self.objects
        self._positions = (
            np.array([v.position for v in self._entities]) if self._entities else np.zeros((0, 2))
        )
        self._rows = {id(v): i for i, v in enumerate(self._entities)}
        self._lane_cache = {}

    def _lane_entries(self, lane_index: LaneIndex) -> tuple[list[float], list[Vehicle], np.ndarray]:
        """The lane's entities sorted by station, their stations, and every entity's station on the
        lane (by its row in the snapshot)."""
        cached = self._lane_cache.get(lane_index)
        if cached is not None:
            return cached
        lane = self._lanes[lane_index]
        s, lat = _local_coordinates(lane, self._positions)
        on = (
            (np.abs(lat) <= lane.width / 2 + 1.0)
            & (s >= -Vehicle.LENGTH)
            & (s < lane.length + Vehicle.LENGTH)
        )
        idx = np.flatnonzero(on)
        order = idx[np.argsort(s[idx], kind="stable")]
        stations = [float(s[i]) for i in order]
        entities = [self._entities[i] for i in order]
        entry = (stations, entities, s)
        self._lane_cache[lane_index] = entry
        return entry

    def neighbour_vehicles(
        self, vehicle: Vehicle, lane_index: LaneIndex = None
    ) -> tuple[Vehicle | None, Vehicle | None]:
        lane_index = lane_index or vehicle.lane_index
        if not lane_index or lane_index not in self._lanes:
            return None, None
        stations, entities, every_station = self._lane_entries(lane_index)
        row = self._rows.get(id(vehicle))
        if row is None:
            s = self._lanes[lane_index].local_coordinates(vehicle.position)[0]
        else:
            s = float(every_station[row])
        pos = bisect.bisect_left(stations, s)
        front = rear = None
        j = pos
        while j < len(entities) and entities[j] is vehicle:
            j += 1
        if j < len(entities):
            front = entities[j]
        k = pos - 1
        while k >= 0 and entities[k] is vehicle:
            k -= 1
        if k >= 0:
            rear = entities[k]
        return front, rear

    def act(self) -> None:
        self.refresh_index()
        for vehicle in self.vehicles:
            vehicle.act()

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        entities = self.vehicles + self.objects
        if len(entities) < 2:
            return
        # Broad phase over all pairs in numpy, then highway-env's own collision handling (with its
        # constant-velocity look-ahead) only for pairs whose swept boxes overlap.
        pos = np.array([e.position for e in entities])
        speed = np.array([abs(getattr(e, "speed", 0.0)) for e in entities])
        reach = np.array([e.diagonal / 2 for e in entities]) + speed * dt
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
        pairs = np.argwhere(np.triu(d < reach[:, None] + reach[None], k=1))
        pairs = pairs[pairs[:, 0] < len(self.vehicles)]
        if len(pairs) == 0:
            return
        heading = np.array([e.heading for e in entities])
        length = np.array([e.LENGTH for e in entities]) + 2 * speed * dt
        width = np.array([e.WIDTH for e in entities])
        corners = box_corners(pos, heading, length, width)
        touching = boxes_overlap(corners[pairs[:, 0]], corners[pairs[:, 1]])
        for i, j in pairs[touching]:
            entities[i].handle_collisions(entities[j], dt)


def _local_coordinates(lane: AbstractLane, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised highway-env `local_coordinates` for straight and circular lanes."""
    if isinstance(lane, StraightLane):
        delta = xy - lane.start
        return delta @ lane.direction, delta @ lane.direction_lateral
    if isinstance(lane, CircularLane):
        delta = xy - lane.center
        phi = np.arctan2(delta[:, 1], delta[:, 0])
        phi = lane.start_phase + (phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi
        r = np.linalg.norm(delta, axis=1)
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (lane.radius - r)
    coords = [lane.local_coordinates(p) for p in xy]
    return np.array([c[0] for c in coords]), np.array([c[1] for c in coords])


class HighwayEnvBackend:
    """TrafficBackend on highway-env."""

    def __init__(self) -> None:
        self.road: IndexedRoad | None = None
        self._map: MapData | None = None
        self._kind: dict[int, ActorKind] = {}
        self._ids: dict[int, int] = {}  # python id(vehicle) -> actor id
        self._placed: dict[int, PlacedVehicle] = {}
        self._placed_meta: dict[int, PlacedActor] = {}
        self._next_id = 1000

    def reset(self, layout: RoadLayout, map_data: MapData, traffic: TrafficSpec, ego: EgoState) -> None:
        if traffic.pedestrians or traffic.signals is not None:
            raise ValueError("highway-env models neither pedestrians nor traffic lights: use backend 'sumo'")
        self._map = map_data
        self.road = IndexedRoad(build_network(layout), np.random.RandomState(traffic.seed))
        self._kind, self._ids, self._placed, self._placed_meta = {}, {}, {}, {}
        self._next_id = 1000
        self._traffic = traffic
        self._time = 0.0
        self._flow_rng = np.random.default_rng(traffic.seed)
        self._flow_next = [f.start + self._flow_rng.uniform(0, f.jitter) for f in traffic.flows]
        for spawn in traffic.vehicles:
            self._spawn(spawn)

    def _spawn(self, spawn: SpawnSpec) -> None:
        assert self.road is not None
        lane = self.road.network.get_lane(spawn.lane)
        vehicle = IndexedIDMVehicle(
            self.road,
            lane.position(spawn.station, 0.0),
            heading=lane.heading_at(spawn.station),
            speed=spawn.speed,
            target_lane_index=spawn.lane,
            target_speed=spawn.target_speed,
            enable_lane_change=self._traffic.lane_change,
        )
        vehicle.lane_index = spawn.lane
        vehicle.lane = lane
        length, width, _ = ACTOR_SIZE[spawn.kind]
        vehicle.LENGTH, vehicle.WIDTH = length, width
        vehicle.diagonal = float(np.hypot(length, width))
        vehicle.randomize_behavior()
        if spawn.destination is not None:
            vehicle.plan_route_to(spawn.destination)
        self.road.vehicles.append(vehicle)
        self._register(vehicle, spawn.kind)

    def _run_flows(self, dt: float) -> None:
        assert self.road is not None
        self._time += dt
        for k, flow in enumerate(self._traffic.flows):
            if self._time < self._flow_next[k] or self._time > flow.stop:
                continue
            lane = self.road.network.get_lane(flow.lane)
            entry = lane.position(0.0, 0.0)
            clear = all(np.linalg.norm(v.position - entry) > 12.0 for v in self.road.vehicles)
            if clear:
                self._spawn(SpawnSpec(flow.lane, 0.0, flow.speed, flow.speed, flow.kind, flow.destination))
                self._flow_next[k] = self._time + flow.headway + self._flow_rng.uniform(0, flow.jitter)

    def _register(self, vehicle: Vehicle, kind: ActorKind, actor_id: int | None = None) -> int:
        if actor_id is None:
            actor_id = self._next_id
            self._next_id += 1
        self._ids[id(vehicle)] = actor_id
        self._kind[actor_id] = kind
        return actor_id

    def place(self, actors: list[PlacedActor]) -> None:
        assert self.road is not None
        seen = set()
        for actor in actors:
            seen.add(actor.id)
            vehicle = self._placed.get(actor.id)
            if vehicle is None:
                vehicle = PlacedVehicle(self.road, np.array([actor.x, actor.y]), actor.yaw, actor.speed)
                vehicle.LENGTH, vehicle.WIDTH = actor.lwh[0], actor.lwh[1]
                vehicle.diagonal = float(np.hypot(actor.lwh[0], actor.lwh[1]))
                vehicle.lane_index = self.road.network.get_closest_lane_index(vehicle.position, actor.yaw)
                vehicle.lane = self.road.network.get_lane(vehicle.lane_index)
                self.road.vehicles.append(vehicle)
                self._placed[actor.id] = vehicle
                self._register(vehicle, actor.kind, actor.id)
            vehicle.position = np.array([actor.x, actor.y], dtype=float)
            vehicle.heading = actor.yaw
            vehicle.speed = actor.speed
            index = self.road.nearby_lane_index(vehicle)
            if index is None:
                index = self.road.network.get_closest_lane_index(vehicle.position, vehicle.heading)
            vehicle.lane_index = index
            vehicle.lane = self.road.network.get_lane(index)
            self._placed_meta[actor.id] = actor
        for actor_id in [a for a in self._placed if a not in seen]:
            vehicle = self._placed.pop(actor_id)
            self.road.vehicles.remove(vehicle)
            self._placed_meta.pop(actor_id)

    def step(self, dt: float) -> None:
        assert self.road is not None
        self.road.act()
        self.road.step(dt)
        self._despawn_finished()
        self._run_flows(dt)

    def _despawn_finished(self) -> None:
        """Remove background vehicles that drove past the end of a dead-end lane."""
        assert self.road is not None
        graph = self.road.network.graph
        keep = []
        for v in self.road.vehicles:
            if isinstance(v, PlacedVehicle):
                keep.append(v)
                continue
            _, _to, _ = v.lane_index
            if (
                not graph.get(_to)
                and lane_coordinates(v.lane, v.position[0], v.position[1])[0] > v.lane.length + 5.0
            ):
                continue
            keep.append(v)
        self.road.vehicles = keep

    def actors(self) -> ActorArray:
        assert self.road is not None
        vehicles = [v for v in self.road.vehicles if self._ids.get(id(v), 0) != 0]
        n = len(vehicles)
        ids = np.array([self._ids[id(v)] for v in vehicles], dtype=np.int64)
        kinds = np.array([int(self._kind[i]) for i in ids], dtype=np.int8)
        pos = np.array([v.position for v in vehicles]).reshape(n, 2)
        yaw = np.array([v.heading for v in vehicles], dtype=np.float64)
        speed = np.array([v.speed for v in vehicles], dtype=np.float64)
        lwh = np.zeros((n, 3))
        light = np.zeros(n, dtype=bool)
        for k, (v, actor_id) in enumerate(zip(vehicles, ids, strict=True)):
            meta = self._placed_meta.get(int(actor_id))
            if meta is not None:
                lwh[k] = meta.lwh
                light[k] = meta.light_on
            else:
                lwh[k] = (v.LENGTH, v.WIDTH, ACTOR_SIZE[ActorKind(kinds[k])][2])
        xyz = np.concatenate([pos, lwh[:, 2:3] / 2], axis=1)
        velocity = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        order = np.argsort(ids, kind="stable")
        return ActorArray(
            id=ids[order],
            kind=kinds[order],
            xyz=xyz[order],
            yaw=yaw[order],
            lwh=lwh[order],
            velocity=velocity[order],
            valid=np.ones(n, dtype=bool),
            light_on=light[order],
        )

    def lights(self) -> np.ndarray:
        assert self._map is not None
        return np.full(len(self._map.stop_lines), int(LightState.OFF), dtype=np.int8)

    def close(self) -> None:
        self.road = None
