"""Several trainings of SpaRC-AD (C+R) and camera-only (C) on one suite: each replicate's driving scores,
their mean and spread, and radar's effect with an interval that holds the training noise.

A replicate is a C+R checkpoint and a C checkpoint trained the same way (same data, steps and seed).
Per replicate the script gives both driving scores and C+R - C paired by route (`eval.paired`: the
noise of the suite's choice of routes). Over the replicates it gives each model's mean and standard
deviation and C+R - C with a Student-t interval over the replicates' differences, which is what the
issue's "at least 10 DS above camera-only" can be judged on: one training per model cannot tell a
radar effect from the difference between two trainings of the same recipe (docs/training.md).

The same is given by weather (clear, rain, fog, night and adverse, the three together): each
replicate's C+R - C over the routes of that weather, and its mean with a t-interval over the
replicates, for the issue's "radar gain larger in fog and at night than in clear weather".

Each checkpoint is driven into OUT/<suite>/<agent>_<hash>, the directories `bench/results.py` uses, so
the two scripts share runs and a rerun resumes. `--seed S` drives the suite's routes with other traffic
and sensor noise (the runner's per-route seeds derive from it), into OUT/<suite>-seed<S>/. Writes
OUT/replicates_<suite>[-seed<S>].md and .json, or OUT/replicates_<NAME>.md and .json with `--name NAME`
(so that another set of pairs on the same suite does not overwrite the summary).

    python bench/replicates.py --suite dev10 --out RESULTS --pair CR.safetensors C.safetensors
        [--pair CR2.safetensors C2.safetensors ...] [--seed S] [--workers 2] [--name NAME]
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.results import (  # noqa: E402
    AGENTS,
    WEATHER_GROUPS,
    closed_loop_row,
    drive,
    file_hash,
    route_weathers,
    run_dir,
)
from eval.cli import resolve_suite  # noqa: E402
from eval.paired import PairedDifference, TooFewRoutes, paired_difference  # noqa: E402
from eval.results import atomic_write_text  # noqa: E402

RADAR, CAMERA = (next(a for a in AGENTS if a.agent == name) for name in ("sparcad", "camera-only"))
WEATHER_SPLIT = (*WEATHER_GROUPS, "adverse")


def _by_replicate(scores: list[float]) -> dict[str, float]:
    return {str(i): s for i, s in enumerate(scores)}


def _paired(first: dict[str, float], second: dict[str, float], suite: str) -> PairedDifference:
    try:
        return paired_difference(first, second)
    except TooFewRoutes as exc:
        raise SystemExit(f"--suite {suite}: {exc}") from exc


def _interval(d: dict) -> str:
    return f"{d['mean']:+.2f} [{d['low']:.2f}, {d['high']:.2f}]"


def weather_scores(row: dict) -> dict[str, float | None]:
    """A `closed_loop_row`'s driving score by weather group, adverse included (None: no such route)."""
    return {**row["DS_by_weather"], "adverse": row["DS_adverse"]}


def weather_differences(replicates: list[dict]) -> dict[str, dict | None]:
    """Per weather group, C+R - C over the replicates that drove routes of that weather, with a
    t-interval; None where fewer than two did. A replicate's difference is that of its two mean scores
    on the group's routes (both models drive the same routes). In each result `routes`, `first_higher`
    and `second_higher` count replicates."""
    result: dict[str, dict | None] = {}
    for group in WEATHER_SPLIT:
        scored = {
            str(i): (r["radar_DS_by_weather"][group], r["camera_DS_by_weather"][group])
            for i, r in enumerate(replicates)
            if r["radar_DS_by_weather"][group] is not None and r["camera_DS_by_weather"][group] is not None
        }
        try:
            difference = paired_difference(
                {i: s[0] for i, s in scored.items()}, {i: s[1] for i, s in scored.items()}
            )
        except TooFewRoutes:
            result[group] = None
        else:
            result[group] = vars(difference)
    return result


def _weather_lines(replicates: list[dict], overall: dict) -> list[str]:
    lines = [
        "",
        "C+R - C by weather (per replicate: over the routes of that weather; last column: 95 % t-interval "
        "over the replicates)",
        "",
        "| weather | "
        + " | ".join(str(i) for i in range(1, len(replicates) + 1))
        + " | over the replicates |",
        "|---|" + "---|" * (len(replicates) + 1),
    ]
    for group in WEATHER_SPLIT:
        cells = [group]
        for r in replicates:
            radar, camera = r["radar_DS_by_weather"][group], r["camera_DS_by_weather"][group]
            cells.append("-" if radar is None or camera is None else f"{radar - camera:+.2f}")
        by_replicate = overall["by_weather"][group]
        cells.append("-" if by_replicate is None else _interval(by_replicate))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def markdown(suite: str, replicates: list[dict], overall: dict, command: str, date: str) -> str:
    lines = [
        f"Made by `{command}` ({date}).",
        "",
        f"**{suite}**, C+R against C, one row per replicate (C+R - C paired by route, 95 % interval)",
        "",
        "| replicate | C+R checkpoint | C checkpoint | C+R DS | C DS | C+R SR % | C SR % | C+R - C |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(replicates, 1):
        cells = [str(i), r["radar_checkpoint"], r["camera_checkpoint"]]
        cells += [
            f"{r['radar_DS']:.2f}",
            f"{r['camera_DS']:.2f}",
            f"{r['radar_SR']:.1f}",
            f"{r['camera_SR']:.1f}",
        ]
        cells.append(_interval(r["paired_by_route"]))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Over the {len(replicates)} replicates: C+R DS {overall['radar_mean']:.2f} (sd "
        f"{overall['radar_sd']:.2f}), C DS {overall['camera_mean']:.2f} (sd {overall['camera_sd']:.2f}); "
    )
    if overall["paired_by_replicate"] is None:
        lines[-1] += "C+R - C needs at least two replicates for an interval."
    else:
        lines[-1] += (
            f"C+R - C {_interval(overall['paired_by_replicate'])} (95 % t-interval over the replicates)."
        )
    lines += _weather_lines(replicates, overall)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="dev10", help="suite to drive (dev10, base, a scenario file)")
    parser.add_argument(
        "--pair",
        nargs=2,
        action="append",
        required=True,
        type=Path,
        metavar=("CR", "C"),
        help="a C+R checkpoint and the C checkpoint trained with it (repeat for each replicate)",
    )
    parser.add_argument("--out", type=Path, required=True, help="results directory (reruns resume)")
    parser.add_argument("--seed", type=int, default=None, help="suite seed (default: the suite's own)")
    parser.add_argument("--workers", type=int, default=1, help="routes at a time per drive")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per worker")
    parser.add_argument(
        "--name", default=None, help="summary files OUT/replicates_NAME.md/.json (default: the suite[-seedS])"
    )
    args = parser.parse_args(argv)
    if args.name is not None and not re.fullmatch(r"[\w.-]+", args.name):
        parser.error(f"--name {args.name!r}: letters, digits, '_', '.' and '-' only")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for path in (p for pair in args.pair for p in pair):
        if not path.is_file():
            raise SystemExit(f"--pair: {path}: no such checkpoint file")
    spec = resolve_suite(args.suite)
    label = Path(args.suite).stem
    if args.seed is not None:
        if args.seed < 0:
            raise SystemExit(f"--seed: {args.seed}: must be 0 or more")
        spec = spec.model_copy(update={"seed": args.seed})
        label += f"-seed{args.seed}"
    runs = args.suite if args.seed is None else label  # unseeded runs share results.py's directories
    weathers = route_weathers(spec)
    replicates = []
    for radar_path, camera_path in args.pair:
        rows = {}
        for run in (replace(RADAR, checkpoint=radar_path), replace(CAMERA, checkpoint=camera_path)):
            out = run_dir(args.out, runs, run)
            drive(run, args.suite, out, args.workers, args.threads, None, args.seed)
            rows[run.agent] = closed_loop_row(out, spec, weathers)
        radar, camera = rows[RADAR.agent], rows[CAMERA.agent]
        replicates.append(
            {
                "radar_checkpoint": file_hash(radar_path),
                "camera_checkpoint": file_hash(camera_path),
                "radar_DS": radar["DS"],
                "camera_DS": camera["DS"],
                "radar_SR": radar["SR"],
                "camera_SR": camera["SR"],
                "radar_DS_by_weather": weather_scores(radar),
                "camera_DS_by_weather": weather_scores(camera),
                "paired_by_route": vars(_paired(radar["DS_by_route"], camera["DS_by_route"], args.suite)),
            }
        )
    radar_ds = [r["radar_DS"] for r in replicates]
    camera_ds = [r["camera_DS"] for r in replicates]
    overall = {
        "radar_mean": statistics.fmean(radar_ds),
        "camera_mean": statistics.fmean(camera_ds),
        "radar_sd": statistics.stdev(radar_ds) if len(radar_ds) > 1 else 0.0,
        "camera_sd": statistics.stdev(camera_ds) if len(camera_ds) > 1 else 0.0,
        "paired_by_replicate": None
        if len(replicates) < 2
        else vars(_paired(_by_replicate(radar_ds), _by_replicate(camera_ds), args.suite)),
        "by_weather": weather_differences(replicates),
    }
    command = "python bench/replicates.py " + " ".join(argv if argv is not None else sys.argv[1:])
    date = time.strftime("%Y-%m-%d")
    text = markdown(label, replicates, overall, command, date)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"replicates_{args.name or label}"
    document = {
        "suite": args.suite,
        "seed": spec.seed,
        "date": date,
        "replicates": replicates,
        "overall": overall,
    }
    # Not with_suffix: a name with a dot ('run.v2') would lose what follows it.
    atomic_write_text(stem.parent / f"{stem.name}.json", json.dumps(document, indent=1, sort_keys=True))
    atomic_write_text(stem.parent / f"{stem.name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
