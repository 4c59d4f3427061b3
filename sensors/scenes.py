"""Demonstration scenes for the benchmark, the contact sheet and tests: a busy two-way road."""

from __future__ import annotations

import numpy as np

from sim.roads import MapData, Section, corridor
from sim.types import ACTOR_SIZE, ActorArray, ActorKind, EgoState, Weather, WorldState

LANE = 3.5


def demo_map() -> MapData:
    """A 400 m straight two-way road, two lanes each way."""
    return corridor("demo", (Section(400.0),), 2, 2, LANE).map_data()


def demo_world(
    map_data: MapData, n_actors: int = 50, seed: int = 0, weather: Weather = Weather()
) -> WorldState:
    """The ego in the left forward lane at x = 60 m, `n_actors` actors around it: traffic in both directions
    (cars, trucks, buses, an emergency vehicle, motorcycles), cyclists and pedestrians by the road,
    cones and barriers of a roadwork on the left shoulder."""
    rng = np.random.default_rng(seed)
    ego = EgoState(60.0, -LANE * 0.5, 0.0, 10.0, yaw_rate=0.0)
    fixed = [
        (ActorKind.CAR, 30.0 + 60, -LANE * 1.5, 0.0, 9.0),
        (ActorKind.TRUCK, 45.0 + 60, -LANE * 0.5, 0.0, 9.0),
        (ActorKind.PEDESTRIAN, 30.0 + 60, -LANE * 2 - 1.5, np.pi / 2, 0.0),
        (ActorKind.CONE, 28.0 + 60, -LANE * 2 + 0.5, 0.0, 0.0),
        (ActorKind.EMERGENCY, 20.0 + 60, LANE * 0.5, np.pi, -8.0),
        (ActorKind.BUS, 60.0 + 60, LANE * 1.5, np.pi, -8.0),
        (ActorKind.BICYCLE, 15.0 + 60, -LANE * 2 + 0.6, 0.0, 4.0),
        (ActorKind.MOTORCYCLE, -15.0 + 60, -LANE * 0.5, 0.0, 12.0),
    ]
    for k in range(6):
        fixed.append((ActorKind.CONE, 80.0 + 60 + 4 * k, LANE * 2 + 0.3, 0.0, 0.0))
    fixed.append((ActorKind.BARRIER, 102.0 + 60, LANE * 2 + 0.6, 0.0, 0.0))
    rows = []
    kinds = [ActorKind.CAR] * 6 + [ActorKind.TRUCK, ActorKind.BUS, ActorKind.MOTORCYCLE, ActorKind.PEDESTRIAN]
    while len(fixed) < n_actors:
        kind = kinds[rng.integers(len(kinds))]
        if kind is ActorKind.PEDESTRIAN:
            x, y, yaw, v = (
                rng.uniform(0, 300),
                rng.choice([-1, 1]) * (LANE * 2 + rng.uniform(0.8, 2.5)),
                0.0,
                0.0,
            )
        else:
            lane = int(rng.integers(4))
            forward = lane < 2
            y = -LANE * (lane + 0.5) if forward else LANE * (lane - 1.5)
            x, yaw = rng.uniform(0, 300), 0.0 if forward else np.pi
            v = rng.uniform(6, 13) * (1 if forward else -1)
        if any(abs(x - f[1]) < 9 and abs(y - f[2]) < 1.0 for f in fixed) or (
            abs(x - ego.x) < 8 and abs(y - ego.y) < 2
        ):
            continue
        fixed.append((kind, x, y, yaw, v))
    for i, (kind, x, y, yaw, v) in enumerate(fixed[:n_actors]):
        lwh = ACTOR_SIZE[kind]
        rows.append((i + 1, kind, x, y, lwh, yaw, v))
    actors = ActorArray(
        id=np.array([r[0] for r in rows], dtype=np.int64),
        kind=np.array([int(r[1]) for r in rows], dtype=np.int8),
        xyz=np.array([[r[2], r[3], r[4][2] / 2] for r in rows]).reshape(-1, 3),
        yaw=np.array([r[5] for r in rows], dtype=np.float64),
        lwh=np.array([r[4] for r in rows], dtype=np.float64).reshape(-1, 3),
        velocity=np.array([[r[6], 0.0] for r in rows]).reshape(-1, 2),
        valid=np.ones(len(rows), dtype=bool),
        light_on=np.array([r[1] is ActorKind.EMERGENCY for r in rows], dtype=bool),
    )
    return WorldState(0.0, 0, ego, actors, np.zeros(0, dtype=np.int8), map_data, weather)
