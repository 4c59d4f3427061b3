"""Scene helpers shared by the sensor tests."""

from __future__ import annotations

import numpy as np

from sim.types import ACTOR_SIZE, ActorArray, ActorKind, ActorRow, EgoState, Weather, WorldState


def make_world(map_data, rows, ego=None, weather=Weather(), tick=0, time=0.0):
    actors = ActorArray.from_rows(rows) if rows else ActorArray.empty()
    ego = ego or EgoState(50.0, -1.75, 0.0, 0.0)
    return WorldState(time, tick, ego, actors, np.zeros(0, dtype=np.int8), map_data, weather)


def car(i, x, y, yaw=0.0, v=(0.0, 0.0), kind=None):
    kind = kind or ActorKind.CAR
    lwh = ACTOR_SIZE[kind]
    return ActorRow(i, kind, (x, y, lwh[2] / 2), yaw, lwh, v)
