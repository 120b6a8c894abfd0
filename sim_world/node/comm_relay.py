"""The radio medium between agents: who hears whom, bundled per receiver, and a lossy-link hook for tests.

Each agent publishes its round messages on its own comm topic; the relay delivers each
one to the inbox of every agent within Chebyshev `comm_range` of the sender at that
tick. So an agent receives only the messages of agents near it (a handful), never all
of them. A neighbour is always within the field of view (Chebyshev <= 4: the spec's
window test), so a range of 4 loses nothing; the agents still sense up to 5 (from the
world) to apply the neighbour rule exactly.

Bundles: a receiver gets one inbox sample per round holding the round's messages of
every agent in its range, sent the moment the last of them arrives. The relay expects
only senders the world has not marked lost, so a known-dead agent delays nobody; one
that is alive but silent holds a bundle at most `bundle_wait` seconds after its first
message came, then the bundle goes with what came and each later message follows alone
(the agent's own `msg_timeout` decides whether it is still of use). The wait costs a
normal tick nothing: the world waits for the slow sender's action anyway, and an agent
that just died costs the world its `action_timeout` in that tick, then counts as lost.
It only has to stay below the agents' `msg_timeout`, or a receiver could give up on a
neighbour whose message sits in a held bundle. When all agents share one process their
messages of a round come one encode apart (64 agents: ~0.1-0.2 s), hence 0.5 s by
default. `bundle_wait` 0 sends every message alone the moment it arrives. The messages are the same either way,
so the agents' decisions are too: bundling only saves samples (one per receiver and
round instead of one per sender, receiver and round) and callbacks.

`drop_probability` drops each (sender, receiver) delivery independently and counts it:
the fault-injection hook for the agents' message timeouts. The drops are drawn from the
seed and the delivery's episode, tick, round, sender and receiver, so a run drops the same
deliveries whatever order the messages arrive in.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dhc_msgs_py.values import CommMessage, InboxBundle


@dataclasses.dataclass
class RelayCounters:
    forwarded: int = 0  # deliveries made (one message to one receiver)
    dropped: int = 0  # deliveries dropped on purpose (drop_probability)
    late: int = 0  # messages for a tick of this episode the world had already resolved (harmless)
    stale: int = 0  # messages for another episode, a tick not begun, or from an unknown sender
    received: int = 0  # valid messages received from senders for the current tick
    bundles: int = 0  # inbox samples sent (a bundle of one or more messages)
    partial: int = 0  # bundles sent at their `bundle_wait` deadline, without a silent sender's message
    stragglers: int = 0  # messages sent alone because their receiver's bundle had already gone


class _Pending:
    """One receiver's bundle of one round, being filled."""

    __slots__ = ("dropped", "messages", "sent", "since")

    def __init__(self):
        self.messages: dict[int, CommMessage] = {}
        self.dropped: set[int] = set()  # senders whose delivery to this receiver was dropped
        self.since: float | None = None  # arrival of its first message
        self.sent = False


class CommRelay:
    """Routing and bundling decisions only; the world node does the publishing."""

    def __init__(self, comm_range: int = 4, drop_probability: float = 0.0, seed: int = 0, bundle_wait: float = 0.5):
        if comm_range < 0:
            raise ValueError(f"comm_range must be >= 0, got {comm_range}")
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {drop_probability}")
        if bundle_wait < 0:
            raise ValueError(f"bundle_wait must be >= 0, got {bundle_wait}")
        self.comm_range = comm_range
        self.drop_probability = drop_probability
        self.seed = seed
        self.bundle_wait = bundle_wait
        self.counters = RelayCounters()
        self._key: tuple[int, int] | None = None  # the open tick, None between ticks
        self._begun: dict[int, int] = {}  # episode -> the last tick begun in it
        self._in_range: list[np.ndarray] = []  # sender -> its receivers (sender excluded)
        self._expected: list[frozenset[int]] = []  # receiver -> the senders its bundle waits for
        self._pending: dict[tuple[int, int], _Pending] = {}  # (receiver, round) -> bundle being filled

    def set_tick(self, episode: int, tick: int, positions: np.ndarray, expected: np.ndarray | None = None) -> None:
        """Positions of tick `tick`: from now on only that tick's messages are delivered.

        `expected[i]`: whether bundles wait for agent i (False for the agents the world has
        marked lost); default all."""
        self._key = (episode, tick)
        self._begun[episode] = tick
        while len(self._begun) > 8:
            self._begun.pop(next(iter(self._begun)))
        pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
        n = len(pos)
        gap = np.abs(pos[:, None, :] - pos[None, :, :]).max(axis=2)
        near = gap <= self.comm_range
        np.fill_diagonal(near, False)
        alive = np.ones(n, dtype=bool) if expected is None else np.asarray(expected, dtype=bool).reshape(n)
        self._in_range = [np.flatnonzero(near[i]) for i in range(n)]
        self._expected = [frozenset(np.flatnonzero(near[:, j] & alive).tolist()) for j in range(n)]
        self._pending = {}

    def close_tick(self) -> None:
        """The world resolved the open tick: its messages are late from now on."""
        self._key = None
        self._pending = {}

    def route(self, m: CommMessage, now: float) -> list[tuple[int, InboxBundle]]:
        """Take sender `m.sender`'s message; return the (receiver, bundle) samples to send now."""
        if m.sender >= len(self._in_range) or (m.episode, m.tick) != self._key:
            if m.sender < len(self._in_range) and m.tick <= self._begun.get(m.episode, -1):
                self.counters.late += 1  # e.g. a round-2 message read after its tick's last action
            else:
                self.counters.stale += 1
            return []
        self.counters.received += 1
        receivers = self._in_range[m.sender]
        keep = self._keep(m) if self.drop_probability > 0 else None
        out = []
        for j in receivers.tolist():
            dropped = keep is not None and not keep[j]
            if dropped:
                self.counters.dropped += 1
            else:
                self.counters.forwarded += 1
            if self.bundle_wait <= 0:
                if not dropped:
                    out.append((j, self._send([m])))
                continue
            slot = self._pending.setdefault((j, m.round), _Pending())
            if slot.sent:
                if not dropped:
                    self.counters.stragglers += 1
                    out.append((j, self._send([m])))
                continue
            if dropped:
                slot.dropped.add(m.sender)  # settled: the bundle does not wait for it
            else:
                slot.messages.setdefault(m.sender, m)
            if slot.since is None:
                slot.since = now
            if all(i in slot.messages or i in slot.dropped for i in self._expected[j]):
                bundle = self._close(slot)
                if bundle is not None:
                    out.append((j, bundle))
        return out

    def flush(self, now: float) -> list[tuple[int, InboxBundle]]:
        """Bundles whose `bundle_wait` is over, with what came (their silent senders' messages follow alone)."""
        out = []
        for (j, _rnd), slot in self._pending.items():
            if not slot.sent and slot.since is not None and now - slot.since >= self.bundle_wait:
                bundle = self._close(slot)
                if bundle is not None:
                    self.counters.partial += 1
                    out.append((j, bundle))
        return out

    def next_deadline(self) -> float | None:
        """When the earliest open bundle is due (None: none is open)."""
        due = [s.since + self.bundle_wait for s in self._pending.values() if not s.sent and s.since is not None]
        return min(due) if due else None

    def _close(self, slot: _Pending) -> InboxBundle | None:
        slot.sent = True
        if not slot.messages:
            return None  # every delivery to it was dropped
        return self._send([slot.messages[i] for i in sorted(slot.messages)])

    def _send(self, messages: list[CommMessage]) -> InboxBundle:
        self.counters.bundles += 1
        first = messages[0]
        vectors = np.stack([np.asarray(m.vector, dtype=np.float32).reshape(-1) for m in messages])
        return InboxBundle(first.episode, first.tick, first.round, [m.sender for m in messages], vectors)

    def _keep(self, m: CommMessage) -> np.ndarray:
        return delivery_kept(
            self.seed, m.episode, m.tick, m.round, m.sender, len(self._in_range), self.drop_probability
        )


# Many parameters on purpose: the key of one delivery, each part of it an argument.
def delivery_kept(seed: int, episode: int, tick: int, rnd: int, sender: int, n: int, p: float) -> np.ndarray:  # noqa: PLR0913, PLR0917
    """`(n,)` bool, per receiver: whether the relay delivers sender's round-`rnd` message of that tick.
    A function of the delivery alone, so a reference run can replay the same losses."""
    return np.random.default_rng([seed, episode, tick, rnd, sender]).random(n) >= p
