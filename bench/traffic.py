"""One 20 Hz tick of background traffic: our highway-env backend against stock highway-env.

Both step the same IDM/MOBIL vehicles on the same network (a 4-lane, 1.2 km road): stock is
`Road.act(); Road.step(dt)` of highway-env; ours is `HighwayEnvBackend.step` with the ego placed,
including reading every actor back into the WorldState arrays. Prints per-tick times and the ratio.

    python bench/traffic.py [--counts 10 50 100 200] [--ticks 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from sim.backends.base import PlacedActor, SpawnSpec, TrafficSpec
from sim.backends.highway import HighwayEnvBackend, build_network
from sim.roads import Section, corridor
from sim.types import DT, EGO_LWH, ActorKind, EgoState

LAYOUT = corridor("bench", (Section(1200.0),), lanes_forward=4, speed_limit=30.0)


def starts(n: int, seed: int = 0) -> list[tuple[tuple[str, str, int], float, float]]:
    rng = np.random.default_rng(seed)
    per_lane = int(np.ceil(n / 4))
    out = []
    for k in range(n):
        lane, slot = k % 4, k // 4
        s = 30.0 + slot * (1100.0 / per_lane) + rng.uniform(0, 3)
        out.append((("c0", "c1", lane), float(s), float(rng.uniform(18, 26))))
    return out


def stock_tick_ms(n: int, ticks: int) -> float:
    network = build_network(LAYOUT)
    road = Road(network=network, np_random=np.random.RandomState(0))
    for key, s, v in starts(n):
        lane = network.get_lane(key)
        road.vehicles.append(IDMVehicle(road, lane.position(s, 0.0), lane.heading_at(s), v, target_speed=v))
    t0 = time.perf_counter()
    for _ in range(ticks):
        road.act()
        road.step(DT)
    return (time.perf_counter() - t0) / ticks * 1e3


def ours_tick_ms(n: int, ticks: int) -> float:
    backend = HighwayEnvBackend()
    spawns = tuple(SpawnSpec(key, s, v, v, ActorKind.CAR) for key, s, v in starts(n))
    backend.reset(LAYOUT, LAYOUT.map_data(), TrafficSpec(spawns, seed=0), EgoState(5.0, -1.75, 0.0, 20.0))
    ego_x = 5.0
    t0 = time.perf_counter()
    for _ in range(ticks):
        ego_x += 20.0 * DT
        backend.place([PlacedActor(0, ActorKind.CAR, ego_x, -1.75, 0.0, 20.0, EGO_LWH)])
        backend.step(DT)
        backend.actors()
    return (time.perf_counter() - t0) / ticks * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[10, 50, 100, 200])
    parser.add_argument("--ticks", type=int, default=200)
    args = parser.parse_args()
    print(f"{'vehicles':>8} {'stock highway-env ms':>21} {'sparc-sim ms':>13} {'speed-up':>9}")
    for n in args.counts:
        ticks = max(20, args.ticks * 50 // max(n, 50))
        stock = stock_tick_ms(n, ticks)
        ours = ours_tick_ms(n, ticks)
        print(f"{n:>8} {stock:>21.2f} {ours:>13.2f} {stock / ours:>8.1f}x")


if __name__ == "__main__":
    main()
