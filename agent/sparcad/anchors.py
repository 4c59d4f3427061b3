"""Anchor tables: detection boxes, map polylines, agent-motion modes and ego-plan modes.

SparseDrive initialises its anchors by k-means on the training labels (box centres, map polylines, agent
futures in each agent's own frame, ego futures per command). `kmeans_anchors` does the same from collected
expert episodes (`agent.data.EpisodeLog`, docs/data.md): `frame_labels` turns a logged tick into ego-frame
labels the way the sensor suite's `labels` does, without rendering. Without data, `default_anchors` gives
deterministic tables of the right shapes (a sunflower spiral of boxes over the perception disc, straight
lines, constant-speed and constant-curvature modes).

    python -m agent.sparcad.anchors DATA [DATA/episodes/x.npz ...] --config small --out anchors.safetensors
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from scipy.cluster.vq import kmeans2

from agent.data import EpisodeLog
from agent.sparcad.config import ModelConfig, get_config
from agent.sparcad.det_head import COS, SIN, VX, L, W, X, Y, Z, box_size_log, encode_boxes
from agent.sparcad.inputs import COMMAND_INDEX
from sensors.observation import map_polyline_labels
from sim.types import AGENT_HZ, EGO_LWH, EGO_REAR_AXLE_TO_CENTRE, Command

logger = logging.getLogger(__name__)

# The planner's commands: SparseDrive's nuScenes order.
COMMANDS = ("right", "left", "straight")
PLAN_DT = 0.5
MAP_HALF_LENGTH = 30.0
MAP_HALF_WIDTH = 15.0


@dataclass(frozen=True)
class AnchorTables:
    """det (N_d, 11); map (N_m, P, 2); motion (modes, T_f, 2) in the agent's frame; plan (3, modes, T_p, 2)
    in the ego frame; source says where they came from."""

    det: np.ndarray
    map: np.ndarray
    motion: np.ndarray
    plan: np.ndarray
    source: str

    def check(self, cfg: ModelConfig) -> None:
        shapes = {
            "det": (cfg.num_det_anchors, 11),
            "map": (cfg.num_map_anchors, cfg.map_points, 2),
            "motion": (cfg.forecast_modes, cfg.forecast_steps, 2),
            "plan": (cfg.num_commands, cfg.plan_modes, cfg.plan_steps, 2),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"anchor table '{name}' has shape {getattr(self, name).shape}, expected {shape}"
                )


def _modes(speeds: np.ndarray, curvatures: np.ndarray, steps: int) -> np.ndarray:
    """(K, steps, 2) trajectories at constant speed and curvature from the origin heading +x."""
    t = np.arange(1, steps + 1) * PLAN_DT
    s = speeds[:, None] * t[None]
    k = curvatures[:, None]
    safe = np.where(np.abs(k) < 1e-6, 1.0, k)
    x = np.where(np.abs(k) < 1e-6, s, np.sin(s * safe) / safe)
    y = np.where(np.abs(k) < 1e-6, 0.0, (1 - np.cos(s * safe)) / safe)
    return np.stack([x, y], axis=-1)


def default_anchors(cfg: ModelConfig) -> AnchorTables:
    """Deterministic anchor tables for an untrained model."""
    n = cfg.num_det_anchors
    golden = np.pi * (3 - np.sqrt(5))
    radius = cfg.perception_range * np.sqrt((np.arange(n) + 0.5) / n)
    theta = np.arange(n) * golden
    det = np.zeros((n, 11))
    det[:, X], det[:, Y], det[:, Z] = radius * np.cos(theta), radius * np.sin(theta), 0.75
    det[:, 3:6] = box_size_log(np.array([[4.6, 1.9, 1.5]]))
    det[:, COS] = 1.0

    m, p = cfg.num_map_anchors, cfg.map_points
    half = m // 2
    u = np.linspace(-1.0, 1.0, p)
    lines = np.zeros((m, p, 2))
    lines[:half, :, 0] = u * MAP_HALF_LENGTH
    lines[:half, :, 1] = np.linspace(-MAP_HALF_WIDTH, MAP_HALF_WIDTH, half)[:, None]
    lines[half:, :, 0] = np.linspace(-MAP_HALF_LENGTH, MAP_HALF_LENGTH, m - half)[:, None]
    lines[half:, :, 1] = u * MAP_HALF_WIDTH

    k = cfg.forecast_modes
    speeds = np.linspace(0.5, 15.0, k)
    curv = np.tile([0.0, 0.03, -0.03], k // 3 + 1)[:k]
    motion = _modes(speeds, curv, cfg.forecast_steps)

    plan_speeds = np.linspace(1.0, 12.0, cfg.plan_modes)
    # Turns at most a quarter circle over the horizon, no tighter than a 10 m radius.
    turn = np.minimum(0.1, (np.pi / 2) / (plan_speeds * cfg.plan_steps * PLAN_DT))
    plan = np.stack([_modes(plan_speeds, sign * turn, cfg.plan_steps) for sign in (-1.0, 1.0, 0.0)])
    return AnchorTables(det=det, map=lines, motion=motion, plan=plan, source="default")


def _cluster(samples: np.ndarray, k: int, fallback: np.ndarray, seed: int, what: str) -> np.ndarray:
    """k-means++ centres of the distinct samples (S, D) (consecutive frames repeat the same map lines);
    with fewer distinct samples than k, those samples and then the fallback rows."""
    distinct = np.unique(np.round(samples, 2), axis=0) if len(samples) else samples
    if len(distinct) <= k:
        logger.warning(
            "%d distinct %s samples for %d anchors: the rest stay at their defaults", len(distinct), what, k
        )
        return np.concatenate([distinct, fallback[len(distinct) :]])
    centres, _ = kmeans2(distinct, k, minit="++", seed=np.random.default_rng(seed))
    return centres


@dataclass(frozen=True)
class FrameLabels:
    """One logged tick's labels, ego frame: boxes (N, 11) (det_head.encode_boxes), kinds (N,),
    agent_future (N, T_f, 2) offsets of each box centre from where it is now, agent_future_mask (N, T_f),
    map_points (M, P, 2), map_classes (M,), ego_future (T_p, 2) the expert's plan, command (0 right,
    1 left, 2 straight)."""

    boxes: np.ndarray
    kinds: np.ndarray
    agent_future: np.ndarray
    agent_future_mask: np.ndarray
    map_points: np.ndarray
    map_classes: np.ndarray
    ego_future: np.ndarray
    command: int


def to_ego_frame(xy: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """World points (..., 2) in the ego frame of pose ego (x, y, yaw, ...)."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    d = xy - ego[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def frame_labels(log: EpisodeLog, t: int, cfg: ModelConfig) -> FrameLabels:
    """Labels of tick t: actors within the perception range, map lines in the 60 x 30 m region."""
    ego = log.ego[t]
    valid = log.actor_valid[t]
    ids, xyz = log.actor_id[t][valid], log.actor_xyz[t][valid]
    local = to_ego_frame(xyz[:, :2], ego)
    near = np.hypot(local[:, 0], local[:, 1]) <= cfg.perception_range
    c, s = np.cos(ego[2]), np.sin(ego[2])
    vel = log.actor_velocity[t][valid]
    boxes = encode_boxes(
        np.column_stack([local, xyz[:, 2]])[near],
        log.actor_lwh[t][valid][near],
        (log.actor_yaw[t][valid] - ego[2])[near],
        np.column_stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]])[near],
    )
    steps = int(round(PLAN_DT * AGENT_HZ))
    future = np.zeros((int(near.sum()), cfg.forecast_steps, 2))
    future_mask = np.zeros(future.shape[:2], dtype=bool)
    for k in range(cfg.forecast_steps):
        later = t + (k + 1) * steps
        if later >= len(log):
            break
        later_valid = log.actor_valid[later]
        position = dict(
            zip(log.actor_id[later][later_valid].tolist(), log.actor_xyz[later][later_valid, :2], strict=True)
        )
        for i, actor in enumerate(ids[near].tolist()):
            if actor in position:
                future[i, k] = to_ego_frame(position[actor], ego) - local[near][i]
                future_mask[i, k] = True
    lines, classes = map_polyline_labels(
        log.map, ego[0], ego[1], ego[2], MAP_HALF_LENGTH, MAP_HALF_WIDTH, cfg.map_points
    )
    return FrameLabels(
        boxes=boxes,
        kinds=log.actor_kind[t][valid][near].astype(np.int64),
        agent_future=future,
        agent_future_mask=future_mask,
        map_points=lines,
        map_classes=classes,
        ego_future=np.asarray(log.plan[t], dtype=np.float64),
        command=COMMAND_INDEX[Command(int(log.command[t]))],
    )


# Beyond 40 m an actor ahead hardly shapes a 3 s plan at the routes' speeds; inside the perception range.
LEAD_RANGE = 40.0
# The ego's half width plus half a metre: an actor whose box reaches into this band is in the ego's way.
LEAD_HALF_WIDTH = EGO_LWH[1] / 2 + 0.5
EGO_FRONT = EGO_REAR_AXLE_TO_CENTRE + EGO_LWH[0] / 2


def lead_label(boxes: np.ndarray) -> np.ndarray:
    """(3,) the lead actor of encoded ego-frame boxes (N, 11): gap (m) from the ego's front to the nearest
    point of the nearest box ahead whose extent reaches within LEAD_HALF_WIDTH of the ego's axis, capped
    at LEAD_RANGE; that actor's speed along the ego's heading (m/s, 0 when none); 1 if there is one.

    "Ahead in the lane" is the straight band along the ego's heading: on a bend it misses a lead beyond the
    curve, the price of a label that needs no lane matching.
    """
    width, length = np.exp(boxes[:, W]), np.exp(boxes[:, L])
    sin, cos = np.abs(boxes[:, SIN]), np.abs(boxes[:, COS])
    half_x = (length * cos + width * sin) / 2
    half_y = (length * sin + width * cos) / 2
    rear = boxes[:, X] - half_x - EGO_FRONT
    ahead = (boxes[:, X] > EGO_FRONT) & (np.abs(boxes[:, Y]) - half_y < LEAD_HALF_WIDTH) & (rear < LEAD_RANGE)
    if not ahead.any():
        return np.array([LEAD_RANGE, 0.0, 0.0])
    nearest = np.flatnonzero(ahead)[np.argmin(rear[ahead])]
    return np.array([max(rear[nearest], 0.0), boxes[nearest, VX], 1.0])


def kmeans_anchors(logs: list[EpisodeLog], cfg: ModelConfig, seed: int = 0, stride: int = 5) -> AnchorTables:
    """Anchor tables by k-means on the labels of every `stride`-th tick of the episodes."""
    base = default_anchors(cfg)
    boxes, lines, motion, plans = [], [], [], {c: [] for c in range(cfg.num_commands)}
    ticks = 0
    for log in logs:
        for t in range(0, len(log), stride):
            labels = frame_labels(log, t, cfg)
            ticks += 1
            boxes.append(labels.boxes)
            lines.append(labels.map_points)
            full = labels.agent_future_mask.all(axis=1)
            if full.any():
                yaw = np.arctan2(labels.boxes[full, SIN], labels.boxes[full, COS])
                c, s = np.cos(-yaw)[:, None], np.sin(-yaw)[:, None]
                f = labels.agent_future[full]
                motion.append(
                    np.stack([c * f[..., 0] - s * f[..., 1], s * f[..., 0] + c * f[..., 1]], axis=-1)
                )
            plans[labels.command].append(labels.ego_future)
    boxes_all = np.concatenate(boxes) if boxes else np.zeros((0, 11))
    det = base.det.copy()
    det[:, :3] = _cluster(boxes_all[:, :3], cfg.num_det_anchors, base.det[:, :3], seed, "box")
    if len(boxes_all):
        det[:, 3:6] = boxes_all[:, 3:6].mean(axis=0)
    lines_all = np.concatenate(lines) if lines else np.zeros((0, cfg.map_points, 2))
    flat = base.map.reshape(len(base.map), -1)
    map_table = _cluster(lines_all.reshape(-1, flat.shape[1]), cfg.num_map_anchors, flat, seed, "polyline")
    motion_all = np.concatenate(motion) if motion else np.zeros((0, cfg.forecast_steps, 2))
    motion_flat = base.motion.reshape(len(base.motion), -1)
    motion_table = _cluster(
        motion_all.reshape(-1, motion_flat.shape[1]), cfg.forecast_modes, motion_flat, seed, "motion"
    )
    plan_table = np.stack(
        [
            _cluster(
                np.array(plans[c]).reshape(-1, cfg.plan_steps * 2),
                cfg.plan_modes,
                base.plan[c].reshape(cfg.plan_modes, -1),
                seed,
                f"{COMMANDS[c]} plan",
            )
            for c in range(cfg.num_commands)
        ]
    )
    source = f"kmeans over {ticks} ticks of {len(logs)} episodes (seed {seed})"
    return AnchorTables(
        det=det,
        map=map_table.reshape(base.map.shape),
        motion=motion_table.reshape(base.motion.shape),
        plan=plan_table.reshape(base.plan.shape),
        source=source,
    )


TABLES = ("det", "map", "motion", "plan")


def save_anchors(tables: AnchorTables, path: Path) -> None:
    tensors = {
        name: torch.from_numpy(np.ascontiguousarray(getattr(tables, name), dtype=np.float32))
        for name in TABLES
    }
    save_file(tensors, str(path), metadata={"source": tables.source})


def load_anchors(path: str | Path) -> AnchorTables:
    """Anchor tables written by `save_anchors` (safetensors; nothing is unpickled). ValueError, one line
    naming the file, for a file that is not such tables."""
    try:
        with safe_open(str(path), framework="np") as f:
            stored = set(f.keys())
            source = (f.metadata() or {}).get("source", str(path))
            arrays = {name: f.get_tensor(name).astype(np.float64) for name in TABLES if name in stored}
    except Exception as exc:  # OSError, or safetensors' own error type for a damaged file
        raise ValueError(f"anchor tables {path}: not a readable safetensors file ({exc})") from None
    missing = [name for name in TABLES if name not in arrays]
    if missing:
        raise ValueError(f"anchor tables {path}: table '{missing[0]}' missing (needs {', '.join(TABLES)})")
    return AnchorTables(source=source, **arrays)


def _episode_files(paths: list[str]) -> list[Path]:
    files: list[Path] = []
    for p in map(Path, paths):
        files.extend(sorted((p / "episodes").glob("*.npz")) if p.is_dir() else [p])
    return files


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="k-means anchor tables from collected expert episodes")
    parser.add_argument(
        "data", nargs="+", help="collected data folders (DATA/episodes/*.npz) or episode files"
    )
    parser.add_argument("--config", default="small", help="model config name (small, paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stride", type=int, default=5, help="use every n-th agent tick")
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = get_config(args.config)
    logs = [EpisodeLog.load(path) for path in _episode_files(args.data)]
    tables = kmeans_anchors(logs, cfg, args.seed, args.stride)
    save_anchors(tables, args.out)
    logger.info("%s", json.dumps({"out": str(args.out), "source": tables.source}))


if __name__ == "__main__":
    main()
