"""Tests that kill mutants of `sim_world.collisions` the rest of the suite let survive
(found by `benchmarks/mutation_score.py`)."""

from __future__ import annotations

import numpy as np

from sim_world.collisions import FINISH_REWARD, rewards, tick


def test_finishing_tick_rewards_are_float32_like_every_other_tick():
    """The finish reward comes in the same float32 array as the per-step rewards (replay buffers store one dtype)."""
    goals = np.array([[0, 1], [1, 1]])
    r_done, done = rewards(np.array([4, 0]), np.array([False, False]), goals, goals)
    assert done
    assert r_done.dtype == np.float32
    np.testing.assert_array_equal(r_done, [FINISH_REWARD, FINISH_REWARD])
    r_step, not_done = rewards(np.array([4, 0]), np.array([False, False]), goals, goals[::-1])
    assert not not_done
    assert r_step.dtype == np.float32
    grid = np.zeros((2, 2), dtype=np.int8)
    result = tick(grid, np.array([[0, 0], [1, 1]]), np.array([4, 0]), goals)
    assert result.done
    assert result.rewards.dtype == np.float32
