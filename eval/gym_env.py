"""`sparc_sim/ClosedLoop-v0`: the gymnasium Env wired to scenarios and Bench2Drive monitors.

    import gymnasium as gym
    import sim  # registers the Env
    env = gym.make("sparc_sim/ClosedLoop-v0", scenario="scenarios/files/cut_in.toml")

`scenario` is a scenario TOML file or a scenario type name (default: HardBreakRoute); each reset
seed builds a new variant of it.
"""

from __future__ import annotations

from pathlib import Path

from eval.infractions import RouteMeta, default_save_name
from eval.monitors import RouteMonitor
from scenarios.library import build
from scenarios.schema import ScenarioSpec, load_scenario
from sim.env import ClosedLoopEnv
from sim.scene import Scene


def _spec(scenario: str) -> ScenarioSpec:
    if scenario.endswith(".toml") or Path(scenario).exists():
        return load_scenario(scenario)
    return ScenarioSpec(route_id=f"gym_{scenario}", type=scenario)


def _monitor(scene: Scene) -> RouteMonitor:
    route_id = f"RouteScenario_{scene.route_id}_rep0"
    meta = RouteMeta(
        index=0,
        route_id=route_id,
        scenario_name=scene.scenario_name,
        scenario_type=scene.scenario_type,
        town_name=scene.town,
        weather_id=scene.weather_id,
        save_name=default_save_name(route_id, scene.town, scene.scenario_name, scene.weather_id),
    )
    return RouteMonitor(scene.route, scene.map, meta)


def make_closed_loop_env(scenario: str = "HardBreakRoute") -> ClosedLoopEnv:
    spec = _spec(scenario)

    def scene_factory(seed: int) -> Scene:
        return build(spec.model_copy(update={"seed": seed}))

    return ClosedLoopEnv(scene_factory, _monitor)
