"""Scenario sweeps: every point of a sweep file driven as a route, then where the agent breaks.

A sweep's run directory is a suite run directory (`records/`, `metric/`, `results.json`,
`merged.json`) plus

```
<run>/sweep.json                 what was swept and who drove (resuming checks it)
<run>/sweep.parquet | sweep.csv  one row per route: axis values, status, success, DS, errors
<run>/heatmaps/<a>__<b>.png      success rate and DS over each pair of axes
<run>/summary.md                 the 50 % boundaries, per-axis and per-pair tables, Bench2Drive figures
```

Statistics count every planned route; one that has no record counts as failed with DS 0, as
Bench2Drive's driving score and success rate do. Numeric axes drawn from a distribution are binned.
"""

from __future__ import annotations

import csv
import functools
import io
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.registry import checkpoint_sha256, make_agent
from eval.executors import Executor
from eval.infractions import Infraction
from eval.results import SUMMARY_FILE, atomic_write_bytes, atomic_write_text, claim_run_dir, format_summary
from eval.runner import RouteJob, RouteOutcome, run_suite
from eval.scoring import NOT_RUN, SuiteSummary, is_success
from scenarios.sweep import Axis, SweepSpec, weather_label

logger = logging.getLogger(__name__)

PLAN_FILE = "sweep.json"
TABLE_STEM = "sweep"
HEATMAP_DIR = "heatmaps"
TABLE_FORMATS = ("parquet", "csv")
BOUNDARY = 0.5
BINS = 8  # bins of an axis drawn from a distribution
MAX_ANNOTATED_CELLS = 400
_COLLISIONS = (
    Infraction.COLLISIONS_VEHICLE.value,
    Infraction.COLLISIONS_PEDESTRIAN.value,
    Infraction.COLLISIONS_LAYOUT.value,
)


class SweepError(ValueError):
    """A sweep that cannot run into the given directory or table format; one line."""


Level = float | str


@dataclass(frozen=True)
class Cell:
    """Routes at one level (or pair of levels): how many, how many succeeded, their mean DS."""

    routes: int
    successes: int
    ds_sum: float

    @property
    def success_rate(self) -> float:
        return self.successes / self.routes if self.routes else math.nan

    @property
    def driving_score(self) -> float:
        return self.ds_sum / self.routes if self.routes else math.nan


@dataclass(frozen=True)
class Crossing:
    """Where the success rate along a numeric axis crosses 50 %: at `at` (linearly interpolated)
    between the levels `low` and `high`; `falls_below` says on which side success is below 50 %
    (`low`: success drops below 50 % as the value decreases past `at`)."""

    at: float
    low: float
    high: float
    falls_below: str

    def describe(self, axis: str) -> str:
        side = "<" if self.falls_below == "low" else ">"
        return f"{axis} {side} {self.at:.3g} (between {self.low:g} and {self.high:g})"


@dataclass(frozen=True)
class AxisStats:
    """One axis: its levels in order (bins centres for a distribution) and a Cell per level."""

    axis: Axis
    levels: tuple[Level, ...]
    cells: tuple[Cell, ...]
    row_level: tuple[int, ...]  # level index of every table row

    @property
    def name(self) -> str:
        return str(self.axis.name)

    def crossings(self) -> tuple[Crossing, ...]:
        if not self.axis.numeric:
            return ()
        return crossings([float(v) for v in self.levels], [c.success_rate for c in self.cells])


@dataclass(frozen=True)
class PairStats:
    """Two axes: cells[j][i] holds the routes at level i of `a` and level j of `b`."""

    a: AxisStats
    b: AxisStats
    cells: tuple[tuple[Cell, ...], ...]

    def crossings_along_a(self) -> tuple[tuple[Level, tuple[Crossing, ...]], ...]:
        """For each level of `b`, where success crosses 50 % along (numeric) `a`."""
        if not self.a.axis.numeric:
            return ()
        xs = [float(v) for v in self.a.levels]
        return tuple(
            (level, crossings(xs, [c.success_rate for c in row]))
            for level, row in zip(self.b.levels, self.cells, strict=True)
        )


@dataclass(frozen=True)
class SweepResult:
    """A finished sweep: the Bench2Drive summary, the table rows and the statistics."""

    summary: SuiteSummary
    rows: tuple[dict[str, Any], ...]
    axes: tuple[AxisStats, ...]
    pairs: tuple[PairStats, ...]
    table: Path
    heatmaps: tuple[Path, ...]
    text: str


# --------------------------------------------------------------------------------------------
# Statistics


def crossings(xs: Sequence[float], rates: Sequence[float]) -> tuple[Crossing, ...]:
    """Where `rates` (ordered by ascending xs) cross 50 %, interpolated linearly; levels without
    routes (NaN) are skipped."""
    points = [(x, r) for x, r in zip(xs, rates, strict=True) if not math.isnan(r)]
    out = []
    for (x0, r0), (x1, r1) in zip(points, points[1:], strict=False):
        if (r0 >= BOUNDARY) == (r1 >= BOUNDARY):
            continue
        at = x0 + (BOUNDARY - r0) / (r1 - r0) * (x1 - x0)
        out.append(Crossing(at, x0, x1, "high" if r0 >= BOUNDARY else "low"))
    return tuple(out)


def _cell(rows: Iterable[Mapping[str, Any]]) -> Cell:
    rows = list(rows)
    return Cell(
        len(rows), sum(bool(r["success"]) for r in rows), sum(r["driving_score"] or 0.0 for r in rows)
    )


def axis_stats(axis: Axis, rows: Sequence[Mapping[str, Any]]) -> AxisStats:
    """The levels of `axis` and the routes at each. A distribution's values are put in BINS
    equal-width bins over the values drawn; a numeric list or range is ordered ascending."""
    name = str(axis.name)
    values = [row[name] for row in rows]
    if axis.distribution is not None:
        low, high = float(min(values)), float(max(values))
        edges = np.linspace(low, high, BINS + 1) if high > low else np.array([low, low + 1.0])
        index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
        levels: list[Level] = [float(f"{(a + b) / 2:.4g}") for a, b in zip(edges, edges[1:], strict=False)]
        row_level = [int(i) for i in index]
    else:
        declared = [_table_value(axis, v) for v in axis.levels()]
        levels = sorted(set(declared)) if axis.numeric else list(dict.fromkeys(declared))
        position = {level: k for k, level in enumerate(levels)}
        row_level = [position[v] for v in values]
    cells = tuple(
        _cell(r for r, k in zip(rows, row_level, strict=True) if k == i) for i in range(len(levels))
    )
    return AxisStats(axis, tuple(levels), cells, tuple(row_level))


def pair_stats(a: AxisStats, b: AxisStats, rows: Sequence[Mapping[str, Any]]) -> PairStats:
    groups: dict[tuple[int, int], list[Mapping[str, Any]]] = {}
    for row, i, j in zip(rows, a.row_level, b.row_level, strict=True):
        groups.setdefault((i, j), []).append(row)
    cells = tuple(
        tuple(_cell(groups.get((i, j), ())) for i in range(len(a.levels))) for j in range(len(b.levels))
    )
    return PairStats(a, b, cells)


def _table_value(axis: Axis, value: Any) -> Level:
    if axis.target == "weather":
        return weather_label(value)
    return float(value) if axis.numeric else str(value)


# --------------------------------------------------------------------------------------------
# Table


def sweep_rows(
    spec: SweepSpec, jobs: Sequence[RouteJob], records: Iterable[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """One row per planned route, in job order: the axis values and what the route scored."""
    by_id = {r["route_id"]: r for r in records}
    points = {p.spec.route_id: p for p in spec.points}
    rows = []
    for job in jobs:
        point = points[job.spec.route_id]
        record = by_id.get(job.meta_route_id)
        row: dict[str, Any] = {
            "index": job.index,
            "route_id": job.meta_route_id,
            "point": point.spec.route_id,
            "repetition": job.repetition,
            **dict(point.values),
            "scenario_type": point.spec.type,
            "weather_id": point.spec.weather_id,
        }
        if record is None:
            row.update(
                status=NOT_RUN,
                success=False,
                driving_score=None,
                route_completion=None,
                penalty=None,
                infractions=0,
                collisions=0,
                error="",
                duration_game=None,
                duration_system=None,
            )
        else:
            infractions = record["infractions"]
            row.update(
                status=record["status"],
                success=is_success(record),
                driving_score=record["scores"]["score_composed"],
                route_completion=record["scores"]["score_route"],
                penalty=record["scores"]["score_penalty"],
                infractions=sum(
                    len(m) for k, m in infractions.items() if k != Infraction.MIN_SPEED_INFRACTIONS.value
                ),
                collisions=sum(len(infractions[k]) for k in _COLLISIONS),
                error=record["meta"].get("error", ""),
                duration_game=record["meta"]["duration_game"],
                duration_system=record["meta"]["duration_system"],
            )
        rows.append(row)
    return rows


def resolve_table_format(table_format: str | None) -> str:
    """parquet when pyarrow is installed (or asked for), else csv."""
    if table_format not in (None, *TABLE_FORMATS):
        raise SweepError(f"--table {table_format}: unknown format; allowed: {', '.join(TABLE_FORMATS)}")
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        if table_format == "parquet":
            raise SweepError("--table parquet needs pyarrow: pip install 'sparc-sim[sweep]'") from None
        return "csv"
    return table_format or "parquet"


def write_table(rows: Sequence[Mapping[str, Any]], run_dir: Path, table_format: str) -> Path:
    """The rows as `sweep.parquet` or `sweep.csv` in run_dir, written atomically."""
    path = Path(run_dir) / f"{TABLE_STEM}.{table_format}"
    columns = list(rows[0]) if rows else []
    if table_format == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({name: [row[name] for row in rows] for name in columns})
        buffer = io.BytesIO()
        pq.write_table(table, buffer)
        atomic_write_bytes(path, buffer.getvalue())
    else:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(path, text.getvalue())
    return path


# --------------------------------------------------------------------------------------------
# Heat maps and summary


def _tick(level: Level) -> str:
    return f"{level:g}" if isinstance(level, float) else level


def write_heatmap(pair: PairStats, path: Path, title: str) -> Path:
    """Success rate (top) and DS (bottom) over a pair of axes, as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    na, nb = len(pair.a.levels), len(pair.b.levels)
    width, height = max(5.0, 0.6 * na + 2.5), max(2.4, 0.45 * nb + 1.4)
    figure = Figure(figsize=(width, 2 * height + 0.4), layout="constrained")
    FigureCanvasAgg(figure)
    panels = figure.subplots(2, 1)
    for ax, label, value in (
        (panels[0], "success rate (%)", lambda c: c.success_rate * 100),
        (panels[1], "driving score", lambda c: c.driving_score),
    ):
        data = np.array([[value(c) for c in row] for row in pair.cells], dtype=float)
        image = ax.imshow(data, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=100.0, aspect="auto")
        ax.set_xticks(range(na), [_tick(v) for v in pair.a.levels], rotation=45 if na > 8 else 0)
        ax.set_yticks(range(nb), [_tick(v) for v in pair.b.levels])
        ax.set_xlabel(pair.a.name)
        ax.set_ylabel(pair.b.name)
        if na * nb <= MAX_ANNOTATED_CELLS:
            for (j, i), v in np.ndenumerate(data):
                if not math.isnan(v):
                    ax.text(i, j, f"{v:.0f}", ha="center", va="center", fontsize=7)
        figure.colorbar(image, ax=ax, label=label)
    figure.suptitle(title)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _pct(rate: float) -> str:
    return "n/a" if math.isnan(rate) else f"{rate * 100:.0f} %"


def _ds(score: float) -> str:
    return "n/a" if math.isnan(score) else f"{score:.1f}"


def _boundary_text(stats: AxisStats) -> str:
    found = stats.crossings()
    if found:
        return "success < 50 % where " + "; ".join(c.describe(stats.name) for c in found)
    rates = [c.success_rate for c in stats.cells if c.routes]
    if not rates:
        return "no routes"
    side = "at or above" if min(rates) >= BOUNDARY else "below"
    return f"success stays {side} 50 % over {_tick(stats.levels[0])}..{_tick(stats.levels[-1])}"


def format_sweep(
    spec: SweepSpec,
    agent: str,
    summary: SuiteSummary,
    axes: Sequence[AxisStats],
    pairs: Sequence[PairStats],
    table: Path,
    heatmaps: Sequence[Path],
) -> str:
    """summary.md of a sweep: the boundaries first, then per-axis and per-pair tables."""
    crashed = sum(1 for r in summary.routes if "crashed" in r.status)
    points = len(spec.points)
    how = "grid" if spec.sampling == "grid" else "random sample"
    lines = [
        f"# Sweep {spec.name}",
        "",
        f"{spec.type} driven by `{agent}`: {how} of {points} points x {spec.repetitions} repetition(s) = "
        f"{summary.planned} routes, seed {spec.seed}.",
        f"Evaluated {summary.evaluated} / {summary.planned}; success rate "
        f"{summary.success_rate * 100:.1f} %, driving score {summary.driving_score:.2f}; "
        f"{crashed} crashed (agent or simulation).",
        f"Table: `{table.name}`; heat maps: `{HEATMAP_DIR}/`; records: `records/`.",
        "",
        "## Where success drops below 50 %",
        "",
    ]
    for stats in axes:
        if stats.axis.numeric:
            lines.append(f"- {stats.name}: {_boundary_text(stats)}")
    for pair in pairs:
        for a_stats, b_stats, ordered in ((pair.a, pair.b, pair), (pair.b, pair.a, _transposed(pair))):
            if not a_stats.axis.numeric:
                continue
            lines += ["", f"### {a_stats.name} at 50 % by {b_stats.name}", ""]
            lines += [f"| {b_stats.name} | {a_stats.name} where success < 50 % |", "|---|---|"]
            for level, found in ordered.crossings_along_a():
                text = "; ".join(c.describe(a_stats.name) for c in found) or "no crossing"
                lines.append(f"| {_tick(level)} | {text} |")
    lines += ["", "## Along each axis"]
    for stats in axes:
        lines += [
            "",
            f"### {stats.name}",
            "",
            f"| {stats.name} | routes | success | DS |",
            "|---|---|---|---|",
        ]
        for level, cell in zip(stats.levels, stats.cells, strict=True):
            lines.append(
                f"| {_tick(level)} | {cell.routes} | {_pct(cell.success_rate)} | {_ds(cell.driving_score)} |"
            )
    if pairs:
        lines += ["", "## Over each pair of axes (success rate)"]
    for pair, image in zip(pairs, heatmaps, strict=True):
        lines += [
            "",
            f"### {pair.a.name} x {pair.b.name}",
            "",
            f"![{pair.a.name} x {pair.b.name}]({HEATMAP_DIR}/{image.name})",
            "",
        ]
        lines.append(
            f"| {pair.b.name} \\ {pair.a.name} | " + " | ".join(_tick(v) for v in pair.a.levels) + " |"
        )
        lines.append("|---" * (len(pair.a.levels) + 1) + "|")
        for level, row in zip(pair.b.levels, pair.cells, strict=True):
            lines.append(f"| {_tick(level)} | " + " | ".join(_pct(c.success_rate) for c in row) + " |")
    return "\n".join(lines) + "\n"


def _transposed(pair: PairStats) -> PairStats:
    cells = tuple(zip(*pair.cells, strict=True))
    return PairStats(pair.b, pair.a, cells)


# --------------------------------------------------------------------------------------------
# Running


def sweep_jobs(
    spec: SweepSpec, run_dir: Path, agent_factory: Callable[[], Any], record_dir: Path | None = None
) -> list[RouteJob]:
    """A job per point and repetition, point-major, each with the sweep's seed and wall budget;
    record_dir: where each route's rerun recording goes (None: no recordings)."""
    jobs = []
    for point in spec.points:
        for repetition in range(spec.repetitions):
            jobs.append(
                RouteJob(
                    index=len(jobs),
                    spec=point.spec,
                    suite_seed=spec.seed,
                    repetition=repetition,
                    run_dir=Path(run_dir),
                    agent_factory=agent_factory,
                    wall_budget=spec.wall_budget,
                    record_dir=record_dir,
                )
            )
    return jobs


def sweep_plan(spec: SweepSpec, agent: str, checkpoint: str | None) -> dict[str, Any]:
    """What decides a sweep's records: everything but the wall budget, with the agent that drives and
    the checkpoint's content."""
    plan = spec.model_dump(mode="json", exclude={"wall_budget"})
    plan.update(agent=agent, checkpoint=checkpoint, checkpoint_sha256=checkpoint_sha256(agent, checkpoint))
    return plan


def run_sweep(
    spec: SweepSpec,
    run_dir: Path,
    executor: Executor,
    agent: str | None = None,
    checkpoint: str | None = None,
    progress: Callable[[Iterable[RouteOutcome], int], Iterable[RouteOutcome]] | None = None,
    table_format: str | None = None,
    record_dir: Path | None = None,
) -> SweepResult:
    """Drive every point of the sweep not yet in run_dir (resuming what is there), then write the
    table, the heat maps and summary.md. agent / checkpoint override the sweep file's; record_dir:
    where to write a rerun recording per route (`eval.recording`)."""
    run_dir = Path(run_dir)
    agent = agent or spec.agent
    checkpoint = checkpoint if checkpoint is not None else spec.checkpoint
    table_format = resolve_table_format(table_format)
    run_dir.mkdir(parents=True, exist_ok=True)
    claim_run_dir(run_dir, PLAN_FILE, sweep_plan(spec, agent, checkpoint))
    jobs = sweep_jobs(spec, run_dir, functools.partial(make_agent, agent, checkpoint), record_dir)
    run = run_suite(jobs, run_dir, executor, progress)
    rows = sweep_rows(spec, jobs, run.records)
    axes = tuple(axis_stats(axis, rows) for axis in spec.axes)
    pairs = tuple(pair_stats(a, b, rows) for k, a in enumerate(axes) for b in axes[k + 1 :])
    table = write_table(rows, run_dir, table_format)
    heatmaps = tuple(
        write_heatmap(
            pair,
            run_dir / HEATMAP_DIR / f"{pair.a.name}__{pair.b.name}.png",
            f"{spec.name} ({agent}): {pair.a.name} x {pair.b.name}",
        )
        for pair in pairs
    )
    text = format_sweep(spec, agent, run.summary, axes, pairs, table, heatmaps)
    atomic_write_text(run_dir / SUMMARY_FILE, text + "\n" + format_summary(run.summary, per_route=False))
    return SweepResult(run.summary, tuple(rows), axes, pairs, table, heatmaps, text)
