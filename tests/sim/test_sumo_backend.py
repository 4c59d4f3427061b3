"""The SUMO backend: SUMO's network is our map, the ego is exactly where our dynamics put it,
lights cycle as programmed, pedestrians cross and stop traffic, one simulation per process."""

import os
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")

from sim.backends import make_backend  # noqa: E402
from sim.backends.base import (  # noqa: E402
    FlowSpec,
    PedestrianSpec,
    PlacedActor,
    SignalPhase,
    SignalPlan,
    SpawnSpec,
    TrafficSpec,
)
from sim.backends.sumo import SumoBackend  # noqa: E402
from sim.backends.sumo_net import build_network  # noqa: E402
from sim.geometry import points_in_polygon, resample_polyline, wrap_angle  # noqa: E402
from sim.roads import (  # noqa: E402
    LineKind,
    Section,
    corridor,
    four_way_junction,
    highway_with_exit,
    highway_with_merge,
)
from sim.types import DT, EGO_LWH, ActorKind, EgoState, LightState  # noqa: E402

LAYOUTS = {
    "signalised junction": four_way_junction("fw", 60.0, signalised=True),
    "two-lane junction with stop signs": four_way_junction("fw2", 60.0, lanes=2, stop_signs=True),
    "two-way curved road with parking": corridor(
        "c", (Section(80.0), Section(60.0, 150.0, 0.4), Section(80.0)), 2, 1, parking_right=True
    ),
    "highway exit": highway_with_exit("hx", 120.0, 80.0, lanes=3),
    "highway merge": highway_with_merge("hm", 100.0, 90.0, 100.0),
}


@pytest.fixture(autouse=True, scope="module")
def sumo_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SPARC_SIM_CACHE", str(tmp_path_factory.mktemp("sumo-cache")))
        yield


@pytest.fixture
def backend():
    b = SumoBackend()
    yield b
    b.close()


def ego(x: float, y: float, yaw: float, speed: float = 0.0) -> PlacedActor:
    """The ego's box centre at (x, y)."""
    return PlacedActor(0, ActorKind.CAR, x, y, yaw, speed, EGO_LWH)


def sumo_shapes(net_file: Path) -> tuple[dict[str, np.ndarray], list[tuple[str, str, str, str, str]]]:
    root = ET.parse(net_file).getroot()
    lanes = {
        lane.get("id"): np.array([[float(v) for v in p.split(",")] for p in lane.get("shape").split()])
        for edge in root.iter("edge")
        for lane in edge.iter("lane")
    }
    conns = [
        (c.get("from"), c.get("fromLane"), c.get("to"), c.get("toLane"), c.get("via"))
        for c in root.iter("connection")
    ]
    return lanes, conns


def max_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from a point of polyline a to polyline b."""
    a = resample_polyline(a, 0.25)
    best = np.full(len(a), np.inf)
    for p, q in zip(b[:-1], b[1:], strict=True):
        d = q - p
        t = np.clip(((a - p) @ d) / max(d @ d, 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a - (p + t[:, None] * d), axis=1))
    return float(best.max())


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_sumo_lanes_and_junction_connectors_are_our_map(name):
    layout = LAYOUTS[name]
    m = layout.map_data()
    net = build_network(layout, m)
    lanes, conns = sumo_shapes(net.net_file)
    for lane in m.lanes:
        if lane.key in net.lanes:
            shape = lanes[net.sumo_lane(lane.key)]
        else:  # a junction connector: SUMO's internal lanes, split where SUMO put internal junctions
            (fe, fi), (te, ti) = (net.lanes[k] for k in net.connectors[lane.key])
            via = next(c[4] for c in conns if c[:4] == (fe, str(fi), te, str(ti)))
            pieces = []
            while via:
                pieces.append(lanes[via])
                edge, index = via.rsplit("_", 1)
                via = next((c[4] for c in conns if c[0] == edge and c[1] == index), None)
            shape = np.concatenate(pieces)
        assert max(max_distance(lane.points, shape), max_distance(shape, lane.points)) < 0.02, lane.key
        length = float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
        assert length == pytest.approx(lane.length, abs=0.05), lane.key


def test_crossings_are_where_the_map_draws_them():
    layout = LAYOUTS["signalised junction"]
    net = build_network(layout, layout.map_data())
    lanes, _ = sumo_shapes(net.net_file)
    root = ET.parse(net.net_file).getroot()
    crossings = [
        lanes[e.find("lane").get("id")] for e in root.iter("edge") if e.get("function") == "crossing"
    ]
    polygons = [p.points for p in layout.extra_polylines if p.kind == LineKind.CROSSING]
    assert len(crossings) == len(polygons) == 4
    for polygon in polygons:  # axis-aligned boxes: the crossing's centreline runs inside one, end to end
        low, high = polygon.min(axis=0) - 0.01, polygon.max(axis=0) + 0.01
        inside = [bool(np.all((c >= low) & (c <= high))) for c in crossings]
        assert sum(inside) == 1
        (line,) = [c for c, hit in zip(crossings, inside, strict=True) if hit]
        assert np.linalg.norm(line[0] - line[-1]) == pytest.approx(np.max(high - low) - 0.02, abs=0.05)


def test_networks_are_cached_by_content(monkeypatch):
    layout = LAYOUTS["highway merge"]
    first = build_network(layout, layout.map_data()).net_file

    def no_netconvert(*args, **kwargs):
        raise AssertionError("netconvert ran for a cached network")

    monkeypatch.setattr(subprocess, "run", no_netconvert)
    assert build_network(layout, layout.map_data()).net_file == first
    other = highway_with_merge("hm", 100.0, 91.0, 100.0)
    with pytest.raises(AssertionError, match="netconvert ran"):
        build_network(other, other.map_data())


def test_move_to_xy_puts_the_ego_exactly_where_our_dynamics_do(backend):
    layout = LAYOUTS["signalised junction"]
    m = layout.map_data()
    backend.reset(layout, m, TrafficSpec((), seed=0), EgoState(1.75, -40.0, np.pi / 2, 5.0))
    turn = m.lanes[m.lane_index[("i3", "i2~", 0)]]
    approach = m.lanes[m.lane_index[("o3", "i3", 0)]].points[-80:]
    poses = [(x, y, np.pi / 2) for x, y in approach] + list(zip(*turn.points.T, turn.headings, strict=True))
    poses.append((2.35, -30.0, np.pi / 2 + 0.05))  # off the centreline, skewed
    for x, y, yaw in poses:
        backend.place([ego(x, y, yaw, 6.0)])
        backend.step(DT)
        fx, fy = libsumo.vehicle.getPosition("p0")
        half = EGO_LWH[0] / 2
        assert (fx, fy) == pytest.approx((x + half * np.cos(yaw), y + half * np.sin(yaw)), abs=1e-6)
        assert wrap_angle(np.radians(90.0 - libsumo.vehicle.getAngle("p0")) - yaw) == pytest.approx(
            0.0, abs=1e-6
        )
        assert libsumo.vehicle.getSpeed("p0") == pytest.approx(6.0)
    assert len(backend.actors()) == 0  # the ego is not among the actors


def test_traffic_follows_and_stops_behind_the_placed_ego(backend):
    layout = corridor("t", (Section(300.0),), lanes_forward=1)
    spec = TrafficSpec((SpawnSpec(("c0", "c1", 0), 10.0, 12.0, 12.0),), seed=0, lane_change=False)
    backend.reset(layout, layout.map_data(), spec, EgoState(60.0, -1.75, 0.0, 0.0))
    for _ in range(300):
        backend.place([ego(61.4, -1.75, 0.0)])
        backend.step(DT)
    actors = backend.actors()
    assert len(actors) == 1 and actors.kind[0] == ActorKind.CAR and actors.id[0] >= 1000
    assert actors.speed[0] < 0.1
    gap = 61.4 - EGO_LWH[0] / 2 - (actors.xyz[0, 0] + actors.lwh[0, 0] / 2)
    assert 1.0 < gap < 5.0


def test_lights_cycle_as_programmed(backend):
    layout = LAYOUTS["signalised junction"]
    m = layout.map_data()
    plan = SignalPlan.two_phase(m, green=(4.0, 6.0), yellow=2.0, all_red=1.0, offset=3.0)
    backend.reset(layout, m, TrafficSpec((), seed=0, signals=plan), EgoState(1.75, -40.0, np.pi / 2, 0.0))
    seen = set()
    for k in range(1, int(2 * plan.cycle / DT)):
        backend.place([ego(1.75, -40.0, np.pi / 2)])
        backend.step(DT)
        lights = backend.lights()
        # SUMO reports the state of the step that just ended.
        assert np.array_equal(lights, plan.states_at(k * DT - DT / 2)), k * DT
        seen.add(tuple(lights))
    assert len(seen) == len(plan.phases) - 1  # the two all-red phases look alike
    east = m.stop_lines.index(next(s for s in m.stop_lines if m.lanes[s.lane].key[0] == "o0"))
    assert {int(state[east]) for state in seen} == {LightState.GREEN, LightState.YELLOW, LightState.RED}


def test_a_pedestrian_on_a_crossing_appears_and_stops_sumo_traffic(backend):
    layout = four_way_junction("p", 60.0)
    m = layout.map_data()
    # A car heads north through the junction; a pedestrian crosses the north arm in front of it.
    car = SpawnSpec(("o3", "i3", 0), 20.0, 8.0, 8.0, destination="o1~")
    walker = PedestrianSpec((4.5, 7.5), (-4.5, 7.5), 1.0, depart=3.0)
    backend.reset(
        layout, m, TrafficSpec((car,), seed=0, pedestrians=(walker,)), EgoState(-60.0, -1.75, 0.0, 0.0)
    )
    crossing = next(
        p.points for p in layout.extra_polylines if p.kind == LineKind.CROSSING and p.points[:, 1].min() > 0
    )
    on_crossing_with_car_waiting = False
    car_y = []
    for _ in range(int(30.0 / DT)):
        backend.place([ego(-60.0, -1.75, 0.0)])
        backend.step(DT)
        actors = backend.actors()
        peds = actors.kind == ActorKind.PEDESTRIAN
        cars = actors.kind == ActorKind.CAR
        if cars.any():
            car_y.append(float(actors.xyz[cars][0, 1]))
        if peds.any() and cars.any():
            ped_on = points_in_polygon(actors.xyz[peds, :2], crossing).any()
            front = car_y[-1] + actors.lwh[cars][0, 0] / 2
            if ped_on and abs(actors.xyz[peds][0, 0] - 1.75) < 2.0:
                assert front < crossing[:, 1].min()  # the car waits before the crossing
                on_crossing_with_car_waiting |= actors.speed[cars][0] < 1.5
    assert on_crossing_with_car_waiting
    assert car_y[-1] > 20.0  # and drives on once the pedestrian has crossed


def test_actors_are_what_libsumo_reports_in_id_order_as_they_come_and_go(backend):
    """Through departures, arrivals, a pedestrian and a scripted actor placed and removed, every
    tick's ActorArray holds exactly SUMO's vehicles and persons and the scripted actor, by id, at
    the states libsumo's own getters give."""
    layout = four_way_junction("r", 60.0)
    m = layout.map_data()
    traffic = TrafficSpec(
        (SpawnSpec(("o3", "i3", 0), 20.0, 8.0, 8.0, destination="o1~"),),
        seed=0,
        flows=(FlowSpec(("o0", "i0", 0), 4.0, 9.0, destination="o2~"),),
        pedestrians=(PedestrianSpec((4.5, 7.5), (-4.5, 7.5), 1.0, depart=3.0),),
    )
    backend.reset(layout, m, traffic, EgoState(-60.0, -1.75, 0.0, 0.0))
    vehicle, person = libsumo.vehicle, libsumo.person
    truck = PlacedActor(5, ActorKind.TRUCK, -30.0, -1.75, 0.1, 1.0, (6.0, 2.4, 3.0), True)
    interleaved = 0  # ticks on which SUMO's order is not the id order (a flow car after the walker)
    for tick in range(int(40.0 / DT)):
        placed = [truck] if 100 <= tick < 300 else []
        backend.place([ego(-60.0, -1.75, 0.0)] + placed)
        backend.step(DT)
        actors = backend.actors()
        # id: (x, y, yaw, speed, length, light on)
        expected = {a.id: (a.x, a.y, a.yaw, a.speed, a.lwh[0], a.light_on) for a in placed}
        for v in vehicle.getIDList():
            if not v.startswith("p"):
                yaw = np.radians(90.0 - vehicle.getAngle(v))
                x, y = vehicle.getPosition(v)
                half = vehicle.getLength(v) / 2
                expected[int(v[1:])] = (
                    x - half * np.cos(yaw),
                    y - half * np.sin(yaw),
                    yaw,
                    vehicle.getSpeed(v),
                    2 * half,
                    False,
                )
        for p in person.getIDList():
            yaw = np.radians(90.0 - person.getAngle(p))
            expected[int(p[1:])] = (
                *person.getPosition(p),
                yaw,
                person.getSpeed(p),
                person.getLength(p),
                False,
            )
        ids = [int(v[1:]) for v in vehicle.getIDList() if not v.startswith("p")]
        interleaved += any(i < j for i in [int(p[1:]) for p in person.getIDList()] for j in ids)
        assert actors.id.tolist() == sorted(expected)
        rows = np.array([expected[i] for i in sorted(expected)], dtype=np.float64).reshape(-1, 6)
        np.testing.assert_allclose(actors.xyz[:, :2], rows[:, :2], atol=1e-9)
        np.testing.assert_allclose(actors.yaw, rows[:, 2], atol=1e-9)
        heading = np.stack([np.cos(rows[:, 2]), np.sin(rows[:, 2])], axis=1)
        np.testing.assert_allclose(actors.velocity, rows[:, 3:4] * heading, atol=1e-9)
        np.testing.assert_allclose(actors.lwh[:, 0], rows[:, 4])
        assert actors.light_on.tolist() == rows[:, 5].astype(bool).tolist()
    assert interleaved > 0


def test_the_same_seed_gives_the_same_traffic():
    layout = LAYOUTS["signalised junction"]
    m = layout.map_data()
    spec = TrafficSpec(
        (SpawnSpec(("o1", "i1", 0), 5.0, 9.0, 10.0),),
        seed=7,
        flows=(FlowSpec(("o2", "i2", 0), 3.0, 9.0, jitter=2.0),),
    )
    runs = []
    for _ in range(2):
        b = SumoBackend()
        b.reset(layout, m, spec, EgoState(1.75, -40.0, np.pi / 2, 0.0))
        for _ in range(400):
            b.place([ego(1.75, -40.0, np.pi / 2)])
            b.step(DT)
        a = b.actors()
        runs.append((a.id.copy(), a.xyz.copy()))
        b.close()
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_a_second_simulation_in_one_process_is_refused(backend):
    layout = LAYOUTS["highway merge"]
    backend.reset(layout, layout.map_data(), TrafficSpec((), seed=0), EgoState(0.0, -1.9, 0.0, 0.0))
    with pytest.raises(RuntimeError, match="one simulation per process"):
        SumoBackend().reset(layout, layout.map_data(), TrafficSpec((), seed=0), EgoState(0.0, -1.9, 0.0, 0.0))
    backend.close()
    assert not libsumo.isLoaded()
    other = SumoBackend()
    other.reset(layout, layout.map_data(), TrafficSpec((), seed=0), EgoState(0.0, -1.9, 0.0, 0.0))
    other.close()


def test_a_failed_reset_closes_sumo(backend):
    layout = LAYOUTS["signalised junction"]
    bad = SignalPlan((SignalPhase(10.0, (LightState.GREEN,)),))  # one state for four stop lines
    with pytest.raises(ValueError, match="4 stop lines"):
        backend.reset(
            layout, layout.map_data(), TrafficSpec((), seed=0, signals=bad), EgoState(1.75, -40.0, 1.57, 0.0)
        )
    assert not libsumo.isLoaded()
    backend.reset(layout, layout.map_data(), TrafficSpec((), seed=0), EgoState(1.75, -40.0, 1.57, 0.0))


def test_sigterm_closes_the_simulation(tmp_path):
    script = textwrap.dedent(
        """
        import os, signal, time
        import libsumo
        from sim.backends.base import TrafficSpec
        from sim.backends.sumo import SumoBackend
        from sim.roads import Section, corridor
        from sim.types import EgoState
        layout = corridor("t", (Section(100.0),), lanes_forward=1)
        backend = SumoBackend()
        backend.reset(layout, layout.map_data(), TrafficSpec((), seed=0), EgoState(5.0, -1.75, 0.0, 0.0))
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(10)
        finally:
            backend.close()
            print("loaded after close:", libsumo.isLoaded(), flush=True)
        """
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert "loaded after close: False" in done.stdout


def test_missing_extra_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "libsumo", None)
    monkeypatch.delitem(sys.modules, "sim.backends.sumo")
    with pytest.raises(RuntimeError, match=r"pip install 'sparc-sim\[sumo\]'"):
        make_backend("sumo")


def test_highway_env_refuses_what_only_sumo_models():
    layout = LAYOUTS["signalised junction"]
    spec = TrafficSpec((), seed=0, signals=SignalPlan.two_phase(layout.map_data()))
    with pytest.raises(ValueError, match="use backend 'sumo'"):
        make_backend("highway").reset(layout, layout.map_data(), spec, EgoState(1.75, -40.0, np.pi / 2, 0.0))


def test_no_sumo_process_survives():
    assert not libsumo.isLoaded()
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().split()
        except OSError:
            continue
        if int(fields[3]) == os.getpid() and ("sumo" in fields[1] or "netconvert" in fields[1]):
            children.append(fields[1])
    assert children == []
