"""The one closed loop: an agent's plan tracked at 20 Hz for one agent period, tick by tick.

Both the evaluation runner and the gymnasium Env drive routes through `ClosedLoop`, so there is
one loop, not two.
"""

from __future__ import annotations

from collections.abc import Callable

from sim.backends.base import TrafficBackend
from sim.scene import Scene
from sim.simulation import Simulation
from sim.tracker import PIDTracker, reframe_waypoints
from sim.types import AGENT_HZ, SIM_HZ, Control, Plan, WorldState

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
        self.last_control = Control()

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
                target = plan.route_target
                if target is not None:
                    target = reframe_waypoints(target[None], planned_at, world.ego)[0]
                control = self.tracker.track(
                    reframe_waypoints(plan.waypoints, planned_at, world.ego), world.ego, target
                )
            self.last_control = control
            self.world = self.sim.step(control)
            if self.on_tick(self.world):
                self.done = True
                break
        return self.world

    def close(self) -> None:
        self.sim.close()
