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

`--calibrate PRECISION --out FILE` instead writes a copy of the checkpoint whose `score_threshold` is the
lowest at which the motion agents kept are still PRECISION true on the held-out frames (centres within
2 m of a labelled agent, matched greedily by score). SparseDrive's threshold (0.5; the checkpoints take 0.3)
was set for models trained for days; at this project's budget the thresholds this finds mostly lie
between 0.2 and 0.27 (docs/training.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.sparcad.agent import SparcAdAgent  # noqa: E402
from agent.sparcad.checkpoint import CheckpointError, CheckpointInfo, load_checkpoint, save_checkpoint  # noqa: E402
from agent.sparcad.dataset import (  # noqa: E402
    LogCache,
    SequenceRenderer,
    episode_files,
    split_episodes,
)
from agent.sparcad.det_head import X, Y  # noqa: E402
from agent.sparcad.model import SparcAdModel  # noqa: E402
from agent.sparcad.train import TrainConfig  # noqa: E402
from agent.sparcad.validation import held_out_frames, plan_metrics  # noqa: E402
from bench.results import CHECKPOINTS, AgentRun, drive_against, file_hash, start_checkpoint_script  # noqa: E402
from eval.openloop import greedy_match  # noqa: E402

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
    penalised, changed, truths, futures = [], [], [], []
    plans: dict[bool, list[np.ndarray]] = {True: [], False: []}
    for sample, outputs in held_out_frames(model, renderer, cfg):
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


def agent_scores(
    model: SparcAdModel, renderer: SequenceRenderer, cfg: TrainConfig
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per held-out frame, the scores of the motion agents (the detections the rescoring reads) and their
    centre distances to the labelled agents: (scores (K,) per frame, distances (K, N) per frame)."""
    scores, distances = [], []
    for sample, outputs in held_out_frames(model, renderer, cfg):
        index = outputs.motion.agent_index[0]
        scores.append(outputs.det.logits[-1][0].sigmoid().max(dim=-1).values[index].double().numpy())
        centres = outputs.det.anchors[-1][0][index][:, X : Y + 1].double().numpy()
        truth = sample.labels.boxes[:, X : Y + 1]
        distances.append(np.linalg.norm(centres[:, None] - truth[None], axis=-1))
    return scores, distances


def load_held_out(
    checkpoint: Path, data: Path, sequences: int
) -> tuple[SparcAdModel, CheckpointInfo, SequenceRenderer, TrainConfig]:
    """The checkpoint's model (eval mode) and a renderer of the dataset's held-out episodes, with the
    validation settings that pick `sequences` sequences from them."""
    cfg = TrainConfig(data=str(data), validation_sequences=sequences)
    _, held_out = split_episodes(episode_files(data), cfg.validation_fraction)
    try:
        model, info = load_checkpoint(checkpoint)
    except CheckpointError as exc:
        raise SystemExit(f"--checkpoint: {exc}") from None
    return model, info, SequenceRenderer(model.cfg, LogCache(held_out)), cfg


def precision_threshold(
    scores: list[np.ndarray], distances: list[np.ndarray], precision: float, match_distance: float = 2.0
) -> tuple[float, int, int]:
    """The lowest score threshold at which the agents kept (score above it) are still at least `precision`
    true, matched greedily by centre distance below `match_distance` (nuScenes' matching, classes pooled):
    (threshold, agents kept, of them true). The threshold lies halfway between the last score kept and the
    first dropped (taken as 0 when all are kept); it never cuts between equal scores, as `rescore_plans` keeps
    scores strictly above it. 1.0 keeps none when no cut is precise enough."""
    is_tp, frame, index, _ = greedy_match(distances, scores, match_distance)
    ordered = np.array([scores[f][i] for f, i in zip(frame, index, strict=True)], dtype=np.float32)
    true = np.cumsum(is_tp)
    at_cut = np.append(ordered[:-1] > ordered[1:], True)
    precise = np.nonzero(at_cut & (true / np.arange(1, len(true) + 1) >= precision))[0]
    if not len(precise):
        return 1.0, 0, 0
    last = int(precise.max())
    kept, dropped = ordered[last], ordered[last + 1] if last + 1 < len(ordered) else np.float32(0.0)
    # In the scores' own float32, so the comparison in rescore_plans falls the same side of it.
    threshold = np.float32((kept + dropped) / 2)
    if not dropped <= threshold < kept:
        threshold = dropped
    return float(threshold), last + 1, int(true[last])


def calibrate(checkpoint: Path, data: Path, sequences: int, precision: float, out: Path) -> None:
    """Write a copy of `checkpoint` whose config's score_threshold is `precision_threshold` on the
    held-out frames; weights, anchors and training provenance kept, the command extended by this one and
    the creation time renewed."""
    model, info, renderer, cfg = load_held_out(checkpoint, data, sequences)
    scores, distances = agent_scores(model, renderer, cfg)
    threshold, kept, true = precision_threshold(scores, distances, precision)
    logger.info(
        "precision %.2f: score threshold %.3f (was %.3f); %d agents kept over %d frames, %d of them true",
        precision, threshold, model.cfg.score_threshold, kept, len(scores), true,
    )  # fmt: skip
    model.cfg = dataclasses.replace(model.cfg, score_threshold=threshold)
    command = (
        f"{info.provenance.command}; python bench/rescoring.py --data {data} --checkpoint {checkpoint} "
        f"--sequences {sequences} --calibrate {precision:g} --out {out}"
    )
    save_checkpoint(model, out, dataclasses.replace(info.provenance, command=command, created=""), half=True)
    logger.info("wrote %s (%s)", out, file_hash(out))


def open_loop(checkpoint: Path, data: Path, sequences: int) -> dict[str, float]:
    model, _, renderer, cfg = load_held_out(checkpoint, data, sequences)
    return rescoring_activity(model, renderer, cfg)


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
    parser.add_argument(
        "--calibrate",
        type=float,
        metavar="PRECISION",
        help="instead: write to --out a copy of the checkpoint with the score threshold of this precision",
    )
    args = parser.parse_args(argv)
    if args.calibrate is not None and (args.out is None or not 0 < args.calibrate < 1):
        parser.error("--calibrate needs a precision between 0 and 1 and --out FILE")
    if args.calibrate is not None and args.suite:
        parser.error("--calibrate writes a checkpoint and drives nothing: drop --suite")
    if args.suite and (args.with_rescoring is None or args.out is None):
        parser.error("--suite needs --with-rescoring RUN_DIR and --out DIR")
    if args.sequences < 1:
        parser.error("--sequences must be at least 1")
    start_checkpoint_script(args.checkpoint, args.sequences, args.threads)
    if args.calibrate is not None:
        calibrate(args.checkpoint, args.data, args.sequences, args.calibrate, args.out)
        return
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
        drive_against(
            run,
            args.suite,
            args.out,
            args.with_rescoring,
            args.workers,
            args.threads,
            "--with-rescoring",
            "the rescoring",
        )


if __name__ == "__main__":
    main()
