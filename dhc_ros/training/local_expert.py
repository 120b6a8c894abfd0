"""A decentralised expert: each agent plans only among the agents it can see.

The centralized planner's label for an agent depends on every agent of the map: where agents out
of view are going decides who gives way to whom, which a policy that sees a 9x9 window cannot
know. Here agent i's action is the next move of a prioritized plan for the sub-problem of the
agents within Chebyshev distance `radius` of it (their cells and goals, the whole static map).
Driving every agent itself, it solved all 200 instances of the shared 4-, 8- and 16-agent sets
near their lower bounds (models/dhc_default_experiments.md, section "A decentralised expert"). Its labels
still depend on the other agents' goals and, with the default priority order (distances to goals),
on what the network does not observe either; `PlannerConfig.priority` 'cell' orders by what it sees.

Two agents that see the same set of agents solve the same sub-problem and get one plan, so they
agree on who gives way; that plan is computed once, and kept while they follow it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dhc_ros.training.planner import Plan, PlannerConfig, plan, precedence_order
from sim_world.sensing import FOV_RADIUS

NO_PLAN = -1  # the same value as demos.NO_LABEL: an agent-tick without a label
# A sub-problem of the agents in view rarely needs long plans; the first move is all that is used.
LOCAL_HORIZON = 128
LOCAL_RESTARTS = 3


class LocalExpert:
    """The decentralised expert of one episode. It keeps each view's plan while the agents in
    that view follow it: replanning every tick lets the priority order (longest distance first)
    flip as the agents move, and two agents meeting in a corridor then swap who gives way tick
    after tick, never passing. Call `actions` once per tick, in order."""

    def __init__(
        self,
        grid: np.ndarray,
        goals: np.ndarray,
        dist: np.ndarray,
        rng: np.random.Generator,
        radius: int = FOV_RADIUS,
        planner: PlannerConfig | None = None,
    ):
        planner = planner or PlannerConfig()
        self.config = dataclasses.replace(
            planner, max_steps=min(planner.max_steps, LOCAL_HORIZON), restarts=min(planner.restarts, LOCAL_RESTARTS)
        )
        self.grid, self.goals, self.dist, self.rng, self.radius = grid, goals, dist, rng, radius
        self.plans: dict[tuple[int, ...], tuple[Plan | None, int]] = {}  # view -> (plan, its tick now)

    def _plan_of(
        self, view: tuple[int, ...], positions: np.ndarray, precedence: list[tuple[int, int]]
    ) -> tuple[Plan | None, int]:
        idx = list(view)
        kept = self.plans.get(view)
        if kept is not None and kept[0] is not None:
            sol, offset = kept[0], kept[1] + 1
            if offset < sol.makespan and (sol.positions[offset] == positions[idx]).all():
                return sol, offset
        local = [(idx.index(a), idx.index(b)) for a, b in precedence if a in view and b in view]
        order = precedence_order(self.dist[idx], positions[idx], local, self.config.priority) if local else None
        return plan(
            self.grid, positions[idx], self.goals[idx], self.config, self.rng, dist=self.dist[idx], order=order
        ), 0

    def actions(self, positions: np.ndarray, precedence: list[tuple[int, int]] = ()) -> np.ndarray:
        """`(n,)` each agent's next move of the plan among the agents within `radius` of it
        (`NO_PLAN` where that plan failed). An agent on its goal with nobody in view stays.
        `precedence`: (first, second) agent pairs that a new plan of a view holding both orders so
        (the head-on rule of `planner.head_on_precedence`); otherwise the planner config's priority order."""
        n = len(positions)
        on_goal = (positions == self.goals).all(1)
        near = np.abs(positions[:, None] - positions[None]).max(-1) <= self.radius  # the diagonal included
        out = np.zeros(n, dtype=np.int64)
        plans: dict[tuple[int, ...], tuple[Plan | None, int]] = {}
        for i in range(n):
            view = tuple(np.flatnonzero(near[i]).tolist())
            if len(view) == 1 and on_goal[i]:
                continue
            if view not in plans:
                plans[view] = self._plan_of(view, positions, list(precedence))
            sol, offset = plans[view]
            if sol is None:
                out[i] = NO_PLAN
            elif offset < sol.makespan:  # a plan of makespan 0: everyone in view is on its goal
                out[i] = sol.actions[offset][view.index(i)]
        self.plans = plans
        return out
