"""Lossy rescues: the policy's own way out of a trap, found by losing messages at random.

Every failure of the shipped model ends in a cycle of the joint positions, and any perturbation
frees a share of them: with a tenth of its messages lost at random it solves more instances than
with all of them (`benchmarks/message_loss.py`). So where a greedy DAgger rollout fails, the same
instance is played again with each neighbour's message lost with some probability; the first of
these tries that solves it becomes a demonstration whose labels are the actions it took. Where
the lossy policy did what the full-message policy would not have (`Demo.chosen` is the greedy
action with every message, at the same state and recurrent state), the label is an escape the
network already nearly takes; everywhere else it is the policy's own move on a path that worked.
Unlike the planner's labels, these assume nothing about the other agents: they are what worked
with the agents this policy actually has around it (as `rescue.py`'s, but a whole episode per
search, not one agent-tick). Tried once from the shipped model, half the failed rollouts got a
rescue and the policy did worse (`models/dhc_default_experiments.md`, section "Rollouts cut at a
cycle, and lossy rescues").
"""

from __future__ import annotations

import numpy as np
import torch

from dhc_ros.policy.inference import greedy
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.demos import Demo, comm_mask
from sim_world.collisions import tick
from sim_world.instances import Instance
from sim_world.sensing import bfs_distances, heuristic_channels, observe


@torch.no_grad()
def lossy_rollout(
    net: DHCNet, instance: Instance, rng: np.random.Generator, drop: float, max_steps: int
) -> tuple[Demo | None, bool]:
    """One episode of the greedy policy with each neighbour's message lost with probability
    `drop`, independently per receiver, sender, round and tick. Returns (demo, solved): labels
    are the actions taken, `chosen` the greedy actions with every message delivered."""
    grid, goals = instance.grid, instance.goals
    heur = heuristic_channels(bfs_distances(grid, goals))
    n = instance.num_agents
    positions = instance.starts.copy()
    hidden = net.initial_hidden(n)
    obs_l, comm_l, taken_l, chosen_l = [], [], [], []
    solved = False
    for _ in range(max_steps):
        if (positions == goals).all():
            solved = True
            break
        obs = observe(grid, positions, heur)
        full = torch.from_numpy(comm_mask(positions))
        e = net.encode(torch.from_numpy(obs), hidden)
        every = net.communicate(e, full)
        lossy = net.communicate(e, full, lambda: torch.from_numpy(rng.random((n, n)) >= drop))
        chosen_l.append(greedy(net.q_values(every).numpy()))
        act = greedy(net.q_values(lossy).numpy())
        hidden = lossy
        obs_l.append(obs.astype(np.uint8))
        comm_l.append(full.numpy())
        taken_l.append(act)
        positions = tick(grid, positions, act, goals).positions
    else:
        solved = bool((positions == goals).all())
    if not taken_l:
        return None, solved
    taken = np.stack(taken_l).astype(np.int64)
    demo = Demo(
        np.stack(obs_l),
        np.stack(comm_l),
        taken,
        np.full(taken.shape, np.nan, np.float32),
        "lossy",
        chosen=np.stack(chosen_l).astype(np.int64),
    )
    return demo, solved


def lossy_rescue(
    net: DHCNet, instance: Instance, rng: np.random.Generator, drop: float, tries: int, max_steps: int
) -> Demo | None:
    """The first of `tries` lossy episodes of `instance` that solves it, or None."""
    for _ in range(tries):
        demo, solved = lossy_rollout(net, instance, rng, drop, max_steps)
        if solved and demo is not None:
            return demo
    return None
