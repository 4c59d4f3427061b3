"""The one closed loop: an agent's plan tracked at 20 Hz for one agent period, tick by tick.

Both the evaluation runner and the gymnasium Env drive routes through `ClosedLoop`, so there is
one loop, not two.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim.backends.base import TrafficBackend
from sim.scene import Scene
from sim.simulation import Simulation
from sim.tracker import PIDTracker, reframe_waypoints
from sim.types import AGENT_HZ, SIM_HZ, Control, EgoState, Plan, WorldState

TICKS_PER_PLAN = SIM_HZ // AGENT_HZ


class ClosedLoop:
    """Simulation + tracker. `on_tick(world)` is called after every tick and returns True when
    the route ends (the monitors' verdict)."""

    def __init__(
        self, scene: Scene, on_tick: Callable[[WorldState], bool], backend: TrafficBackend | None = None
    ) -> None:
        self.sim = Simulation(scene, backend)
        self.on_tick = on_tick
        self.tracker = PIDTracker()
        self.done = False
        self.world: WorldState | None = None

    def reset(self) -> WorldState:
        self.world = self.sim.reset()
        self.tracker = PIDTracker()
        self.done = False
        return self.world

    def advance(self, plan: Plan) -> WorldState:
        """Follow `plan` for one agent period (2 ticks) or until the route ends."""
        if self.world is None:
            raise RuntimeError("ClosedLoop.advance called before reset")
        planned_at = self.world.ego
        for _ in range(TICKS_PER_PLAN):
            world = self.world
            if plan.control is not None:
                control = plan.control
            else:
                control = self._track(plan, planned_at, world.ego)
            self.world = self.sim.step(control)
            if self.on_tick(self.world):
                self.done = True
                break
        return self.world

    def _track(self, plan: Plan, planned_at: EgoState, ego: EgoState) -> Control:
        """The tracker's control for `plan` made at `planned_at`, its points (the waypoints, then the
        route target if any) moved into the frame of `ego` in one pass."""
        if plan.route_target is None:
            return self.tracker.track(reframe_waypoints(plan.waypoints, planned_at, ego), ego)
        points = reframe_waypoints(np.vstack([plan.waypoints, plan.route_target]), planned_at, ego)
        return self.tracker.track(points[:-1], ego, points[-1])

    def close(self) -> None:
        self.sim.close()
