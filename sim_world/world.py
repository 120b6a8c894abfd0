"""`World`: a map, agents' positions and goals, and the tick counter.

One-shot (the paper's episodes): the goals stay, the episode ends when every agent stands on its
goal or at the step limit. Lifelong (a goal seed given): an agent that stands on its goal after a
tick has arrived (counted) and gets its next goal at once (`sim_world.lifelong`), its heuristic
channels are recomputed, and the episode ends only at the step limit.
"""

from __future__ import annotations

import numpy as np

from sim_world.collisions import TickResult, tick
from sim_world.instances import Instance
from sim_world.lifelong import GoalSequences
from sim_world.sensing import FOV_RADIUS, heuristic_channels, heuristic_maps, local_sensing, observe

# The spec's step limit on 40x40 maps, the authors' test sets' size; every default in the stack
# takes it from here (80x80 maps use 386 in the paper, passed explicitly).
STEP_LIMIT = 256


class World:
    """State of one episode. Heuristic channels are computed once, on first use, and again for
    an agent whose goal changed. `goal_seed` (None: one-shot) makes it lifelong."""

    def __init__(self, instance: Instance, max_steps: int = STEP_LIMIT, goal_seed: int | None = None):
        self.instance = instance
        self.grid = instance.grid
        self.goals = instance.goals.copy()
        self.positions = instance.starts.copy()
        self.max_steps = max_steps
        self.tick = 0
        self._heuristic: np.ndarray | None = None
        self.goal_seed = goal_seed
        self._sequences = GoalSequences(instance, goal_seed) if goal_seed is not None else None
        self.arrivals = np.zeros(instance.num_agents, dtype=np.int64)  # goals reached, per agent
        self.changed = np.zeros(instance.num_agents, dtype=bool)  # got a new goal in the last tick

    @property
    def lifelong(self) -> bool:
        return self._sequences is not None

    @property
    def num_agents(self) -> int:
        return self.instance.num_agents

    @property
    def heuristic(self) -> np.ndarray:
        if self._heuristic is None:
            if np.array_equal(self.goals, self.instance.goals):
                self._heuristic = heuristic_channels(self.instance.distances())  # the instance's cached BFS
            else:
                self._heuristic = heuristic_maps(self.grid, self.goals)
        return self._heuristic

    def throughput(self) -> float:
        """Goals reached by all agents per tick so far (POGEMA's avg_throughput at the step limit)."""
        return float(self.arrivals.sum()) / self.tick if self.tick else 0.0

    def on_goal(self) -> np.ndarray:
        return (self.positions == self.goals).all(axis=1)

    @property
    def solved(self) -> bool:
        """Every agent on its goal at once; never in lifelong mode, where an arrival moves the goal."""
        return not self.lifelong and bool(self.on_goal().all())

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
        """Apply one tick of actions; the result's positions become the world's. In lifelong mode
        the agents now on their goals count an arrival and get their next goals."""
        result = tick(self.grid, self.positions, actions, self.goals)
        self.positions = result.positions
        self.tick += 1
        if self._sequences is not None:
            self._next_goals()
        return result

    def _next_goals(self) -> None:
        assert self._sequences is not None
        self.changed = self.on_goal()
        arrived = np.flatnonzero(self.changed)
        if not len(arrived):
            return
        self.arrivals[arrived] += 1
        for i in arrived:
            self.goals[i] = self._sequences.next_goal(int(i), self.positions[i])
        if self._heuristic is not None:  # else computed from the current goals on first use
            self._heuristic[arrived] = heuristic_maps(self.grid, self.goals[arrived])
