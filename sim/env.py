"""The closed loop seen from outside as a gymnasium Env.

`reset(seed)` builds a scene with `scene_factory(seed)`; `step(action)` follows the action, six
ego-frame waypoints at 0.5 s, for one agent period (0.1 s, two 20 Hz ticks) through the same
`ClosedLoop` the evaluation runner uses. The reward is the increase of the running Bench2Drive
score (route completion x penalty, 0..100); the episode terminates when the route ends and is
truncated at Bench2Drive's 4000-tick cap. Scene and monitor come from factories so that `sim`
stays independent of the packages above it (`eval.gym_env` wires them for
`sparc_sim/ClosedLoop-v0`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.closed_loop import ClosedLoop
from sim.scene import Scene
from sim.types import PLAN_STEPS, Command, Plan, WorldState

MAX_TICKS = 4000


class EpisodeMonitor(Protocol):
    """What the Env needs from the evaluation monitors."""

    def update(self, world: WorldState) -> None: ...

    @property
    def done(self) -> bool: ...

    def running_score(self) -> float:
        """Route completion x penalty so far, 0..100."""


class ClosedLoopEnv(gym.Env):
    """Gymnasium Env over one scenario (see module docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scene_factory: Callable[[int], Scene],
        monitor_factory: Callable[[Scene], EpisodeMonitor],
        observe: Callable[[Scene, WorldState], dict[str, Any]] | None = None,
    ) -> None:
        self.scene_factory = scene_factory
        self.monitor_factory = monitor_factory
        self.observe = observe or default_observation
        self.action_space = spaces.Box(-100.0, 100.0, shape=(PLAN_STEPS, 2), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "speed": spaces.Box(0.0, 60.0, shape=(1,), dtype=np.float32),
                "imu": spaces.Box(-50.0, 50.0, shape=(3,), dtype=np.float32),
                "target_point": spaces.Box(-500.0, 500.0, shape=(2,), dtype=np.float32),
                "command": spaces.Discrete(7),
            }
        )
        self._loop: ClosedLoop | None = None
        self._scene: Scene | None = None
        self._monitor: EpisodeMonitor | None = None
        self._score = 0.0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        if self._loop is not None:
            self._loop.close()
        scene_seed = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else int(seed)
        self._scene = self.scene_factory(scene_seed)
        self._monitor = self.monitor_factory(self._scene)
        monitor = self._monitor

        def on_tick(world: WorldState) -> bool:
            monitor.update(world)
            return monitor.done

        self._loop = ClosedLoop(self._scene, on_tick)
        world = self._loop.reset()
        self._score = 0.0
        return self.observe(self._scene, world), {"route_id": self._scene.route_id}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._loop is None or self._scene is None or self._monitor is None:
            raise RuntimeError("ClosedLoopEnv.step called before reset")
        waypoints = np.nan_to_num(np.asarray(action, dtype=np.float64).reshape(PLAN_STEPS, 2))
        world = self._loop.advance(Plan(waypoints=waypoints))
        score = self._monitor.running_score()
        reward = float(score - self._score)
        self._score = score
        terminated = self._loop.done
        truncated = not terminated and world.tick >= MAX_TICKS
        return (
            self.observe(self._scene, world),
            reward,
            terminated,
            truncated,
            {"score": score, "tick": world.tick},
        )

    def close(self) -> None:
        if self._loop is not None:
            self._loop.close()
            self._loop = None


def default_observation(scene: Scene, world: WorldState) -> dict[str, Any]:
    """Ego speed, IMU, route target point and command, as Bench2Drive hands them to an agent."""
    ego = world.ego
    index = scene.route.nearest_index(ego.xy, 0, len(scene.route.waypoints))
    target, command = scene.route.target_and_command(ego.xy, ego.yaw, index)
    return {
        "speed": np.array([np.clip(ego.speed, 0.0, 60.0)], dtype=np.float32),
        "imu": np.clip(np.array([ego.accel, ego.lat_accel, ego.yaw_rate], dtype=np.float32), -50.0, 50.0),
        "target_point": np.clip(target.astype(np.float32), -500.0, 500.0),
        "command": int(command) if int(command) < 7 else int(Command.LANE_FOLLOW),
    }
