"""Benchmark: latency of one SparcAdAgent step, `small` and `paper`, radar on and off, on this CPU.

A step is `agent.act(observation)`: tensors from the Observation, the model, the decoding into a Plan.
The observations are synthetic but of the real shapes (six cameras at the config's resolution, radar
points as a rig of five radars returns them over the config's sweeps) and consecutive in time, so the
temporal queues are in use. Camera-only and radar steps alternate, so on a shared machine both meet the
same load; the table gives the median and the fastest step. Radar's share is the geometric mean of the
per-step ratios, each radar step against the camera-only step beside it (so the two met the same phase of
a machine whose speed drifts; which of the two runs first alternates, so a drift within a pair cancels),
with a 95 % t-interval over the steps (taken as independent, which neighbouring steps are not quite).
FLOPs are counted on a step with the temporal queue in use, with torch's FlopCounterMode (convolutions,
matrix products, attention; not the gathers and element-wise work), and
the achieved rate is set against a large float32 matrix product timed in the same run, the machine's
practical peak.

    python bench/agent.py [--threads 2] [--steps 40] [--configs small,paper]

Goal (issue 4): `small` at most 100 ms per step with radar, radar adding at most 25 % to camera-only.
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.base import RouteInfo  # noqa: E402
from agent.sparcad.agent import SparcAdAgent  # noqa: E402
from agent.sparcad.checkpoint import Provenance, save_checkpoint  # noqa: E402
from agent.sparcad.config import ModelConfig, get_config  # noqa: E402
from agent.sparcad.inputs import observation_to_inputs  # noqa: E402
from agent.sparcad.model import SparcAdModel  # noqa: E402
from bench.machine import describe  # noqa: E402
from eval.paired import PairedDifference, paired_difference  # noqa: E402
from sensors.radar import RADAR_FIELDS  # noqa: E402
from sensors.rig import Rig  # noqa: E402
from sim.types import Command, Observation  # noqa: E402

logger = logging.getLogger("bench.agent")
POINTS_PER_SWEEP = 70  # five radars together, as the smoke routes give (about 200 over 3 sweeps)
GOAL_MS, GOAL_SHARE = 100.0, 0.25  # issue 4: `small` with radar, and radar's share of the camera-only step


def matmul_peak(n: int = 2048, repeats: int = 10) -> float:
    """GFLOP/s of an n x n float32 matrix product (best of `repeats`)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def observation(cfg: ModelConfig, rig: Rig, step: int, rng: np.random.Generator) -> Observation:
    height, width = cfg.image_size
    points = np.zeros((POINTS_PER_SWEEP * cfg.radar_sweeps, len(RADAR_FIELDS)))
    fields = {name: i for i, name in enumerate(RADAR_FIELDS)}
    radius, angle = rng.uniform(2, 80, len(points)), rng.uniform(-np.pi, np.pi, len(points))
    points[:, fields["x"]], points[:, fields["y"]] = radius * np.cos(angle), radius * np.sin(angle)
    points[:, fields["z"]] = 0.5
    points[:, fields["rcs"]] = rng.normal(5, 5, len(points))
    points[:, fields["vx_comp"]] = rng.normal(0, 3, len(points))
    points[:, fields["time_offset"]] = rng.integers(0, cfg.radar_sweeps, len(points)) / 13.0
    return Observation(
        timestamp=0.1 * step,
        speed=8.0,
        imu=np.array([0.0, 0.0, 0.01]),
        command=Command.LANE_FOLLOW,
        target_point=np.array([12.0, 0.0]),
        images=rng.integers(0, 256, (6, height, width, 3), dtype=np.uint8),
        cam_intrinsics=rig.intrinsics,
        cam2ego=rig.cam2ego,
        radar_points=points,
        radar_fields=RADAR_FIELDS,
    )


def agent_for(cfg: ModelConfig, folder: Path) -> SparcAdAgent:
    """An agent loading an untrained checkpoint of `cfg` (the agent's own loading path)."""
    torch.manual_seed(0)
    path = folder / f"{cfg.name}-{cfg.radar}.safetensors"
    save_checkpoint(SparcAdModel(cfg), path, Provenance("none", "bench/agent.py", 0, 0, 0.0))
    return SparcAdAgent(path, radar=cfg.radar)


def radar_share(camera_s: list[float], radar_s: list[float]) -> PairedDifference:
    """Step times (s) of camera-only and radar steps taken in turn -> the log of their per-step ratio,
    radar over camera-only: mean and 95 % t-interval over the steps (exp gives the ratio)."""
    if len(camera_s) != len(radar_s):
        raise ValueError(f"paired steps needed, got {len(camera_s)} camera-only and {len(radar_s)} radar")
    logs = [math.log(r / c) for c, r in zip(camera_s, radar_s, strict=True)]
    return paired_difference(dict(enumerate(logs)), dict.fromkeys(range(len(logs)), 0.0))


def goal_verdict(share: PairedDifference, goal: float) -> str:
    """Whether the share's interval lies below the goal (met), above it (missed) or holds it (undecided)."""
    if math.expm1(share.high) <= goal:
        return "met"
    return "missed" if math.expm1(share.low) > goal else "undecided"


def bench(name: str, steps: int, folder: Path) -> tuple[dict[bool, dict[str, float]], PairedDifference]:
    """Camera-only and radar steps interleaved, so both meet the same load on a shared machine."""
    agents, observations, times = {}, {}, {False: [], True: []}
    flops = {}
    for radar in (False, True):
        cfg = get_config(name, radar)
        agent = agents[radar] = agent_for(cfg, folder)
        rng = np.random.default_rng(0)
        observations[radar] = [observation(cfg, agent.rig(), i, rng) for i in range(steps + 2)]
        first, second = (
            observation_to_inputs(observations[radar][i], cfg, np.eye(4), i > 0, 0.1 * i) for i in (0, 1)
        )
        with torch.no_grad():
            agent.model(first)  # fills the temporal queue that the counted step reads
        with FlopCounterMode(display=False) as counter:  # its module hooks need autograd on
            agent.model.decode(agent.model(second), second.command)
        flops[radar] = counter.get_total_flops() / 1e9
        agent.reset(RouteInfo("bench", np.zeros((2, 2)), 0))
    for step in range(steps + 2):
        for radar in (False, True) if step % 2 == 0 else (True, False):
            start = time.perf_counter()
            agents[radar].act(observations[radar][step])
            if step >= 2:  # two warm-up steps fill the temporal queues
                times[radar].append(time.perf_counter() - start)
    results = {}
    for radar in (False, True):
        median = statistics.median(times[radar])
        results[radar] = {
            "median_ms": median * 1e3,
            "min_ms": min(times[radar]) * 1e3,
            "gflop": flops[radar],
            "gflops": flops[radar] / median,
        }
    return results, radar_share(times[False], times[True])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=40, help="timed steps of `small` (paper runs a quarter)")
    parser.add_argument("--configs", default="small,paper")
    args = parser.parse_args(argv)
    if args.steps < 2:
        parser.error(f"--steps must be at least 2 (radar's share needs two paired steps), got {args.steps}")
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    logging.getLogger("agent").setLevel(logging.ERROR)
    logger.info("%s", describe())
    torch.set_num_threads(args.threads)
    peak = matmul_peak()
    logger.info(
        "torch %s, %d threads; 2048^2 matmul peak %.1f GFLOP/s", torch.__version__, args.threads, peak
    )
    logger.info("| config | radar | median ms | min ms | GFLOP/step | GFLOP/s (median) | of peak |")
    logger.info("|---|---|---|---|---|---|---|")
    for name in args.configs.split(","):
        with tempfile.TemporaryDirectory() as folder:
            results, share = bench(
                name, args.steps if name == "small" else max(3, args.steps // 4), Path(folder)
            )
        for radar, r in results.items():
            logger.info(
                "| %s | %s | %.1f | %.1f | %.2f | %.1f | %.0f %% |",
                name, "on" if radar else "off", r["median_ms"], r["min_ms"], r["gflop"], r["gflops"],
                100 * r["gflops"] / peak,
            )  # fmt: skip
        extra = results[True]["median_ms"] / results[False]["median_ms"] - 1
        logger.info(
            "%s: radar adds %.1f %% [%.1f, %.1f] to the camera-only step (per-step ratios, 95 %% interval);"
            " %.1f %% by the medians",
            name, 100 * math.expm1(share.mean), 100 * math.expm1(share.low), 100 * math.expm1(share.high),
            100 * extra,
        )  # fmt: skip
        if name == "small":
            latency = results[True]["median_ms"]
            logger.info(
                "goal: small with radar at most %.0f ms: %s (%.1f ms); radar at most +%.0f %%: %s",
                GOAL_MS, "met" if latency <= GOAL_MS else "missed", latency, 100 * GOAL_SHARE,
                goal_verdict(share, GOAL_SHARE),
            )  # fmt: skip
    logger.info("peak re-measured at the end: %.1f GFLOP/s", matmul_peak())


if __name__ == "__main__":
    main()
