"""Lifelong MAPF goals: the next goal of an agent that reached its current one.

The semantics of POGEMA 1.4's `on_target='restart'`, so that throughput figures compare: the new
goal is drawn uniformly from the cells of the agent's own 4-connected free component (or from the
instance's goal cells where it names them, as POGEMA's maps with `$` cells do), redrawn while it
equals the agent's current cell; other agents' cells and goals are not excluded. Each agent draws
from its own generator, made from the goal seed the way POGEMA makes them (a root
`default_rng(seed)` gives each agent an int32 seed), so an agent's goal sequence depends on the
seed and its first goal only, never on the policy: a new goal is drawn only on arrival, when the
agent stands on the previous goal. With the same map, first goals and seed the sequences equal
POGEMA's draw for draw (`benchmarks/pogema_replay.py` checks it).
"""

from __future__ import annotations

import numpy as np

from sim_world.instances import Instance, InstanceError, free_components


class GoalSequences:
    """Per-agent seeded goal generators of one lifelong episode."""

    def __init__(self, instance: Instance, seed: int):
        if not 0 <= int(seed) < 2**63:
            raise InstanceError(f"{instance.name}: goal seed must be in 0..2^63-1, got {seed}")
        self.seed = int(seed)
        root = np.random.default_rng(self.seed)
        seeds = root.integers(np.iinfo(np.int32).max, size=instance.num_agents)
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self._pool = instance.goal_cells
        if self._pool is None:
            labels = free_components(instance.grid == 0)
            self._labels = labels
            self._cells: dict[int, np.ndarray] = {}
            # An agent alone in a one-cell component could never get a goal other than its cell.
            sizes = np.bincount(labels[labels >= 0])
            for i, (r, c) in enumerate(instance.starts.tolist()):
                if sizes[labels[r, c]] < 2:
                    raise InstanceError(
                        f"{instance.name}: agent {i} start (row {r}, col {c}) is in a one-cell component: "
                        "no lifelong goal can be drawn"
                    )
        elif len(self._pool) < 2:
            raise InstanceError(f"{instance.name}: lifelong goals need at least 2 goal cells, got {len(self._pool)}")

    def _candidates(self, position) -> np.ndarray:
        if self._pool is not None:
            return self._pool
        label = int(self._labels[position[0], position[1]])
        if label not in self._cells:
            self._cells[label] = np.argwhere(self._labels == label)  # row-major, as POGEMA lists them
        return self._cells[label]

    def next_goal(self, agent: int, position) -> np.ndarray:
        """Agent `agent`'s next goal `(2,)` int64, drawn while it stands at `position`."""
        cells = self._candidates(position)
        here = (int(position[0]), int(position[1]))
        rng = self._rngs[agent]
        while True:
            goal = cells[rng.choice(len(cells), 1)[0]]
            if (int(goal[0]), int(goal[1])) != here:
                return goal.astype(np.int64)
