"""Rescue labels: one step of policy improvement by search, for the states where DAgger fails.

The planner's DAgger labels assume every agent follows its joint plan, but the other agents are
driven by the policy, so a label such as "wait, the other agent passes" can be wrong for this
policy. Here the policy itself is the model of the others: from a failed greedy rollout, an agent
that ends off its goal is made to take each other action at a tick where it was stuck (blocked, or
stepping back onto the cell it left), then the greedy policy plays on. An action after which the
episode is solved within the step limit is a label for that agent-tick. Only failed episodes are
searched: where the greedy policy succeeds there is nothing to improve.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from dhc_ros.policy.inference import greedy
from dhc_ros.training.demos import Demo, comm_mask
from sim_world.collisions import tick
from sim_world.instances import Instance
from sim_world.sensing import bfs_distances, heuristic_channels, observe
from sim_world.world import STEP_LIMIT


@dataclasses.dataclass(frozen=True)
class Rescue:
    """At tick `tick`, agent `agent` taking `action` instead of the greedy one solves the episode
    in `steps` ticks."""

    tick: int
    agent: int
    action: int
    steps: int


@dataclasses.dataclass
class _State:
    positions: np.ndarray
    hidden: torch.Tensor


class _Rollout:
    """The greedy policy on one instance, from any saved state, with one forced action."""

    def __init__(self, net, instance: Instance, max_steps: int):
        self.net, self.instance, self.max_steps = net, instance, max_steps
        self.heur = heuristic_channels(bfs_distances(instance.grid, instance.goals))

    def act(self, positions: np.ndarray, hidden: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        obs = observe(self.instance.grid, positions, self.heur)
        q, hidden = self.net(torch.from_numpy(obs), hidden, torch.from_numpy(comm_mask(positions)))
        return greedy(q.numpy()), hidden

    def solved_at(self, t0: int, state: _State, forced: tuple[int, int]) -> int | None:
        """Play from `state` at tick `t0`, agent `forced[0]` taking `forced[1]` at that tick; the
        tick count at which every agent is on its goal, or None at the limit."""
        positions, hidden = state.positions, state.hidden
        goals = self.instance.goals
        for t in range(t0, self.max_steps):
            act, hidden = self.act(positions, hidden)
            if t == t0:
                act[forced[0]] = forced[1]
            positions = tick(self.instance.grid, positions, act, goals).positions
            if (positions == goals).all():
                return t + 1
        return None


@torch.no_grad()
def rescue_search(
    net, instance: Instance, max_steps: int = STEP_LIMIT, candidates: int = 8, before: int | None = None
) -> list[Rescue]:
    """Rescues of a failed greedy episode (none when the greedy policy solves it within `max_steps`).

    The candidates are the agent-ticks (tick < `before`, default `max_steps`) where an agent that
    is off its goal at the limit tried to move and was refused, or moved back onto the cell it
    stood on two ticks before; at most `candidates` of them, spread evenly over the episode. Each
    other action of each candidate is played out; a candidate's rescue is its action solving the
    episode in the fewest ticks. `net(obs, hidden, comm) -> (q, hidden)` and `net.initial_hidden(n)`
    as in `dagger_demo`."""
    roll = _Rollout(net, instance, max_steps)
    # the DAgger rollout keeps no hidden states and stops early on a stall: replay it to the limit
    goals = instance.goals
    positions = instance.starts.copy()
    hidden = net.initial_hidden(instance.num_agents)
    states, acts, moved = [], [], []
    for _ in range(max_steps):
        if (positions == goals).all():
            return []
        states.append(_State(positions, hidden))
        act, hidden = roll.act(positions, hidden)
        new = tick(instance.grid, positions, act, goals).positions
        acts.append(act)
        moved.append((new != positions).any(1))
        positions = new
    if (positions == goals).all():
        return []
    stuck = np.flatnonzero((positions != goals).any(1))
    limit = min(len(states), max_steps if before is None else before)
    found = []
    for t in range(limit):
        for i in stuck:
            refused = acts[t][i] != 0 and not moved[t][i]
            back = t >= 2 and moved[t - 1][i] and (states[t].positions[i] == states[t - 2].positions[i]).all()
            if refused or back:
                found.append((t, int(i)))
    if len(found) > candidates:
        found = [found[j] for j in np.linspace(0, len(found) - 1, candidates).round().astype(int)]
    rescues = []
    for t, i in found:
        best = None
        for a in range(5):
            if a == acts[t][i]:
                continue
            steps = roll.solved_at(t, states[t], (i, a))
            if steps is not None and (best is None or steps < best.steps):
                best = Rescue(t, i, a, steps)
        if best is not None:
            rescues.append(best)
    return rescues


def with_rescues(demo: Demo, rescues: list[Rescue]) -> Demo:
    """`demo` (a DAgger rollout of the same greedy policy) with each rescue's action as the label of
    its agent-tick, marked in `rescued`. Rescues past the demo's end are left out."""
    labels = demo.labels.copy()
    rescued = np.zeros(labels.shape, dtype=bool)
    for r in rescues:
        if r.tick < demo.length:
            labels[r.tick, r.agent] = r.action
            rescued[r.tick, r.agent] = True
    return dataclasses.replace(demo, labels=labels, rescued=rescued)
