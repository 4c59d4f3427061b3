"""Training samples from collected expert episodes, rendered on the fly.

An episode log (`agent.data.EpisodeLog`, docs/data.md) holds world states, not images: each sample is
rendered from the logged state with the same `SensorSuite` and rig the closed-loop agent uses
(`model_rig`), so the training images and radar are exactly what the model will see when it drives.

Training streams temporal sequences (Sparse4D v3's streaming training): a sequence is `length` consecutive
agent ticks `interval` ticks apart from one episode, rendered by one sensor suite whose radar accumulates
sweeps across the sequence; the model's temporal memory carries from frame to frame and is reset at the next
sequence. Which episode and tick a sequence starts at, and every random draw inside it, is a pure function
of (seed, sequence number), so a run that stops at a sequence boundary resumes exactly.

The expert stands still in about a quarter of the ticks (waiting for a gap, behind a blocked lane), almost
always with a plan that stays put; sequences starting there are drawn less often (`SequenceSampler`), so
"slow now, so stay slow" is not the cheapest thing for the planner to learn. Sequences starting where the
expert brakes (for a lead, a light, a turn) can be drawn more often: those are the ticks where the plan
departs from the ego's own speed, so only the scene explains them.

Episodes are split into training and held-out validation episodes by a hash of the episode id.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agent.data import EpisodeLog
from agent.sparcad.anchors import PLAN_DT, FrameLabels, frame_labels, lead_label, to_ego_frame
from agent.sparcad.config import ModelConfig
from agent.sparcad.inputs import Inputs, collate, observation_to_inputs
from agent.sparcad.losses import Targets
from sensors.observation import SensorSuite
from sensors.rig import Rig
from sim.types import AGENT_HZ, Command

logger = logging.getLogger(__name__)

PLAN_TICKS = int(round(PLAN_DT * AGENT_HZ))


class DataError(ValueError):
    """A dataset that cannot be trained on; one line naming the folder or file."""


def model_rig(cfg: ModelConfig) -> Rig:
    """The default (Bench2Drive) rig scaled to the config's image size, its radars accumulating
    `radar_sweeps` sweeps; no radars at all for a camera-only config."""
    base = Rig.default()
    height, width = base.image_size
    scale = cfg.image_size[0] / height
    if round(width * scale) != cfg.image_size[1]:
        raise ValueError(
            f"image size {cfg.image_size} is not a scaling of the default rig's {height}x{width}"
        )
    rig = base.scaled(scale, name=f"sparcad-{cfg.name}")
    if not cfg.radar:
        return rig.model_copy(update={"radars": ()})
    return rig.model_copy(
        update={"radar_model": rig.radar_model.model_copy(update={"sweeps": cfg.radar_sweeps})}
    )


def episode_files(data: Path) -> list[Path]:
    """The episode logs of a collected dataset folder (DATA/episodes/*.npz), sorted."""
    files = sorted((Path(data) / "episodes").glob("*.npz"))
    if not files:
        raise DataError(
            f"{data}: no episode logs under {Path(data) / 'episodes'} (collect with sparc-sim collect)"
        )
    return files


def validation_rank(episode_id: str) -> float:
    """A number in [0, 1) from a hash of the episode id (stable across machines); the episodes ranked
    below the validation fraction are held out."""
    digest = hashlib.sha256(episode_id.encode()).digest()
    return int.from_bytes(digest[:8], "little") / 2**64


def is_validation(episode_id: str, fraction: float) -> bool:
    return validation_rank(episode_id) < fraction


def split_episodes(files: list[Path], fraction: float) -> tuple[list[Path], list[Path]]:
    """(training, validation) episode files; the file stem is the episode id."""
    val = [f for f in files if is_validation(f.stem, fraction)]
    train = [f for f in files if not is_validation(f.stem, fraction)]
    if not train:
        raise DataError(f"validation fraction {fraction} leaves no training episodes of {len(files)}")
    return train, val


STANDING_SPEED = 1.0
"""m/s: below this the expert is standing."""
STANDING_PLAN_REACH = 2.0
"""m: a standing expert whose plan ends within this distance holds still for the plan's 3 s."""


def standing_ticks(speed: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """(T,) bool from speeds (T,) and expert plans (T, 6, 2): the expert stands and plans to stay."""
    return (speed < STANDING_SPEED) & (np.linalg.norm(plan[:, -1], axis=-1) < STANDING_PLAN_REACH)


BRAKING_DECELERATION = 1.0
"""m/s^2: a moving expert whose plan falls short of its speed by at least this mean deceleration brakes."""


def braking_ticks(speed: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """(T,) bool from speeds (T,) and expert plans (T, K, 2) at PLAN_DT: the expert moves and its plan ends
    short of where its speed would carry it by at least what a constant `BRAKING_DECELERATION` takes off
    over the plan's horizon t (reach < v t - a t^2 / 2). Below a t / 2 (1.5 m/s) no plan falls that
    short, so slow stops are not marked."""
    horizon = plan.shape[1] * PLAN_DT
    reach = np.linalg.norm(plan[:, -1], axis=-1)
    return (speed >= STANDING_SPEED) & (reach < speed * horizon - 0.5 * BRAKING_DECELERATION * horizon**2)


class LogCache:
    """Episode logs loaded on demand, the most recently used `size` kept in memory. `standing[e]` (T_e,)
    marks the ticks of episode e where the expert stands and plans to stay, `braking[e]` (T_e,) those
    where it brakes."""

    def __init__(self, files: list[Path], size: int = 16) -> None:
        self.files = files
        self.size = size
        self._logs: OrderedDict[int, EpisodeLog] = OrderedDict()
        marks = [self._tick_marks(f) for f in files]
        self.standing = [standing for standing, _ in marks]
        self.braking = [braking for _, braking in marks]
        self.lengths = np.array([len(s) for s in self.standing], dtype=np.int64)

    @staticmethod
    def _tick_marks(path: Path) -> tuple[np.ndarray, np.ndarray]:
        try:
            with np.load(path, allow_pickle=False) as z:
                speed, plan = z["ego"][:, 3], z["plan"]
                return standing_ticks(speed, plan), braking_ticks(speed, plan)
        except (OSError, ValueError, KeyError, IndexError) as exc:
            raise DataError(f"{path}: not a readable episode log ({exc})") from None

    def get(self, index: int) -> EpisodeLog:
        if index in self._logs:
            self._logs.move_to_end(index)
            return self._logs[index]
        log = EpisodeLog.load(self.files[index])
        self._logs[index] = log
        if len(self._logs) > self.size:
            self._logs.popitem(last=False)
        return log


@dataclass(frozen=True)
class SequenceRef:
    """Where one sequence comes from: episode index, first tick, and its seed."""

    episode: int
    start: int
    seed: int


class SequenceSampler:
    """Draws sequence starts: every tick t of an episode of T ticks with t + span < T (the sequence's
    `span` ticks and at least one more lie in the episode; the shipped checkpoints were trained with this
    rule, so it stays), with weight `standing_weight` where `standing` marks it, `braking_weight` where
    `braking` marks it and 1 elsewhere. `standing[e]` and `braking[e]` are (T_e,) bool; `braking=None`:
    no tick brakes."""

    def __init__(
        self,
        standing: list[np.ndarray],
        span: int,
        standing_weight: float = 1.0,
        braking: list[np.ndarray] | None = None,
        braking_weight: float = 1.0,
    ) -> None:
        if not 0.0 <= standing_weight <= 1.0:
            raise DataError(f"standing weight {standing_weight}: allowed 0 <= w <= 1")
        if not (math.isfinite(braking_weight) and braking_weight >= 1.0):
            raise DataError(f"braking weight {braking_weight}: allowed finite w >= 1")
        if braking is None:
            braking = [np.zeros(len(s), dtype=bool) for s in standing]
        if [len(b) for b in braking] != [len(s) for s in standing]:
            raise DataError("braking and standing marks differ in episode count or length")
        tick_weights = [
            np.where(s, standing_weight, 1.0) * np.where(b, braking_weight, 1.0)
            for s, b in zip(standing, braking, strict=True)
        ]
        starts = [w[: max(len(w) - span, 0)] for w in tick_weights]
        weights = np.concatenate(starts + [np.zeros(0)])
        self.episode_of = np.repeat(np.arange(len(starts)), [len(s) for s in starts])
        self.start_of = np.concatenate([np.arange(len(s)) for s in starts] + [np.zeros(0, dtype=np.int64)])
        self.cumulative = np.cumsum(weights)
        if not len(self.cumulative) or self.cumulative[-1] <= 0:
            raise DataError(f"no tick can start a sequence of {span} ticks with a non-zero weight")

    def ref(self, seed: int, number: int) -> SequenceRef:
        """Sequence `number` of a run with `seed`: a pure function of the two."""
        rng = np.random.default_rng([seed, number])
        k = int(np.searchsorted(self.cumulative, rng.random() * self.cumulative[-1], side="right"))
        k = min(k, len(self.cumulative) - 1)
        return SequenceRef(int(self.episode_of[k]), int(self.start_of[k]), int(rng.integers(0, 2**31)))


@dataclass(frozen=True)
class FutureBoxes:
    """Ground-truth agents along the plan's steps, ego frame of the sample: centres (N, T, 2), yaw (N, T),
    size (N, 2) length and width, mask (N, T) whether the agent exists at that step."""

    centres: np.ndarray
    yaw: np.ndarray
    size: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class Sample:
    """One rendered frame: model inputs and training targets (batches of one), the labels for metrics,
    the future agent boxes for the open-loop collision rate, and the ego pose (x, y, yaw) in the world."""

    inputs: Inputs
    targets: Targets
    labels: FrameLabels
    future: FutureBoxes
    pose: np.ndarray


def future_boxes(log: EpisodeLog, t: int, steps: int, radius: float) -> FutureBoxes:
    """Agents within `radius` of the ego at tick t, followed over `steps` plan steps (0.5 s)."""
    pose = log.ego[t, :3]
    valid = log.actor_valid[t]
    local = to_ego_frame(log.actor_xyz[t][valid, :2], pose)
    near = np.hypot(local[:, 0], local[:, 1]) <= radius
    ids = log.actor_id[t][valid][near]
    n = len(ids)
    centres, yaw = np.zeros((n, steps, 2)), np.zeros((n, steps))
    mask = np.zeros((n, steps), dtype=bool)
    for k in range(steps):
        later = t + (k + 1) * PLAN_TICKS
        if later >= len(log):
            break
        v = log.actor_valid[later]
        if not v.any():
            continue
        later_ids = log.actor_id[later][v]
        order = np.argsort(later_ids)
        pos = np.searchsorted(later_ids[order], ids)
        found = (pos < len(later_ids)) & (later_ids[order][np.minimum(pos, len(later_ids) - 1)] == ids)
        row = order[np.minimum(pos, len(later_ids) - 1)]
        centres[found, k] = to_ego_frame(log.actor_xyz[later][v][row[found], :2], pose)
        yaw[found, k] = log.actor_yaw[later][v][row[found]] - pose[2]
        mask[found, k] = True
    size = log.actor_lwh[t][valid][near][:, :2] if n else np.zeros((0, 2))
    return FutureBoxes(centres, yaw, size, mask)


def relative_pose(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """(4, 4) previous-ego-frame -> current-ego-frame transform from two world poses (x, y, yaw)."""

    def pose_matrix(p: np.ndarray) -> np.ndarray:
        c, s = np.cos(p[2]), np.sin(p[2])
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 3] = p[:2]
        return m

    return np.linalg.inv(pose_matrix(cur)) @ pose_matrix(prev)


def _targets(labels: FrameLabels, depth: np.ndarray | None) -> Targets:
    def f32(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    return Targets(
        boxes=[f32(labels.boxes)],
        labels=[torch.from_numpy(labels.kinds.astype(np.int64))],
        agent_future=[f32(labels.agent_future)],
        agent_future_mask=[torch.from_numpy(labels.agent_future_mask)],
        map_points=[f32(labels.map_points)],
        map_labels=[torch.from_numpy(labels.map_classes.astype(np.int64))],
        ego_future=f32(labels.ego_future)[None],
        ego_future_mask=torch.ones(1, len(labels.ego_future), dtype=torch.bool),
        depth=None if depth is None else torch.from_numpy(depth)[None],
        lead=f32(lead_label(labels.boxes))[None],
    )


class SequenceRenderer:
    """Renders sequences of samples with the model's rig; one sensor suite per recent episode (its ground
    and texture caches are what make a frame cheap), reset at every sequence."""

    def __init__(self, cfg: ModelConfig, logs: LogCache, suites: int = 4) -> None:
        self.cfg = cfg
        self.logs = logs
        self.rig = model_rig(cfg)
        self.suites = suites
        self._suites: OrderedDict[int, SensorSuite] = OrderedDict()

    def _suite(self, episode: int, log: EpisodeLog) -> SensorSuite:
        if episode in self._suites:
            self._suites.move_to_end(episode)
        else:
            self._suites[episode] = SensorSuite(self.rig, int(log.info.get("spec", {}).get("seed", 0)))
            if len(self._suites) > self.suites:
                self._suites.popitem(last=False)
        suite = self._suites[episode]
        suite.reset()
        return suite

    def render(self, ref: SequenceRef, length: int, interval: int, with_depth: bool = True) -> list[Sample]:
        log = self.logs.get(ref.episode)
        suite = self._suite(ref.episode, log)
        samples = []
        for i in range(length):
            t = min(ref.start + i * interval, len(log) - 1)
            world = log.world(t)
            rng = np.random.default_rng([ref.seed, i])
            obs = suite.observe(world, log.target_point[t], Command(int(log.command[t])), rng)
            if i == 0:
                prev2cur, continues, dt = np.eye(4), False, 0.0
            else:
                prev = min(ref.start + (i - 1) * interval, len(log) - 1)
                prev2cur = relative_pose(log.ego[prev, :3], log.ego[t, :3])
                continues, dt = True, float(log.time[t] - log.time[prev])
            inputs = observation_to_inputs(obs, self.cfg, prev2cur, continues, dt)
            labels = frame_labels(log, t, self.cfg)
            depth = suite.labels(world).depth if with_depth else None
            samples.append(
                Sample(
                    inputs=inputs,
                    targets=_targets(labels, depth),
                    labels=labels,
                    future=future_boxes(log, t, self.cfg.plan_steps, self.cfg.perception_range),
                    pose=log.ego[t, :3].copy(),
                )
            )
        return samples


def batch_targets(items: list[Targets]) -> Targets:
    """Targets of single samples into one batch."""
    return Targets(
        boxes=[t for item in items for t in item.boxes],
        labels=[t for item in items for t in item.labels],
        agent_future=[t for item in items for t in item.agent_future],
        agent_future_mask=[t for item in items for t in item.agent_future_mask],
        map_points=[t for item in items for t in item.map_points],
        map_labels=[t for item in items for t in item.map_labels],
        ego_future=torch.cat([item.ego_future for item in items]),
        ego_future_mask=torch.cat([item.ego_future_mask for item in items]),
        depth=None if items[0].depth is None else torch.cat([item.depth for item in items]),
        lead=None if items[0].lead is None else torch.cat([item.lead for item in items]),
    )


def batch_frame(streams: list[list[Sample]], i: int) -> tuple[Inputs, Targets]:
    """Frame i of every stream as one batch."""
    return collate([s[i].inputs for s in streams]), batch_targets([s[i].targets for s in streams])
