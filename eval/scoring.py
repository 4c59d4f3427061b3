"""Bench2Drive scoring as pure functions of route records (and, for comfort, the ego logs).

Sources (Thinklab-SJTU/Bench2Drive): per-route scores, statuses and the global record from
`leaderboard/leaderboard/utils/statistics_manager.py`; driving score and success rate from
`tools/merge_route_json.py`; abilities from `tools/ability_benchmark.py`; efficiency and comfort
from `tools/efficiency_smoothness_benchmark.py`. Where those scripts have quirks (ability lists
with misspelt scenario names, Traffic_Signs routes counted twice, a comfort check that compares
deg/s against rad/s bounds) they are reproduced, since the point is to give Bench2Drive's numbers.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from eval.infractions import (
    INFRACTION_KEYS,
    OUTSIDE_LANES_UNIT,
    PENALTY_MULTIPLIERS,
    ROUND_DIGITS,
    ROUND_DIGITS_SCORE,
    STATUS_COMPLETED,
    STATUS_FAILED,
    STATUS_PERFECT,
    Infraction,
    RouteMeta,
)

logger = logging.getLogger(__name__)

_OUTSIDE = Infraction.OUTSIDE_ROUTE_LANES.value
_MIN_SPEED = Infraction.MIN_SPEED_INFRACTIONS.value
_OUTSIDE_RE = re.compile(r"for about (\S+) meters \((\S+)% of the completed route\)")
_PERCENT_RE = re.compile(r"\b\d+\.?\d*%")

# tools/ability_benchmark.py, verbatim: 'VehicleOpenDoorTwoWays', 'MergeIntoSlowTraffic',
# 'ParkingCrossingPedestrain' and 'VanillaNonSignalizedTurnEncouterStopsign' are misspelt there,
# so routes of the correctly spelt types count in no ability (or, for the others, only in theirs).
ABILITIES: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        "Overtaking": frozenset(
            {
                "Accident",
                "AccidentTwoWays",
                "ConstructionObstacle",
                "ConstructionObstacleTwoWays",
                "HazardAtSideLaneTwoWays",
                "HazardAtSideLane",
                "ParkedObstacleTwoWays",
                "ParkedObstacle",
                "VehicleOpenDoorTwoWays",
            }
        ),
        "Merging": frozenset(
            {
                "CrossingBicycleFlow",
                "EnterActorFlow",
                "HighwayExit",
                "InterurbanActorFlow",
                "HighwayCutIn",
                "InterurbanAdvancedActorFlow",
                "MergerIntoSlowTrafficV2",
                "MergeIntoSlowTraffic",
                "NonSignalizedJunctionLeftTurn",
                "NonSignalizedJunctionRightTurn",
                "NonSignalizedJunctionLeftTurnEnterFlow",
                "ParkingExit",
                "SequentialLaneChange",
                "SignalizedJunctionLeftTurn",
                "SignalizedJunctionRightTurn",
                "SignalizedJunctionLeftTurnEnterFlow",
            }
        ),
        "Emergency_Brake": frozenset(
            {
                "BlockedIntersection",
                "DynamicObjectCrossing",
                "HardBreakRoute",
                "OppositeVehicleTakingPriority",
                "OppositeVehicleRunningRedLight",
                "ParkingCutIn",
                "PedestrianCrossing",
                "ParkingCrossingPedestrain",
                "StaticCutIn",
                "VehicleTurningRoute",
                "VehicleTurningRoutePedestrian",
                "ControlLoss",
            }
        ),
        "Give_Way": frozenset({"InvadingTurn", "YieldToEmergencyVehicle"}),
        "Traffic_Signs": frozenset(
            {
                "BlockedIntersection",
                "OppositeVehicleTakingPriority",
                "OppositeVehicleRunningRedLight",
                "PedestrianCrossing",
                "VehicleTurningRoute",
                "VehicleTurningRoutePedestrian",
                "EnterActorFlow",
                "CrossingBicycleFlow",
                "NonSignalizedJunctionLeftTurn",
                "NonSignalizedJunctionRightTurn",
                "NonSignalizedJunctionLeftTurnEnterFlow",
                "SignalizedJunctionLeftTurn",
                "SignalizedJunctionRightTurn",
                "SignalizedJunctionLeftTurnEnterFlow",
                "T_Junction",
                "VanillaNonSignalizedTurn",
                "VanillaSignalizedTurnEncounterGreenLight",
                "VanillaSignalizedTurnEncounterRedLight",
                "VanillaNonSignalizedTurnEncouterStopsign",
            }
        ),
    }
)

# Efficiency: min-speed checkpoint values above this are dropped.
MAX_EFFICIENCY = 1000.0

# Comfort (efficiency_smoothness_benchmark.py): bounds, chunking and smoothing.
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95
COMFORT_CHUNK = 20
SAVGOL_WINDOW = 7
SAVGOL_ORDER = 2
# The script differentiates with a 0.1 s step although the agents log every 20 Hz tick.
COMFORT_TIME_INTERVAL = 0.1

GLOBAL_LABELS: tuple[str, ...] = (
    "Avg. driving score",
    "Avg. route completion",
    "Avg. infraction penalty",
    "Collisions with pedestrians",
    "Collisions with vehicles",
    "Collisions with layout",
    "Red lights infractions",
    "Stop sign infractions",
    "Off-road infractions",
    "Route deviations",
    "Route timeouts",
    "Agent blocked",
    "Yield emergency vehicles infractions",
    "Scenario timeouts",
    "Min speed infractions",
)
_GLOBAL_VALUE_KEYS: tuple[str, ...] = (
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
    "yield_emergency_vehicle_infractions",
    "scenario_timeouts",
    "min_speed_infractions",
)


# --------------------------------------------------------------------------------------------
# One route


def parse_outside_lanes(message: str) -> tuple[float, float]:
    """(metres, percentage) from an outside-route-lanes message."""
    match = _OUTSIDE_RE.search(message)
    if match is None:
        raise ValueError(f"not an outside-route-lanes message: {message!r}")
    return float(match.group(1)), float(match.group(2))


def route_scores(
    score_route: float,
    infractions: Mapping[str, Sequence[str]],
    outside_lanes_pct: float | None = None,
) -> dict[str, float]:
    """`scores` of a record: every fixed-penalty event multiplies the penalty, the outside-lanes
    share multiplies it by 1 - pct/100, composed = max(route * penalty, 0).

    outside_lanes_pct: the unrounded share the monitor measured; when None it is read from the
    (rounded) message, as a record loaded from disk only has that.
    """
    penalty = 1.0
    for key, multiplier in PENALTY_MULTIPLIERS.items():
        penalty *= multiplier ** len(infractions.get(key, ()))
    outside = infractions.get(_OUTSIDE, ())
    if outside:
        pct = parse_outside_lanes(outside[0])[1] if outside_lanes_pct is None else outside_lanes_pct
        penalty *= 1 - (1 - OUTSIDE_LANES_UNIT) * pct / 100
    return {
        "score_route": round(score_route, ROUND_DIGITS_SCORE),
        "score_penalty": round(penalty, ROUND_DIGITS_SCORE),
        "score_composed": round(max(score_route * penalty, 0.0), ROUND_DIGITS_SCORE),
    }


def route_status(score_route: float, num_infractions: int, failure: str | None) -> str:
    """`Perfect` / `Completed` once the route is complete, else `Failed` with the reason if any."""
    if score_route >= 100:
        return STATUS_COMPLETED if num_infractions > 0 else STATUS_PERFECT
    return f"{STATUS_FAILED} - {failure}" if failure else STATUS_FAILED


def is_success(record: Mapping[str, Any]) -> bool:
    """Completed or Perfect with no infraction other than min speed."""
    if record["status"] not in (STATUS_COMPLETED, STATUS_PERFECT):
        return False
    return all(not messages for key, messages in record["infractions"].items() if key != _MIN_SPEED)


def route_efficiency(record: Mapping[str, Any]) -> float | None:
    """Mean of the route's min-speed checkpoint values (% of traffic speed), values over 1000 dropped."""
    values = []
    for message in record["infractions"][_MIN_SPEED]:
        match = _PERCENT_RE.search(message)
        if match is None:
            raise ValueError(f"min speed message without a percentage: {message!r}")
        value = float(match.group().rstrip("%"))
        if value <= MAX_EFFICIENCY:
            values.append(value)
    return sum(values) / len(values) if values else None


def _phase_unwrap(headings: np.ndarray) -> np.ndarray:
    adjustments = np.zeros_like(headings)
    adjustments[1:] = np.cumsum(np.round(np.diff(headings) / (2.0 * np.pi)))
    return headings - 2.0 * np.pi * adjustments


def _within(values: np.ndarray, low: float, high: float) -> bool:
    return bool(np.all((values > low) & (values < high)))


def _comfortable(
    acceleration: np.ndarray, angular_velocity: np.ndarray, forward: np.ndarray, right: np.ndarray
) -> bool:
    """compute_comfort_metric: one chunk of the CARLA-frame log."""
    # Imported here: scipy.signal takes seconds to import and the route workers, which import this
    # module for the per-route scores, never need it.
    from scipy.signal import savgol_filter

    window = min(SAVGOL_WINDOW, len(acceleration))
    acc = acceleration[:, :2]
    # As in the script: the z angular velocity (deg/s in CARLA) is used as is, and its "yaw
    # acceleration" is the smoothed yaw rate, not its derivative.
    yaw_rate = _phase_unwrap(angular_velocity[:, 2])
    lon = np.einsum("ij,ij->i", acc, forward[:, :2])
    lat = np.einsum("ij,ij->i", acc, right[:, :2])
    magnitude = np.hypot(acc[:, 0], acc[:, 1])

    def smooth(x: np.ndarray, deriv: int = 0) -> np.ndarray:
        return savgol_filter(
            x, window_length=window, polyorder=SAVGOL_ORDER, deriv=deriv, delta=COMFORT_TIME_INTERVAL
        )

    yaw_acc = smooth(yaw_rate)
    yaw_rate = smooth(yaw_rate)
    lon = smooth(lon)
    lat = smooth(lat)
    magnitude = smooth(magnitude)
    return (
        _within(lon, MIN_LON_ACCEL, MAX_LON_ACCEL)
        and _within(lat, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL)
        and _within(smooth(magnitude, 1), -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK)
        and _within(smooth(lon, 1), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK)
        and _within(yaw_acc, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL)
        and _within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE)
    )


def route_comfort(metric_info: Mapping[str, Mapping[str, Sequence[float]]]) -> float | None:
    """Share of comfortable 20-frame chunks of a `metric_info.json` log (0..1).

    A log of at most 20 frames is judged whole (1 or 0); otherwise full chunks only. None for a log
    too short to smooth (under 3 frames), which Bench2Drive's script would fail on.
    """
    frames = [metric_info[k] for k in sorted(metric_info, key=int)]
    if len(frames) <= SAVGOL_ORDER:
        return None
    arrays = {
        name: np.array([f[name] for f in frames], dtype=np.float64)
        for name in ("acceleration", "angular_velocity", "forward_vector", "right_vector")
    }
    chunks = [
        slice(start, start + COMFORT_CHUNK)
        for start in range(0, len(frames), COMFORT_CHUNK)
        if len(frames) <= COMFORT_CHUNK or start + COMFORT_CHUNK <= len(frames)
    ]
    results = [
        _comfortable(
            arrays["acceleration"][c],
            arrays["angular_velocity"][c],
            arrays["forward_vector"][c],
            arrays["right_vector"][c],
        )
        for c in chunks
    ]
    return results.count(True) / len(results)


# --------------------------------------------------------------------------------------------
# A suite


def driving_score(records: Sequence[Mapping[str, Any]], planned: int) -> float:
    """Mean score_composed over the planned number of routes; routes without a record count 0."""
    return sum(r["scores"]["score_composed"] for r in records) / planned


def success_rate(records: Sequence[Mapping[str, Any]], planned: int) -> float:
    """Successful routes over the planned number of routes, 0..1."""
    return sum(1 for r in records if is_success(r)) / planned


def abilities(records: Sequence[Mapping[str, Any]], metas: Sequence[RouteMeta]) -> dict[str, float | None]:
    """Success ratio per ability over the routes of its scenario types that produced a record.

    A Traffic_Signs route counts twice, as in ability_benchmark.py: once by the success rule and
    once by passing its first junction (completion above `junction_completion`) without a red-light
    or stop infraction. An ability without routes is None.
    """
    by_id = {r["route_id"]: r for r in records}
    stats = {name: [0, 0] for name in ABILITIES}
    for meta in sorted(metas, key=lambda m: m.index):
        record = by_id.get(meta.route_id)
        if record is None:
            continue
        success = is_success(record)
        for name, types in ABILITIES.items():
            if meta.scenario_type in types:
                stats[name][0] += int(success)
                stats[name][1] += 1
        if meta.scenario_type in ABILITIES["Traffic_Signs"]:
            if meta.junction_completion is None:
                logger.warning("route %s (%s) has no junction waypoint", meta.route_id, meta.scenario_type)
                passed = False
            else:
                infractions = record["infractions"]
                passed = (
                    record["scores"]["score_route"] / 100.0 > meta.junction_completion
                    and not infractions[Infraction.STOP_INFRACTION.value]
                    and not infractions[Infraction.RED_LIGHT.value]
                )
            stats["Traffic_Signs"][0] += int(passed)
            stats["Traffic_Signs"][1] += 1
    return {name: (won / total if total else None) for name, (won, total) in stats.items()}


def efficiency(records: Sequence[Mapping[str, Any]]) -> float | None:
    """Mean route efficiency over the routes that have one."""
    values = [v for v in (route_efficiency(r) for r in records) if v is not None]
    return sum(values) / len(values) if values else None


def global_record(records: Sequence[Mapping[str, Any]], planned: int) -> dict[str, Any]:
    """The leaderboard's `global_record` (compute_global_statistics): means over the planned routes,
    sample standard deviations, infractions per km driven (outside route lanes in km)."""
    mean = {"score_composed": 0.0, "score_route": 0.0, "score_penalty": 0.0}
    meta: dict[str, Any] = {
        "total_length": 0.0,
        "duration_game": 0.0,
        "duration_system": 0.0,
        "exceptions": [],
    }
    status = STATUS_PERFECT
    for record in records:
        for key in mean:
            mean[key] += record["scores"][key] / planned
        meta["total_length"] += record["meta"]["route_length"]
        meta["duration_game"] += record["meta"]["duration_game"]
        meta["duration_system"] += record["meta"]["duration_system"]
        result = STATUS_FAILED if STATUS_FAILED in record["status"] else record["status"]
        if result == STATUS_FAILED:
            meta["exceptions"].append([record["route_id"], record["index"], record["status"]])
            status = STATUS_FAILED
        elif status == STATUS_PERFECT and result != STATUS_PERFECT:
            status = result
    mean = {key: round(value, ROUND_DIGITS_SCORE) for key, value in mean.items()}
    std = {key: 0.0 for key in mean}
    if planned > 1:
        for key in std:
            total = sum((r["scores"][key] - mean[key]) ** 2 for r in records)
            std[key] = round(math.sqrt(total / (planned - 1)), ROUND_DIGITS)
    km_driven = max(
        sum(r["meta"]["route_length"] / 1000 * r["scores"]["score_route"] / 100 for r in records), 0.001
    )
    infractions = {}
    for key in INFRACTION_KEYS:
        if key == _OUTSIDE:
            value = sum(
                (
                    parse_outside_lanes(r["infractions"][key][0])[0] / 1000
                    for r in records
                    if r["infractions"][key]
                ),
                0.0,
            )
        else:
            value = sum(len(r["infractions"][key]) for r in records) / km_driven
        infractions[key] = round(value, ROUND_DIGITS)
    return {
        "index": -1,
        "route_id": -1,
        "status": status,
        "infractions": infractions,
        "scores_mean": mean,
        "scores_std_dev": std,
        "meta": meta,
    }


def global_values(record: Mapping[str, Any]) -> list[str]:
    """The leaderboard's `values`, matching GLOBAL_LABELS."""
    scores = record["scores_mean"]
    values = [str(scores["score_composed"]), str(scores["score_route"]), str(scores["score_penalty"])]
    return values + [str(record["infractions"][key]) for key in _GLOBAL_VALUE_KEYS]


# --------------------------------------------------------------------------------------------
# Summary


@dataclass(frozen=True)
class RouteSummary:
    """One route's row. status is `Not run` and the scores None for a planned route without a record;
    infractions: (key, count) of the non-empty lists, min speed left out."""

    index: int
    route_id: str
    scenario_type: str
    status: str
    driving_score: float | None
    route_completion: float | None
    penalty: float | None
    success: bool
    efficiency: float | None
    comfort: float | None
    infractions: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class SuiteSummary:
    """Suite-level Bench2Drive figures. success_rate and comfort are 0..1, efficiency in %."""

    planned: int
    evaluated: int
    driving_score: float
    success_rate: float
    abilities: tuple[tuple[str, float | None], ...]
    ability_mean: float | None
    efficiency: float | None
    comfort: float | None
    routes: tuple[RouteSummary, ...]


NOT_RUN = "Not run"


def summarize(
    metas: Sequence[RouteMeta],
    records: Sequence[Mapping[str, Any]],
    metric_infos: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]],
) -> SuiteSummary:
    """Everything the summary table shows. metas: the planned routes; records: those that ran;
    metric_infos: each route's ego log by route_id (a route without one has no comfort)."""
    planned = len(metas)
    if planned == 0:
        raise ValueError("a suite needs at least one planned route")
    by_id = {r["route_id"]: r for r in records}
    unknown = sorted(set(by_id) - {m.route_id for m in metas})
    if unknown:
        raise ValueError(f"records for routes that are not planned: {unknown}")
    rows = []
    comforts = []
    for meta in sorted(metas, key=lambda m: m.index):
        record = by_id.get(meta.route_id)
        if record is None:
            rows.append(
                RouteSummary(
                    meta.index,
                    meta.route_id,
                    meta.scenario_type,
                    NOT_RUN,
                    None,
                    None,
                    None,
                    False,
                    None,
                    None,
                    (),
                )
            )
            continue
        log = metric_infos.get(meta.route_id)
        comfort_value = route_comfort(log) if log is not None else None
        if comfort_value is not None:
            comforts.append(comfort_value)
        counts = tuple(
            (key, len(messages))
            for key, messages in record["infractions"].items()
            if messages and key != _MIN_SPEED
        )
        scores = record["scores"]
        rows.append(
            RouteSummary(
                meta.index,
                meta.route_id,
                meta.scenario_type,
                record["status"],
                scores["score_composed"],
                scores["score_route"],
                scores["score_penalty"],
                is_success(record),
                route_efficiency(record),
                comfort_value,
                counts,
            )
        )
    ran = [by_id[m.route_id] for m in sorted(metas, key=lambda m: m.index) if m.route_id in by_id]
    ability = abilities(ran, metas)
    present = [v for v in ability.values() if v is not None]
    return SuiteSummary(
        planned=planned,
        evaluated=len(ran),
        driving_score=driving_score(ran, planned),
        success_rate=success_rate(ran, planned),
        abilities=tuple(ability.items()),
        ability_mean=sum(present) / len(present) if present else None,
        efficiency=efficiency(ran),
        comfort=sum(comforts) / len(comforts) if comforts else None,
        routes=tuple(rows),
    )
