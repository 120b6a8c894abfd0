"""One agent's tick logic, without ROS: sensing -> encode -> rounds of messages -> Q -> action.

`AgentCore` is driven by three events (a sensing, a neighbour's message, a timer) and
answers with what to publish, so the ROS node only adapts topics to it and a test can
run many cores against each other in memory. Per tick:

1. sensing(e, t) arrives: observation = own sensing + own heuristic window, message
   e = encode(obs, hidden); publish round 1 with e.
2. for each round r: wait for the round-r messages of the neighbours chosen by the
   spec's rule from the sensed agents; a neighbour whose message has not come within
   `msg_timeout` is skipped (counted); update the message with the ones present;
   publish round r + 1 (every agent publishes every round, neighbours or not). Round r
   waits until r timeouts after the tick began, at least one after the round began: a
   neighbour that waited out a lost message in round r - 1 sends its round-r message up
   to a timeout late, and is not given up for that (only the lost message is).
3. Q from the final message; publish the action chosen by the policy's action selection
   (`dhc_ros.policy.action_selection`: the argmax, or an escape draw keyed by the run seed,
   episode, agent and tick). The final message is the hidden state of the next tick.

Lifelong mode needs no announcement of its own: each sensing carries the agent's goal for that
tick; when it differs from the one the agent holds, the agent recomputes its own heuristic
channels before it encodes, and its hidden state carries on (as in the centralized runner).

Hidden state resets to zero with each new episode (and on a restart, since a fresh
process starts at zero). A newer sensing abandons a tick still waiting (counted): the
world has moved on. A neighbour that timed out is "suspect": later ticks wait for it
only `suspect_grace`, so a dead agent costs its neighbours one timeout, not one per tick.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import TYPE_CHECKING

import numpy as np

from dhc_msgs_py.values import (
    COMM_MODES,
    MAX_REPORTED_MALFORMED,
    ActionMessage,
    CommMessage,
    EpisodeInfo,
    Sensing,
    episode_key,
)
from dhc_ros.policy.action_selection import MODES, AgentSelector
from dhc_ros.policy.loader import AUTO, BACKENDS
from sim_world.sensing import assemble, heuristic_maps, select_neighbours

if TYPE_CHECKING:  # any backend: torch's DHCPolicy, OnnxPolicy or NumpyPolicy, the same per-agent API
    from dhc_ros.policy.inference import DHCPolicy


@dataclasses.dataclass
class AgentConfig:
    """How one agent node runs: its timeouts, action selection, backend and comm mode (the checkpoint
    and id are node parameters of their own)."""

    msg_timeout: float = dataclasses.field(
        default=2.0,
        metadata={
            "help": "seconds to wait for a neighbour's message of a round before skipping it (round r waits until "
            "r timeouts after the tick began: the neighbour may have waited as long in the rounds before)"
        },
    )
    suspect_grace: float = dataclasses.field(
        default=0.05, metadata={"help": "seconds to wait for a neighbour that timed out before (until it speaks again)"}
    )
    action_selection: str = dataclasses.field(
        default="", metadata={"help": "greedy | escape: override the checkpoint's action selection ('' keeps it)"}
    )
    backend: str = dataclasses.field(
        default=AUTO,
        metadata={
            "help": "auto | torch | onnx | numpy: who computes the network (auto: onnx, ONNX Runtime, for .npz "
            "files and the shipped model, so the agent never imports torch; torch for other .pt files)"
        },
    )

    comm: str = dataclasses.field(
        default=COMM_MODES[0],
        metadata={
            "help": "relay | direct: neighbours' messages come from the world's relay (this agent's inbox), or "
            "straight from the comm topics of the agents it senses; must match the world's comm"
        },
    )

    def __post_init__(self) -> None:
        if self.comm not in COMM_MODES:
            raise ValueError(f"comm must be one of {COMM_MODES}, got {self.comm!r}")
        if self.action_selection not in ("", *MODES):
            raise ValueError(f"action_selection must be one of {MODES} or '', got {self.action_selection!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")


IDLE = 0


class AgentCore:
    """State of one agent across ticks and episodes. Times are caller-supplied seconds."""

    def __init__(self, agent_id: int, policy: DHCPolicy, config: AgentConfig | None = None):
        self.agent_id = agent_id
        self.policy = policy
        self.config = config or AgentConfig()
        self.pending_policy: DHCPolicy | None = None  # swapped in at the next episode
        self.episode: EpisodeInfo | None = None
        self._heuristic: np.ndarray | None = None  # (4, H, W) for this agent's goal
        self._grid: np.ndarray | None = None  # the episode's map, for a goal that moves
        self.goal: np.ndarray | None = None  # the goal the heuristic is for
        self._padded: tuple[int, np.ndarray] | None = None  # (radius, the heuristic zero-padded by it)
        self._waiting_sensing: Sensing | None = None  # a sensing that came before its announcement
        self.hidden = policy.initial_hidden(1)[0]
        self.selector = AgentSelector(policy.selection.with_mode(self.config.action_selection), agent_id)
        self._sensing: Sensing | None = None  # the current tick's: where the agent stands, what it senses
        self.tick: int | None = None  # tick being processed or last done
        self.phase = IDLE  # 0 idle, r = waiting for round-r messages
        self.message: np.ndarray | None = None
        self.neighbours: list[int] = []
        self._round_start = 0.0
        self._tick_start = 0.0
        self._buffer: OrderedDict[tuple[int, int, int], dict[int, np.ndarray]] = OrderedDict()
        self.suspects: set[int] = set()
        self._tick_counts = {"skipped": 0, "received": 0}
        self._early: dict[int, int] = {}  # tick -> messages that came before its sensing
        self.malformed_unreported = 0
        self.counters = {
            "ticks": 0,
            "skipped": 0,
            "abandoned": 0,
            "stale": 0,
            "episodes": 0,
            "restarts": 0,  # episodes started over because their world did (see on_sensing)
            "malformed": 0,
        }

    # ------------------------------------------------------------------ episode set-up

    @property
    def ready_episode(self) -> int:
        """Episode this agent has its map, goal and heuristic for (-1: none)."""
        return self.episode.episode if self.episode is not None and self._heuristic is not None else -1

    @property
    def ready_key(self) -> int:
        """`episode_key` of the announcement behind `ready_episode` (0: none)."""
        return episode_key(self.episode) if self.ready_episode >= 0 else 0

    def set_episode(self, info: EpisodeInfo, grid: np.ndarray, now: float) -> list:
        """The world announced an episode and its map arrived: compute the own heuristic.

        A different announcement always wins, also one with the current id: a restarted world
        numbers from 0 again, maybe with another instance. The same one again changes nothing."""
        if info.num_agents <= self.agent_id:
            raise ValueError(f"episode {info.episode} has {info.num_agents} agents; this is agent {self.agent_id}")
        if self._heuristic is not None and _same_episode(self.episode, info):
            return []
        self.episode = info
        self._grid = grid
        self._set_goal(info.goals[self.agent_id])
        self._start_episode()
        pending, self._waiting_sensing = self._waiting_sensing, None
        if pending is not None and pending.episode == info.episode:
            return self.on_sensing(pending, now)
        return []

    def _set_goal(self, goal: np.ndarray) -> None:
        assert self._grid is not None
        self.goal = np.array(goal, dtype=np.int64)
        self._heuristic = heuristic_maps(self._grid, self.goal[None])[0]
        self._padded = None

    def forget_episode(self) -> None:
        """The world went away: no episode until the next `set_episode` (which starts afresh)."""
        self.episode = None
        self._heuristic = None
        self._grid = None
        self.goal = None
        self._padded = None
        self._waiting_sensing = None
        self.tick = None
        self.phase = IDLE
        self.message = None
        self._buffer.clear()
        self._early.clear()

    def _restart(self, tick: int) -> None:
        """The episode starts over at `tick`: fresh hidden state; messages for `tick` on are kept."""
        self.hidden = self.policy.initial_hidden(1)[0]
        assert self.episode is not None
        self.selector.start_episode(self.episode.seed, self.episode.episode)
        self.tick = None
        self.phase = IDLE
        self.message = None
        self.suspects.clear()
        for key in [k for k in self._buffer if k[1] < tick]:
            del self._buffer[key]
        self._early = {t: c for t, c in self._early.items() if t >= tick}
        self.counters["restarts"] += 1

    def _start_episode(self) -> None:
        if self.pending_policy is not None:
            self.policy, self.pending_policy = self.pending_policy, None
            self.selector = AgentSelector(self.policy.selection.with_mode(self.config.action_selection), self.agent_id)
        assert self.episode is not None
        self.hidden = self.policy.initial_hidden(1)[0]
        self.selector.start_episode(self.episode.seed, self.episode.episode)
        self.tick = None
        self.phase = IDLE
        self.message = None
        self.suspects.clear()
        self._buffer.clear()
        self._early.clear()
        self.counters["episodes"] += 1

    # ------------------------------------------------------------------ events

    def on_sensing(self, s: Sensing, now: float) -> list:
        """Start tick `s.tick`. Returns the messages to publish (CommMessage / ActionMessage)."""
        if self.ready_episode != s.episode:
            self._waiting_sensing = s  # its announcement or map is still on its way
            return []
        if self.tick is not None and s.tick == self.tick:
            self.counters["stale"] += 1
            return []
        if self.tick is not None and s.tick < self.tick:
            # One world sends its ticks in order: an earlier one comes from a world that started this
            # episode over (restarted, and announced the same episode): start it over too.
            self._restart(s.tick)
        if self.phase != IDLE:
            self.counters["abandoned"] += 1  # the world resolved that tick without us
            if self.message is not None:
                self.hidden = self.message
        self.tick = s.tick
        self._tick_counts = {"skipped": 0, "received": 1 + self._early.pop(s.tick, 0)}
        self._early = {t: c for t, c in self._early.items() if t > s.tick}
        self._drop_old_buffers()
        self._sensing = s
        if s.goal is not None and not np.array_equal(s.goal, self.goal):
            self._set_goal(s.goal)  # lifelong: a new goal for this tick on
        self._tick_start = now
        heuristic = self._heuristic_window(s.position)
        obs = assemble(s.window, heuristic)
        self.message = self.policy.encode(obs, self.hidden)
        self.neighbours = select_neighbours(s.others, self.policy.config.max_neighbours, self.policy.config.fov_radius)
        return [self._open_round(1, now), *self._advance(now)]

    def on_comm(self, m: CommMessage, now: float) -> list:
        """A neighbour's message from the inbox (validated by the caller)."""
        return self.on_comms([m], now)

    def on_comms(self, messages: list[CommMessage], now: float) -> list:
        """Several messages at once (one inbox bundle): the round goes on once, after all are in."""
        for m in messages:
            self._take(m)
        return self._advance(now) if self.phase != IDLE else []

    def _take(self, m: CommMessage) -> None:
        if self.episode is None or m.episode != self.episode.episode:
            self.counters["stale"] += 1
            return
        if self.tick is not None:
            if m.tick == self.tick and self.phase == IDLE:
                self.counters["stale"] += 1
                return  # that tick is done here
            if m.tick < self.tick:
                # Kept all the same (and dropped with the old ticks at the next sensing): the agents of
                # a restarted world may send its first ticks before this agent has their sensing.
                self.counters["stale"] += 1
        slot = self._buffer.setdefault((m.episode, m.tick, m.round), {})
        if m.sender in slot:
            self.counters["stale"] += 1  # a copy (replayed or duplicated): the first one counts, and is counted
            return
        slot[m.sender] = m.vector
        self.suspects.discard(m.sender)
        if m.tick == self.tick:
            self._tick_counts["received"] += 1
        else:
            self._early[m.tick] = self._early.get(m.tick, 0) + 1
        while len(self._buffer) > 16:  # messages for ticks we will never run
            self._buffer.popitem(last=False)

    def on_timer(self, now: float) -> list:
        return self._advance(now) if self.phase != IDLE else []

    def count_malformed(self) -> None:
        self.counters["malformed"] += 1
        self.malformed_unreported += 1

    @property
    def waiting(self) -> bool:
        return self.phase != IDLE

    def next_deadline(self) -> float | None:
        """When a wait would give up on the missing neighbours (None: not waiting)."""
        if self.phase == IDLE:
            return None
        missing = self._missing()
        if not missing:
            return None
        return max(self._deadline(j) for j in missing)

    # ------------------------------------------------------------------ internals

    def _heuristic_window(self, position: np.ndarray) -> np.ndarray:
        """`windows(heuristic, [position])[0]`, cut from a copy padded once per episode, not per tick."""
        assert self._heuristic is not None
        r = self.policy.config.fov_radius
        if self._padded is None or self._padded[0] != r:
            self._padded = (r, np.pad(self._heuristic, [(0, 0), (r, r), (r, r)]))
        row, col = int(position[0]), int(position[1])
        return self._padded[1][:, row : row + 2 * r + 1, col : col + 2 * r + 1]

    def _deadline(self, j: int) -> float:
        """When the current round gives up on neighbour j's message."""
        if j in self.suspects:
            return self._round_start + self.config.suspect_grace
        # The receiver cannot know whether j is still waiting for a message of round r - 1 (j learns
        # that only when its own wait ends, the moment it sends round r). So allow for it: j's round-r
        # message may come up to one timeout per earlier round after the tick began. Waiting one
        # timeout from this round's start only, a neighbour that skipped a lost message in round r - 1
        # was now and then skipped too: a second skip that no lost message explains.
        # Its cost: a round-r message lost after a prompt round r - 1 is given up up to a timeout later.
        latest_entry = self._tick_start + (self.phase - 1) * self.config.msg_timeout
        return max(self._round_start, latest_entry) + self.config.msg_timeout

    def _missing(self) -> list[int]:
        got = self._buffer.get((self.episode.episode, self.tick, self.phase), {})  # type: ignore[union-attr]
        return [j for j in self.neighbours if j not in got]

    def _open_round(self, rnd: int, now: float) -> CommMessage:
        self.phase = rnd
        self._round_start = now
        assert self.episode is not None and self.tick is not None and self.message is not None
        return CommMessage(self.episode.episode, self.tick, rnd, self.agent_id, self.message)

    def _advance(self, now: float) -> list:
        out: list = []
        assert self.episode is not None and self.tick is not None
        while self.phase != IDLE:
            missing = self._missing()
            if missing and any(now < self._deadline(j) for j in missing):
                return out
            got = self._buffer.get((self.episode.episode, self.tick, self.phase), {})
            present = sorted(j for j in self.neighbours if j in got)
            if missing:
                self._tick_counts["skipped"] += len(missing)
                self.counters["skipped"] += len(missing)
                self.suspects.update(missing)
            msgs = np.stack([got[j] for j in present]) if present else np.zeros((0, self.message.shape[0]), np.float32)
            self.message = self.policy.comm_round(self.message, msgs)
            if self.phase < self.policy.config.comm_rounds:
                out.append(self._open_round(self.phase + 1, now))
                continue
            q = self.policy.q_values(self.message)
            escapes = self.selector.escapes
            s = self._sensing
            assert s is not None
            on_goal = bool((np.asarray(s.position) == self.goal).all())
            action = self.selector.choose(q, s.position, on_goal, self.tick, s.window, self.episode.map_shape)
            self.hidden = self.message
            self.phase = IDLE
            self.counters["ticks"] += 1
            # The world refuses a report beyond the bound: a longer flood is reported over several actions.
            malformed = min(self.malformed_unreported, MAX_REPORTED_MALFORMED)
            out.append(
                ActionMessage(
                    self.episode.episode,
                    self.tick,
                    self.agent_id,
                    action,
                    skipped=self._tick_counts["skipped"],
                    received=self._tick_counts["received"],
                    malformed=malformed,
                    escaped=self.selector.escapes - escapes,
                )
            )
            self.malformed_unreported -= malformed
        return out

    def _drop_old_buffers(self) -> None:
        for key in [k for k in self._buffer if k[1] < (self.tick or 0)]:
            del self._buffer[key]


def _same_episode(a: EpisodeInfo | None, b: EpisodeInfo) -> bool:
    return (
        a is not None
        and (a.episode, a.max_steps, a.map_crc32, a.seed, a.comm, a.run)
        == (b.episode, b.max_steps, b.map_crc32, b.seed, b.comm, b.run)
        and tuple(a.map_shape) == tuple(b.map_shape)
        and np.array_equal(a.goals, b.goals)
    )
