"""The closed-loop runner: one route end to end, and a suite of routes on an executor.

One tick (DESIGN.md): the world at 20 Hz, the agent at 10 Hz, the tracker every tick, the
monitors every tick. `run_route` drives one route and hands back its record; executors
(`eval.executors`) run it in worker processes, and the driver writes each record and ego log
atomically the moment it arrives, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
import traceback
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agent.base import Agent, RouteInfo
from eval.infractions import RouteMeta, default_save_name
from eval.monitors import RouteMonitor, junction_completion
from eval.results import load_records, write_metric_info, write_outputs, write_record
from eval.scoring import ABILITIES, SuiteSummary
from scenarios.library import build
from scenarios.schema import ScenarioSpec
from sim.closed_loop import ClosedLoop
from sim.env import sensorless_observation
from sim.scene import Scene
from sim.types import Observation, Plan, WorldState

if TYPE_CHECKING:
    from eval.executors import Executor
    from eval.recording import RouteRecorder

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RouteJob:
    """Everything a worker needs to drive one route, picklable.

    agent_factory: a picklable callable returning a fresh Agent (e.g. functools.partial of
    `agent.registry.make_agent`); wall_budget: seconds of wall clock before the route is stopped
    as `Failed - Simulation crashed`; record_dir: where to write the route's rerun recording
    (`eval.recording`), None for none.
    """

    index: int
    spec: ScenarioSpec
    suite_seed: int
    repetition: int
    run_dir: Path
    agent_factory: Callable[[], Agent]
    wall_budget: float = 1800.0
    record_dir: Path | None = None

    @property
    def meta_route_id(self) -> str:
        return f"RouteScenario_{self.spec.route_id}_rep{self.repetition}"


def route_seed(suite_seed: int, route_id: str, repetition: int) -> np.random.SeedSequence:
    """The root of every random stream of a route: (suite seed, route id, repetition)."""
    return np.random.SeedSequence([suite_seed, zlib.crc32(route_id.encode()), repetition])


def seeded_spec(job: RouteJob) -> ScenarioSpec:
    """The spec with its scene seed derived from the suite seed, so `--seed` changes the traffic."""
    root = route_seed(job.suite_seed, job.spec.route_id, job.repetition)
    scene_seed = int(root.spawn(1)[0].generate_state(1)[0]) ^ job.spec.seed
    return job.spec.model_copy(update={"seed": scene_seed % (2**31)})


def spec_sha256(spec: ScenarioSpec) -> str:
    """The sha256 of the spec's JSON form with sorted keys (Python's json, the same on any machine)."""
    return hashlib.sha256(json.dumps(spec.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()


def route_meta(job: RouteJob, scene: Scene | None = None) -> RouteMeta:
    spec = job.spec
    route_id = job.meta_route_id
    junction = None
    if scene is not None:
        junction = junction_completion(scene.route, scene.map)
    return RouteMeta(
        index=job.index,
        route_id=route_id,
        scenario_name=spec.scenario_name,
        scenario_type=spec.type,
        town_name=spec.town,
        weather_id=spec.weather_id,
        save_name=default_save_name(route_id, spec.town, spec.scenario_name, spec.weather_id),
        junction_completion=junction,
        spec_sha256=spec_sha256(spec),
    )


class ObservationBuilder:
    """Observations for an agent: privileged state and, for sensor agents, rendered sensors."""

    def __init__(self, agent: Agent, scene: Scene, seed: np.random.SeedSequence) -> None:
        self.agent = agent
        self.scene = scene
        self.rng = np.random.default_rng(seed)
        self.suite = None
        if getattr(agent, "uses_sensors", False):
            from sensors.observation import SensorSuite

            rig = getattr(agent, "rig", None)
            self.suite = SensorSuite(rig() if callable(rig) else rig, int(seed.generate_state(1)[0]))
        self._index = 0

    def observe(self, world: WorldState) -> Observation:
        route = self.scene.route
        self._index = route.nearest_index(world.ego.box_centre, self._index)
        target, command = route.target_and_command(world.ego.xy, world.ego.yaw, self._index)
        privileged = world if self.agent.privileged else None
        if self.suite is not None:
            obs = self.suite.observe(world, target, command, self.rng)
            if privileged is not None:
                from dataclasses import replace

                obs = replace(obs, privileged=privileged)
            return obs
        return sensorless_observation(world, target, command, privileged)


@dataclass(frozen=True)
class RouteOutcome:
    """What a worker hands back for one route: the record and ego log to write, or, when the route
    could not even be set up, no record and the error. Plain data (errors as text, since libsumo's
    exceptions do not pickle), so it crosses process and Ray boundaries."""

    route_id: str
    record: dict[str, Any] | None
    metric_info: dict[str, Any] = field(default_factory=dict)
    save_name: str = ""
    error: str | None = None
    wall_time: float = 0.0
    ticks: int = 0


def _plan_is_finite(plan: Plan) -> bool:
    if plan.control is not None:
        return bool(np.isfinite([plan.control.steer, plan.control.throttle, plan.control.brake]).all())
    return bool(np.all(np.isfinite(plan.waypoints)))


def _last_line(error: str) -> str:
    return error.strip().splitlines()[-1]


def _drive(job: RouteJob) -> RouteOutcome:
    start = time.perf_counter()
    spec = seeded_spec(job)
    root = route_seed(job.suite_seed, job.spec.route_id, job.repetition)
    sensor_seed = root.spawn(2)[1]
    scene = build(spec)
    meta = route_meta(job, scene)
    monitor = RouteMonitor(scene.route, scene.map, meta)
    crash: str | None = None
    error: str | None = None

    recorder: RouteRecorder | None = None

    def on_tick(world: WorldState) -> bool:
        monitor.update(world)
        if recorder is not None:
            recorder.log_tick(world, monitor)
        return monitor.done

    loop = ClosedLoop(scene, on_tick)
    try:
        world = loop.reset()
        try:
            agent = job.agent_factory()
            agent.reset(
                RouteInfo(
                    route_id=meta.route_id,
                    route_waypoints=scene.route.waypoints,
                    seed=int(root.generate_state(1)[0]),
                    route=scene.route if agent.privileged else None,
                    map=scene.map if agent.privileged else None,
                )
            )
            observer = ObservationBuilder(agent, scene, sensor_seed)
        except Exception:  # noqa: BLE001 - any agent failure is the agent's
            crash, error = "Agent crashed", traceback.format_exc(limit=8)
        if crash is None and job.record_dir is not None:
            recorder = _recorder(job, job.record_dir, scene, meta.route_id, observer)
        while crash is None and not loop.done:
            try:
                obs = observer.observe(world)
                plan = agent.act(obs)
                if not _plan_is_finite(plan):
                    raise ValueError("the agent returned NaN or infinite values")
            except Exception:  # noqa: BLE001
                crash, error = "Agent crashed", traceback.format_exc(limit=8)
                break
            if recorder is not None:
                recorder.log_step(world, obs, plan)
            world = loop.advance(plan)
            if time.perf_counter() - start > job.wall_budget:
                crash, error = "Simulation crashed", f"wall-clock budget of {job.wall_budget:g} s exceeded"
    except Exception:  # noqa: BLE001 - a failure of ours, not the agent's
        crash, error = "Simulation crashed", traceback.format_exc(limit=8)
    finally:
        loop.close()
        if recorder is not None:
            recorder.close()
    wall = time.perf_counter() - start
    record = monitor.finish(duration_system=round(wall, 3), crash_reason=crash)
    if error is not None:
        record.setdefault("meta", {})["error"] = _last_line(error)
        logger.warning("route %s: %s", meta.route_id, _last_line(error))
    return RouteOutcome(
        meta.route_id, record, monitor.metric_info, meta.save_name, error, wall, monitor.ticks
    )


def _recorder(
    job: RouteJob, record_dir: Path, scene: Scene, route_id: str, observer: ObservationBuilder
) -> RouteRecorder | None:
    """The route's recorder (`eval.recording.open_recorder`), None where it cannot be opened; it
    draws from the route's third random stream, so that the drive stays the same."""
    from eval.recording import open_recorder, rrd_path

    seed = route_seed(job.suite_seed, job.spec.route_id, job.repetition).spawn(3)[2]
    return open_recorder(rrd_path(record_dir, route_id), scene, route_id, seed, observer.suite)


def run_route(job: RouteJob) -> RouteOutcome:
    """Drive one route in this process and return its record and ego log; write nothing. The
    function every executor runs, one route per task. Never raises: an agent error is `Failed -
    Agent crashed`, a simulation error or an exceeded wall budget `Failed - Simulation crashed`, each
    with the error in `record["meta"]["error"]`; a route that cannot be set up comes back without a
    record and with the traceback as text."""
    try:
        return _drive(job)
    except Exception:  # noqa: BLE001
        return RouteOutcome(job.meta_route_id, None, error=traceback.format_exc(limit=8))


def write_outcome(run_dir: Path, outcome: RouteOutcome) -> None:
    """Write a finished route's ego log, then its record (each atomically); nothing without a record."""
    if outcome.record is None:
        logger.error("route %s could not run: %s", outcome.route_id, outcome.error)
        return
    write_metric_info(run_dir, outcome.save_name, outcome.metric_info)
    write_record(run_dir, outcome.record)


def drive(job: RouteJob) -> RouteOutcome:
    """Drive one route in this process and write its record and ego log (`run_route` + `write_outcome`)."""
    outcome = run_route(job)
    write_outcome(job.run_dir, outcome)
    return outcome


def stopped_outcome(job: RouteJob, error: str, wall_time: float) -> RouteOutcome:
    """The record of a route its executor had to stop (killed past its wall budget, or its worker
    process died): `Failed - Simulation crashed` with no progress and `error` in the record's meta."""
    scene = build(seeded_spec(job))
    meta = route_meta(job, scene)
    monitor = RouteMonitor(scene.route, scene.map, meta)
    record = monitor.finish(duration_system=round(wall_time, 3), crash_reason="Simulation crashed")
    record["meta"]["error"] = error
    logger.warning("route %s: %s", meta.route_id, error)
    return RouteOutcome(meta.route_id, record, monitor.metric_info, meta.save_name, error, wall_time)


def plan_meta(job: RouteJob) -> RouteMeta:
    """The planned route's meta without driving it; the scene is built only where the meta needs it
    (the first junction of Traffic_Signs routes). A scene that fails to build leaves the meta without
    its junction: the route then fails to set up where it runs, as a route of any other type would,
    and does not take the run down here."""
    if job.spec.type not in ABILITIES["Traffic_Signs"]:
        return route_meta(job)
    try:
        scene = build(seeded_spec(job))
    except Exception as exc:  # noqa: BLE001 - reported; the route's own run reports it again
        logger.warning("route %s: its scene does not build (%s)", job.meta_route_id, exc)
        return route_meta(job)
    return route_meta(job, scene)


@dataclass(frozen=True)
class SuiteRun:
    """A finished `run_suite`: the summary, the planned routes and the records they have."""

    summary: SuiteSummary
    metas: tuple[RouteMeta, ...]
    records: tuple[dict[str, Any], ...]


def run_suite(
    jobs: Sequence[RouteJob],
    run_dir: Path,
    executor: Executor,
    progress: Callable[[Iterable[RouteOutcome], int], Iterable[RouteOutcome]] | None = None,
    sensors: Sequence[str] = (),
) -> SuiteRun:
    """Run every job without a valid record in run_dir on `executor`, writing each record the moment
    it arrives, then write results.json, merged.json and summary.md."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    metas = tuple(plan_meta(job) for job in jobs)
    loaded = load_records(run_dir, metas)
    todo = [job for job in jobs if job.meta_route_id not in loaded.done]
    outcomes: Iterable[RouteOutcome] = _written(executor.run(todo), run_dir)
    if progress is not None:
        outcomes = progress(outcomes, len(todo))
    for _ in outcomes:
        pass
    final = load_records(run_dir, metas)
    summary = write_outputs(run_dir, metas, list(final.records), sensors)
    return SuiteRun(summary, metas, final.records)


def _written(outcomes: Iterable[RouteOutcome], run_dir: Path) -> Iterator[RouteOutcome]:
    for outcome in outcomes:
        write_outcome(run_dir, outcome)
        yield outcome
