"""Ablation: a checkpoint without SparseDrive's collision-aware rescoring. How much do detections steer?

The rescoring is the one place where the plan reads the detections explicitly: a plan mode whose ego box
meets the forecast box of an agent scored above `score_threshold` loses 1 from its score (`motion.py`).
Open loop, on the training data's held-out episodes (the sequences `bench/results.py` evaluates): the
share of frames in which the rescoring penalises some mode of the command and the share in which it
changes the chosen mode, and the planning L2 / collision rate with and without it. With `--suite` it also
drives the suite with `NoRescoringAgent` (`sparc-sim drive --agent bench.rescoring:NoRescoringAgent
--checkpoint FILE`) and pairs the driving score by route against the same checkpoint driven with the
rescoring (a run directory of `bench/results.py` or `bench/replicates.py`). Works for C+R and C alike.

    python bench/rescoring.py --data DATA [--checkpoint FILE] [--sequences 12]
        [--suite dev10 --with-rescoring RUN_DIR --out OUT --workers 2]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.sparcad.agent import SparcAdAgent  # noqa: E402
from agent.sparcad.checkpoint import CheckpointError, load_checkpoint  # noqa: E402
from agent.sparcad.dataset import (  # noqa: E402
    LogCache,
    SequenceRenderer,
    SequenceSampler,
    episode_files,
    split_episodes,
)
from agent.sparcad.model import SparcAdModel  # noqa: E402
from agent.sparcad.train import TrainConfig  # noqa: E402
from agent.sparcad.validation import VALIDATION_SEED, plan_metrics  # noqa: E402
from bench.results import CHECKPOINTS, AgentRun, drive_against, file_hash  # noqa: E402

logger = logging.getLogger("bench.rescoring")


class NoRescoringAgent(SparcAdAgent):
    """A checkpoint (C+R or C, the shipped C+R by default) choosing its plan by the planner's mode scores
    alone."""

    rescores_plans = False

    def __init__(self, checkpoint: str | Path = CHECKPOINTS / "sparcad_small.safetensors") -> None:
        super().__init__(checkpoint, radar=None, device="auto")


def rescoring_activity(model: SparcAdModel, renderer: SequenceRenderer, cfg: TrainConfig) -> dict[str, float]:
    """Over the held-out sequences: the share of frames in which the rescoring penalises some mode of the
    command (`penalised`) and in which it changes the chosen mode (`changed`), and the planning L2 and
    collision rate at 3 s with the rescoring and without it."""
    sampler = SequenceSampler(renderer.logs.standing, cfg.validation_length)
    penalised, changed, truths, futures = [], [], [], []
    plans: dict[bool, list[np.ndarray]] = {True: [], False: []}
    with torch.no_grad():
        for k in range(cfg.validation_sequences):
            samples = renderer.render(sampler.ref(cfg.seed + VALIDATION_SEED, k), cfg.validation_length, 1)
            model.reset_memory()
            for sample in samples:
                outputs = model(sample.inputs, with_depth=False)
                command = int(sample.inputs.command[0])
                chosen = {}
                for rescore in (True, False):
                    prediction = model.decode(outputs, sample.inputs.command, rescore)[0]
                    plans[rescore].append(prediction.waypoints)
                    chosen[rescore] = prediction.plan_scores[command]
                penalised.append(bool((chosen[True] < chosen[False]).any()))
                changed.append(chosen[True].argmax() != chosen[False].argmax())
                truths.append(sample.labels.ego_future)
                futures.append(sample.future)
    result = {"frames": float(len(changed)), "penalised": float(np.mean(penalised))}
    result["changed"] = float(np.mean(changed))
    for rescore, name in ((True, "with"), (False, "without")):
        metrics = plan_metrics(plans[rescore], truths, futures)
        result[f"L2_3s_{name}"] = metrics.l2[3.0]
        result[f"collision_3s_{name}"] = metrics.collision[3.0]
    return result


def open_loop(checkpoint: Path, data: Path, sequences: int) -> dict[str, float]:
    cfg = TrainConfig(data=str(data), validation_sequences=sequences)
    _, held_out = split_episodes(episode_files(data), cfg.validation_fraction)
    try:
        model = load_checkpoint(checkpoint)[0].eval()
    except CheckpointError as exc:
        raise SystemExit(f"--checkpoint: {exc}") from None
    return rescoring_activity(model, SequenceRenderer(model.cfg, LogCache(held_out)), cfg)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=CHECKPOINTS / "sparcad_small.safetensors")
    parser.add_argument("--data", type=Path, required=True, help="a dataset written by sparc-sim collect")
    parser.add_argument("--sequences", type=int, default=12, help="held-out sequences (6 ticks each)")
    parser.add_argument("--suite", help="also drive this suite without the rescoring")
    parser.add_argument("--with-rescoring", type=Path, help="run directory of the same checkpoint")
    parser.add_argument("--out", type=Path, help="where the closed-loop run without the rescoring goes")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.suite and (args.with_rescoring is None or args.out is None):
        parser.error("--suite needs --with-rescoring RUN_DIR and --out DIR")
    if args.sequences < 1:
        parser.error("--sequences must be at least 1")
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    logging.getLogger("agent").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    digest = file_hash(args.checkpoint) if args.checkpoint.is_file() else "missing"
    logger.info("checkpoint %s (%s), %d held-out sequences", args.checkpoint, digest, args.sequences)
    r = open_loop(args.checkpoint, args.data, args.sequences)
    logger.info(
        "open loop, %d frames: the rescoring penalises some mode of the command in %.1f %% and changes the "
        "chosen mode in %.1f %%; L2 at 3 s %.2f m with it, %.2f m without; collision at 3 s %.2f %% with it, "
        "%.2f %% without",
        r["frames"], 100 * r["penalised"], 100 * r["changed"], r["L2_3s_with"], r["L2_3s_without"],
        r["collision_3s_with"], r["collision_3s_without"],
    )  # fmt: skip
    if args.suite:
        run = AgentRun("without rescoring", "bench.rescoring:NoRescoringAgent", args.checkpoint)
        without, shipped, diff = drive_against(
            run, args.suite, args.out, args.with_rescoring, args.workers, args.threads
        )
        logger.info(
            "%s closed loop: DS %.2f (SR %.1f %%) without the rescoring, %.2f (SR %.1f %%) with it; "
            "without - with, paired by route: %+.2f [%.2f, %.2f] over %d routes",
            args.suite, without["DS"], without["SR"], shipped["DS"], shipped["SR"],
            diff.mean, diff.low, diff.high, diff.routes,
        )  # fmt: skip


if __name__ == "__main__":
    main()
