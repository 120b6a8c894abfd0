"""Lifelong mode of the pure world: seeded goal sequences that no policy can change, arrivals,
episodes that end only at the step limit, heuristic channels that follow the goals."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sim_world.instances import InstanceError, free_components, make_instance, random_instance
from sim_world.lifelong import GoalSequences
from sim_world.sensing import heuristic_maps
from sim_world.world import World


def descend(world: World, noise: np.random.Generator | None = None, p: float = 0.0) -> np.ndarray:
    """Each agent steps down its own heuristic (first closer direction), or at random with chance `p`."""
    h = world.heuristic
    pos = world.positions
    acts = np.zeros(world.num_agents, dtype=np.int64)
    for i in range(world.num_agents):
        closer = np.flatnonzero(h[i, :, pos[i, 0], pos[i, 1]])
        acts[i] = closer[0] + 1 if len(closer) else 0
        if noise is not None and noise.random() < p:
            acts[i] = noise.integers(5)
    return acts


def goal_sequences(world: World, policy) -> list[list[tuple[int, int]]]:
    """Run `world` to its step limit with `policy(world)`; every agent's goals in the order it got them."""
    seqs = [[tuple(g)] for g in world.goals.tolist()]
    while not world.finished:
        world.step(policy(world))
        for i in np.flatnonzero(world.changed):
            seqs[i].append(tuple(world.goals[i].tolist()))
    return seqs


def test_the_goal_seed_alone_decides_the_goal_sequences():
    inst = random_instance(3, 12, 8, 0.2)
    fast_rng, noisy_rng, rng = (np.random.default_rng(k) for k in range(3))
    fast = goal_sequences(World(inst, 120, goal_seed=7), lambda w: descend(w, fast_rng, 0.1))
    noisy = goal_sequences(World(inst, 120, goal_seed=7), lambda w: descend(w, noisy_rng, 0.5))
    wander = goal_sequences(World(inst, 120, goal_seed=7), lambda w: rng.integers(0, 5, w.num_agents))
    # Preconditions: the policies reach different numbers of goals, several per agent for the fastest.
    assert sum(len(s) - 1 for s in fast) >= 3 * inst.num_agents and max(len(s) for s in fast) >= 4
    assert [len(s) for s in fast] != [len(s) for s in noisy]
    for i in range(inst.num_agents):
        for other in (noisy[i], wander[i]):
            k = min(len(fast[i]), len(other))
            assert fast[i][:k] == other[:k], f"agent {i}: goal sequence depends on the policy"
    other_rng = np.random.default_rng(0)
    other_seed = goal_sequences(World(inst, 120, goal_seed=8), lambda w: descend(w, other_rng, 0.1))
    assert other_seed != fast


def test_goal_sequences_are_the_generator_draws_from_each_previous_goal():
    inst = random_instance(4, 10, 5, 0.2)
    world = World(inst, 80, goal_seed=11)
    noise = np.random.default_rng(0)
    seqs = goal_sequences(world, lambda w: descend(w, noise, 0.1))
    fresh = GoalSequences(inst, 11)
    labels = free_components(inst.grid == 0)
    for i, seq in enumerate(seqs):
        assert len(seq) >= 2
        for prev, goal in itertools.pairwise(seq):
            assert tuple(fresh.next_goal(i, np.array(prev)).tolist()) == goal
            assert goal != prev and inst.grid[goal] == 0
            assert labels[goal] == labels[tuple(inst.starts[i])]  # its own component
        assert world.arrivals[i] == len(seq) - 1


def test_arrivals_throughput_and_the_step_limit():
    inst = random_instance(5, 10, 6, 0.2)
    world = World(inst, 64, goal_seed=0)
    reached = np.zeros(6, dtype=np.int64)
    while not world.finished:
        before = world.goals.copy()
        world.step(descend(world))
        now_on_old = (world.positions == before).all(axis=1)
        np.testing.assert_array_equal(world.changed, now_on_old)
        assert not world.on_goal().any()  # an arrival moves the goal at once
        reached += now_on_old
        assert not world.solved
    assert world.tick == 64
    np.testing.assert_array_equal(world.arrivals, reached)
    assert world.throughput() == pytest.approx(reached.sum() / 64)
    assert reached.sum() > 6


def test_a_lifelong_episode_runs_to_the_limit_even_when_every_agent_starts_on_its_goal():
    grid = np.zeros((3, 3), dtype=np.uint8)
    starts = np.array([[0, 0], [2, 2]])
    inst = make_instance(grid, starts, starts, "on_goal")
    assert World(inst, 5).finished  # one-shot: solved at tick 0
    world = World(inst, 5, goal_seed=0)
    assert not world.finished
    world.step(np.zeros(2, dtype=np.int64))
    assert world.arrivals.tolist() == [1, 1] and not world.finished


def test_the_heuristic_follows_the_current_goals():
    inst = random_instance(6, 12, 6, 0.25)
    for touch_first in (True, False):  # computed before the first goal change, or only after it
        world = World(inst, 60, goal_seed=3)
        if touch_first:
            _ = world.heuristic
        changes = 0
        while not world.finished:
            world.step(descend(world) if touch_first or world.tick else np.zeros(6, dtype=np.int64))
            changes += int(world.changed.sum())
            if changes and world.tick % 7 == 0:
                np.testing.assert_array_equal(world.heuristic, heuristic_maps(inst.grid, world.goals))
        assert changes >= 6
        np.testing.assert_array_equal(world.heuristic, heuristic_maps(inst.grid, world.goals))
    # The instance's cached distances are the first goals' still.
    np.testing.assert_array_equal(heuristic_maps(inst.grid, inst.goals), heuristic_maps(inst.grid, World(inst).goals))


def test_goal_cells_restrict_the_draws():
    grid = np.zeros((4, 6), dtype=np.uint8)
    inst = make_instance(grid, [[0, 0], [3, 5]], [[1, 1], [2, 4]], "pool")
    inst.goal_cells = np.array([[1, 1], [2, 4], [0, 5]])
    seqs = goal_sequences(World(inst, 80, goal_seed=2), descend)
    pool = {tuple(c) for c in inst.goal_cells.tolist()}
    assert all(len(s) >= 3 for s in seqs)
    assert all(set(s[1:]) <= pool for s in seqs)


def test_an_agent_walled_into_one_cell_is_refused():
    grid = np.array([[0, 1, 0, 0]], dtype=np.uint8)
    inst = make_instance(grid, [[0, 0], [0, 2]], [[0, 0], [0, 3]], "walled")
    with pytest.raises(InstanceError, match=r"walled: agent 0 start \(row 0, col 0\) is in a one-cell component"):
        World(inst, 10, goal_seed=0)
    with pytest.raises(InstanceError, match="goal seed"):
        World(make_instance(grid, [[0, 2]], [[0, 3]]), 10, goal_seed=-1)
