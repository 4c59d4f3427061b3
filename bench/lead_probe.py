"""Does the planner's ego query know where the lead actor is? A linear probe of its features.

For each checkpoint the ego query after the motion layers (`MotionOutput.ego`, what the plan modes are
scored from) is taken on `--train-sequences` sequences of the training episodes and on the held-out
sequences that validation draws at seed 0 (6 ticks each, temporal memory carried as when driving), the
same frames for every checkpoint. A ridge
regression from those features to the lead gap (`anchors.lead_label`: metres to the nearest actor ahead in
the ego's band, 40 when none) is fitted on the first and scored on the second, as mean absolute error
over all held-out frames and over those with a lead. References in the same table: the best constant (the
training frames' median), the same ridge probe of the ego status input alone (speed, accelerations, yaw
rate: how much of the gap the ego's own motion gives away, a standing ego being often behind something),
the checkpoint's own lead head where it has one, and a rule that reads no model, the nearest radar return
in the ego's band.

    python bench/lead_probe.py --data DATA --checkpoint CR.safetensors --checkpoint C.safetensors
    python bench/lead_probe.py --data DATA --pair CR1 C1 --pair CR2 C2 ...

With `--pair`s it also gives C+R - C of the ego-query probe's error over the pairs, with a 95 % t-interval.

(docs/training.md, "What the ego query knows".)
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.sparcad.anchors import EGO_FRONT, LEAD_HALF_WIDTH, LEAD_RANGE  # noqa: E402
from agent.sparcad.checkpoint import CheckpointError, load_checkpoint, read_info  # noqa: E402
from agent.sparcad.dataset import LogCache, Sample, SequenceRenderer, episode_files, split_episodes  # noqa: E402
from agent.sparcad.model import ModelOutput  # noqa: E402
from agent.sparcad.train import TrainConfig  # noqa: E402
from agent.sparcad.validation import VALIDATION_SEED, sequence_frames  # noqa: E402
from bench.results import file_hash, start_model_script  # noqa: E402
from eval.paired import paired_difference  # noqa: E402

logger = logging.getLogger("bench.lead_probe")

RIDGE_PENALTIES = (0.1, 1.0, 10.0, 100.0, 1000.0)
FOLDS = 5
PROBE_SEED = 4_242


@dataclass(frozen=True)
class ProbeFrames:
    """Per frame: ego features (N, C), the ego status input (N, 4), the lead label (N, 3), the lead head's
    output (N, 2) or None, the radar rule's gap (N,) or None, and which sequence each frame is from (N,)."""

    features: np.ndarray
    status: np.ndarray
    lead: np.ndarray
    head: np.ndarray | None
    radar_gap: np.ndarray | None
    sequence: np.ndarray


def radar_rule_gap(points: np.ndarray) -> float:
    """The gap to the nearest radar return (P, 7: x, y, ...; ego frame) in the ego's band ahead, as
    anchors.lead_label measures it for boxes; LEAD_RANGE when none."""
    x, y = points[:, 0], points[:, 1]
    gap = x - EGO_FRONT
    ahead = (gap > 0) & (np.abs(y) < LEAD_HALF_WIDTH) & (gap < LEAD_RANGE)
    return float(gap[ahead].min()) if ahead.any() else LEAD_RANGE


def ridge_fit(x: np.ndarray, y: np.ndarray, penalty: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standardised ridge regression: (mean, scale, weights with the intercept last)."""
    mean, scale = x.mean(0), x.std(0) + 1e-6
    z = np.column_stack([(x - mean) / scale, np.ones(len(x))])
    reg = penalty * np.eye(z.shape[1])
    reg[-1, -1] = 0.0
    return mean, scale, np.linalg.solve(z.T @ z + reg, z.T @ y)


def ridge_predict(model: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    mean, scale, w = model
    return np.column_stack([(x - mean) / scale, np.ones(len(x))]) @ w


def choose_penalty(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> float:
    """The ridge penalty with the lowest mean absolute error over folds of whole sequences (two sequences
    from one episode may fall in different folds; the held-out score does not depend on the folds)."""
    fold = groups % FOLDS
    errors = []
    for penalty in RIDGE_PENALTIES:
        err = [
            np.abs(ridge_predict(ridge_fit(x[fold != k], y[fold != k], penalty), x[fold == k]) - y[fold == k])
            for k in range(FOLDS)
            if (fold == k).any() and (fold != k).any()
        ]
        errors.append(np.concatenate(err).mean())
    return RIDGE_PENALTIES[int(np.argmin(errors))]


def probe_frames(frames: Iterable[tuple[int, Sample, ModelOutput]]) -> ProbeFrames:
    """What the probe reads from each frame of `validation.sequence_frames`."""
    features, status, leads, heads, radar, sequence = [], [], [], [], [], []
    for k, sample, outputs in frames:
        motion = outputs.motion
        features.append(motion.ego[0].numpy())
        status.append(sample.inputs.ego_status[0].numpy())
        leads.append(sample.targets.lead[0].numpy())
        if motion.lead is not None:
            heads.append(motion.lead[0].numpy())
        if sample.inputs.radar is not None:
            radar.append(radar_rule_gap(sample.inputs.radar[0][sample.inputs.radar_mask[0]].numpy()))
        sequence.append(k)
    return ProbeFrames(
        features=np.array(features),
        status=np.array(status),
        lead=np.array(leads),
        head=np.array(heads) if heads else None,
        radar_gap=np.array(radar) if radar else None,
        sequence=np.array(sequence),
    )


def mae(pred: np.ndarray, truth: np.ndarray, lead: np.ndarray) -> tuple[float, float]:
    """Mean absolute gap error over all frames and over those with a lead."""
    err = np.abs(pred - truth)
    present = lead[:, 2] > 0
    return float(err.mean()), float(err[present].mean()) if present.any() else float("nan")


def probe(checkpoint: Path, data: Path, train_sequences: int, held_out_sequences: int) -> dict[str, object]:
    cfg = TrainConfig(data=str(data))
    train_files, held_out = split_episodes(episode_files(data), cfg.validation_fraction)
    try:
        model = load_checkpoint(checkpoint)[0]
    except CheckpointError as exc:
        raise SystemExit(f"--checkpoint: {exc}") from None
    length = cfg.validation_length
    train_renderer = SequenceRenderer(model.cfg, LogCache(train_files))
    held_renderer = SequenceRenderer(model.cfg, LogCache(held_out))
    fit = probe_frames(sequence_frames(model, train_renderer, PROBE_SEED, train_sequences, length))
    test = probe_frames(
        sequence_frames(model, held_renderer, cfg.seed + VALIDATION_SEED, held_out_sequences, length)
    )
    truth = test.lead[:, 0]

    def linear_probe(train_x: np.ndarray, test_x: np.ndarray) -> tuple[float, np.ndarray]:
        penalty = choose_penalty(train_x, fit.lead[:, 0], fit.sequence)
        return penalty, ridge_predict(ridge_fit(train_x, fit.lead[:, 0], penalty), test_x)

    penalty, from_ego = linear_probe(fit.features, test.features)
    _, from_status = linear_probe(fit.status, test.status)
    row: dict[str, object] = {
        "checkpoint": file_hash(checkpoint),
        "radar": model.cfg.radar,
        "frames": [len(fit.lead), len(test.lead)],
        "leads_held_out": int((test.lead[:, 2] > 0).sum()),
        "penalty": penalty,
        "constant": mae(np.full_like(truth, np.median(fit.lead[:, 0])), truth, test.lead),
        "ego_probe": mae(from_ego, truth, test.lead),
        "status_probe": mae(from_status, truth, test.lead),
    }
    if test.head is not None:
        row["lead_head"] = mae(test.head[:, 0], truth, test.lead)
    if test.radar_gap is not None:
        row["radar_rule"] = mae(test.radar_gap, truth, test.lead)
    return row


def _cell(value: tuple[float, float] | None) -> str:
    return "-" if value is None else f"{value[0]:.2f} / {value[1]:.2f}"


def markdown(rows: list[dict[str, object]]) -> str:
    lines = [
        "| checkpoint | radar | constant | linear probe of the ego status | linear probe of the ego query | "
        "its lead head | nearest radar return in the band |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        cells = " | ".join(
            _cell(row.get(k)) for k in ("constant", "status_probe", "ego_probe", "lead_head", "radar_rule")
        )
        lines.append(f"| {row['checkpoint']} | {'C+R' if row['radar'] else 'C'} | {cells} |")
    return "\n".join(lines)


def pair_summary(rows: list[dict[str, object]]) -> dict[str, float] | None:
    """C+R - C of the ego-query probe's error (all frames) over rows given as (C+R, C) pairs in order."""
    if len(rows) < 4:
        return None
    radar = {str(i): rows[2 * i]["ego_probe"][0] for i in range(len(rows) // 2)}
    camera = {str(i): rows[2 * i + 1]["ego_probe"][0] for i in range(len(rows) // 2)}
    difference = paired_difference(radar, camera)
    return {
        "pairs": difference.routes,
        "radar_mean": float(np.mean(list(radar.values()))),
        "camera_mean": float(np.mean(list(camera.values()))),
        "mean": difference.mean,
        "low": difference.low,
        "high": difference.high,
        "radar_lower": difference.second_higher,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a dataset written by sparc-sim collect")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[], help="repeatable")
    parser.add_argument(
        "--pair", type=Path, nargs=2, action="append", default=[], metavar=("CR", "C"), help="repeatable"
    )
    parser.add_argument("--train-sequences", type=int, default=60, help="training sequences for the fit")
    parser.add_argument("--sequences", type=int, default=24, help="held-out sequences (6 ticks each)")
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    if bool(args.checkpoint) == bool(args.pair):
        parser.error("give either --checkpoint FILE (repeatable) or --pair CR C (repeatable)")
    for radar, camera in args.pair:
        for path, wanted in ((radar, True), (camera, False)):
            try:
                read_info(path, radar=wanted)
            except CheckpointError as exc:
                parser.error(f"--pair CR C: {exc}")
    start_model_script(1)
    rows = []
    for checkpoint in args.checkpoint or [path for pair in args.pair for path in pair]:
        rows.append(probe(checkpoint, args.data, args.train_sequences, args.sequences))
        logger.info("%s: %s", checkpoint, json.dumps(rows[-1]))
    logger.info("gap MAE in metres, all held-out frames / frames with a lead:\n%s", markdown(rows))
    summary = pair_summary(rows) if args.pair else None
    if summary:
        logger.info(
            "ego-query probe, C+R - C over %d pairs: %+.2f m [%+.2f, %+.2f] (C+R %.2f, C %.2f, C+R lower %d)",
            summary["pairs"],
            summary["mean"],
            summary["low"],
            summary["high"],
            summary["radar_mean"],
            summary["camera_mean"],
            summary["radar_lower"],
        )
    if args.out:
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"rows": rows, "pairs": summary}, indent=2) + "\n")
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
