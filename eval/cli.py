"""The `sparc-sim` command line."""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from agent.registry import AgentError, make_agent
from scenarios.schema import ScenarioFileError, SuiteSpec, load_suite

SUITES_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "suites"
EXIT_BAD_INPUT = 2
EXIT_BELOW_THRESHOLD = 3

logger = logging.getLogger("sparc_sim")


class UsageError(ValueError):
    """Bad input on the command line; reported in one line with exit code 2."""


def resolve_suite(name: str) -> SuiteSpec:
    """A shipped suite by name (dev10, smoke, base, train) or a suite / scenario file."""
    shipped = SUITES_DIR / f"{name}.toml"
    if shipped.exists():
        return load_suite(shipped)
    path = Path(name)
    if path.suffix != ".toml" and not path.exists():
        names = ", ".join(sorted(p.stem for p in SUITES_DIR.glob("*.toml")))
        raise UsageError(f"--suite {name}: no such suite or file; shipped suites: {names}")
    return load_suite(path)


def _route_filter(suite: SuiteSpec, routes: str | None) -> list:
    specs = list(suite.routes)
    if not routes:
        return specs
    wanted = [r.strip() for r in routes.split(",") if r.strip()]
    known = {s.route_id for s in specs}
    unknown = [r for r in wanted if r not in known]
    if unknown:
        raise UsageError(
            f"--routes: unknown route id {', '.join(unknown)}; the suite has {', '.join(sorted(known))}"
        )
    return [s for s in specs if s.route_id in wanted]


def _progress(outcomes: Iterable, total: int) -> Iterable:
    from tqdm import tqdm

    bar = tqdm(outcomes, total=total, unit="route", desc="routes", file=sys.stderr, dynamic_ncols=True)
    for outcome in bar:
        if outcome.record is not None:
            scores = outcome.record["scores"]
            bar.set_postfix_str(
                f"{outcome.route_id}: {outcome.record['status']} DS {scores['score_composed']:.1f}"
            )
        yield outcome


def cmd_drive(args: argparse.Namespace) -> int:
    from eval.results import format_summary
    from eval.runner import RouteJob, run_suite

    suite = resolve_suite(args.suite)
    specs = _route_filter(suite, args.routes)
    make_agent(args.agent, args.checkpoint)  # fail fast on a bad agent or checkpoint
    factory = functools.partial(make_agent, args.agent, args.checkpoint)
    seed = suite.seed if args.seed is None else args.seed
    jobs = [
        RouteJob(
            index=i, spec=spec, suite_seed=seed, repetition=0, run_dir=Path(args.out), agent_factory=factory
        )
        for i, spec in enumerate(specs)
    ]
    summary = run_suite(jobs, Path(args.out), workers=args.workers, progress=_progress)
    print(format_summary(summary))
    below = (args.fail_under_ds is not None and summary.driving_score < args.fail_under_ds) or (
        args.fail_under_sr is not None and summary.success_rate * 100 < args.fail_under_sr
    )
    if below:
        print(
            f"below threshold: DS {summary.driving_score:.2f} (--fail-under-ds {args.fail_under_ds}), "
            f"SR {summary.success_rate * 100:.1f} % (--fail-under-sr {args.fail_under_sr})",
            file=sys.stderr,
        )
        return EXIT_BELOW_THRESHOLD
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from eval.collect import collect

    if args.suite != "train":
        raise UsageError(f"--suite {args.suite}: collection uses the randomised 'train' suite only")
    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    manifest = collect(
        Path(args.out),
        args.episodes,
        seed=args.seed,
        workers=args.workers,
        perturb=not args.no_perturb,
        progress=_episode_progress,
    )
    ticks = sum(e["ticks"] for e in manifest["episodes"])
    print(f"{len(manifest['episodes'])} episodes, {ticks} agent ticks in {args.out}")
    return 0


def _episode_progress(results: Iterable, total: int) -> Iterable:
    from tqdm import tqdm

    yield from tqdm(
        results, total=total, unit="episode", desc="episodes", file=sys.stderr, dynamic_ncols=True
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sparc-sim", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    drive = sub.add_parser("drive", help="closed-loop evaluation of an agent over a suite")
    drive.add_argument(
        "--agent", required=True, help="expert, stop, constant-velocity, sparcad, camera-only or module:Class"
    )
    drive.add_argument("--checkpoint", default=None, help="checkpoint file for learned agents")
    drive.add_argument("--suite", required=True, help="dev10, smoke, base, or a suite / scenario TOML file")
    drive.add_argument("--out", required=True, help="run directory (rerunning into it resumes)")
    drive.add_argument("--seed", type=int, default=None, help="suite seed (default: the suite file's)")
    drive.add_argument("--workers", type=int, default=1, help="worker processes, one route each")
    drive.add_argument("--routes", default=None, help="comma-separated route ids to run")
    drive.add_argument("--fail-under-ds", type=float, default=None, help="exit 3 when DS is below")
    drive.add_argument("--fail-under-sr", type=float, default=None, help="exit 3 when SR (%%) is below")
    drive.set_defaults(func=cmd_drive)

    collect = sub.add_parser("collect", help="log expert drives of randomised training variants")
    collect.add_argument("--suite", default="train", help="the randomised training suite: train")
    collect.add_argument("--episodes", type=int, required=True, help="number of episodes")
    collect.add_argument("--out", required=True, help="dataset directory (rerunning into it resumes)")
    collect.add_argument(
        "--seed", type=int, default=1_000_000, help="seed of the variants (disjoint from dev10/base)"
    )
    collect.add_argument("--workers", type=int, default=1, help="worker processes")
    collect.add_argument("--no-perturb", action="store_true", help="no control perturbations")
    collect.set_defaults(func=cmd_collect)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    if getattr(args, "workers", 1) < 1:
        print("sparc-sim: error: --workers must be at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args))
    except (UsageError, ScenarioFileError, AgentError) as error:
        print(f"sparc-sim: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
