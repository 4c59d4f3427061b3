"""Infraction monitors: Bench2Drive's route criteria evaluated on our WorldState, tick by tick.

Each criterion of Bench2Drive's RouteScenario (scenario_runner `atomic_criteria.py`, the leaderboard's
`route_scenario.py` and `timer.py`) is one small class here with the same thresholds, windows and
order of checks; `RouteMonitor` owns them, is updated once per 20 Hz tick and turns their events into
the route record. The ego's location is its bounding-box centre (CARLA's vehicle location). Where a
criterion relies on CARLA's map API, the MapData equivalent is used: lanes of kind DRIVING or
JUNCTION are CARLA's Driving lanes, PARKING its Parking lanes, the junction boxes its junctions.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from eval.infractions import (
    CRASH_REASONS,
    INFRACTION_KEYS,
    ROUND_DIGITS,
    ROUTE_TIMEOUT_MESSAGE,
    SCENARIO_EVENT_MESSAGES,
    FailureReason,
    Infraction,
    RouteMeta,
    blocked_message,
    collision_message,
    empty_infractions,
    min_speed_message,
    outside_lanes_message,
    record_skeleton,
    red_light_message,
    route_deviation_message,
    stop_message,
)
from eval.scoring import route_scores, route_status
from sim.geometry import box_corners, boxes_overlap, wrap_angle
from sim.roads import LaneKind, MapData
from sim.route import Route
from sim.types import DT, EGO_LWH, ActorKind, EgoState, LightState, WorldState

logger = logging.getLogger(__name__)

# Bench2Drive's ScenarioManager raises TickRuntimeError once a route passes 4000 ticks.
TICK_LIMIT = 4000
EGO_HALF_LENGTH = EGO_LWH[0] / 2
_EGO_HALF_DIAGONAL = math.hypot(EGO_LWH[0] / 2, EGO_LWH[1] / 2)
_DRIVING_KINDS = frozenset({LaneKind.DRIVING, LaneKind.JUNCTION})
_PARKING_KINDS = frozenset({LaneKind.PARKING})
_IS_VEHICLE = np.array([ActorKind(k).is_vehicle for k in range(len(ActorKind))])
_CARLA_TYPE = tuple(ActorKind(k).carla_type for k in range(len(ActorKind)))


class RouteEnd(enum.Enum):
    """Why a route ends."""

    COMPLETED = "completed"
    ROUTE_DEVIATION = FailureReason.ROUTE_DEVIATION.value
    BLOCKED = FailureReason.BLOCKED.value
    ROUTE_TIMEOUT = FailureReason.ROUTE_TIMEOUT.value
    TICK_RUNTIME = FailureReason.TICK_RUNTIME.value


def _carla(xy: np.ndarray) -> tuple[float, float, float]:
    """A world point (2,) as CARLA's (x, y, z): y to the right, on the ground."""
    return float(xy[0]), -float(xy[1]), 0.0


def _angle_deg(a: float, b: float) -> float:
    """Absolute angle between two headings, 0..180 degrees."""
    return abs(math.degrees(float(wrap_angle(a - b))))


def _segments_intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> bool:
    """Whether closed segments p1-p2 and q1-q2 share a point (shapely's `intersects`)."""

    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    def on_segment(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> bool:
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and on_segment(q1, q2, p1))
        or (d2 == 0 and on_segment(q1, q2, p2))
        or (d3 == 0 and on_segment(p1, p2, q1))
        or (d4 == 0 and on_segment(p1, p2, q2))
    )


def junction_completion(route: Route, map_data: MapData) -> float | None:
    """ability_benchmark.py's junction threshold: (index of the first junction waypoint + 1 + 8) over
    the waypoint count, or None when the route never enters a junction lane."""
    in_junction = np.array([map_data.lanes[int(lane)].kind == LaneKind.JUNCTION for lane in route.lanes])
    if not in_junction.any():
        return None
    count = int(np.argmax(in_junction)) + 1
    return (count + 8) / len(route.waypoints)


# --------------------------------------------------------------------------------------------
# Shared per-tick context


@dataclass(frozen=True)
class _LanePoint:
    """The nearest point of a lane's centreline: lane index, distance, heading and station there."""

    lane: int
    distance: float
    heading: float
    station: float


class _SegmentGrid:
    """Segment indices bucketed by the square cells their bounding boxes touch."""

    CELL = 10.0

    def __init__(self, a: np.ndarray, b: np.ndarray, segments: np.ndarray) -> None:
        self.segments = segments
        low = np.floor(np.minimum(a[segments], b[segments]) / self.CELL).astype(np.int64)
        high = np.floor(np.maximum(a[segments], b[segments]) / self.CELL).astype(np.int64)
        cells: dict[tuple[int, int], list[int]] = {}
        for seg, (x0, y0), (x1, y1) in zip(segments.tolist(), low.tolist(), high.tolist(), strict=True):
            for cx in range(x0, x1 + 1):
                for cy in range(y0, y1 + 1):
                    cells.setdefault((cx, cy), []).append(seg)
        self._cells = {key: np.array(value, dtype=np.int64) for key, value in cells.items()}

    def near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices (repeats included) of the segments in the cells within `radius` of xy, a
        superset of those within `radius`."""
        x0, y0 = (int(v) for v in np.floor((xy - radius) / self.CELL))
        x1, y1 = (int(v) for v in np.floor((xy + radius) / self.CELL))
        found = [
            self._cells[(cx, cy)]
            for cx in range(x0, x1 + 1)
            for cy in range(y0, y1 + 1)
            if (cx, cy) in self._cells
        ]
        return np.sort(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)


class _LaneIndex:
    """All lane centreline segments of a map, for nearest-lane queries of one point at a time.

    Queries look at the segments of the grid cells around the point first and fall back to all
    segments only when none of those lies within SEARCH_RADIUS, so the answer (ties going to the
    lowest segment index) is the same as a search over every segment.
    """

    SEARCH_RADIUS = 10.0

    def __init__(self, map_data: MapData) -> None:
        self.map = map_data
        starts, ends, lane_ids, stations = [], [], [], []
        for i, lane in enumerate(map_data.lanes):
            starts.append(lane.points[:-1])
            ends.append(lane.points[1:])
            lane_ids.append(np.full(len(lane.points) - 1, i))
            stations.append(lane.stations[:-1])
        self.a = np.concatenate(starts)
        b = np.concatenate(ends)
        self.ab = b - self.a
        self.length2 = np.maximum(np.einsum("mk,mk->m", self.ab, self.ab), 1e-12)
        self.lane = np.concatenate(lane_ids)
        self.station = np.concatenate(stations)
        self.heading = np.arctan2(self.ab[:, 1], self.ab[:, 0])
        kinds = np.array([lane.kind for lane in map_data.lanes])[self.lane]
        self._grids: dict[str, _SegmentGrid | None] = {}
        for name, group in (("driving", _DRIVING_KINDS), ("parking", _PARKING_KINDS)):
            segments = np.flatnonzero(np.isin(kinds, [int(k) for k in group]))
            self._grids[name] = _SegmentGrid(self.a, b, segments) if len(segments) else None
        boxes = [(polygon.min(axis=0), polygon.max(axis=0)) for polygon in map_data.junctions]
        self._junction_low = np.array([low for low, _ in boxes]).reshape(-1, 2)
        self._junction_high = np.array([high for _, high in boxes]).reshape(-1, 2)

    def in_junction(self, xy: np.ndarray) -> bool:
        """Whether xy lies in a junction box (the polygon test only near one)."""
        near = np.all((self._junction_low <= xy) & (xy <= self._junction_high), axis=1)
        return bool(near.any() and self.map.in_junction(xy[None])[0])

    def _closest(self, xy: np.ndarray, segments: np.ndarray) -> _LanePoint:
        rel = xy[None] - self.a[segments]
        ab = self.ab[segments]
        t = np.clip(np.einsum("mk,mk->m", rel, ab) / self.length2[segments], 0.0, 1.0)
        diff = rel - t[:, None] * ab
        dist = np.hypot(diff[:, 0], diff[:, 1])
        k = int(np.argmin(dist))
        seg = int(segments[k])
        return _LanePoint(
            lane=int(self.lane[seg]),
            distance=float(dist[k]),
            heading=float(self.heading[seg]),
            station=float(self.station[seg] + t[k] * math.sqrt(self.length2[seg])),
        )

    def nearest(self, xy: np.ndarray, kinds: str) -> _LanePoint | None:
        """The nearest lane of `kinds` ('driving' or 'parking') to the point xy (2,), None if the map
        has no such lane."""
        grid = self._grids[kinds]
        if grid is None:
            return None
        candidates = grid.near(xy, self.SEARCH_RADIUS)
        if len(candidates):
            hit = self._closest(xy, candidates)
            if hit.distance <= self.SEARCH_RADIUS:
                return hit
        return self._closest(xy, grid.segments)

    def point_along(self, lane: int, station: float) -> tuple[np.ndarray, float] | None:
        """Centreline point (2,) and heading at `station` of `lane`, following first successors past
        its end (CARLA's waypoint.next); None past a lane without successors."""
        current = self.map.lanes[lane]
        while station > current.length:
            if not current.successors:
                return None
            station -= current.length
            current = self.map.lanes[current.successors[0]]
        x = float(np.interp(station, current.stations, current.points[:, 0]))
        y = float(np.interp(station, current.stations, current.points[:, 1]))
        k = int(np.searchsorted(current.stations, station, side="right")) - 1
        return np.array([x, y]), float(current.headings[min(max(k, 0), len(current.headings) - 1)])


@dataclass(frozen=True)
class _Tick:
    """One WorldState as the criteria see it: the ego's box centre, heading, speed magnitude."""

    world: WorldState
    lanes: _LaneIndex

    @property
    def time(self) -> float:
        return self.world.time

    @property
    def ego(self) -> EgoState:
        return self.world.ego

    @cached_property
    def location(self) -> np.ndarray:
        return self.world.ego.box_centre

    @cached_property
    def forward(self) -> np.ndarray:
        return np.array([math.cos(self.world.ego.yaw), math.sin(self.world.ego.yaw)])

    @property
    def speed(self) -> float:
        return abs(self.world.ego.speed)

    @cached_property
    def driving(self) -> _LanePoint | None:
        return self.lanes.nearest(self.location, "driving")

    @cached_property
    def parking(self) -> _LanePoint | None:
        return self.lanes.nearest(self.location, "parking")

    @cached_property
    def in_junction(self) -> bool:
        return self.lanes.in_junction(self.location)


class _RouteTrack:
    """The route's waypoints with their forward vectors and accumulated metres. The per-tick window
    checks use plain floats: a handful of waypoints a call, where numpy's overhead dominates."""

    def __init__(self, route: Route) -> None:
        self.points = route.waypoints
        self.accum = route.stations
        self.size = len(route.waypoints)
        self._xy = route.waypoints.tolist()
        self._forward = np.stack([np.cos(route.headings), np.sin(route.headings)], axis=1).tolist()

    def passed(self, location: np.ndarray, start: int, stop: int) -> list[int]:
        """Indices in [start, stop) whose waypoint the location is past (dot product > 0), ascending."""
        lx, ly = float(location[0]), float(location[1])
        out = []
        for i in range(start, min(stop, self.size)):
            (px, py), (fx, fy) = self._xy[i], self._forward[i]
            if (lx - px) * fx + (ly - py) * fy > 0:
                out.append(i)
        return out

    def distance(self, i: int, j: int) -> float:
        (xi, yi), (xj, yj) = self._xy[i], self._xy[j]
        return math.hypot(xj - xi, yj - yi)


# --------------------------------------------------------------------------------------------
# The criteria


class RouteCompletionMonitor:
    """RouteCompletionTest: progress over waypoints passed, a window of 2 ahead; complete (100) once
    progress > 99 % and the ego is within 10 m of the goal."""

    WINDOW = 2
    DISTANCE_THRESHOLD = 10.0
    PERCENTAGE_THRESHOLD = 99.0

    def __init__(self, track: _RouteTrack) -> None:
        self._track = track
        self._percent = track.accum / track.accum[-1] * 100
        self.index = 0
        self.value = 0.0
        self.completed = False

    def update(self, tick: _Tick) -> None:
        if self.completed:
            return
        passed = self._track.passed(tick.location, self.index, self.index + self.WINDOW + 1)
        if passed:
            self.index = passed[-1]
            self.value = float(self._percent[self.index])
        self.value = round(self.value, 2)
        goal = self._track.points[-1] - tick.location
        if self.value > self.PERCENTAGE_THRESHOLD and math.hypot(goal[0], goal[1]) < self.DISTANCE_THRESHOLD:
            self.completed = True
            self.value = 100.0


class OutsideRouteLanesMonitor:
    """OutsideRouteLanesTest: metres of route completed while outside driving/parking lanes (centre
    more than half a lane width + 0.5 m from the nearest one) or on a lane opposing the route.

    The wrong-direction check is skipped inside junction boxes and while `world.wrong_lane_allowed`
    (Bench2Drive's AC_SwitchWrongDirectionTest). CARLA detects it statefully from jumps of the lane
    direction; here the nearest driving lane's heading is compared with the route's at the current
    waypoint, more than 120 degrees apart being the opposite direction.
    """

    ALLOWED_OUT_DISTANCE = 0.5
    MAX_VEHICLE_ANGLE = 120.0
    WINDOW = 3

    def __init__(self, track: _RouteTrack, route: Route) -> None:
        self._track = track
        self._headings = route.headings
        self.index = 0
        self.total_distance = 0.0
        self.wrong_distance = 0.0

    def _outside_lanes(self, tick: _Tick) -> bool:
        driving, parking = tick.driving, tick.parking
        # Bench2Drive takes the parking lane on a tie (driving_distance >= parking_distance).
        if parking is not None and (driving is None or driving.distance >= parking.distance):
            best = parking
        elif driving is not None:
            best = driving
        else:
            return True
        width = tick.lanes.map.lanes[best.lane].width
        return best.distance > width / 2 + self.ALLOWED_OUT_DISTANCE

    def _wrong_lane(self, tick: _Tick) -> bool:
        if tick.driving is None or tick.in_junction:
            return False
        return _angle_deg(tick.driving.heading, float(self._headings[self.index])) > self.MAX_VEHICLE_ANGLE

    def update(self, tick: _Tick) -> None:
        off = self._outside_lanes(tick) or (self._wrong_lane(tick) and not tick.world.wrong_lane_allowed)
        for index in self._track.passed(tick.location, self.index + 1, self.index + self.WINDOW + 1):
            step = self._track.distance(self.index, index)
            self.total_distance += step
            if off:
                self.wrong_distance += step
            self.index = index

    @property
    def percentage(self) -> float | None:
        if not self.wrong_distance:
            return None
        return self.wrong_distance / self.total_distance * 100

    def messages(self) -> list[str]:
        pct = self.percentage
        return [] if pct is None else [outside_lanes_message(self.wrong_distance, pct)]


class CollisionMonitor:
    """CollisionTest on oriented boxes: a contact counts unless it is with the last actor counted in
    the last 5 s, within 5 m of the last counted collision, or the ego moves slower than 0.1 m/s.
    Contacts of one tick are taken in actor id order (CARLA's sensor reports them one by one)."""

    COLLISION_RADIUS = 5.0
    MAX_ID_TIME = 5.0
    EPSILON = 0.1

    def __init__(self) -> None:
        self.events: dict[str, list[str]] = {
            Infraction.COLLISIONS_LAYOUT.value: [],
            Infraction.COLLISIONS_VEHICLE.value: [],
            Infraction.COLLISIONS_PEDESTRIAN.value: [],
        }
        self._last_id: int | None = None
        self._last_time = 0.0
        self._last_location: np.ndarray | None = None

    @staticmethod
    def contacts(ego: EgoState, world: WorldState) -> np.ndarray:
        """Indices into world.actors of the actors whose box overlaps the ego's, in id order."""
        actors = world.actors
        if len(actors) == 0:
            return np.zeros(0, dtype=np.int64)
        centre = ego.box_centre
        offset = actors.xyz[:, :2] - centre
        reach = _EGO_HALF_DIAGONAL + np.hypot(actors.lwh[:, 0], actors.lwh[:, 1]) / 2
        near = np.flatnonzero(actors.valid & (np.hypot(offset[:, 0], offset[:, 1]) <= reach))
        if len(near) == 0:
            return near
        ego_box = box_corners(
            centre[None], np.array([ego.yaw]), np.array([EGO_LWH[0]]), np.array([EGO_LWH[1]])
        )[0]
        boxes = box_corners(actors.xyz[near, :2], actors.yaw[near], actors.lwh[near, 0], actors.lwh[near, 1])
        hit = near[boxes_overlap(ego_box, boxes)]
        return hit[np.argsort(actors.id[hit], kind="stable")]

    def update(self, tick: _Tick) -> None:
        actors = tick.world.actors
        location = tick.location
        for i in self.contacts(tick.ego, tick.world):
            actor_id = int(actors.id[i])
            if self._last_id == actor_id:
                continue
            if (
                self._last_location is not None
                and self._distance(location, self._last_location) <= self.COLLISION_RADIUS
            ):
                continue
            if tick.speed < self.EPSILON:
                continue
            self._last_time = tick.time
            self._last_location = location
            self._last_id = actor_id
            type_id = _CARLA_TYPE[int(actors.kind[i])]
            if "static" in type_id or "traffic" in type_id:
                key = Infraction.COLLISIONS_LAYOUT.value
            elif "vehicle" in type_id:
                key = Infraction.COLLISIONS_VEHICLE.value
            elif "walker" in type_id:
                key = Infraction.COLLISIONS_PEDESTRIAN.value
            else:
                continue
            self.events[key].append(collision_message(type_id, actor_id, *_carla(location)))
        # CollisionTest.update, after the sensor callbacks of the tick.
        if (
            self._last_location is not None
            and self._distance(location, self._last_location) > self.COLLISION_RADIUS
        ):
            self._last_location = None
        if self._last_id is not None and tick.time - self._last_time > self.MAX_ID_TIME:
            self._last_id = None

    @staticmethod
    def _distance(a: np.ndarray, b: np.ndarray) -> float:
        return math.hypot(float(a[0] - b[0]), float(a[1] - b[1]))


@dataclass(frozen=True)
class _SignalLine:
    """A signalised stop line: its index, lane, midpoint, lane direction and the ends of the line
    widened to 0.6 lane widths each side of the midpoint."""

    index: int
    lane: int
    centre: np.ndarray
    direction: np.ndarray
    left: np.ndarray
    right: np.ndarray


class RedLightMonitor:
    """RunningRedLightTest: a segment behind the ego (0.8 half-lengths to one half-length + 1 m back
    from its centre) crosses the stop line, widened to 0.6 lane widths each side, of a red signal
    within 15 m, while heading along that lane with the segment's far end on it. The same light is
    not counted twice in a row. The light's id is the stop line's index in map.stop_lines and its
    location the stop line's midpoint."""

    DISTANCE_LIGHT = 15.0

    def __init__(self, map_data: MapData) -> None:
        self._lines: list[_SignalLine] = []
        for i, stop in enumerate(map_data.stop_lines):
            if not stop.signal:
                continue
            lane = map_data.lanes[stop.lane]
            heading = float(lane.headings[-1])
            direction = np.array([math.cos(heading), math.sin(heading)])
            normal = np.array([-direction[1], direction[0]]) * 0.6 * lane.width
            centre = stop.segment.mean(axis=0)
            self._lines.append(_SignalLine(i, stop.lane, centre, direction, centre + normal, centre - normal))
        self.events: list[str] = []
        self._last_light: int | None = None

    def update(self, tick: _Tick) -> None:
        if not self._lines:
            return
        lights = tick.world.lights
        location, forward = tick.location, tick.forward
        tail_close = location - 0.8 * EGO_HALF_LENGTH * forward
        tail_far = location - (EGO_HALF_LENGTH + 1.0) * forward
        for line in self._lines:
            if self._last_light == line.index:
                continue
            if math.hypot(*(line.centre - location)) > self.DISTANCE_LIGHT:
                continue
            if int(lights[line.index]) != LightState.RED:
                continue
            if float(forward @ line.direction) <= 0:
                continue
            if not _segments_intersect(tail_close, tail_far, line.left, line.right):
                continue
            tail_lane = tick.lanes.nearest(tail_far, "driving")
            if tail_lane is None or tail_lane.lane != line.lane:
                continue
            self.events.append(red_light_message(line.index, *_carla(line.centre)))
            self._last_light = line.index


@dataclass(frozen=True)
class _StopArea:
    """A stop sign's trigger area: the stop line's index, the area's centre and heading, its half
    extents (along, across) and the sign's location (the line's midpoint)."""

    index: int
    centre: np.ndarray
    heading: float
    half: np.ndarray
    location: np.ndarray


class StopSignMonitor:
    """RunningStopTest: once a stop's trigger area holds one of the ego's lane points (its projection
    on the nearest driving lane and 8 more every 0.5 m ahead, the first within 4 m of the area), the
    ego must drop below 0.1 m/s before the area stops holding any of them.

    The map has no trigger volumes: each stop line with a stop sign gets one on its lane, covering
    the last 4 m before the line at the lane's width (scaled by 1.2 as CARLA's check does), oriented
    with the lane. The stop's id is its index in map.stop_lines, its location the line's midpoint.
    """

    PROXIMITY_THRESHOLD = 4.0
    SPEED_THRESHOLD = 0.1
    WAYPOINT_STEP = 0.5
    TRIGGER_HALF_LENGTH = 2.0
    BOX_MULTIPLIER = 1.2
    BACKWARDS_DOT = -0.17

    def __init__(self, map_data: MapData) -> None:
        self._stops: list[_StopArea] = []
        for i, stop in enumerate(map_data.stop_lines):
            if not stop.stop_sign:
                continue
            lane = map_data.lanes[stop.lane]
            heading = float(lane.headings[-1])
            direction = np.array([math.cos(heading), math.sin(heading)])
            centre = lane.points[-1] - direction * self.TRIGGER_HALF_LENGTH
            half = np.array([self.TRIGGER_HALF_LENGTH, lane.width / 2]) * self.BOX_MULTIPLIER
            self._stops.append(_StopArea(i, centre, heading, half, stop.segment.mean(axis=0)))
        self.events: list[str] = []
        self._target: _StopArea | None = None
        self._stop_completed = False
        self._last_failed: int | None = None

    def _lane_points(self, tick: _Tick) -> list[tuple[np.ndarray, float]]:
        start = tick.driving
        if start is None:
            return []
        points = []
        for k in range(int(self.PROXIMITY_THRESHOLD / self.WAYPOINT_STEP) + 1):
            point = tick.lanes.point_along(start.lane, start.station + k * self.WAYPOINT_STEP)
            if point is None:
                break
            points.append(point)
        return points

    def _affected(self, points: list[tuple[np.ndarray, float]], stop: _StopArea) -> bool:
        if not points or math.hypot(*(stop.centre - points[0][0])) > self.PROXIMITY_THRESHOLD:
            return False
        c, s = math.cos(stop.heading), math.sin(stop.heading)
        for point, _ in points:
            dx, dy = point - stop.centre
            along, across = c * dx + s * dy, -s * dx + c * dy
            if abs(along) < stop.half[0] and abs(across) < stop.half[1]:
                return True
        return False

    def _scan(self, tick: _Tick, points: list[tuple[np.ndarray, float]]) -> _StopArea | None:
        if not points or tick.ego.speed < self.BACKWARDS_DOT:
            return None
        lane_heading = points[0][1]
        if math.cos(tick.ego.yaw - lane_heading) < self.BACKWARDS_DOT:
            return None
        return next((stop for stop in self._stops if self._affected(points, stop)), None)

    def update(self, tick: _Tick) -> None:
        if not self._stops:
            return
        points = self._lane_points(tick)
        if self._target is None:
            self._target = self._scan(tick, points)
            return
        if not self._stop_completed and tick.speed < self.SPEED_THRESHOLD:
            self._stop_completed = True
        if not self._affected(points, self._target):
            target = self._target
            if not self._stop_completed and self._last_failed != target.index:
                self.events.append(stop_message(target.index, *_carla(target.location)))
                self._last_failed = target.index
            self._target = None
            self._stop_completed = False


class MinSpeedMonitor:
    """MinimumSpeedRouteTest: the route is cut into 20 checkpoints by distance; at each, the ego's
    mean speed as a % of the mean speed of all background vehicles (valid vehicles no behaviour
    scripts), over the ticks that had any; 100 for a checkpoint without traffic. The last
    checkpoint is recorded at the end if the ego got past 95 % of the route."""

    WINDOW = 2
    CHECKPOINTS = 20

    def __init__(self, track: _RouteTrack) -> None:
        self._track = track
        self._checkpoint_dist = float(track.accum[-1]) / self.CHECKPOINTS
        self._index = 0
        self._current_dist = 0.0
        self._mean_speed = 0.0
        self._actor_speed = 0.0
        self._points = 0
        self.events: list[str] = []

    def _checkpoint(self) -> None:
        if self._points > 0 and self._mean_speed:
            value: float = round(
                self._actor_speed / self._points / (self._mean_speed / self._points) * 100, 2
            )
        else:
            value = 100
        self.events.append(min_speed_message(value))

    def update(self, tick: _Tick) -> None:
        passed = self._track.passed(tick.location, self._index, self._index + self.WINDOW + 1)
        if passed:
            self._index = passed[-1]
        if float(self._track.accum[self._index]) - self._current_dist > self._checkpoint_dist:
            self._checkpoint()
            self._current_dist = float(self._track.accum[self._index])
            self._mean_speed = self._actor_speed = 0.0
            self._points = 0
        actors = tick.world.actors
        if len(actors) == 0:
            return
        background = actors.valid & _IS_VEHICLE[actors.kind] & ~np.isin(actors.id, tick.world.scripted_ids)
        if not background.any():
            return
        speeds = np.hypot(actors.velocity[background, 0], actors.velocity[background, 1])
        self._mean_speed += math.fsum(speeds.tolist()) / len(speeds)
        self._actor_speed += tick.speed
        self._points += 1

    def terminate(self) -> None:
        if float(self._track.accum[self._index]) / float(self._track.accum[-1]) > 0.95:
            self._checkpoint()


class RouteDeviationMonitor:
    """InRouteTest: fails when the nearest waypoint in a window of 5 ahead is 30 m away or more, or
    when the route driven 15 m or more off it exceeds 30 % of the route length."""

    WINDOW = 5
    OFFROAD_MAX = 30.0
    OFFROAD_MIN = 15.0
    MAX_ROUTE_PERCENTAGE = 30.0

    def __init__(self, track: _RouteTrack) -> None:
        self._track = track
        self._index = 0
        self._out_distance = 0.0
        self._in_safe_route = True
        self.events: list[str] = []

    @property
    def failed(self) -> bool:
        return bool(self.events)

    def update(self, tick: _Tick) -> None:
        if self.failed:
            return
        stop = min(self._index + self.WINDOW + 1, self._track.size)
        rel = self._track.points[self._index : stop] - tick.location
        distances = np.hypot(rel[:, 0], rel[:, 1])
        # The last of equal distances wins (`<=` in the source).
        closest = self._index + len(distances) - 1 - int(np.argmin(distances[::-1]))
        shortest = float(distances[closest - self._index])
        off_route = True
        if shortest < self.OFFROAD_MAX:
            off_route = False
            self._in_safe_route = shortest < self.OFFROAD_MIN
        if closest != self._index:
            if not self._in_safe_route:
                self._out_distance += float(self._track.accum[closest] - self._track.accum[self._index])
                if 100 * self._out_distance / float(self._track.accum[-1]) > self.MAX_ROUTE_PERCENTAGE:
                    off_route = True
            self._index = closest
        if off_route:
            self.events.append(route_deviation_message(*_carla(tick.location)))


class BlockedMonitor:
    """ActorBlockedTest: fails once the ego has been slower than 0.1 m/s for more than 60 s."""

    MIN_SPEED = 0.1
    MAX_TIME = 60.0

    def __init__(self) -> None:
        self._last_valid: float | None = None
        self.events: list[str] = []

    @property
    def failed(self) -> bool:
        return bool(self.events)

    def update(self, tick: _Tick) -> None:
        if self.failed:
            return
        if tick.speed < self.MIN_SPEED and self._last_valid is not None:
            if tick.time - self._last_valid > self.MAX_TIME:
                self.events.append(blocked_message(*_carla(tick.location)))
        else:
            self._last_valid = tick.time


class RouteTimeoutMonitor:
    """RouteTimeoutBehavior: 300 s, plus for every metre of progress (waypoints passed, window of 3)
    the time it takes at 10 % of the speed limit of the lane of the waypoint reached."""

    MIN_TIMEOUT = 300.0
    TIMEOUT_ROUTE_PERC = 10.0
    WINDOW = 3

    def __init__(self, track: _RouteTrack, route: Route, map_data: MapData) -> None:
        self._track = track
        self._limits = np.array([map_data.lanes[int(lane)].speed_limit for lane in route.lanes])
        self._index = 0
        self._start: float | None = None
        self.timeout_value = self.MIN_TIMEOUT
        self.timed_out = False

    def update(self, tick: _Tick) -> None:
        if self._start is None:
            self._start = tick.time
        passed = self._track.passed(tick.location, self._index, self._index + self.WINDOW + 1)
        if passed and passed[-1] > self._index:
            new = passed[-1]
            distance = float(self._track.accum[new] - self._track.accum[self._index])
            self.timeout_value += distance / (float(self._limits[new]) * self.TIMEOUT_ROUTE_PERC / 100)
            self._index = new
        if tick.time - self._start > self.timeout_value:
            self.timed_out = True


class ScenarioEventMonitor:
    """Infractions the scripted behaviours detect themselves (WorldState.events: scenario timeouts,
    failing to yield to an emergency vehicle), passed through; an empty message becomes
    Bench2Drive's."""

    def __init__(self) -> None:
        self.events: dict[str, list[str]] = {key: [] for key in SCENARIO_EVENT_MESSAGES}

    def update(self, tick: _Tick) -> None:
        for event in tick.world.events:
            if event.key not in SCENARIO_EVENT_MESSAGES:
                raise ValueError(
                    f"scenario event key {event.key!r} is not one of {sorted(SCENARIO_EVENT_MESSAGES)}"
                )
            self.events[event.key].append(event.message or SCENARIO_EVENT_MESSAGES[event.key])


def _r(value: float) -> float:
    """Rounded for the log; + 0.0 turns -0.0 into 0.0."""
    return round(float(value), 6) + 0.0


def metric_frame(ego: EgoState) -> dict[str, list[float]]:
    """One entry of metric_info.json as CARLA reports the ego: x forward, y right, z up; world-frame
    acceleration (m/s^2) and angular velocity (deg/s); rotation [roll, pitch, yaw] in degrees; the
    location is the box centre."""
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    ax = ego.accel * c - ego.lat_accel * s
    ay = ego.accel * s + ego.lat_accel * c
    centre = ego.box_centre
    return {
        "acceleration": [_r(ax), _r(-ay), 0.0],
        "angular_velocity": [0.0, 0.0, _r(-math.degrees(ego.yaw_rate))],
        "forward_vector": [_r(c), _r(-s), 0.0],
        "right_vector": [_r(s), _r(c), 0.0],
        "location": [_r(centre[0]), _r(-centre[1]), 0.0],
        "rotation": [0.0, 0.0, _r(-math.degrees(float(wrap_angle(ego.yaw))))],
    }


# --------------------------------------------------------------------------------------------
# The route


class RouteMonitor:
    """All criteria of one route. Call `update(world)` every simulation tick until `done`, then
    `finish(...)` once for the RouteRecord; `metric_info` is the ego log for metric_info.json."""

    def __init__(self, route: Route, map_data: MapData, meta: RouteMeta) -> None:
        if len(route.waypoints) < 2 or route.length <= 0:
            raise ValueError(f"route {route.route_id} is too short to monitor")
        self.route = route
        self.map = map_data
        self.meta = meta
        self._lanes = _LaneIndex(map_data)
        track = _RouteTrack(route)
        self.completion = RouteCompletionMonitor(track)
        self.outside_lanes = OutsideRouteLanesMonitor(track, route)
        self.collisions = CollisionMonitor()
        self.red_lights = RedLightMonitor(map_data)
        self.stop_signs = StopSignMonitor(map_data)
        self.min_speed = MinSpeedMonitor(track)
        self.deviation = RouteDeviationMonitor(track)
        self.blocked = BlockedMonitor()
        self.timeout = RouteTimeoutMonitor(track, route, map_data)
        self.scenario_events = ScenarioEventMonitor()
        # Bench2Drive's criteria order: completion, outside lanes, collisions, red light, stop,
        # min speed, in route, blocked; then the route timeout behaviour.
        self._criteria: Sequence[Any] = (
            self.completion,
            self.outside_lanes,
            self.collisions,
            self.red_lights,
            self.stop_signs,
            self.min_speed,
            self.deviation,
            self.blocked,
            self.timeout,
            self.scenario_events,
        )
        self._log: dict[str, dict[str, list[float]]] = {}
        self.ticks = 0
        self._end: RouteEnd | None = None
        self._finished = False

    def update(self, world: WorldState) -> None:
        """Advance every criterion by one tick."""
        if self._end is not None:
            raise RuntimeError(f"route {self.route.route_id} already ended ({self._end.value})")
        if self.map.stop_lines and len(world.lights) != len(self.map.stop_lines):
            raise ValueError(
                f"world.lights has {len(world.lights)} states for {len(self.map.stop_lines)} stop lines"
            )
        tick = _Tick(world, self._lanes)
        for criterion in self._criteria:
            criterion.update(tick)
        self._log[str(self.ticks)] = metric_frame(world.ego)
        self.ticks += 1
        if self.completion.completed:
            self._end = RouteEnd.COMPLETED
        elif self.deviation.failed:
            self._end = RouteEnd.ROUTE_DEVIATION
        elif self.blocked.failed:
            self._end = RouteEnd.BLOCKED
        elif self.timeout.timed_out:
            self._end = RouteEnd.ROUTE_TIMEOUT
        elif self.ticks >= TICK_LIMIT:
            self._end = RouteEnd.TICK_RUNTIME

    @property
    def done(self) -> bool:
        return self._end is not None

    @property
    def end_reason(self) -> RouteEnd | None:
        return self._end

    @property
    def metric_info(self) -> dict[str, dict[str, list[float]]]:
        """The ego log keyed by tick ("0", "1", ...), Bench2Drive's metric_info.json content."""
        return self._log

    def infractions(self) -> dict[str, list[str]]:
        """The infraction messages so far, by record key."""
        infractions = empty_infractions()
        for key, messages in self.collisions.events.items():
            infractions[key] = list(messages)
        infractions[Infraction.RED_LIGHT.value] = list(self.red_lights.events)
        infractions[Infraction.STOP_INFRACTION.value] = list(self.stop_signs.events)
        infractions[Infraction.OUTSIDE_ROUTE_LANES.value] = self.outside_lanes.messages()
        infractions[Infraction.MIN_SPEED_INFRACTIONS.value] = list(self.min_speed.events)
        for key, messages in self.scenario_events.events.items():
            infractions[key] = list(messages)
        infractions[Infraction.ROUTE_DEV.value] = list(self.deviation.events)
        infractions[Infraction.VEHICLE_BLOCKED.value] = list(self.blocked.events)
        if self.timeout.timed_out:
            infractions[Infraction.ROUTE_TIMEOUT.value] = [ROUTE_TIMEOUT_MESSAGE]
        return infractions

    def running_score(self) -> float:
        """The route's score_composed if it ended now (0..100), for rewards and live displays."""
        scores = route_scores(self.completion.value, self.infractions(), self.outside_lanes.percentage)
        return float(scores["score_composed"])

    def finish(self, duration_system: float, crash_reason: str | None = None) -> dict[str, Any]:
        """The RouteRecord. crash_reason: set when the runner stopped the route itself (one of
        `eval.infractions.CRASH_REASONS`, e.g. 'Agent crashed')."""
        if self._finished:
            raise RuntimeError(f"route {self.route.route_id} was already finished")
        if crash_reason is not None and crash_reason not in CRASH_REASONS:
            raise ValueError(f"crash_reason {crash_reason!r} is not one of {sorted(CRASH_REASONS)}")
        self._finished = True
        self.min_speed.terminate()
        infractions = self.infractions()
        # The status reason: the crash, overridden by a timeout, then by a deviation or a block.
        failure = crash_reason
        if failure is None and self._end is RouteEnd.TICK_RUNTIME:
            failure = FailureReason.TICK_RUNTIME.value
        if self.timeout.timed_out:
            failure = FailureReason.ROUTE_TIMEOUT.value
        if self.deviation.failed:
            failure = FailureReason.ROUTE_DEVIATION.value
        if self.blocked.failed:
            failure = FailureReason.BLOCKED.value
        score_route = self.completion.value
        num_infractions = sum(len(infractions[key]) for key in INFRACTION_KEYS)
        # CARLA's game clock has run one more tick when the tick limit raises.
        game_ticks = self.ticks + 1 if self._end is RouteEnd.TICK_RUNTIME else self.ticks
        record = record_skeleton(self.meta)
        record["status"] = route_status(score_route, num_infractions, failure)
        record["num_infractions"] = num_infractions
        record["infractions"] = infractions
        record["scores"] = route_scores(score_route, infractions, self.outside_lanes.percentage)
        record["meta"] = {
            "route_length": round(self.route.length, ROUND_DIGITS),
            "duration_game": round(game_ticks * DT, ROUND_DIGITS),
            "duration_system": round(duration_system, ROUND_DIGITS),
        }
        if self.meta.spec_sha256 is not None:
            record["meta"]["spec_sha256"] = self.meta.spec_sha256
        # What the abilities need beyond Bench2Drive's fields, so `sparc-sim report` scores as the run did.
        record["meta"]["scenario_type"] = self.meta.scenario_type
        if self.meta.junction_completion is not None:
            record["meta"]["junction_completion"] = self.meta.junction_completion
        logger.info(
            "route %s: %s, DS %.2f", self.route.route_id, record["status"], record["scores"]["score_composed"]
        )
        return record
