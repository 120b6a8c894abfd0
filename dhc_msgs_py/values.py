"""The stack's plain values: what travels on each topic, as dataclasses with no ROS in them.

The world's and the agent's pure cores speak these, so they run and are tested without rclpy;
`codecs` turns them into standard ROS messages and back, validating everything it decodes.
"""

from __future__ import annotations

import dataclasses
import os
import zlib
from collections.abc import Sequence

import numpy as np

STATE_JOINING = 0  # waiting for every agent to be ready for this episode

STATE_RUNNING = 1

STATE_EPISODE_DONE = 2

STATE_ALL_DONE = 3

STATE_NAMES = ("joining", "running", "episode done", "all done")

# How the agents' round messages travel: through the world's relay (the simulated radio medium,
# into each agent's inbox), or directly (each agent subscribes to the comm topics of the agents it
# senses). The world announces its mode with each episode; the index is what travels.
COMM_MODES = ("relay", "direct")

# Bounds every decoder checks, so that nothing out of them reaches a core.
# A message is a GRU hidden state (e, e'): each value lies in [-1, 1]. The slack covers float
# rounding; a finite but huge value (3e38) would turn a receiver's attention, and from then on its
# hidden state and Q-values, into NaN.
MESSAGE_LIMIT = 1.0 + 1e-3
MAX_MESSAGE_DIM = 4096  # values in one message (the paper's network: 256)
MAX_MAP_SIDE = 4096  # rows or columns of a map (the heuristic of a bigger one would take an agent minutes)
# Malformed messages an agent may report having dropped between two of its actions: a count beyond
# any queue's drain rate is not a report but a lie (a flood counts within it).
MAX_REPORTED_MALFORMED = 1_000_000


class MessageError(ValueError):
    """A message that cannot be used; `field` names what is wrong, `sender` is known or None."""

    def __init__(self, kind: str, field: str, problem: str, sender: int | None = None):
        self.kind = kind
        self.field = field
        self.sender = sender
        who = f" from agent {sender}" if sender is not None else ""
        super().__init__(f"{kind} message{who}: field '{field}': {problem}")


@dataclasses.dataclass
class CommMessage:
    """One agent's message of one communication round (round 1 carries e, round 2 carries e')."""

    episode: int
    tick: int
    round: int
    sender: int
    vector: np.ndarray  # (D,) float32


@dataclasses.dataclass
class InboxBundle:
    """Round-`round` messages of tick `tick` for one receiver: row k of `vectors` is from `senders[k]`."""

    episode: int
    tick: int
    round: int
    senders: list[int]
    vectors: np.ndarray  # (m, D) float32

    def messages(self) -> list[CommMessage]:
        return [
            CommMessage(self.episode, self.tick, self.round, int(s), self.vectors[k])
            for k, s in enumerate(self.senders)
        ]


def bundle(messages: Sequence[CommMessage]) -> InboxBundle:
    """One bundle from messages of one episode, tick and round (at least one)."""
    first = messages[0]
    if any((m.episode, m.tick, m.round) != (first.episode, first.tick, first.round) for m in messages):
        raise ValueError("a bundle holds messages of one episode, tick and round")
    vectors = np.stack([np.asarray(m.vector, dtype=np.float32).reshape(-1) for m in messages])
    return InboxBundle(first.episode, first.tick, first.round, [int(m.sender) for m in messages], vectors)


@dataclasses.dataclass
class Sensing:
    """What the world tells one agent at a tick: its own window and the agents near it."""

    episode: int
    tick: int
    agent: int
    position: np.ndarray  # (2,) int64 (row, col)
    window: np.ndarray  # (2, k, k) uint8: channel 0 other agents, 1 obstacles
    others: list[tuple[int, int, int]]  # (id, d_row, d_col) within Chebyshev sensing radius
    # The agent's goal for this tick (row, col); it moves in lifelong mode, with no new announcement.
    # None: not told (the announced goal holds).
    goal: np.ndarray | None = None


@dataclasses.dataclass
class ActionMessage:
    """An agent's action for a tick and its counters for that tick."""

    episode: int
    tick: int
    agent: int
    action: int
    skipped: int = 0  # neighbour messages that did not come within the timeout
    received: int = 0  # messages the agent received for this tick (sensing + inbox)
    malformed: int = 0  # malformed messages it dropped since its last report
    escaped: int = 0  # 1 when this action is an escape draw rather than the argmax


@dataclasses.dataclass
class EpisodeInfo:
    """What every agent needs before tick 0: the episode id, its map (by checksum) and the goals."""

    episode: int
    max_steps: int
    map_crc32: int
    map_shape: tuple[int, int]
    goals: np.ndarray  # (n, 2) int64
    seed: int = 0  # run seed: keys the agents' action-selection draws with (episode, agent, tick)
    comm: str = COMM_MODES[0]  # one of COMM_MODES: how the agents' messages travel in this run
    run: int = 0  # the announcing world run's id (new_run_id): tells two runs' announcements apart

    @property
    def num_agents(self) -> int:
        return int(self.goals.shape[0])


def map_crc32(grid: np.ndarray) -> int:
    """Checksum that ties an episode announcement to its OccupancyGrid."""
    return zlib.crc32(np.ascontiguousarray(np.asarray(grid, dtype=np.uint8)).tobytes())


def new_run_id() -> int:
    """A world run's id: random, 1..2^31-1 (it travels in an unsigned 32-bit header field)."""
    return int.from_bytes(os.urandom(4), "little") % (2**31 - 1) + 1


def episode_key(info: EpisodeInfo) -> int:
    """31-bit checksum of a whole announcement, run id included, echoed in `Ready`: a world counts
    readiness only for what it announced itself, never for another run's announcement under the
    same episode number (a restarted world numbers its episodes from 0 again, maybe with the same
    instance)."""
    head = [info.episode, info.max_steps, info.map_crc32, *info.map_shape, info.seed, info.run]
    if info.comm != COMM_MODES[0]:
        head.append(COMM_MODES.index(info.comm))
    head = np.array(head, dtype=np.int64)
    body = np.ascontiguousarray(np.asarray(info.goals, dtype=np.int64))
    return zlib.crc32(body.tobytes(), zlib.crc32(head.tobytes())) & 0x7FFFFFFF


@dataclasses.dataclass
class Ready:
    agent: int
    episode: int  # the episode the agent has map + goal + heuristic for, -1 for none
    linked: bool  # it sees a peer on each of its topics (discovery done on its side)
    pid: int = 0
    key: int = 0  # episode_key of the announcement it is ready for (0 for none)
    # Its network, so the world refuses at the join an agent whose messages the others cannot read:
    fingerprint: int = 0  # 31-bit hash of the whole architecture (NetConfig.fingerprint)
    message_dim: int = 0  # values per message (the hidden size)
    rounds: int = 0  # communication rounds per tick


@dataclasses.dataclass
class Status:
    episode: int
    tick: int
    max_steps: int
    on_goal: int
    state: int
    positions: np.ndarray  # (n, 2)

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state] if 0 <= self.state < len(STATE_NAMES) else f"?{self.state}"
