"""Training SpaRC-AD (or its camera-only twin) on collected expert episodes: SparseDrive's two stages
and an optional planner stage.

Stage 1 (perception) trains detection, map and depth with the motion head not run; stage 2 trains
everything end to end, motion and planning included. An optional stage 3 (ours, `stage3_steps`) trains
the motion and planning head alone, with the rest frozen and in inference mode, so that planner steps
cost no backward pass through the encoders. Each stage has its own AdamW optimiser and cosine schedule
with linear warm-up, as SparseDrive's stage 2 starts a fresh schedule from the stage-1 weights.
One optimiser step is one frame of `batch` streams (`agent.sparcad.dataset`: sequences of consecutive
ticks, the temporal memory carried inside a sequence).

Resuming is exact: the run state (weights, optimiser moments, step, torch RNG, elapsed time) is written at
sequence boundaries, where the temporal memory is empty, and every sample is a pure function of the seed
and its sequence number. The state is a safetensors file with a JSON header (nothing is unpickled). At the
end the run writes an agent checkpoint (`agent.sparcad.checkpoint`, float16) with its provenance.

Files in the run directory: `state.safetensors` (resume), `anchors.safetensors` (k-means anchor tables),
`losses.jsonl`, `metrics.jsonl` (validation), `model.safetensors` (the agent checkpoint, rewritten at every
validation and at the end).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from agent.sparcad.anchors import kmeans_anchors, load_anchors, save_anchors
from agent.sparcad.checkpoint import Provenance, save_checkpoint, tensor_mismatch
from agent.sparcad.config import EGO_RADAR_LAYER, ModelConfig, get_config
from agent.sparcad.dataset import (
    LogCache,
    SequenceRenderer,
    SequenceSampler,
    batch_frame,
    episode_files,
    split_episodes,
)
from agent.sparcad.losses import compute_losses
from agent.sparcad.model import SparcAdModel
from agent.sparcad.validation import validate
from eval.results import atomic_path, atomic_write_text

logger = logging.getLogger(__name__)

STATE_FORMAT = "sparc-sim/train-state-1"
# Third entropy word of the ego-status draw. Not 0: SeedSequence pads entropy with zeros, so
# [seed, number, 0] would repeat the sequence's own draw [seed, number] (SequenceSampler.ref).
EGO_STATUS_STREAM = 1
PLANNER_PART = "motion_head"  # the submodule stage 3 trains


class TrainError(ValueError):
    """A training run that cannot start or resume; one line naming the file or option."""


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a run. Steps are optimiser steps (one frame of `batch` streams each); stage and
    validation boundaries fall on sequence boundaries, so step counts are multiples of `sequence_length`."""

    data: str
    config: str = "small"
    radar: bool = True
    ego_status: bool = True
    lead_head: bool = False
    ego_radar: bool = False
    seed: int = 0
    batch: int = 2
    sequence_length: int = 4
    frame_interval: int = 1
    stage1_steps: int = 300
    stage2_steps: int = 900
    # Planner steps with perception frozen: a quarter to a third of an end-to-end step's time here, so the
    # planner sees several times the frames in the same wall time (docs/training.md).
    stage3_steps: int = 0
    lr: float = 3e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 100
    # SparseDrive clips at 25 with a batch of 48; at a batch of 2 the median gradient norm is 60-100, and
    # 25 clipped every step, which left the planning head unlearnt after 600 steps (docs/training.md).
    grad_clip: float = 100.0
    # The expert stands in ~25 % of the ticks, nearly always planning to stay; at full weight the
    # planner learnt to stay stopped once slow and never left a standstill in closed loop (docs/training.md).
    standing_weight: float = 0.1
    braking_weight: float = 1.0
    # The share of sequences whose planner is not shown the ego status, so that it must plan them from
    # what it sees; 0 shows it to every one (the recipe), and 1 would be --no-ego-status.
    ego_status_dropout: float = 0.0
    validation_fraction: float = 0.05
    validation_sequences: int = 12
    validation_length: int = 6
    epoch_steps: int = 300
    checkpoint_minutes: float = 5.0
    anchor_stride: int = 50

    def __post_init__(self) -> None:
        for name in ("batch", "sequence_length", "frame_interval", "validation_sequences", "anchor_stride"):
            if getattr(self, name) < 1:
                raise TrainError(f"--{name.replace('_', '-')} is {getattr(self, name)}: must be at least 1")
        for name in ("stage1_steps", "stage2_steps", "stage3_steps", "epoch_steps"):
            value = getattr(self, name)
            if value < 0 or value % self.sequence_length:
                raise TrainError(
                    f"--{name.replace('_', '-')} is {value}: must be a non-negative multiple of "
                    f"--sequence-length ({self.sequence_length})"
                )
        if self.seed < 0:
            raise TrainError(f"--seed is {self.seed}: must be at least 0")
        if self.stage1_steps + self.stage2_steps == 0:
            raise TrainError("--stage1-steps and --stage2-steps are both 0: nothing to train")
        if self.validation_length < 2:
            raise TrainError("--validation-length must be at least 2 (consistency compares frames)")
        if not 0.0 < self.standing_weight <= 1.0:
            raise TrainError(f"--standing-weight is {self.standing_weight}: allowed 0 < w <= 1")
        if not (math.isfinite(self.braking_weight) and self.braking_weight >= 1.0):
            raise TrainError(f"--braking-weight is {self.braking_weight}: allowed finite w >= 1")
        if not 0.0 <= self.ego_status_dropout < 1.0:
            raise TrainError(f"--ego-status-dropout is {self.ego_status_dropout}: allowed 0 <= p < 1")
        if self.ego_status_dropout and not self.ego_status:
            raise TrainError("--ego-status-dropout needs the ego status: it cannot go with --no-ego-status")
        if not (math.isfinite(self.lr) and self.lr > 0.0):
            raise TrainError(f"--lr is {self.lr}: allowed finite lr > 0")
        if not 0.0 <= self.validation_fraction < 1.0:
            raise TrainError(f"--validation-fraction is {self.validation_fraction}: allowed 0 <= f < 1")

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_steps + self.stage3_steps

    def model_config(self) -> ModelConfig:
        base = get_config(self.config, self.radar)
        return dataclasses.replace(
            base,
            ego_status=self.ego_status,
            lead_head=self.lead_head,
            motion_ops=EGO_RADAR_LAYER if self.ego_radar else base.motion_ops,
        )

    def stage(self, step: int) -> int:
        if step < self.stage1_steps:
            return 1
        return 2 if step < self.stage1_steps + self.stage2_steps else 3

    def learning_rate(self, step: int) -> float:
        """Cosine from `lr` to 0 over each stage after a linear warm-up."""
        lengths = (self.stage1_steps, self.stage2_steps, self.stage3_steps)
        stage = self.stage(step)
        start, length = sum(lengths[: stage - 1]), lengths[stage - 1]
        k = step - start
        if k < self.warmup_steps:
            return self.lr * (k + 1) / self.warmup_steps
        span = max(length - self.warmup_steps, 1)
        return 0.5 * self.lr * (1 + math.cos(math.pi * (k - self.warmup_steps) / span))


def ego_status_shown(seed: int, number: int, dropout: float) -> bool:
    """Whether sequence `number` of a run with `seed` shows the planner the ego status. A pure function,
    so a resumed run hides the same sequences; drawn independently of the sequence's choice."""
    return bool(np.random.default_rng([seed, number, EGO_STATUS_STREAM]).random() >= dropout)


def set_stage(model: SparcAdModel, stage: int) -> None:
    """Training mode for `stage`: in stage 3 every part but the motion head is frozen and in inference
    mode (BatchNorm on its running statistics, as the agent drives); otherwise everything trains."""
    model.train()
    frozen = stage == 3
    for name, part in model.named_children():
        if name != PLANNER_PART:
            part.requires_grad_(not frozen)
            if frozen:
                part.eval()
                # The last end-to-end step's gradients would otherwise count in every later clip norm.
                for parameter in part.parameters():
                    parameter.grad = None


def make_optimizer(model: SparcAdModel, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the parameters that train; no weight decay on norms, biases and embeddings
    (one-dimensional parameters)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() > 1]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() <= 1]
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
    )


@dataclass
class RunState:
    step: int
    elapsed_s: float
    model: SparcAdModel
    optimizer: torch.optim.AdamW


def save_state(state: RunState, cfg: TrainConfig, path: Path) -> None:
    """Weights, AdamW moments and step counts, torch RNG, step and elapsed time; atomically."""
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in state.model.state_dict().items()}
    opt = state.optimizer.state_dict()
    steps: dict[str, float] = {}
    for index, slots in opt["state"].items():
        for key, value in slots.items():
            if key == "step":
                steps[str(index)] = float(value)
            else:
                tensors[f"optim.{index}.{key}"] = value.contiguous()
    tensors["rng.torch"] = torch.get_rng_state()
    metadata = {
        "format": STATE_FORMAT,
        "train_config": json.dumps(dataclasses.asdict(cfg), sort_keys=True),
        "step": str(state.step),
        "elapsed_s": repr(state.elapsed_s),
        "optim_steps": json.dumps(steps),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def load_state(
    path: Path, cfg: TrainConfig, model: SparcAdModel, optimizer_for: Callable[[int], torch.optim.AdamW]
) -> RunState:
    """Restore a run state into a freshly built model and into `optimizer_for(step)`, the optimiser for
    the saved step; TrainError on any mismatch."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != STATE_FORMAT:
                raise TrainError(f"{path}: format {meta.get('format')!r}, expected {STATE_FORMAT!r}")
            # A setting added after the run started has its default there.
            defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
            stored = {**defaults, **json.loads(meta["train_config"])}
            current = dataclasses.asdict(cfg)
            for key in sorted(set(stored) | set(current)):
                if stored.get(key) != current.get(key):
                    raise TrainError(
                        f"{path}: train setting '{key}' was {stored.get(key)!r}, now {current.get(key)!r}; "
                        "resume with the run's own settings"
                    )
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except TrainError:
        raise
    except Exception as exc:  # OSError, a bad header's JSON, or safetensors' own error type
        raise TrainError(f"{path}: not a readable training state ({exc})") from None
    weights = {k: v for k, v in tensors.items() if k.startswith("model.")}
    _check_shapes(path, weights, {f"model.{k}": v.shape for k, v in model.state_dict().items()})
    model.load_state_dict({k[len("model.") :]: v for k, v in weights.items()})
    try:
        step, elapsed_s = int(meta["step"]), float(meta["elapsed_s"])
        steps = {int(i): float(s) for i, s in json.loads(meta["optim_steps"]).items()}
    except KeyError as exc:
        raise TrainError(f"{path}: training state lacks the metadata {exc}") from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise TrainError(f"{path}: metadata step, elapsed_s or optim_steps is not a number ({exc})") from None
    optimizer = optimizer_for(step)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if any(not 0 <= i < len(params) for i in steps):
        raise TrainError(f"{path}: optim_steps names parameters beyond this run's {len(params)}")
    moment_shapes = {
        f"optim.{i}.{kind}": params[i].shape for i in steps for kind in ("exp_avg", "exp_avg_sq")
    }
    moments = {k: v for k, v in tensors.items() if k in moment_shapes}
    _check_shapes(path, moments, moment_shapes)
    opt = optimizer.state_dict()
    opt["state"] = {
        i: {
            "step": torch.tensor(s),
            "exp_avg": moments[f"optim.{i}.exp_avg"],
            "exp_avg_sq": moments[f"optim.{i}.exp_avg_sq"],
        }
        for i, s in steps.items()
    }
    optimizer.load_state_dict(opt)
    if "rng.torch" not in tensors:
        raise TrainError(f"{path}: tensor 'rng.torch' missing (the random state to resume from)")
    torch.set_rng_state(tensors["rng.torch"])
    return RunState(step, elapsed_s, model, optimizer)


def _check_shapes(path: Path, stored: dict[str, torch.Tensor], expected: dict[str, torch.Size]) -> None:
    """TrainError naming the first tensor of a saved state that is missing, extra or of the wrong shape."""
    mismatch = tensor_mismatch({k: v.shape for k, v in stored.items()}, expected)
    if mismatch is None:
        return
    name, kind = mismatch
    if kind == "missing":
        raise TrainError(f"{path}: tensor '{name}' missing; this run's model needs it")
    if kind == "extra":
        raise TrainError(f"{path}: tensor '{name}' is not part of this run's model")
    raise TrainError(
        f"{path}: tensor '{name}' has shape {list(stored[name].shape)}, "
        f"this run's model needs {list(expected[name])}"
    )


def _append_jsonl(path: Path, row: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row, sort_keys=True) + "\n")


def _truncate_jsonl(path: Path, step: int) -> None:
    """Drop rows written after the resumed step (the run repeats those steps), and a last row cut short
    by the kill that interrupted the run."""
    if not path.exists():
        return
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if row["step"] <= step:
            rows.append(line)
    atomic_write_text(path, "".join(row + "\n" for row in rows))


def _anchors(run: Path, train_files: list[Path], model_cfg: ModelConfig, cfg: TrainConfig, resume: bool):
    """The run's anchor tables: on resume the ones it computed, otherwise k-means afresh (so a fresh run
    never inherits tables that an interrupted run of other settings left in the folder)."""
    path = run / "anchors.safetensors"
    if resume and path.exists():
        try:
            tables = load_anchors(path)
        except ValueError as exc:
            raise TrainError(str(exc)) from None
        try:
            tables.check(model_cfg)
        except ValueError as exc:
            raise TrainError(f"anchor tables {path}: {exc}") from None
        return tables
    from agent.data import EpisodeLog

    logger.info("k-means anchors over every %d-th tick of %d episodes", cfg.anchor_stride, len(train_files))
    logs = [EpisodeLog.load(f) for f in train_files]
    tables = kmeans_anchors(logs, model_cfg, cfg.seed, cfg.anchor_stride)
    save_anchors(tables, path)
    return tables


Progress = Callable[[int, int, dict[str, float]], None]


def train(
    cfg: TrainConfig,
    run: Path,
    resume: bool = False,
    progress: Progress | None = None,
    stop_at_step: int | None = None,
    command: str | None = None,
) -> Path:
    """Train into `run`; returns the agent checkpoint written at the end. `stop_at_step` ends the run at
    that step after writing the state, as an interruption right after a checkpoint would."""
    run = Path(run)
    state_path = run / "state.safetensors"
    if state_path.exists() and not resume:
        raise TrainError(f"{run}: holds a run already (state.safetensors); pass --resume or another --out")
    if resume and not state_path.exists():
        raise TrainError(f"{run}: nothing to resume (no state.safetensors)")
    run.mkdir(parents=True, exist_ok=True)
    model_cfg = cfg.model_config()
    train_files, val_files = split_episodes(episode_files(Path(cfg.data)), cfg.validation_fraction)
    anchors = _anchors(run, train_files, model_cfg, cfg, resume)
    torch.manual_seed(cfg.seed)
    model = SparcAdModel(model_cfg, anchors)

    def optimizer_for_stage(stage: int) -> torch.optim.AdamW:
        set_stage(model, stage)
        return make_optimizer(model, cfg)

    if resume:
        # A state saved at step s holds the optimiser of the stage its last step (s - 1) was in.
        state = load_state(state_path, cfg, model, lambda s: optimizer_for_stage(cfg.stage(max(s - 1, 0))))
        logger.info("resuming %s at step %d", run, state.step)
    else:
        state = RunState(0, 0.0, model, optimizer_for_stage(cfg.stage(0)))
    optimizer = state.optimizer
    losses_path, metrics_path = run / "losses.jsonl", run / "metrics.jsonl"
    _truncate_jsonl(losses_path, state.step)
    _truncate_jsonl(metrics_path, state.step)

    logs = LogCache(train_files)
    renderer = SequenceRenderer(model_cfg, logs)
    val_renderer = SequenceRenderer(model_cfg, LogCache(val_files)) if val_files else None
    span = (cfg.sequence_length - 1) * cfg.frame_interval + 1
    sampler = SequenceSampler(logs.standing, span, cfg.standing_weight, logs.braking, cfg.braking_weight)
    provenance_command = command or " ".join(shlex.quote(a) for a in sys.argv)
    started = time.monotonic() - state.elapsed_s
    last_save = time.monotonic()
    streams: list = []
    known: torch.Tensor | None = None

    def elapsed() -> float:
        return time.monotonic() - started

    def checkpoint_model() -> Path:
        out = run / "model.safetensors"
        provenance = Provenance(
            data=str(cfg.data),
            command=provenance_command,
            seed=cfg.seed,
            steps=state.step,
            wall_time_s=round(elapsed(), 1),
        )
        save_checkpoint(model, out, provenance, half=True)
        return out

    while state.step < cfg.total_steps:
        step = state.step
        frame = step % cfg.sequence_length
        stage = cfg.stage(step)
        trains_depth = stage < 3  # stage 3 trains the planner alone
        if frame == 0:
            stage_starts = step > 0 and stage != cfg.stage(step - 1)
            boundary_due = step > 0 and (
                time.monotonic() - last_save >= cfg.checkpoint_minutes * 60 or stage_starts
            )
            if boundary_due:
                state.elapsed_s = elapsed()
                save_state(state, cfg, state_path)
                last_save = time.monotonic()
            if stop_at_step is not None and step >= stop_at_step:
                state.elapsed_s = elapsed()
                save_state(state, cfg, state_path)
                return state_path
            if stage_starts:
                state.optimizer = optimizer = optimizer_for_stage(stage)
            number = step // cfg.sequence_length
            numbers = range(number * cfg.batch, (number + 1) * cfg.batch)
            refs = [sampler.ref(cfg.seed, n) for n in numbers]
            streams = [
                renderer.render(ref, cfg.sequence_length, cfg.frame_interval, with_depth=trains_depth)
                for ref in refs
            ]
            if cfg.ego_status_dropout:
                known = torch.tensor([ego_status_shown(cfg.seed, n, cfg.ego_status_dropout) for n in numbers])
            model.reset_memory()
        inputs, targets = batch_frame(streams, frame)
        lr = cfg.learning_rate(step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        outputs = model(inputs, with_depth=trains_depth, with_motion=stage >= 2, ego_status_known=known)
        losses = compute_losses(outputs, inputs.command, targets, model_cfg)
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        state.step += 1
        values = {k: v.detach().item() for k, v in losses.items()}
        row = {"step": state.step, "stage": stage, "lr": lr, "grad_norm": grad_norm.item(), **values}
        _append_jsonl(losses_path, {**row, "elapsed_s": round(elapsed(), 2)})
        if progress is not None:
            progress(state.step, cfg.total_steps, {"stage": stage, **values})
        at_epoch = cfg.epoch_steps and state.step % cfg.epoch_steps == 0
        stage_ends = state.step == cfg.total_steps or cfg.stage(state.step) != stage
        if (at_epoch or stage_ends) and val_renderer is not None:
            metrics = validate(model, val_renderer, cfg, with_motion=stage >= 2)
            set_stage(model, stage)
            row = {"step": state.step, "stage": stage, "elapsed_s": round(elapsed(), 1), **metrics}
            _append_jsonl(metrics_path, row)
            logger.info("validation at step %d: %s", state.step, json.dumps(metrics, sort_keys=True))
            checkpoint_model()
    state.elapsed_s = elapsed()
    save_state(state, cfg, state_path)
    return checkpoint_model()
