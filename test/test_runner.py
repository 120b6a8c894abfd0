"""Centralized runner: replay reproduces runs; a golden episode pins the world's rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from core_helpers import SMALL_CONFIG, parse_actions

from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.runtime.centralized import replay_episode, run_episode
from sim_world.instances import make_instance, random_instance
from sim_world.world import World


@pytest.fixture(scope="module")
def small_policy():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield DHCPolicy.untrained(seed=0, config=SMALL_CONFIG)
    torch.set_num_threads(before)


@pytest.mark.parametrize(("seed", "size", "agents"), [(0, 8, 4), (1, 10, 12), (2, 6, 6)])
def test_replay_reproduces_a_run(small_policy, seed, size, agents):
    inst = random_instance(seed, size, agents, 0.2)
    run = run_episode(small_policy, inst, max_steps=20)
    assert run.positions.shape == (run.steps + 1, agents, 2)
    assert run.actions.shape == (run.steps, agents)
    np.testing.assert_array_equal(run.positions[0], inst.starts)
    replay = replay_episode(inst, run.actions, max_steps=20)
    np.testing.assert_array_equal(replay.positions, run.positions)
    np.testing.assert_array_equal(replay.actions, run.actions)
    assert (replay.success, replay.steps) == (run.success, run.steps)
    assert run.summary(3) == {"index": 3, "success": run.success, "steps": run.steps}
    # Fresh hidden state per episode: a second run is identical.
    again = run_episode(small_policy, inst, max_steps=20)
    np.testing.assert_array_equal(again.actions, run.actions)


def test_replay_pads_with_stays_and_checks_shape():
    inst = random_instance(4, 6, 2, 0.1)
    short = replay_episode(inst, np.array([[1, 1]]), max_steps=5)
    assert short.steps == 5 and not short.success
    np.testing.assert_array_equal(short.actions[1:], 0)
    assert (short.positions[1:] == short.positions[1]).all()
    with pytest.raises(ValueError, match=r"recorded actions must be \(T, 2\), got \(3, 3\)"):
        replay_episode(inst, np.zeros((3, 3), dtype=int))


def test_already_solved_takes_no_step(small_policy):
    inst = make_instance(np.zeros((3, 3)), [[0, 0], [2, 2]], [[0, 0], [2, 2]], "solved")
    run = run_episode(small_policy, inst)
    assert run.success and run.steps == 0
    assert run.actions.shape == (0, 2) and run.positions.shape == (1, 2, 2)


# --------------------------------------------------------------------------- golden episode

GOLDEN_GRID = [
    [0, 0, 0, 0, 0],
    [0, 0, 0, 0, 1],
    [1, 0, 1, 0, 0],
    [0, 1, 0, 0, 0],
    [0, 1, 1, 0, 0],
]
GOLDEN_STARTS = [[0, 3], [0, 0], [2, 4]]
GOLDEN_GOALS = [[2, 1], [0, 2], [4, 3]]
GOLDEN_ACTIONS = ["LRU", "LRD", "DRL", "LSS", "DSD"]  # agent 0, 1, 2 per tick
GOLDEN_POSITIONS = [
    [[0, 3], [0, 0], [2, 4]],
    [[0, 2], [0, 1], [2, 4]],  # 2 walks into the obstacle at (1, 4)
    [[0, 2], [0, 1], [3, 4]],  # 0 and 1 try to swap: both revert
    [[1, 2], [0, 2], [3, 3]],  # 1 follows 0 into (0, 2) and is on its goal
    [[1, 1], [0, 2], [3, 3]],
    [[2, 1], [0, 2], [4, 3]],  # everyone on goal
]
MOVE, STAY_OFF, HIT, FINISH = -0.075, -0.075, -0.5, 3.0
GOLDEN_REWARDS = [
    [MOVE, MOVE, HIT],
    [HIT, HIT, MOVE],
    [MOVE, MOVE, MOVE],
    [MOVE, 0.0, STAY_OFF],  # 1 stays on its goal (0), 2 stays off its goal
    [FINISH, FINISH, FINISH],
]
GOLDEN_COLLIDED = [[0, 0, 1], [1, 1, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]


def test_golden_episode():
    inst = random_instance(6, 5, 3, 0.2)
    # The seeded generator itself is part of the golden record.
    np.testing.assert_array_equal(inst.grid, GOLDEN_GRID)
    np.testing.assert_array_equal(inst.starts, GOLDEN_STARTS)
    np.testing.assert_array_equal(inst.goals, GOLDEN_GOALS)
    assert inst.lower_bound() == 4

    actions = np.stack([parse_actions(a) for a in GOLDEN_ACTIONS])
    world = World(inst, max_steps=256)
    for t, act in enumerate(actions):
        assert not world.finished
        result = world.step(act)
        np.testing.assert_array_equal(result.positions, GOLDEN_POSITIONS[t + 1], err_msg=f"tick {t + 1}")
        np.testing.assert_allclose(result.rewards, GOLDEN_REWARDS[t], err_msg=f"tick {t + 1}")
        np.testing.assert_array_equal(result.collided, np.array(GOLDEN_COLLIDED[t], bool), err_msg=f"tick {t + 1}")
        assert result.done == (t == len(actions) - 1)
    assert world.solved and world.finished and world.tick == 5

    # Replay of the same script stops at the finish, with the same positions.
    replay = replay_episode(inst, np.concatenate([actions, np.ones((3, 3), int)]))
    assert replay.success and replay.steps == 5
    np.testing.assert_array_equal(replay.positions, GOLDEN_POSITIONS)
    np.testing.assert_array_equal(replay.actions, actions)
