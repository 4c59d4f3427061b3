"""World types, geometry, roads, ego dynamics, traffic backends, the Simulation and the gymnasium Env.

Importing `sim` registers `sparc_sim/ClosedLoop-v0` with gymnasium (its entry point lives in
`eval.gym_env`, which wires scenarios and monitors, and is imported only by `gym.make`).
"""

import gymnasium as _gym

ENV_ID = "sparc_sim/ClosedLoop-v0"
if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="eval.gym_env:make_closed_loop_env", max_episode_steps=2000)
