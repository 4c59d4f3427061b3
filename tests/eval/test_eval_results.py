"""Run directory files: atomic writes, resuming, results.json, merged.json and the summary."""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest
from eval_helpers import drive, ego_centred, make_meta, straight_map, straight_route

from eval import results
from eval.cli import resolve_suite
from eval.monitors import RouteMonitor
from eval.results import (
    atomic_write_json,
    format_summary,
    load_records,
    merged_document,
    metric_path,
    record_path,
    results_document,
    write_metric_info,
    write_outputs,
    write_record,
)
from eval.runner import spec_sha256
from eval.scoring import RouteSummary, SuiteSummary, route_scores
from scenarios.schema import ScenarioSpec


def run_route(
    route_id: str, index: int, stop_at: float | None = None, spec_sha256: str | None = None
) -> tuple:
    """Drive a 100 m route at 10 m/s (optionally stopping at `stop_at` until blocked)."""
    m = straight_map()
    meta = dataclasses.replace(make_meta(route_id, index), spec_sha256=spec_sha256)
    monitor = RouteMonitor(straight_route(m, 100.0, route_id), m, meta)

    def ego_at(tick: int):
        x = 0.5 * tick if stop_at is None else min(0.5 * tick, stop_at)
        moving = stop_at is None or 0.5 * tick < stop_at
        return ego_centred(x, -1.75, speed=10.0 if moving else 0.0)

    drive(monitor, m, ego_at)
    return meta, monitor.finish(duration_system=0.5), monitor.metric_info


def save(run_dir, meta, record, metric_info) -> None:
    write_metric_info(run_dir, meta.save_name, metric_info)
    write_record(run_dir, record)


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "records" / "r.json"
    atomic_write_json(path, {"old": 1})
    with pytest.raises(TypeError):
        # json.dump has already streamed part of the document when it meets the object.
        atomic_write_json(path, {"a": list(range(10000)), "b": object()})
    assert json.loads(path.read_text()) == {"old": 1}
    assert [p.name for p in path.parent.iterdir()] == ["r.json"]


def test_failed_first_write_creates_nothing(tmp_path):
    path = tmp_path / "x.json"
    with pytest.raises(ValueError):
        atomic_write_json(path, {"nan": float("nan")})
    assert list(tmp_path.iterdir()) == []


def test_a_write_in_progress_is_no_json_file(tmp_path):
    with results.atomic_path(tmp_path / "r.json") as tmp:
        tmp.write_text("{")
        assert list(tmp_path.glob("*.json")) == []  # what a killed writer leaves is never read as a record
    assert (tmp_path / "r.json").read_text() == "{"


def test_a_finished_file_has_the_mode_of_a_plain_write(tmp_path):
    results.atomic_write_bytes(tmp_path / "atomic.bin", b"x")
    (tmp_path / "plain.bin").write_bytes(b"x")
    assert (tmp_path / "atomic.bin").stat().st_mode == (tmp_path / "plain.bin").stat().st_mode


def test_interrupted_rename_leaves_no_partial_file(tmp_path, monkeypatch):
    def fail(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(results.os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_json(tmp_path / "y.json", {"a": 1})
    assert list(tmp_path.iterdir()) == []


def test_resume_keeps_valid_records_and_reports_broken_ones(tmp_path, caplog):
    good_meta, good, good_log = run_route("RouteScenario_1_rep0", 0)
    save(tmp_path, good_meta, good, good_log)
    truncated_meta = make_meta("RouteScenario_2_rep0", 1)
    record_path(tmp_path, truncated_meta.route_id).write_text('{"index": 1, "route_id": "Route')
    unlogged_meta, unlogged, _ = run_route("RouteScenario_3_rep0", 2)
    write_record(tmp_path, unlogged)
    other_meta, other, other_log = run_route("RouteScenario_4_rep0", 3)
    other["scenario_name"] = "SomethingElse_1"
    save(tmp_path, other_meta, other, other_log)
    missing_meta = make_meta("RouteScenario_5_rep0", 4)

    with caplog.at_level(logging.WARNING, logger="eval.results"):
        loaded = load_records(tmp_path, [good_meta, truncated_meta, unlogged_meta, other_meta, missing_meta])

    assert loaded.records == (good,)
    assert loaded.done == {"RouteScenario_1_rep0"}
    bad_paths = [path for path, _ in loaded.invalid]
    assert bad_paths == [
        record_path(tmp_path, m.route_id) for m in (truncated_meta, unlogged_meta, other_meta)
    ]
    for path in bad_paths:
        assert str(path) in caplog.text
    assert "scenario_name" in dict(loaded.invalid)[record_path(tmp_path, other_meta.route_id)]


def test_resume_accepts_extra_meta_fields(tmp_path):
    meta, record, log = run_route("RouteScenario_1_rep0", 0)
    record["meta"]["error"] = "RuntimeError: boom"
    save(tmp_path, meta, record, log)
    assert load_records(tmp_path, [meta]).records == (record,)


def test_resume_drives_again_a_route_whose_spec_has_changed(tmp_path):
    meta, record, log = run_route("RouteScenario_1_rep0", 0, spec_sha256="a" * 64)
    assert record["meta"]["spec_sha256"] == "a" * 64
    save(tmp_path, meta, record, log)
    assert load_records(tmp_path, [meta]).records == (record,)
    edited = dataclasses.replace(meta, spec_sha256="b" * 64)
    loaded = load_records(tmp_path, [edited])
    assert loaded.records == () and "scenario spec has changed" in loaded.invalid[0][1]
    del record["meta"]["spec_sha256"]  # a record from before the digest
    save(tmp_path, meta, record, log)
    assert load_records(tmp_path, [edited]).records == (record,)


def test_the_spec_digest_follows_every_field_and_nothing_else():
    spec = resolve_suite("dev10").routes[0]
    assert spec_sha256(spec) == spec_sha256(ScenarioSpec.model_validate(spec.model_dump()))
    assert spec_sha256(spec) != spec_sha256(spec.model_copy(update={"seed": spec.seed + 1}))
    assert spec_sha256(spec) != spec_sha256(spec.model_copy(update={"town": spec.town + "x"}))


def test_record_from_disk_scores_the_same(tmp_path):
    meta, record, log = run_route("RouteScenario_1_rep0", 0)
    save(tmp_path, meta, record, log)
    (loaded,) = load_records(tmp_path, [meta]).records
    assert loaded == record
    assert route_scores(loaded["scores"]["score_route"], loaded["infractions"]) == record["scores"]
    assert json.loads(metric_path(tmp_path, meta.save_name).read_text()) == log


def test_results_and_merged_documents(tmp_path):
    first_meta, first, _ = run_route("RouteScenario_1_rep0", 0)
    second_meta, second, _ = run_route("RouteScenario_2_rep0", 1, stop_at=50.5)
    planned = 3
    document = results_document([second, first], planned, sensors=["carla_camera", "carla_radar"])
    checkpoint = document["_checkpoint"]
    assert checkpoint["progress"] == [2, 3]
    assert [r["route_id"] for r in checkpoint["records"]] == ["RouteScenario_1_rep0", "RouteScenario_2_rep0"]
    assert document["entry_status"] == "Started"
    assert document["eligible"] is False
    assert document["sensors"] == ["carla_camera", "carla_radar"]
    assert len(document["values"]) == len(document["labels"]) == 15
    # (100 + 50) / 3 planned routes.
    assert checkpoint["global_record"]["scores_mean"]["score_composed"] == 50.0
    assert results_document([first, second], 2)["entry_status"] == "Finished"
    assert results_document([first, second], 2)["eligible"] is True

    merged = merged_document([first, second], planned)
    assert merged["driving score"] == pytest.approx(50.0)
    assert merged["success rate"] == pytest.approx(1 / 3)
    assert merged["eval num"] == 2
    assert [r["route_id"] for r in merged["_checkpoint"]["records"]] == [
        "RouteScenario_2_rep0",
        "RouteScenario_1_rep0",
    ]
    assert all("index" not in r for r in merged["_checkpoint"]["records"])


def test_write_outputs(tmp_path):
    metas = []
    records = []
    for index, stop in enumerate((None, 50.5)):
        meta, record, log = run_route(f"RouteScenario_{index + 1}_rep0", index, stop)
        save(tmp_path, meta, record, log)
        metas.append(meta)
        records.append(record)
    metas.append(make_meta("RouteScenario_3_rep0", 2, "StaticCutIn"))
    summary = write_outputs(tmp_path, metas, records)
    assert summary.driving_score == pytest.approx(50.0)
    # A straight run at constant speed is comfortable throughout.
    assert summary.comfort == 1.0
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["_checkpoint"]["progress"] == [2, 3]
    assert json.loads((tmp_path / "merged.json").read_text())["eval num"] == 2
    text = (tmp_path / "summary.md").read_text()
    assert text == format_summary(summary)
    assert "| Driving score | 50.00 |" in text
    assert "| 2 | RouteScenario_3_rep0 | StaticCutIn | Not run |" in text


def test_format_summary_rows():
    row = RouteSummary(
        index=0,
        route_id="RouteScenario_3514_rep0",
        scenario_type="ParkingExit",
        status="Completed",
        driving_score=60.0,
        route_completion=100.0,
        penalty=0.6,
        success=False,
        efficiency=179.64,
        comfort=0.5,
        infractions=(("collisions_vehicle", 1),),
    )
    summary = SuiteSummary(
        planned=1,
        evaluated=1,
        driving_score=60.0,
        success_rate=0.0,
        abilities=(("Overtaking", None), ("Merging", 0.0)),
        ability_mean=0.0,
        efficiency=179.64,
        comfort=0.5,
        routes=(row,),
    )
    text = format_summary(summary)
    assert "| Success rate | 0.00 % |" in text
    assert "| Overtaking | n/a |" in text
    assert "| Efficiency | 179.64 % |" in text
    assert "| Comfort | 50.00 % |" in text
    assert (
        "| 0 | RouteScenario_3514_rep0 | ParkingExit | Completed | 60.00 | 100.00 | 0.600 | no | 179.64 % | "
        "50.00 % | collisions_vehicle x1 |"
    ) in text
