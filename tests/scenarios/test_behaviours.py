"""Scripted behaviours fire when and where their specs say."""

import numpy as np
import pytest

from scenarios.behaviours import (
    Blocker,
    CrossingPedestrian,
    CutIn,
    EmergencyApproach,
    HardBrake,
    OvertakeZone,
    PathActor,
)
from sim.roads import Section, corridor
from sim.route import build_route, lane_path
from sim.types import DT, ActorArray, ActorKind, EgoState, WorldState

LAYOUT = corridor("t", (Section(400.0),), lanes_forward=2)
MAP = LAYOUT.map_data()
ROUTE = build_route(MAP, "r", lane_path(MAP, [("c0", "c1", 0)], 0.0, 390.0))
LANE0 = MAP.lanes[MAP.lane_index[("c0", "c1", 0)]].points
LANE1 = MAP.lanes[MAP.lane_index[("c0", "c1", 1)]].points


def world_at(t: float, ego_x: float, ego_speed: float = 10.0) -> WorldState:
    ego = EgoState(ego_x, -1.75, 0.0, ego_speed, time=t)
    return WorldState(t, int(round(t / DT)), ego, ActorArray.empty(), np.zeros(0, dtype=np.int8), MAP)


def run(behaviour, ego_x0: float, seconds: float, ego_speed: float = 10.0):
    placed = []
    for k in range(int(seconds / DT)):
        t = k * DT
        placed.append((t, behaviour.step(world_at(t, ego_x0 + ego_speed * t, ego_speed), DT)))
    return placed


def test_cut_in_triggers_at_the_distance_and_ends_in_the_ego_lane():
    actor = PathActor(1, ActorKind.CAR, LANE1, s=100.0, v=0.0, target_v=0.0)
    behaviour = CutIn(actor, ROUTE, LANE0, trigger_distance=20.0, cut_speed=6.0)
    trace = run(behaviour, ego_x0=0.0, seconds=14.0)
    # Ego box centre at 10 t + 1.4; route station of the ego is its rear axle x = 10 t; the car waits
    # at x = 100: the trigger is when 100 - 10 t <= 20, t = 8 s.
    assert behaviour.triggered_at == pytest.approx(8.0, abs=0.1)
    before = [p[0] for t, p in trace if t < 7.9]
    assert all(abs(a.y + 5.25) < 1e-6 and a.speed == 0.0 for a in before)
    last = trace[-1][1][0]
    assert last.y == pytest.approx(-1.75, abs=0.05)
    assert max(p[0].speed for _, p in trace) == pytest.approx(6.0, abs=0.3)


def test_hard_brake_decelerates_at_the_given_rate():
    actor = PathActor(1, ActorKind.CAR, LANE0, s=60.0, v=10.0, target_v=10.0, keep_gap=False)
    behaviour = HardBrake(actor, trigger_distance=30.0, decel=6.0, stop_time=100.0)
    trace = run(behaviour, ego_x0=0.0, seconds=6.0, ego_speed=10.0)
    speeds = np.array([p[0].speed for _, p in trace])
    # Lead at 60 + 10 t, ego box centre 1.4 + 10 t: 58.6 m apart > 30: never triggers.
    assert behaviour.triggered_at is None and speeds[-1] == pytest.approx(10.0)
    actor = PathActor(1, ActorKind.CAR, LANE0, s=25.0, v=10.0, target_v=10.0, keep_gap=False)
    behaviour = HardBrake(actor, trigger_distance=30.0, decel=6.0, stop_time=100.0)
    trace = run(behaviour, ego_x0=0.0, seconds=3.0, ego_speed=0.0)
    speeds = np.array([p[0].speed for _, p in trace])
    assert behaviour.triggered_at == 0.0
    assert np.diff(speeds[1:10]) / DT == pytest.approx(np.full(8, -6.0))
    assert speeds[-1] == 0.0


def test_pedestrian_walks_once_the_ego_is_near():
    crossing = np.array([100.0, -1.75])
    ped = PathActor(
        1,
        ActorKind.PEDESTRIAN,
        np.array([[100.0, -6.0], [100.0, 6.0]]),
        target_v=0.0,
        accel=10.0,
        keep_gap=False,
    )
    behaviour = CrossingPedestrian(ped, crossing, trigger_distance=25.0, speed=1.5)
    trace = run(behaviour, ego_x0=0.0, seconds=12.0)
    # Box centre reaches 25 m from the crossing at 10 t + 1.4 = 75: t = 7.36 s.
    assert behaviour.triggered_at == pytest.approx(7.36, abs=0.06)
    assert trace[-1][1][0].y > -6.0 + 1.5 * 4.0 - 0.5


def test_emergency_vehicle_flags_a_blocking_ego():
    ev = PathActor(1, ActorKind.EMERGENCY, LANE0, s=0.0, v=20.0, target_v=20.0, light_on=True)
    behaviour = EmergencyApproach(ev, ROUTE, duration=10.0)
    run(behaviour, ego_x0=60.0, seconds=11.0, ego_speed=5.0)
    events = behaviour.drain_events()
    assert [e.key for e in events] == ["yield_emergency_vehicle_infractions"]
    # It closed in and kept a gap instead of driving through the ego.
    assert ev.pose()[0] < 60.0 + 5.0 * 11.0


def test_overtake_zone_allows_the_opposite_lane_only_near_the_obstacle_and_times_out():
    zone = OvertakeZone(ROUTE, 100.0, 120.0, timeout=5.0, opposite_lane=True)
    assert zone.step(world_at(0.0, 30.0), DT) == [] and not zone.wrong_lane_allowed
    zone.step(world_at(1.0, 70.0), DT)
    assert zone.wrong_lane_allowed
    for k in range(140):
        zone.step(world_at(1.0 + k * DT, 90.0, 0.0), DT)
    assert [e.key for e in zone.drain_events()] == ["scenario_timeouts"]


def test_blocker_leaves_after_the_ego_waited():
    blocker = PathActor(1, ActorKind.CAR, LANE0, s=50.0, v=0.0, target_v=0.0)
    behaviour = Blocker(blocker, release_speed=8.0, wait_distance=15.0, wait_time=3.0)
    trace = run(behaviour, ego_x0=38.0, seconds=6.0, ego_speed=0.0)
    assert not any(p[0].speed > 0 for t, p in trace if t < 2.9)
    assert behaviour.released and trace[-1][1][0].speed > 0


@pytest.mark.parametrize("scenario_type", ["HardBreakRoute", "StaticCutIn", "ParkingCrossingPedestrian"])
def test_a_second_reset_replays_the_first_episode(scenario_type):
    from scenarios.library import build
    from scenarios.schema import ScenarioSpec
    from sim.simulation import Simulation
    from sim.types import Control

    def episode(sim: Simulation) -> list:
        worlds = [sim.reset()]
        worlds += [sim.step(Control(throttle=0.6)) for _ in range(300)]
        return [(w.tick, w.ego.x, w.ego.y, w.actors.id.tolist(), w.actors.xyz.tolist()) for w in worlds]

    sim = Simulation(build(ScenarioSpec.model_validate({"route_id": "r", "type": scenario_type})))
    first = episode(sim)
    assert episode(sim) == first
    assert first[0][4] != first[-1][4]  # the actors did move, so a replay from where they ended would show
