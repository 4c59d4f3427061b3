"""The files of a run directory.

```
<run>/records/<route_id>.json          one RouteRecord per finished route (written atomically)
<run>/metric/<save_name>/metric_info.json   the route's ego log, Bench2Drive's format
<run>/results.json                     the leaderboard checkpoint (statistics_manager.py's Results)
<run>/merged.json                      Bench2Drive's merged file (tools/merge_route_json.py)
<run>/summary.md                       the tables `format_summary` prints
```

Every file is written through a temporary file in the same folder and `os.replace`, so a reader
never sees half a file. A route's log is written before its record: a record on disk means the
route finished, and resuming trusts only records that parse, match the planned route and have
their log.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, TextIO

from eval.infractions import (
    INFRACTION_KEYS,
    STATUS_COMPLETED,
    STATUS_FAILED,
    STATUS_PERFECT,
    RouteMeta,
    record_skeleton,
)
from eval.scoring import (
    GLOBAL_LABELS,
    SuiteSummary,
    global_record,
    global_values,
    is_success,
    summarize,
)

logger = logging.getLogger(__name__)

RECORDS_DIR = "records"
METRIC_DIR = "metric"
METRIC_FILE = "metric_info.json"
RESULTS_FILE = "results.json"
MERGED_FILE = "merged.json"
SUMMARY_FILE = "summary.md"
DRIVE_FILE = "drive.json"
JSON_INDENT = 4

# statistics_manager.py: entry statuses and whether each is eligible.
ELIGIBLE: MappingProxyType[str, bool] = MappingProxyType(
    {"Started": False, "Finished": True, "Rejected": False, "Crashed": False, "Invalid": False}
)


# --------------------------------------------------------------------------------------------
# Atomic writes


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename; nothing is left on failure."""
    _atomic_write(path, lambda handle: handle.write(text))


def atomic_write_json(path: Path, data: Any) -> None:
    """`atomic_write_text` for JSON (indent 4, as the leaderboard writes it)."""

    def write(handle: TextIO) -> None:
        json.dump(data, handle, indent=JSON_INDENT, allow_nan=False)
        handle.write("\n")

    _atomic_write(path, write)


class RunDirError(ValueError):
    """A run directory that holds another run's records; one line naming the directory and what differs."""


def claim_run_dir(run_dir: Path, plan_file: str, plan: Mapping[str, Any]) -> None:
    """Write `plan` (what decides the run's records, such as the agent, its checkpoint and the seed) to
    run_dir/plan_file, or check that the plan already there is this one, so resuming never mixes the
    records of two runs."""
    path = Path(run_dir) / plan_file
    if path.exists():
        try:
            existing = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise RunDirError(
                f"--out {run_dir}: {plan_file} is unreadable ({error}); use a new directory"
            ) from None
        if not isinstance(existing, dict):
            raise RunDirError(f"--out {run_dir}: {plan_file} is not a JSON object; use a new directory")
        differ = sorted(k for k in set(existing) | set(plan) if existing.get(k) != plan.get(k))
        if differ:
            raise RunDirError(
                f"--out {run_dir}: holds another run (its {plan_file} differs in {', '.join(differ)}); "
                "use a new directory"
            )
        return
    atomic_write_json(path, dict(plan))


# The process's umask, read once at import: os.umask can be read only by setting it.
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary file beside `path` that the block writes and that replaces `path` only when the block
    succeeds; nothing is left on failure. Its name ends in `.tmp`, so that globs such as `*.json` never
    take the leftover of a killed process for a finished file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        # mkstemp makes the file owner-only; a finished file gets the mode any other file here would.
        os.chmod(tmp, 0o666 & ~_UMASK)
        fd = os.open(tmp, os.O_RDWR)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _atomic_write(path: Path, write: Callable[[TextIO], object]) -> None:
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as handle:
        write(handle)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """`atomic_write_text` for bytes."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


# --------------------------------------------------------------------------------------------
# Records and logs


def record_path(run_dir: Path, route_id: str) -> Path:
    return Path(run_dir) / RECORDS_DIR / f"{route_id}.json"


def metric_path(run_dir: Path, save_name: str) -> Path:
    return Path(run_dir) / METRIC_DIR / save_name / METRIC_FILE


def write_metric_info(run_dir: Path, save_name: str, metric_info: Mapping[str, Any]) -> Path:
    path = metric_path(run_dir, save_name)
    atomic_write_json(path, metric_info)
    return path


def write_record(run_dir: Path, record: Mapping[str, Any]) -> Path:
    """Write a finished route's record; write its metric log first (`write_metric_info`)."""
    path = record_path(run_dir, record["route_id"])
    atomic_write_json(path, record)
    return path


def load_metric_info(run_dir: Path, save_name: str) -> dict[str, Any]:
    path = metric_path(run_dir, save_name)
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise ValueError(f"{path} does not hold a JSON object")
    return data


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def validate_record(record: Any, meta: RouteMeta) -> None:
    """Raise ValueError naming what is wrong unless `record` is a finished RouteRecord of `meta`."""
    if not isinstance(record, dict):
        raise ValueError("not a JSON object")
    expected = set(record_skeleton(meta))
    if set(record) != expected:
        raise ValueError(f"fields {sorted(set(record) ^ expected)} differ from a RouteRecord's")
    for field in ("route_id", "scenario_name", "save_name", "town_name", "weather_id"):
        if record[field] != getattr(meta, field):
            raise ValueError(f"{field} is {record[field]!r}, the suite plans {getattr(meta, field)!r}")
    status = record["status"]
    if not isinstance(status, str) or not status.startswith(
        (STATUS_PERFECT, STATUS_COMPLETED, STATUS_FAILED)
    ):
        raise ValueError(f"status {status!r} is not a finished route's")
    infractions = record["infractions"]
    if not isinstance(infractions, dict) or set(infractions) != set(INFRACTION_KEYS):
        raise ValueError("infractions do not have Bench2Drive's keys")
    for key, messages in infractions.items():
        if not isinstance(messages, list) or not all(isinstance(m, str) for m in messages):
            raise ValueError(f"infractions.{key} is not a list of messages")
    if record["num_infractions"] != sum(len(m) for m in infractions.values()):
        raise ValueError("num_infractions does not match the infraction lists")
    # `meta` may carry more than Bench2Drive's three fields (the runner adds a crash's error).
    for group, exact in (("scores", True), ("meta", False)):
        values = record[group]
        wanted = set(record_skeleton(meta)[group])
        if (
            not isinstance(values, dict)
            or (set(values) != wanted if exact else not wanted <= set(values))
            or not all(_is_number(values[key]) for key in wanted)
        ):
            raise ValueError(f"{group} must hold the numbers {sorted(wanted)}")
    junction = record["meta"].get("junction_completion")
    if junction is not None and not _is_number(junction):
        raise ValueError(f"meta.junction_completion is {junction!r}, not a number")
    # Records written before the digest existed have none and are taken as they are.
    driven = record["meta"].get("spec_sha256")
    if meta.spec_sha256 is not None and driven is not None and driven != meta.spec_sha256:
        raise ValueError("the route's scenario spec has changed since this record was driven")


@dataclass(frozen=True)
class LoadedRecords:
    """Records a run directory already holds: `records` valid ones by suite order, `invalid` the
    (path, reason) of those that must be run again."""

    records: tuple[dict[str, Any], ...]
    invalid: tuple[tuple[Path, str], ...]

    @property
    def done(self) -> frozenset[str]:
        return frozenset(r["route_id"] for r in self.records)


def load_records(run_dir: Path, metas: Sequence[RouteMeta]) -> LoadedRecords:
    """The finished records of the planned routes, for resuming. A record that does not parse, does
    not match its planned route or lacks its metric log is reported (logged with its path) and left
    out, so the route runs again."""
    records = []
    invalid = []
    for meta in sorted(metas, key=lambda m: m.index):
        path = record_path(run_dir, meta.route_id)
        if not path.exists():
            continue
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            validate_record(record, meta)
            load_metric_info(run_dir, meta.save_name)
        except (OSError, ValueError) as error:
            reason = f"{type(error).__name__}: {error}"
            logger.warning("record %s is not usable and its route runs again: %s", path, reason)
            invalid.append((path, reason))
            continue
        record["index"] = meta.index
        records.append(record)
    return LoadedRecords(tuple(records), tuple(invalid))


# --------------------------------------------------------------------------------------------
# Suite files


def _ordered(records: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return sorted(records, key=lambda r: r["index"])


def entry_status(records: Sequence[Mapping[str, Any]], planned: int) -> str:
    """The leaderboard's entry status: Crashed / Rejected after such a route, else Finished once every
    planned route has a record, Started before."""
    status = "Finished" if len(records) == planned else "Started"
    for record in records:
        if "Simulation crashed" in record["status"]:
            status = "Crashed"
        elif "Agent's sensors were invalid" in record["status"]:
            status = "Rejected"
    return status


def results_document(
    records: Sequence[Mapping[str, Any]], planned: int, sensors: Sequence[str] = ()
) -> dict[str, Any]:
    """results.json: the leaderboard checkpoint with global statistics over the planned routes.
    sensors: the sensor icons of the rig (`carla_camera`, `carla_radar`, ...)."""
    ordered = _ordered(records)
    glob = global_record(ordered, planned)
    status = entry_status(ordered, planned)
    return {
        "_checkpoint": {"global_record": glob, "progress": [len(ordered), planned], "records": ordered},
        "entry_status": status,
        "eligible": ELIGIBLE[status],
        "sensors": list(sensors),
        "values": global_values(glob),
        "labels": list(GLOBAL_LABELS),
    }


def merged_document(records: Sequence[Mapping[str, Any]], planned: int) -> dict[str, Any]:
    """merged.json: records without `index`, by route_id descending as merge_route_json.py sorts them;
    driving score and success rate (0..1) over the planned route count."""
    merged = sorted(
        ({k: v for k, v in record.items() if k != "index"} for record in records),
        key=lambda r: r["route_id"],
        reverse=True,
    )
    return {
        "_checkpoint": {"records": merged},
        "driving score": sum(r["scores"]["score_composed"] for r in merged) / planned,
        "success rate": sum(1 for r in merged if is_success(r)) / planned,
        "eval num": len(merged),
    }


def _fmt(value: float | None, scale: float = 1.0, suffix: str = "") -> str:
    return "n/a" if value is None else f"{value * scale:.2f}{suffix}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def format_summary(summary: SuiteSummary, per_route: bool = True) -> str:
    """Markdown tables: the suite's Bench2Drive figures, then (per_route) one row per planned route."""
    lines = [
        "# Bench2Drive summary",
        "",
        "| metric | value |",
        "|---|---|",
        f"| Driving score | {_fmt(summary.driving_score)} |",
        f"| Success rate | {_fmt(summary.success_rate, 100, ' %')} |",
    ]
    lines += [f"| {name} | {_fmt(value, 100, ' %')} |" for name, value in summary.abilities]
    lines += [
        f"| Ability mean | {_fmt(summary.ability_mean, 100, ' %')} |",
        f"| Efficiency | {_fmt(summary.efficiency, 1, ' %')} |",
        f"| Comfort | {_fmt(summary.comfort, 100, ' %')} |",
        f"| Routes evaluated | {summary.evaluated} / {summary.planned} |",
    ]
    if not per_route:
        return "\n".join(lines) + "\n"
    lines += [
        "",
        _row(
            (
                "#",
                "route",
                "scenario",
                "status",
                "DS",
                "RC",
                "penalty",
                "success",
                "efficiency",
                "comfort",
                "infractions",
            )
        ),
        _row(("---",) * 11),
    ]
    for row in summary.routes:
        lines.append(
            _row(
                (
                    str(row.index),
                    row.route_id,
                    row.scenario_type,
                    row.status,
                    _fmt(row.driving_score),
                    _fmt(row.route_completion),
                    "n/a" if row.penalty is None else f"{row.penalty:.3f}",
                    "yes" if row.success else "no",
                    _fmt(row.efficiency, 1, " %"),
                    _fmt(row.comfort, 100, " %"),
                    ", ".join(f"{key} x{count}" for key, count in row.infractions) or "-",
                )
            )
        )
    return "\n".join(lines) + "\n"


def write_outputs(
    run_dir: Path,
    metas: Sequence[RouteMeta],
    records: Sequence[Mapping[str, Any]],
    sensors: Sequence[str] = (),
) -> SuiteSummary:
    """Write results.json, merged.json and summary.md for the records so far; return the summary."""
    run_dir = Path(run_dir)
    planned = len(metas)
    ran = {r["route_id"] for r in records}
    metric_infos = {}
    for meta in metas:
        if meta.route_id not in ran:
            continue
        try:
            metric_infos[meta.route_id] = load_metric_info(run_dir, meta.save_name)
        except (OSError, ValueError) as error:
            logger.warning("route %s has no usable metric log, so no comfort: %s", meta.route_id, error)
    summary = summarize(metas, records, metric_infos)
    atomic_write_json(run_dir / RESULTS_FILE, results_document(records, planned, sensors))
    atomic_write_json(run_dir / MERGED_FILE, merged_document(records, planned))
    atomic_write_text(run_dir / SUMMARY_FILE, format_summary(summary))
    return summary
