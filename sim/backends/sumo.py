"""SUMO traffic backend through libsumo.

The road network is our layout converted by `sim.backends.sumo_net` (cached by content hash), so
SUMO's lanes, junction connectors, stop lines and crossings are the MapData's. Background vehicles
are SUMO vehicles (IDM car following, SUMO's lane changing) on routes along our lane graph, flows
add vehicles at lane starts, and pedestrians are SUMO persons walking the sidewalks and crossings.
The ego and the scripted actors are SUMO vehicles placed every tick with `vehicle.moveToXY`
(keepRoute 2: exactly where our dynamics put them) at our speed, so SUMO traffic follows, brakes
for and yields to them; a scripted actor off every lane (a pedestrian waiting on the kerb) is kept
out of SUMO until it steps onto one. The traffic lights run the scene's SignalPlan and are read
back per map stop line. SUMO's random seed is the traffic seed, so runs are deterministic.

libsumo runs one simulation per process: while one SumoBackend holds it, a second is refused with
an error. The simulation ends with `close()`, at interpreter exit, and on SIGTERM (turned into
SystemExit so that `finally` blocks run); libsumo runs inside this process, so nothing is left
behind.

States are read with plain getters: with libsumo they are cheaper than subscriptions
(REFERENCE.md section 4; `bench/traffic.py` measures both), and mapped over the id lists, so that
a tick makes no Python call per vehicle.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import os
import signal
import tempfile
import threading
from itertools import chain
from pathlib import Path
from types import FrameType
from typing import NamedTuple

import libsumo
import numpy as np
from libsumo import _libsumo

from sim.backends.base import FlowSpec, PedestrianSpec, PlacedActor, SignalPlan, SpawnSpec, TrafficSpec
from sim.backends.sumo_net import (
    PLACED_VCLASS,
    SUMO_LIGHT,
    SumoNetwork,
    build_network,
    cache_dir,
    link_states,
)
from sim.roads import MapData, RoadLayout
from sim.types import ACTOR_SIZE, DT, ActorArray, ActorKind, EgoState, LightState

log = logging.getLogger(__name__)

FLOW_CLEAR = 12.0  # m: a flow waits while its last vehicle is still this close to the lane start
ROUTE_MAX_EDGES = 40
PLACED_TYPE = "placed"
WALKER_TYPE = "walker"

# The SWIG functions under libsumo's Python wrappers: each wrapper is one more Python call, and at
# 200 vehicles the ~600 getter calls a tick take a third longer through them.
_vehicle_ids = _libsumo.vehicle_getIDList
_vehicle_position = _libsumo.vehicle_getPosition
_vehicle_angle = _libsumo.vehicle_getAngle
_vehicle_speed = _libsumo.vehicle_getSpeed
_person_ids = _libsumo.person_getIDList
_person_position = _libsumo.person_getPosition
_person_angle = _libsumo.person_getAngle
_person_speed = _libsumo.person_getSpeed

_VCLASS = {
    ActorKind.CAR: "passenger",
    ActorKind.TRUCK: "truck",
    ActorKind.BUS: "bus",
    ActorKind.BICYCLE: "bicycle",
    ActorKind.MOTORCYCLE: "motorcycle",
    ActorKind.EMERGENCY: "emergency",
}


def _vtypes_xml() -> str:
    """Vehicle types: IDM with highway-env's time gap, no speed deviation (deterministic)."""
    rows = []
    for kind, vclass in _VCLASS.items():
        length, width, height = ACTOR_SIZE[kind]
        rows.append(
            f'  <vType id="{kind.name.lower()}" vClass="{vclass}" length="{length}" width="{width}" '
            f'height="{height}" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9.0" '
            f'tau="1.5" minGap="2.5" speedFactor="1" speedDev="0"/>'
        )
    # Placed actors never drive themselves; any speed we give them must be allowed on any lane.
    rows.append(
        f'  <vType id="{PLACED_TYPE}" vClass="{PLACED_VCLASS}" minGap="0" maxSpeed="100" speedFactor="10" '
        'speedDev="0"/>'
    )
    length, width, height = ACTOR_SIZE[ActorKind.PEDESTRIAN]
    rows.append(
        f'  <vType id="{WALKER_TYPE}" vClass="pedestrian" length="{length}" width="{width}" '
        f'height="{height}" speedDev="0"/>'
    )
    return "<additional>\n" + "\n".join(rows) + "\n</additional>\n"


def _vtypes_file() -> Path:
    text = _vtypes_xml()
    path = cache_dir() / f"vtypes-{hashlib.sha256(text.encode()).hexdigest()[:16]}.add.xml"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------ one simulation per process

_holder: SumoBackend | None = None
_sigterm_installed = False


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def _acquire(backend: SumoBackend) -> None:
    global _holder, _sigterm_installed
    if _holder is not None and _holder is not backend:
        raise RuntimeError(
            "libsumo runs one simulation per process and another SumoBackend holds it: close that one "
            "first, or run each route in its own worker process (as the runner's executors do)"
        )
    if _holder is None and libsumo.isLoaded():
        raise RuntimeError("a libsumo simulation not started by SumoBackend is running in this process")
    _holder = backend
    # Only where nobody else handles SIGTERM: then `finally` blocks (and `close`) run on it.
    main = threading.current_thread() is threading.main_thread()
    if main and signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, _on_sigterm)
        _sigterm_installed = True


def _release(backend: SumoBackend) -> None:
    global _holder, _sigterm_installed
    if _holder is not backend:
        return
    _holder = None
    main = threading.current_thread() is threading.main_thread()
    if _sigterm_installed and main and signal.getsignal(signal.SIGTERM) is _on_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        _sigterm_installed = False


def _close_at_exit() -> None:
    if _holder is not None:
        _holder.close()


atexit.register(_close_at_exit)


# ------------------------------------------------------------------------ the backend


class SumoBackend:
    """TrafficBackend on SUMO (see the module docstring)."""

    def __init__(self) -> None:
        self._open = False
        self._net: SumoNetwork | None = None
        self._map: MapData | None = None

    # ---------------------------------------------------------------- lifecycle
    def reset(self, layout: RoadLayout, map_data: MapData, traffic: TrafficSpec, ego: EgoState) -> None:
        self.close()
        _acquire(self)
        try:
            self._start(layout, map_data, traffic)
        except BaseException:
            self.close()
            raise

    def _start(self, layout: RoadLayout, map_data: MapData, traffic: TrafficSpec) -> None:
        self._map = map_data
        self._net = build_network(layout, map_data)
        libsumo.start(
            [
                "sumo",
                "--net-file",
                str(self._net.net_file),
                "--additional-files",
                str(_vtypes_file()),
                "--step-length",
                f"{DT}",
                "--seed",
                str(traffic.seed % 2**31),
                "--collision.action",
                "none",
                "--time-to-teleport",
                "-1",
                "--ignore-route-errors",
                "true",
                # Background vehicles start where the scene puts them, as on highway-env: only an
                # overlap delays an insertion, and only that vehicle's.
                "--insertion-checks",
                "collision",
                "--eager-insert",
                "true",
                "--xml-validation",
                "never",
                "--no-step-log",
                "true",
                "--no-warnings",
                "true",
            ]
        )
        self._open = True
        self._traffic = traffic
        self._rng = np.random.default_rng(traffic.seed)
        self._time = 0.0
        self._next_id = 1000
        self._ids: dict[str, int] = {}
        # id, kind, length, width, height, front bumper to box centre, light on
        self._info: dict[str, tuple[float, ...]] = {}
        self._fixed: _Fixed | None = None
        self._placed: dict[int, PlacedActor] = {}
        self._in_sumo: set[int] = set()
        self._on_lane: dict[tuple[float, float], bool] = {}
        self._routes = 0
        self._flow_next = [f.start + self._rng.uniform(0, f.jitter) for f in traffic.flows]
        self._flow_last: list[str | None] = [None] * len(traffic.flows)
        self._waiting: list[tuple[str, PedestrianSpec]] = []
        self._ego_xy = np.zeros(2)
        anchor = next(iter(self._net.lanes.values()))[0]
        libsumo.route.add("placed", [anchor])
        self._setup_signals(traffic.signals)
        for spawn in traffic.vehicles:
            self._spawn(spawn)
        for spec in traffic.pedestrians:
            pid = self._new_id("w")
            if spec.trigger_distance is None:
                self._add_person(pid, spec, max(spec.depart, 0.0))
            else:
                self._waiting.append((pid, spec))

    def close(self) -> None:
        if self._open:
            self._open = False
            try:
                libsumo.close()
            except Exception as exc:  # noqa: BLE001 - closing must not raise over the real error
                log.debug("libsumo.close: %s", exc)
        _release(self)

    # ---------------------------------------------------------------- traffic lights
    def _setup_signals(self, plan: SignalPlan | None) -> None:
        assert self._net is not None and self._map is not None
        self._light_links: list[tuple[int, list[int]]] = []  # per stop line: (signal, link indices)
        for stop_index in range(len(self._map.stop_lines)):
            for n, node in enumerate(self._net.signals):
                links = [k for k, link in enumerate(node.links) if link.stop_line == stop_index]
                if links:
                    self._light_links.append((n, links))
                    break
            else:
                self._light_links.append((-1, []))
        if not self._net.signals:
            return
        plan = plan if plan is not None else SignalPlan.two_phase(self._map)
        if len(plan.phases[0].states) != len(self._map.stop_lines):
            raise ValueError(
                f"SignalPlan has {len(plan.phases[0].states)} states a phase for "
                f"{len(self._map.stop_lines)} stop lines"
            )
        current, left = plan.phase_at(0.0)
        for node in self._net.signals:
            phases = [
                libsumo.trafficlight.Phase(p.duration, link_states(node, np.array(p.states)))
                for p in plan.phases
            ]
            libsumo.trafficlight.setProgramLogic(
                node.tls_id, libsumo.trafficlight.Logic("sparc", 0, current, phases)
            )
            libsumo.trafficlight.setProgram(node.tls_id, "sparc")
            libsumo.trafficlight.setPhase(node.tls_id, current)
            libsumo.trafficlight.setPhaseDuration(node.tls_id, left)

    def lights(self) -> np.ndarray:
        """(S,) LightState per map stop line during the step that just ended: the most permissive
        state among the stop line's links (all of a stop line's links share one in our plans)."""
        assert self._net is not None
        out = np.full(len(self._light_links), int(LightState.OFF), dtype=np.int8)
        states = [libsumo.trafficlight.getRedYellowGreenState(node.tls_id) for node in self._net.signals]
        for i, (n, links) in enumerate(self._light_links):
            if n >= 0:
                out[i] = min(int(SUMO_LIGHT[states[n][k]]) for k in links)
        return out

    # ---------------------------------------------------------------- background traffic
    def _new_id(self, prefix: str) -> str:
        sumo_id = f"{prefix}{self._next_id}"
        self._ids[sumo_id] = self._next_id
        self._next_id += 1
        return sumo_id

    def _route(self, start: tuple[str, str, int], destination: str | None) -> list[str]:
        """SUMO edges from our lane `start` to a lane ending at `destination` (None: a seeded random
        walk through the lane graph to a dead end)."""
        assert self._net is not None
        successors = self._net.successors
        keys = [start]
        if destination is not None:
            frontier, parent = [start], {start: start}
            found = start if start[1] == destination else None
            while frontier and found is None:
                nxt = []
                for key in frontier:
                    for succ in successors.get(key, ()):
                        if succ not in parent:
                            parent[succ] = key
                            nxt.append(succ)
                            if succ[1] == destination:
                                found = succ
                frontier = nxt
            if found is None:
                raise ValueError(f"no route from lane {start} to node {destination!r}")
            keys = [found]
            while keys[-1] != start:
                keys.append(parent[keys[-1]])
            keys.reverse()
        else:
            while len(keys) < ROUTE_MAX_EDGES and successors.get(keys[-1]):
                options = successors[keys[-1]]
                keys.append(options[int(self._rng.integers(len(options)))])
        edges: list[str] = []
        for key in keys:
            edge = self._net.lanes[key][0]
            if not edges or edges[-1] != edge:
                edges.append(edge)
        return edges

    def _spawn(self, spawn: SpawnSpec) -> str:
        assert self._net is not None
        vid = self._new_id("b")
        route = f"r{self._routes}"
        self._routes += 1
        libsumo.route.add(route, self._route(spawn.lane, spawn.destination))
        _, lane_index = self._net.lanes[spawn.lane]
        libsumo.vehicle.add(
            vid,
            route,
            typeID=spawn.kind.name.lower() if spawn.kind in _VCLASS else "car",
            departLane=str(lane_index),
            departPos=f"{max(spawn.station, 0.0):.3f}",
            departSpeed=f"{max(spawn.speed, 0.0):.3f}",
        )
        libsumo.vehicle.setMaxSpeed(vid, max(spawn.target_speed, 0.1))
        if not self._traffic.lane_change:
            libsumo.vehicle.setLaneChangeMode(vid, 0)
        size = ACTOR_SIZE[spawn.kind]
        self._info[vid] = (self._ids[vid], int(spawn.kind), *size, size[0] / 2, 0.0)
        return vid

    def _run_flows(self) -> None:
        if not self._traffic.flows:
            return
        for k, flow in enumerate(self._traffic.flows):
            if self._time < self._flow_next[k] or self._time > flow.stop or not self._flow_clear(k, flow):
                continue
            self._flow_last[k] = self._spawn(
                SpawnSpec(flow.lane, 0.0, flow.speed, flow.speed, flow.kind, flow.destination)
            )
            self._flow_next[k] = self._time + flow.headway + self._rng.uniform(0, flow.jitter)

    def _flow_clear(self, k: int, flow: FlowSpec) -> bool:
        last = self._flow_last[k]
        if last is None:
            return True
        try:
            lane = libsumo.vehicle.getLaneID(last)
        except libsumo.TraCIException:
            return True  # it has left the simulation
        if not lane:
            return False  # not inserted yet
        assert self._net is not None
        if lane != self._net.sumo_lane(flow.lane):
            return True
        return libsumo.vehicle.getLanePosition(last) - libsumo.vehicle.getLength(last) > FLOW_CLEAR

    def _add_person(self, pid: str, spec: PedestrianSpec, depart: float) -> None:
        start_edge, start_pos, _ = libsumo.simulation.convertRoad(*spec.start, False, "pedestrian")
        end_edge, end_pos, _ = libsumo.simulation.convertRoad(*spec.end, False, "pedestrian")
        for edge, point in ((start_edge, spec.start), (end_edge, spec.end)):
            if edge.startswith(":"):
                raise ValueError(f"pedestrian point {point} is inside a junction: put it on a sidewalk")
        stages = libsumo.simulation.findIntermodalRoute(
            start_edge, end_edge, modes="", departPos=start_pos, arrivalPos=end_pos
        )
        edges = [e for stage in stages for e in stage.edges]
        if not edges:
            raise ValueError(f"no walkable path from {spec.start} to {spec.end}")
        libsumo.person.add(pid, start_edge, start_pos, depart=depart, typeID=WALKER_TYPE)
        libsumo.person.appendWalkingStage(pid, edges, end_pos, speed=spec.speed)
        self._info[pid] = (
            self._ids[pid],
            int(ActorKind.PEDESTRIAN),
            *ACTOR_SIZE[ActorKind.PEDESTRIAN],
            0.0,
            0.0,
        )

    def _trigger_pedestrians(self) -> None:
        if not self._waiting:
            return
        still = []
        for pid, spec in self._waiting:
            assert spec.trigger_distance is not None
            if (
                math.hypot(spec.start[0] - self._ego_xy[0], spec.start[1] - self._ego_xy[1])
                <= spec.trigger_distance
            ):
                self._add_person(pid, spec, self._time)
            else:
                still.append((pid, spec))
        self._waiting = still

    # ---------------------------------------------------------------- placed actors
    def place(self, actors: list[PlacedActor]) -> None:
        seen = set()
        for actor in actors:
            seen.add(actor.id)
            self._placed[actor.id] = actor
            if actor.id == 0:
                self._ego_xy = np.array([actor.x, actor.y])
            elif not self._touches_lane(actor):
                self._remove_placed(actor.id)
                continue
            vid = f"p{actor.id}"
            if actor.id not in self._in_sumo:
                libsumo.vehicle.add(
                    vid,
                    "placed",
                    typeID=PLACED_TYPE,
                    departLane="best",
                    departSpeed=f"{max(actor.speed, 0.0):.3f}",
                )
                libsumo.vehicle.setLength(vid, actor.lwh[0])
                libsumo.vehicle.setWidth(vid, actor.lwh[1])
                libsumo.vehicle.setSpeedMode(vid, 0)
                libsumo.vehicle.setLaneChangeMode(vid, 0)
                self._in_sumo.add(actor.id)
            c, s = math.cos(actor.yaw), math.sin(actor.yaw)
            half = actor.lwh[0] / 2
            libsumo.vehicle.setSpeed(vid, max(actor.speed, 0.0))
            try:
                libsumo.vehicle.moveToXY(
                    vid, "", -1, actor.x + half * c, actor.y + half * s, 90.0 - math.degrees(actor.yaw), 2
                )
            except libsumo.TraCIException as exc:  # far from any lane: SUMO cannot hold it
                log.debug("actor %d not placed in SUMO: %s", actor.id, exc)
                self._remove_placed(actor.id)
        for actor_id in [a for a in self._placed if a not in seen]:
            self._remove_placed(actor_id)
            del self._placed[actor_id]

    def _touches_lane(self, actor: PlacedActor) -> bool:
        """Whether a scripted actor stands on a lane (cached for actors that do not move)."""
        assert self._map is not None
        key = (round(actor.x, 2), round(actor.y, 2))
        hit = self._on_lane.get(key)
        if hit is None:
            hit = bool(self._map.lanes_at(np.array([[actor.x, actor.y]]))[0])
            if actor.speed == 0.0:
                self._on_lane[key] = hit
        return hit

    def _remove_placed(self, actor_id: int) -> None:
        if actor_id in self._in_sumo:
            self._in_sumo.discard(actor_id)
            try:
                libsumo.vehicle.remove(f"p{actor_id}")
            except libsumo.TraCIException as exc:
                log.debug("removing actor %d: %s", actor_id, exc)

    # ---------------------------------------------------------------- stepping and reading
    def step(self, dt: float) -> None:
        self._trigger_pedestrians()
        self._run_flows()
        for _ in range(max(1, round(dt / DT))):
            libsumo.simulationStep()
        self._time += dt

    def actors(self) -> ActorArray:
        placed = [a for a in self._placed.values() if a.id != 0]
        # (id, kind, length, width, height, front bumper to box centre, light on) per actor
        ours = [(a.id, int(a.kind), *a.lwh, 0.0, float(a.light_on)) for a in placed]
        key = (_vehicle_ids(), _person_ids(), ours)
        fixed = self._fixed
        if fixed is None or key != fixed.key:  # usually the same actors as last tick
            fixed = self._fixed = self._fixed_part(key)
        vids, pids, n = fixed.vids, fixed.pids, len(fixed.id)
        # All positions (x, y), then all headings (clockwise from north in degrees), then all
        # speeds, in one pass that makes no Python call per actor. SUMO's convention: a vehicle's
        # position is its front bumper; ours are box centres.
        state = np.fromiter(
            chain(
                chain.from_iterable((a.x, a.y) for a in placed),
                chain.from_iterable(map(_vehicle_position, vids)),
                chain.from_iterable(map(_person_position, pids)),
                (90.0 - math.degrees(a.yaw) for a in placed),
                map(_vehicle_angle, vids),
                map(_person_angle, pids),
                (a.speed for a in placed),
                map(_vehicle_speed, vids),
                map(_person_speed, pids),
            ),
            np.float64,
            4 * n,
        )
        yaw = np.radians(90.0 - state[2 * n : 3 * n])
        heading = np.empty((n, 2))
        heading[:, 0] = np.cos(yaw)
        heading[:, 1] = np.sin(yaw)
        front = state[: 2 * n].reshape(n, 2)
        xyz = np.concatenate([front - heading * fixed.offset, fixed.half_height], axis=1)
        velocity = state[3 * n :, None] * heading
        if fixed.order is not None:
            xyz, yaw, velocity = xyz[fixed.order], yaw[fixed.order], velocity[fixed.order]
        return ActorArray(
            id=fixed.id,
            kind=fixed.kind,
            xyz=xyz,
            yaw=yaw,
            lwh=fixed.lwh,
            velocity=velocity,
            valid=fixed.valid,
            light_on=fixed.light_on,
        )

    def _fixed_part(self, key: tuple) -> _Fixed:
        vehicle_ids, pids, ours = key
        vids = [v for v in vehicle_ids if v[0] != "p"]
        static = np.array(ours + [self._info[v] for v in (*vids, *pids)], dtype=np.float64).reshape(-1, 7)
        ids = static[:, 0].astype(np.int64)
        order = np.argsort(ids, kind="stable") if np.any(ids[1:] <= ids[:-1]) else None
        # Contiguous, so that ActorArray takes them as they are (it freezes them: ticks share them).
        columns = (
            ids,
            static[:, 1].astype(np.int8),
            static[:, 2:5],
            np.ones(len(ids), dtype=bool),
            static[:, 6] > 0,
        )
        if order is not None:
            columns = tuple(column[order] for column in columns)
        return _Fixed(
            key, vids, pids, static[:, 5:6], static[:, 4:5] / 2, order, *map(np.ascontiguousarray, columns)
        )


class _Fixed(NamedTuple):
    """The readout's part that holds while SUMO has the same actors and the placed ones keep their
    id, kind, size and light: the SUMO ids to read, per-actor columns in read order (offset: front
    bumper to box centre; half_height: box centre height), `order` from read order to ascending ids
    (None: already ascending), and the ActorArray columns that do not move, in id order."""

    key: tuple
    vids: list[str]
    pids: tuple[str, ...]
    offset: np.ndarray
    half_height: np.ndarray
    order: np.ndarray | None
    id: np.ndarray
    kind: np.ndarray
    lwh: np.ndarray
    valid: np.ndarray
    light_on: np.ndarray
