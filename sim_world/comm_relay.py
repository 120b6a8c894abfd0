"""The radio medium between agents: who hears whom, and a lossy-link hook for tests.

Each agent publishes its round messages on its own comm topic; the relay forwards each
one to the inbox of every agent within Chebyshev `comm_range` of the sender at that
tick. So an agent receives only the messages of agents near it (a handful), never all
of them. A neighbour is always within the field of view (Chebyshev <= 4: the spec's
window test), so a range of 4 loses nothing; the agents still sense up to 5 (from the
world) to apply the neighbour rule exactly. Messages are forwarded as they arrive, not
bundled: a bundle would have to wait for its slowest (or dead) sender.

`drop_probability` drops each (sender, receiver) delivery independently, seeded, and
counts it: the fault-injection hook for the agents' message timeouts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dhc_msgs_py.codecs import CommMessage


@dataclasses.dataclass
class RelayCounters:
    forwarded: int = 0  # deliveries made (one message to one receiver)
    dropped: int = 0  # deliveries dropped on purpose (drop_probability)
    stale: int = 0  # messages for a tick or episode the world is not at
    received: int = 0  # valid messages received from senders


class CommRelay:
    """Routing decisions only; the world node does the publishing."""

    def __init__(self, comm_range: int = 4, drop_probability: float = 0.0, seed: int = 0):
        if comm_range < 0:
            raise ValueError(f"comm_range must be >= 0, got {comm_range}")
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {drop_probability}")
        self.comm_range = comm_range
        self.drop_probability = drop_probability
        self._rng = np.random.default_rng(seed)
        self.counters = RelayCounters()
        self._key: tuple[int, int] | None = None
        self._positions: np.ndarray | None = None

    def set_tick(self, episode: int, tick: int, positions: np.ndarray) -> None:
        """Positions of tick `tick`: from now on only that tick's messages are forwarded."""
        self._key = (episode, tick)
        self._positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)

    def route(self, m: CommMessage) -> list[int]:
        """Receivers of `m` (its sender excluded), after drops."""
        if self._positions is None or (m.episode, m.tick) != self._key or m.sender >= len(self._positions):
            self.counters.stale += 1
            return []
        self.counters.received += 1
        gap = np.abs(self._positions - self._positions[m.sender]).max(axis=1)
        receivers = np.flatnonzero(gap <= self.comm_range)
        receivers = receivers[receivers != m.sender]
        if self.drop_probability > 0 and len(receivers):
            keep = self._rng.random(len(receivers)) >= self.drop_probability
            self.counters.dropped += int((~keep).sum())
            receivers = receivers[keep]
        self.counters.forwarded += len(receivers)
        return receivers.tolist()
