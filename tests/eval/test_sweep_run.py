"""Sweeps driven end to end on tiny grids of 100 m routes: the executors and worker counts give the
same records byte for byte, a sweep killed with -9 resumes to the uninterrupted result, and failing
routes become Failed records while every other record stays intact."""

import dataclasses
import functools
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sweep_agents import FaultyExpert

from eval.cli import main
from eval.executors import LocalExecutor, RayExecutor
from eval.runner import run_suite
from eval.sweep import run_sweep, sweep_jobs
from scenarios.sweep import load_sweep

TINY = """
name = "tiny"
type = "StaticCutIn"
seed = 5
# A route takes seconds; the budget only has to outlast Ray's worker start on a loaded machine.
wall_budget = 600
base = { road = { length = 100.0 } }

[[axes]]
name = "gap"
target = "params.trigger_distance"
offset = 6.15
values = [GAPS]

[[axes]]
target = "params.cut_speed"
values = [8, 12]
"""
WALL_CLOCK = re.compile(r'\n\s*"duration_system": [0-9.e+-]+')


def sweep_file(directory: Path, gaps: str = "1, 20") -> Path:
    path = directory / "tiny.toml"
    path.write_text(TINY.replace("GAPS", gaps))
    return path


def records_text(run: Path) -> dict[str, str]:
    """Every record and ego log of a run, the record's wall-clock field cut out."""
    files = sorted((run / "records").glob("*.json")) + sorted((run / "metric").glob("*/metric_info.json"))
    return {str(f.relative_to(run)): WALL_CLOCK.sub("", f.read_text()) for f in files}


def results_text(run: Path) -> str:
    text = WALL_CLOCK.sub("", (run / "results.json").read_text())
    return text


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return sweep_file(tmp_path_factory.mktemp("sweep"))


@pytest.fixture(scope="module")
def reference(tiny, tmp_path_factory):
    run = tmp_path_factory.mktemp("reference")
    result = run_sweep(load_sweep(tiny), run, LocalExecutor(workers=1))
    return run, result


def test_sweep_outputs(reference):
    run, result = reference
    assert len(records_text(run)) == 8 and result.summary.evaluated == 4
    import pyarrow.parquet as pq

    rows = pq.read_table(run / "sweep.parquet").to_pylist()
    assert [(r["gap"], r["cut_speed"]) for r in rows] == [(1.0, 8.0), (1.0, 12.0), (20.0, 8.0), (20.0, 12.0)]
    assert all(r["status"].startswith(("Completed", "Perfect", "Failed")) for r in rows)
    by_gap = {r["gap"]: r["success"] for r in rows}
    # physics: a car pulling out 1 m ahead is hit; one 20 m ahead is not.
    assert by_gap == {1.0: False, 20.0: True}
    gap = result.axes[0]
    assert gap.levels == (1.0, 20.0) and [c.success_rate for c in gap.cells] == [0.0, 1.0]
    assert [c.describe("gap") for c in gap.crossings()] == ["gap < 10.5 (between 1 and 20)"]
    png = (run / "heatmaps" / "gap__cut_speed.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    summary = (run / "summary.md").read_text()
    assert "- gap: success < 50 % where gap < 10.5 (between 1 and 20)" in summary
    assert "# Bench2Drive summary" in summary and "![gap x cut_speed](heatmaps/gap__cut_speed.png)" in summary
    plan = json.loads((run / "sweep.json").read_text())
    assert plan["agent"] == "expert" and plan["name"] == "tiny"


def test_two_local_workers_and_ray_give_the_same_records(reference, tiny, tmp_path):
    run, _ = reference
    expected = records_text(run)
    run_sweep(load_sweep(tiny), tmp_path / "local2", LocalExecutor(workers=2))
    assert records_text(tmp_path / "local2") == expected
    assert results_text(tmp_path / "local2") == results_text(run)
    pytest.importorskip("ray")
    run_sweep(load_sweep(tiny), tmp_path / "ray", RayExecutor(workers=2))
    assert records_text(tmp_path / "ray") == expected
    assert results_text(tmp_path / "ray") == results_text(run)


def _wait_for_record(run: Path, process: subprocess.Popen, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list((run / "records").glob("*.json")) if (run / "records").exists() else []:
            return
        assert process.poll() is None, "the sweep ended before it could be killed"
        time.sleep(0.2)
    raise AssertionError("no record appeared")


def test_a_sweep_killed_with_sigkill_resumes_to_the_uninterrupted_result(reference, tiny, tmp_path):
    run = tmp_path / "killed"
    command = [sys.executable, "-m", "eval.cli", "sweep", str(tiny), "--out", str(run), "--workers", "1"]
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        _wait_for_record(run, process)
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    kept = {p.name: p.stat().st_mtime_ns for p in (run / "records").glob("*.json")}
    assert 1 <= len(kept) < 4
    assert main(["sweep", str(tiny), "--out", str(run), "--workers", "2"]) == 0
    assert records_text(run) == records_text(reference[0])
    assert results_text(run) == results_text(reference[0])
    # only the missing routes ran again
    assert {name: (run / "records" / name).stat().st_mtime_ns for name in kept} == kept


def test_a_resumed_directory_must_hold_the_same_sweep(reference, tiny, capsys):
    run, _ = reference
    assert main(["sweep", str(tiny), "--out", str(run), "--agent", "stop"]) == 2
    assert "holds another run (its sweep.json differs in agent)" in capsys.readouterr().err


def test_failing_routes_become_failed_records_and_the_others_stay_intact(reference, tmp_path):
    spec = load_sweep(sweep_file(tmp_path, "1, 20, 25, 30"))
    faults = (
        ("gap-25.cut_speed-8", "raise"),
        ("gap-25.cut_speed-12", "nan"),
        ("gap-30.cut_speed-8", "die"),
        ("gap-30.cut_speed-12", "hang"),
    )
    run = tmp_path / "faulty"
    jobs = sweep_jobs(spec, run, functools.partial(FaultyExpert, faults))
    jobs[-1] = dataclasses.replace(jobs[-1], wall_budget=2.0)
    result = run_suite(jobs, run, LocalExecutor(workers=2, kill_grace=1.0))
    assert result.summary.evaluated == 8
    texts = records_text(run)
    for name, text in records_text(reference[0]).items():
        assert texts[name] == text
    records = {r["route_id"].removeprefix("RouteScenario_tiny."): r for r in result.records}
    expected = {
        "gap-25.cut_speed-8_rep0": ("Failed - Agent crashed", "RuntimeError: injected agent failure"),
        "gap-25.cut_speed-12_rep0": ("Failed - Agent crashed", "NaN"),
        "gap-30.cut_speed-8_rep0": ("Failed - Simulation crashed", "worker process died (exit code 3)"),
        "gap-30.cut_speed-12_rep0": (
            "Failed - Simulation crashed",
            "killed after exceeding its wall-clock budget of 2 s (+1 s grace)",
        ),
    }
    for route, (status, error) in expected.items():
        assert records[route]["status"] == status and error in records[route]["meta"]["error"]
