"""Bench2Drive scoring on hand-made records, against hand-computed numbers."""

from __future__ import annotations

import pytest
from eval_helpers import make_meta

from eval.infractions import (
    PENALTY_MULTIPLIERS,
    collision_message,
    empty_infractions,
    min_speed_message,
    outside_lanes_message,
)
from eval.scoring import (
    abilities,
    driving_score,
    efficiency,
    global_record,
    global_values,
    is_success,
    parse_outside_lanes,
    route_comfort,
    route_efficiency,
    route_scores,
    route_status,
    success_rate,
    summarize,
)

CAR_HIT = collision_message("vehicle.car", 17, 1.0, 2.0, 0.0)


def record(
    route_id: str = "RouteScenario_1_rep0",
    status: str = "Completed",
    score_route: float = 100.0,
    composed: float | None = None,
    penalty: float = 1.0,
    route_length: float = 100.0,
    index: int = 0,
    **infractions: list[str],
) -> dict:
    lists = empty_infractions()
    lists.update(infractions)
    return {
        "index": index,
        "route_id": route_id,
        "scenario_name": "x_1",
        "weather_id": "1",
        "save_name": route_id,
        "status": status,
        "num_infractions": sum(len(v) for v in lists.values()),
        "infractions": lists,
        "scores": {
            "score_route": score_route,
            "score_penalty": penalty,
            "score_composed": score_route * penalty if composed is None else composed,
        },
        "meta": {"route_length": route_length, "duration_game": 10.0, "duration_system": 1.0},
        "town_name": "Town12",
    }


def test_multiplier_table():
    assert dict(PENALTY_MULTIPLIERS) == {
        "collisions_pedestrian": 0.5,
        "collisions_vehicle": 0.6,
        "collisions_layout": 0.65,
        "red_light": 0.7,
        "stop_infraction": 0.8,
        "scenario_timeouts": 0.7,
        "yield_emergency_vehicle_infractions": 0.7,
    }


def test_two_vehicle_collisions_compound():
    scores = route_scores(100.0, {"collisions_vehicle": [CAR_HIT, CAR_HIT]})
    assert scores == {"score_route": 100.0, "score_penalty": 0.36, "score_composed": 36.0}


def test_every_fixed_penalty_compounds():
    infractions = {
        "collisions_pedestrian": ["p"],
        "collisions_layout": ["l"],
        "red_light": ["r"],
        "stop_infraction": ["s"],
        "scenario_timeouts": ["t"],
        "yield_emergency_vehicle_infractions": ["y"],
        "min_speed_infractions": ["Average speed is 12.0% of the surrounding traffic's one"],
        "route_dev": ["d"],
    }
    # 0.5 * 0.65 * 0.7 * 0.8 * 0.7 * 0.7 = 0.08918; min speed and deviation cost nothing.
    scores = route_scores(80.0, infractions)
    assert scores["score_penalty"] == pytest.approx(0.08918)
    assert scores["score_composed"] == pytest.approx(7.1344)


def test_outside_lanes_share_multiplies_with_collisions():
    infractions = {
        "collisions_vehicle": [CAR_HIT],
        "outside_route_lanes": [outside_lanes_message(13.1, 20.0)],
    }
    # 0.6 * (1 - 0.2) = 0.48, on half the route.
    assert route_scores(50.0, infractions) == {
        "score_route": 50.0,
        "score_penalty": 0.48,
        "score_composed": 24.0,
    }
    # The monitor's unrounded share wins over the message's rounded one.
    assert route_scores(50.0, infractions, outside_lanes_pct=25.0)["score_penalty"] == pytest.approx(0.45)


def test_outside_lanes_message_round_trip():
    message = outside_lanes_message(13.14159, 6.2049)
    assert (
        message == "Agent went outside its route lanes for about 13.142 meters (6.2% of the completed route)"
    )
    assert parse_outside_lanes(message) == (13.142, 6.2)


def test_min_speed_message_prints_like_python():
    assert min_speed_message(179.64) == "Average speed is 179.64% of the surrounding traffic's one"
    assert min_speed_message(100) == "Average speed is 100% of the surrounding traffic's one"


def test_statuses():
    assert route_status(100.0, 0, None) == "Perfect"
    assert route_status(100.0, 3, None) == "Completed"
    # A reached goal wins over a failure reason.
    assert route_status(100.0, 1, "Agent got blocked") == "Completed"
    assert route_status(45.5, 1, "Agent got blocked") == "Failed - Agent got blocked"
    assert route_status(45.5, 0, None) == "Failed"


def test_success_rule():
    min_speed = ["Average speed is 80.0% of the surrounding traffic's one"]
    assert is_success(record(min_speed_infractions=min_speed))
    assert is_success(record(status="Perfect"))
    assert not is_success(record(red_light=["r"], min_speed_infractions=min_speed))
    assert not is_success(record(status="Failed - Agent got blocked", score_route=40.0))


def test_driving_score_and_success_rate_count_missing_routes_as_zero():
    records = [record(score_route=100.0), record("RouteScenario_2_rep0", status="Failed", score_route=50.0)]
    assert driving_score(records, planned=4) == pytest.approx(37.5)
    assert success_rate(records, planned=4) == pytest.approx(0.25)


def test_abilities_by_scenario_type():
    metas = [
        make_meta("RouteScenario_1_rep0", 0, "ParkingExit"),
        make_meta("RouteScenario_2_rep0", 1, "StaticCutIn"),
        make_meta("RouteScenario_3_rep0", 2, "NonSignalizedJunctionLeftTurn", junction_completion=0.4),
        make_meta("RouteScenario_4_rep0", 3, "YieldToEmergencyVehicle"),
        make_meta("RouteScenario_5_rep0", 4, "HazardAtSideLane"),
    ]
    records = [
        record("RouteScenario_1_rep0"),
        record("RouteScenario_2_rep0", status="Failed - Agent got blocked", score_route=30.0),
        # Failed, but past its junction (60 % > 40 %) without a red light or stop infraction.
        record("RouteScenario_3_rep0", status="Failed - Agent got blocked", score_route=60.0),
        record("RouteScenario_5_rep0"),
    ]
    result = abilities(records, metas)
    assert result == {
        "Overtaking": 1.0,
        "Merging": 0.5,  # ParkingExit succeeded, the junction turn failed
        "Emergency_Brake": 0.0,
        "Give_Way": None,  # its only route never ran
        # The junction turn counts twice: failed by the success rule, passed by the junction rule.
        "Traffic_Signs": 0.5,
    }


def test_abilities_keep_bench2drives_spelling():
    # ability_benchmark.py lists 'ParkingCrossingPedestrain': the real type counts nowhere.
    metas = [make_meta("RouteScenario_1_rep0", 0, "ParkingCrossingPedestrian")]
    assert set(abilities([record()], metas).values()) == {None}


def test_efficiency_drops_values_over_1000():
    fast = record(min_speed_infractions=[min_speed_message(v) for v in (179.64, 1200.0, 20.36)])
    slow = record("RouteScenario_2_rep0", min_speed_infractions=[min_speed_message(50.0)])
    none = record("RouteScenario_3_rep0")
    assert route_efficiency(fast) == pytest.approx(100.0)
    assert route_efficiency(none) is None
    assert efficiency([fast, slow, none]) == pytest.approx(75.0)


def log(accelerations: list[float], yaw_rate_deg: float = 0.0) -> dict:
    """A straight metric_info log along CARLA's x with the given longitudinal accelerations."""
    return {
        str(i): {
            "acceleration": [a, 0.0, 0.0],
            "angular_velocity": [0.0, 0.0, yaw_rate_deg],
            "forward_vector": [1.0, 0.0, 0.0],
            "right_vector": [0.0, 1.0, 0.0],
            "location": [0.0, 0.0, 0.0],
            "rotation": [0.0, 0.0, 0.0],
        }
        for i, a in enumerate(accelerations)
    }


def test_constant_acceleration_within_bounds_is_comfortable():
    assert route_comfort(log([1.0] * 100)) == 1.0


def test_acceleration_step_is_a_jerk():
    # -2 -> +2 m/s^2 at frame 50: the smoothed derivative peaks near 4 * (1+2+3) / (28 * 0.1) = 8.6
    # m/s^3, over the 4.13 lon jerk bound, in the chunk of frames 40-59 only: 4 of 5 chunks pass.
    assert route_comfort(log([-2.0] * 50 + [2.0] * 50)) == pytest.approx(0.8)


def test_braking_harder_than_the_bound_is_uncomfortable():
    assert route_comfort(log([-4.5] * 40)) == 0.0


def test_yaw_rate_bound_applies_to_carla_degrees_per_second():
    # As Bench2Drive's script: CARLA's deg/s against the 0.95 bound.
    assert route_comfort(log([0.0] * 40, yaw_rate_deg=0.5)) == 1.0
    assert route_comfort(log([0.0] * 40, yaw_rate_deg=2.0)) == 0.0


def test_short_logs():
    # Up to 20 frames the log is one chunk; a partial last chunk is ignored otherwise.
    assert route_comfort(log([1.0] * 10)) == 1.0
    assert route_comfort(log([1.0] * 20 + [-9.0] * 5)) == 1.0
    assert route_comfort(log([1.0] * 2)) is None


def test_global_record_by_hand():
    first = record(
        "RouteScenario_1_rep0",
        score_route=100.0,
        penalty=0.6,
        composed=60.0,
        route_length=100.0,
        collisions_vehicle=[CAR_HIT],
    )
    second = record(
        "RouteScenario_2_rep0",
        status="Failed - Agent got blocked",
        score_route=50.0,
        penalty=1.0,
        composed=50.0,
        route_length=200.0,
        index=1,
        outside_route_lanes=[outside_lanes_message(13.1, 6.55)],
        vehicle_blocked=["Agent got blocked at (x=1.0, y=2.0, z=0.0)"],
    )
    result = global_record([first, second], planned=3)
    assert result["scores_mean"] == {
        "score_composed": 36.666667,
        "score_route": 50.0,
        "score_penalty": 0.533333,
    }
    # Deviations of the routes that ran, over planned - 1: sqrt((23.333333^2 + 13.333333^2) / 2) = 19.003.
    assert result["scores_std_dev"]["score_composed"] == 19.003
    # Driven: 0.1 km * 100 % + 0.2 km * 50 % = 0.2 km.
    assert result["infractions"]["collisions_vehicle"] == 5.0
    assert result["infractions"]["vehicle_blocked"] == 5.0
    assert result["infractions"]["outside_route_lanes"] == 0.013  # km, not per km
    assert result["status"] == "Failed"
    assert result["meta"]["exceptions"] == [["RouteScenario_2_rep0", 1, "Failed - Agent got blocked"]]
    assert result["meta"]["total_length"] == 300.0
    values = global_values(result)
    assert values[:5] == ["36.666667", "50.0", "0.533333", "0.0", "5.0"]
    assert len(values) == 15


def test_summary_over_the_planned_routes():
    metas = [
        make_meta("RouteScenario_1_rep0", 0, "ParkingExit"),
        make_meta("RouteScenario_2_rep0", 1, "StaticCutIn"),
    ]
    summary = summarize(metas, [record(min_speed_infractions=[min_speed_message(80.0)])], {})
    assert summary.planned == 2
    assert summary.evaluated == 1
    assert summary.driving_score == pytest.approx(50.0)
    assert summary.success_rate == pytest.approx(0.5)
    assert summary.efficiency == pytest.approx(80.0)
    assert summary.comfort is None
    assert [row.status for row in summary.routes] == ["Completed", "Not run"]
    assert dict(summary.abilities)["Merging"] == 1.0
    with pytest.raises(ValueError, match="not planned"):
        summarize(metas[:1], [record("RouteScenario_9_rep0")], {})
