"""One 20 Hz tick of background traffic: stock highway-env, our highway-env backend and our SUMO
backend, side by side on the same road (a 4-lane, 3 km road) with the same starting vehicles.

Stock is `Road.act(); Road.step(dt)` of highway-env; ours are `backend.place(ego); backend.step(dt);
backend.actors(); backend.lights()`, so they include writing the ego and reading every actor back
into the WorldState arrays. For SUMO the table also gives libsumo's own step with nothing read
(`libsumo step`), and the last line compares reading the states with plain getters (what the
backend does) and with subscriptions. Prints per-tick times and the ratios to stock highway-env;
each time is the best of a few batches of ticks, so that other load on the machine counts less.

    python bench/traffic.py [--counts 10 50 100 200 500] [--ticks 200] [--no-sumo]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.machine import describe  # noqa: E402
from sim.backends.base import PlacedActor, SpawnSpec, TrafficSpec  # noqa: E402
from sim.backends.highway import HighwayEnvBackend, build_network  # noqa: E402
from sim.roads import Section, corridor  # noqa: E402
from sim.types import DT, EGO_LWH, ActorKind, EgoState  # noqa: E402

LAYOUT = corridor("bench", (Section(3000.0),), lanes_forward=4, speed_limit=30.0)
EGO_START = EgoState(5.0, -1.75, 0.0, 20.0)


def starts(n: int, seed: int = 0) -> list[tuple[tuple[str, str, int], float, float]]:
    rng = np.random.default_rng(seed)
    per_lane = int(np.ceil(n / 4))
    out = []
    for k in range(n):
        lane, slot = k % 4, k // 4
        s = 30.0 + slot * (2900.0 / per_lane) + rng.uniform(0, 3)
        out.append((("c0", "c1", lane), float(s), float(rng.uniform(18, 26))))
    return out


BATCHES = 4


def best_ms(tick, ticks: int) -> float:
    """Milliseconds per call of `tick`: the best mean over BATCHES batches of ticks / BATCHES calls."""
    per_batch = max(1, ticks // BATCHES)
    best = float("inf")
    for _ in range(BATCHES):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            tick()
        best = min(best, (time.perf_counter() - t0) / per_batch * 1e3)
    return best


def spec(n: int) -> TrafficSpec:
    return TrafficSpec(tuple(SpawnSpec(key, s, v, v, ActorKind.CAR) for key, s, v in starts(n)), seed=0)


def stock_tick_ms(n: int, ticks: int) -> float:
    network = build_network(LAYOUT)
    road = Road(network=network, np_random=np.random.RandomState(0))
    for key, s, v in starts(n):
        lane = network.get_lane(key)
        road.vehicles.append(IDMVehicle(road, lane.position(s, 0.0), lane.heading_at(s), v, target_speed=v))

    def tick() -> None:
        road.act()
        road.step(DT)

    return best_ms(tick, ticks)


def backend_tick_ms(backend, n: int, ticks: int) -> tuple[float, int]:
    """Mean tick time of a backend and the number of vehicles it held at the end."""
    backend.reset(LAYOUT, LAYOUT.map_data(), spec(n), EGO_START)
    ego_x = EGO_START.x

    def tick() -> int:
        nonlocal ego_x
        ego_x += 20.0 * DT
        backend.place([PlacedActor(0, ActorKind.CAR, ego_x, -1.75, 0.0, 20.0, EGO_LWH)])
        backend.step(DT)
        backend.lights()
        return len(backend.actors())

    tick()  # SUMO inserts its vehicles on the first step
    elapsed = best_ms(tick, ticks)
    held = tick()
    backend.close()
    return elapsed, held


def libsumo_step_ms(n: int, ticks: int) -> float:
    """libsumo alone: the same network and vehicles, `simulationStep()` with nothing placed or read."""
    import libsumo

    from sim.backends.sumo import SumoBackend

    backend = SumoBackend()
    backend.reset(LAYOUT, LAYOUT.map_data(), spec(n), EGO_START)
    libsumo.simulationStep()
    elapsed = best_ms(libsumo.simulationStep, ticks)
    backend.close()
    return elapsed


def readout_ms(n: int, ticks: int) -> tuple[float, float, float, int]:
    """Milliseconds per libsumo step: alone, then reading position, angle and speed of every vehicle
    with plain getters mapped over the ids (as the backend does), then with subscriptions (which
    libsumo fills during the step)."""
    import libsumo
    from libsumo import _libsumo
    from libsumo import constants as tc

    from sim.backends.sumo import SumoBackend

    vehicle = libsumo.vehicle

    def getters() -> None:
        ids = vehicle.getIDList()
        for getter in (_libsumo.vehicle_getPosition, _libsumo.vehicle_getAngle, _libsumo.vehicle_getSpeed):
            list(map(getter, ids))

    def subscriptions() -> None:
        vehicle.getAllSubscriptionResults()

    times = []
    for read in (None, getters, subscriptions):
        backend = SumoBackend()
        backend.reset(LAYOUT, LAYOUT.map_data(), spec(n), EGO_START)
        libsumo.simulationStep()
        held = len(vehicle.getIDList())
        if read is subscriptions:
            for v in vehicle.getIDList():
                vehicle.subscribe(v, [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED])

        def tick(read=read) -> None:
            libsumo.simulationStep()
            if read is not None:
                read()

        times.append(best_ms(tick, ticks))
        backend.close()
    return times[0], times[1], times[2], held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[10, 50, 100, 200, 500])
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--no-sumo", action="store_true", help="leave the SUMO backend out")
    args = parser.parse_args()
    print(describe())
    sumo = not args.no_sumo
    if sumo:
        from sim.backends.sumo import SumoBackend
    header = f"{'vehicles':>8} {'stock highway-env ms':>21} {'highway backend ms':>19} {'speed-up':>9}"
    if sumo:
        header += f" {'sumo backend ms':>16} {'(vehicles)':>10} {'libsumo step ms':>16} {'speed-up':>9}"
    print(header)
    for n in args.counts:
        ticks = max(2 * BATCHES, args.ticks * 50 // max(n, 50))
        stock = stock_tick_ms(n, ticks)
        ours, _ = backend_tick_ms(HighwayEnvBackend(), n, ticks)
        row = f"{n:>8} {stock:>21.2f} {ours:>19.2f} {stock / ours:>8.1f}x"
        if sumo:
            sumo_ms, held = backend_tick_ms(SumoBackend(), n, args.ticks)
            raw = libsumo_step_ms(n, args.ticks)
            row += f" {sumo_ms:>16.3f} {held:>10} {raw:>16.3f} {stock / sumo_ms:>8.0f}x"
        print(row, flush=True)
    if sumo:
        alone, getters, subscriptions, held = readout_ms(200, args.ticks)
        print(
            f"\nlibsumo step with {held} vehicles: {alone:.3f} ms alone, {getters:.3f} ms reading them with "
            f"getters, {subscriptions:.3f} ms with subscriptions"
        )


if __name__ == "__main__":
    main()
