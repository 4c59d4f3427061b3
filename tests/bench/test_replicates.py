"""bench/replicates.py: C+R - C by weather over replicates, on hand-built replicate rows; `--name`."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.replicates import main, markdown, weather_differences  # noqa: E402


def _replicate(radar: dict[str, float | None], camera: dict[str, float | None]) -> dict:
    groups = ("clear", "rain", "fog", "night", "adverse")
    return {
        "radar_checkpoint": "r",
        "camera_checkpoint": "c",
        "radar_DS": 50.0,
        "camera_DS": 50.0,
        "radar_SR": 0.0,
        "camera_SR": 0.0,
        "paired_by_route": {"mean": 0.0, "low": 0.0, "high": 0.0},
        "radar_DS_by_weather": {g: radar.get(g) for g in groups},
        "camera_DS_by_weather": {g: camera.get(g) for g in groups},
    }


REPLICATES = [
    _replicate({"clear": 62.0, "fog": 40.0, "night": 10.0}, {"clear": 60.0, "fog": 50.0, "night": 5.0}),
    _replicate({"clear": 54.0, "fog": 70.0}, {"clear": 50.0, "fog": 40.0}),
    _replicate({"clear": 46.0}, {"clear": 40.0, "fog": 30.0}),
]


def test_weather_differences_over_the_replicates_that_have_the_weather():
    result = weather_differences(REPLICATES)
    # clear: +2, +4, +6 -> mean 4, sd 2, t(0.975, 2 dof) = 4.302653 -> half width 4.302653 * 2 / sqrt(3)
    half = 4.302653 * 2 / math.sqrt(3)
    assert result["clear"]["mean"] == pytest.approx(4.0)
    assert (result["clear"]["low"], result["clear"]["high"]) == pytest.approx((4 - half, 4 + half), abs=1e-5)
    assert result["clear"]["routes"] == 3
    # fog: replicate 3 has no C+R fog score, so -10 and +30 -> mean 10, sd 28.28, t(0.975, 1) = 12.7062
    half = 12.7062 * math.sqrt(800) / math.sqrt(2)
    assert result["fog"]["mean"] == pytest.approx(10.0)
    assert (result["fog"]["low"], result["fog"]["high"]) == pytest.approx((10 - half, 10 + half), rel=1e-5)
    # night in one replicate only, rain and adverse in none: no interval
    assert result["night"] is None and result["rain"] is None and result["adverse"] is None


def test_markdown_lists_each_replicates_weather_difference():
    overall = {
        "radar_mean": 50.0,
        "camera_mean": 50.0,
        "radar_sd": 0.0,
        "camera_sd": 0.0,
        "paired_by_replicate": {"mean": 0.0, "low": 0.0, "high": 0.0},
        "by_weather": weather_differences(REPLICATES),
    }
    lines = markdown("dev10", REPLICATES, overall, "cmd", "2026-12-21").splitlines()
    assert "| fog | -10.00 | +30.00 | - | +10.00 [-244.12, 264.12] |" in lines
    assert "| night | +5.00 | - | - | - |" in lines


def test_a_summary_name_with_a_path_in_it_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--suite", "dev10", "--out", str(tmp_path), "--pair", "a", "b", "--name", "../elsewhere"])
    assert exit_info.value.code == 2
    assert "--name '../elsewhere'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
