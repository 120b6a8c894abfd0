"""Centralized runner: one process steps the world and the batched policy together.

It is the reference for every other runtime: the ROS runtime must reproduce its
traces tick for tick.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dhc_ros.policy.action_selection import TeamSelector
from dhc_ros.policy.inference import DHCPolicy
from sim_world.instances import Instance
from sim_world.world import STEP_LIMIT, World


@dataclasses.dataclass
class EpisodeResult:
    """`positions (T+1, n, 2)` from the start, `actions (T, n)`; `steps` = T (the limit on failure).

    Lifelong episodes also hold `goals (T+1, n, 2)`, every agent's goal as each tick began (the
    last row: after the last tick), and `arrivals`, the goals each agent reached."""

    success: bool
    steps: int
    positions: np.ndarray
    actions: np.ndarray
    escapes: list[int] | None = None  # per agent: ticks it took an escape draw (None: not recorded)
    goals: np.ndarray | None = None
    arrivals: list[int] | None = None

    @property
    def throughput(self) -> float | None:
        """Goals reached by all agents per tick (POGEMA's avg_throughput); None for a one-shot episode."""
        return sum(self.arrivals) / self.steps if self.arrivals is not None and self.steps else None

    def summary(self, index: int) -> dict:
        return {"index": index, "success": self.success, "steps": self.steps}


def run_world(world: World, choose) -> EpisodeResult:
    """Step `world` with `choose(world) -> actions` until it is finished."""
    positions = [world.positions.copy()]
    goals = [world.goals.copy()]
    actions = []
    while not world.finished:
        act = np.asarray(choose(world), dtype=np.int64)
        world.step(act)
        actions.append(act)
        positions.append(world.positions.copy())
        goals.append(world.goals.copy())
    n = world.num_agents
    return EpisodeResult(
        success=world.solved,
        steps=world.tick,
        positions=np.stack(positions).astype(np.int64),
        actions=np.stack(actions).astype(np.int64) if actions else np.zeros((0, n), dtype=np.int64),
        goals=np.stack(goals).astype(np.int64) if world.lifelong else None,
        arrivals=world.arrivals.tolist() if world.lifelong else None,
    )


# Many parameters on purpose: the policy, the instance, its limit and the three seeds a run announces.
def run_episode(  # noqa: PLR0913, PLR0917
    policy: DHCPolicy,
    instance: Instance,
    max_steps: int = STEP_LIMIT,
    seed: int = 0,
    episode: int = 0,
    goal_seed: int | None = None,
) -> EpisodeResult:
    """DHC from a fresh (zero) hidden state until solved or `max_steps`, acting with the policy's
    action selection; `seed` and `episode` key its draws as the ROS world announces them.

    With `goal_seed` the episode is lifelong: an agent's hidden state carries on across its goal
    changes (only its heuristic channels change), as a ROS agent's does."""
    world = World(instance, max_steps, goal_seed)
    hidden = policy.initial_hidden(world.num_agents)
    selector = TeamSelector(policy.selection, world.num_agents, seed, episode)

    def choose(w: World):
        nonlocal hidden
        out = policy.step(w.observe(policy.config.fov_radius), w.positions, hidden)
        hidden = out.hidden
        return selector.choose(out.q_values, w)

    result = run_world(world, choose)
    result.escapes = selector.escapes
    return result


def replay_episode(
    instance: Instance, actions: np.ndarray, max_steps: int = STEP_LIMIT, goal_seed: int | None = None
) -> EpisodeResult:
    """Feed recorded `actions (T, n)` through the world (lifelong with `goal_seed`); stops early when solved.

    After the recording runs out the agents stay, so a short recording still yields a
    full-length result to compare."""
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != instance.num_agents:
        raise ValueError(f"{instance.name}: recorded actions must be (T, {instance.num_agents}), got {actions.shape}")
    world = World(instance, max_steps, goal_seed)
    return run_world(world, lambda w: actions[w.tick] if w.tick < len(actions) else np.zeros(w.num_agents, np.int64))
