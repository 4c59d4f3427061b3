"""Road layouts described once.

A layout is a set of lanes, each a straight or circular primitive with a width, a speed limit and a
kind, joined into a graph by shared nodes. From it come the MapData (polylines the camera draws and
the monitors judge, the lane graph for routing) and each traffic backend's lanes (the highway-env
backend converts the same primitives into its StraightLane / CircularLane), so every part of the
harness sees the same geometry.

Right-hand traffic. Lane index 0 of an edge is the lane nearest the road's centre line; higher
indices lie further right. Lateral offsets are positive to the left of the direction of travel.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

SAMPLE_STEP = 0.5  # m between centreline samples


class LaneKind(enum.IntEnum):
    DRIVING = 0
    PARKING = 1
    JUNCTION = 2  # connector inside a junction box


class LineKind(enum.IntEnum):
    """Polyline types of MapData."""

    CENTERLINE = 0
    DIVIDER_DASHED = 1
    DIVIDER_SOLID = 2
    CENTRE_YELLOW = 3
    ROAD_BOUNDARY = 4
    CROSSING = 5  # closed polygon
    STOP_LINE = 6


@dataclass(frozen=True)
class Straight:
    """A straight primitive starting at `start` (2,) with `heading` and `length`."""

    start: tuple[float, float]
    heading: float
    length: float

    def position(self, s: np.ndarray, d: np.ndarray | float = 0.0) -> np.ndarray:
        """(K, 2) points at stations s (K,) and left offsets d."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        t = np.array([np.cos(self.heading), np.sin(self.heading)])
        n = np.array([-t[1], t[0]])
        return np.asarray(self.start) + s[:, None] * t + np.broadcast_to(d, s.shape)[:, None] * n

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return np.full(np.shape(np.atleast_1d(s)), self.heading)

    def offset(self, d: float) -> Straight:
        start = self.position(np.array([0.0]), d)[0]
        return Straight((float(start[0]), float(start[1])), self.heading, self.length)

    def reversed(self) -> Straight:
        end = self.position(np.array([self.length]))[0]
        return Straight((float(end[0]), float(end[1])), self.heading + np.pi, self.length)

    @property
    def end_heading(self) -> float:
        return self.heading


@dataclass(frozen=True)
class Arc:
    """A circular primitive from `start` with initial `heading`, `radius` and signed `angle`.

    angle > 0 turns left (counter-clockwise), angle < 0 turns right.
    """

    start: tuple[float, float]
    heading: float
    radius: float
    angle: float

    @property
    def sign(self) -> float:
        return 1.0 if self.angle > 0 else -1.0

    @property
    def length(self) -> float:
        return abs(self.angle) * self.radius

    @property
    def centre(self) -> np.ndarray:
        n = np.array([-np.sin(self.heading), np.cos(self.heading)])
        return np.asarray(self.start) + self.sign * self.radius * n

    @property
    def start_phase(self) -> float:
        return self.heading - self.sign * np.pi / 2

    def position(self, s: np.ndarray, d: np.ndarray | float = 0.0) -> np.ndarray:
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        phi = self.start_phase + self.sign * s / self.radius
        r = self.radius - self.sign * np.broadcast_to(d, s.shape)
        return self.centre + r[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        return self.heading + self.sign * s / self.radius

    def offset(self, d: float) -> Arc:
        start = self.position(np.array([0.0]), d)[0]
        return Arc((float(start[0]), float(start[1])), self.heading, self.radius - self.sign * d, self.angle)

    def reversed(self) -> Arc:
        end = self.position(np.array([self.length]))[0]
        return Arc(
            (float(end[0]), float(end[1])), self.heading + self.angle + np.pi, self.radius, -self.angle
        )

    @property
    def end_heading(self) -> float:
        return self.heading + self.angle


Primitive = Straight | Arc


@dataclass(frozen=True)
class LaneSpec:
    """One lane: the edge (start_node -> end_node, index) and its centreline primitive."""

    start_node: str
    end_node: str
    index: int
    shape: Primitive
    width: float = 3.5
    speed_limit: float = 13.9
    kind: LaneKind = LaneKind.DRIVING
    # highway-env line types (0 none, 1 striped, 2 continuous) on the left and right side
    line_types: tuple[int, int] = (1, 1)
    priority: int = 0

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.start_node, self.end_node, self.index)


@dataclass(frozen=True)
class Lane:
    """A lane of the MapData: centreline samples (K, 2), headings (K,), stations (K,)."""

    key: tuple[str, str, int]
    points: np.ndarray
    headings: np.ndarray
    stations: np.ndarray
    width: float
    speed_limit: float
    kind: LaneKind
    successors: tuple[int, ...]
    left: int | None
    right: int | None

    @property
    def length(self) -> float:
        return float(self.stations[-1])


@dataclass(frozen=True)
class Polyline:
    kind: LineKind
    points: np.ndarray  # (K, 2), or (K, 2) closed polygon for crossings


@dataclass(frozen=True)
class StopLine:
    """A stop line across `lane` at its end: segment (2, 2) and whether a signal or stop sign rules it."""

    lane: int
    segment: np.ndarray
    signal: bool
    stop_sign: bool


@dataclass(frozen=True)
class MapData:
    """The static map: lanes with their graph, polylines by kind, stop lines, junction areas.

    junctions: list of (4, 2) polygons (junction boxes).
    """

    lanes: tuple[Lane, ...]
    polylines: tuple[Polyline, ...]
    stop_lines: tuple[StopLine, ...]
    junctions: tuple[np.ndarray, ...]
    specs: tuple[LaneSpec, ...] = field(repr=False, default=())

    @cached_property
    def lane_index(self) -> dict[tuple[str, str, int], int]:
        return {lane.key: i for i, lane in enumerate(self.lanes)}

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All centreline segments: start (M, 2), end (M, 2), lane id (M,), station at start (M,)."""
        starts, ends, lane_ids, stations = [], [], [], []
        for i, lane in enumerate(self.lanes):
            starts.append(lane.points[:-1])
            ends.append(lane.points[1:])
            lane_ids.append(np.full(len(lane.points) - 1, i))
            stations.append(lane.stations[:-1])
        return (
            np.concatenate(starts),
            np.concatenate(ends),
            np.concatenate(lane_ids),
            np.concatenate(stations),
        )

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project points (P, 2) onto every lane.

        Returns for each point and lane (P, L): the station along the lane, the signed lateral offset
        (left positive) and the distance to the centreline.
        """
        a, b, lane_ids, s0 = self._segments
        xy = np.atleast_2d(xy)
        ab = b - a
        seg_len = np.linalg.norm(ab, axis=1)
        rel = xy[:, None, :] - a[None, :, :]
        t = np.clip(np.einsum("pmk,mk->pm", rel, ab) / seg_len**2, 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        diff = xy[:, None, :] - closest
        dist = np.linalg.norm(diff, axis=2)
        cross = ab[None, :, 0] * rel[..., 1] - ab[None, :, 1] * rel[..., 0]
        lat = np.sign(cross) * dist
        n_lanes = len(self.lanes)
        best_dist = np.full((len(xy), n_lanes), np.inf)
        best_s = np.zeros((len(xy), n_lanes))
        best_lat = np.zeros((len(xy), n_lanes))
        order = np.argsort(dist, axis=1)[:, ::-1]
        rows = np.arange(len(xy))[:, None]
        sorted_lanes = lane_ids[order]
        # Writing from farthest to nearest leaves the nearest segment of each lane.
        best_dist[rows, sorted_lanes] = dist[rows, order]
        best_s[rows, sorted_lanes] = (s0[None] + t * seg_len[None])[rows, order]
        best_lat[rows, sorted_lanes] = lat[rows, order]
        return best_s, best_lat, best_dist

    def lanes_at(self, xy: np.ndarray) -> list[list[int]]:
        """For each point (P, 2), the lanes whose surface contains it, nearest centreline first."""
        _, _, dist = self.project(xy)
        widths = np.array([lane.width for lane in self.lanes])
        inside = dist <= widths[None] / 2
        result = []
        for p in range(len(dist)):
            idx = np.flatnonzero(inside[p])
            result.append([int(i) for i in idx[np.argsort(dist[p, idx])]])
        return result

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        """(P,) bool: the point lies inside a junction box."""
        from sim.geometry import points_in_polygon

        xy = np.atleast_2d(xy)
        inside = np.zeros(len(xy), dtype=bool)
        for polygon in self.junctions:
            inside |= points_in_polygon(xy, polygon)
        return inside

    def polylines_of(self, *kinds: LineKind) -> list[np.ndarray]:
        return [p.points for p in self.polylines if p.kind in kinds]


def sample_primitive(shape: Primitive) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = max(2, int(np.ceil(shape.length / SAMPLE_STEP)) + 1)
    s = np.linspace(0.0, shape.length, n)
    return shape.position(s), shape.heading_at(s), s


# --------------------------------------------------------------------------------------------
# Layout description


@dataclass(frozen=True)
class RoadLayout:
    """A finished layout: lane specs plus the extra map features that are not lanes."""

    name: str
    specs: tuple[LaneSpec, ...]
    extra_polylines: tuple[Polyline, ...] = ()
    stop_lines: tuple[tuple[tuple[str, str, int], bool, bool], ...] = ()
    junctions: tuple[np.ndarray, ...] = ()
    # Lane groups (list of lane keys) whose outer edges are road boundaries, with their dividers.
    carriageways: tuple[tuple[tuple[str, str, int], ...], ...] = ()

    def map_data(self) -> MapData:
        lanes = _build_lanes(self.specs)
        polylines = [Polyline(LineKind.CENTERLINE, lane.points) for lane in lanes]
        polylines += _markings(self, lanes)
        polylines += list(self.extra_polylines)
        index = {lane.key: i for i, lane in enumerate(lanes)}
        stops = []
        for key, signal, stop_sign in self.stop_lines:
            lane = lanes[index[key]]
            end = lane.points[-1]
            heading = lane.headings[-1]
            n = np.array([-np.sin(heading), np.cos(heading)]) * lane.width / 2
            stops.append(StopLine(index[key], np.stack([end + n, end - n]), signal, stop_sign))
            polylines.append(Polyline(LineKind.STOP_LINE, np.stack([end + n, end - n])))
        return MapData(
            lanes=tuple(lanes),
            polylines=tuple(polylines),
            stop_lines=tuple(stops),
            junctions=self.junctions,
            specs=self.specs,
        )


def _build_lanes(specs: tuple[LaneSpec, ...]) -> list[Lane]:
    keys = [s.key for s in specs]
    index = {k: i for i, k in enumerate(keys)}
    by_start: dict[str, list[int]] = {}
    for i, s in enumerate(specs):
        by_start.setdefault(s.start_node, []).append(i)
    lanes = []
    for spec in specs:
        points, headings, stations = sample_primitive(spec.shape)
        end = points[-1]
        successors = tuple(
            j
            for j in by_start.get(spec.end_node, [])
            if np.linalg.norm(sample_primitive(specs[j].shape)[0][0] - end) < 0.3
        )
        left = index.get((spec.start_node, spec.end_node, spec.index - 1))
        right = index.get((spec.start_node, spec.end_node, spec.index + 1))
        lanes.append(
            Lane(
                key=spec.key,
                points=points,
                headings=headings,
                stations=stations,
                width=spec.width,
                speed_limit=spec.speed_limit,
                kind=spec.kind,
                successors=successors,
                left=left,
                right=right,
            )
        )
    return lanes


def _markings(layout: RoadLayout, lanes: list[Lane]) -> list[Polyline]:
    """Dividers and boundaries from each carriageway: its lanes side by side, index 0 at the centre."""
    index = {lane.key: i for i, lane in enumerate(lanes)}
    spec_of = {s.key: s for s in layout.specs}
    out = []
    for group in layout.carriageways:
        forward = sorted((k for k in group if not k[0].endswith("~")), key=lambda k: k[2])
        backward = sorted((k for k in group if k[0].endswith("~")), key=lambda k: k[2])
        for side in (forward, backward):
            for a, b in zip(side[:-1], side[1:], strict=True):
                kind = LineKind.DIVIDER_DASHED
                if LaneKind.PARKING in (spec_of[a].kind, spec_of[b].kind):
                    kind = LineKind.DIVIDER_SOLID
                out.append(Polyline(kind, _edge(lanes[index[a]], right=True)))
            if side:
                outer = lanes[index[side[-1]]]
                out.append(Polyline(LineKind.ROAD_BOUNDARY, _edge(outer, right=True)))
        if forward and backward:
            out.append(Polyline(LineKind.CENTRE_YELLOW, _edge(lanes[index[forward[0]]], right=False)))
        elif forward:
            out.append(Polyline(LineKind.ROAD_BOUNDARY, _edge(lanes[index[forward[0]]], right=False)))
    return out


def _edge(lane: Lane, right: bool) -> np.ndarray:
    normal = np.stack([-np.sin(lane.headings), np.cos(lane.headings)], axis=1)
    sign = -1.0 if right else 1.0
    return lane.points + sign * normal * lane.width / 2


# --------------------------------------------------------------------------------------------
# Builders


@dataclass(frozen=True)
class Section:
    """A stretch of a corridor: straight (`radius` None) or an arc of `angle` radians."""

    length: float
    radius: float | None = None
    angle: float = 0.0


def _reference(sections: tuple[Section, ...], start: tuple[float, float], heading: float):
    shapes: list[Primitive] = []
    pos, h = start, heading
    for sec in sections:
        shape: Primitive
        if sec.radius is None:
            shape = Straight(pos, h, sec.length)
        else:
            shape = Arc(pos, h, sec.radius, sec.angle)
        end = shape.position(np.array([shape.length]))[0]
        pos, h = (float(end[0]), float(end[1])), shape.end_heading
        shapes.append(shape)
    return shapes


def corridor(
    name: str,
    sections: tuple[Section, ...],
    lanes_forward: int = 2,
    lanes_backward: int = 0,
    lane_width: float = 3.5,
    speed_limit: float = 13.9,
    parking_right: bool = False,
    start: tuple[float, float] = (0.0, 0.0),
    heading: float = 0.0,
    prefix: str = "c",
) -> RoadLayout:
    """A multi-lane road made of straight and curved sections, one-way or two-way.

    Nodes are `{prefix}0 .. {prefix}K`; forward edges run `c_i -> c_{i+1}`, backward edges
    `c_{i+1}~ -> c_i~` (the tilde marks the opposite carriageway). A parking lane, when present,
    is the rightmost forward lane.
    """
    refs = _reference(sections, start, heading)
    specs: list[LaneSpec] = []
    groups = []
    n_forward = lanes_forward + (1 if parking_right else 0)
    for k, ref in enumerate(refs):
        group = []
        for i in range(n_forward):
            parking = parking_right and i == n_forward - 1
            left_line = 2 if i == 0 else 1
            right_line = 2 if i == n_forward - 1 or (parking_right and i == n_forward - 2) else 1
            spec = LaneSpec(
                f"{prefix}{k}",
                f"{prefix}{k + 1}",
                i,
                ref.offset(-(i + 0.5) * lane_width),
                lane_width,
                speed_limit,
                LaneKind.PARKING if parking else LaneKind.DRIVING,
                (left_line, right_line),
            )
            specs.append(spec)
            group.append(spec.key)
        for j in range(lanes_backward):
            right_line = 2 if j == lanes_backward - 1 else 1
            spec = LaneSpec(
                f"{prefix}{k + 1}~",
                f"{prefix}{k}~",
                j,
                ref.offset((j + 0.5) * lane_width).reversed(),
                lane_width,
                speed_limit,
                LaneKind.DRIVING,
                (2 if j == 0 else 1, right_line),
            )
            specs.append(spec)
            group.append(spec.key)
        groups.append(tuple(group))
    return RoadLayout(name, tuple(specs), carriageways=tuple(groups))


def highway_with_exit(
    name: str,
    length_before: float,
    length_after: float,
    lanes: int = 3,
    lane_width: float = 3.75,
    speed_limit: float = 25.0,
    exit_radius: float = 60.0,
    exit_angle: float = -0.6,
    exit_length: float = 80.0,
) -> RoadLayout:
    """A one-way highway whose rightmost lane gains a deceleration lane that leaves as an exit ramp."""
    main = corridor(
        name,
        (Section(length_before), Section(60.0), Section(length_after)),
        lanes_forward=lanes,
        lane_width=lane_width,
        speed_limit=speed_limit,
    )
    specs = list(main.specs)
    decel = Straight((length_before, -(lanes + 0.5) * lane_width), 0.0, 60.0)
    specs.append(LaneSpec("c1", "c2", lanes, decel, lane_width, speed_limit * 0.8, line_types=(1, 2)))
    bend = Arc((length_before + 60.0, -(lanes + 0.5) * lane_width), 0.0, exit_radius, exit_angle)
    end = bend.position(np.array([bend.length]))[0]
    specs.append(LaneSpec("c2", "x1", lanes, bend, lane_width, speed_limit * 0.6, line_types=(2, 2)))
    specs.append(
        LaneSpec(
            "x1",
            "x2",
            0,
            Straight((float(end[0]), float(end[1])), bend.end_heading, exit_length),
            lane_width,
            speed_limit * 0.6,
            line_types=(2, 2),
        )
    )
    groups = list(main.carriageways)
    groups[1] = groups[1] + (("c1", "c2", lanes),)
    groups.append((("c2", "x1", lanes),))
    groups.append((("x1", "x2", 0),))
    return RoadLayout(name, tuple(specs), carriageways=tuple(groups))


def highway_with_merge(
    name: str,
    length_before: float,
    merge_length: float,
    length_after: float,
    lanes: int = 2,
    lane_width: float = 3.75,
    speed_limit: float = 25.0,
    ramp_length: float = 100.0,
    ramp_angle: float = 0.25,
) -> RoadLayout:
    """A one-way highway joined from the right by an on-ramp whose acceleration lane ends."""
    main = corridor(
        name,
        (Section(length_before), Section(merge_length), Section(length_after)),
        lanes_forward=lanes,
        lane_width=lane_width,
        speed_limit=speed_limit,
    )
    specs = list(main.specs)
    accel_start = np.array([length_before, -(lanes + 0.5) * lane_width])
    ramp_heading = ramp_angle
    ramp_start = accel_start - ramp_length * np.array([np.cos(ramp_heading), np.sin(ramp_heading)])
    # The ramp approaches in a straight line, then an acceleration lane runs beside the highway.
    specs.append(
        LaneSpec(
            "r0",
            "r1",
            0,
            Straight((float(ramp_start[0]), float(ramp_start[1])), ramp_heading, ramp_length),
            lane_width,
            speed_limit * 0.8,
            line_types=(2, 2),
        )
    )
    specs.append(
        LaneSpec(
            "r1",
            "c2",
            lanes,
            Straight((float(accel_start[0]), float(accel_start[1])), 0.0, merge_length),
            lane_width,
            speed_limit,
            line_types=(1, 2),
        )
    )
    groups = list(main.carriageways)
    groups[1] = groups[1] + (("r1", "c2", lanes),)
    groups.append((("r0", "r1", 0),))
    return RoadLayout(name, tuple(specs), carriageways=tuple(groups))


def four_way_junction(
    name: str,
    arm_length: float = 120.0,
    lanes: int = 1,
    lane_width: float = 3.5,
    speed_limit: float = 11.1,
    signalised: bool = False,
    stop_signs: bool = False,
    crossings: bool = True,
) -> RoadLayout:
    """A four-way junction of two two-way roads with `lanes` lanes each way.

    Arms are numbered 0 east, 1 north, 2 west, 3 south. Incoming lanes run `o{a} -> i{a}`,
    outgoing `i{a}~ -> o{a}~`; connectors join `i{a}` to `i{b}~` (right, straight and left turns
    from the innermost lane for left, the outermost for right, every lane straight).
    """
    half = lanes * lane_width + 2.0  # half size of the junction box, with a kerb radius margin
    specs: list[LaneSpec] = []
    groups = []
    for arm in range(4):
        out_heading = arm * np.pi / 2
        direction = np.array([np.cos(out_heading), np.sin(out_heading)])
        far = direction * (half + arm_length)
        in_heading = out_heading + np.pi
        incoming_ref = Straight((float(far[0]), float(far[1])), in_heading, arm_length)
        group = []
        for i in range(lanes):
            inc = LaneSpec(
                f"o{arm}",
                f"i{arm}",
                i,
                incoming_ref.offset(-(i + 0.5) * lane_width),
                lane_width,
                speed_limit,
                line_types=(2 if i == 0 else 1, 2 if i == lanes - 1 else 1),
                priority=1 if arm % 2 == 0 else 0,
            )
            out = LaneSpec(
                f"i{arm}~",
                f"o{arm}~",
                i,
                incoming_ref.offset((i + 0.5) * lane_width).reversed(),
                lane_width,
                speed_limit,
                line_types=(2 if i == 0 else 1, 2 if i == lanes - 1 else 1),
            )
            specs += [inc, out]
            group += [inc.key, out.key]
        groups.append(tuple(group))
    # Connectors
    for a in range(4):
        for turn, b in (("right", (a + 1) % 4), ("straight", (a + 2) % 4), ("left", (a + 3) % 4)):
            lane_range = range(lanes)
            if turn == "left":
                lane_range = range(1)
            elif turn == "right":
                lane_range = range(lanes - 1, lanes)
            for i in lane_range:
                inc = next(s for s in specs if s.key == (f"o{a}", f"i{a}", i))
                start = inc.shape.position(np.array([inc.shape.length]))[0]
                h = inc.shape.end_heading
                j = i if turn == "straight" else (0 if turn == "left" else lanes - 1)
                out = next(s for s in specs if s.key == (f"i{b}~", f"o{b}~", j))
                end = out.shape.position(np.array([0.0]))[0]
                shape: Primitive
                if turn == "straight":
                    shape = Straight(
                        (float(start[0]), float(start[1])), h, float(np.linalg.norm(end - start))
                    )
                else:
                    # Quarter circle: the radius is the distance along the heading to the target line.
                    t = np.array([np.cos(h), np.sin(h)])
                    radius = float(abs(np.dot(end - start, t)))
                    angle = np.pi / 2 if turn == "left" else -np.pi / 2
                    shape = Arc((float(start[0]), float(start[1])), h, radius, angle)
                specs.append(
                    LaneSpec(
                        f"i{a}",
                        f"i{b}~",
                        i,
                        shape,
                        lane_width,
                        speed_limit * (1.0 if turn == "straight" else 0.6),
                        LaneKind.JUNCTION,
                        (0, 0),
                        priority=inc.priority,
                    )
                )
    box = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
    extra: list[Polyline] = []
    if crossings:
        for arm in range(4):
            h = arm * np.pi / 2
            t = np.array([np.cos(h), np.sin(h)])
            n = np.array([-t[1], t[0]])
            road_half = lanes * lane_width
            # Inside the junction box along its border: just past the stop line, where SUMO puts it.
            near, far_ = half - 3.0, half
            polygon = np.stack(
                [
                    t * near + n * road_half,
                    t * far_ + n * road_half,
                    t * far_ - n * road_half,
                    t * near - n * road_half,
                ]
            )
            extra.append(Polyline(LineKind.CROSSING, polygon))
    stop_lines = tuple(
        ((f"o{a}", f"i{a}", i), signalised, stop_signs and a % 2 == 1)
        for a in range(4)
        for i in range(lanes)
        if signalised or stop_signs
    )
    return RoadLayout(
        name,
        tuple(specs),
        extra_polylines=tuple(extra),
        stop_lines=stop_lines,
        junctions=(box,),
        carriageways=tuple(groups),
    )
