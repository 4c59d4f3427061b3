"""Bench2Drive's route record format: infraction keys, penalties, messages, statuses, route metadata.

Everything here follows Thinklab-SJTU/Bench2Drive: `leaderboard/leaderboard/utils/statistics_manager.py`
(keys, multipliers, statuses, rounding), `leaderboard/leaderboard/leaderboard_evaluator.py` (failure
messages, save names) and `scenario_runner/srunner/scenariomanager/scenarioatomics/atomic_criteria.py`
(message wording). Locations in messages are in CARLA's frame (x forward/east, y right/south, z up):
our world y negated, rounded to 3 decimals as the criteria do.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any


class Infraction(enum.Enum):
    """The record keys of `RouteRecord.infractions`, in the order Bench2Drive writes them."""

    COLLISIONS_LAYOUT = "collisions_layout"
    COLLISIONS_PEDESTRIAN = "collisions_pedestrian"
    COLLISIONS_VEHICLE = "collisions_vehicle"
    RED_LIGHT = "red_light"
    STOP_INFRACTION = "stop_infraction"
    OUTSIDE_ROUTE_LANES = "outside_route_lanes"
    MIN_SPEED_INFRACTIONS = "min_speed_infractions"
    YIELD_EMERGENCY_VEHICLE_INFRACTIONS = "yield_emergency_vehicle_infractions"
    SCENARIO_TIMEOUTS = "scenario_timeouts"
    ROUTE_DEV = "route_dev"
    VEHICLE_BLOCKED = "vehicle_blocked"
    ROUTE_TIMEOUT = "route_timeout"


INFRACTION_KEYS: tuple[str, ...] = tuple(item.value for item in Infraction)

# Events that multiply the penalty by a fixed factor, once per event (PENALTY_VALUE_DICT).
PENALTY_MULTIPLIERS: MappingProxyType[str, float] = MappingProxyType(
    {
        Infraction.COLLISIONS_PEDESTRIAN.value: 0.5,
        Infraction.COLLISIONS_VEHICLE.value: 0.6,
        Infraction.COLLISIONS_LAYOUT.value: 0.65,
        Infraction.RED_LIGHT.value: 0.7,
        Infraction.STOP_INFRACTION.value: 0.8,
        Infraction.SCENARIO_TIMEOUTS.value: 0.7,
        Infraction.YIELD_EMERGENCY_VEHICLE_INFRACTIONS.value: 0.7,
    }
)
# Outside route lanes is a per-unit penalty of kind 'increases' (PENALTY_PERC_DICT):
# penalty *= 1 - (1 - OUTSIDE_LANES_UNIT) * pct / 100, which with a unit of 0 is 1 - pct / 100.
OUTSIDE_LANES_UNIT = 0.0

ROUND_DIGITS = 3
ROUND_DIGITS_SCORE = 6

STATUS_PERFECT = "Perfect"
STATUS_COMPLETED = "Completed"
STATUS_FAILED = "Failed"


class FailureReason(enum.Enum):
    """The text after `Failed - ` in a route status."""

    ROUTE_DEVIATION = "Agent deviated from the route"
    BLOCKED = "Agent got blocked"
    ROUTE_TIMEOUT = "Agent timed out"
    TICK_RUNTIME = "TickRuntime"
    AGENT_CRASHED = "Agent crashed"
    AGENT_SETUP = "Agent couldn't be set up"
    SENSORS_INVALID = "Agent's sensors were invalid"
    SIMULATION_CRASHED = "Simulation crashed"


# Reasons an outside party (the runner) reports when it stopped a route itself.
CRASH_REASONS: frozenset[str] = frozenset(
    {
        FailureReason.AGENT_CRASHED.value,
        FailureReason.AGENT_SETUP.value,
        FailureReason.SENSORS_INVALID.value,
        FailureReason.SIMULATION_CRASHED.value,
    }
)

ROUTE_TIMEOUT_MESSAGE = "Route timeout."
# Bench2Drive's messages for the scenario events, used when a behaviour gives none.
SCENARIO_EVENT_MESSAGES: MappingProxyType[str, str] = MappingProxyType(
    {
        Infraction.SCENARIO_TIMEOUTS.value: "Agent timed out a scenario",
        Infraction.YIELD_EMERGENCY_VEHICLE_INFRACTIONS.value: "Agent failed to yield to an emergency vehicle",
    }
)


def _at(x: float, y: float, z: float) -> str:
    return f"(x={round(x, ROUND_DIGITS)}, y={round(y, ROUND_DIGITS)}, z={round(z, ROUND_DIGITS)})"


def collision_message(type_id: str, actor_id: int, x: float, y: float, z: float) -> str:
    """CollisionTest; (x, y, z) is the ego's location in CARLA's frame."""
    return f"Agent collided against object with type={type_id} and id={actor_id} at {_at(x, y, z)}"


def outside_lanes_message(distance: float, percentage: float) -> str:
    """OutsideRouteLanesTest: metres driven outside and their share of the completed route."""
    return (
        f"Agent went outside its route lanes for about {round(distance, 3)} meters "
        f"({round(percentage, 2)}% of the completed route)"
    )


def route_deviation_message(x: float, y: float, z: float) -> str:
    """InRouteTest."""
    return f"Agent deviated from the route at {_at(x, y, z)}"


def blocked_message(x: float, y: float, z: float) -> str:
    """ActorBlockedTest."""
    return f"Agent got blocked at {_at(x, y, z)}"


def red_light_message(light_id: int, x: float, y: float, z: float) -> str:
    """RunningRedLightTest; (x, y, z) is the traffic light's location."""
    return f"Agent ran a red light {light_id} at {_at(x, y, z)}"


def stop_message(stop_id: int, x: float, y: float, z: float) -> str:
    """RunningStopTest; (x, y, z) is the stop sign's location."""
    return f"Agent ran a stop with id={stop_id} at {_at(x, y, z)}"


def min_speed_message(percentage: float) -> str:
    """MinimumSpeedRouteTest; `percentage` is already rounded (or the integer 100 Bench2Drive writes
    for a checkpoint without traffic), and printed the way Python prints it."""
    return f"Average speed is {percentage}% of the surrounding traffic's one"


@dataclass(frozen=True)
class RouteMeta:
    """What the record says about a route besides its outcome.

    index: position in the suite; route_id: `RouteScenario_<id>_rep<n>`; scenario_name: the scenario
    instance (`ParkingExit_1`); scenario_type: its Bench2Drive type (`ParkingExit`), which decides the
    abilities; junction_completion: for Traffic_Signs routes, the route fraction up to 8 waypoints past
    the first junction waypoint (`eval.monitors.junction_completion`), None where the route has none;
    spec_sha256: the digest of the route's scenario spec (`eval.runner.spec_sha256`), written into the
    record's meta so that a resumed run drives a route again whose spec has changed; None outside runs.
    """

    index: int
    route_id: str
    scenario_name: str
    scenario_type: str
    town_name: str
    weather_id: str
    save_name: str
    junction_completion: float | None = None
    spec_sha256: str | None = None


def default_save_name(route_id: str, town_name: str, scenario_name: str, weather_id: str) -> str:
    """Bench2Drive's save name without its wall-clock suffix, so that reruns land in the same folder."""
    return f"{route_id}_{town_name}_{scenario_name}_{weather_id}"


def empty_infractions() -> dict[str, list[str]]:
    return {key: [] for key in INFRACTION_KEYS}


def record_skeleton(meta: RouteMeta) -> dict[str, Any]:
    """A RouteRecord with Bench2Drive's field order and its initial values."""
    return {
        "index": meta.index,
        "route_id": meta.route_id,
        "scenario_name": meta.scenario_name,
        "weather_id": meta.weather_id,
        "save_name": meta.save_name,
        "status": "Started",
        "num_infractions": 0,
        "infractions": empty_infractions(),
        "scores": {"score_route": 0.0, "score_penalty": 0.0, "score_composed": 0.0},
        "meta": {"route_length": 0.0, "duration_game": 0.0, "duration_system": 0.0},
        "town_name": meta.town_name,
    }
