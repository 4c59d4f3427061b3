"""The registered gymnasium Env passes gymnasium's own checker and drives a route."""

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401 - registers sparc_sim/ClosedLoop-v0
from sim.types import PLAN_STEPS


def test_registered_env_passes_check_env():
    env = gym.make("sparc_sim/ClosedLoop-v0", scenario="HardBreakRoute")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_driving_forward_earns_reward_and_same_seed_repeats():
    def rollout(seed: int) -> list[float]:
        env = gym.make("sparc_sim/ClosedLoop-v0", scenario="HardBreakRoute")
        obs, info = env.reset(seed=seed)
        assert set(obs) == {"speed", "imu", "target_point", "command"}
        rewards = []
        forward = np.stack([4.0 * 0.5 * np.arange(1, PLAN_STEPS + 1), np.zeros(PLAN_STEPS)], axis=1)
        for _ in range(60):
            obs, reward, terminated, truncated, info = env.step(forward.astype(np.float32))
            rewards.append(reward)
            if terminated or truncated:
                break
        env.close()
        return rewards

    first = rollout(3)
    assert sum(first) > 0.0 and info_free(first)
    assert rollout(3) == first


def info_free(rewards: list[float]) -> bool:
    return all(np.isfinite(rewards))
