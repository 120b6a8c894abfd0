"""Tests that kill mutants of `sim_world.sensing` the rest of the suite let survive (found by
`benchmarks/mutation_score.py`)."""

from __future__ import annotations

import numpy as np

from sim_world.sensing import heuristic_maps, local_sensing, observe, windows


def test_observe_cuts_every_channel_with_the_radius_it_is_given():
    """A network with another field of view gets all six channels cut with its own radius."""
    rng = np.random.default_rng(0)
    grid = (rng.random((7, 9)) < 0.2).astype(np.uint8)
    free = np.argwhere(grid == 0)
    pos = free[rng.choice(len(free), 3, replace=False)]
    heur = heuristic_maps(grid, pos[::-1])
    for radius in (2, 3, 5):
        obs = observe(grid, pos, heur, radius)
        k = 2 * radius + 1
        assert obs.shape == (3, 6, k, k)
        np.testing.assert_array_equal(obs[:, :2], local_sensing(grid, pos, radius))
        np.testing.assert_array_equal(obs[:, 2:], windows(heur, pos, radius))
        assert obs[:, 2:].any()  # the heuristic channels carry something to compare
