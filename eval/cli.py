"""The `sparc-sim` command line."""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from agent.registry import AgentError, checkpoint_sha256, make_agent
from eval.executors import EXECUTORS, Executor, ExecutorError
from eval.results import DRIVE_FILE, RunDirError, claim_run_dir
from eval.sweep import TABLE_FORMATS, SweepError
from scenarios.schema import ScenarioFileError, SuiteSpec, load_suite
from scenarios.sweep import SweepSpec, load_sweep

SUITES_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "suites"
SWEEPS_DIR = SUITES_DIR.parent / "sweeps"
EXIT_BAD_INPUT = 2
EXIT_BELOW_THRESHOLD = 3

logger = logging.getLogger("sparc_sim")


class UsageError(ValueError):
    """Bad input on the command line; reported in one line with exit code 2."""


def resolve_suite(name: str) -> SuiteSpec:
    """A shipped suite by name (dev10, smoke, base) or a suite / scenario file."""
    shipped = SUITES_DIR / f"{name}.toml"
    if shipped.exists():
        return load_suite(shipped)
    path = Path(name)
    if path.suffix != ".toml" and not path.exists():
        names = ", ".join(sorted(p.stem for p in SUITES_DIR.glob("*.toml")))
        raise UsageError(f"--suite {name}: no such suite or file; shipped suites: {names}")
    return load_suite(path)


def resolve_sweep(name: str) -> SweepSpec:
    """A sweep file, or a shipped sweep by name (cut_in, emergency_brake, overtake)."""
    path = Path(name)
    if not path.exists():
        path = SWEEPS_DIR / f"{name}.toml"
    if not path.exists():
        names = ", ".join(sorted(p.stem for p in SWEEPS_DIR.glob("*.toml")))
        raise UsageError(f"sweep {name}: no such sweep or file; shipped sweeps: {names}")
    return load_sweep(path)


def _executor(args: argparse.Namespace) -> Executor:
    from eval.executors import make_executor

    return make_executor(args.executor, args.workers, args.ray_address)


def _route_filter(suite: SuiteSpec, routes: str | None) -> list:
    specs = list(suite.routes)
    if not routes:
        return specs
    wanted = [r.strip() for r in routes.split(",") if r.strip()]
    if not wanted:
        raise UsageError(f"--routes {routes!r}: no route id given")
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


def _check_seed(seed: int | None) -> None:
    """Seeds feed numpy's SeedSequence, which takes non-negative integers only."""
    if seed is not None and seed < 0:
        raise UsageError(f"--seed is {seed}: must be at least 0")


def cmd_drive(args: argparse.Namespace) -> int:
    from eval.results import format_summary
    from eval.runner import RouteJob, run_suite

    suite = resolve_suite(args.suite)
    specs = _route_filter(suite, args.routes)
    if args.threads is not None and args.threads < 1:
        raise UsageError("--threads must be at least 1")
    _check_seed(args.seed)
    make_agent(args.agent, args.checkpoint)  # fail fast on a bad agent or checkpoint
    executor = _executor(args)
    factory = functools.partial(make_agent, args.agent, args.checkpoint, args.threads)
    seed = suite.seed if args.seed is None else args.seed
    claim_run_dir(
        Path(args.out),
        DRIVE_FILE,
        {
            "agent": args.agent,
            "checkpoint_sha256": checkpoint_sha256(args.agent, args.checkpoint),
            "seed": seed,
        },
    )
    jobs = [
        RouteJob(
            index=i,
            spec=spec,
            suite_seed=seed,
            repetition=0,
            run_dir=Path(args.out),
            agent_factory=factory,
            record_dir=None if args.record is None else Path(args.record),
        )
        for i, spec in enumerate(specs)
    ]
    summary = run_suite(jobs, Path(args.out), executor, progress=_progress).summary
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


def cmd_sweep(args: argparse.Namespace) -> int:
    from eval.sweep import run_sweep

    spec = resolve_sweep(args.file)
    agent = args.agent or spec.agent
    checkpoint = args.checkpoint if args.checkpoint is not None else spec.checkpoint
    try:
        make_agent(agent, checkpoint)  # fail fast on a bad agent or checkpoint
    except AgentError as error:
        # A bad value from the sweep file is the file's field, not a flag the user never gave.
        given = args.agent if error.option == "agent" else args.checkpoint
        if given is not None:
            raise
        field = f"sweep {args.file}: field '{error.option}'"
        raise UsageError(f"{field}: {error.detail}") from None
    executor = _executor(args)
    result = run_sweep(
        spec,
        Path(args.out),
        executor,
        agent,
        checkpoint,
        progress=_progress,
        table_format=args.table,
        record_dir=None if args.record is None else Path(args.record),
    )
    print(result.text.split("\n## Along each axis")[0].rstrip())
    print(f"\nwrote {Path(args.out) / 'summary.md'}, {result.table} and {len(result.heatmaps)} heat map(s)")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from eval.report import ReportError, write_report

    try:
        out = write_report([Path(d) for d in args.run_dirs], Path(args.out))
    except ReportError as error:
        raise UsageError(str(error)) from error
    print(f"wrote {out}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from eval.replay import REPLAYS_DIR, write_failed_finals, write_replay
    from eval.report import ReportError

    if args.step < 1:
        raise UsageError("--step must be at least 1")
    if args.route_id is None and not args.failed:
        raise UsageError("give a ROUTE_ID with --out FILE.gif|FILE.mp4, or --failed")
    if (args.route_id is None) != (args.out is None):
        raise UsageError("--out FILE.gif|FILE.mp4 goes with a ROUTE_ID, and a ROUTE_ID needs --out")
    record_dir = None if args.record is None else Path(args.record)
    try:
        if args.route_id is not None:
            replay = write_replay(Path(args.run_dir), args.route_id, Path(args.out), args.step, record_dir)
            inset = "front camera inset" if replay.inset else "no camera inset: no recording with images"
            print(f"wrote {replay.path} ({replay.frames} frames, {inset})")
        if args.failed:
            finals = write_failed_finals(Path(args.run_dir), record_dir)
            replays = Path(args.run_dir) / REPLAYS_DIR
            print(f"wrote {len(finals)} final frame(s) of failed routes in {replays}")
    except ReportError as error:
        raise UsageError(str(error)) from error
    return 0


def _executor_options(parser: argparse.ArgumentParser, workers: int | None, workers_help: str) -> None:
    parser.add_argument("--executor", choices=EXECUTORS, default="local", help="where routes run (local)")
    parser.add_argument("--workers", type=int, default=workers, help=workers_help)
    parser.add_argument(
        "--ray-address", default=None, help="a running Ray cluster (auto, HOST:6379, ray://HOST:10001)"
    )


def cmd_collect(args: argparse.Namespace) -> int:
    from eval.collect import CollectError, collect

    if args.suite != "train":
        raise UsageError(f"--suite {args.suite}: collection uses the randomised 'train' suite only")
    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    _check_seed(args.seed)
    try:
        manifest = collect(
            Path(args.out),
            args.episodes,
            seed=args.seed,
            workers=args.workers,
            perturb=not args.no_perturb,
            progress=_episode_progress,
        )
    except CollectError as error:
        raise UsageError(str(error)) from error
    ticks = sum(e["ticks"] for e in manifest["episodes"])
    print(f"{len(manifest['episodes'])} episodes, {ticks} agent ticks in {args.out}")
    failed = args.episodes - len(manifest["episodes"])
    if failed:
        print(
            f"sparc-sim: error: {failed} of {args.episodes} episodes failed (logged above); "
            "the same command again retries them",
            file=sys.stderr,
        )
        return 1
    return 0


def _episode_progress(results: Iterable, total: int) -> Iterable:
    from tqdm import tqdm

    yield from tqdm(
        results, total=total, unit="episode", desc="episodes", file=sys.stderr, dynamic_ncols=True
    )


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from agent.sparcad.config import ConfigError
    from agent.sparcad.dataset import DataError
    from agent.sparcad.train import TrainConfig, TrainError, train

    logging.getLogger("agent.sparcad").setLevel(logging.INFO)
    if args.threads is not None:
        if args.threads < 1:
            raise UsageError("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    try:
        cfg = TrainConfig(
            data=str(args.data),
            config=args.config,
            radar=not args.no_radar,
            ego_status=not args.no_ego_status,
            lead_head=args.lead_head,
            ego_radar=args.ego_radar,
            seed=args.seed,
            batch=args.batch,
            sequence_length=args.sequence_length,
            stage1_steps=args.stage1_steps,
            stage2_steps=args.stage2_steps,
            stage3_steps=args.stage3_steps,
            lr=args.lr,
            standing_weight=args.standing_weight,
            braking_weight=args.braking_weight,
            ego_status_dropout=args.ego_status_dropout,
            epoch_steps=args.epoch_steps,
            checkpoint_minutes=args.checkpoint_minutes,
            validation_sequences=args.validation_sequences,
        )
        cfg.model_config()
        with _train_progress(cfg.total_steps) as progress:
            out = train(cfg, Path(args.out), resume=args.resume, progress=progress)
    except (TrainError, ConfigError, DataError) as error:
        raise UsageError(str(error)) from error
    print(f"wrote {out}")
    return 0


class _train_progress:
    """A tqdm bar over optimiser steps showing the stage and the main losses, opened at the first step
    (so that an error in the setup is the only line printed)."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.bar = None

    def __enter__(self):
        return self

    def __call__(self, step: int, total: int, values: dict[str, float]) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(
                total=total, initial=step - 1, unit="step", desc="train", file=sys.stderr, dynamic_ncols=True
            )
        self.bar.update(step - self.bar.n)
        shown = {k: values[k] for k in ("total", "det_cls", "map_cls", "plan_reg") if k in values}
        self.bar.set_postfix_str(
            f"stage {values['stage']:.0f} " + " ".join(f"{k} {v:.3f}" for k, v in shown.items())
        )

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()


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
    _executor_options(drive, 1, "routes at a time, one worker process or Ray task each (default 1)")
    drive.add_argument("--routes", default=None, help="comma-separated route ids to run")
    drive.add_argument("--fail-under-ds", type=float, default=None, help="exit 3 when DS is below")
    drive.add_argument("--record", default=None, help="write a rerun recording (.rrd) per route here")
    drive.add_argument("--fail-under-sr", type=float, default=None, help="exit 3 when SR (%%) is below")
    drive.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads per worker (default: all cores)"
    )
    drive.set_defaults(func=cmd_drive)
    sweep = sub.add_parser("sweep", help="drive every point of a scenario sweep; find where the agent fails")
    sweep.add_argument(
        "file", help="a sweep TOML file, or a shipped sweep: cut_in, emergency_brake, overtake"
    )
    sweep.add_argument("--out", required=True, help="run directory (rerunning into it resumes)")
    _executor_options(sweep, None, "routes at a time (default: the cores, or the Ray cluster's CPUs)")
    sweep.add_argument("--agent", default=None, help="instead of the sweep file's agent")
    sweep.add_argument("--checkpoint", default=None, help="instead of the sweep file's checkpoint")
    sweep.add_argument("--record", default=None, help="write a rerun recording (.rrd) per route here")
    sweep.add_argument("--table", choices=TABLE_FORMATS, default=None, help="records table (default parquet)")
    sweep.set_defaults(func=cmd_sweep)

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

    trainer = sub.add_parser("train", help="train SpaRC-AD (or camera-only) on collected episodes")
    trainer.add_argument("--config", default="small", help="model config: small or paper")
    trainer.add_argument("--no-radar", action="store_true", help="the camera-only twin")
    trainer.add_argument(
        "--no-ego-status", action="store_true", help="plan without the ego status (the paper's setting)"
    )
    trainer.add_argument(
        "--lead-head",
        action="store_true",
        help="also regress the gap to and speed of the actor ahead from the ego query (ours; docs/model.md)",
    )
    trainer.add_argument(
        "--ego-radar",
        action="store_true",
        help="the ego query also attends to the radar points (ours; no effect with --no-radar)",
    )
    trainer.add_argument("--data", required=True, help="a dataset directory written by collect")
    trainer.add_argument("--out", required=True, help="run directory (state, metrics, model checkpoint)")
    trainer.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    trainer.add_argument("--seed", type=int, default=0)
    trainer.add_argument("--batch", type=int, default=2, help="streams per optimiser step (default 2)")
    trainer.add_argument("--sequence-length", type=int, default=4, help="frames per streamed sequence")
    trainer.add_argument("--stage1-steps", type=int, default=300, help="perception steps (default 300)")
    trainer.add_argument("--stage2-steps", type=int, default=900, help="end-to-end steps (default 900)")
    trainer.add_argument(
        "--stage3-steps",
        type=int,
        default=0,
        help="planner steps after them, with everything but the motion and planning head frozen (ours; "
        "default 0)",
    )
    trainer.add_argument("--lr", type=float, default=3e-4, help="peak AdamW learning rate")
    trainer.add_argument(
        "--standing-weight",
        type=float,
        default=0.1,
        help="how often sequences where the expert stands still are drawn, relative to the rest (0.1)",
    )
    trainer.add_argument(
        "--braking-weight",
        type=float,
        default=1.0,
        help="how often sequences where the expert brakes (its plan ends at least what a constant 1 m/s^2 "
        "takes off short of its speed's 3 s) are drawn, relative to the rest (default 1: as often)",
    )
    trainer.add_argument(
        "--ego-status-dropout",
        type=float,
        default=0.0,
        help="share of training sequences whose planner is not shown the ego status embedding "
        "(default 0: every one is shown it; validation and closed loop always are)",
    )
    trainer.add_argument("--epoch-steps", type=int, default=300, help="validate every this many steps")
    trainer.add_argument("--validation-sequences", type=int, default=12, help="held-out sequences")
    trainer.add_argument(
        "--checkpoint-minutes", type=float, default=5.0, help="write the resume state this often"
    )
    trainer.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all)")
    trainer.set_defaults(func=cmd_train)

    report = sub.add_parser("report", help="an HTML page comparing run directories side by side")
    report.add_argument("run_dirs", nargs="+", help="run directories (from drive or sweep)")
    report.add_argument("--out", required=True, help="the HTML file to write")
    report.set_defaults(func=cmd_report)

    replay = sub.add_parser(
        "replay", help="a bird's-eye GIF or MP4 of a route; PNGs of the failed routes' final frames"
    )
    replay.add_argument("run_dir", help="a run directory")
    replay.add_argument(
        "route_id", nargs="?", help="the route id (smoke_cut_in or RouteScenario_smoke_cut_in_rep0)"
    )
    replay.add_argument("--out", default=None, help="the .gif or .mp4 file to write for ROUTE_ID")
    replay.add_argument("--step", type=int, default=2, help="simulation ticks per frame (default 2: 10 Hz)")
    replay.add_argument(
        "--record", default=None, help="where drive --record wrote the .rrd files (default: run_dir)"
    )
    replay.add_argument(
        "--failed", action="store_true", help="write run_dir/replays/<route>_final.png per failed route"
    )
    replay.set_defaults(func=cmd_replay)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    workers = getattr(args, "workers", 1)
    if workers is not None and workers < 1:
        print("sparc-sim: error: --workers must be at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args))
    except (UsageError, ScenarioFileError, AgentError, ExecutorError, SweepError, RunDirError) as error:
        print(f"sparc-sim: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
