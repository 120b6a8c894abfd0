"""Action selection: greedy is the paper's argmax; the escape rule fires only where it should, and its
draws depend on (run seed, episode, agent, tick) alone, so every runtime makes the same ones."""

from __future__ import annotations

import numpy as np
import pytest

from dhc_ros.policy.action_selection import (
    ESCAPE,
    GREEDY,
    AgentSelector,
    SelectionConfig,
    free_moves,
    uniform,
)
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode, run_world
from sim_world.instances import random_instance
from sim_world.world import World

ALWAYS = SelectionConfig(mode=ESCAPE, window=3, max_cells=1, probability=1.0, hold=2)
Q = np.array([0.0, 5.0, 4.0, 1.0, -2.0], dtype=np.float32)  # argmax 1 (up)
OPEN = np.zeros((2, 9, 9), dtype=np.uint8)  # nothing sensed around the agent
MAP = (20, 20)


def test_draws_are_a_function_of_their_key():
    a = [uniform(7, 2, 3, t) for t in range(200)]
    assert a == [uniform(7, 2, 3, t) for t in range(200)]  # no hidden state
    assert all(0.0 <= u < 1.0 for u in a)
    assert 0.4 < float(np.mean(a)) < 0.6
    for other in (uniform(8, 2, 3, 0), uniform(7, 3, 3, 0), uniform(7, 2, 4, 0), uniform(7, 2, 3, 0, 1)):
        assert other != a[0]  # each part of the key matters


def test_free_moves_are_on_the_map_and_empty_in_the_window():
    window = OPEN.copy()
    window[1, 3, 4] = 1  # an obstacle above
    window[0, 4, 5] = 1  # an agent to the right
    assert free_moves(window, (5, 5), MAP) == [2, 3]  # down, left
    assert free_moves(OPEN, (0, 0), MAP) == [2, 4]  # up and left are off the map (read free in the window)
    assert free_moves(OPEN, (19, 19), MAP) == [1, 3]


def test_greedy_is_the_argmax_with_ties_to_the_lower_index():
    sel = AgentSelector(SelectionConfig(), agent=0)
    sel.start_episode(seed=1, episode=0)
    tied = np.array([1.0, 3.0, 3.0, 0.0, 0.0])
    for t in range(20):  # standing still forever: greedy never escapes
        assert sel.choose(tied, (5, 5), False, t, OPEN, MAP) == 1
    assert sel.escapes == 0


def test_escape_fires_only_for_a_stuck_agent_off_its_goal():
    sel = AgentSelector(ALWAYS, agent=2)
    sel.start_episode(seed=4, episode=1)
    # Moving: three different cells in the window, never stuck.
    assert [sel.choose(Q, (r, 5), False, r, OPEN, MAP) for r in range(3)] == [1, 1, 1]
    # Standing still on its goal: never, however long.
    sel.start_episode(seed=4, episode=1)
    assert all(sel.choose(Q, (5, 5), True, t, OPEN, MAP) == 1 for t in range(30))
    assert sel.escapes == 0
    # Standing still off its goal: from the tick the window is full, a free move drawn uniformly,
    # then repeated for `hold` ticks without a new draw; then stuck again, a new draw.
    sel.start_episode(seed=4, episode=1)
    got = [sel.choose(Q, (5, 5), False, t, OPEN, MAP) for t in range(11)]
    assert got[:2] == [1, 1]
    first = [1, 2, 3, 4][int(uniform(4, 1, 2, 2, 1) * 4)]
    assert got[2:5] == [first] * 3
    second = [1, 2, 3, 4][int(uniform(4, 1, 2, 5, 1) * 4)]
    assert got[5:8] == [second] * 3 and sel.escapes == 9
    # Nowhere to go: no escape.
    walled = OPEN.copy()
    walled[1] = 1
    sel.start_episode(seed=4, episode=1)
    assert all(sel.choose(Q, (5, 5), False, t, walled, MAP) == 1 for t in range(10)) and sel.escapes == 0
    # Reaching its goal drops a held escape.
    sel.start_episode(seed=4, episode=1)
    for t in range(3):
        sel.choose(Q, (5, 5), False, t, OPEN, MAP)
    assert sel.choose(Q, (5, 5), True, 3, OPEN, MAP) == 1


def test_a_new_episode_forgets_the_cells_of_the_last():
    sel = AgentSelector(ALWAYS, agent=0)
    sel.start_episode(0, 0)
    for t in range(3):
        sel.choose(Q, (1, 1), False, t, OPEN, MAP)
    sel.start_episode(0, 1)
    assert sel.escapes == 0
    assert sel.choose(Q, (1, 1), False, 0, OPEN, MAP) == 1  # the window is empty again, nothing held


def test_config_refuses_what_it_cannot_run():
    for bad in ({"mode": "softmax"}, {"window": 1}, {"max_cells": 8}, {"probability": 1.5}, {"hold": -1}):
        with pytest.raises(ValueError):
            SelectionConfig(**bad)
    with pytest.raises(ValueError, match="unknown action_selection field"):
        SelectionConfig.from_dict({"mode": GREEDY, "windw": 3})
    assert SelectionConfig.from_metadata({}) == SelectionConfig()  # an authors' state_dict: greedy
    assert SelectionConfig.from_metadata({"action_selection": ALWAYS.to_dict()}) == ALWAYS


@pytest.fixture(scope="module")
def shipped():
    return load_policy(backend="torch")


@pytest.fixture(scope="module")
def crowded():
    # 24 agents on a 12x12 map of density 0.2: crowded enough that greedy agents get stuck.
    return random_instance(np.random.default_rng(5), 12, 24, 0.2, "crowded")


def test_greedy_runner_is_the_reference_argmax(shipped, crowded):
    policy = _with(shipped, SelectionConfig())
    got = run_episode(policy, crowded, 64, seed=123)
    world = World(crowded, 64)
    hidden = policy.initial_hidden(world.num_agents)

    def argmax(w):
        nonlocal hidden
        out = policy.step(w.observe(), w.positions, hidden)
        hidden = out.hidden
        return np.argmax(out.q_values, axis=-1)

    ref = run_world(world, argmax)
    np.testing.assert_array_equal(got.actions, ref.actions)
    assert got.escapes == [0] * crowded.num_agents


def test_the_same_seed_gives_the_same_episode_and_another_seed_other_draws(shipped, crowded):
    policy = _with(shipped, SelectionConfig(mode=ESCAPE))
    a, b = run_episode(policy, crowded, 64, seed=1), run_episode(policy, crowded, 64, seed=1)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.escapes == b.escapes and sum(a.escapes) > 0  # the rule fired: this tests something
    c = run_episode(policy, crowded, 64, seed=2)
    assert not np.array_equal(a.actions, c.actions)
    d = run_episode(policy, crowded, 64, seed=1, episode=1)  # the episode is part of the key too
    assert not np.array_equal(a.actions, d.actions)
    for r in (a, c):  # and it never fired for an agent standing on its goal
        argmax = _argmax_along(policy, crowded, r.actions)
        for t in range(r.steps):
            on_goal = (r.positions[t] == crowded.goals).all(axis=1)
            assert (r.actions[t][on_goal] == argmax[t][on_goal]).all()


def _with(policy, selection):
    p = type(policy)(policy.net, policy.metadata)
    p.selection = selection
    return p


def _argmax_along(policy, instance, actions):
    """Each tick's argmax of every agent along a recorded run (the run's own actions drive the world)."""
    world = World(instance, len(actions))
    hidden = policy.initial_hidden(world.num_agents)
    rows = []
    for act in actions:
        out = policy.step(world.observe(), world.positions, hidden)
        hidden = out.hidden
        rows.append(np.argmax(out.q_values, axis=-1))
        world.step(act)
    return rows
