"""The README's results: closed-loop Bench2Drive figures of every agent on the given suites, split by
weather, C+R against C paired by route (`eval.paired`), and the open-loop metrics of the two shipped
checkpoints on held-out episodes.

Each (suite, agent) pair is one `sparc-sim drive` run into OUT/<suite>/<agent> (a rerun resumes it, so an
interrupted script loses at most the routes in flight). Open-loop metrics (`agent.sparcad.validation`)
need the collected dataset (`--data`): the episodes held out by the training split. Writes OUT/results.md
and OUT/results.json; with `--readme`, replaces the block between the results markers in that file.

    python bench/results.py --suites dev10 base --out RESULTS [--data DATA] [--workers 2] [--readme README.md]
        [--sparcad-checkpoint FILE] [--camera-only-checkpoint FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import re
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agent.registry import make_agent  # noqa: E402
from eval.cli import resolve_suite  # noqa: E402
from eval.paired import TooFewRoutes, paired_difference  # noqa: E402
from eval.results import atomic_write_text, load_metric_info, load_records  # noqa: E402
from eval.runner import RouteJob, plan_meta  # noqa: E402
from eval.scoring import summarize  # noqa: E402
from scenarios.schema import SuiteSpec  # noqa: E402
from sim.types import WeatherKind  # noqa: E402

logger = logging.getLogger("bench.results")

CHECKPOINTS = ROOT / "checkpoints"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
WEATHER_GROUPS = ("clear", "rain", "fog", "night")
PAIRED_GROUPS = ("all", "clear", "adverse", "rain", "fog", "night")
VARIANT = re.compile(r"_(v\d+)$")


@dataclass(frozen=True)
class AgentRun:
    label: str
    agent: str
    checkpoint: Path | None = None


AGENTS = (
    AgentRun("expert (privileged)", "expert"),
    AgentRun("SpaRC-AD small (C+R)", "sparcad", CHECKPOINTS / "sparcad_small.safetensors"),
    AgentRun("camera-only small (C)", "camera-only", CHECKPOINTS / "camera_only_small.safetensors"),
    AgentRun("constant-velocity", "constant-velocity"),
    AgentRun("stop", "stop"),
)


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def drive(
    run: AgentRun,
    suite: str,
    out: Path,
    workers: int,
    threads: int,
    routes: list[str] | None,
    seed: int | None = None,
) -> None:
    """`sparc-sim drive` of one agent into `out` (which resumes), at the suite's seed unless `seed`."""
    command = [sys.executable, "-m", "eval.cli", "drive", "--agent", run.agent, "--suite", suite]
    command += ["--out", str(out), "--workers", str(workers), "--threads", str(threads)]
    if seed is not None:
        command += ["--seed", str(seed)]
    if routes is not None:
        command += ["--routes", ",".join(routes)]
    if run.checkpoint is not None:
        command += ["--checkpoint", str(run.checkpoint)]
    logger.info("%s", " ".join(command))
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def weather_group(kind: str | WeatherKind) -> str:
    """clear, rain, fog or night: the route's primary weather."""
    value = WeatherKind(kind).value
    return value if value in WEATHER_GROUPS else "clear"


def route_weathers(spec: SuiteSpec) -> dict[str, str]:
    """The weather group of each route, by the name records give it (RouteScenario_<id>_rep0)."""
    return {f"RouteScenario_{r.route_id}_rep0": weather_group(r.weather.kind) for r in spec.routes}


def run_dir(out: Path, suite: str, run: AgentRun) -> Path:
    """OUT/<suite>/<agent>, or <agent>_<checkpoint hash>: drive refuses to resume a directory another
    checkpoint drove."""
    return out / suite / (run.agent if run.checkpoint is None else f"{run.agent}_{file_hash(run.checkpoint)}")


def closed_loop_row(run_dir: Path, spec: SuiteSpec, weathers: dict[str, str]) -> dict[str, object]:
    """The figures over the planned routes of `spec` in a run directory, with the metas the runner
    plans (the first junction of Traffic_Signs routes included), as `sparc-sim drive` summarises."""
    jobs = [RouteJob(i, route, spec.seed, 0, run_dir, make_agent) for i, route in enumerate(spec.routes)]
    metas = [plan_meta(job) for job in jobs]
    records = load_records(run_dir, metas).records
    recorded = {r["route_id"] for r in records}
    infos = {m.route_id: load_metric_info(run_dir, m.save_name) for m in metas if m.route_id in recorded}
    summary = summarize(metas, records, infos)
    by_group: dict[str, list[float]] = {g: [] for g in WEATHER_GROUPS}
    for route in summary.routes:
        # A planned route without a record scores 0, as in the driving score over all planned routes.
        by_group[weathers[route.route_id]].append(route.driving_score or 0.0)
    adverse = [s for g in ("rain", "fog", "night") for s in by_group[g]]
    return {
        "DS": summary.driving_score,
        "SR": summary.success_rate * 100,
        "abilities": {name: None if v is None else v * 100 for name, v in summary.abilities},
        "efficiency": summary.efficiency,
        "comfort": None if summary.comfort is None else summary.comfort * 100,
        "routes": f"{summary.evaluated}/{summary.planned}",
        "DS_by_weather": {g: (float(np.mean(v)) if v else None) for g, v in by_group.items()},
        "DS_adverse": float(np.mean(adverse)) if adverse else None,
        "DS_by_route": {r.route_id: r.driving_score for r in summary.routes if r.driving_score is not None},
    }


def start_model_script(threads: int) -> None:
    """Logging to stdout (the agents' warnings silenced) and torch's threads: the start of the scripts that
    run a model in their own process."""
    import torch  # as open_loop's imports: only the scripts that run a model in this process need torch

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    logging.getLogger("agent").setLevel(logging.ERROR)
    torch.set_num_threads(threads)


def start_checkpoint_script(checkpoint: Path, sequences: int, threads: int) -> None:
    """start_model_script, then the checkpoint with its hash: the start of the scripts that evaluate one
    checkpoint on held-out sequences."""
    start_model_script(threads)
    digest = file_hash(checkpoint) if checkpoint.is_file() else "missing"
    logger.info("checkpoint %s (%s), %d held-out sequences", checkpoint, digest, sequences)


def drive_against(
    run: AgentRun,
    suite: str,
    out: Path,
    baseline: Path,
    workers: int,
    threads: int,
    baseline_flag: str,
    without: str,
) -> None:
    """Drive `run` on `suite` into `out` (which resumes), pair its driving score by route against the run
    directory `baseline` of the same suite (named by the command-line flag `baseline_flag` in errors) and
    log both scores and run - baseline; `run` is the baseline's checkpoint `without` something."""
    drive(run, suite, out, workers, threads, None)
    spec = resolve_suite(suite)
    weathers = route_weathers(spec)
    row, baseline_row = (closed_loop_row(d, spec, weathers) for d in (out, baseline))
    try:
        diff = paired_difference(row["DS_by_route"], baseline_row["DS_by_route"])
    except TooFewRoutes as exc:
        raise SystemExit(f"{baseline_flag} {baseline}: {exc}") from exc
    logger.info(
        "%s closed loop: DS %.2f (SR %.1f %%) without %s, %.2f (SR %.1f %%) with it; without - with, "
        "paired by route: %+.2f [%.2f, %.2f] over %d routes",
        suite, row["DS"], row["SR"], without, baseline_row["DS"], baseline_row["SR"],
        diff.mean, diff.low, diff.high, diff.routes,
    )  # fmt: skip


def radar_against_camera(
    radar: dict[str, float], camera: dict[str, float], weathers: dict[str, str]
) -> dict[str, dict[str, float] | None]:
    """C+R - C driving score paired by route, over all routes and per weather group (None where a
    group has fewer than two routes)."""
    out: dict[str, dict[str, float] | None] = {}
    for group in PAIRED_GROUPS:
        keep = {
            r
            for r, w in weathers.items()
            if group == "all" or w == group or (group == "adverse" and w != "clear")
        }
        try:
            out[group] = vars(paired_difference({r: s for r, s in radar.items() if r in keep}, camera))
        except TooFewRoutes:
            out[group] = None
    return out


def open_loop(checkpoint: Path, data: Path, sequences: int) -> dict[str, float]:
    from agent.sparcad.checkpoint import load_checkpoint
    from agent.sparcad.dataset import LogCache, SequenceRenderer, episode_files, split_episodes
    from agent.sparcad.train import TrainConfig
    from agent.sparcad.validation import validate

    model, info = load_checkpoint(checkpoint)
    cfg = TrainConfig(data=str(data), validation_sequences=sequences)
    _, held_out = split_episodes(episode_files(data), cfg.validation_fraction)
    return validate(model, SequenceRenderer(model.cfg, LogCache(held_out)), cfg)


def _fmt(value: object, digits: int = 1) -> str:
    return "n/a" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.{digits}f}"


def markdown(results: dict, command: str) -> str:
    lines = [f"Made by `{command}` ({results['date']}).", ""]
    for suite, rows in results["closed_loop"].items():
        abilities = next(iter(rows.values()))["abilities"].keys()
        lines += [
            f"**{suite}** (closed loop)",
            "",
            "| agent | checkpoint | DS | SR % | "
            + " | ".join(abilities)
            + " | efficiency | comfort | routes |",
            "|---|---|---|---|" + "---|" * len(abilities) + "---|---|---|",
        ]
        for label, row in rows.items():
            cells = [label, row["checkpoint"], _fmt(row["DS"], 2), _fmt(row["SR"])]
            cells += [_fmt(v) for v in row["abilities"].values()]
            cells += [_fmt(row["efficiency"]), _fmt(row["comfort"]), row["routes"]]
            lines.append("| " + " | ".join(cells) + " |")
        lines += [
            "",
            f"**{suite}** driving score by weather (routes per group: {results['weather_counts'][suite]})",
            "",
        ]
        lines += ["| agent | clear | rain | fog | night | adverse (not clear) |", "|---|---|---|---|---|---|"]
        for label, row in rows.items():
            w = row["DS_by_weather"]
            lines.append(
                "| "
                + " | ".join([label, *(_fmt(w[g]) for g in WEATHER_GROUPS), _fmt(row["DS_adverse"])])
                + " |"
            )
        lines.append("")
        paired = results.get("paired", {}).get(suite)
        if paired:
            lines += [
                f"**{suite}** C+R - C driving score, paired by route (mean, 95 % t-interval over the routes)",
                "",
                "| routes | n | C+R - C | 95 % interval | C+R higher | C higher |",
                "|---|---|---|---|---|---|",
            ]
            for group, d in paired.items():
                if d is not None:
                    interval = f"[{d['low']:.1f}, {d['high']:.1f}]"
                    cells = [group, str(d["routes"]), f"{d['mean']:+.1f}", interval]
                    cells += [str(d["first_higher"]), str(d["second_higher"])]
                    lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
    if results.get("open_loop"):
        keys = [k for k in next(iter(results["open_loop"].values())) if k not in ("checkpoint", "frames")]
        lines += [
            f"**Open loop** on held-out episodes ({results['open_loop_frames']} frames)",
            "",
            "| model | checkpoint | " + " | ".join(keys) + " |",
            "|---|---|" + "---|" * len(keys),
        ]
        for label, row in results["open_loop"].items():
            lines.append(
                "| " + " | ".join([label, row["checkpoint"], *(_fmt(row[k], 3) for k in keys)]) + " |"
            )
        lines.append("")
    return "\n".join(lines)


def replace_block(readme: Path, block: str) -> None:
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{readme}: no {BEGIN} ... {END} block to replace")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    atomic_write_text(readme, f"{head}{BEGIN}\n{block}\n{END}{tail}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=["dev10"], help="suites to drive (dev10, base, ...)")
    parser.add_argument("--agents", nargs="+", default=[a.agent for a in AGENTS], help="agent names to run")
    parser.add_argument("--out", type=Path, required=True, help="results directory (reruns resume)")
    parser.add_argument("--data", type=Path, default=None, help="collected dataset for open-loop metrics")
    parser.add_argument("--validation-sequences", type=int, default=24, help="held-out sequences")
    parser.add_argument("--workers", type=int, default=1, help="routes at a time per drive")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per worker")
    parser.add_argument(
        "--variants", nargs="+", default=None, help="only these variants (v0 ... v4) of suites that have them"
    )
    parser.add_argument(
        "--learned-suites", nargs="+", default=None, help="drive the learned agents on these suites only"
    )
    parser.add_argument("--readme", type=Path, default=None, help="rewrite the results block of this file")
    for run in AGENTS:
        if run.checkpoint is not None:
            parser.add_argument(
                f"--{run.agent}-checkpoint",
                dest=f"{run.agent} checkpoint",
                metavar="FILE",
                type=Path,
                default=run.checkpoint,
                help=f"the {run.agent} checkpoint to evaluate (default: the shipped one), e.g. a retrain's",
            )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    chosen = vars(args)
    runs = [
        a if a.checkpoint is None else replace(a, checkpoint=chosen[f"{a.agent} checkpoint"])
        for a in AGENTS
        if a.agent in args.agents
    ]
    unknown = sorted(set(args.agents) - {a.agent for a in AGENTS})
    if unknown:
        raise SystemExit(f"--agents: unknown {unknown}; allowed {[a.agent for a in AGENTS]}")
    for run in runs:
        if run.checkpoint is not None and not run.checkpoint.exists():
            raise SystemExit(f"{run.checkpoint}: no such checkpoint (train it, docs/training.md)")
    results: dict = {
        "date": time.strftime("%Y-%m-%d"),
        "closed_loop": {},
        "weather_counts": {},
        "open_loop": {},
        "paired": {},
    }
    for suite in args.suites:
        spec = resolve_suite(suite)
        routes = None
        if args.variants and any(VARIANT.search(r.route_id) for r in spec.routes):
            routes = [r.route_id for r in spec.routes if VARIANT.search(r.route_id).group(1) in args.variants]
            spec = spec.model_copy(update={"routes": [r for r in spec.routes if r.route_id in routes]})
        weathers = route_weathers(spec)
        counts = {g: sum(1 for w in weathers.values() if w == g) for g in WEATHER_GROUPS}
        label = suite if routes is None else f"{suite} (variants {' '.join(args.variants)} of each type)"
        results["weather_counts"][label] = ", ".join(f"{g} {n}" for g, n in counts.items())
        rows = {}
        for run in runs:
            if run.checkpoint is not None and args.learned_suites and suite not in args.learned_suites:
                continue
            checkpoint = file_hash(run.checkpoint) if run.checkpoint else "-"
            out = run_dir(args.out, suite, run)
            drive(run, suite, out, args.workers, args.threads, routes)
            row = closed_loop_row(out, spec, weathers)
            row["checkpoint"] = checkpoint
            rows[run.label] = row
        results["closed_loop"][label] = rows
        learned = {run.agent: rows[run.label]["DS_by_route"] for run in runs if run.label in rows}
        if "sparcad" in learned and "camera-only" in learned:
            results["paired"][label] = radar_against_camera(
                learned["sparcad"], learned["camera-only"], weathers
            )
    if args.data is not None:
        for run in runs:
            if run.checkpoint is None:
                continue
            metrics = open_loop(run.checkpoint, args.data, args.validation_sequences)
            results["open_loop_frames"] = int(metrics["frames"])
            results["open_loop"][run.label] = {"checkpoint": file_hash(run.checkpoint), **metrics}
    command = "python bench/results.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = markdown(results, command)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "results.json", json.dumps(results, indent=1, sort_keys=True))
    atomic_write_text(args.out / "results.md", text)
    if args.readme is not None:
        replace_block(args.readme, text)
    print(text)


if __name__ == "__main__":
    main()
