"""`sparc-sim report`: a self-contained HTML page comparing run directories side by side.

The summary table, ability bars, DS per route, DS per weather, and for each route a bird's-eye plot
of the driven path (metric/<save_name>/metric_info.json, CARLA frame, drawn in our world frame with
y = -CARLA y) with infraction markers. Plots are matplotlib PNGs inlined
as base64, so the page needs no other file.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after choosing the headless backend
import numpy as np  # noqa: E402

from eval.infractions import INFRACTION_KEYS, RouteMeta  # noqa: E402
from eval.paired import TooFewRoutes, paired_difference  # noqa: E402
from eval.results import RECORDS_DIR, atomic_write_text, load_metric_info, validate_record  # noqa: E402
from eval.scoring import SuiteSummary, summarize  # noqa: E402

logger = logging.getLogger(__name__)

LOCATION = re.compile(r"x=(-?[\d.]+), y=(-?[\d.]+)")
MARKERS = {"collisions": ("x", "red"), "red_light": ("s", "orange"), "stop": ("D", "purple")}


class ReportError(ValueError):
    """A run directory that cannot be reported on."""


@dataclass(frozen=True)
class Run:
    """One run directory: its records, ego logs and summary."""

    name: str
    path: Path
    records: tuple[dict[str, Any], ...]
    paths: dict[str, np.ndarray]
    summary: SuiteSummary


def _meta(record: Mapping[str, Any]) -> RouteMeta:
    """The route's meta as the run had it. Records written before the runner stored the scenario type
    and the first junction's completion in their `meta` fall back to the type in the scenario name and
    to no junction (their Traffic_Signs junction half then counts as failed, with a warning)."""
    extra = record.get("meta") if isinstance(record.get("meta"), Mapping) else {}
    return RouteMeta(
        index=int(record["index"]),
        route_id=record["route_id"],
        scenario_name=record["scenario_name"],
        scenario_type=str(extra.get("scenario_type") or str(record["scenario_name"]).rsplit("_", 1)[0]),
        town_name=record.get("town_name", ""),
        weather_id=record.get("weather_id", ""),
        save_name=record["save_name"],
        junction_completion=extra.get("junction_completion"),
    )


def read_record(path: Path) -> dict[str, Any]:
    """A finished route record from its file; ReportError naming the file and what is wrong otherwise."""
    try:
        record = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise ReportError(f"{path}: not a readable route record ({error})") from None
    try:
        if not isinstance(record, dict):
            raise ValueError("not a JSON object")
        validate_record(record, _meta(record))
    except KeyError as error:
        raise ReportError(f"{path}: not a route record (no field {error})") from None
    except (ValueError, TypeError) as error:
        raise ReportError(f"{path}: not a finished route record ({error})") from None
    return record


def read_records(run_dir: Path) -> list[dict[str, Any]]:
    """Every record under run_dir/records, by route index; ReportError where there is none or one is bad."""
    files = sorted((Path(run_dir) / RECORDS_DIR).glob("*.json"))
    if not files:
        raise ReportError(f"{run_dir}: no records in {Path(run_dir) / RECORDS_DIR}")
    return sorted((read_record(f) for f in files), key=lambda r: r["index"])


def load_run(path: Path, route_ids: Collection[str] | None = None) -> Run:
    """The records and ego logs of a run directory (only those of `route_ids` when given); the summary
    covers the routes with records."""
    path = Path(path)
    records = tuple(read_records(path))
    if route_ids is not None:
        records = tuple(r for r in records if r["route_id"] in route_ids)
    metas = [_meta(r) for r in records]
    infos: dict[str, Any] = {}
    paths: dict[str, np.ndarray] = {}
    for meta in metas:
        try:
            info = load_metric_info(path, meta.save_name)
        except (OSError, ValueError) as error:
            logger.warning("route %s has no usable metric log: %s", meta.route_id, error)
            continue
        infos[meta.route_id] = info
        paths[meta.route_id] = driven_path(info)
    return Run(path.name or str(path), path, records, paths, summarize(metas, records, infos))


def driven_path(metric_info: Mapping[str, Mapping[str, Sequence[float]]]) -> np.ndarray:
    """(T, 2) ego box centres in our world frame (CARLA x, -CARLA y), in tick order."""
    ticks = sorted(metric_info, key=int)
    return np.array([[metric_info[t]["location"][0], -metric_info[t]["location"][1]] for t in ticks]).reshape(
        -1, 2
    )


def infraction_points(record: Mapping[str, Any]) -> list[tuple[str, float, float]]:
    """(key, x, y) in our world frame of every infraction message that gives a location."""
    points = []
    for key in INFRACTION_KEYS:
        for message in record["infractions"].get(key, []):
            match = LOCATION.search(message)
            if match:
                points.append((key, float(match.group(1)), -float(match.group(2))))
    return points


def _png(fig: plt.Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _img(data: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _grouped_bars(title: str, labels: Sequence[str], runs: Sequence[Run], values: list[list[float]]) -> str:
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(labels) * len(runs) + 2), 3.2))
    width = 0.8 / len(runs)
    x = np.arange(len(labels))
    for i, (run, row) in enumerate(zip(runs, values, strict=True)):
        ax.bar(x + i * width - 0.4 + width / 2, row, width, label=run.name)
    ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    ax.set_title(title)
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    return _img(_png(fig), title)


def _ability_bars(runs: Sequence[Run]) -> str:
    labels = [name for name, _ in runs[0].summary.abilities]
    values = [[100 * (dict(r.summary.abilities).get(n) or 0.0) for n in labels] for r in runs]
    return _grouped_bars("Ability (%)", labels, runs, values)


def _route_ds_bars(runs: Sequence[Run]) -> str:
    labels = sorted({rec["route_id"] for run in runs for rec in run.records})
    values = [
        [_by_route(run).get(label, {}).get("scores", {}).get("score_composed", 0.0) for label in labels]
        for run in runs
    ]
    short = [label.removeprefix("RouteScenario_") for label in labels]
    return _grouped_bars("Driving score per route", short, runs, values)


def _weather_bars(runs: Sequence[Run]) -> str:
    labels = sorted({rec.get("weather_id", "") for run in runs for rec in run.records})
    values = []
    for run in runs:
        row = []
        for weather in labels:
            scores = [
                r["scores"]["score_composed"] for r in run.records if r.get("weather_id", "") == weather
            ]
            row.append(float(np.mean(scores)) if scores else 0.0)
        values.append(row)
    return _grouped_bars("Mean driving score per weather", [w or "(none)" for w in labels], runs, values)


def _by_route(run: Run) -> dict[str, dict[str, Any]]:
    return {rec["route_id"]: rec for rec in run.records}


def _route_scores(run: Run) -> dict[str, float]:
    return {route_id: rec["scores"]["score_composed"] for route_id, rec in _by_route(run).items()}


def _route_plot(route_id: str, runs: Sequence[Run]) -> str:
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    for run in runs:
        path = run.paths.get(route_id)
        record = _by_route(run).get(route_id)
        if path is None or record is None or not len(path):
            continue
        score = record["scores"]["score_composed"]
        (line,) = ax.plot(
            path[:, 0], path[:, 1], lw=1.5, label=f"{run.name}: {record['status']}, DS {score:.1f}"
        )
        ax.plot(path[0, 0], path[0, 1], "o", color=line.get_color(), ms=4)
        for key, x, y in infraction_points(record):
            marker, colour = next(
                ((m, c) for k, (m, c) in MARKERS.items() if key.startswith(k)), ("*", "black")
            )
            ax.plot(x, y, marker, color=colour, ms=8, mew=2)
            ax.annotate(key, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(route_id.removeprefix("RouteScenario_"), fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="best")
    return _img(_png(fig), f"bird's-eye {route_id}")


def _fmt(value: float | None, scale: float = 1.0) -> str:
    return "n/a" if value is None else f"{value * scale:.2f}"


def _summary_table(runs: Sequence[Run]) -> str:
    rows = [("Driving score", [_fmt(r.summary.driving_score) for r in runs])]
    rows.append(("Success rate (%)", [_fmt(r.summary.success_rate, 100) for r in runs]))
    for name, _ in runs[0].summary.abilities:
        rows.append((f"{name} (%)", [_fmt(dict(r.summary.abilities).get(name), 100) for r in runs]))
    rows.append(("Ability mean (%)", [_fmt(r.summary.ability_mean, 100) for r in runs]))
    rows.append(("Efficiency (%)", [_fmt(r.summary.efficiency) for r in runs]))
    rows.append(("Comfort (%)", [_fmt(r.summary.comfort, 100) for r in runs]))
    rows.append(("Routes", [str(r.summary.evaluated) for r in runs]))
    head = "".join(f"<th>{html.escape(r.name)}</th>" for r in runs)
    body = "".join(
        f"<tr><td>{html.escape(name)}</td>" + "".join(f"<td>{v}</td>" for v in values) + "</tr>"
        for name, values in rows
    )
    return f"<table><tr><th>metric</th>{head}</tr>{body}</table>"


def _paired_table(runs: Sequence[Run]) -> str:
    """Every later run against the first, driving score paired by route (`eval.paired`)."""
    first = _route_scores(runs[0])
    rows = []
    for run in runs[1:]:
        try:
            d = paired_difference(_route_scores(run), first)
        except TooFewRoutes:
            continue
        cells = [run.name, str(d.routes), f"{d.mean:+.2f}", f"[{d.low:.2f}, {d.high:.2f}]"]
        cells += [str(d.first_higher), str(d.second_higher)]
        rows.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    if not rows:
        return "<p>No later run shares two routes with the first.</p>"
    base = html.escape(runs[0].name)
    head = (
        f"<tr><th>run</th><th>routes</th><th>DS - {base}</th><th>95 % interval</th>"
        f"<th>run higher</th><th>{base} higher</th></tr>"
    )
    return f"<table>{head}{''.join(rows)}</table>"


STYLE = (
    "body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse}"
    "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child{text-align:left}"
    ".routes{display:flex;flex-wrap:wrap;gap:1em}img{max-width:100%}"
)


def render_report(runs: Sequence[Run]) -> str:
    """The HTML page for `runs` (at least one)."""
    if not runs:
        raise ReportError("no runs to report on")
    names = ", ".join(html.escape(r.name) for r in runs)
    route_ids = sorted({rec["route_id"] for run in runs for rec in run.records})
    parts = [
        "<!DOCTYPE html>",
        f'<html lang="en"><head><meta charset="utf-8"><title>sparc-sim report: {names}</title>',
        f"<style>{STYLE}</style></head><body>",
        f"<h1>sparc-sim report</h1><p>Runs: {names}</p>",
        "<h2>Summary</h2>",
        _summary_table(runs),
        f"<h2>Against {html.escape(runs[0].name)}, paired by route</h2>",
        "<p>Mean difference of the driving scores on the routes both runs drove, with a 95 % Student-t"
        " interval over those routes.</p>",
        _paired_table(runs),
        "<h2>Abilities</h2>",
        _ability_bars(runs),
        "<h2>Driving score per route</h2>",
        _route_ds_bars(runs),
        "<h2>Driving score per weather</h2>",
        _weather_bars(runs),
        "<h2>Routes</h2>",
        '<div class="routes">',
        *(f"<div>{_route_plot(route_id, runs)}</div>" for route_id in route_ids),
        "</div></body></html>",
    ]
    return "\n".join(parts) + "\n"


def write_report(run_dirs: Sequence[Path], out: Path) -> Path:
    """Load each run directory and write the report to `out`."""
    runs = [load_run(Path(d)) for d in run_dirs]
    out = Path(out)
    atomic_write_text(out, render_report(runs))
    return out
