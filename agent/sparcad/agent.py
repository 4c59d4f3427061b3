"""SparcAdAgent: the SpaRC-AD model (or its camera-only twin) behind the Agent protocol."""

from __future__ import annotations

import ctypes
import logging
from pathlib import Path

import numpy as np
import torch

from agent.base import Agent, RouteInfo
from agent.sparcad.checkpoint import load_checkpoint
from agent.sparcad.config import ModelConfig, small
from agent.sparcad.dataset import model_rig
from agent.sparcad.inputs import ego_motion, observation_to_inputs
from agent.sparcad.model import SparcAdModel
from sensors.rig import Rig
from sim.types import Observation, Plan

logger = logging.getLogger(__name__)

UNTRAINED_SEED = 0
# glibc's mallopt parameters: hand freed memory back to the kernel only beyond this much at the top of
# the heap; serve allocations up to this size from the heap rather than from fresh mappings.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
KEEP_FREED_BYTES = 1 << 30
# Above the `paper` config's largest feature maps; older glibc accept at most 32 MB.
HEAP_ALLOCATION_BYTES, OLD_GLIBC_HEAP_ALLOCATION_BYTES = 256 << 20, 32 << 20


def keep_freed_memory() -> None:
    """Let the process keep the memory a step frees for the next step (glibc; elsewhere nothing happens).

    A `small` step allocates and frees some 100 MB of feature maps, most of it in blocks of megabytes.
    With glibc's defaults those blocks go back to the kernel when freed and the next step faults them in
    again, zeroed: about 9000 page faults per step, 10 to 20 ms of system time on a CPU. The setting is
    process-wide: freed memory stays with the process (its resident size stays at its peak).
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    if not libc.mallopt(_M_MMAP_THRESHOLD, HEAP_ALLOCATION_BYTES):
        libc.mallopt(_M_MMAP_THRESHOLD, OLD_GLIBC_HEAP_ALLOCATION_BYTES)
    libc.mallopt(_M_TRIM_THRESHOLD, KEEP_FREED_BYTES)


class SparcAdAgent:
    """Drives with a SpaRC-AD checkpoint; with `checkpoint=None`, an untrained `small` model (seeded).

    radar: None takes the checkpoint's setting; True or False must match it. device: a torch device, or
    "auto" for CUDA when present and the CPU otherwise. The runner reads
    `image_size` ((height, width) the cameras must render) and `radar_sweeps` (sweeps the radars must
    accumulate; 0 when the model uses no radar), or calls `rig()` for the matching sensor rig.
    """

    privileged = False
    uses_sensors = True
    rescores_plans = True  # SparseDrive's collision-aware rescoring of the plan modes (model.decode)

    def __init__(self, checkpoint: str | Path | None, radar: bool | None = None, device: str = "cpu") -> None:
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        if checkpoint is None:
            cfg = small(True if radar is None else radar)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(UNTRAINED_SEED)
                model = SparcAdModel(cfg)
            logger.warning(
                "SpaRC-AD agent without a checkpoint: untrained '%s' model, radar=%s", cfg.name, cfg.radar
            )
        else:
            model, info = load_checkpoint(checkpoint, radar=radar)
            logger.info(
                "loaded %s: config '%s', radar=%s, %d steps",
                checkpoint,
                info.config.name,
                info.config.radar,
                info.provenance.steps,
            )
        self.model = model.to(self.device).eval()
        if self.device.type == "cpu":
            keep_freed_memory()
        self.model.image_encoder.fold_batchnorm()
        self.config: ModelConfig = model.cfg
        self.image_size: tuple[int, int] = self.config.image_size
        self.radar: bool = self.config.radar
        self.radar_sweeps: int = self.config.radar_sweeps if self.config.radar else 0
        self._last: tuple[float, float, float] | None = None

    def rig(self) -> Rig:
        """The rig the model was trained with (`dataset.model_rig`): the default (Bench2Drive) rig scaled to
        the model's image size, its radars accumulating `radar_sweeps` sweeps; no radars for camera-only."""
        return model_rig(self.config)

    def reset(self, route_info: RouteInfo) -> None:
        self.model.reset_memory()
        self._last = None

    def act(self, obs: Observation) -> Plan:
        speed, yaw_rate = float(obs.speed), float(obs.imu[2])
        continues, dt, prev2cur = False, 0.0, np.eye(4)
        if self._last is not None:
            last_time, last_speed, last_yaw_rate = self._last
            dt = float(obs.timestamp - last_time)
            continues = 0.0 < dt <= self.config.max_time_gap
            if continues:
                prev2cur = ego_motion((speed + last_speed) / 2, (yaw_rate + last_yaw_rate) / 2, dt)
        inputs = observation_to_inputs(obs, self.config, prev2cur, continues, dt).to(self.device)
        with torch.inference_mode():
            prediction = self.model.decode(self.model(inputs), inputs.command, self.rescores_plans)[0]
        self._last = (float(obs.timestamp), speed, yaw_rate)
        return Plan(
            waypoints=prediction.waypoints,
            detections=prediction.detections,
            map_polylines=prediction.map_polylines,
            forecasts=prediction.forecasts,
            route_target=obs.target_point,
        )


AGENT_RADAR = {"sparcad": True, "camera-only": False}
# The checkpoints trained by the project's own recipe (docs/training.md), used when none is named.
SHIPPED_CHECKPOINTS = {
    "sparcad": Path(__file__).resolve().parents[2] / "checkpoints" / "sparcad_small.safetensors",
    "camera-only": Path(__file__).resolve().parents[2] / "checkpoints" / "camera_only_small.safetensors",
}


def make_agent(name: str, checkpoint: str | None) -> Agent:
    """The registered agents: `sparcad` (radar on) and `camera-only` (radar off), on CUDA when present;
    without a checkpoint, the shipped one of that name."""
    if name not in AGENT_RADAR:
        raise ValueError(f"unknown SpaRC-AD agent {name!r}: allowed {sorted(AGENT_RADAR)}")
    return SparcAdAgent(checkpoint or SHIPPED_CHECKPOINTS[name], radar=AGENT_RADAR[name], device="auto")
