"""Randomised scenario variants for training data: every type, all weathers, seeds disjoint from
the evaluation suites."""

from __future__ import annotations

import numpy as np

from scenarios.library import SCENARIO_TYPES
from scenarios.schema import RoadSpec, ScenarioSpec, TrafficDensity, WeatherSpec

# Seeds of training variants start here; dev10 and base use seeds below 100000.
TRAIN_SEED_BASE = 1_000_000
WEATHERS = ("clear", "cloudy", "rain", "fog", "night")


def random_variant(index: int, seed: int = TRAIN_SEED_BASE, types: list[str] | None = None) -> ScenarioSpec:
    """The index-th training variant: type round-robin, every other field drawn from its range."""
    names = types or sorted(t for t, s in SCENARIO_TYPES.items() if s.backend == "highway")
    type_name = names[index % len(names)]
    rng = np.random.default_rng([seed, index])
    # Open-ended parameters (an infinite bound means "off") keep their defaults.
    params = {
        key: float(rng.uniform(low, high))
        for key, (low, high, _) in SCENARIO_TYPES[type_name].params.items()
        if np.isfinite(low) and np.isfinite(high)
    }
    kind = WEATHERS[int(rng.integers(len(WEATHERS)))]
    weather = WeatherSpec(kind=kind, intensity=float(rng.uniform(0.3, 1.0)) if kind != "clear" else 0.0)
    curved = rng.uniform() < 0.4
    road = RoadSpec(
        lane_width=float(rng.uniform(3.2, 3.8)),
        curve_radius=float(rng.uniform(150.0, 600.0)) if curved else None,
    )
    traffic = TrafficDensity(density=float(rng.uniform(0.1, 0.6)), speed_factor=float(rng.uniform(0.7, 1.05)))
    return ScenarioSpec(
        route_id=f"train_{index:05d}_{type_name}",
        type=type_name,
        seed=seed + index,
        weather=weather,
        weather_id=f"{kind}{int(weather.intensity * 100)}",
        road=road,
        traffic=traffic,
        trigger_scale=float(rng.uniform(0.7, 1.4)),
        params=params,
    )
