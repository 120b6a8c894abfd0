"""Many agent nodes in one process (`dhc-agent --ids 0-63`), their network calls batched per phase.

Each hosted `AgentNode` keeps its own core, topics and timers; what changes is when the cores
run. Their sensing and inbox callbacks only queue the event (`QueuingCore`); the host lets the
executor deliver what has arrived, then runs the queue a phase at a time:

- sensings: the observations and hidden states of every queued agent are encoded in one
  call (`encode_many`), then each core runs its `on_sensing` as usual and finds its message
  ready;
- inbox bundles: every queued bundle is handed to its core, the agents whose round is now
  complete get their round in one call (`comm_round_many`, each agent with its own
  neighbours' messages), the Q-values of those that finished their last round in one more
  (`q_values` over the rows), then each core goes on as usual.

A core asks its network through `Prepared`, which hands back the batched result when the
call's inputs are the ones it was computed from and computes the call itself otherwise (a
round completed by a timer, a sensing that came before its announcement, a swapped
checkpoint): the batching changes when the numbers are computed, never which. The host
waits for a phase's events until every agent that can get one has it, or until the
executor has been idle for `LINGER_S`.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from dhc_ros.agent.core import AgentCore
from sim_world.sensing import assemble

if TYPE_CHECKING:
    from dhc_ros.agent.node import AgentNode

LINGER_S = 0.002  # how long an idle executor may still bring events of the phase being gathered
IDLE_SPIN_S = 0.5  # the wait with nothing queued (bounded: a signal ends the host promptly)


class Prepared:
    """A core's network, answering with results the host computed in a batch (see module docstring)."""

    def __init__(self, policy):
        self.inner = policy
        self._encode: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # obs, hidden, e
        self._round: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # own, msgs, updated
        self._q: tuple[np.ndarray, np.ndarray] | None = None  # message, q
        self.hits = 0
        self.misses = 0

    def __getattr__(self, name):  # config, selection, metadata, backend, initial_hidden, ...
        return getattr(self.inner, name)

    def encode(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        ready, self._encode = self._encode, None
        if ready is not None and np.array_equal(ready[0], obs) and np.array_equal(ready[1], hidden):
            self.hits += 1
            return ready[2]
        self.misses += 1
        return self.inner.encode(obs, hidden)

    def comm_round(self, own: np.ndarray, neighbour_messages: np.ndarray) -> np.ndarray:
        ready, self._round = self._round, None
        if ready is not None and ready[0] is own and np.array_equal(ready[1], neighbour_messages):
            self.hits += 1
            return ready[2]
        self.misses += len(neighbour_messages) > 0  # a round without neighbours computes nothing
        return self.inner.comm_round(own, neighbour_messages)

    def q_values(self, message: np.ndarray) -> np.ndarray:
        ready, self._q = self._q, None
        if ready is not None and ready[0] is message:
            self.hits += 1
            return ready[1]
        return self.inner.q_values(message)  # cheap, and asked per agent only without neighbours


class QueuingCore(AgentCore):
    """An agent core whose sensing and inbox events wait in the host's queues until their phase runs."""

    host: BatchHost

    def on_sensing(self, s, now: float) -> list:
        self.host.sensings.append((self, s))
        self.host.awaited.discard(self)
        return []

    def on_comms(self, messages, now: float) -> list:
        self.host.inboxes.append((self, messages))
        self.host.awaited.discard(self)
        return []

    def on_timer(self, now: float) -> list:
        # A wait that runs out while this agent's bundles sit in the host's queue: messages that came
        # before the deadline count, as they would have without the batching.
        self.host.take_queued(self)
        return AgentCore.on_timer(self, now)

    def run_sensing(self, s, now: float) -> list:
        return AgentCore.on_sensing(self, s, now)

    def encode_inputs(self, s) -> tuple[np.ndarray, np.ndarray] | None:
        """The (observation, hidden state) `on_sensing(s)` will encode, or None if it will not encode."""
        if self.ready_episode != s.episode or (self.tick is not None and s.tick == self.tick):
            return None
        if self.tick is not None and s.tick < self.tick:
            hidden = self.policy.initial_hidden(1)[0]  # the episode starts over
        elif self.waiting and self.message is not None:
            hidden = self.message  # the tick in progress is abandoned: its message is the state
        else:
            hidden = self.hidden
        if s.goal is not None and not np.array_equal(s.goal, self.goal):
            self._set_goal(s.goal)  # lifelong: on_sensing would move it first; the batch encodes the new one
        return assemble(s.window, self._heuristic_window(s.position)), hidden

    def take(self, messages) -> None:
        for m in messages:
            self._take(m)

    def round_inputs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(own message, neighbours' messages) of the round `on_timer` would compute now, if every
        neighbour's message is in; None otherwise (waiting, idle, or a round without neighbours)."""
        if not self.waiting or not self.neighbours or self._missing():
            return None
        got = self._buffer[(self.episode.episode, self.tick, self.phase)]
        return self.message, np.stack([got[j] for j in sorted(self.neighbours)])


def node_class(base: type[AgentNode]) -> type[AgentNode]:
    """`base` (AgentNode or a subclass of it) with the queuing core."""
    return type(f"Batched{base.__name__}", (base,), {"core_class": QueuingCore})


class BatchHost:
    """The executor loop of one-process hosting, with the batched phases."""

    def __init__(self, nodes: list[AgentNode], executor):
        self.nodes = {node.core: node for node in nodes}
        self.executor = executor
        self.sensings: list[tuple[QueuingCore, object]] = []
        self.inboxes: list[tuple[QueuingCore, list]] = []
        self.awaited: set[QueuingCore] = set()  # agents whose event of the phase being gathered is still due
        self.batches = {"encode": [0, 0], "round": [0, 0], "q": [0, 0]}  # calls, rows
        for core in self.nodes:
            core.host = self
        for node in nodes:
            executor.add_node(node)

    def spin_once(self) -> None:
        """Deliver events; once a phase's events are in (or the executor went idle), run them."""
        if not self.sensings and not self.inboxes:
            self.executor.spin_once(timeout_sec=IDLE_SPIN_S)
            if not self.sensings and not self.inboxes:
                return
        self.awaited = self._awaited()
        self.awaited.difference_update(core for core, _ in self.sensings or self.inboxes)
        while self.awaited:
            queued = len(self.sensings) + len(self.inboxes)
            self.executor.spin_once(timeout_sec=LINGER_S)
            if len(self.sensings) + len(self.inboxes) == queued:
                break  # idle for LINGER_S (or another callback ran): go with what came
        self.awaited = set()
        self.run_queued()

    def _awaited(self) -> set[QueuingCore]:
        """The agents that can get an event of the phase that began arriving: for sensings every agent
        with an episode, for inbox bundles every agent waiting for a neighbour's message."""
        if self.sensings:
            return {core for core in self.nodes if core.ready_episode >= 0}
        return {core for core in self.nodes if core.waiting and core.neighbours and core._missing()}

    def take_queued(self, core: QueuingCore) -> None:
        """Hand `core` its queued inbox bundles now (its round's wait ran out)."""
        mine = [messages for c, messages in self.inboxes if c is core]
        if mine:
            self.inboxes = [(c, messages) for c, messages in self.inboxes if c is not core]
            for messages in mine:
                core.take(messages)

    def run_queued(self) -> None:
        while self.sensings or self.inboxes:
            sensings, self.sensings = self.sensings, []
            self._run_sensings(sensings)
            inboxes, self.inboxes = self.inboxes, []
            self._run_inboxes(inboxes)

    def _run_sensings(self, sensings: list) -> None:
        todo = []
        for core, s in sensings:
            inputs = core.encode_inputs(s)
            if inputs is not None:
                todo.append((core, *inputs))
        for policy, group in _by_policy(todo):
            messages = policy.encode_many(np.stack([obs for _, obs, _ in group]), np.stack([h for _, _, h in group]))
            self._count("encode", len(group))
            for (core, obs, hidden), e in zip(group, messages, strict=True):
                core.policy._encode = (obs, hidden, e)
        now = time.monotonic()
        for core, s in sensings:
            self.nodes[core]._publish(core.run_sensing(s, now))

    def _run_inboxes(self, inboxes: list) -> None:
        cores = list(dict.fromkeys(core for core, _ in inboxes))
        for core, messages in inboxes:
            core.take(messages)
        todo = [(core, *inputs) for core in cores if (inputs := core.round_inputs()) is not None]
        for policy, group in _by_policy(todo):
            updated = policy.comm_round_many(np.stack([own for _, own, _ in group]), [m for _, _, m in group])
            self._count("round", len(group))
            last = [k for k, (core, _, _) in enumerate(group) if core.phase == policy.config.comm_rounds]
            q = policy.q_values(updated[last]) if last else None
            if last:
                self._count("q", len(last))
            for k, (core, own, msgs) in enumerate(group):
                core.policy._round = (own, msgs, updated[k])
            for row, k in enumerate(last):
                prepared = group[k][0].policy
                prepared._q = (prepared._round[2], q[row])
        now = time.monotonic()
        for core in cores:
            self.nodes[core]._publish(core.on_timer(now))

    def _count(self, phase: str, rows: int) -> None:
        self.batches[phase][0] += 1
        self.batches[phase][1] += rows

    def summary(self) -> str:
        parts = [f"{phase} {n} calls, {rows / max(n, 1):.1f} agents each" for phase, (n, rows) in self.batches.items()]
        preps = [core.policy for core in self.nodes if isinstance(core.policy, Prepared)]
        hits, misses = sum(p.hits for p in preps), sum(p.misses for p in preps)
        return f"batched network calls: {'; '.join(parts)}; batched results used {hits}, per-agent calls {misses}"


def _by_policy(todo: list) -> list:
    """Groups of (core, ...) rows sharing one network; a core is (re)wrapped in `Prepared` on the way
    (a checkpoint swapped in at an episode start replaced its wrapper)."""
    groups: dict[int, tuple[object, list]] = {}
    for row in todo:
        core = row[0]
        if not isinstance(core.policy, Prepared):
            core.policy = Prepared(core.policy)
        groups.setdefault(id(core.policy.inner), (core.policy.inner, []))[1].append(row)
    return list(groups.values())


def host(nodes: list[AgentNode], executor) -> BatchHost:
    """Wrap every node's network and return the host; `spin_once` it while rclpy is ok."""
    for node in nodes:
        node.core.policy = Prepared(node.core.policy)
    return BatchHost(nodes, executor)


def log_summary(batch_host: BatchHost) -> None:
    print(f"dhc-agent: {batch_host.summary()}", file=sys.stderr, flush=True)
