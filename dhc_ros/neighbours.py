"""Who talks to whom: the spec's neighbour rule, batched and from one agent's own sensing.

j is a neighbour of i when j is among the `k` agents nearest to i (Euclidean, over all
agents, ties to the lower id) and inside i's field of view (Chebyshev <= radius). The
ranking runs before the window test, so an agent just outside the window can take a
place and lower the count; agents up to Chebyshev radius + 1 decide it exactly.
Squared distances are integers, so ranking by `(d^2, id)` is exact.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

SENSING_RADIUS = 5  # Chebyshev range an agent must know of others to apply the rule exactly


def neighbour_mask(positions: np.ndarray, k: int = 2, radius: int = 4) -> np.ndarray:
    """`(n, n)` bool, `[i, j]` True when j is a neighbour of i (diagonal False)."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    n = pos.shape[0]
    diff = pos[None, :, :] - pos[:, None, :]
    d2 = (diff**2).sum(-1)
    key = d2 * n + np.arange(n)[None, :]  # exact lexicographic (d^2, id)
    np.fill_diagonal(key, -1)  # self first, then the k nearest others
    order = np.argsort(key, axis=1, kind="stable")[:, 1 : k + 1]
    mask = np.zeros((n, n), dtype=bool)
    mask[np.arange(n)[:, None], order] = True
    mask &= np.abs(diff).max(-1) <= radius
    np.fill_diagonal(mask, False)
    return mask


def select_neighbours(others: Iterable[tuple[int, int, int]], k: int = 2, radius: int = 4) -> list[int]:
    """Neighbour ids of one agent from what it senses: `(id, d_row, d_col)` of other agents
    within Chebyshev `radius + 1`, positions relative to the agent. Sorted by rank."""
    ranked = sorted((dr * dr + dc * dc, aid, dr, dc) for aid, dr, dc in others)
    return [aid for _, aid, dr, dc in ranked[:k] if max(abs(dr), abs(dc)) <= radius]


def sensed_agents(positions: np.ndarray, i: int, radius: int = SENSING_RADIUS) -> list[tuple[int, int, int]]:
    """`(id, d_row, d_col)` of every other agent within Chebyshev `radius` of agent i."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    rel = pos - pos[i]
    near = np.flatnonzero(np.abs(rel).max(-1) <= radius)
    return [(int(j), int(rel[j, 0]), int(rel[j, 1])) for j in near if j != i]
