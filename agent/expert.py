"""The privileged rule-based expert: the teacher for imitation learning.

At each agent tick it
1. takes the route ahead as its path, shifted sideways to pass an obstacle (overtaking through the
   next lane or the oncoming lane when the gap allows) or to make way for an emergency vehicle;
2. finds the leader on that path: the nearest body inside the path's corridor now or, by a
   constant-velocity prediction, within the next seconds (cut-ins, crossing pedestrians), plus
   virtual stops where it must give way (junction gap acceptance, leaving a parking space, a red
   or yellow light it can stop for, a stop sign until it has halted there, pedestrians on or
   stepping onto a crossing of its route);
3. plans speed with IDM towards the curvature-limited speed limit, and returns six waypoints
   0.5 s apart along the path with its own smooth control (pure pursuit and a jerk-limited
   acceleration command), so its drives are comfortable while the waypoints stay the label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.base import RouteInfo
from sim.dynamics import BicycleParams
from sim.geometry import points_in_polygon, world_to_local
from sim.roads import LaneKind, LineKind, MapData
from sim.route import Route
from sim.types import (
    EGO_LWH,
    EGO_REAR_AXLE_TO_CENTRE,
    PLAN_DT,
    PLAN_STEPS,
    ActorKind,
    Control,
    LightState,
    Observation,
    Plan,
    WorldState,
)

OVERTAKE_KINDS = (ActorKind.STATIC, ActorKind.CONE, ActorKind.BARRIER, ActorKind.BICYCLE)


@dataclass(frozen=True)
class ExpertConfig:
    """Tuning of the expert. Distances in m, times in s, accelerations in m/s^2."""

    horizon: float = 70.0
    max_accel: float = 1.8
    comfort_decel: float = 2.5
    max_decel: float = 7.5
    jerk: float = 3.5
    time_gap: float = 1.3
    stop_gap: float = 4.0
    lat_accel: float = 2.2
    corridor_margin: float = 0.45
    predict_times: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
    junction_clear_margin: float = 1.0  # s between our rear leaving a conflict point and a foe reaching it
    junction_lead_margin: float = 0.3  # s between a foe leaving a conflict point and our front reaching it
    overtake_min_speed_ratio: float = 0.5
    caution_speed: float = 7.0  # next to stopped queues or parked cars, where someone may pull out
    stop_line_margin: float = 1.0  # front bumper to the stop line (or crossing) when halted there
    crossing_reach: float = 4.5  # lateral distance within which a pedestrian walking towards us counts


@dataclass
class _Obstacle:
    station: float  # along the path, of the near face
    speed: float  # along the path


class ExpertAgent:
    """Rule-based privileged expert (see module docstring)."""

    privileged = True
    uses_sensors = False

    def __init__(
        self, config: ExpertConfig = ExpertConfig(), params: BicycleParams = BicycleParams()
    ) -> None:
        self.config = config
        self.params = params

    def reset(self, route_info: RouteInfo) -> None:
        if route_info.route is None or route_info.map is None:
            raise ValueError("the expert is privileged: RouteInfo must carry the route and the map")
        self.route: Route = route_info.route
        self.map: MapData = route_info.map
        self._index = 0
        self._accel = 0.0
        self._offset_side = 0.0  # lateral shift currently applied (m, left positive)
        self._shift: tuple[float, float, float] | None = None  # (start, end, offset) in route stations
        self._in_junction = False
        self._stops = self._route_stop_lines()
        self._crossings = self._route_crossings()
        self._halted: set[int] = set()  # stop signs already obeyed
        self._yellow_go: set[int] = set()  # yellow lights too close to stop for

    # ------------------------------------------------------------------ main step
    def act(self, obs: Observation) -> Plan:
        world = obs.privileged
        if world is None:
            raise ValueError("the expert needs Observation.privileged (the WorldState)")
        ego = world.ego
        self._index = self.route.nearest_index(ego.xy, self._index)
        s_ego = float(self.route.stations[self._index])
        self._update_shift(world, s_ego)
        path, stations, speed_limits = self._path(s_ego)
        target = self._target_speeds(path, stations, speed_limits)
        obstacles = self._give_way(world, path, stations, s_ego, target)
        # Inside a junction we commit: crossing traffic yields to us rather than us stopping in its way.
        obstacles += self._obstacles(world, path, stations, predict=not self._in_junction)
        if self._beside_stationary_vehicles(world):
            target = np.minimum(target, self.config.caution_speed)
        accel = self._idm(ego.speed, target, obstacles, stations)
        accel = self._limit_jerk(accel)
        waypoints_world = self._rollout(ego.speed, accel, target, obstacles, path, stations)
        control = self._control(world, path, stations, accel)
        waypoints = world_to_local(waypoints_world, ego.x, ego.y, ego.yaw)
        return Plan(waypoints=waypoints, control=control)

    # ------------------------------------------------------------------ path
    def _path(self, s_ego: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Route points ahead (with the current sideways shift), extended straight past the goal."""
        r = self.route
        i0 = max(self._index - 2, 0)
        i1 = min(len(r.waypoints), self._index + int(self.config.horizon) + 1)
        pts = r.waypoints[i0:i1].copy()
        st = r.stations[i0:i1].copy()
        limits = np.array([self.map.lanes[k].speed_limit for k in r.lanes[i0:i1]])
        if self._shift is not None:
            start, end, offset = self._shift
            w = _ramp(st, start, end, 12.0)
            h = r.headings[i0:i1]
            pts = pts + (w * offset)[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)
        missing = self.config.horizon - (st[-1] - s_ego)
        if missing > 0:
            n = int(missing) + 1
            h = r.headings[-1]
            ext = pts[-1] + np.arange(1, n + 1)[:, None] * np.array([np.cos(h), np.sin(h)])
            pts = np.concatenate([pts, ext])
            st = np.concatenate([st, st[-1] + np.arange(1, n + 1)])
            limits = np.concatenate([limits, np.full(n, limits[-1])])
        return pts, st - s_ego, limits

    def _update_shift(self, world: WorldState, s_ego: float) -> None:
        """Decide whether to pass an obstacle or make way for an emergency vehicle."""
        if self._shift is not None:
            start, end, offset = self._shift
            passing = self._overtake_need(world, s_ego, behind=12.0)
            if passing is not None and passing[1] > end:
                end = passing[1]  # moving obstacles (cyclists) are still ahead: stay out longer
                self._shift = (start, end, offset)
            if s_ego > end + 15.0:
                self._shift = None
            elif not self._side_clear(
                world, s_ego, max(start, s_ego), end, offset, oncoming_only=s_ego >= start - 15.0
            ):
                # Not started yet and the gap closed, or oncoming traffic now leaves no room to
                # finish: get back behind the obstacle rather than meet it head-on.
                self._shift = None
            return
        overtake = self._overtake_need(world, s_ego)
        if overtake is not None:
            start, end = overtake
            offset = self._free_side(world, s_ego)
            if offset is not None and self._side_clear(world, s_ego, start, end, offset):
                self._shift = (start, end, offset)
            return
        ev = self._emergency_behind(world, s_ego)
        if ev is not None:
            offset = self._free_side(world, s_ego, prefer_right=True, same_direction_only=True)
            if offset is not None and self._side_clear(world, s_ego, s_ego + 10.0, s_ego + 80.0, offset):
                self._shift = (s_ego + 10.0, s_ego + 80.0, offset)

    def _route_frame(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Station and lateral offset of points relative to the route (nearest waypoint)."""
        r = self.route
        d = np.linalg.norm(r.waypoints[None, :, :] - xy[:, None, :], axis=2)
        k = np.argmin(d, axis=1)
        h = r.headings[k]
        rel = xy - r.waypoints[k]
        along = rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
        lat = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
        return r.stations[k] + along, lat

    def _overtake_need(
        self, world: WorldState, s_ego: float, behind: float = 0.0
    ) -> tuple[float, float] | None:
        """Route span (start, end) blocked by slow obstacles that one should pass, if any ahead."""
        a = world.actors
        if len(a) == 0:
            return None
        kinds = np.isin(a.kind, [int(k) for k in OVERTAKE_KINDS])
        slow = a.speed < 0.5 * max(self.route_speed(), 1.0)
        near = np.linalg.norm(a.xyz[:, :2] - world.ego.xy, axis=1) < 60.0
        cand = np.flatnonzero(kinds & slow & near)
        if len(cand) == 0:
            return None
        s, lat = self._route_frame(a.xyz[cand, :2])
        half = EGO_LWH[1] / 2 + a.lwh[cand, 1] / 2 + self.config.corridor_margin
        block = (np.abs(lat) < half) & (s > s_ego - behind) & (s < s_ego + 45.0)
        if not np.any(block):
            return None
        # The blocked span grows over every obstacle of the group within 12 m of each other.
        s_all = np.sort(s[(np.abs(lat) < half + 1.5) & (s > s_ego - max(5.0, behind))])
        start = float(s[block].min())
        end = start
        for value in s_all:
            if value >= start and value - end < 12.0:
                end = float(value)
        speed_extra = float(np.max(a.speed[cand])) * 6.0
        return start - 4.0, end + 4.0 + speed_extra

    def _beside_stationary_vehicles(self, world: WorldState) -> bool:
        """Two or more stopped vehicles just beside our lane within 35 m ahead."""
        a = world.actors
        stopped = np.flatnonzero(
            np.isin(a.kind, [int(ActorKind.CAR), int(ActorKind.TRUCK), int(ActorKind.BUS)]) & (a.speed < 0.3)
        )
        if len(stopped) < 2:
            return False
        near = stopped[np.linalg.norm(a.xyz[stopped, :2] - world.ego.xy, axis=1) < 45.0]
        if len(near) < 2:
            return False
        s, lat = self._route_frame(a.xyz[near, :2])
        s_ego = float(self.route.stations[self._index])
        beside = (np.abs(lat) > 1.8) & (np.abs(lat) < 5.5) & (s > s_ego - 5.0) & (s < s_ego + 35.0)
        return int(np.sum(beside)) >= 2

    def route_speed(self) -> float:
        return float(self.map.lanes[int(self.route.lanes[self._index])].speed_limit)

    def _free_side(
        self, world: WorldState, s_ego: float, prefer_right: bool = False, same_direction_only: bool = False
    ) -> float | None:
        """Offset to a neighbouring lane (same direction first, then the oncoming one)."""
        lane = self.map.lanes[int(self.route.lanes[self._index])]
        sides = (
            [(lane.right, -1.0), (lane.left, 1.0)] if prefer_right else [(lane.left, 1.0), (lane.right, -1.0)]
        )
        for neighbour, sign in sides:
            if neighbour is not None and self.map.lanes[neighbour].kind == LaneKind.DRIVING:
                return sign * lane.width
        if same_direction_only:
            return None
        # An oncoming lane on the left: any lane at one lane width to the left with opposite heading.
        h = self.route.headings[self._index]
        probe = self.route.waypoints[self._index] + lane.width * np.array([-np.sin(h), np.cos(h)])
        for k in self.map.lanes_at(probe[None])[0]:
            other = self.map.lanes[k]
            j = int(np.argmin(np.linalg.norm(other.points - probe, axis=1)))
            if np.cos(other.headings[j] - h) < -0.5:
                return lane.width
        return None

    def _side_clear(
        self,
        world: WorldState,
        s_ego: float,
        start: float,
        end: float,
        offset: float,
        oncoming_only: bool = False,
    ) -> bool:
        """No vehicle in the target lane conflicts with our stay there (oncoming or alongside)."""
        a = world.actors
        moving = np.isin(a.kind, [int(k) for k in OVERTAKE_KINDS], invert=True)
        if not np.any(moving):
            return True
        xy = a.xyz[moving, :2]
        s, lat = self._route_frame(xy)
        in_lane = np.abs(lat - offset) < 2.6
        if not np.any(in_lane):
            return True
        heading = a.yaw[moving]
        k = np.clip(np.searchsorted(self.route.stations, s), 0, len(self.route.headings) - 1)
        oncoming = np.cos(heading - self.route.headings[k]) < 0
        v_ego = max(world.ego.speed, 3.0)
        t_clear = (end - s_ego + 10.0) / max(v_ego, 8.0) + 2.0
        speeds = a.speed[moving]
        for i in np.flatnonzero(in_lane):
            if oncoming[i]:
                # Where the oncoming car will be when we are done must still be ahead of the zone.
                if s[i] > s_ego - 5.0 and s[i] - speeds[i] * t_clear < end + 15.0:
                    return False
            elif not oncoming_only:
                rel = s[i] - s_ego
                closing = speeds[i] - world.ego.speed
                if -25.0 < rel < 12.0 or (rel <= -25.0 and closing * 4.0 > -rel - 10.0):
                    return False
        return True

    def _emergency_behind(self, world: WorldState, s_ego: float) -> int | None:
        a = world.actors
        ev = np.flatnonzero((a.kind == int(ActorKind.EMERGENCY)) & a.light_on)
        if len(ev) == 0:
            return None
        s, lat = self._route_frame(a.xyz[ev, :2])
        behind = (s < s_ego) & (s > s_ego - 90.0) & (np.abs(lat) < 2.0)
        return int(ev[np.argmax(behind)]) if np.any(behind) else None

    # ------------------------------------------------------------------ obstacles
    def _obstacles(
        self, world: WorldState, path: np.ndarray, stations: np.ndarray, predict: bool = True
    ) -> list[_Obstacle]:
        """Bodies in the path corridor now or by constant-velocity prediction."""
        a = world.actors
        out: list[_Obstacle] = []
        if len(a) == 0:
            return out
        ego_front = EGO_LWH[0] / 2 + EGO_REAR_AXLE_TO_CENTRE
        near = np.flatnonzero(
            np.linalg.norm(a.xyz[:, :2] - world.ego.xy, axis=1) < self.config.horizon + 10.0
        )
        seg = np.diff(path, axis=0)
        seg_h = np.arctan2(seg[:, 1], seg[:, 0])
        seg_h = np.append(seg_h, seg_h[-1])
        v_ego = world.ego.speed
        for i in near:
            half = EGO_LWH[1] / 2 + self.config.corridor_margin
            rel_h = a.yaw[i]
            extent = a.lwh[i]
            # A vehicle pulling out accelerates: predict it at no less than walking pace on its heading.
            heading_v = max(float(a.speed[i]), 2.0) * np.array([np.cos(a.yaw[i]), np.sin(a.yaw[i])])
            velocity = heading_v if a.speed[i] > 0.05 else a.velocity[i]
            for t in (0.0, *self.config.predict_times) if predict else (0.0,):
                xy = a.xyz[i, :2] + velocity * t
                d = np.linalg.norm(path - xy, axis=1)
                j = int(np.argmin(d))
                if j == 0 and t == 0.0 and stations[0] < -1.0 and d[j] > 3.0:
                    break
                dh = rel_h - seg_h[j]
                body = 0.5 * (abs(extent[1] * np.cos(dh)) + abs(extent[0] * np.sin(dh)))
                if d[j] > half + body:
                    continue
                along = float(np.dot(a.velocity[i], [np.cos(seg_h[j]), np.sin(seg_h[j])]))
                reach = 0.5 * (abs(extent[0] * np.cos(dh)) + abs(extent[1] * np.sin(dh)))
                s_near = stations[j] - reach - ego_front
                if s_near < -ego_front - 1.0 and t == 0.0:
                    break  # beside or behind us
                if t > 0.0:
                    # Only a predicted conflict if we would be there at about that time.
                    t_ego = s_near / max(v_ego, 1.0)
                    if s_near < 0 or t_ego > t + 2.0:
                        continue
                    along = min(along, 0.0) if along < 0 else 0.0
                out.append(_Obstacle(max(s_near, 0.0), max(along, 0.0)))
                break
        return out

    def _give_way(
        self, world: WorldState, path: np.ndarray, stations: np.ndarray, s_ego: float, target: np.ndarray
    ) -> list[_Obstacle]:
        """Virtual stops: junction gap acceptance, leaving a parking space, signs and crossings."""
        out = []
        stop = self._junction_stop(world, path, stations, target)
        if stop is not None:
            out.append(_Obstacle(stop, 0.0))
        park = self._parking_stop(world, s_ego)
        if park is not None:
            out.append(_Obstacle(park, 0.0))
        out += self._sign_stops(world, s_ego)
        out += self._crossing_stops(world, s_ego)
        return out

    # ------------------------------------------------------------------ signs and crossings
    def _route_stop_lines(self) -> list[tuple[int, float]]:
        """(stop line index, route station of the line) for the stop lines the route drives over."""
        out = []
        r = self.route
        for n, stop in enumerate(self.map.stop_lines):
            on_lane = np.flatnonzero(r.lanes == stop.lane)
            if len(on_lane) == 0 or on_lane[-1] >= len(r.waypoints) - 2:
                continue
            centre = stop.segment.mean(axis=0)
            k = on_lane[np.argmin(np.linalg.norm(r.waypoints[on_lane] - centre, axis=1))]
            h = r.headings[k]
            along = float(np.dot(centre - r.waypoints[k], [np.cos(h), np.sin(h)]))
            out.append((n, float(r.stations[k]) + along))
        return out

    def _route_crossings(self) -> list[tuple[np.ndarray, float]]:
        """(polygon, route station where the route enters it) for the crossings on the route."""
        out = []
        for polygon in self.map.polylines_of(LineKind.CROSSING):
            inside = np.flatnonzero(points_in_polygon(self.route.waypoints, polygon))
            if len(inside):
                out.append((polygon, float(self.route.stations[inside[0]])))
        return out

    def _line_gap(self, s_line: float, s_ego: float) -> float:
        """Obstacle station that halts the front bumper `stop_line_margin` before a line at s_line."""
        front = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2
        return max(s_line - s_ego - front - self.config.stop_line_margin + self.config.stop_gap, 0.0)

    def _sign_stops(self, world: WorldState, s_ego: float) -> list[_Obstacle]:
        """Red lights, yellow lights we can stop for, and stop signs we have not halted at yet."""
        c = self.config
        front = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2
        v = max(world.ego.speed, 0.0)
        out = []
        for n, s_line in self._stops:
            d = s_line - s_ego - front  # front bumper to the line
            if d < -0.5 or d > c.horizon:
                continue
            stop = self.map.stop_lines[n]
            if stop.signal and len(world.lights) > n:
                light = int(world.lights[n])
                if light == LightState.GREEN:
                    self._yellow_go.discard(n)
                elif light == LightState.YELLOW and n not in self._yellow_go:
                    if v * v / (2 * max(d - c.stop_line_margin, 0.1)) > c.comfort_decel * 1.2:
                        self._yellow_go.add(n)  # too close to stop comfortably: clear the junction
                if light == LightState.RED or (light == LightState.YELLOW and n not in self._yellow_go):
                    out.append(_Obstacle(self._line_gap(s_line, s_ego), 0.0))
                    continue
            if stop.stop_sign and n not in self._halted:
                if v < 0.05 and d < 3.0:
                    self._halted.add(n)
                else:
                    out.append(_Obstacle(self._line_gap(s_line, s_ego), 0.0))
        return out

    def _crossing_stops(self, world: WorldState, s_ego: float) -> list[_Obstacle]:
        """A halt before a crossing of the route on which, or at whose kerb, a pedestrian is in or
        walking towards our path, until they are clear of it. Never on the crossing itself."""
        a = world.actors
        peds = np.flatnonzero(a.kind == int(ActorKind.PEDESTRIAN))
        if len(peds) == 0 or not self._crossings:
            return []
        front = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2
        half = EGO_LWH[1] / 2 + self.config.corridor_margin + 0.5
        out = []
        for polygon, s_enter in self._crossings:
            d = s_enter - s_ego - front
            if d < 0.0 or d > self.config.horizon:
                continue
            centre = polygon.mean(axis=0)
            reach = float(np.max(np.linalg.norm(polygon - centre, axis=1))) + 1.5
            near = peds[np.linalg.norm(a.xyz[peds, :2] - centre, axis=1) < reach]
            if len(near) == 0:
                continue
            s, lat = self._route_frame(a.xyz[near, :2])
            k = np.clip(np.searchsorted(self.route.stations, s), 0, len(self.route.headings) - 1)
            h = self.route.headings[k]
            v_lat = -a.velocity[near, 0] * np.sin(h) + a.velocity[near, 1] * np.cos(h)
            inside = np.abs(lat) < half
            towards = (lat * v_lat < -0.05) & (np.abs(lat) < half + self.config.crossing_reach)
            if np.any(inside | towards):
                out.append(_Obstacle(self._line_gap(s_enter, s_ego), 0.0))
        return out

    def _junction_stop(
        self, world: WorldState, path: np.ndarray, stations: np.ndarray, target: np.ndarray
    ) -> float | None:
        """Gap acceptance before a junction: wait (at the junction's edge) when a moving actor, by a
        constant-velocity prediction, is near a point of our path through the junction between
        `junction_lead_margin` s before and `junction_clear_margin` s after we occupy it, driving
        the speed profile `target` from now."""
        if not self.map.junctions:
            return None
        inside = self.map.in_junction(path)
        front = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2
        # In the junction once any of our body is (the exact front point: we may wait just outside).
        body = (stations >= -1.0) & (stations <= front)
        front_in = self.map.in_junction(_interp_path(path, stations, front)[None])[0]
        self._in_junction = bool(inside[body].any() or front_in)
        if self._in_junction or not np.any(inside):
            return None
        k_in = int(np.argmax(inside))
        k_out = k_in + int(np.argmin(inside[k_in:])) if not inside[-1] else len(path) - 1
        s_in = stations[k_in]
        if s_in > 35.0:
            return None
        points = np.arange(k_in, k_out + 1, 2)
        conflict = path[points]
        # When our front reaches and our rear leaves each conflict point.
        t_at = _arrival_times(world.ego.speed, stations, target, self.config.max_accel)
        t_front = np.interp(stations[points] - front, stations, t_at)
        t_rear = np.interp(stations[points] + EGO_LWH[0] / 2 - EGO_REAR_AXLE_TO_CENTRE, stations, t_at)
        margin = self.config.junction_clear_margin
        a = world.actors
        moving = np.flatnonzero(a.speed > 0.5)
        times = np.arange(0.0, float(t_rear.max()) + margin + 0.25, 0.25)
        for i in moving:
            future = a.xyz[i, :2][None] + a.velocity[i][None] * times[:, None]
            # The actor's box, grown by our half width and a margin, over each conflict point.
            heading = a.velocity[i] / max(float(a.speed[i]), 1e-6)
            rel = conflict[None] - future[:, None, :]
            along = np.abs(rel @ heading)
            across = np.abs(rel @ np.array([-heading[1], heading[0]]))
            grow = EGO_LWH[1] / 2 + 0.4
            near = (along < a.lwh[i, 0] / 2 + grow) & (across < a.lwh[i, 1] / 2 + grow)
            hit = near.any(axis=0)
            if not hit.any():
                continue
            first = times[np.argmax(near, axis=0)]
            last = times[len(times) - 1 - np.argmax(near[::-1], axis=0)]
            if np.any(hit & (first < t_rear + margin) & (last > t_front - self.config.junction_lead_margin)):
                return max(s_in - front - self.config.stop_line_margin + self.config.stop_gap, 0.0)
        return None

    def _parking_stop(self, world: WorldState, s_ego: float) -> float | None:
        lane = self.map.lanes[int(self.route.lanes[self._index])]
        start_lane = self.map.lanes[int(self.route.lanes[0])]
        if (
            start_lane.kind != LaneKind.PARKING
            or world.ego.speed > 1.0
            or s_ego > 25.0
            or lane.kind == LaneKind.JUNCTION
        ):
            return None
        a = world.actors
        moving = np.flatnonzero(a.speed > 0.5)
        if len(moving) == 0:
            return None
        s, lat = self._route_frame(a.xyz[moving, :2])
        # Cars coming up behind in the lane we merge into, close or fast.
        rel = s - s_ego
        danger = (rel < 15.0) & (rel > -90.0) & (rel + a.speed[moving] * 6.0 > -8.0)
        return 0.0 if np.any(danger) else None

    # ------------------------------------------------------------------ speed
    def _target_speeds(self, path: np.ndarray, stations: np.ndarray, limits: np.ndarray) -> np.ndarray:
        """Per path point: the speed limit, capped by curvature, with braking distance to curves."""
        d1 = np.gradient(path, axis=0)
        d2 = np.gradient(d1, axis=0)
        curvature = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
            np.linalg.norm(d1, axis=1) ** 3, 1e-6
        )
        curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")
        v = np.minimum(limits, np.sqrt(self.config.lat_accel / np.maximum(curvature, 1e-4)))
        # Look ahead: v at a point must allow slowing down to any later point at comfort decel.
        b = self.config.comfort_decel * 0.6
        ahead = np.sqrt(v**2 + 2 * b * np.maximum(stations[None, :] - stations[:, None], 0.0))
        mask = stations[None, :] >= stations[:, None]
        return np.min(np.where(mask, ahead, np.inf), axis=1)

    def _idm(self, v: float, target: np.ndarray, obstacles: list[_Obstacle], stations: np.ndarray) -> float:
        c = self.config
        v0 = float(target[np.searchsorted(stations, 0.0)])
        a = c.max_accel * (1 - (v / max(v0, 0.1)) ** 4)
        if v > v0:
            a = max(-c.comfort_decel, c.max_accel * (1 - (v / max(v0, 0.1)) ** 4))
        for obs in obstacles:
            gap = max(obs.station, 0.01)
            dv = v - obs.speed
            desired = c.stop_gap + v * c.time_gap + v * dv / (2 * np.sqrt(c.max_accel * c.comfort_decel))
            a_idm = c.max_accel * (1 - (v / max(v0, 0.1)) ** 4 - (max(desired, 0.0) / gap) ** 2)
            # Kinematic braking need: the decel that stops us (relative) before the gap closes.
            need = dv * dv / (2 * max(gap - 1.0, 0.3)) if dv > 0 else 0.0
            a = min(a, a_idm, -need if need > c.comfort_decel else a_idm)
        return float(np.clip(a, -c.max_decel, c.max_accel))

    def _limit_jerk(self, accel: float) -> float:
        c = self.config
        step = c.jerk * PLAN_DT / PLAN_STEPS * 2 * 5
        if accel < self._accel - step and accel < -c.comfort_decel:
            self._accel = accel  # emergencies are not jerk-limited
        else:
            self._accel = float(np.clip(accel, self._accel - step, self._accel + step))
        return self._accel

    def _rollout(
        self,
        v: float,
        accel: float,
        target: np.ndarray,
        obstacles: list[_Obstacle],
        path: np.ndarray,
        stations: np.ndarray,
    ) -> np.ndarray:
        """Positions at 0.5 s steps for the next 3 s, re-evaluating IDM as the obstacles advance."""
        s = 0.0
        out = []
        dt = 0.1
        a = accel
        for k in range(int(PLAN_STEPS * PLAN_DT / dt)):
            v = max(0.0, v + a * dt)
            s += v * dt
            moved = [_Obstacle(o.station + o.speed * (k + 1) * dt - s, o.speed) for o in obstacles]
            shifted = stations - s
            a = self._idm(v, target, moved, shifted)
            if (k + 1) % int(PLAN_DT / dt) == 0:
                out.append(_interp_path(path, stations, s))
        return np.array(out)

    # ------------------------------------------------------------------ control
    def _control(self, world: WorldState, path: np.ndarray, stations: np.ndarray, accel: float) -> Control:
        ego = world.ego
        p = self.params
        lookahead = float(np.clip(0.7 * ego.speed + 3.0, 4.0, 14.0))
        aim = world_to_local(_interp_path(path, stations, lookahead)[None], ego.x, ego.y, ego.yaw)[0]
        curvature = 2.0 * aim[1] / max(float(aim @ aim), 1e-3)
        steer = float(np.arctan(curvature * p.wheelbase) / p.max_steer)
        v = max(ego.speed, 0.0)
        resist = p.drag * v * v + (p.rolling if v > 0 else 0.0)
        need = accel + resist
        if ego.speed < 0.05 and accel <= 0.0:
            return Control(steer=steer, throttle=0.0, brake=0.4)
        if need >= 0:
            capacity = p.max_accel * max(1e-3, 1.0 - v / p.top_speed)
            return Control(steer=steer, throttle=need / capacity, brake=0.0)
        return Control(steer=steer, throttle=0.0, brake=-need / p.max_decel)


def _arrival_times(v0: float, stations: np.ndarray, target: np.ndarray, accel: float) -> np.ndarray:
    """Seconds until the rear axle reaches each station, accelerating at `accel` from v0 up to the
    speed profile `target` (stations behind us: 0)."""
    t = np.zeros(len(stations))
    v = max(v0, 0.0)
    for k in range(int(np.searchsorted(stations, 0.0)), len(stations) - 1):
        ds = max(float(stations[k + 1] - max(stations[k], 0.0)), 0.0)
        v_next = min(np.sqrt(v * v + 2 * accel * ds), max(float(target[k + 1]), 0.5))
        t[k + 1] = t[k] + ds / max(0.5 * (v + v_next), 0.1)
        v = v_next
    return t


def _ramp(s: np.ndarray, start: float, end: float, length: float) -> np.ndarray:
    """0 before start - length, 1 between start and end, smooth ramps of `length` on both sides."""
    up = np.clip((s - (start - length)) / length, 0, 1)
    down = np.clip(((end + length) - s) / length, 0, 1)
    w = np.minimum(up, down)
    return w * w * (3 - 2 * w)


def _interp_path(path: np.ndarray, stations: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.interp(s, stations, path[:, 0]), np.interp(s, stations, path[:, 1])])
