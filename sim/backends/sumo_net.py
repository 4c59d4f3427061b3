"""SUMO road networks from our road layouts.

A `RoadLayout` is written as SUMO plain XML (nodes, edges, connections, traffic-light logic,
crossings) and built with the `netconvert` of the eclipse-sumo wheel. The result is cached by the
hash of its inputs in a user cache directory, so a layout is converted once per machine.

How our layout maps onto SUMO:

- Every edge (start node, end node) whose lanes are not junction connectors is a SUMO edge. Each
  lane keeps our centreline as its custom shape. SUMO numbers lanes from the right (0 is the
  outermost, or the sidewalk where there is one); we number them from the road's centre.
- Nodes `X` and `X~` (the two carriageways of a road) and all nodes joined by junction connectors
  form one SUMO node. A junction node takes the junction box as its custom shape, so netconvert
  does not cut the edges back and our stop lines are SUMO's.
- Each junction connector is a SUMO connection with our centreline as its custom shape and our
  speed limit, so SUMO's internal lanes are our connectors.
- A junction with signalised stop lines is a traffic light whose connections and crossings carry
  explicit link indices; its program is set at run time from a `SignalPlan`.
- Each CROSSING polygon becomes a SUMO crossing over the edges whose ends it touches; then every
  edge gets a sidewalk on its right so pedestrians can reach the crossings. SUMO places a crossing
  inside the junction shape along its border, which is where `four_way_junction` draws it.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.backends.base import LaneKey
from sim.geometry import points_in_polygon, wrap_angle
from sim.roads import Lane, LaneKind, LineKind, MapData, RoadLayout
from sim.types import LightState

log = logging.getLogger(__name__)

SIDEWALK_WIDTH = 2.0
CROSSING_WIDTH = 3.0
NETCONVERT_TIMEOUT = 120.0
NETCONVERT_OPTIONS = (
    "--offset.disable-normalization",
    "true",
    "--no-turnarounds",
    "true",
    "--junctions.limit-turn-speed",
    "-1",
    "--no-warnings",
    "true",
)
# Vehicle class of the actors the Simulation places (ego and scripted); parking lanes allow only it.
PLACED_VCLASS = "custom1"


@dataclass(frozen=True)
class SignalLink:
    """One link of a traffic light: a vehicle connection governed by a stop line, or a crossing.

    stop_line: index in map.stop_lines (-1 for a crossing); turn: 's', 'l', 'r' or 'c' (crossing);
    exit: the SUMO edge a vehicle link leads to; crossing: for a vehicle link, the index among this
    light's links of the crossing it leaves through (-1 if none); entering: for a crossing, the stop
    lines whose traffic enters the junction through it.
    """

    stop_line: int
    turn: str
    exit: str = ""
    crossing: int = -1
    entering: tuple[int, ...] = ()


@dataclass(frozen=True)
class SignalNode:
    """A SUMO traffic light: its id and links by link index."""

    tls_id: str
    links: tuple[SignalLink, ...]


@dataclass(frozen=True)
class SumoNetwork:
    """A built network and how our lanes map onto it.

    lanes: our driving lane key -> (SUMO edge id, SUMO lane index); connectors: our junction lane
    key -> SUMO connection (from lane key, to lane key); successors: our lane key -> the next
    non-connector lane keys reachable through it (for routes); signals: the traffic lights.
    """

    net_file: Path
    lanes: dict[LaneKey, tuple[str, int]]
    connectors: dict[LaneKey, tuple[LaneKey, LaneKey]]
    successors: dict[LaneKey, tuple[LaneKey, ...]]
    signals: tuple[SignalNode, ...]

    def sumo_lane(self, key: LaneKey) -> str:
        edge, index = self.lanes[key]
        return f"{edge}_{index}"


@dataclass(frozen=True)
class PlainNetwork:
    """The plain XML files of a layout (file name -> text) and the mappings of `SumoNetwork`."""

    files: dict[str, str]
    lanes: dict[LaneKey, tuple[str, int]]
    connectors: dict[LaneKey, tuple[LaneKey, LaneKey]]
    successors: dict[LaneKey, tuple[LaneKey, ...]]
    signals: tuple[SignalNode, ...]

    def digest(self, version: str) -> str:
        h = hashlib.sha256(version.encode())
        h.update(" ".join(NETCONVERT_OPTIONS).encode())
        for name in sorted(self.files):
            h.update(name.encode())
            h.update(self.files[name].encode())
        return h.hexdigest()[:24]


def _fmt(points: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in points)


def _simplify(points: np.ndarray) -> np.ndarray:
    """Drop interior points of straight runs (a straight lane becomes its two ends)."""
    if len(points) <= 2:
        return points
    d = np.diff(points, axis=0)
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    keep = np.concatenate([[True], np.abs(cross) > 1e-9, [True]])
    return points[keep]


def _edge_id(start: str, end: str) -> str:
    return f"{start}_{end}".replace("~", "r")


class _Groups:
    """Union-find over node names."""

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}

    def find(self, name: str) -> str:
        self.parent.setdefault(name, name)
        while self.parent[name] != name:
            self.parent[name] = self.parent[self.parent[name]]
            name = self.parent[name]
        return name

    def union(self, a: str, b: str) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def _polygon_distance(point: np.ndarray, polygon: np.ndarray) -> float:
    if points_in_polygon(point[None], polygon)[0]:
        return 0.0
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - point, axis=1)))


def plain_network(layout: RoadLayout, map_data: MapData) -> PlainNetwork:
    """The plain XML description of `layout` (see the module docstring)."""
    lanes = map_data.lanes
    connector_ids = {i for i, lane in enumerate(lanes) if lane.kind == LaneKind.JUNCTION}
    groups = _Groups()
    for lane in lanes:
        a, b = lane.key[0], lane.key[1]
        groups.union(a, a.rstrip("~"))
        groups.union(b, b.rstrip("~"))
        if lane.kind == LaneKind.JUNCTION:
            groups.union(a, b)

    # Edges: our non-connector lanes grouped by (start, end); SUMO index from the right.
    edge_lanes: dict[tuple[str, str], list[int]] = {}
    for i, lane in enumerate(lanes):
        if i not in connector_ids:
            edge_lanes.setdefault((lane.key[0], lane.key[1]), []).append(i)
    crossings = [p.points for p in layout.extra_polylines if p.kind == LineKind.CROSSING]
    sidewalks = bool(crossings)
    lane_map: dict[LaneKey, tuple[str, int]] = {}
    for (a, b), ids in edge_lanes.items():
        ordered = sorted(ids, key=lambda i: lanes[i].key[2], reverse=True)  # rightmost first
        for k, i in enumerate(ordered):
            lane_map[lanes[i].key] = (_edge_id(a, b), k + (1 if sidewalks else 0))

    priorities: dict[tuple[str, str], int] = {}
    spec_of = {s.key: s for s in layout.specs}
    for (a, b), ids in edge_lanes.items():
        pair = tuple(sorted((groups.find(a), groups.find(b))))
        prio = max(spec_of[lanes[i].key].priority for i in ids)
        priorities[pair] = max(priorities.get(pair, prio), prio)

    junction_nodes = {groups.find(lanes[i].key[0]) for i in connector_ids}
    ends: dict[str, list[np.ndarray]] = {}
    sections: dict[str, list[np.ndarray]] = {}  # both borders of every lane end at a node
    incoming: dict[str, list[tuple[str, str]]] = {}
    outgoing: dict[str, list[tuple[str, str]]] = {}
    for (a, b), ids in edge_lanes.items():
        left = min(ids, key=lambda i: lanes[i].key[2])
        border = _left_border(lanes[left])
        ends.setdefault(groups.find(a), []).append(border[0])
        ends.setdefault(groups.find(b), []).append(border[-1])
        outgoing.setdefault(groups.find(a), []).append((a, b))
        incoming.setdefault(groups.find(b), []).append((a, b))
        for i in ids:
            for k, node in ((0, a), (-1, b)):
                sections.setdefault(groups.find(node), []).extend(
                    [_left_border(lanes[i])[k], _left_border(lanes[i], -lanes[i].width / 2)[k]]
                )

    stop_at: dict[tuple[str, str], list[int]] = {}
    for n, stop in enumerate(map_data.stop_lines):
        key = lanes[stop.lane].key
        stop_at.setdefault((key[0], key[1]), []).append(n)

    # Connections: our successor graph, connectors collapsed into SUMO connections.
    connections: list[tuple[int, int, int | None]] = []  # (from lane id, to lane id, connector id)
    successors: dict[LaneKey, tuple[LaneKey, ...]] = {}
    connector_map: dict[LaneKey, tuple[LaneKey, LaneKey]] = {}
    for i, lane in enumerate(lanes):
        if i in connector_ids:
            continue
        nexts = []
        for j in lane.successors:
            if j in connector_ids:
                for k in lanes[j].successors:
                    if k not in connector_ids:
                        connections.append((i, k, j))
                        connector_map[lanes[j].key] = (lane.key, lanes[k].key)
                        nexts.append(lanes[k].key)
            else:
                connections.append((i, j, None))
                nexts.append(lanes[j].key)
        successors[lane.key] = tuple(nexts)

    # Crossings: the edges whose junction-side lane ends the polygon touches.
    crossing_defs: list[tuple[str, list[tuple[str, str]]]] = []
    for polygon in crossings:
        touched: list[tuple[str, str]] = []
        node = None
        for (a, b), ids in edge_lanes.items():
            for end, ours in ((b, lanes[ids[0]].points[-1]), (a, lanes[ids[0]].points[0])):
                group = groups.find(end)
                if group in junction_nodes and _polygon_distance(ours, polygon) < 0.5:
                    touched.append((a, b))
                    node = group
        if node is not None and touched:
            crossing_defs.append((node, sorted(set(touched))))

    # Traffic lights: vehicle links then crossings of each signalised node get link indices.
    signal_nodes = sorted(
        {
            groups.find(lanes[stop.lane].key[1])
            for stop in map_data.stop_lines
            if stop.signal and groups.find(lanes[stop.lane].key[1]) in junction_nodes
        }
    )
    link_index: dict[tuple[int, int], tuple[str, int]] = {}
    crossing_index: dict[int, tuple[str, int]] = {}
    signals: list[SignalNode] = []
    for node in signal_nodes:
        links: list[SignalLink] = []
        node_conns = [c for c in connections if groups.find(lanes[c[0]].key[1]) == node]
        node_crossings = [n for n, (cn, _) in enumerate(crossing_defs) if cn == node]
        first_crossing = len(node_conns)
        for k, (i, j, _) in enumerate(node_conns):
            key = lanes[i].key
            stop = next(
                (n for n in stop_at.get((key[0], key[1]), []) if map_data.stop_lines[n].lane == i), -1
            )
            exit_edge = (lanes[j].key[0], lanes[j].key[1])
            crossing = next(
                (
                    first_crossing + m
                    for m, n in enumerate(node_crossings)
                    if exit_edge in crossing_defs[n][1]
                ),
                -1,
            )
            links.append(SignalLink(stop, _turn(lanes[i], lanes[j]), _edge_id(*exit_edge), crossing))
            link_index[(i, j)] = (node, k)
        for m, n in enumerate(node_crossings):
            entering = tuple(
                s
                for edge in crossing_defs[n][1]
                for s in stop_at.get(edge, [])
                if map_data.stop_lines[s].signal
            )
            links.append(SignalLink(-1, "c", entering=entering))
            crossing_index[n] = (node, first_crossing + m)
        signals.append(SignalNode(node, tuple(links)))

    # ---------------------------------------------------------------- XML
    through = {groups.find(lanes[i].key[1]) for i, _, _ in connections}
    nodes_xml = ET.Element("nodes")
    for node in sorted(ends):
        if node in junction_nodes:
            centre = _junction_polygon(layout, np.mean(ends[node], axis=0))
            position = centre.mean(axis=0)
        else:
            position = np.mean(ends[node], axis=0)
        attrs = {"id": node, "x": f"{position[0]:.3f}", "y": f"{position[1]:.3f}"}
        if node in junction_nodes:
            stops = [s for e in incoming.get(node, []) for s in stop_at.get(e, [])]
            if node in signal_nodes:
                attrs["type"] = "traffic_light"
                attrs["tlType"] = "static"
            elif (
                stops
                and all(map_data.stop_lines[s].stop_sign for s in stops)
                and len({(lanes[map_data.stop_lines[s].lane].key[:2]) for s in stops})
                == len(incoming.get(node, []))
            ):
                attrs["type"] = "allway_stop"
            elif any(map_data.stop_lines[s].stop_sign for s in stops):
                attrs["type"] = "priority_stop"
            else:
                attrs["type"] = "priority"
            attrs["shape"] = _fmt(centre)
        elif node not in through:
            attrs["type"] = "dead_end"
        else:
            # A thin box across the road: a custom shape keeps netconvert from cutting the edges back.
            attrs["type"] = "priority"
            attrs["shape"] = _fmt(_cross_section(np.array(sections[node])))
        ET.SubElement(nodes_xml, "node", attrs)

    edges_xml = ET.Element("edges")
    for (a, b), ids in sorted(edge_lanes.items()):
        left = min(ids, key=lambda i: lanes[i].key[2])
        pair = tuple(sorted((groups.find(a), groups.find(b))))
        attrs = {
            "id": _edge_id(a, b),
            "from": groups.find(a),
            "to": groups.find(b),
            "numLanes": str(len(ids) + (1 if sidewalks else 0)),
            "priority": str(priorities[pair]),
            "spreadType": "right",
            "shape": _fmt(_simplify(_left_border(lanes[left]))),
        }
        edge = ET.SubElement(edges_xml, "edge", attrs)
        if sidewalks:
            right = max(ids, key=lambda i: lanes[i].key[2])
            path = _left_border(lanes[right], -(lanes[right].width + SIDEWALK_WIDTH) / 2)
            ET.SubElement(
                edge,
                "lane",
                {
                    "index": "0",
                    "width": f"{SIDEWALK_WIDTH:.2f}",
                    "allow": "pedestrian",
                    "shape": _fmt(_simplify(path)),
                },
            )
        for i in sorted(ids, key=lambda i: lane_map[lanes[i].key][1]):
            lane = lanes[i]
            lane_attrs = {
                "index": str(lane_map[lane.key][1]),
                "width": f"{lane.width:.3f}",
                "speed": f"{lane.speed_limit:.3f}",
                "shape": _fmt(_simplify(lane.points)),
            }
            if lane.kind == LaneKind.PARKING:
                lane_attrs["allow"] = PLACED_VCLASS
            elif sidewalks:
                lane_attrs["disallow"] = "pedestrian"
            ET.SubElement(edge, "lane", lane_attrs)

    conns_xml = ET.Element("connections")
    has_conn = {lanes[i].key[:2] for i, _, _ in connections}
    for a, b in sorted(edge_lanes):
        if (a, b) not in has_conn and outgoing.get(groups.find(b)):
            ET.SubElement(conns_xml, "connection", {"from": _edge_id(a, b)})  # a dead end: none
    for i, j, via in connections:
        fa, fb = lanes[i].key[:2]
        ta, tb = lanes[j].key[:2]
        attrs = {
            "from": _edge_id(fa, fb),
            "to": _edge_id(ta, tb),
            "fromLane": str(lane_map[lanes[i].key][1]),
            "toLane": str(lane_map[lanes[j].key][1]),
        }
        if via is not None:
            attrs["speed"] = f"{lanes[via].speed_limit:.3f}"
            attrs["shape"] = _fmt(_simplify(lanes[via].points))
        ET.SubElement(conns_xml, "connection", attrs)
    for n, (node, edges) in enumerate(crossing_defs):
        attrs = {
            "node": node,
            "edges": " ".join(_edge_id(a, b) for a, b in edges),
            "priority": "true",
            "width": f"{CROSSING_WIDTH:.2f}",
        }
        if n in crossing_index:
            attrs["linkIndex"] = str(crossing_index[n][1])
        ET.SubElement(conns_xml, "crossing", attrs)

    files = {"net.nod.xml": _xml(nodes_xml), "net.edg.xml": _xml(edges_xml), "net.con.xml": _xml(conns_xml)}
    if signals:
        tll = ET.Element("tlLogics")
        for signal in signals:
            logic = ET.SubElement(
                tll, "tlLogic", {"id": signal.tls_id, "type": "static", "programID": "0", "offset": "0"}
            )
            # Placeholder: the program is set at run time from the scene's SignalPlan.
            ET.SubElement(logic, "phase", {"duration": "1000", "state": "r" * len(signal.links)})
        for (i, j), (node, k) in sorted(link_index.items(), key=lambda item: item[1]):
            fa, fb = lanes[i].key[:2]
            ta, tb = lanes[j].key[:2]
            ET.SubElement(
                tll,
                "connection",
                {
                    "from": _edge_id(fa, fb),
                    "to": _edge_id(ta, tb),
                    "fromLane": str(lane_map[lanes[i].key][1]),
                    "toLane": str(lane_map[lanes[j].key][1]),
                    "tl": node,
                    "linkIndex": str(k),
                },
            )
        files["net.tll.xml"] = _xml(tll)
    return PlainNetwork(files, lane_map, connector_map, successors, tuple(signals))


def _xml(root: ET.Element) -> str:
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def _left_border(lane: Lane, offset: float | None = None) -> np.ndarray:
    """The lane's centreline shifted left by `offset` (default: half its width, its left border)."""
    normal = np.stack([-np.sin(lane.headings), np.cos(lane.headings)], axis=1)
    return lane.points + normal * (lane.width / 2 if offset is None else offset)


def _cross_section(points: np.ndarray, thickness: float = 0.05) -> np.ndarray:
    """A thin rectangle around points that lie (nearly) on one line across the road."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    along, normal = vt[0], np.array([-vt[0][1], vt[0][0]])
    t = (points - centre) @ along
    lo, hi = centre + t.min() * along, centre + t.max() * along
    return np.stack(
        [lo - thickness * normal, hi - thickness * normal, hi + thickness * normal, lo + thickness * normal]
    )


def _junction_polygon(layout: RoadLayout, near: np.ndarray) -> np.ndarray:
    """The junction box containing (or nearest) `near`."""
    boxes = list(layout.junctions)
    if not boxes:
        raise ValueError(f"layout {layout.name}: junction connectors but no junction polygon")
    return min(boxes, key=lambda box: _polygon_distance(near, box))


def _turn(incoming: Lane, outgoing: Lane) -> str:
    """SUMO's direction of a connection: 's'traight, 'l'eft or 'r'ight."""
    turn = float(wrap_angle(outgoing.headings[0] - incoming.headings[-1]))
    if turn > 0.5:
        return "l"
    if turn < -0.5:
        return "r"
    return "s"


# -------------------------------------------------------------------- signal states


def link_states(signal: SignalNode, stop_states: np.ndarray) -> str:
    """SUMO's state string for one light from the LightState of every map stop line.

    A green stop line gives its links 'G', except that left turns are permissive ('g': they yield
    to oncoming traffic) and so are right turns that merge into the exit of a green straight link
    from another arm. A crossing is green when every stop line entering through it is red and no
    straight link leaving through it is green or yellow; turning traffic keeps priority over it
    (pedestrians wait for a gap), so that a green turn is never slowed by an empty crossing.
    """
    chars = ["r"] * len(signal.links)
    for k, link in enumerate(signal.links):
        if link.turn != "c":
            continue
        entering_red = all(int(stop_states[s]) == LightState.RED for s in link.entering)
        leaving = any(
            other.crossing == k
            and other.turn == "s"
            and int(stop_states[other.stop_line]) in (LightState.GREEN, LightState.YELLOW)
            for other in signal.links
        )
        chars[k] = "G" if entering_red and not leaving else "r"
    for k, link in enumerate(signal.links):
        if link.turn == "c":
            continue
        state = LightState(int(stop_states[link.stop_line])) if link.stop_line >= 0 else LightState.OFF
        if state == LightState.GREEN:
            merges = link.turn == "r" and any(
                other.turn == "s"
                and other.exit == link.exit
                and other.stop_line != link.stop_line
                and int(stop_states[other.stop_line]) == LightState.GREEN
                for other in signal.links
            )
            chars[k] = "g" if link.turn == "l" or merges else "G"
        elif state == LightState.YELLOW:
            chars[k] = "y"
        elif state == LightState.RED:
            chars[k] = "r"
        else:
            chars[k] = "O"
    return "".join(chars)


SUMO_LIGHT = {
    "G": LightState.GREEN,
    "g": LightState.GREEN,
    "y": LightState.YELLOW,
    "Y": LightState.YELLOW,
    "r": LightState.RED,
    "R": LightState.RED,
    "u": LightState.RED,
    "s": LightState.RED,
    "o": LightState.OFF,
    "O": LightState.OFF,
}


# -------------------------------------------------------------------- building and caching


def sumo_home() -> Path:
    """The SUMO installation of the eclipse-sumo wheel."""
    try:
        import sumo
    except ImportError as exc:
        raise RuntimeError(
            "the SUMO backend needs the sumo extra: pip install 'sparc-sim[sumo]' (libsumo, eclipse-sumo)"
        ) from exc
    return Path(sumo.SUMO_HOME)


def cache_dir() -> Path:
    """Where built networks are kept: $SPARC_SIM_CACHE, else $XDG_CACHE_HOME/sparc-sim, else
    ~/.cache/sparc-sim; networks go under its `sumo-nets`."""
    root = os.environ.get("SPARC_SIM_CACHE")
    if root:
        return Path(root) / "sumo-nets"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "sparc-sim" / "sumo-nets"


def _sumo_version(home: Path) -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # noqa: BLE001 - any way of naming the build is good enough for the hash
        return str(home)


def build_network(layout: RoadLayout, map_data: MapData) -> SumoNetwork:
    """The SUMO network of `layout`, from the cache or built now with netconvert."""
    plain = plain_network(layout, map_data)
    home = sumo_home()
    target = cache_dir() / plain.digest(_sumo_version(home))
    net_file = target / "net.net.xml"
    if not net_file.exists():
        _netconvert(plain, home, target)
    return SumoNetwork(net_file, plain.lanes, plain.connectors, plain.successors, plain.signals)


def _netconvert(plain: PlainNetwork, home: Path, target: Path) -> None:
    """Run netconvert in a fresh directory and move the result into place atomically."""
    target.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".build-", dir=target.parent))
    try:
        for name, text in plain.files.items():
            (work / name).write_text(text)
        cmd = [str(home / "bin" / "netconvert"), "--node-files", "net.nod.xml", "--edge-files", "net.edg.xml"]
        cmd += ["--connection-files", "net.con.xml"]
        if "net.tll.xml" in plain.files:
            cmd += ["--tllogic-files", "net.tll.xml"]
        cmd += ["--output-file", "net.net.xml", *NETCONVERT_OPTIONS]
        env = dict(os.environ, SUMO_HOME=str(home))
        result = subprocess.run(
            cmd, cwd=work, env=env, capture_output=True, text=True, timeout=NETCONVERT_TIMEOUT, check=False
        )
        if result.returncode != 0 or not (work / "net.net.xml").exists():
            message = (result.stderr or result.stdout).strip().splitlines()
            raise RuntimeError(f"netconvert failed for {target.name}: {' | '.join(message[-3:])}")
        if result.stderr.strip():
            log.debug("netconvert %s: %s", target.name, result.stderr.strip())
        try:
            os.replace(work, target)
        except OSError:
            if not (target / "net.net.xml").exists():  # another process won the race otherwise
                raise
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
