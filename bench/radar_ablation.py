"""Ablation: a C+R checkpoint with its radar points taken away at inference. Does the model use radar?

Open loop, on the training data's held-out episodes (the sequences `bench/results.py` evaluates): the
validation metrics with the radar points and without them (every frame's radar replaced by the one
masked placeholder the agent gets when no radar returns), and how far the chosen plan moves when radar
is taken away (mean distance between the two plans' waypoints at 1, 2 and 3 s; share of frames whose
chosen mode changes), each model copy carrying its own temporal memory. With `--suite` it also drives
the suite in closed loop with `RadarBlindAgent` (`sparc-sim drive --agent
bench.radar_ablation:RadarBlindAgent`) and pairs the driving score by route against the same
checkpoint driven with radar (a run directory of `bench/results.py` or `bench/replicates.py`).

    python bench/radar_ablation.py --data DATA [--checkpoint FILE] [--sequences 24]
        [--suite dev10 --with-radar RUN_DIR --out OUT --workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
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
    Sample,
    SequenceRenderer,
    SequenceSampler,
    episode_files,
    split_episodes,
)
from agent.sparcad.inputs import without_radar  # noqa: E402
from agent.sparcad.model import SparcAdModel  # noqa: E402
from agent.sparcad.train import TrainConfig  # noqa: E402
from agent.sparcad.validation import VALIDATION_SEED, validate  # noqa: E402
from bench.results import CHECKPOINTS, AgentRun, drive_against, start_checkpoint_script  # noqa: E402
from sim.types import Observation, Plan  # noqa: E402

logger = logging.getLogger("bench.radar_ablation")
PLAN_STEP_S = 0.5
HORIZONS_S = (1.0, 2.0, 3.0)


class RadarBlindRenderer(SequenceRenderer):
    """The held-out samples as rendered, their radar taken away."""

    def render(self, *args, **kwargs) -> list[Sample]:
        return [
            dataclasses.replace(s, inputs=without_radar(s.inputs)) for s in super().render(*args, **kwargs)
        ]


class RadarBlindAgent(SparcAdAgent):
    """A C+R checkpoint (the shipped one by default) that gets no radar points while it drives."""

    def __init__(self, checkpoint: str | Path = CHECKPOINTS / "sparcad_small.safetensors") -> None:
        super().__init__(checkpoint, radar=True, device="auto")

    def act(self, obs: Observation) -> Plan:
        empty = np.zeros((0, len(obs.radar_fields)))
        return super().act(dataclasses.replace(obs, radar_points=empty))


def plan_shift(
    model: SparcAdModel, blind: SparcAdModel, renderer: SequenceRenderer, cfg: TrainConfig
) -> dict[str, float]:
    """Mean distance (m) between the plans chosen with and without radar at each horizon, and the share
    of frames whose chosen (command, mode) differs, over the held-out sequences."""
    sampler = SequenceSampler(renderer.logs.standing, cfg.validation_length)
    distances, changed = [], []
    with torch.no_grad():
        for k in range(cfg.validation_sequences):
            samples = renderer.render(
                sampler.ref(cfg.seed + VALIDATION_SEED, k), cfg.validation_length, 1, with_depth=False
            )
            model.reset_memory()
            blind.reset_memory()
            for sample in samples:
                command = sample.inputs.command
                a = model.decode(model(sample.inputs, with_depth=False), command)[0]
                b = blind.decode(blind(without_radar(sample.inputs), with_depth=False), command)[0]
                distances.append(np.linalg.norm(a.waypoints - b.waypoints, axis=-1))
                c = int(command[0])
                changed.append(a.plan_scores[c].argmax() != b.plan_scores[c].argmax())
    distances = np.array(distances)
    shift = {f"plan_shift_{h:g}s": float(distances[:, round(h / PLAN_STEP_S) - 1].mean()) for h in HORIZONS_S}
    shift["mode_changed"] = float(np.mean(changed))
    shift["frames"] = float(len(changed))
    return shift


def open_loop(checkpoint: Path, data: Path, sequences: int) -> dict[str, dict[str, float]]:
    cfg = TrainConfig(data=str(data), validation_sequences=sequences)
    _, held_out = split_episodes(episode_files(data), cfg.validation_fraction)
    try:
        model, blind = (load_checkpoint(checkpoint)[0] for _ in range(2))
    except CheckpointError as exc:
        raise SystemExit(f"--checkpoint: {exc}") from None
    if not model.cfg.radar:
        raise SystemExit(f"--checkpoint {checkpoint}: config.radar is False; a C+R checkpoint is needed")
    model.eval()
    blind.eval()
    logs = LogCache(held_out)
    return {
        "with radar": validate(model, SequenceRenderer(model.cfg, logs), cfg),
        "radar taken away": validate(blind, RadarBlindRenderer(model.cfg, logs), cfg),
        "shift": plan_shift(model, blind, SequenceRenderer(model.cfg, logs), cfg),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=CHECKPOINTS / "sparcad_small.safetensors")
    parser.add_argument("--data", type=Path, required=True, help="a dataset written by sparc-sim collect")
    parser.add_argument("--sequences", type=int, default=24, help="held-out sequences (6 ticks each)")
    parser.add_argument("--suite", help="also drive this suite without radar")
    parser.add_argument("--with-radar", type=Path, help="the run directory of the same checkpoint with radar")
    parser.add_argument("--out", type=Path, help="where the closed-loop run without radar goes")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.suite and (args.with_radar is None or args.out is None):
        parser.error("--suite needs --with-radar RUN_DIR and --out DIR")
    start_checkpoint_script(args.checkpoint, args.sequences, args.threads)
    results = open_loop(args.checkpoint, args.data, args.sequences)
    names = ["det_mAP", "det_mAVE", "map_mAP", "plan_L2_1s", "plan_L2_2s", "plan_L2_3s", "plan_collision_3s"]
    logger.info("| inputs | %s |", " | ".join(names))
    logger.info("|---|%s", "---|" * len(names))
    for row in ("with radar", "radar taken away"):
        logger.info("| %s | %s |", row, " | ".join(f"{results[row][n]:.3f}" for n in names))
    shift = results["shift"]
    logger.info(
        "plan moved by taking radar away (mean over %d frames): %s; chosen mode changed in %.1f %% of frames",
        shift["frames"],
        ", ".join(f"{h:g} s {shift[f'plan_shift_{h:g}s']:.2f} m" for h in HORIZONS_S),
        100 * shift["mode_changed"],
    )
    if args.suite:
        run = AgentRun("C+R, radar taken away", "bench.radar_ablation:RadarBlindAgent", args.checkpoint)
        drive_against(
            run, args.suite, args.out, args.with_radar, args.workers, args.threads, "--with-radar", "radar"
        )


if __name__ == "__main__":
    main()
