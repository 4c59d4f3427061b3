"""rerun recordings: a recorded route opens with rerun's own reader, holds the expected entities and
frames, and recording changes no record."""

import functools
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from agent.registry import make_agent
from eval.cli import resolve_suite
from eval.recording import rrd_path
from eval.runner import RouteJob, run_route

RERUN = Path(sys.executable).parent / "rerun"
CHUNK = re.compile(r"with (\d+) rows .* - (/\S+) - data columns")


def rrd_rows(path: Path) -> Counter:
    """Rows per entity of the recording store, read with `rerun rrd print`."""
    out = subprocess.run([RERUN, "rrd", "print", path], capture_output=True, text=True, check=True).stdout
    rows: Counter = Counter()
    for match in CHUNK.finditer(out):
        rows[match.group(2)] += int(match.group(1))
    return rows


def smoke_job(tmp: Path, record_dir: Path | None) -> RouteJob:
    suite = resolve_suite("smoke")
    factory = functools.partial(make_agent, "expert", None)
    return RouteJob(0, suite.routes[0], suite.seed, 0, tmp, factory, record_dir=record_dir)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    plain = run_route(smoke_job(tmp / "plain", None))
    outcome = run_route(smoke_job(tmp / "run", tmp / "rrd"))
    return plain, outcome, rrd_path(tmp / "rrd", outcome.route_id)


def test_recording_changes_no_record(recorded):
    plain, outcome, _ = recorded
    assert plain.record is not None and outcome.record is not None
    plain.record["meta"].pop("duration_system")
    outcome.record["meta"].pop("duration_system")
    assert outcome.record == plain.record
    assert outcome.metric_info == plain.metric_info


def test_recording_opens_with_rerun_and_holds_every_frame(recorded):
    _, outcome, path = recorded
    verify = subprocess.run([RERUN, "rrd", "verify", path], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    rows = rrd_rows(path)
    ticks = outcome.ticks
    steps = len(range(0, ticks, 2))
    for entity in (
        "/world/ego",
        "/world/ego_frame",
        "/world/actors",
        "/metrics/speed",
        "/metrics/running_score",
    ):
        assert rows[entity] == ticks, entity
    assert rows["/world/plan"] == steps
    assert rows["/world/ego_frame/radar"] == steps
    cameras = [e for e in rows if e.startswith("/world/ego_frame/cam/")]
    assert len(cameras) == 6 and "/world/ego_frame/cam/CAM_FRONT" in cameras
    # each camera: one static pinhole chunk row plus one JPEG per agent step
    assert all(rows[e] == steps + 1 for e in cameras)
    assert any(e.startswith("/world/map/") for e in rows)
    assert rows["/world/route"] == 1


class GrowingMonitor:
    """A stand-in RouteMonitor whose collision list grows by one message at tick 3."""

    class completion:  # noqa: N801 - mirrors RouteMonitor.completion
        value = 50.0

    def __init__(self) -> None:
        self.collisions: list[str] = []

    def running_score(self) -> float:
        return 50.0

    def infractions(self) -> dict[str, list[str]]:
        return {"collisions_vehicle": list(self.collisions)}


def test_infractions_and_perception_are_logged_at_their_tick(tmp_path):
    from dataclasses import replace

    import numpy as np

    from eval.recording import RouteRecorder
    from eval.runner import seeded_spec
    from scenarios.library import build
    from sim.closed_loop import ClosedLoop
    from sim.types import Command, Observation, Plan

    job = smoke_job(tmp_path, tmp_path)
    scene = build(seeded_spec(job))
    loop = ClosedLoop(scene, lambda w: False)
    world = loop.reset()
    loop.close()
    monitor = GrowingMonitor()
    recorder = RouteRecorder(tmp_path / "r.rrd", scene, "r")
    for tick in range(6):
        if tick == 3:
            monitor.collisions.append("Agent collided against object with type=vehicle.tesla.model3")
        now = replace(world, tick=tick, time=tick * 0.05)
        recorder.log_tick(now, monitor)
        if tick % 2 == 0:
            obs = Observation(now.time, 0.0, np.zeros(3), Command.LANE_FOLLOW, np.array([5.0, 0.0]))
            detections = {"xyz": np.ones((3, 3)), "lwh": np.ones((3, 3)), "yaw": np.zeros(3)}
            detections["velocity"] = np.ones((3, 2))
            plan = Plan(np.zeros((6, 2)), detections=detections, forecasts=np.zeros((3, 6, 12, 2)))
            recorder.log_step(now, obs, plan)
    recorder.close()
    assert recorder.enabled
    rows = rrd_rows(tmp_path / "r.rrd")
    assert rows["/infractions"] == 1 and rows["/world/ego"] == 6
    assert (
        rows["/world/plan"] == rows["/world/ego_frame/detections"] == rows["/world/ego_frame/forecasts"] == 3
    )
    assert rows["/world/ego_frame/detections/velocity"] == 3 and "/world/ego_frame/radar" not in rows
