"""The indexed highway-env backend takes stock highway-env's decisions."""

import numpy as np
import pytest
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from sim.backends.base import PlacedActor, SpawnSpec, TrafficSpec
from sim.backends.highway import HighwayEnvBackend, IndexedIDMVehicle, IndexedRoad, build_network
from sim.roads import Section, corridor
from sim.types import ActorKind, EgoState


def spawn_pair(seed: int, n: int):
    layout = corridor("t", (Section(300.0), Section(0.0, 150.0, 0.6), Section(200.0)), lanes_forward=3)
    rng = np.random.default_rng(seed)
    starts = [
        ("c0", "c1", int(rng.integers(0, 3)), float(s), float(rng.uniform(8, 14)))
        for s in np.sort(rng.uniform(0, 280, n))
    ]
    roads = []
    for road_cls, vehicle_cls in ((Road, IDMVehicle), (IndexedRoad, IndexedIDMVehicle)):
        network = build_network(layout)
        road = road_cls(network=network, np_random=np.random.RandomState(seed))
        for a, b, i, s, v in starts:
            lane = network.get_lane((a, b, i))
            vehicle = vehicle_cls(road, lane.position(s, 0.0), lane.heading_at(s), v, target_speed=v + 3.0)
            vehicle.timer = 0.37 * len(road.vehicles) % 1.0
            road.vehicles.append(vehicle)
        roads.append(road)
    return roads


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_indexed_road_reproduces_stock_highway_env(seed):
    stock, ours = spawn_pair(seed, 24)
    for _ in range(100):
        stock.act()
        stock.step(0.05)
        ours.act()
        ours.step(0.05)
    a = np.array([v.position for v in stock.vehicles])
    b = np.array([v.position for v in ours.vehicles])
    assert b == pytest.approx(a, abs=1e-6)
    assert [v.lane_index for v in stock.vehicles] == [v.lane_index for v in ours.vehicles]


def test_neighbour_queries_match_stock_on_every_lane():
    stock, ours = spawn_pair(5, 30)
    ours.refresh_index()
    for vs, vo in zip(stock.vehicles, ours.vehicles, strict=True):
        for lane in stock.network.side_lanes(vs.lane_index) + [vs.lane_index]:
            fs, rs = stock.neighbour_vehicles(vs, lane)
            fo, ro = ours.neighbour_vehicles(vo, lane)
            index = {id(v): k for k, v in enumerate(stock.vehicles)}
            index_o = {id(v): k for k, v in enumerate(ours.vehicles)}
            assert (index.get(id(fs)), index.get(id(rs))) == (index_o.get(id(fo)), index_o.get(id(ro)))


def test_traffic_reacts_to_the_placed_ego():
    layout = corridor("t", (Section(300.0),), lanes_forward=1)
    backend = HighwayEnvBackend()
    spec = TrafficSpec(
        (SpawnSpec(("c0", "c1", 0), 10.0, 12.0, 12.0, ActorKind.CAR),), seed=0, lane_change=False
    )
    backend.reset(layout, layout.map_data(), spec, EgoState(60.0, -1.75, 0.0, 0.0))
    for _ in range(200):
        backend.place([PlacedActor(0, ActorKind.CAR, 60.0, -1.75, 0.0, 0.0, (4.9, 2.1, 1.5))])
        backend.step(0.05)
    actors = backend.actors()
    assert len(actors) == 1 and actors.id[0] != 0
    # The follower stopped behind the standing ego instead of driving through it.
    assert actors.speed[0] < 0.5
    assert 60.0 - actors.xyz[0, 0] > 5.0
