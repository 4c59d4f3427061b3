"""Scenario types on the SUMO backend, driven end to end by the expert and the baselines."""

import functools

import numpy as np
import pytest

pytest.importorskip("libsumo")

from agent.base import RouteInfo  # noqa: E402
from agent.registry import make_agent  # noqa: E402
from eval.infractions import RouteMeta  # noqa: E402
from eval.monitors import RouteMonitor  # noqa: E402
from eval.runner import ObservationBuilder, RouteJob, drive  # noqa: E402
from scenarios.library import SCENARIO_TYPES, build  # noqa: E402
from scenarios.schema import ScenarioSpec, load_suite  # noqa: E402
from scenarios.signalized import SIGNALIZED_TYPES  # noqa: E402
from sim.backends.base import FlowSpec, TrafficSpec  # noqa: E402
from sim.closed_loop import ClosedLoop  # noqa: E402
from sim.roads import four_way_junction  # noqa: E402
from sim.route import build_route, lane_path  # noqa: E402
from sim.scene import Scene  # noqa: E402
from sim.types import EgoState, Weather  # noqa: E402

SUCCESS = ("Perfect", "Completed")


@pytest.fixture(autouse=True, scope="module")
def sumo_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SPARC_SIM_CACHE", str(tmp_path_factory.mktemp("sumo-cache")))
        yield


def run(spec: ScenarioSpec, tmp_path, agent: str = "expert") -> dict:
    job = RouteJob(0, spec, 10, 0, tmp_path, functools.partial(make_agent, agent))
    outcome = drive(job)
    assert outcome.error is None, outcome.error
    return outcome.record


def infractions(record: dict) -> dict:
    return {k: v for k, v in record["infractions"].items() if v and k != "min_speed_infractions"}


def test_sumo_types_are_registered_and_need_the_sumo_backend():
    for t in SIGNALIZED_TYPES:
        assert SCENARIO_TYPES[t.name].backend == "sumo"
    with pytest.raises(ValueError, match='needs backend = "sumo"'):
        ScenarioSpec(route_id="r", type="PedestrianCrossing")
    dev10 = load_suite("scenarios/suites/dev10.toml")
    assert len(dev10.routes) == 10 and len({r.type for r in dev10.routes}) == 10
    base = load_suite("scenarios/suites/base.toml")
    assert not any(SCENARIO_TYPES[r.type].backend == "sumo" for r in base.routes)


def test_a_highway_scenario_scores_alike_on_both_backends(tmp_path):
    records, maps = {}, {}
    for backend in ("highway", "sumo"):
        spec = ScenarioSpec(route_id=f"hb_{backend}", type="HardBreakRoute", backend=backend, seed=3)
        maps[backend] = build(spec).map
        records[backend] = run(spec, tmp_path / backend)
    highway, sumo = (records[b]["scores"]["score_composed"] for b in ("highway", "sumo"))
    assert highway >= 90.0 and sumo >= 90.0 and abs(highway - sumo) <= 10.0
    a, b = maps["highway"], maps["sumo"]
    assert [lane.key for lane in a.lanes] == [lane.key for lane in b.lanes]
    assert all(np.array_equal(p.points, q.points) for p, q in zip(a.polylines, b.polylines, strict=True))


def test_the_expert_turns_left_into_the_flow_of_dev10_route_28198(tmp_path):
    spec = next(r for r in load_suite("scenarios/suites/dev10.toml").routes if r.route_id == "28198")
    record = run(spec, tmp_path)
    assert record["status"] in SUCCESS and not infractions(record)
    assert record["scores"]["score_composed"] == pytest.approx(100.0)


def test_running_a_red_light_is_detected(tmp_path):
    spec = ScenarioSpec(route_id="red", type="VanillaSignalizedTurnEncounterRedLight", backend="sumo", seed=1)
    record = run(spec, tmp_path, agent="constant-velocity")
    (message,) = record["infractions"]["red_light"]
    assert message.startswith("Agent ran a red light ") and " at (x=" in message
    assert record["scores"]["score_penalty"] <= 0.7


@pytest.mark.slow
@pytest.mark.parametrize("name", [t.name for t in SIGNALIZED_TYPES])
def test_the_expert_succeeds_on_every_sumo_type(name, tmp_path):
    for seed in (1, 2):
        spec = ScenarioSpec(route_id=f"{name}_{seed}", type=name, backend="sumo", seed=seed)
        record = run(spec, tmp_path / str(seed))
        assert record["status"] in SUCCESS and not infractions(record), (
            seed,
            record["status"],
            infractions(record),
        )


def stop_sign_scene() -> Scene:
    """The ego crosses a junction straight from a minor arm with a stop sign; the main road has
    light traffic."""
    layout = four_way_junction("stop", 80.0, stop_signs=True)
    m = layout.map_data()
    keys = [("o3", "i3", 0), ("i3", "i1~", 0), ("i1~", "o1~", 0)]
    route = build_route(m, "stop", lane_path(m, keys, 40.0, 40.0))
    ego = EgoState(float(route.waypoints[0][0]), float(route.waypoints[0][1]), float(route.headings[0]), 0.0)
    flows = (FlowSpec(("o0", "i0", 0), 12.0, 9.0, destination="o2~"),)
    return Scene(
        route_id="stop",
        scenario_type="VanillaNonSignalizedTurnEncounterStopsign",
        scenario_name="Stop_1",
        town="Synthetic",
        weather_id="0",
        layout=layout,
        map=m,
        route=route,
        ego_start=ego,
        traffic=TrafficSpec((), seed=0, flows=flows),
        behaviours=(),
        weather=Weather(),
        backend="sumo",
        seed=0,
        speed_limit=11.1,
    )


def drive_scene(scene: Scene, agent_name: str) -> dict:
    meta = RouteMeta(
        0, "RouteScenario_stop_rep0", scene.scenario_name, scene.scenario_type, "Synthetic", "0", "stop", None
    )
    monitor = RouteMonitor(scene.route, scene.map, meta)
    loop = ClosedLoop(scene, lambda world: (monitor.update(world), monitor.done)[1])
    try:
        world = loop.reset()
        agent = make_agent(agent_name)
        agent.reset(RouteInfo("r", scene.route.waypoints, 0, route=scene.route, map=scene.map))
        observer = ObservationBuilder(agent, scene, np.random.SeedSequence(0))
        while not loop.done and world.tick < 2400:
            world = loop.advance(agent.act(observer.observe(world)))
    finally:
        loop.close()
    return monitor.finish(duration_system=0.0)


def test_the_expert_halts_at_a_stop_sign_and_constant_velocity_runs_it():
    expert = drive_scene(stop_sign_scene(), "expert")
    assert expert["status"] in SUCCESS and not infractions(expert)
    runner = drive_scene(stop_sign_scene(), "constant-velocity")
    (message,) = runner["infractions"]["stop_infraction"]
    assert message.startswith("Agent ran a stop with id=")
