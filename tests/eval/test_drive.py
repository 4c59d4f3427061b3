"""End-to-end drives through the CLI: smoke suite, determinism, resume, exit codes."""

import json
from pathlib import Path

import pytest

from eval.cli import main

SMOKE = ["--suite", "smoke"]


def results_without_wall_clock(run: Path) -> dict:
    data = json.loads((run / "results.json").read_text())
    for record in data["_checkpoint"]["records"]:
        record["meta"].pop("duration_system")
    data["_checkpoint"]["global_record"]["meta"].pop("duration_system", None)
    return data


@pytest.fixture(scope="module")
def expert_smoke(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("expert")
    assert main(["drive", "--agent", "expert", *SMOKE, "--out", str(run)]) == 0
    return run


def test_expert_smoke_drive_finishes_every_route(expert_smoke):
    results = json.loads((expert_smoke / "results.json").read_text())
    records = results["_checkpoint"]["records"]
    assert results["_checkpoint"]["progress"] == [2, 2] and results["entry_status"] == "Finished"
    assert all(r["status"] in ("Perfect", "Completed") for r in records)
    assert all(r["meta"]["duration_game"] < 20.0 for r in records)
    merged = json.loads((expert_smoke / "merged.json").read_text())
    assert merged["eval num"] == 2 and merged["driving score"] > 90.0
    assert (expert_smoke / "summary.md").read_text().startswith("# Bench2Drive summary")
    for record in records:
        assert (expert_smoke / "records" / f"{record['route_id']}.json").exists()
        assert (expert_smoke / "metric" / record["save_name"] / "metric_info.json").exists()


def test_same_seed_gives_the_same_results(expert_smoke, tmp_path):
    assert main(["drive", "--agent", "expert", *SMOKE, "--out", str(tmp_path)]) == 0
    assert results_without_wall_clock(tmp_path) == results_without_wall_clock(expert_smoke)


def test_an_interrupted_run_resumes_to_the_same_results(expert_smoke, tmp_path):
    assert (
        main(["drive", "--agent", "expert", *SMOKE, "--routes", "smoke_cut_in", "--out", str(tmp_path)]) == 0
    )
    partial = json.loads((tmp_path / "results.json").read_text())
    assert partial["_checkpoint"]["progress"] == [1, 1]
    # A half-written record (a crash during a write that bypassed the atomic rename) is rerun.
    (tmp_path / "records" / "RouteScenario_smoke_hard_brake_rep0.json").write_text('{"route_id": ')
    assert main(["drive", "--agent", "expert", *SMOKE, "--out", str(tmp_path)]) == 0
    assert results_without_wall_clock(tmp_path) == results_without_wall_clock(expert_smoke)


def test_a_run_directory_resumes_only_the_same_agent_and_seed(expert_smoke, tmp_path, capsys):
    routes = ["--routes", "smoke_cut_in", "--out", str(tmp_path)]
    assert main(["drive", "--agent", "stop", *SMOKE, *routes]) == 0
    record = tmp_path / "records" / "RouteScenario_smoke_cut_in_rep0.json"
    written = record.read_bytes()
    assert main(["drive", "--agent", "expert", *SMOKE, *routes]) == 2
    assert "holds another run (its drive.json differs in agent)" in capsys.readouterr().err
    assert main(["drive", "--agent", "stop", *SMOKE, *routes, "--seed", "11"]) == 2
    assert "differs in seed" in capsys.readouterr().err
    assert record.read_bytes() == written
    (tmp_path / "drive.json").write_text("[1, 2]")
    assert main(["drive", "--agent", "stop", *SMOKE, *routes]) == 2
    assert "drive.json is not a JSON object" in capsys.readouterr().err
    assert record.read_bytes() == written


def test_stop_agent_scores_near_zero_and_fail_under_exits_3(tmp_path, capsys):
    code = main(["drive", "--agent", "stop", *SMOKE, "--out", str(tmp_path), "--fail-under-ds", "50"])
    assert code == 3
    merged = json.loads((tmp_path / "merged.json").read_text())
    assert merged["driving score"] <= 10.0
    assert "below threshold" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--agent", "nobody", *SMOKE], "unknown agent"),
        (["--agent", "expert", "--suite", "nowhere"], "no such suite"),
        (["--agent", "expert", *SMOKE, "--routes", "r9"], "unknown route id r9"),
        (["--agent", "os:NoSuchClass", *SMOKE], "has no class"),
        (["--agent", ":Agent", *SMOKE], "give module:Class, both parts non-empty"),
        (["--agent", "builtins:len", *SMOKE], "len cannot be made without arguments"),
        (
            ["--agent", "agent.expert:ExpertAgent", *SMOKE, "--checkpoint", "x"],
            "cannot be made with checkpoint=",
        ),
        (["--agent", "expert", *SMOKE, "--routes", ","], "--routes ',': no route id given"),
        (["--agent", "stop", *SMOKE, "--seed", "-1"], "--seed is -1: must be at least 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, fragment, tmp_path, capsys):
    assert main(["drive", *args, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err
    assert not (tmp_path / "results.json").exists()


def test_a_corrupt_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"garbage")
    code = main(
        ["drive", "--agent", "sparcad", "--checkpoint", str(bad), *SMOKE, "--out", str(tmp_path / "run")]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and "bad.safetensors" in err and "\n" not in err


def test_a_traffic_signs_scene_that_fails_to_build_does_not_take_the_run_down(tmp_path, monkeypatch, caplog):
    from agent.registry import make_agent
    from eval import runner
    from scenarios.schema import ScenarioSpec

    def failing_build(spec):  # a fake, for this test only: the scene of a spec that cannot be laid out
        raise KeyError(("i3", "i0~", 0))

    monkeypatch.setattr(runner, "build", failing_build)
    spec = ScenarioSpec.model_validate({"route_id": "9", "type": "NonSignalizedJunctionLeftTurn"})
    job = runner.RouteJob(0, spec, 0, 0, tmp_path, make_agent)
    meta = runner.plan_meta(job)
    assert meta.junction_completion is None and meta.route_id == job.meta_route_id
    assert "its scene does not build" in caplog.text
