"""`sparc-sim collect`: the expert drives randomised training variants; world states are logged.

Perturbations: at random times the executed control is pushed off the expert's for about a second
(a steering bias, which gives a lateral offset and heading error, or a throttle / brake offset,
which gives a speed error). The logged label stays the expert's plan from the perturbed state, so a
learned agent sees, and learns to leave, the states its own errors lead to.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.base import RouteInfo
from agent.data import EpisodeLog, EpisodeRecorder
from agent.expert import ExpertAgent
from eval.infractions import RouteMeta, default_save_name
from eval.monitors import RouteMonitor
from eval.results import atomic_write_text
from eval.runner import ObservationBuilder
from scenarios.library import build
from scenarios.randomize import TRAIN_SEED_BASE, random_variant
from scenarios.schema import ScenarioSpec
from sim.closed_loop import ClosedLoop
from sim.types import Control, Plan, WorldState

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Perturbation:
    """Schedule of control perturbations: start every `gap` s (drawn), lasting `duration` s (drawn)."""

    gap: tuple[float, float] = (4.0, 10.0)
    duration: tuple[float, float] = (0.6, 1.5)
    steer_bias: tuple[float, float] = (0.04, 0.12)
    pedal_offset: tuple[float, float] = (0.2, 0.5)


class _Perturber:
    def __init__(self, rng: np.random.Generator, spec: Perturbation | None) -> None:
        self.rng = rng
        self.spec = spec
        self.until = -1.0
        self.next = float(rng.uniform(*spec.gap)) if spec else np.inf
        self.steer = 0.0
        self.pedal = 0.0

    def control(self, time: float, control: Control) -> Control | None:
        """The perturbed control now, or None when not perturbing."""
        spec = self.spec
        if spec is None:
            return None
        if time >= self.next:
            self.until = time + float(self.rng.uniform(*spec.duration))
            self.next = self.until + float(self.rng.uniform(*spec.gap))
            sign = 1.0 if self.rng.uniform() < 0.5 else -1.0
            if self.rng.uniform() < 0.6:
                self.steer, self.pedal = sign * float(self.rng.uniform(*spec.steer_bias)), 0.0
            else:
                self.steer, self.pedal = 0.0, sign * float(self.rng.uniform(*spec.pedal_offset))
        if time >= self.until:
            return None
        throttle, brake = control.throttle, control.brake
        if self.pedal > 0:
            throttle, brake = min(1.0, throttle + self.pedal), 0.0
        elif self.pedal < 0:
            throttle, brake = 0.0, min(1.0, brake - self.pedal)
        return Control(steer=control.steer + self.steer, throttle=throttle, brake=brake)


class CollectError(ValueError):
    """A data folder that holds another collection's episodes; the message is one line."""


def collect_episode(
    spec: ScenarioSpec, path: Path, perturbation: Perturbation | None = Perturbation()
) -> dict[str, Any]:
    """Drive one training variant with the expert and write its log to `path`."""
    scene = build(spec)
    route_id = f"RouteScenario_{spec.route_id}_rep0"
    meta = RouteMeta(
        0,
        route_id,
        spec.scenario_name,
        spec.type,
        spec.town,
        spec.weather_id,
        default_save_name(route_id, spec.town, spec.scenario_name, spec.weather_id),
    )
    monitor = RouteMonitor(scene.route, scene.map, meta)

    def on_tick(world: WorldState) -> bool:
        monitor.update(world)
        return monitor.done

    expert = ExpertAgent()
    root = np.random.SeedSequence([spec.seed, 7])
    perturb_seed, sensor_seed = root.spawn(2)
    expert.reset(RouteInfo(route_id, scene.route.waypoints, spec.seed, scene.route, scene.map))
    observer = ObservationBuilder(expert, scene, sensor_seed)
    perturber = _Perturber(np.random.default_rng(perturb_seed), perturbation)
    info = {"spec": spec.model_dump(mode="json"), "perturb": perturbation is not None}
    recorder = EpisodeRecorder(spec.route_id, info, scene.map, scene.weather, scene.route.waypoints)
    loop = ClosedLoop(scene, on_tick)
    try:
        world = loop.reset()
        while not loop.done:
            obs = observer.observe(world)
            plan = expert.act(obs)
            assert plan.control is not None
            pushed = perturber.control(world.time, plan.control)
            recorder.add(world, plan, obs.command, obs.target_point, pushed is not None)
            world = loop.advance(plan if pushed is None else Plan(plan.waypoints, control=pushed))
    finally:
        loop.close()
    record = monitor.finish(duration_system=0.0)
    outcome = {
        "status": record["status"],
        "score": record["scores"]["score_composed"],
        "ticks": monitor.ticks,
    }
    recorder.finish(outcome).save(path)
    return outcome


def episode_specs(episodes: int, seed: int = TRAIN_SEED_BASE) -> list[ScenarioSpec]:
    return [random_variant(k, seed) for k in range(episodes)]


def _collect_one(args: tuple[ScenarioSpec, Path, bool]) -> tuple[str, dict[str, Any] | None, str | None]:
    spec, path, perturb = args
    try:
        return spec.route_id, collect_episode(spec, path, Perturbation() if perturb else None), None
    except Exception as exc:  # noqa: BLE001 - reported, the collection goes on
        return spec.route_id, None, f"{type(exc).__name__}: {exc}"


def collect(
    out: Path,
    episodes: int,
    seed: int = TRAIN_SEED_BASE,
    workers: int = 1,
    perturb: bool = True,
    progress: Any = None,
) -> dict[str, Any]:
    """Collect `episodes` variants into `out/episodes/*.npz`; existing complete episodes of the same
    collection (the same variant, so the same seed, and the same perturbation setting) are kept
    (resumable); one of another collection raises CollectError. Writes `out/manifest.json` and returns it.
    """
    out = Path(out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    specs = episode_specs(episodes, seed)
    todo = []
    for spec in specs:
        path = out / "episodes" / f"{spec.route_id}.npz"
        if path.exists():
            try:
                log = EpisodeLog.load(path)
            except ValueError as error:
                logger.warning("%s; collecting it again", error)
            else:
                _check_same_collection(path, log.info, spec, seed, perturb)
                continue
        todo.append((spec, path, perturb))
    results: Iterable = _run(todo, workers)
    if progress is not None:
        results = progress(results, len(todo))
    for route_id, _outcome, error in results:
        if error is not None:
            logger.error("episode %s failed: %s", route_id, error)
    manifest = {"format": "sparc-sim-dataset-1", "seed": seed, "episodes": []}
    for spec in specs:
        path = out / "episodes" / f"{spec.route_id}.npz"
        try:
            log = EpisodeLog.load(path)
        except (OSError, ValueError):  # not collected, or a failed episode's damaged leftover
            continue
        outcome = log.info["outcome"]
        manifest["episodes"].append(
            {
                "id": spec.route_id,
                "type": spec.type,
                "status": outcome["status"],
                "score": outcome["score"],
                "ticks": len(log),
                "simulation_ticks": outcome["ticks"],
            }
        )
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


def _check_same_collection(
    path: Path, info: dict[str, Any], spec: ScenarioSpec, seed: int, perturb: bool
) -> None:
    """CollectError unless the kept episode at `path` is the variant this collection would drive."""
    wanted = spec.model_dump(mode="json")
    kept = info.get("spec", {})
    for field in sorted(set(wanted) | set(kept)):
        if kept.get(field) != wanted.get(field):
            raise CollectError(
                f"{path}: spec field '{field}' is {kept.get(field)!r}, this collection (--seed {seed}) "
                f"drives {wanted.get(field)!r}; collect into another --out"
            )
    # Episodes collected before the setting was recorded carry no "perturb".
    if info.get("perturb", perturb) != perturb:
        raise CollectError(
            f"{path}: collected with perturbation {'on' if info['perturb'] else 'off (--no-perturb)'}, this "
            "collection has it the other way; collect into another --out"
        )


def _run(todo: list, workers: int) -> Iterable:
    if workers <= 1:
        for item in todo:
            yield _collect_one(item)
        return
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        yield from pool.map(_collect_one, todo)
