"""Sweep statistics on hand-made table rows: levels, bins, pairs and the 50 % boundary."""

import math

from eval.sweep import axis_stats, crossings, pair_stats
from scenarios.sweep import Axis


def rows_of(cells: list[tuple[float, str, bool]]) -> list[dict]:
    return [
        {"gap": g, "weather": w, "success": s, "driving_score": 100.0 if s else 40.0} for g, w, s in cells
    ]


def test_crossings_interpolate_where_success_passes_50_percent():
    down = crossings([0.0, 1.0, 2.0, 4.0], [0.0, 0.25, 1.0, 1.0])
    assert len(down) == 1 and down[0].falls_below == "low"
    assert math.isclose(down[0].at, 1.0 + 0.25 / 0.75) and (down[0].low, down[0].high) == (1.0, 2.0)
    up = crossings([0.0, 10.0], [1.0, 0.0])
    assert (
        up[0].falls_below == "high" and up[0].at == 5.0 and up[0].describe("x") == "x > 5 (between 0 and 10)"
    )
    assert crossings([0.0, 1.0, 2.0], [0.0, math.nan, 1.0])[0].at == 1.0
    assert crossings([0.0, 1.0], [0.6, 1.0]) == ()


def test_axis_and_pair_stats_follow_the_declared_levels():
    rows = rows_of(
        [(3.0, "clear", False), (3.0, "rain70", False), (1.0, "clear", False), (9.0, "rain70", True)]
    )
    gap = axis_stats(Axis(target="params.trigger_distance", name="gap", values=[9, 3, 1]), rows)
    assert gap.levels == (1.0, 3.0, 9.0) and [c.routes for c in gap.cells] == [1, 2, 1]
    assert [c.success_rate for c in gap.cells] == [0.0, 0.0, 1.0] and gap.cells[1].driving_score == 40.0
    assert [c.describe("gap") for c in gap.crossings()] == ["gap < 6 (between 3 and 9)"]
    weather = axis_stats(Axis(target="weather", values=["clear", {"kind": "rain", "intensity": 0.7}]), rows)
    assert weather.levels == ("clear", "rain70") and weather.crossings() == ()
    pair = pair_stats(gap, weather, rows)
    assert [[c.routes for c in row] for row in pair.cells] == [[1, 1, 0], [0, 1, 1]]
    assert math.isnan(pair.cells[0][2].success_rate)
    by_weather = dict(pair.crossings_along_a())
    assert by_weather["clear"] == () and by_weather["rain70"][0].at == 6.0


def test_a_distribution_axis_is_binned():
    rows = rows_of([(float(g), "clear", g > 50) for g in range(10, 100)])
    axis = Axis(target="params.oncoming_gap", distribution={"kind": "uniform", "low": 10, "high": 100})
    stats = axis_stats(axis.model_copy(update={"name": "gap"}), rows)
    assert len(stats.levels) == 8 and sum(c.routes for c in stats.cells) == 90
    assert stats.levels[0] == 15.56 and 40 < stats.crossings()[0].at < 60
