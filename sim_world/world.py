"""`World`: a map, agents' positions and goals, and the tick counter."""

from __future__ import annotations

import numpy as np

from sim_world.collisions import TickResult, tick
from sim_world.instances import Instance
from sim_world.sensing import FOV_RADIUS, heuristic_channels, local_sensing, observe

# The spec's step limit on 40x40 maps, the authors' test sets' size; every default in the stack
# takes it from here (80x80 maps use 386 in the paper, passed explicitly).
STEP_LIMIT = 256


class World:
    """State of one episode. Heuristic channels are computed once, on first use."""

    def __init__(self, instance: Instance, max_steps: int = STEP_LIMIT):
        self.instance = instance
        self.grid = instance.grid
        self.goals = instance.goals.copy()
        self.positions = instance.starts.copy()
        self.max_steps = max_steps
        self.tick = 0
        self._heuristic: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        return self.instance.num_agents

    @property
    def heuristic(self) -> np.ndarray:
        if self._heuristic is None:
            self._heuristic = heuristic_channels(self.instance.distances())
        return self._heuristic

    def on_goal(self) -> np.ndarray:
        return (self.positions == self.goals).all(axis=1)

    @property
    def solved(self) -> bool:
        return bool(self.on_goal().all())

    @property
    def finished(self) -> bool:
        """Solved, or out of steps."""
        return self.solved or self.tick >= self.max_steps

    def observe(self, radius: int = FOV_RADIUS) -> np.ndarray:
        """`(n, 6, 9, 9)` float32 observations of every agent."""
        return observe(self.grid, self.positions, self.heuristic, radius)

    def sensing(self, radius: int = FOV_RADIUS) -> np.ndarray:
        """`(n, 2, 9, 9)`: the agent and obstacle channels, what the world sends each agent."""
        return local_sensing(self.grid, self.positions, radius)

    def step(self, actions) -> TickResult:
        """Apply one tick of actions; the result's positions become the world's."""
        result = tick(self.grid, self.positions, actions, self.goals)
        self.positions = result.positions
        self.tick += 1
        return result
