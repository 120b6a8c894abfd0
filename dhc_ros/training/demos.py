"""Demonstrations for imitation: what agents saw, whom they talked to, and what the planner did.

A `Demo` is one episode from every agent's perspective at once: per tick the `(n, 6, 9, 9)`
observations, the spec's communication mask (neighbours plus the diagonal) and each
agent's label, the planner's action from that state. Two sources:

- `expert_demo`: the planner's own plan, executed from the start (behaviour cloning);
- `dagger_demo`: the learner's greedy policy drives the world and every visited state is
  labelled with the planner's next action from there (DAgger), so the data covers the
  states a decentralised policy actually reaches, such as near-deadlocks.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import torch

from dhc_ros.policy.inference import greedy
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.local_expert import NO_PLAN, LocalExpert
from dhc_ros.training.planner import (
    Plan,
    PlannerConfig,
    blocked_pairs,
    head_on_order,
    head_on_precedence,
    moves_between,
    plan,
    plan_head_on_rule,
    plan_repair,
    plan_resolving,
)
from sim_world.collisions import tick
from sim_world.instances import Instance, InstanceError, random_instance
from sim_world.sensing import FOV_RADIUS, bfs_distances, heuristic_channels, neighbour_mask, observe
from sim_world.world import STEP_LIMIT

NO_LABEL = NO_PLAN  # no label: the planner found no answer, or the episode already ended
# Failed test runs end in pairs of agents swinging between two cells with a period of 2 or 3
# ticks; 4 ticks of history catch both.
RETURN_WINDOW = 4
GAMMA = 0.99
# Swapping rows and columns maps up <-> left and down <-> right (actions 1..4, heuristic channels
# 2..5 in the same order). It is the only symmetry of the grid that keeps the head-on rule
# (`dagger_resolve_blocks` 2: whoever pushed down or right goes first) and, for two agents in one
# row or one column, the cell order: a rotation or another flip reverses the head-on rule.
TRANSPOSED_ACTION = np.array([0, 3, 4, 1, 2], dtype=np.int64)
TRANSPOSED_CHANNELS = [0, 1, 4, 5, 2, 3]


@dataclasses.dataclass
class Demo:
    """One episode, all agents: `obs (T, n, 6, k, k)` uint8, `comm (T, n, n)` bool incl. diagonal,
    `labels (T, n)` int64 (`NO_LABEL` where the planner had no answer), `returns (T, n)` float32
    discounted return of the labelled action under the spec's rewards (NaN where unknown),
    `blocked (T, n)` bool: at the tick before, the agent tried to move into another agent's cell
    and stayed; `returned (T, n)` bool: the agent, off its goal, just moved back onto a cell it
    stood on in the `RETURN_WINDOW` ticks before (an oscillation: A-B-A, or A-A-B-A when it
    pushed once in between); `chosen (T, n)` int64: the rollout policy's greedy action; `rescued
    (T, n)` bool: the label is a rescue found by search (`rescue.with_rescues`); `tolerated (T, n)`
    bool: the label is the rollout's own move, kept because the planner found it no costlier than
    its own plan (`dagger_demo`'s `keep_free_moves`). None: never, as in a planner's own plan.
    `failed`: a DAgger rollout the policy did not solve (set by the trainer)."""

    obs: np.ndarray
    comm: np.ndarray
    labels: np.ndarray
    returns: np.ndarray
    source: str
    blocked: np.ndarray | None = None
    returned: np.ndarray | None = None
    chosen: np.ndarray | None = None
    rescued: np.ndarray | None = None
    tolerated: np.ndarray | None = None
    failed: bool = False

    def blocked_mask(self) -> np.ndarray:
        return self.blocked if self.blocked is not None else np.zeros(self.labels.shape, dtype=bool)

    def returned_mask(self) -> np.ndarray:
        return self.returned if self.returned is not None else np.zeros(self.labels.shape, dtype=bool)

    def rescued_mask(self) -> np.ndarray:
        return self.rescued if self.rescued is not None else np.zeros(self.labels.shape, dtype=bool)

    def tolerated_mask(self) -> np.ndarray:
        return self.tolerated if self.tolerated is not None else np.zeros(self.labels.shape, dtype=bool)

    def failed_mask(self) -> np.ndarray:
        return np.full(self.labels.shape, self.failed)

    def lossy_mask(self) -> np.ndarray:
        """`(T, n)`: every tick of a lossy rescue (`lossy_rescue.py`), labelled with its own moves."""
        return np.full(self.labels.shape, self.source == "lossy")

    def differed_mask(self) -> np.ndarray:
        """`(T, n)`: the policy's greedy action was not the label (never in a planner's own plan)."""
        if self.chosen is None:
            return np.zeros(self.labels.shape, dtype=bool)
        return (self.labels != NO_LABEL) & (self.chosen != self.labels)

    def off_goal(self) -> np.ndarray:
        """`(T, n)`. The heuristic channels are all 0 at the centre only on the goal (every other
        reachable cell has a neighbour one step nearer)."""
        c = self.obs.shape[-1] // 2
        return self.obs[:, :, 2:6, c, c].any(axis=2)

    def wait_mask(self) -> np.ndarray:
        """`(T, n)`: labelled stay while off the goal."""
        return self.off_goal() & (self.labels == 0)

    def step_aside_mask(self) -> np.ndarray:
        """`(T, n)`: labelled a move while on the goal (making way for another agent)."""
        return ~self.off_goal() & (self.labels > 0)

    def blocked_move(self) -> np.ndarray:
        """`(T, n)` int64: the move the agent was blocked with at the tick before (`chosen` then) where
        it pushed into another agent and stayed, 0 where it was not blocked; all `NO_LABEL` in a demo
        without `blocked` or `chosen`. Needs rollouts without random actions, where `chosen` was taken."""
        if self.blocked is None or self.chosen is None:
            return np.full(self.labels.shape, NO_LABEL, dtype=np.int64)
        before = np.concatenate([np.zeros((1, self.num_agents), dtype=np.int64), self.chosen[:-1]])
        return np.where(self.blocked & (before > 0), before, 0)

    def pushed_again(self) -> np.ndarray:
        """`(T, n)` int64: where the agent was blocked pushing into another agent at the tick before
        and the label is another action, the move it pushed with; `NO_LABEL` elsewhere."""
        moved = self.blocked_move()
        mask = (moved > 0) & (self.labels != NO_LABEL) & (self.labels != moved)
        return np.where(mask, moved, NO_LABEL)

    def detour_mask(self) -> np.ndarray:
        """`(T, n)`: labelled a move that does not shorten the way, while off the goal. Alone, the
        planner only takes moves that shorten it, so these are where it gives way to another agent."""
        c = self.obs.shape[-1] // 2
        moves = (self.labels >= 1) & (self.labels <= 4)
        shortens = np.take_along_axis(self.obs[:, :, 2:6, c, c], np.clip(self.labels - 1, 0, 3)[..., None], axis=2)
        return self.off_goal() & moves & (shortens[..., 0] <= 0)

    def transposed(self) -> Demo:
        """The same episode on the transposed instance (the map and every position with rows and
        columns swapped): what each agent would have seen there, and the planner's moves mapped to it.
        The neighbours, the returns and the tick marks do not change."""

        def moves(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else np.where(a >= 0, TRANSPOSED_ACTION[np.clip(a, 0, 4)], a)

        obs = np.ascontiguousarray(self.obs[:, :, TRANSPOSED_CHANNELS].swapaxes(-1, -2))
        return dataclasses.replace(self, obs=obs, labels=moves(self.labels), chosen=moves(self.chosen))

    @property
    def length(self) -> int:
        return int(self.labels.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.labels.shape[1])


@dataclasses.dataclass
class InstanceSampler:
    """Random training instances: sizes, the spec's triangular density, agent counts ramping up."""

    sizes: tuple[int, ...] = (10, 15, 20, 25, 30, 35, 40)
    size_weights: tuple[float, ...] = (1, 1, 1, 1, 1, 1, 6)
    density_mode: float = 0.33
    density_max: float = 0.5
    agents_per_cell: float = 1 / 12  # at most one agent per this many cells of the map
    min_agents: int = 1  # fewest agents (fewer where the map has no room for more)

    def sample(self, rng: np.random.Generator, max_agents: int) -> Instance:
        w = np.asarray(self.size_weights, dtype=float)
        for _ in range(20):
            size = int(rng.choice(self.sizes, p=w / w.sum()))
            density = float(rng.triangular(0.0, self.density_mode, self.density_max))
            cap = max(1, min(max_agents, int(size * size * self.agents_per_cell)))
            n = int(rng.integers(min(self.min_agents, cap), cap + 1))
            try:
                return random_instance(rng, size, n, density, max_tries=5)
            except InstanceError:
                continue
        return random_instance(rng, 10, 1, 0.1)


def comm_mask(positions: np.ndarray, k: int = 2, radius: int = 4) -> np.ndarray:
    """The spec's neighbour relation with the diagonal, as the network's attention mask."""
    return neighbour_mask(positions, k, radius) | np.eye(len(positions), dtype=bool)


def discounted_returns(rewards: np.ndarray, gamma: float = GAMMA) -> np.ndarray:
    """`(T, n)` returns of `(T, n)` rewards of an episode that ends after the last tick."""
    out = np.zeros_like(rewards, dtype=np.float32)
    acc = np.zeros(rewards.shape[1], dtype=np.float32)
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


def expert_demo(instance: Instance, rng: np.random.Generator, planner: PlannerConfig | None = None) -> Demo | None:
    """The planner's solution of `instance` as a demonstration (None when it finds none)."""
    dist = bfs_distances(instance.grid, instance.goals)
    sol: Plan | None = plan(instance.grid, instance.starts, instance.goals, planner, rng, dist=dist)
    if sol is None or sol.makespan == 0:
        return None
    heur = heuristic_channels(dist)
    positions = instance.starts.copy()
    obs, comm, rewards = [], [], []
    for t in range(sol.makespan):
        obs.append(observe(instance.grid, positions, heur).astype(np.uint8))
        comm.append(comm_mask(positions))
        result = tick(instance.grid, positions, sol.actions[t], instance.goals)
        if result.collided.any() or not (result.positions == sol.positions[t + 1]).all():
            raise RuntimeError(f"{instance.name}: plan does not execute as planned at tick {t}")
        rewards.append(result.rewards)
        positions = result.positions
    return Demo(
        np.stack(obs),
        np.stack(comm),
        sol.actions.copy(),
        discounted_returns(np.stack(rewards)),
        "expert",
    )


def local_expert_demo(
    instance: Instance,
    rng: np.random.Generator,
    planner: PlannerConfig | None = None,
    radius: int = FOV_RADIUS,
    max_steps: int = STEP_LIMIT,
    stall_ticks: int = 0,
    resolve_blocks: int = 0,
    rule_memory: int = 0,
) -> tuple[Demo | None, bool]:
    """The local expert (`local_expert.LocalExpert`) drives every agent; each agent-tick is
    labelled with its action, and with the discounted return where the episode was solved.
    Returns (demo or None, solved). An agent whose plan failed stays, unlabelled. With
    `stall_ticks` > 0 the episode ends once no agent has moved for that many ticks (the expert
    can deadlock too, and its stays there are not worth hundreds of labels). `resolve_blocks` 2
    or 3 and `rule_memory` apply the head-on rule to its own blocks, as in `dagger_demo`."""
    grid, goals = instance.grid, instance.goals
    dist = bfs_distances(grid, goals)
    heur = heuristic_channels(dist)
    positions = instance.starts.copy()
    expert = LocalExpert(grid, goals, dist, rng, radius, planner)
    obs, comm, labels, rewards = [], [], [], []
    solved = False
    stalled = 0
    precedence: list[tuple[int, int]] = []
    remembered: dict[tuple[int, int], int] = {}
    for t in range(max_steps):
        if (positions == goals).all():
            solved = True
            break
        act = expert.actions(positions, [*precedence, *sorted(remembered)])
        obs.append(observe(grid, positions, heur).astype(np.uint8))
        comm.append(comm_mask(positions))
        labels.append(act)
        result = tick(grid, positions, np.where(act == NO_LABEL, 0, act), goals)
        rewards.append(result.rewards)
        if resolve_blocks >= 2:
            precedence = head_on_precedence(blocked_pairs(positions, act, result.positions), act)
            if rule_memory > 0:
                remembered = remember_head_on(remembered, precedence, t, rule_memory, resolve_blocks == 3)
        stalled = 0 if (result.positions != positions).any() else stalled + 1
        positions = result.positions
        if stall_ticks and stalled >= stall_ticks:
            break
    else:
        solved = bool((positions == goals).all())
    if not labels:
        return None, solved
    lab = np.stack(labels).astype(np.int64)
    # an episode cut at the step limit has an unknown rest: no returns for it
    returns = discounted_returns(np.stack(rewards)) if solved else np.full(lab.shape, np.nan, np.float32)
    returns[lab == NO_LABEL] = np.nan
    return Demo(np.stack(obs), np.stack(comm), lab, returns, "local"), solved


def remember_head_on(
    remembered: dict[tuple[int, int], int],
    blocks: list[tuple[int, int]],
    t: int,
    memory: int,
    keep_order: bool,
) -> dict[tuple[int, int], int]:
    """The rule memory after tick `t`: (first, second) -> the tick it is dropped at. Each head-on
    block of `blocks` (first, second by the rule) is remembered for `memory` ticks; with
    `keep_order` a pair still remembered keeps its earlier order instead of the rule's."""
    out = {pair: until for pair, until in remembered.items() if until > t}
    for pair in blocks:
        flipped = (pair[1], pair[0])
        if keep_order and flipped in out:
            pair, flipped = flipped, pair  # noqa: PLW2901
        out.pop(flipped, None)
        out[pair] = t + memory
    return out


@torch.no_grad()
def dagger_demo(
    net: DHCNet,
    instance: Instance,
    rng: np.random.Generator,
    planner: PlannerConfig | None = None,
    max_steps: int = STEP_LIMIT,
    epsilon: float = 0.0,
    stall_ticks: int = 0,
    resolve_blocks: int = 0,
    rule_memory: int = 0,
    keep_free_moves: bool = False,
    repair_plans: bool = False,
    local_radius: int = 0,
    cycle_ticks: int = 0,
) -> tuple[Demo | None, bool, int]:
    """Roll out the greedy policy (each agent random with prob. `epsilon`) and label every state
    with the planner's next action from there. Returns (demo, solved, steps).

    The plan is only recomputed when the agents left it: while they follow it, its rest is
    still a valid plan from the current state. With `stall_ticks` > 0 the rollout ends once no
    agent has moved for that many ticks: a deadlock's states are labelled a few times, not
    until the tick limit. With `cycle_ticks` > 0 it also ends once the joint positions of all
    agents have repeated with one period p <= `cycle_ticks` over the last `cycle_ticks` ticks (a
    stall is period 1): every failure of the shipped model ends in such a cycle, entered early, and
    a rollout caught in a swing would otherwise label the same few states until the tick limit
    (`failure_report.joint_cycle` finds these cycles in traces).

    `resolve_blocks` sets the labels after a tick in which agents pushed into each other: 0 the
    default order's, 1 the cheapest of the orders that let either agent of each pair go first
    (`plan_resolving`), 2 the observable head-on rule (`plan_head_on_rule`).
    With rule 2 and `rule_memory` > 0, every plan of the next `rule_memory` ticks after a head-on
    block keeps its order: the agent that gave way is not told to go first once it has stepped
    aside (a replan without the pair in view would use the default order, so an agent that steps
    back too early would get labels for either side). Rule 3 is rule 2 applied once per
    encounter: a pair still remembered keeps its order at a later block, whichever way the agents
    push then. Under rule 2 the order follows the push directions of each block, and around a
    corner these change (one agent steps aside up, comes back down and wins, the other then
    pushes right and wins), which flips the labels of a pair that swings. Each tick also records which agents were
    blocked at the tick before (`Demo.blocked`) and which, off their goals, just moved back onto
    a cell they stood on a few ticks before (`Demo.returned`), so the trainer can weigh deadlocks
    and oscillations more.

    With `keep_free_moves`, a tick where the agents' moves left the plan is labelled with those
    moves instead when the plan from where they led (the next tick's) has a sum of costs, counted
    from this tick, no higher than the plan they left (`Demo.tolerated`). Why: prioritized planning
    settles many choices arbitrarily (which side to pass on, who waits in a symmetric meeting), and
    a label that overrules an equally good move teaches a convention the policy cannot see and takes
    away one it can keep; only the moves that cost something get corrected. Not even one agent-tick
    of slack: each tick an agent stands still costs just 1, so any slack would keep a deadlock's
    refused pushes as "stay" labels, tick after tick.

    With `repair_plans`, a replan keeps the rest of the plan for every agent still where it put
    them and plans only the others around those paths (`plan_repair`), in the order the block rule
    gives; when they find no way, the full replan above is made instead.

    With `local_radius` > 0 the labels come from the decentralised expert instead
    (`local_expert.LocalExpert`: each agent's plan among the agents within that distance). Of the
    options above only the head-on rule applies (`resolve_blocks` 2 or 3, with `rule_memory`): a
    new plan of a view holding a blocked or remembered pair orders that pair by the rule.
    """
    planner = planner or PlannerConfig()
    grid, goals = instance.grid, instance.goals
    dist = bfs_distances(grid, goals)
    heur = heuristic_channels(dist)
    n = instance.num_agents
    positions = instance.starts.copy()
    hidden = net.initial_hidden(n)
    obs_l, comm_l, labels_l, blocked_l, returned_l, chosen_l = [], [], [], [], [], []
    history = collections.deque([positions], maxlen=RETURN_WINDOW)  # the latest last
    current: Plan | None = None
    offset = 0
    solved = False
    steps = 0
    stalled = 0
    trail = collections.deque([positions], maxlen=cycle_ticks + 1)  # the joint positions the cycle cut compares
    repeats = np.zeros(cycle_ticks + 1, dtype=np.int64)  # [p]: ticks in a row equal to p ticks before
    pairs: list[tuple[int, int]] = []
    blocked = np.zeros(n, dtype=bool)
    last_act = np.zeros(n, dtype=np.int64)
    remembered: dict[tuple[int, int], int] = {}  # (first, second) of a head-on block -> tick it is dropped at
    planned_for = None
    local = LocalExpert(grid, goals, dist, rng, local_radius, planner) if local_radius else None
    tolerated_rows: list[np.ndarray] = []
    pending = None  # (row, sum of costs of the plan left, positions before) of a tick that left the plan
    for t in range(max_steps):
        if (positions == goals).all():
            solved = True
            break
        if local_radius:
            precedence = [*head_on_precedence(pairs, last_act), *sorted(remembered)] if resolve_blocks >= 2 else []
            label = local.actions(positions, precedence)
        else:
            if current is None or offset >= current.makespan or not (current.positions[offset] == positions).all():
                kept = tuple(sorted(remembered))
                key = (positions.tobytes(), tuple(pairs), kept)
                if key != planned_for:  # in a deadlock the state repeats: its plan (or failure) is reused
                    remaining = dataclasses.replace(planner, max_steps=max(1, max_steps - t))
                    order = (
                        head_on_order(dist, positions, pairs, last_act, kept, planner.priority)
                        if resolve_blocks >= 2
                        else None
                    )
                    repaired = None
                    if repair_plans and current is not None:
                        repaired = plan_repair(grid, positions, goals, current, offset, remaining, rng, dist, order)
                    if repaired is not None:
                        current = repaired
                    elif resolve_blocks >= 2 and pairs:
                        current = plan_head_on_rule(
                            grid, positions, goals, pairs, last_act, remaining, rng, dist=dist, remembered=kept
                        )
                    elif resolve_blocks >= 2 and kept:
                        current = plan(grid, positions, goals, remaining, rng, dist=dist, order=order)
                    elif resolve_blocks and pairs:
                        current = plan_resolving(grid, positions, goals, pairs, remaining, rng, dist=dist)
                    else:
                        current = plan(grid, positions, goals, remaining, rng, dist=dist)
                    planned_for = key
                offset = 0
            if pending is not None:
                row, cost_before, before = pending
                pending = None
                if current is not None and offset == 0:
                    # an agent parked from here costs 0 if it was on its goal before, else the tick itself
                    after = current.arrivals()
                    cost = int(np.where(after > 0, after + 1, (before != goals).any(1)).sum())
                    if cost <= cost_before:
                        labels_l[row] = moves_between(before, positions)
                        tolerated_rows[row] = np.ones(n, dtype=bool)
            label = current.actions[offset] if current is not None and current.makespan > 0 else None
        obs = observe(grid, positions, heur)
        comm = comm_mask(positions)
        q, hidden = net(torch.from_numpy(obs), hidden, torch.from_numpy(comm))
        act = greedy(q.numpy())
        chosen_l.append(act)
        if epsilon > 0:
            explore = rng.random(n) < epsilon
            act = np.where(explore, rng.integers(0, 5, n), act)
        obs_l.append(obs.astype(np.uint8))
        comm_l.append(comm)
        labels_l.append(label if label is not None else np.full(n, NO_LABEL, dtype=np.int64))
        tolerated_rows.append(np.zeros(n, dtype=bool))
        if keep_free_moves and label is not None and (act != label).any():
            pending = (len(labels_l) - 1, int(current.arrivals(offset).sum()), positions)
        blocked_l.append(blocked)
        moved = (positions != history[-1]).any(1)
        seen = np.zeros(n, dtype=bool)
        for old in list(history)[:-1]:
            seen |= (positions == old).all(1)
        returned_l.append((positions != goals).any(1) & moved & seen)
        new_positions = tick(grid, positions, act, goals).positions
        all_pairs = blocked_pairs(positions, act, new_positions)
        blocked = np.zeros(n, dtype=bool)
        blocked[[i for i, _ in all_pairs]] = True
        pairs = all_pairs if resolve_blocks else []
        if resolve_blocks >= 2 and rule_memory > 0:
            remembered = remember_head_on(
                remembered, head_on_precedence(pairs, act), t, rule_memory, resolve_blocks == 3
            )
        last_act = act
        stalled = 0 if (new_positions != positions).any() else stalled + 1
        history.append(positions)
        positions = new_positions
        offset += 1
        steps = t + 1
        if stall_ticks and stalled >= stall_ticks:
            break
        if cycle_ticks:
            trail.append(positions)
            for p in range(1, min(cycle_ticks, len(trail) - 1) + 1):
                repeats[p] = repeats[p] + 1 if np.array_equal(trail[-1], trail[-1 - p]) else 0
            if repeats.max() >= cycle_ticks:
                break
    else:
        solved = bool((positions == goals).all())
    if not labels_l:
        return None, solved, steps
    labels = np.stack(labels_l).astype(np.int64)
    return (
        Demo(
            np.stack(obs_l),
            np.stack(comm_l),
            labels,
            np.full(labels.shape, np.nan, np.float32),
            "dagger",
            np.stack(blocked_l),
            np.stack(returned_l),
            np.stack(chosen_l).astype(np.int64),
            tolerated=np.stack(tolerated_rows) if keep_free_moves else None,
        ),
        solved,
        steps,
    )
