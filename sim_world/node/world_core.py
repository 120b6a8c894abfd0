"""The world's episode loop, without ROS: announce, wait for the agents, tick, count, report.

`WorldCore` is driven by events (an agent's readiness, an action, a comm message, a
timer) and answers with what to publish, so `world_node` only adapts it to topics and a
test can run it against in-memory agents. Per episode:

1. announce: the map and the episode (id, step limit, map checksum, goals);
2. join: wait until every agent that is not lost says it is ready for this episode and
   linked (and the node sees it on its topics), or `join_timeout`;
3. tick t: send each agent its own sensing, collect the actions of tick t; a missing
   action after `action_timeout` is `stay` (counted) and its agent is marked lost: the
   world stops waiting for it until it speaks again (a late action, or a restarted agent
   answering a later sensing), so one dead agent costs one timeout, not one per tick;
   resolve with the core's collision rules (`World.step`), repeat until solved or the
   step limit; with no live agent (every one lost, or absent at the join timeout) for
   `no_agent_timeout`, the episode ends there, failed, instead of ticking on to the step
   limit with a full action timeout per tick;
4. report: success, steps, why it ended, every counter, and the trace (positions and actions).

An instance solved at its start ends at the announcement with 0 steps, as the centralized
runner counts it. Each world run draws a run id, announced with every episode and part of
its `episode_key`, so readiness for another run's announcement never counts, even for the
same instance under the same episode number.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Callable

import numpy as np

from dhc_msgs_py.values import (
    COMM_MODES,
    STATE_ALL_DONE,
    STATE_EPISODE_DONE,
    STATE_JOINING,
    STATE_RUNNING,
    ActionMessage,
    CommMessage,
    EpisodeInfo,
    Ready,
    Sensing,
    Status,
    episode_key,
    map_crc32,
    new_run_id,
)
from sim_world.instances import Instance, InstanceError, load_movingai, load_npz, random_instance
from sim_world.lifelong import GoalSequences
from sim_world.node.comm_relay import CommRelay
from sim_world.sensing import FOV_RADIUS, SENSING_RADIUS, sensed_agents
from sim_world.world import STEP_LIMIT, World


@dataclasses.dataclass
class WorldConfig:
    """The world node's settings (ROS parameters of `dhc-world`, flags of `dhc-launch`)."""

    instances: str = dataclasses.field(default="", metadata={"help": "test-set .npz (maps, starts, goals)"})
    index: int = dataclasses.field(default=0, metadata={"help": "first instance of the .npz to run"})
    count: int = dataclasses.field(default=1, metadata={"help": "instances to run in a row (-1: to the end)"})
    map: str = dataclasses.field(default="", metadata={"help": "MovingAI .map file (with scen)"})
    scen: str = dataclasses.field(default="", metadata={"help": "MovingAI .scen file (with map)"})
    random_seed: int = dataclasses.field(default=-1, metadata={"help": "seeded random instances (>= 0 to use)"})
    agents: int = dataclasses.field(default=8, metadata={"help": "agents of random / MovingAI instances"})
    size: int = dataclasses.field(default=20, metadata={"help": "side of random maps"})
    density: float = dataclasses.field(default=0.3, metadata={"help": "obstacle density of random maps"})
    max_steps: int = dataclasses.field(default=STEP_LIMIT, metadata={"help": "step limit of an episode"})
    action_timeout: float = dataclasses.field(
        default=10.0, metadata={"help": "seconds to wait for an agent's action; then it stays (counted)"}
    )
    join_timeout: float = dataclasses.field(
        default=120.0, metadata={"help": "seconds to wait for every agent to be ready before an episode"}
    )
    no_agent_timeout: float = dataclasses.field(
        default=20.0,
        metadata={
            "help": "seconds an episode goes on with no live agent (every one lost or absent) before it ends, failed"
        },
    )
    tick_rate: float = dataclasses.field(default=0.0, metadata={"help": "most ticks per second (0: no cap)"})
    result_path: str = dataclasses.field(
        default="", metadata={"help": "append each finished episode here as a JSON line (sim_world.node.results)"}
    )
    trace: bool = dataclasses.field(
        default=True, metadata={"help": "include positions and actions in the results file"}
    )
    comm_range: int = dataclasses.field(
        default=FOV_RADIUS, metadata={"help": "radio range (Chebyshev cells) of the comm relay"}
    )
    drop_probability: float = dataclasses.field(
        default=0.0, metadata={"help": "relay drops each delivery with this probability (fault test)"}
    )
    drop_seed: int = dataclasses.field(default=0, metadata={"help": "seed of the relay's drops"})
    bundle_wait: float = dataclasses.field(
        default=0.5,
        metadata={
            "help": "seconds the relay holds a receiver's round bundle for a silent sender in range "
            "(then sends what came; later messages follow alone); keep it below the agents' msg_timeout; "
            "0: every message alone"
        },
    )
    comm: str = dataclasses.field(
        default=COMM_MODES[0],
        metadata={
            "help": "relay | direct: agents' messages go through this node's relay (radio range comm_range, "
            "drops, bundles), or each agent subscribes to the comm topics of the agents it senses and this "
            "node relays nothing (announced with each episode; the agents must run the same mode)"
        },
    )
    progress: bool = dataclasses.field(default=True, metadata={"help": "print progress lines"})
    seed: int = dataclasses.field(
        default=0, metadata={"help": "run seed, announced with each episode: keys the agents' action-selection draws"}
    )
    lifelong: bool = dataclasses.field(
        default=False,
        metadata={
            "help": "lifelong MAPF: an agent on its goal gets its next one (told in its sensing); "
            "every episode runs to max_steps and reports throughput"
        },
    )
    goal_seed: int = dataclasses.field(
        default=0, metadata={"help": "lifelong: seed of the agents' goal generators, the same for every episode"}
    )

    def validate(self) -> WorldConfig:
        sources = [bool(self.instances), bool(self.map or self.scen), self.random_seed >= 0]
        if sum(sources) != 1:
            raise ValueError("give exactly one instance source: instances (.npz), map + scen, or random_seed >= 0")
        if bool(self.map) != bool(self.scen):
            raise ValueError("a MovingAI instance needs both map and scen")
        for name in ("max_steps",):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("action_timeout", "join_timeout", "no_agent_timeout"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("seed", "goal_seed"):
            if not 0 <= getattr(self, name) < 2**32:
                raise ValueError(f"{name} must be in 0..2^32-1, got {getattr(self, name)}")
        for name in ("tick_rate", "bundle_wait"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.comm not in COMM_MODES:
            raise ValueError(f"comm must be one of {COMM_MODES}, got {self.comm!r}")
        if self.comm != "relay" and self.drop_probability > 0:
            raise ValueError(
                f"drop_probability {self.drop_probability} needs comm relay: it drops the relay's deliveries, "
                f"and with comm {self.comm} the world relays nothing"
            )
        return self


def load_instances(config: WorldConfig) -> list[Instance]:
    """The instances a config names; all must have the same number of agents."""
    config.validate()
    if config.instances:
        # Only the instances run are built and validated (a 200-instance set took seconds for one).
        chosen = load_npz(config.instances, None if config.count < 0 else config.count, start=config.index)
    elif config.map:
        chosen = [load_movingai(config.map, config.scen, config.agents)]
    else:
        rng = np.random.default_rng(config.random_seed)
        count = max(config.count, 1)
        chosen = [
            random_instance(rng, config.size, config.agents, config.density, f"random_s{config.random_seed}[{i}]")
            for i in range(count)
        ]
    if len({inst.num_agents for inst in chosen}) != 1:
        raise InstanceError("all instances of one run must have the same number of agents")
    if config.lifelong:
        for inst in chosen:
            GoalSequences(inst, config.goal_seed)  # refuses a map where an agent can get no next goal
    return chosen


def sensings(world: World, episode: int) -> list[Sensing]:
    """Each agent's own sensing: its window, its position, the agents within Chebyshev 5."""
    windows = world.sensing(FOV_RADIUS)
    return [
        Sensing(
            episode,
            world.tick,
            i,
            world.positions[i].copy(),
            windows[i],
            sensed_agents(world.positions, i, SENSING_RADIUS),
            world.goals[i].copy(),
        )
        for i in range(world.num_agents)
    ]


# Why an episode ended (the summary's "end").
END_SOLVED = "solved"
END_STEP_LIMIT = "step_limit"
END_NO_AGENT = "no_agent"  # no live agent for no_agent_timeout


class EpisodeStats:
    """Every counter of one episode; `summary()` is its JSON."""

    def __init__(self, n: int):
        self.action_timeouts = [0] * n  # ticks the world waited the full action_timeout for the agent
        self.missing_actions = [0] * n  # ticks without the agent's action (it stayed)
        self.late_actions = [0] * n
        self.duplicate_actions = [0] * n
        self.rejoins = [0] * n
        self.msg_timeouts = [0] * n  # neighbour messages the agent skipped (it reports them)
        self.agent_malformed = [0] * n  # malformed messages the agent dropped (it reports them)
        self.received = [0] * n  # messages the agent received (sensing + inbox), summed over ticks
        self.reports = [0] * n  # actions received in time (ticks the agent reported)
        self.escapes = [0] * n  # actions that were escape draws (the agent reports them)
        # readiness for an announcement this world never made (a spoof followed, or a second world)
        self.foreign_ready = [0] * n
        # announcements of another run the world heard on /dhc/episode (a spoof, or a second world): the
        # direct sign, since the world answers with its own at once and the agents' readiness for the
        # other may then never reach it
        self.foreign_announcements = 0
        self.first_tick: float | None = None  # when tick 0 began (every agent ready, or the join timeout)
        self.absent_at_start: list[int] = []
        self.malformed: dict[str, int] = {}  # topic -> malformed messages the world dropped
        self.malformed_senders: dict[str, dict[str, int]] = {}  # topic -> claimed sender ('?': none) -> count
        self.auth_rejected: dict[str, int] = {}  # topic -> messages without a valid tag (key mode)
        self.relay_start = {}
        self.tick_times: list[float] = []
        self.start = time.monotonic()


class WorldCore:
    """The episode loop. Outputs are tuples: ("map", grid), ("episode", EpisodeInfo),
    ("sensing", agent, Sensing), ("inbox", receiver, InboxBundle), ("status", Status),
    ("result", summary dict), ("log", text)."""

    def __init__(
        self,
        instances: list[Instance],
        config: WorldConfig,
        linked: Callable[[int], bool] | None = None,
        run_id: int | None = None,
    ):
        if not instances:
            raise ValueError("no instances to run")
        self.instances = instances
        self.config = config
        self.run_id = new_run_id() if run_id is None else run_id
        self.num_agents = instances[0].num_agents
        self.linked = linked or (lambda _i: True)
        self.relay = CommRelay(config.comm_range, config.drop_probability, config.drop_seed, config.bundle_wait)
        self.ready: dict[int, Ready] = {}
        self.lost = [False] * self.num_agents
        self._all_lost_since: float | None = None  # when the last live agent was lost (None: one is live)
        # The network every agent must run, (fingerprint, message length, rounds): the most common one among
        # the agents ready for the first episode. An agent with another is refused until it runs this one.
        self.network: tuple[int, int, int] | None = None
        self.refused: dict[int, tuple[int, int, int]] = {}
        self._announced: set[int] = set()  # episode keys of this world's announcements
        self.results: list[dict] = []
        self.episode = -1
        self.key = 0  # episode_key of the current announcement
        self.state = STATE_JOINING
        self.world: World | None = None
        self.done = False
        self._stats = EpisodeStats(self.num_agents)
        self._trace_positions: list[np.ndarray] = []
        self._trace_goals: list[np.ndarray] = []
        self._ended_goals: dict[int, np.ndarray] = {}  # the last episode's final goals, for its last status
        self._trace_actions: list[np.ndarray] = []
        self._actions: dict[int, int] = {}
        self._phase_start = 0.0
        self._next_tick_at: float | None = None
        self._last_tick_start: float | None = None

    # ------------------------------------------------------------------ events

    def start(self, now: float) -> list:
        return self._announce(0, now)

    def on_ready(self, r: Ready, now: float) -> list:
        out: list = []
        if r.agent < self.num_agents:
            self.ready[r.agent] = r
            # While ticking (at the join, a restarted world still sees readiness for its predecessor's).
            if self.state == STATE_RUNNING and r.key and r.key not in self._announced:
                self._stats.foreign_ready[r.agent] += 1
                out.append(
                    (
                        "log",
                        f"agent {r.agent} is ready for an announcement this world never made (a spoofed "
                        "/dhc/episode or a second world in this domain and namespace)",
                    )
                )
            if self.network is None and self.state != STATE_JOINING:
                self.network = _network(r)  # nobody was ready for the first tick: the first to come sets it
            out += self._check_network(r.agent, now)
        return out + self.poll(now)

    def on_foreign_announcement(self) -> None:
        self._stats.foreign_announcements += 1

    def on_malformed(self, topic: str, sender: int | None = None, auth: bool = False) -> None:
        """A message the world dropped: `auth` for one without a valid tag."""
        counts = self._stats.auth_rejected if auth else self._stats.malformed
        counts[topic] = counts.get(topic, 0) + 1
        if not auth:
            who = self._stats.malformed_senders.setdefault(topic, {})
            key = "?" if sender is None else str(sender)
            who[key] = who.get(key, 0) + 1

    @property
    def message_dim(self) -> int | None:
        """Values per message of the accepted network (None until one is)."""
        return self.network[1] if self.network else None

    @property
    def rounds(self) -> int | None:
        return self.network[2] if self.network else None

    @property
    def relaying(self) -> bool:
        """Whether this world carries the agents' messages (comm relay); in direct mode it only needs
        each agent's action."""
        return self.config.comm == "relay"

    def on_comm(self, m: CommMessage, now: float) -> list:
        """Relay one agent's round message to the inboxes of the agents in range (bundled, see CommRelay)."""
        if m.sender in self.refused or self.message_dim is None or m.vector.size != self.message_dim:
            self.relay.counters.stale += 1  # nobody could read it (the decoder refuses a wrong length once known)
            return []
        return [("inbox", j, b) for j, b in self.relay.route(m, now)]

    def on_action(self, a: ActionMessage, now: float) -> list:
        if self.world is None or a.episode != self.episode or a.agent >= self.num_agents or a.agent in self.refused:
            return []
        i = a.agent
        if self.state != STATE_RUNNING or a.tick < self.world.tick:
            self._stats.late_actions[i] += 1
            self._mark_alive(i)
            return []
        if a.tick > self.world.tick:
            return []  # cannot happen with an honest agent: it has not been told that tick
        if i in self._actions:
            self._stats.duplicate_actions[i] += 1
            return []
        self._mark_alive(i)
        self._actions[i] = a.action
        self._stats.msg_timeouts[i] += a.skipped
        self._stats.agent_malformed[i] += a.malformed
        self._stats.received[i] += a.received
        self._stats.reports[i] += 1
        self._stats.escapes[i] += a.escaped
        if all(j in self._actions or self.lost[j] for j in range(self.num_agents)):
            return self._resolve(now)
        return []

    def poll(self, now: float) -> list:
        """Timer: readiness, action deadlines, the tick-rate cap."""
        if self.done or self.world is None:
            return []
        if self.state == STATE_JOINING:
            waiting = [i for i in range(self.num_agents) if not self.lost[i] and not self._is_ready(i)]
            if not waiting:
                return self._settle_network(now) + self._begin_tick(now)
            if now - self._phase_start >= self.config.join_timeout:
                for i in waiting:
                    self._mark_lost(i, now)
                self._stats.absent_at_start = waiting
                note = ("log", f"episode {self.episode}: agents {waiting} not ready, starting without them")
                return [note, *self._settle_network(now), *self._begin_tick(now)]
            return []
        if self.state == STATE_RUNNING:
            since = self._all_lost_since
            if since is not None and now - since >= self.config.no_agent_timeout:
                note = f"episode {self.episode}: no live agent for {now - since:.1f} s, ending it as failed"
                return [("log", note), *self._finish(now, END_NO_AGENT)]
            if self._next_tick_at is not None:
                if now >= self._next_tick_at:
                    return self._begin_tick(now)
                return []
            if now - self._phase_start >= self.config.action_timeout:
                return self._resolve(now)
            return [("inbox", j, b) for j, b in self.relay.flush(now)] if self.relaying else []
        return []

    def goals_of(self, episode: int) -> np.ndarray:
        """The goals agents have in `episode` now (lifelong: they move), or had when it ended."""
        if self.world is not None and episode == self.episode:
            return self.world.goals
        return self._ended_goals.get(episode, self.instances[episode].goals)

    def waiting_on(self) -> list[int]:
        """Agents whose action of the current tick is still awaited."""
        return [i for i in range(self.num_agents) if i not in self._actions and not self.lost[i]]

    # ------------------------------------------------------------------ internals

    def _is_ready(self, i: int) -> bool:
        r = self.ready.get(i)
        return r is not None and r.episode == self.episode and r.key == self.key and r.linked and self.linked(i)

    def _settle_network(self, now: float) -> list:
        """Before the first tick: the most common network among the ready agents (a tie: the one of the
        lowest id) becomes the run's; agents with another are refused."""
        if self.network is None:
            ready = [_network(self.ready[i]) for i in range(self.num_agents) if self._is_ready(i)]
            if not ready:
                return []
            self.network = collections.Counter(ready).most_common(1)[0][0]
        return [line for i in sorted(self.ready) for line in self._check_network(i, now)]

    def _check_network(self, i: int, now: float) -> list:
        if self.network is None:
            return []
        net = _network(self.ready[i])
        if net == self.network:
            self.refused.pop(i, None)  # restarted with the run's network: it may rejoin
            return []
        if self.refused.get(i) == net:
            return []  # said already
        self.refused[i] = net
        # Nobody waits for it, and a team of refused agents has no live agent; it gets no sensing, and
        # its actions and messages are dropped.
        self._mark_lost(i, now)
        return [
            (
                "log",
                f"REFUSED agent {i}: its network ({_describe_network(net)}) cannot talk to the others' "
                f"({_describe_network(self.network)}); it stays in place until restarted with their checkpoint",
            )
        ]

    def _mark_alive(self, i: int) -> None:
        if self.lost[i]:
            self.lost[i] = False
            self._stats.rejoins[i] += 1
        self._all_lost_since = None

    def _mark_lost(self, i: int, now: float) -> None:
        self.lost[i] = True
        if all(self.lost) and self._all_lost_since is None:
            self._all_lost_since = now

    def _announce(self, episode: int, now: float) -> list:
        self.episode = episode
        inst = self.instances[episode]
        self.world = World(inst, self.config.max_steps, self.config.goal_seed if self.config.lifelong else None)
        self.state = STATE_JOINING
        self._phase_start = now
        self._next_tick_at = None
        self._stats = EpisodeStats(self.num_agents)
        self._stats.start = now  # the caller's clock, as every other time of the core
        self._stats.relay_start = dataclasses.asdict(self.relay.counters)
        self._trace_positions = [self.world.positions.copy()]
        self._trace_goals = [self.world.goals.copy()]
        self._trace_actions = []
        info = EpisodeInfo(
            episode,
            self.config.max_steps,
            map_crc32(inst.grid),
            inst.shape,
            inst.goals,
            self.config.seed,
            self.config.comm,
            self.run_id,
        )
        self.key = episode_key(info)
        self._announced.add(self.key)
        out = [("map", inst.grid), ("episode", info), ("status", self._status())]
        if self.world.solved:  # nothing to tick: 0 steps, as the centralized runner counts it
            return out + self._finish(now, END_SOLVED)
        return out + self.poll(now)

    def _status(self) -> Status:
        assert self.world is not None
        return Status(
            self.episode,
            self.world.tick,
            self.config.max_steps,
            int(self.world.on_goal().sum()),
            self.state,
            self.world.positions,
        )

    def _begin_tick(self, now: float) -> list:
        assert self.world is not None
        self.state = STATE_RUNNING
        self._next_tick_at = None
        self._actions = {}
        self._phase_start = now
        self._last_tick_start = now
        if self._stats.first_tick is None:
            self._stats.first_tick = now
        if self.relaying:
            expected = np.array([not lost for lost in self.lost])
            self.relay.set_tick(self.episode, self.world.tick, self.world.positions, expected)
        out: list = [("sensing", s.agent, s) for s in sensings(self.world, self.episode) if s.agent not in self.refused]
        out.append(("status", self._status()))
        return out

    def _resolve(self, now: float) -> list:
        assert self.world is not None
        actions = np.zeros(self.num_agents, dtype=np.int64)
        for i in range(self.num_agents):
            if i in self._actions:
                actions[i] = self._actions[i]
            else:
                self._stats.missing_actions[i] += 1
                if not self.lost[i]:
                    self._stats.action_timeouts[i] += 1
                    self._mark_lost(i, now)
        self.relay.close_tick()
        self.world.step(actions)
        self._stats.tick_times.append(now - self._phase_start)
        self._trace_actions.append(actions)
        self._trace_positions.append(self.world.positions.copy())
        self._trace_goals.append(self.world.goals.copy())
        if self.world.finished:
            return self._finish(now, END_SOLVED if self.world.solved else END_STEP_LIMIT)
        if self.config.tick_rate > 0 and self._last_tick_start is not None:
            at = self._last_tick_start + 1.0 / self.config.tick_rate
            if now < at:
                self._next_tick_at = at
                return [("status", self._status())]
        return self._begin_tick(now)

    def _finish(self, now: float, end: str) -> list:
        assert self.world is not None
        self.state = STATE_EPISODE_DONE
        self._ended_goals = {self.episode: self.world.goals.copy()}
        self.relay.close_tick()
        summary = self._summary(now, end)
        self.results.append(summary)
        out: list = [("status", self._status()), ("result", summary)]
        if self.episode + 1 < len(self.instances):
            return out + self._announce(self.episode + 1, now)
        self.done = True
        self.state = STATE_ALL_DONE
        out.append(("status", self._status()))
        return out

    def _summary(self, now: float, end: str) -> dict:
        assert self.world is not None
        st = self._stats
        wall = now - st.start
        first = st.first_tick if st.first_tick is not None else now
        ticking = now - first
        relay_now = dataclasses.asdict(self.relay.counters)
        relay = {k: relay_now[k] - st.relay_start.get(k, 0) for k in relay_now}
        reports = sum(st.reports)
        ticks = self.world.tick
        summary = {
            "episode": self.episode,
            "instance": self.instances[self.episode].name,
            "agents": self.num_agents,
            "success": bool(self.world.solved),
            "end": end,
            "steps": int(ticks),
            "max_steps": self.config.max_steps,
            "wall_s": round(wall, 4),
            "join_s": round(first - st.start, 4),  # announcement -> tick 0 (agents starting, discovery)
            "ticks_per_s": round(ticks / ticking, 3) if ticking > 0 else None,  # from tick 0 on
            "tick_s_p50": round(float(np.percentile(st.tick_times, 50)), 5) if st.tick_times else None,
            "tick_s_p99": round(float(np.percentile(st.tick_times, 99)), 5) if st.tick_times else None,
            "action_timeouts": st.action_timeouts,
            "missing_actions": st.missing_actions,
            "late_actions": st.late_actions,
            "duplicate_actions": st.duplicate_actions,
            "rejoins": st.rejoins,
            "absent_at_start": st.absent_at_start,
            "msg_timeouts": st.msg_timeouts,
            "agent_malformed": st.agent_malformed,
            "seed": self.config.seed,
            "comm": self.config.comm,
            "run": self.run_id,
            "escapes": st.escapes,
            "malformed": dict(sorted(st.malformed.items())),
            "malformed_senders": dict(sorted(st.malformed_senders.items())),
            "auth_rejected": dict(sorted(st.auth_rejected.items())),
            "foreign_ready": st.foreign_ready,
            "foreign_announcements": st.foreign_announcements,
            "refused": sorted(self.refused),
            "relay": relay,
            "messages_received_per_agent_tick": round(sum(st.received) / reports, 3) if reports else None,
            "messages_received_max_agent_tick": (
                round(max(r / max(k, 1) for r, k in zip(st.received, st.reports, strict=True)), 3) if reports else None
            ),
        }
        if self.world.lifelong:
            summary |= {
                "lifelong": True,
                "goal_seed": self.config.goal_seed,
                "arrivals": self.world.arrivals.tolist(),
                "throughput": round(self.world.throughput(), 6),
            }
        if self.config.trace:
            summary["positions"] = np.stack(self._trace_positions).tolist()
            summary["actions"] = np.stack(self._trace_actions).tolist() if self._trace_actions else []
            if self.world.lifelong:
                summary["goals"] = np.stack(self._trace_goals).tolist()
        return summary


def totals(results: list[dict]) -> dict:
    """Counters summed over episodes (per-agent lists summed elementwise)."""
    out: dict = {"episodes": len(results), "solved": sum(r["success"] for r in results)}
    for key in (
        "action_timeouts",
        "missing_actions",
        "late_actions",
        "duplicate_actions",
        "rejoins",
        "msg_timeouts",
        "agent_malformed",
        "escapes",
        "foreign_ready",
    ):
        out[key] = int(sum(sum(r[key]) for r in results))
    out["foreign_announcements"] = sum(r["foreign_announcements"] for r in results)
    for key in ("malformed", "auth_rejected"):
        per_topic: dict[str, int] = {}
        for r in results:
            for topic, c in r[key].items():
                per_topic[topic] = per_topic.get(topic, 0) + c
        out[key] = per_topic
    out["relay"] = {k: sum(r["relay"][k] for r in results) for k in results[0]["relay"]} if results else {}
    return out


def _network(r: Ready) -> tuple[int, int, int]:
    return (r.fingerprint, r.message_dim, r.rounds)


def _describe_network(net: tuple[int, int, int]) -> str:
    fingerprint, dim, rounds = net
    return f"fingerprint {fingerprint:08x}, {dim}-value messages, {rounds} rounds"
