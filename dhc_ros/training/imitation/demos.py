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

from dhc_ros.policy.action_selection import greedy
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.imitation.planner import (
    Plan,
    PlannerConfig,
    blocked_pairs,
    head_on_order,
    head_on_precedence,
    plan,
    plan_head_on_rule,
)
from sim_world.collisions import tick
from sim_world.instances import Instance, InstanceError, random_instance
from sim_world.sensing import bfs_distances, heuristic_channels, neighbour_mask, observe
from sim_world.world import STEP_LIMIT

NO_LABEL = -1  # no label: the planner found no answer, or the episode already ended
# Failed test runs end in pairs of agents swinging between two cells with a period of 2 or 3
# ticks; 4 ticks of history catch both.
RETURN_WINDOW = 4
GAMMA = 0.99


@dataclasses.dataclass
class Demo:
    """One episode, all agents: `obs (T, n, 6, k, k)` uint8, `comm (T, n, n)` bool incl. diagonal,
    `labels (T, n)` int64 (`NO_LABEL` where the planner had no answer), `returns (T, n)` float32
    discounted return of the labelled action under the spec's rewards (NaN where unknown),
    `blocked (T, n)` bool: at the tick before, the agent tried to move into another agent's cell
    and stayed; `returned (T, n)` bool: the agent, off its goal, just moved back onto a cell it
    stood on in the `RETURN_WINDOW` ticks before (an oscillation: A-B-A, or A-A-B-A when it
    pushed once in between); `chosen (T, n)` int64: the rollout policy's greedy action. None:
    never, as in a planner's own plan."""

    obs: np.ndarray
    comm: np.ndarray
    labels: np.ndarray
    returns: np.ndarray
    source: str
    blocked: np.ndarray | None = None
    returned: np.ndarray | None = None
    chosen: np.ndarray | None = None

    def blocked_mask(self) -> np.ndarray:
        return self.blocked if self.blocked is not None else np.zeros(self.labels.shape, dtype=bool)

    def returned_mask(self) -> np.ndarray:
        return self.returned if self.returned is not None else np.zeros(self.labels.shape, dtype=bool)

    def differed_mask(self) -> np.ndarray:
        """`(T, n)`: the policy's greedy action was not the label (never in a planner's own plan)."""
        if self.chosen is None:
            return np.zeros(self.labels.shape, dtype=bool)
        return (self.labels != NO_LABEL) & (self.chosen != self.labels)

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

    def sample(self, rng: np.random.Generator, max_agents: int) -> Instance:
        w = np.asarray(self.size_weights, dtype=float)
        for _ in range(20):
            size = int(rng.choice(self.sizes, p=w / w.sum()))
            density = float(rng.triangular(0.0, self.density_mode, self.density_max))
            cap = max(1, min(max_agents, int(size * size * self.agents_per_cell)))
            n = int(rng.integers(1, cap + 1))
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


def remember_head_on(
    remembered: dict[tuple[int, int], int], blocks: list[tuple[int, int]], t: int, memory: int
) -> dict[tuple[int, int], int]:
    """The rule memory after tick `t`: (first, second) -> the tick it is dropped at. Each head-on
    block of `blocks` (first, second by the rule) is remembered for `memory` ticks, replacing the
    pair's earlier order."""
    out = {pair: until for pair, until in remembered.items() if until > t}
    for pair in blocks:
        out.pop((pair[1], pair[0]), None)
        out[pair] = t + memory
    return out


@dataclasses.dataclass(frozen=True)
class DaggerSettings:
    """How `dagger_demo` rolls out and relabels (the trainer's `dagger_*` and `planner_*` fields)."""

    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    max_steps: int = STEP_LIMIT
    stall_ticks: int = 0  # end the rollout after this many ticks without any agent moving; 0: never
    head_on_rule: bool = False  # relabel after a head-on block with the rule both agents can see
    rule_memory: int = 0  # ticks after a head-on block that relabelling plans keep its order


@torch.no_grad()
def dagger_demo(  # noqa: PLR0915 - one rollout loop: plan, observe, act, mark, read top to bottom
    net: DHCNet, instance: Instance, rng: np.random.Generator, settings: DaggerSettings | None = None
) -> tuple[Demo | None, bool, int]:
    """Roll out the greedy policy and label every state with the planner's next action from
    there. Returns (demo, solved, steps).

    The plan is only recomputed when the agents left it: while they follow it, its rest is still
    a valid plan from the current state. With `stall_ticks` > 0 the rollout ends once no agent
    has moved for that many ticks: a deadlock's states are labelled a few times, not until the
    tick limit.

    With `head_on_rule`, the labels after a tick in which two agents pushed into each other come
    from a plan in which the one that pushed down or right goes first (`plan_head_on_rule`): who
    gives way is then a function of what both agents see. Without it, the default order's
    (longest distance first), which no agent can see. With `rule_memory` > 0, every plan of the
    next `rule_memory` ticks after a head-on block keeps its order: the agent that gave way is not
    told to go first once it has stepped aside (a replan without the pair in view would use the
    default order, so an agent that steps back too early would get labels for either side).

    Each tick also records which agents were blocked at the tick before (`Demo.blocked`) and
    which, off their goals, just moved back onto a cell they stood on a few ticks before
    (`Demo.returned`), so the trainer can weigh deadlocks and oscillations more.
    """
    settings = settings or DaggerSettings()
    planner = settings.planner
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
    pairs: list[tuple[int, int]] = []
    blocked = np.zeros(n, dtype=bool)
    last_act = np.zeros(n, dtype=np.int64)
    remembered: dict[tuple[int, int], int] = {}  # (first, second) of a head-on block -> tick it is dropped at
    planned_for = None
    for t in range(settings.max_steps):
        if (positions == goals).all():
            solved = True
            break
        if current is None or offset >= current.makespan or not (current.positions[offset] == positions).all():
            kept = tuple(sorted(remembered))
            key = (positions.tobytes(), tuple(pairs), kept)
            if key != planned_for:  # in a deadlock the state repeats: its plan (or failure) is reused
                remaining = dataclasses.replace(planner, max_steps=max(1, settings.max_steps - t))
                if pairs:
                    current = plan_head_on_rule(
                        grid, positions, goals, pairs, last_act, remaining, rng, dist=dist, remembered=kept
                    )
                elif kept:
                    order = head_on_order(dist, positions, pairs, last_act, kept)
                    current = plan(grid, positions, goals, remaining, rng, dist=dist, order=order)
                else:
                    current = plan(grid, positions, goals, remaining, rng, dist=dist)
                planned_for = key
            offset = 0
        label = current.actions[offset] if current is not None and current.makespan > 0 else None
        obs = observe(grid, positions, heur)
        comm = comm_mask(positions)
        q, hidden = net(torch.from_numpy(obs), hidden, torch.from_numpy(comm))
        act = greedy(q.numpy())
        chosen_l.append(act)
        obs_l.append(obs.astype(np.uint8))
        comm_l.append(comm)
        labels_l.append(label if label is not None else np.full(n, NO_LABEL, dtype=np.int64))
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
        # without the rule, relabelling after a block is the default order's, as after any other tick
        pairs = all_pairs if settings.head_on_rule else []
        if settings.head_on_rule and settings.rule_memory > 0:
            remembered = remember_head_on(remembered, head_on_precedence(pairs, act), t, settings.rule_memory)
        last_act = act
        stalled = 0 if (new_positions != positions).any() else stalled + 1
        history.append(positions)
        positions = new_positions
        offset += 1
        steps = t + 1
        if settings.stall_ticks and stalled >= settings.stall_ticks:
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
        ),
        solved,
        steps,
    )
