"""A sum tree for prioritized replay, vectorised over batches with numpy.

The tree is an implicit binary heap over a power-of-two number of leaves: node 1 is
the root, node `i` has children `2i` and `2i + 1`, leaf `j` is node `size + j`. Each
node holds the sum and the minimum of the priorities below it, so sampling by prefix
sum and the smallest priority (for importance weights) cost `O(log n)` per item, and
a batch of updates or queries walks the levels once for the whole batch.

A leaf with priority 0 is empty: it is never sampled and does not count for the minimum.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    """Priorities of `capacity` slots with batch `update`, `find` (prefix sums) and `sample`."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"SumTree capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        size = 1
        while size < self.capacity:
            size *= 2
        self.size = size
        self.depth = size.bit_length() - 1  # levels below the root
        self.sums = np.zeros(2 * size, dtype=np.float64)
        self.mins = np.full(2 * size, np.inf, dtype=np.float64)

    # ------------------------------------------------------------------ queries

    @property
    def total(self) -> float:
        """Sum of all priorities."""
        return float(self.sums[1])

    @property
    def min(self) -> float:
        """Smallest non-zero priority (`inf` when the tree is empty)."""
        return float(self.mins[1])

    @property
    def count(self) -> int:
        """Number of slots with a non-zero priority."""
        return int(np.count_nonzero(self.sums[self.size : self.size + self.capacity]))

    def get(self, indices) -> np.ndarray:
        """Priorities of the given slots."""
        return self.sums[self.size + self._check(indices)]

    def priorities(self) -> np.ndarray:
        """All `capacity` leaf priorities (a copy)."""
        return self.sums[self.size : self.size + self.capacity].copy()

    # ------------------------------------------------------------------ updates

    def update(self, indices, priorities) -> None:
        """Set the priorities of `indices`; with repeated indices the last value wins."""
        idx = self._check(indices)
        values = np.broadcast_to(np.asarray(priorities, dtype=np.float64), idx.shape)
        if idx.size == 0:
            return
        if not np.isfinite(values).all() or (values < 0).any():
            raise ValueError("priorities must be finite and >= 0")
        # Keep the last occurrence of each index so duplicates behave like a sequential loop.
        rev_unique, rev_pos = np.unique(idx[::-1], return_index=True)
        idx = rev_unique
        values = values[::-1][rev_pos]
        nodes = idx + self.size
        self.sums[nodes] = values
        self.mins[nodes] = np.where(values > 0, values, np.inf)
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            left = 2 * nodes
            self.sums[nodes] = self.sums[left] + self.sums[left + 1]
            self.mins[nodes] = np.minimum(self.mins[left], self.mins[left + 1])
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes // 2)

    # ------------------------------------------------------------------ sampling

    def find(self, prefix) -> np.ndarray:
        """Slot of each prefix value `v` in `[0, total)`: the first slot whose cumulative
        priority exceeds `v` (what `searchsorted(cumsum, v, side='right')` gives).
        Values at or beyond the total land on the last non-empty slot."""
        v = np.array(prefix, dtype=np.float64, copy=True).reshape(-1)
        if self.total <= 0:
            raise ValueError("cannot sample from an empty SumTree")
        node = np.ones(v.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * node
            left_sum = self.sums[left]
            # Go right when v passes the left subtree, unless rounding left nothing on the right.
            right = (v >= left_sum) & (self.sums[left + 1] > 0)
            v = np.where(right, v - left_sum, v)
            node = np.where(right, left + 1, left)
        return node - self.size

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """`batch_size` slots drawn with probability proportional to priority, one draw per
        equal stratum of the total (stratified, as prioritized replay usually samples)."""
        total = self.total
        bounds = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        return self.find(np.minimum(bounds, np.nextafter(total, 0.0)))

    # ------------------------------------------------------------------ internals

    def _check(self, indices) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise IndexError(f"SumTree slot out of range 0..{self.capacity - 1}: {idx.min()}..{idx.max()}")
        return idx
