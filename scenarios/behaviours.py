"""Scripted behaviours, backend-independent: each moves its own actors along paths every tick.

A behaviour is triggered by the ego's distance along the route to a point, or by time, and then
acts (cut in, brake, cross, approach from behind, leave). Actors follow a path with a simple
longitudinal controller that, where asked, keeps an IDM gap to whatever is ahead on the path (the
ego included), so a scripted car brakes for the ego instead of driving through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.backends.base import PlacedActor
from sim.geometry import resample_polyline
from sim.route import Route
from sim.types import ACTOR_SIZE, EGO_LWH, ActorKind, ScenarioEvent, WorldState

PATH_STEP = 0.5


@dataclass
class PathActor:
    """An actor moving along a polyline path (K, 2) at station `s` with speed `v`."""

    id: int
    kind: ActorKind
    path: np.ndarray
    s: float = 0.0
    v: float = 0.0
    target_v: float = 0.0
    accel: float = 2.5
    decel: float = 4.0
    keep_gap: bool = True
    light_on: bool = False
    lwh: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stations: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if self.lwh == (0.0, 0.0, 0.0):
            self.lwh = ACTOR_SIZE[self.kind]
        self.set_path(self.path, self.s)

    def set_path(self, path: np.ndarray, s: float = 0.0) -> None:
        self.path = resample_polyline(np.asarray(path, dtype=float), PATH_STEP)
        d = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.stations = np.concatenate([[0.0], np.cumsum(d)])
        self.s = s

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def pose(self) -> tuple[float, float, float]:
        s = min(max(self.s, 0.0), self.length)
        x = float(np.interp(s, self.stations, self.path[:, 0]))
        y = float(np.interp(s, self.stations, self.path[:, 1]))
        i = min(int(np.searchsorted(self.stations, s, side="right")), len(self.path) - 1)
        i = max(i, 1)
        d = self.path[i] - self.path[i - 1]
        return x, y, float(np.arctan2(d[1], d[0]))

    def gap_ahead(self, world: WorldState, horizon: float = 60.0) -> tuple[float, float]:
        """Free distance along the path to the nearest body ahead and that body's speed."""
        x, y, yaw = self.pose()
        centres = [world.ego.box_centre]
        lengths = [EGO_LWH[0]]
        speeds = [world.ego.speed]
        others = world.actors
        mask = others.id != self.id
        if np.any(mask):
            centres += list(others.xyz[mask, :2])
            lengths += list(others.lwh[mask, 0])
            speeds += list(others.speed[mask])
        c = np.asarray(centres)
        near = np.linalg.norm(c - np.array([x, y]), axis=1) < horizon
        if not np.any(near):
            return np.inf, 0.0
        ahead_path = self.path[self.stations >= self.s]
        ahead_s = self.stations[self.stations >= self.s]
        if len(ahead_path) < 2:
            return np.inf, 0.0
        best, best_v = np.inf, 0.0
        for k in np.flatnonzero(near):
            d = np.linalg.norm(ahead_path - c[k], axis=1)
            j = int(np.argmin(d))
            if d[j] < (self.lwh[1] + 2.0) / 2 + 0.6:
                gap = ahead_s[j] - self.s - (self.lwh[0] + lengths[k]) / 2
                if 0.0 < ahead_s[j] - self.s and gap < best:
                    best, best_v = gap, float(speeds[k])
        return best, best_v

    def advance(self, world: WorldState, dt: float) -> None:
        """IDM towards target_v; a target of 0 brakes at `decel` to a stop."""
        if self.target_v > 0:
            free = 1.0 - (self.v / self.target_v) ** 4
            a = self.accel * free
            if self.keep_gap:
                gap, v_lead = self.gap_ahead(world)
                if np.isfinite(gap):
                    dv = self.v - v_lead
                    desired = 2.0 + self.v * 1.0 + self.v * dv / (2 * np.sqrt(self.accel * self.decel))
                    a = self.accel * (free - (max(desired, 0.0) / max(gap, 0.1)) ** 2)
        else:
            a = -self.decel
        a = float(np.clip(a, -2 * self.decel, self.accel))
        self.v = max(0.0, self.v + a * dt)
        self.s = min(self.s + self.v * dt, self.length)

    @property
    def finished(self) -> bool:
        """A moving actor that reached the end of its path leaves the scene (as CARLA's
        scenarios destroy their actors) instead of standing there at its last speed."""
        return self.s >= self.length and self.target_v > 0

    def placed(self) -> list[PlacedActor]:
        """The actor as placed in the world: one entry, or none once it has left."""
        if self.finished:
            return []
        x, y, yaw = self.pose()
        return [PlacedActor(self.id, self.kind, x, y, yaw, self.v, self.lwh, self.light_on)]


def ego_station(route: Route, world: WorldState) -> float:
    """Distance along the route of the waypoint nearest the ego."""
    d = np.linalg.norm(route.waypoints - world.ego.xy, axis=1)
    return float(route.stations[int(np.argmin(d))])


def lane_change_path(from_path: np.ndarray, s_from: float, to_path: np.ndarray, length: float) -> np.ndarray:
    """A path that leaves `from_path` at station s_from and blends into `to_path` over `length`."""
    f = resample_polyline(from_path, PATH_STEP)
    fs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(f, axis=0), axis=1))])
    start = np.array([np.interp(s_from, fs, f[:, 0]), np.interp(s_from, fs, f[:, 1])])
    t = resample_polyline(to_path, PATH_STEP)
    ts = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(t, axis=0), axis=1))])
    j0 = float(ts[int(np.argmin(np.linalg.norm(t - start, axis=1)))])
    u = np.linspace(0.0, 1.0, max(3, int(length / PATH_STEP)))
    w = u * u * (3 - 2 * u)
    s_t = j0 + u * length
    s_f = s_from + u * length
    on_t = np.stack([np.interp(s_t, ts, t[:, 0]), np.interp(s_t, ts, t[:, 1])], axis=1)
    on_f = np.stack([np.interp(s_f, fs, f[:, 0]), np.interp(s_f, fs, f[:, 1])], axis=1)
    blend = (1 - w)[:, None] * on_f + w[:, None] * on_t
    rest = t[ts > j0 + length]
    return np.concatenate([blend, rest])


class _Base:
    def __init__(self) -> None:
        self._events: list[ScenarioEvent] = []

    def drain_events(self) -> list[ScenarioEvent]:
        events, self._events = self._events, []
        return events

    @property
    def wrong_lane_allowed(self) -> bool:
        return False


class StaticProps(_Base):
    """Parked cars, cones, barriers, static obstacles: placed every tick, never move."""

    def __init__(self, props: list[PlacedActor]) -> None:
        super().__init__()
        self.props = props

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        return list(self.props)


class FollowPath(_Base):
    """Actors that just drive their paths (slow cyclists, a lead car) with a gap controller."""

    def __init__(self, actors: list[PathActor]) -> None:
        super().__init__()
        self.actors = actors

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        for actor in self.actors:
            if dt > 0:
                actor.advance(world, dt)
        return [p for a in self.actors for p in a.placed()]


class CutIn(_Base):
    """A car in the next lane cuts into the ego's lane in front of it.

    Triggered when the ego's route station comes within `trigger_distance` behind the car's
    route station. The car then changes onto `target_path` over `change_length` metres and
    drives at `cut_speed`. Static cut-in: the car starts in a standing queue (speed 0).
    """

    def __init__(
        self,
        actor: PathActor,
        route: Route,
        target_path: np.ndarray,
        trigger_distance: float,
        cut_speed: float,
        change_length: float = 12.0,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.route = route
        self.target_path = target_path
        self.trigger_distance = trigger_distance
        self.cut_speed = cut_speed
        self.change_length = change_length
        self.triggered_at: float | None = None

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        if self.triggered_at is None:
            x, y, _ = a.pose()
            actor_s = float(
                self.route.stations[self.route.nearest_index(np.array([x, y]), 0, len(self.route.waypoints))]
            )
            if actor_s - ego_station(self.route, world) <= self.trigger_distance:
                self.triggered_at = world.time
                a.set_path(lane_change_path(a.path, a.s, self.target_path, self.change_length), 0.0)
                a.target_v = self.cut_speed
                a.accel = 3.0
                a.keep_gap = False
        elif a.s > self.change_length:
            a.keep_gap = True
        if dt > 0:
            a.advance(world, dt)
        return a.placed()


class RampMerge(_Base):
    """A car waits on an on-ramp until the ego's route station passes `release_station`, then
    accelerates to `merge_speed` and, `change_at` metres along its path (on the acceleration
    lane), changes into the ego's lane `target_path` (HighwayCutIn)."""

    def __init__(
        self,
        actor: PathActor,
        route: Route,
        target_path: np.ndarray,
        release_station: float,
        merge_speed: float,
        change_at: float,
        change_length: float = 12.0,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.route = route
        self.target_path = target_path
        self.release_station = release_station
        self.merge_speed = merge_speed
        self.change_at = change_at
        self.change_length = change_length
        self.released_at: float | None = None
        self.merged = False

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        if self.released_at is None and ego_station(self.route, world) >= self.release_station:
            self.released_at = world.time
            a.target_v = self.merge_speed
            a.accel = 3.5
            a.keep_gap = False
        if self.released_at is not None and not self.merged and a.s >= self.change_at:
            self.merged = True
            a.set_path(lane_change_path(a.path, a.s, self.target_path, self.change_length), 0.0)
            a.keep_gap = True
        if dt > 0:
            a.advance(world, dt)
        return a.placed()


class HardBrake(_Base):
    """A lead car ahead of the ego brakes at `decel` when the ego is within `trigger_distance` of it,
    stands for `stop_time` seconds, then drives on."""

    def __init__(
        self, actor: PathActor, trigger_distance: float, decel: float, stop_time: float = 4.0
    ) -> None:
        super().__init__()
        self.actor = actor
        self.trigger_distance = trigger_distance
        self.decel = decel
        self.stop_time = stop_time
        self.cruise = actor.target_v
        self.triggered_at: float | None = None
        self.stopped_at: float | None = None

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        x, y, _ = a.pose()
        gap = float(np.linalg.norm(np.array([x, y]) - world.ego.box_centre))
        if self.triggered_at is None and gap <= self.trigger_distance:
            self.triggered_at = world.time
            a.target_v = 0.0
            a.decel = self.decel
            a.keep_gap = False
        if self.triggered_at is not None and self.stopped_at is None and a.v <= 0.01:
            self.stopped_at = world.time
        if self.stopped_at is not None and world.time - self.stopped_at >= self.stop_time:
            a.target_v = self.cruise
            a.keep_gap = True
        if dt > 0:
            a.advance(world, dt)
        return a.placed()


class CrossingPedestrian(_Base):
    """A pedestrian waits at the start of its path and walks it once the ego is within
    `trigger_distance` (straight-line distance from the ego to the crossing point)."""

    def __init__(
        self, actor: PathActor, crossing_point: np.ndarray, trigger_distance: float, speed: float
    ) -> None:
        super().__init__()
        self.actor = actor
        self.crossing_point = crossing_point
        self.trigger_distance = trigger_distance
        self.speed = speed
        self.triggered_at: float | None = None

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        if (
            self.triggered_at is None
            and np.linalg.norm(world.ego.box_centre - self.crossing_point) <= self.trigger_distance
        ):
            self.triggered_at = world.time
            a.target_v = self.speed
        if dt > 0:
            a.advance(world, dt)
        return a.placed()


class EmergencyApproach(_Base):
    """An emergency vehicle with its light bar on closes fast from behind in the ego's lane.

    Like Bench2Drive's YieldToEmergencyVehicleTest, the ego fails to yield when the emergency
    vehicle is still not ahead of it at the end of the scenario (`duration` seconds after the
    vehicle appears).
    """

    def __init__(self, actor: PathActor, route: Route, duration: float) -> None:
        super().__init__()
        self.actor = actor
        self.route = route
        self.duration = duration
        self.start: float | None = None
        self.judged = False

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        if self.start is None:
            self.start = world.time
        if dt > 0:
            a.advance(world, dt)
        if not self.judged and world.time - self.start >= self.duration:
            self.judged = True
            x, y, yaw = a.pose()
            rel = world.ego.box_centre - np.array([x, y])
            ahead = float(np.dot(rel, [np.cos(yaw), np.sin(yaw)])) < 0
            if not ahead:
                self._events.append(
                    ScenarioEvent(
                        "yield_emergency_vehicle_infractions",
                        "Agent failed to yield to an emergency vehicle",
                        (float(world.ego.x), float(world.ego.y)),
                    )
                )
        return a.placed()


class OvertakeZone(_Base):
    """An obstacle zone on the route between stations `s_start` and `s_end`.

    The ego may use the opposite lane from `allow_before` metres before the zone until
    `allow_after` metres past it (CARLA's SwitchWrongDirectionTest). When the ego has not got past
    the zone `timeout` seconds after reaching it, the scenario times out (ScenarioTimeoutTest).
    """

    def __init__(
        self,
        route: Route,
        s_start: float,
        s_end: float,
        timeout: float,
        opposite_lane: bool,
        allow_before: float = 40.0,
        allow_after: float = 25.0,
        obstacles: tuple[PathActor, ...] = (),
    ) -> None:
        super().__init__()
        self.route = route
        self.s_start, self.s_end = s_start, s_end
        self.obstacles = obstacles  # moving obstacles (cyclists) carry the zone's end with them
        self.timeout = timeout
        self.opposite_lane = opposite_lane
        self.allow_before, self.allow_after = allow_before, allow_after
        self._allowed = False
        self.reached_at: float | None = None
        self.timed_out = False

    @property
    def wrong_lane_allowed(self) -> bool:
        return self._allowed

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        s = ego_station(self.route, world)
        for actor in self.obstacles:
            if not actor.finished:
                x, y, _ = actor.pose()
                k = self.route.nearest_index(np.array([x, y]), 0, len(self.route.waypoints))
                self.s_end = max(self.s_end, float(self.route.stations[k]) + actor.lwh[0] / 2)
        self._allowed = (
            self.opposite_lane and self.s_start - self.allow_before <= s <= self.s_end + self.allow_after
        )
        if self.reached_at is None and s >= self.s_start - 15.0:
            self.reached_at = world.time
        if self.reached_at is not None and not self.timed_out and s < self.s_end:
            if world.time - self.reached_at > self.timeout:
                self.timed_out = True
                self._events.append(
                    ScenarioEvent(
                        "scenario_timeouts",
                        "Agent timed out a scenario",
                        (float(world.ego.x), float(world.ego.y)),
                    )
                )
        return []


class Blocker(_Base):
    """A vehicle stopped on the ego's path; it drives off once the ego has waited behind it
    (stopped within `wait_distance` for `wait_time` seconds) or after `max_block` seconds."""

    def __init__(
        self,
        actor: PathActor,
        release_speed: float,
        wait_distance: float = 15.0,
        wait_time: float = 3.0,
        max_block: float = 40.0,
    ) -> None:
        super().__init__()
        self.actor = actor
        self.release_speed = release_speed
        self.wait_distance = wait_distance
        self.wait_time = wait_time
        self.max_block = max_block
        self.waited = 0.0
        self.released = False

    def step(self, world: WorldState, dt: float) -> list[PlacedActor]:
        a = self.actor
        x, y, _ = a.pose()
        near = np.linalg.norm(world.ego.box_centre - np.array([x, y])) <= self.wait_distance
        if near and world.ego.speed < 0.5:
            self.waited += dt
        if not self.released and (self.waited >= self.wait_time or world.time >= self.max_block):
            self.released = True
            a.target_v = self.release_speed
        if dt > 0:
            a.advance(world, dt)
        return a.placed()
