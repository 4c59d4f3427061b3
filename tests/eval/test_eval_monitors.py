"""RouteMonitor and its criteria on hand-made WorldStates, against hand-computed outcomes.

Conventions of the scenes: the ego moves 0.5 m a tick (10 m/s at 20 Hz) unless said otherwise; route
waypoints are 1 m apart from x = 0 on a lane along y = -1.75; a waypoint counts as passed once the
ego's box centre is strictly beyond it, so waypoint i is passed at the tick the centre reaches i + 0.5.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from eval_helpers import (
    LANE_Y,
    car,
    drive,
    ego_centred,
    make_meta,
    straight_map,
    straight_route,
    world,
)

from eval.infractions import Infraction
from eval.monitors import TICK_LIMIT, RouteEnd, RouteMonitor, _LaneIndex, junction_completion, metric_frame
from sim.roads import LaneKind, four_way_junction
from sim.route import build_route, lane_path
from sim.types import ActorKind, EgoState, LightState, ScenarioEvent

MIN_SPEED_100 = "Average speed is 100% of the surrounding traffic's one"


def straight_monitor(route_length: float = 100.0, map_length: float = 200.0, **map_kw: object) -> tuple:
    m = straight_map(map_length, **map_kw)
    return RouteMonitor(straight_route(m, route_length), m, make_meta()), m


def cruise(tick: int) -> EgoState:
    return ego_centred(0.5 * tick, LANE_Y, speed=10.0)


def test_straight_drive_completes_once_past_the_goal():
    monitor, m = straight_monitor()
    # Completion needs > 99 %, i.e. waypoint 100 passed: centre at 100.5, tick 201.
    last = drive(monitor, m, cruise)
    assert last == 201
    assert monitor.end_reason is RouteEnd.COMPLETED
    record = monitor.finish(duration_system=1.234)
    assert record["scores"] == {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0}
    # No traffic: every checkpoint reads 100 %. Checkpoints fire when progress exceeds the last by
    # more than 5 m, i.e. at 6, 12, ..., 96 m (16), plus the final one at the end (> 95 % done).
    assert record["infractions"]["min_speed_infractions"] == [MIN_SPEED_100] * 17
    # Min speed messages are infractions: the route is Completed, not Perfect.
    assert record["status"] == "Completed"
    assert record["num_infractions"] == 17
    # Bench2Drive's three fields, and the scenario type the abilities need (no junction on this route).
    assert record["meta"] == {
        "route_length": 100.0,
        "duration_game": 10.05,
        "duration_system": 1.234,
        "scenario_type": "ParkingExit",
    }
    assert list(record) == [
        "index",
        "route_id",
        "scenario_name",
        "weather_id",
        "save_name",
        "status",
        "num_infractions",
        "infractions",
        "scores",
        "meta",
        "town_name",
    ]
    assert list(record["infractions"]) == [
        "collisions_layout",
        "collisions_pedestrian",
        "collisions_vehicle",
        "red_light",
        "stop_infraction",
        "outside_route_lanes",
        "min_speed_infractions",
        "yield_emergency_vehicle_infractions",
        "scenario_timeouts",
        "route_dev",
        "vehicle_blocked",
        "route_timeout",
    ]


def test_stopping_halfway_gets_blocked_after_60_s():
    monitor, m = straight_monitor()

    def ego_at(tick: int) -> EgoState:
        moving = 0.5 * tick < 50.5
        return ego_centred(min(0.5 * tick, 50.5), LANE_Y, speed=10.0 if moving else 0.0)

    # Last moving tick 100 (t = 5.0 s); blocked once more than 60 s later: t = 65.05 s, tick 1301.
    assert drive(monitor, m, ego_at) == 1301
    assert monitor.end_reason is RouteEnd.BLOCKED
    record = monitor.finish(duration_system=0.0)
    assert record["status"] == "Failed - Agent got blocked"
    assert record["infractions"]["vehicle_blocked"] == ["Agent got blocked at (x=50.5, y=1.75, z=0.0)"]
    # Waypoints 0..50 passed of 100 m.
    assert record["scores"] == {"score_route": 50.0, "score_penalty": 1.0, "score_composed": 50.0}
    # Checkpoints at 6, 12, ..., 48 m; no final one at 50 % progress.
    assert len(record["infractions"]["min_speed_infractions"]) == 8
    assert record["meta"]["duration_game"] == 65.05


def test_not_blocked_while_creeping_and_tick_limit_ends_the_route():
    monitor, m = straight_monitor(route_length=200.0, map_length=250.0)
    last = drive(monitor, m, lambda t: ego_centred(0.5 + 0.01 * t, LANE_Y, speed=0.2))
    assert last == TICK_LIMIT == 4000
    assert monitor.end_reason is RouteEnd.TICK_RUNTIME
    record = monitor.finish(duration_system=0.0)
    assert record["status"] == "Failed - TickRuntime"
    # Centre at 40.5 m: 40 of 200 m.
    assert record["scores"]["score_route"] == 20.0
    # CARLA's clock has ticked once more when the limit raises.
    assert record["meta"]["duration_game"] == 200.05
    assert record["infractions"]["vehicle_blocked"] == []


def test_route_timeout_grows_with_progress_at_ten_percent_of_the_speed_limit():
    monitor, m = straight_monitor()
    drive(monitor, m, cruise)
    # 100 m at 10 % of 13.9 m/s on top of 300 s.
    assert monitor.timeout.timeout_value == pytest.approx(300 + 100 / 1.39)
    assert not monitor.timeout.timed_out


def test_jump_more_than_30_m_off_route_is_a_deviation():
    monitor, m = straight_monitor()

    def ego_at(tick: int) -> EgoState:
        if tick <= 40:
            return cruise(tick)
        return ego_centred(20.0, LANE_Y - 31.0, speed=10.0)

    assert drive(monitor, m, ego_at) == 41
    assert monitor.end_reason is RouteEnd.ROUTE_DEVIATION
    record = monitor.finish(duration_system=0.0)
    assert record["status"] == "Failed - Agent deviated from the route"
    assert record["infractions"]["route_dev"] == ["Agent deviated from the route at (x=20.0, y=32.75, z=0.0)"]


def test_driving_30_percent_of_the_route_more_than_15_m_off_is_a_deviation():
    monitor, m = straight_monitor()
    # 20 m beside the route: within 30 m, but unsafe; the nearest waypoint advances one metre every
    # two ticks (ties go to the later one) and the 31st metre passes 30 % of 100 m at x = 30.5.
    assert drive(monitor, m, lambda t: ego_centred(0.5 * t, LANE_Y - 20.0, speed=10.0)) == 61
    assert monitor.end_reason is RouteEnd.ROUTE_DEVIATION


def test_half_the_route_outside_lanes_costs_half_the_score():
    monitor, m = straight_monitor()

    def ego_at(tick: int) -> EgoState:
        x = 0.5 * tick
        # 6 m to the side: more than half a lane (1.75 m) + 0.5 m off the lane, within 15 m of the route.
        return ego_centred(x, LANE_Y if x <= 50.0 else LANE_Y - 6.0, speed=10.0)

    assert drive(monitor, m, ego_at) == 201
    record = monitor.finish(duration_system=0.0)
    # Waypoints 50..100 (51 of the 100 one-metre steps) were passed while off the lane.
    assert record["infractions"]["outside_route_lanes"] == [
        "Agent went outside its route lanes for about 51.0 meters (51.0% of the completed route)"
    ]
    assert record["scores"]["score_penalty"] == pytest.approx(0.49)
    assert record["scores"]["score_composed"] == pytest.approx(49.0)
    assert record["status"] == "Completed"


def test_opposite_lane_counts_unless_the_scenario_allows_it():
    def ego_at(tick: int) -> EgoState:
        x = 0.5 * tick
        # On the opposite lane (centre y = +1.75, heading west) for 40 < x <= 60.
        return ego_centred(x, -LANE_Y if 40.0 < x <= 60.0 else LANE_Y, speed=10.0)

    monitor, m = straight_monitor(lanes_backward=1)
    drive(monitor, m, ego_at)
    # Waypoints 40..59 were passed from the wrong lane: 20 of 100 m.
    assert monitor.finish(0.0)["infractions"]["outside_route_lanes"] == [
        "Agent went outside its route lanes for about 20.0 meters (20.0% of the completed route)"
    ]

    allowed, m = straight_monitor(lanes_backward=1)
    drive(allowed, m, ego_at, wrong_lane_allowed=True)
    assert allowed.finish(0.0)["infractions"]["outside_route_lanes"] == []


def test_parking_lane_is_not_outside_lanes():
    monitor, m = straight_monitor(parking=True)
    # The parking lane is forward lane 1, centre y = -5.25.
    drive(monitor, m, lambda t: ego_centred(0.5 * t, -5.25, speed=10.0))
    assert monitor.finish(0.0)["infractions"]["outside_route_lanes"] == []


def test_collision_counts_once_at_first_contact():
    monitor, m = straight_monitor()
    parked = [car(17, 50.0, LANE_Y)]
    # The ego's front (centre + 2.45) meets the car's rear (50 - 2.3) once the centre reaches 45.25:
    # tick 91 (45.5). The boxes keep overlapping until the centre passes 54.75.
    for tick in range(1, 91):
        monitor.update(world(m, tick, cruise(tick), parked))
    assert monitor.collisions.events["collisions_vehicle"] == []
    for tick in range(91, 140):
        monitor.update(world(m, tick, cruise(tick), parked))
    message = "Agent collided against object with type=vehicle.car and id=17 at (x=45.5, y=1.75, z=0.0)"
    assert monitor.collisions.events["collisions_vehicle"] == [message]
    drive_on = 140
    while not monitor.done:
        monitor.update(world(m, drive_on, cruise(drive_on), parked))
        drive_on += 1
    record = monitor.finish(0.0)
    assert record["scores"]["score_penalty"] == 0.6
    assert record["scores"]["score_composed"] == 60.0


def test_no_collision_while_the_ego_stands_still_then_one_once_it_moves():
    monitor, m = straight_monitor()
    ego = ego_centred(10.0, LANE_Y)
    # A car stands 4 m ahead, its rear overlapping the ego's front.
    touching = [car(5, 14.5, LANE_Y)]
    for tick in range(1, 20):
        monitor.update(world(m, tick, ego, touching))
    assert monitor.collisions.events["collisions_vehicle"] == []
    monitor.update(world(m, 20, ego_centred(10.0, LANE_Y, speed=0.5), touching))
    assert len(monitor.collisions.events["collisions_vehicle"]) == 1


def test_collision_kinds_and_the_5_m_radius():
    monitor, m = straight_monitor()
    actors = [
        car(3, 30.0, LANE_Y, ActorKind.PEDESTRIAN),
        # Two cones side by side, touched in the same tick: one collision.
        car(4, 60.0, LANE_Y + 0.5, ActorKind.CONE),
        car(8, 60.0, LANE_Y - 0.5, ActorKind.CONE),
    ]
    drive(monitor, m, cruise, lambda t: actors)
    record = monitor.finish(0.0)
    # The pedestrian (0.25 m half size) is first touched when the centre passes 30 - 0.25 - 2.45.
    assert record["infractions"]["collisions_pedestrian"] == [
        "Agent collided against object with type=walker.pedestrian and id=3 at (x=27.5, y=1.75, z=0.0)"
    ]
    assert record["infractions"]["collisions_layout"] == [
        "Agent collided against object with type=static.prop and id=4 at (x=57.5, y=1.75, z=0.0)"
    ]
    assert record["scores"]["score_penalty"] == pytest.approx(0.5 * 0.65)


def test_same_actor_is_counted_again_only_after_5_s():
    monitor, m = straight_monitor(route_length=150.0)

    def actors_at(tick: int) -> list:
        # A car keeping pace with the ego: its rear 0.3 m inside the ego's front during ticks 1-20,
        # 61-80 and 141-160, 10 m clear of it otherwise.
        touching = tick <= 20 or 61 <= tick <= 80 or 141 <= tick <= 160
        return [car(9, 0.5 * tick + (4.45 if touching else 15.0), LANE_Y, speed=10.0)]

    for tick in range(1, 170):
        monitor.update(world(m, tick, cruise(tick), actors_at(tick)))
    # The second contact (t = 3.05 s) is more than 5 m from the first but within 5 s of it with the
    # same car; the third (t = 7.05 s) is neither.
    assert monitor.collisions.events["collisions_vehicle"] == [
        "Agent collided against object with type=vehicle.car and id=9 at (x=0.5, y=1.75, z=0.0)",
        "Agent collided against object with type=vehicle.car and id=9 at (x=70.5, y=1.75, z=0.0)",
    ]


def junction_map(**layout_kw: object):
    return four_way_junction("junction", **layout_kw).map_data()


def test_red_light_when_the_tail_crosses_the_stop_line():
    m = junction_map(signalised=True)
    route = build_route(
        m, "RouteScenario_2_rep0", lane_path(m, [("o0", "i0", 0), ("i0", "i2~", 0), ("i2~", "o2~", 0)])
    )
    red = np.full(4, LightState.GREEN, dtype=np.int8)
    red[0] = LightState.RED

    def ego_at(tick: int) -> EgoState:
        return ego_centred(124.0 - 0.5 * tick, 1.75, yaw=math.pi, speed=10.0)

    # Heading west to the stop line at x = 5.5: the tail segment (centre + 1.96 .. centre + 3.45)
    # first reaches it with the centre at 3.5 m, tick 241.
    monitor = RouteMonitor(route, m, make_meta("RouteScenario_2_rep0"))
    for tick in range(1, 241):
        monitor.update(world(m, tick, ego_at(tick), lights=red))
    assert monitor.red_lights.events == []
    for tick in range(241, 300):
        monitor.update(world(m, tick, ego_at(tick), lights=red))
    assert monitor.red_lights.events == ["Agent ran a red light 0 at (x=5.5, y=-1.75, z=0.0)"]

    green = RouteMonitor(route, m, make_meta("RouteScenario_2_rep0"))
    for tick in range(1, 300):
        green.update(world(m, tick, ego_at(tick), lights=np.zeros(4, dtype=np.int8)))
    assert green.red_lights.events == []


def stop_sign_route(m):
    return build_route(
        m, "RouteScenario_3_rep0", lane_path(m, [("o1", "i1", 0), ("i1", "i3~", 0), ("i3~", "o3~", 0)])
    )


def test_running_a_stop_sign_and_stopping_at_it():
    m = junction_map(stop_signs=True)
    south = -math.pi / 2

    # The lane from the north runs down x = -1.75 to its stop line at y = 5.5.
    def through(tick: int) -> EgoState:
        return ego_centred(-1.75, 124.0 - 0.5 * tick, yaw=south, speed=10.0)

    monitor = RouteMonitor(stop_sign_route(m), m, make_meta("RouteScenario_3_rep0"))
    for tick in range(1, 300):
        monitor.update(world(m, tick, through(tick)))
    assert monitor.stop_signs.events == ["Agent ran a stop with id=1 at (x=-1.75, y=-5.5, z=0.0)"]

    def with_stop(tick: int) -> EgoState:
        # Drive to y = 8 (tick 232), stand 1 s, drive on.
        if tick <= 232:
            return through(tick)
        if tick <= 252:
            return ego_centred(-1.75, 8.0, yaw=south, speed=0.0)
        return ego_centred(-1.75, 8.0 - 0.5 * (tick - 252), yaw=south, speed=10.0)

    stopped = RouteMonitor(stop_sign_route(m), m, make_meta("RouteScenario_3_rep0"))
    for tick in range(1, 320):
        stopped.update(world(m, tick, with_stop(tick)))
    assert stopped.stop_signs.events == []


def test_min_speed_is_the_ego_speed_over_the_background_traffic_speed():
    monitor, m = straight_monitor()

    def actors_at(tick: int) -> list:
        return [
            car(5, 150.0, -LANE_Y, yaw=math.pi, speed=10.0),  # background, counted
            car(6, 190.0, LANE_Y, speed=0.0),  # scripted, left out
            car(7, 190.0, 8.0, ActorKind.PEDESTRIAN, speed=1.0),  # not a vehicle
        ]

    drive(
        monitor,
        m,
        lambda t: ego_centred(0.25 * t, LANE_Y, speed=5.0),
        actors_at,
        scripted_ids=(6,),
    )
    record = monitor.finish(0.0)
    assert (
        record["infractions"]["min_speed_infractions"]
        == ["Average speed is 50.0% of the surrounding traffic's one"] * 17
    )


def test_scenario_events_pass_through_with_their_penalty():
    monitor, m = straight_monitor()
    timeout = ScenarioEvent("scenario_timeouts", "Agent timed out a scenario", (10.0, -1.75))
    # Without a message the event gets Bench2Drive's.
    no_yield = ScenarioEvent("yield_emergency_vehicle_infractions", "", (50.0, -1.75))
    events = {10: (timeout,), 100: (no_yield,)}
    for tick in range(1, 202):
        monitor.update(world(m, tick, cruise(tick), events=events.get(tick, ())))
    record = monitor.finish(0.0)
    assert record["infractions"]["scenario_timeouts"] == ["Agent timed out a scenario"]
    assert record["infractions"]["yield_emergency_vehicle_infractions"] == [
        "Agent failed to yield to an emergency vehicle"
    ]
    # 0.7 * 0.7
    assert record["scores"]["score_penalty"] == pytest.approx(0.49)

    bad = RouteMonitor(straight_route(m, 100.0), m, make_meta())
    with pytest.raises(ValueError, match="collisions_vehicle"):
        bad.update(world(m, 1, cruise(1), events=(ScenarioEvent("collisions_vehicle", "x", (0.0, 0.0)),)))


def test_crash_reason_and_misuse():
    monitor, m = straight_monitor()
    for tick in range(1, 41):
        monitor.update(world(m, tick, cruise(tick)))
    record = monitor.finish(2.0, crash_reason="Agent crashed")
    # Centre at 20.0: waypoints 0..19 passed.
    assert record["status"] == "Failed - Agent crashed"
    assert record["scores"]["score_route"] == 19.0
    with pytest.raises(RuntimeError):
        monitor.finish(2.0)

    other, m = straight_monitor()
    with pytest.raises(ValueError, match="crash_reason"):
        other.finish(0.0, crash_reason="it broke")
    done, m = straight_monitor()
    drive(done, m, cruise)
    with pytest.raises(RuntimeError, match="already ended"):
        done.update(world(m, 500, cruise(500)))


def test_metric_frame_is_in_carla_units_and_frame():
    # Heading north (our yaw pi/2) is CARLA yaw -90; turning left (ccw) is a negative CARLA yaw rate.
    ego = ego_centred(10.0, 20.0, yaw=math.pi / 2, speed=5.0, accel=1.0, lat_accel=0.5, yaw_rate=0.1)
    frame = metric_frame(ego)
    # World acceleration: 1.0 north + 0.5 west = (-0.5, 1.0); CARLA flips y.
    assert frame["acceleration"] == pytest.approx([-0.5, -1.0, 0.0])
    assert frame["angular_velocity"] == pytest.approx([0.0, 0.0, -5.729578])
    assert frame["forward_vector"] == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)
    assert frame["right_vector"] == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)
    assert frame["location"] == pytest.approx([10.0, -20.0, 0.0])
    assert frame["rotation"] == pytest.approx([0.0, 0.0, -90.0])


def test_metric_info_has_one_frame_per_tick():
    monitor, m = straight_monitor()
    drive(monitor, m, cruise)
    assert list(monitor.metric_info) == [str(i) for i in range(201)]


def test_junction_completion_counts_to_eight_waypoints_past_the_junction():
    m = junction_map(signalised=True)
    route = build_route(m, "r", lane_path(m, [("o0", "i0", 0), ("i0", "i2~", 0), ("i2~", "o2~", 0)]))
    # 120 m of approach (waypoints 0..119), the junction lane starts at waypoint 120; 252 waypoints.
    assert junction_completion(route, m) == pytest.approx((121 + 8) / 252)
    straight = straight_map()
    assert junction_completion(straight_route(straight, 100.0), straight) is None


def test_key_table_matches_record():
    monitor, m = straight_monitor()
    drive(monitor, m, cruise)
    assert list(monitor.finish(0.0)["infractions"]) == [key.value for key in Infraction]


def test_nearest_lane_matches_a_search_over_every_lane():
    m = four_way_junction("junction", lanes=2, signalised=True).map_data()
    index = _LaneIndex(m)
    driving = [i for i, lane in enumerate(m.lanes) if lane.kind != LaneKind.PARKING]
    rng = np.random.default_rng(0)
    # Points on and near the roads, and far from them (where the grid falls back to every segment).
    points = np.concatenate([rng.uniform(-140, 140, (300, 2)), rng.uniform(-12, 12, (100, 2))])
    _, _, dist = m.project(points)
    for point, row in zip(points, dist, strict=True):
        found = index.nearest(point, "driving")
        assert found.distance == pytest.approx(row[driving].min(), abs=1e-9)
        assert row[found.lane] == pytest.approx(found.distance, abs=1e-9)
    assert index.nearest(points[0], "parking") is None
