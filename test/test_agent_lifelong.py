"""An agent core in lifelong mode, without ROS: a sensing that names a new goal makes it recompute
its own heuristic for that tick, with no announcement, and its hidden state carries on."""

from __future__ import annotations

import numpy as np

from dhc_msgs_py.values import ActionMessage, EpisodeInfo, Sensing, map_crc32
from dhc_ros.agent.core import AgentCore
from dhc_ros.policy.loader import load_policy
from sim_world.sensing import heuristic_maps, local_sensing, observe

GRID = np.zeros((8, 8), dtype=np.uint8)
GRID[4, 1:6] = 1
START, FIRST, SECOND = np.array([[2, 2]]), np.array([[6, 6]]), np.array([[0, 7]])
INFO = EpisodeInfo(0, 20, map_crc32(GRID), GRID.shape, FIRST, seed=0)


def sensing(tick: int, goal) -> Sensing:
    return Sensing(0, tick, 0, START[0].copy(), local_sensing(GRID, START)[0], [], goal)


def acted(out) -> bool:
    return len([m for m in out if isinstance(m, ActionMessage)]) == 1


def test_a_new_goal_in_the_sensing_moves_the_heuristic_and_keeps_the_hidden_state():
    policy = load_policy(backend="numpy")
    core = AgentCore(0, policy)
    core.set_episode(INFO, GRID, 0.0)
    assert acted(core.on_sensing(sensing(0, FIRST[0]), 0.0))  # alone: no neighbour to wait for
    hidden = core.hidden.copy()
    assert np.abs(hidden).sum() > 0
    assert acted(core.on_sensing(sensing(1, SECOND[0]), 0.0))
    np.testing.assert_array_equal(core.goal, SECOND[0])
    # Its message of tick 1 is the network on the second goal's heuristic and the kept hidden state.
    obs = observe(GRID, START, heuristic_maps(GRID, SECOND))[0]
    np.testing.assert_allclose(core.message, policy.encode(obs, hidden), rtol=1e-6)
    stale = policy.encode(observe(GRID, START, heuristic_maps(GRID, FIRST))[0], hidden)
    assert not np.allclose(core.message, stale)
    assert core.counters["episodes"] == 1  # no new episode
    # A sensing that does not say the goal keeps the one the agent has.
    core.on_sensing(sensing(2, None), 0.0)
    np.testing.assert_array_equal(core.goal, SECOND[0])
