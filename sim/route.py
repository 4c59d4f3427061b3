"""Routes: the path the ego is asked to drive, densified at 1 m, with Bench2Drive-style commands."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sim.geometry import resample_polyline, world_to_local, wrap_angle
from sim.roads import Lane, LaneKind, MapData
from sim.types import Command

WAYPOINT_STEP = 1.0
LANE_CHANGE_LENGTH = 25.0
TARGET_MIN_DISTANCE = 4.0
TARGET_SPACING = 50.0
LANE_CHANGES = (int(Command.CHANGE_LANE_LEFT), int(Command.CHANGE_LANE_RIGHT))
COMMAND_LOOKAHEAD = 15.0


@dataclass(frozen=True)
class Leg:
    """A piece of the route along one lane from station `s_from` to `s_to`."""

    lane: int
    s_from: float
    s_to: float
    change_length: float = LANE_CHANGE_LENGTH  # when the next leg is on a neighbouring lane


@dataclass(frozen=True)
class Route:
    """A route through the map.

    waypoints: (K, 2) world frame at 1 m; headings (K,); commands (K,) int Command; lanes (K,)
    the lane each waypoint lies on (the target lane during a lane change); stations (K,) arc length.
    """

    route_id: str
    legs: tuple[Leg, ...]
    waypoints: np.ndarray
    headings: np.ndarray
    commands: np.ndarray
    lanes: np.ndarray
    stations: np.ndarray

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def nearest_index(self, xy: np.ndarray, hint: int = 0, window: int = 60) -> int:
        """Index of the waypoint nearest `xy`, searched in a window from `hint` onwards."""
        lo = max(0, hint - 5)
        hi = min(len(self.waypoints), hint + window)
        d = np.linalg.norm(self.waypoints[lo:hi] - xy, axis=1)
        return lo + int(np.argmin(d))

    @cached_property
    def target_indices(self) -> np.ndarray:
        """The waypoints an agent is given as route targets: the route downsampled as the CARLA
        leaderboard's `downsample_route(plan, 50)` does for Bench2Drive's agents, keeping every
        lane-change point, the first point of each other command and one point every 50 m."""
        keep = []
        previous = None
        travelled = 0.0
        last = len(self.commands) - 1
        for i, command in enumerate(self.commands.tolist()):
            changes = command != previous and previous not in LANE_CHANGES
            if command in LANE_CHANGES or changes or travelled > TARGET_SPACING or i == last:
                keep.append(i)
                travelled = 0.0
            else:
                travelled += float(self.stations[i] - self.stations[i - 1])
            previous = command
        return np.array(keep, dtype=np.int64)

    def target_and_command(self, xy: np.ndarray, yaw: float, index: int) -> tuple[np.ndarray, Command]:
        """The route target point in the ego frame and the command governing it, for the ego at `xy`
        whose nearest waypoint is `index`. The target is the first of `target_indices` from the first
        waypoint ahead more than 4 m away, as Bench2Drive's RoutePlanner(4 m) pops the targets the
        ego has reached; the command is the first other than lane-follow from `index` to 15 m past
        that waypoint."""
        near = index
        while (
            near < len(self.waypoints) - 1 and np.linalg.norm(self.waypoints[near] - xy) < TARGET_MIN_DISTANCE
        ):
            near += 1
        look = min(len(self.waypoints), near + int(COMMAND_LOOKAHEAD / WAYPOINT_STEP))
        upcoming = self.commands[index:look]
        special = upcoming[upcoming != Command.LANE_FOLLOW]
        command = Command(int(special[0])) if len(special) else Command.LANE_FOLLOW
        targets = self.target_indices  # ascending, and always holding the last waypoint
        ahead = int(targets[np.searchsorted(targets, near)])
        target = world_to_local(self.waypoints[ahead][None], xy[0], xy[1], yaw)[0]
        return target, command


def build_route(map_data: MapData, route_id: str, legs: list[Leg]) -> Route:
    """Densify legs into waypoints; consecutive legs on neighbouring lanes become a smooth change."""
    if not legs:
        raise ValueError(f"route {route_id} has no legs")
    pieces: list[np.ndarray] = []
    piece_lanes: list[np.ndarray] = []
    piece_cmds: list[np.ndarray] = []
    i = 0
    while i < len(legs):
        leg = legs[i]
        lane = map_data.lanes[leg.lane]
        nxt = legs[i + 1] if i + 1 < len(legs) else None
        change = nxt is not None and nxt.lane in (lane.left, lane.right)
        s_end = leg.s_to
        s = np.arange(leg.s_from, s_end, WAYPOINT_STEP / 2)
        pts = _along(lane, s)
        cmd = np.full(len(s), int(_turn_command(map_data, leg.lane)))
        lane_ids = np.full(len(s), leg.lane)
        if change:
            assert nxt is not None
            target = map_data.lanes[nxt.lane]
            blend_s = np.arange(leg.s_to, min(leg.s_to + leg.change_length, target.length), WAYPOINT_STEP / 2)
            u = (blend_s - leg.s_to) / leg.change_length
            w = u * u * (3 - 2 * u)
            blend = (1 - w)[:, None] * _along(lane, np.minimum(blend_s, lane.length)) + w[:, None] * _along(
                target, blend_s
            )
            pts = np.concatenate([pts, blend])
            side = Command.CHANGE_LANE_LEFT if nxt.lane == lane.left else Command.CHANGE_LANE_RIGHT
            cmd = np.concatenate([cmd, np.full(len(blend_s), int(side))])
            lane_ids = np.concatenate([lane_ids, np.full(len(blend_s), nxt.lane)])
            legs = legs[: i + 1] + [Leg(nxt.lane, blend_s[-1] + WAYPOINT_STEP / 2, nxt.s_to)] + legs[i + 2 :]
        elif nxt is None:
            pts = np.concatenate([pts, _along(lane, np.array([s_end]))])
            cmd = np.append(cmd, cmd[-1] if len(cmd) else int(Command.LANE_FOLLOW))
            lane_ids = np.append(lane_ids, leg.lane)
        pieces.append(pts)
        piece_lanes.append(lane_ids)
        piece_cmds.append(cmd)
        i += 1
    raw = np.concatenate(pieces)
    raw_lanes = np.concatenate(piece_lanes)
    raw_cmds = np.concatenate(piece_cmds)
    waypoints = resample_polyline(raw, WAYPOINT_STEP)
    # Attribute lane and command from the first raw sample at or after each waypoint's station.
    seg = np.linalg.norm(np.diff(raw, axis=0), axis=1)
    raw_s = np.concatenate([[0.0], np.cumsum(seg)])
    stations = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    nearest = np.clip(np.searchsorted(raw_s, stations), 0, len(raw) - 1)
    d = np.diff(waypoints, axis=0)
    headings = np.arctan2(d[:, 1], d[:, 0])
    headings = np.append(headings, headings[-1])
    return Route(
        route_id=route_id,
        legs=tuple(legs),
        waypoints=waypoints,
        headings=headings,
        commands=raw_cmds[nearest],
        lanes=raw_lanes[nearest],
        stations=stations,
    )


def _along(lane: Lane, s: np.ndarray) -> np.ndarray:
    return np.stack(
        [np.interp(s, lane.stations, lane.points[:, 0]), np.interp(s, lane.stations, lane.points[:, 1])],
        axis=1,
    )


def _turn_command(map_data: MapData, lane_id: int) -> Command:
    lane = map_data.lanes[lane_id]
    if lane.kind != LaneKind.JUNCTION:
        return Command.LANE_FOLLOW
    turn = float(wrap_angle(lane.headings[-1] - lane.headings[0]))
    if turn > 0.5:
        return Command.LEFT
    if turn < -0.5:
        return Command.RIGHT
    return Command.STRAIGHT


def lane_path(
    map_data: MapData, keys: list[tuple[str, str, int]], s_start: float = 0.0, s_end: float | None = None
) -> list[Leg]:
    """Legs along lanes given by key: whole lanes, the first from `s_start`, the last up to `s_end`."""
    ids = [map_data.lane_index[k] for k in keys]
    legs = []
    for n, lane_id in enumerate(ids):
        lane = map_data.lanes[lane_id]
        s0 = s_start if n == 0 else 0.0
        s1 = lane.length if (n < len(ids) - 1 or s_end is None) else min(s_end, lane.length)
        legs.append(Leg(lane_id, s0, s1))
    return legs
