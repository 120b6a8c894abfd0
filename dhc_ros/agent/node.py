"""`dhc-agent`: one DHC agent as a ROS node, knowing only its own sensing and its neighbours' messages.

    dhc-agent --ros-args -p agent_id:=3 -p checkpoint:=models/dhc_default.pt
    dhc-agent --ids 0-7 --ros-args -p checkpoint:=...     # several agent nodes, one process, one executor

The tick logic is `dhc_ros.agent.core.AgentCore`; this node adapts it to its topics:
the map and episode announcement (latched), its own sensing and inbox in, its comm
messages and action out, and its readiness (latched) for the world's start barrier.
With `comm:=direct` (the world's mode too) it has no inbox: it subscribes to the comm
topics of the agents its sensing names, and drops those it no longer senses. The
checkpoint is loaded and validated before the node creates any topic, so a bad file
makes the process exit (code 2) with the file and problem named before it can take part.
Setting the `checkpoint` parameter of a running node loads and validates the new file
(same architecture required, so its neighbours still understand it): a bad one is refused
with the reason and the old network keeps running; a good one takes effect at the next
episode.

One process per agent id: for `qos.CLAIM_S` after it starts, a node only listens (no
readiness, no action); another process's readiness under its id (the Ready messages carry
the pid) makes it refuse, exit 2, instead of acting twice for one robot. A newcomer of its id
seen later is logged as an error and left to refuse. Exits 130 on SIGINT, 143 on SIGTERM.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import os
import sys
import time
from functools import partial

import numpy as np
import rclpy
from nav_msgs.msg import OccupancyGrid
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float32MultiArray, Int32MultiArray

from dhc_msgs_py import auth, cdr, codecs, params, qos, topics, values
from dhc_msgs_py.auth import AuthError
from dhc_msgs_py.intake import Intake
from dhc_msgs_py.ros_env import StopSignals, make_executor, setup_ros_env
from dhc_msgs_py.values import MessageError
from dhc_ros.agent.core import AgentConfig, AgentCore
from dhc_ros.policy.contract import CheckpointError
from dhc_ros.policy.loader import UNTRAINED, describe, load_policy
from sim_world.sensing import SENSING_RADIUS

LINK_CHECK_S = 0.1  # readiness / discovery check while not linked for the announced episode
LINK_IDLE_S = 1.0  # ... once linked: only a lost link (a world gone) is left to notice
# Direct mode: how long readiness waits to see every other agent's node (then it goes ready without
# the missing ones: an agent that never started must not hold the others back; the world counts it).
PEER_WAIT_S = 10.0
# Tick topics: no default QoS event handlers (each would be one more entity for the executor).
QUIET_PUB = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUB = SubscriptionEventCallbacks(use_default_callbacks=False)
# The node's own parameters beside AgentConfig's, one tuple each so `--help` lists what is declared.
AGENT_ID = ("agent_id", -1, "this agent's id, 0..n-1 (read-only; --ids sets it per hosted node)")
CHECKPOINT = (
    "checkpoint",
    "",
    f"checkpoint file ('' = the shipped model, '{UNTRAINED}' = a randomly initialised network); settable while running",
)
_policy_cache: dict[tuple[str, str], object] = {}  # agents hosted in one process share one loaded network


def cached_policy(spec: str, backend: str):
    """`load_policy`, once per process, checkpoint value and backend: agents hosted in one process
    share one network (a hot swap loads afresh, since the file may have changed)."""
    if (spec, backend) not in _policy_cache:
        _policy_cache[spec, backend] = load_policy(spec, backend=backend)
        if "torch" in sys.modules:  # a .pt file or random weights: many agents share two cores, and
            sys.modules["torch"].set_num_threads(1)  # intra-op threads would only fight each other
        _return_freed_heap()
    return _policy_cache[spec, backend]


def _return_freed_heap() -> None:
    """Give the loading's freed temporaries (the file's arrays, the ONNX graph bytes and their
    parse) back to the system: glibc keeps freed heap for reuse, about 5 MiB of each agent
    process that nothing will use again (measured, onnx and numpy backends)."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to do
        ctypes.CDLL(None).malloc_trim(0)


class PeerFeed:
    """Direct mode: the subscription to one agent's comm topic, shared by the agents of this process
    that sense it, so that a process hosting many agents decodes each message once and does not make
    and drop a subscription each time one of its agents starts or stops sensing that sender. It keeps
    the sender's last two messages for an agent that joins an existing feed: what the topic's
    transient-local history gives a new subscription."""

    def __init__(self, owner: AgentNode, key: tuple, sender: int):
        self.key = key
        self.owner = owner  # the node the subscription belongs to, until no agent listens
        self.listeners: list[AgentNode] = []
        self.recent: collections.deque = collections.deque(maxlen=2)
        self.subscription = owner.intake.subscribe(
            Float32MultiArray,
            topics.comm(sender),
            partial(owner._on_peer_comm, sender),
            qos.COMM_DIRECT,
            event_callbacks=QUIET_SUB,
            raw=owner.raw,
        )

    def join(self, node: AgentNode) -> list:
        """Add a listener; the recent messages it has not seen."""
        self.listeners.append(node)
        return list(self.recent)

    def leave(self, node: AgentNode) -> None:
        if node in self.listeners:
            self.listeners.remove(node)
        if not self.listeners:
            self.owner.destroy_subscription(self.subscription)
            _feeds.pop(self.key, None)


_feeds: dict[tuple, PeerFeed] = {}  # (context, namespace, sender) -> its feed in this process


class AgentNode(Node):
    core_class = AgentCore  # one-process hosting runs a core that waits for its batched phase

    def __init__(self, agent_id: int | None = None, **node_kwargs):
        overrides = [Parameter("agent_id", value=agent_id)] if agent_id is not None else None
        name = f"dhc_agent_{agent_id if agent_id is not None else _agent_id_from_args()}"
        super().__init__(name, parameter_overrides=overrides, **node_kwargs)
        self.agent_id = params.declare_one(self, AGENT_ID, read_only=True)
        if not isinstance(self.agent_id, int) or self.agent_id < 0:
            raise ValueError(f"parameter agent_id must be an integer >= 0, got {self.agent_id!r}")
        self.checkpoint = params.declare_one(self, CHECKPOINT)
        config = params.declare(self, AgentConfig)
        self.auth = auth.from_file(params.declare_one(self, auth.KEY_FILE))  # a bad key file: exit 2, named
        # Before any topic exists: a bad checkpoint must never take part in an episode.
        policy = cached_policy(self.checkpoint, config.backend)
        self.core = self.core_class(self.agent_id, policy, config)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        i = self.agent_id
        # Tick traffic travels serialized (the codecs' CDR fast path) where this middleware allows.
        self.raw = codecs.raw_supported()
        self.direct = config.comm == "direct"
        comm_qos = qos.COMM_DIRECT if self.direct else qos.TICK
        self.pub_comm = self.create_publisher(Float32MultiArray, topics.comm(i), comm_qos, event_callbacks=QUIET_PUB)
        self.pub_action = self.create_publisher(Int32MultiArray, topics.action(i), qos.TICK, event_callbacks=QUIET_PUB)
        self.pub_ready = self.create_publisher(Int32MultiArray, topics.READY, qos.LATCHED)
        # Every callback guarded: a message it cannot use is counted (reported with the next action) and dropped.
        self.intake = Intake(self, lambda _topic, _sender, _err: self.core.count_malformed())
        subscribe = self.intake.subscribe
        # Everyone's readiness, for another process claiming this id (latched: one already running answers).
        self.sub_ready = subscribe(Int32MultiArray, topics.READY, self._on_other_ready, qos.LATCHED_MANY_WRITERS)
        self._claim_until = time.monotonic() + qos.CLAIM_S
        self._acted = False  # has published an action: a process of this id that comes later must refuse
        self._twins: set[int] = set()
        self.sub_map = subscribe(OccupancyGrid, topics.MAP, self._on_map, qos.LATCHED)
        self.sub_episode = subscribe(Int32MultiArray, topics.EPISODE, self._on_episode, qos.LATCHED)
        self.sub_sensing = subscribe(
            Int32MultiArray,
            topics.sensing(i),
            self._on_sensing,
            qos.TICK,
            event_callbacks=QUIET_SUB,
            raw=self.raw,
        )
        # Relay: every neighbour message comes on this agent's inbox. Direct: on the comm topics of the
        # agents it senses, subscribed to as they come into sensing range (`_follow`).
        self.sub_inbox = (
            None
            if self.direct
            else subscribe(
                Float32MultiArray,
                topics.inbox(i),
                self._on_inbox,
                qos.INBOX,
                event_callbacks=QUIET_SUB,
                raw=self.raw,
            )
        )
        self.followed: set[int] = set()  # direct mode: the sensed agents whose comm messages it takes
        self._maps: dict[bytes, tuple[int, np.ndarray]] = {}  # map_context -> (crc32, grid), the last few
        self._announcement: tuple | None = None  # (message, EpisodeInfo, tag) not yet matched with its map
        self._accepted: tuple[values.EpisodeInfo, np.ndarray] | None = None  # the announcement followed
        self._contexts: list[bytes] = []  # key mode: the tick contexts of the last two announcements followed
        self._was_linked = False
        self._ready_sent: tuple | None = None
        self._announced_at = time.monotonic()  # when the current announcement arrived (PEER_WAIT_S)
        self._peers_missing_logged = False
        self.wrong_id = ""  # set when this agent cannot take part: no agent of its id, another comm mode
        # One-shot, armed for the moment a round would give up on a missing neighbour: in a normal
        # tick every message comes first and it never fires (64 polling timers would cost a core).
        self.wait_timer = self.create_timer(1.0, self._on_wait_timer)
        self.wait_timer.cancel()
        self._wait_due: float | None = None
        self.link_timer = self.create_timer(LINK_CHECK_S, self._on_link_timer)
        self._link_period = LINK_CHECK_S
        self.get_logger().info(f"agent {i} up, network: {describe(self.checkpoint)}, {policy.backend} backend")

    # ------------------------------------------------------------------ parameters

    def _on_set_parameters(self, changes: list[Parameter]) -> SetParametersResult:
        for p in changes:
            if p.name == "checkpoint":
                try:
                    new = load_policy(p.value, expect=self.core.policy.config, backend=self.core.config.backend)
                except CheckpointError as err:
                    self.get_logger().error(f"refused checkpoint: {err}")
                    return SetParametersResult(successful=False, reason=str(err))
                self.core.pending_policy = new
                self.checkpoint = p.value
                self.get_logger().info(f"checkpoint {describe(p.value)} accepted, used from the next episode")
            elif p.name in ("msg_timeout", "suspect_grace"):
                if not isinstance(p.value, (int, float)) or p.value < 0:
                    return SetParametersResult(successful=False, reason=f"{p.name} must be a number >= 0")
                setattr(self.core.config, p.name, float(p.value))
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks

    def _claiming(self) -> bool:
        """Still listening whether another process holds this id (then nothing is published)."""
        return time.monotonic() < self._claim_until

    def _on_other_ready(self, msg) -> None:
        auth.strip_tag(msg)  # read, not verified: a forged one can at most make a starting agent refuse
        r = codecs.decode_ready(msg)
        if r.agent != self.agent_id or r.pid == os.getpid():
            return
        if not self._acted:
            self.wrong_id = (
                f"agent {self.agent_id}: another process (pid {r.pid}) already runs agent {self.agent_id} in this "
                "domain and namespace; two agents must not share an id: start this one with another id"
            )
        elif r.pid not in self._twins:
            self._twins.add(r.pid)
            self.get_logger().error(f"another process (pid {r.pid}) claims agent id {self.agent_id}; it must refuse")

    def _on_map(self, msg) -> None:
        grid = codecs.decode_map(msg)
        # Kept by content, not by CRC: a forged map with the announced CRC cannot push the real one out.
        context = auth.map_context(grid)
        self._maps.pop(context, None)
        self._maps[context] = (values.map_crc32(grid), grid)
        while len(self._maps) > 8:
            self._maps.pop(next(iter(self._maps)))
        self._try_episode()

    def _on_episode(self, msg) -> None:
        tag = None
        if self.auth is not None:
            msg, tag = self.auth.split("episode", msg)
        self._announcement = (msg, codecs.decode_episode(msg), tag)
        self._try_episode()

    def _try_episode(self) -> None:
        if self._announcement is not None and not self._judge_announcement():
            return
        if self._accepted is None:
            return
        if self.core.ready_key != values.episode_key(self._accepted[0]):
            self._announced_at = time.monotonic()
        self._publish(self.core.set_episode(*self._accepted, time.monotonic()))
        self._publish_ready()

    def _judge_announcement(self) -> bool:
        """Match the last announcement with its map and (key mode) verify it over that map: True once
        it is followed, False while its map is on its way or when it is refused."""
        msg, info, tag = self._announcement
        grids = {
            context: grid
            for context, (crc, grid) in self._maps.items()
            if crc == info.map_crc32 and grid.shape == tuple(info.map_shape)
        }
        if not grids:
            return False
        self._announcement = None
        if tag is None:
            grid = list(grids.values())[-1]
        else:
            try:
                grid = grids[self.auth.check("episode", self.sub_episode.topic_name, msg, tag, list(grids))]
            except AuthError as err:
                self.intake.drop(topics.EPISODE, msg, err)
                return False
        if info.num_agents <= self.agent_id:
            # A world's agent count is fixed for its run: this agent would idle forever. main() exits.
            self.wrong_id = (
                f"agent {self.agent_id}: the world has {info.num_agents} agents (ids 0-{info.num_agents - 1}); "
                "start this agent with an id below that"
            )
            return False
        if info.comm != self.core.config.comm:
            self.wrong_id = (
                f"agent {self.agent_id}: the world runs comm {info.comm}, this agent comm {self.core.config.comm}; "
                f"start it with -p comm:={info.comm}"
            )
            return False
        self._accepted = (info, grid)
        context = auth.episode_context(values.episode_key(info))
        if context not in self._contexts:
            self._contexts = [context, *self._contexts][:2]
        return True

    def _verified(self, kind: str, sub, msg):
        """Key mode: `msg` without its tag once it verifies in an announcement this agent follows."""
        return msg if self.auth is None else self.auth.verify(kind, sub.topic_name, msg, self._contexts)

    def _sign(self, pub, context: bytes = b""):
        return None if self.auth is None else self.auth.signer(pub.topic_name, context)

    def _on_sensing(self, msg) -> None:
        if self._claiming() or self.wrong_id:
            return
        info = self.core.episode
        if self.raw:
            msg = cdr.parse_multiarray(msg, np.int32, "sensing")
        s = codecs.decode_sensing(
            self._verified("sensing", self.sub_sensing, msg),
            agent=self.agent_id,
            num_agents=info.num_agents if info else None,
            window=self.core.policy.config.window,
            radius=SENSING_RADIUS,
            map_shape=info.map_shape if info else None,
        )
        if self.direct:
            self._follow([other[0] for other in s.others])
        self._publish(self.core.on_sensing(s, time.monotonic()))

    def _follow(self, sensed: list[int]) -> None:
        """Direct mode: listen to the comm topic of exactly the agents sensed this tick. A neighbour is
        always a sensed agent, and one at sensing range 5 may be a neighbour (range 4) next tick, so
        the subscription usually exists a tick early. When it does not (two agents closing in from 6),
        the writer's transient-local history hands the new subscription this tick's messages as it
        matches (benchmarks/bench_comm_subscribe.py: about 12 ms on this host), inside `msg_timeout`.
        The agents hosted in one process share one subscription per sender (`PeerFeed`)."""
        now = time.monotonic()
        for j in [j for j in self.followed if j not in sensed]:
            self._unfollow(j)
        for j in sensed:
            key = self._feed_key(j)
            feed = _feeds.get(key)
            if feed is None:
                feed = _feeds[key] = PeerFeed(self, key, j)
            if self not in feed.listeners:
                self.followed.add(j)
                self._publish(self.core.on_comms(feed.join(self), now))

    def _unfollow(self, j: int) -> None:
        self.followed.discard(j)
        feed = _feeds.get(self._feed_key(j))
        if feed is not None:
            feed.leave(self)

    def _feed_key(self, j: int) -> tuple:
        return (id(self.context), self.get_namespace(), j)

    def _on_peer_comm(self, j: int, msg) -> None:
        """A message on agent j's comm topic, for every agent of this process that listens to j."""
        feed = _feeds.get(self._feed_key(j))
        if feed is None or feed.owner is not self:
            return  # a sample the executor had queued before the subscription went
        info = self.core.episode
        try:
            if self.raw:
                msg = cdr.parse_multiarray(msg, np.float32, "comm")
            body = self._verified("comm", feed.subscription, msg)
            m = codecs.decode_comm(body, num_agents=info.num_agents if info else None, sender=j)
        except (MessageError, AuthError) as err:
            for node in list(feed.listeners):
                node.intake.drop(topics.comm(j), msg, err)
            return
        feed.recent.append(m)
        now = time.monotonic()
        for node in list(feed.listeners):
            node._publish(node.core.on_comm(m, now))

    def destroy_node(self) -> None:
        for j in list(self.followed):
            self._unfollow(j)
        for key in [k for k, feed in _feeds.items() if feed.owner is self]:
            del _feeds[key]  # its subscription goes with this node; a listener left makes a new one
        super().destroy_node()

    def _on_inbox(self, msg) -> None:
        if self._claiming() or self.wrong_id:
            return
        info = self.core.episode
        cfg = self.core.policy.config
        if self.raw:
            msg = cdr.parse_multiarray(msg, np.float32, "inbox")
        messages = codecs.decode_inbox(
            self._verified("inbox", self.sub_inbox, msg),
            dim=cfg.hidden_dim,
            num_agents=info.num_agents if info else None,
            rounds=cfg.comm_rounds,
            receiver=self.agent_id,
        )
        self._publish(self.core.on_comms(messages, time.monotonic()))

    def _on_wait_timer(self) -> None:
        self.wait_timer.cancel()  # one-shot; _publish arms it again if the round still waits
        self._wait_due = None
        self._publish(self.core.on_timer(time.monotonic()))

    def _on_link_timer(self) -> None:
        linked = self._linked()
        if self._was_linked and not linked and self.core.episode is not None:
            # The world is gone (or unreachable): its episode is over for this agent. A world that
            # comes back, maybe restarted with the same episode id, starts it afresh from tick 0.
            self.core.forget_episode()
            self.get_logger().warning("lost the world's topics: episode dropped, waiting for an announcement")
        elif linked and not self._was_linked:
            self._try_episode()  # back: the last announcement again (or the one that just came)
        self._was_linked = linked
        self._publish_ready()
        if self.core.waiting:  # a safety net under the one-shot wait timer
            self._publish(self.core.on_timer(time.monotonic()))
        period = (
            LINK_IDLE_S if self._ready_sent == (self.core.ready_episode, True, self.core.ready_key) else LINK_CHECK_S
        )
        if period != self._link_period:
            self._link_period = period
            self.link_timer.timer_period_ns = int(period * 1e9)
            self.link_timer.reset()

    def _linked(self) -> bool:
        """It sees the world on its topics (with the relay also on its comm and inbox; in direct mode a
        comm topic may rightly have no reader: no agent senses this one)."""
        return (
            self.sub_sensing.get_publisher_count() > 0
            and self.pub_action.get_subscription_count() > 0
            and (
                self.direct or (self.sub_inbox.get_publisher_count() > 0 and self.pub_comm.get_subscription_count() > 0)
            )
        )

    def _peers_seen(self) -> bool:
        """Direct mode, for readiness: this agent sees every other agent's node (or PEER_WAIT_S has
        passed). At tick 0 every subscription is new; seeing a peer's node means the two processes
        have discovered each other, so a subscription made then matches in milliseconds."""
        info = self.core.episode
        if not self.direct:
            return True
        if info is None:
            return False
        ns = self.get_namespace()
        seen = {name for name, space in self.get_node_names_and_namespaces() if space == ns}
        missing = [j for j in range(info.num_agents) if j != self.agent_id and f"dhc_agent_{j}" not in seen]
        if not missing:
            return True
        if time.monotonic() - self._announced_at < PEER_WAIT_S:
            return False
        if not self._peers_missing_logged:
            self._peers_missing_logged = True
            self.get_logger().warning(f"agents {missing} not seen after {PEER_WAIT_S:.0f} s; ready without them")
        return True

    def _publish_ready(self) -> None:
        if self._claiming() or self.wrong_id:
            return
        state = (self.core.ready_episode, self._linked() and self._peers_seen(), self.core.ready_key)
        if state != self._ready_sent:
            self._ready_sent = state
            net = self.core.policy.config
            ready = values.Ready(self.agent_id, state[0], state[1], os.getpid(), state[2])
            ready.fingerprint, ready.message_dim, ready.rounds = net.fingerprint(), net.hidden_dim, net.comm_rounds
            self.pub_ready.publish(codecs.encode_ready(ready, sign=self._sign(self.pub_ready)))

    def _publish(self, outputs) -> None:
        context = auth.episode_context(self.core.ready_key) if self.auth is not None and outputs else b""
        for m in outputs:
            if isinstance(m, values.CommMessage):
                encode, pub = (codecs.encode_comm_raw if self.raw else codecs.encode_comm), self.pub_comm
            else:
                encode, pub = (codecs.encode_action_raw if self.raw else codecs.encode_action), self.pub_action
                self._acted = True
            pub.publish(encode(m, sign=self._sign(pub, context)))
        self._arm_wait_timer()

    def _arm_wait_timer(self) -> None:
        due = self.core.next_deadline()
        if due is None:
            if self._wait_due is not None:
                self.wait_timer.cancel()
                self._wait_due = None
            return
        if due == self._wait_due:
            return
        self._wait_due = due
        self.wait_timer.timer_period_ns = max(int((due - time.monotonic()) * 1e9), 1_000_000)
        self.wait_timer.reset()


def _agent_id_from_args(argv: list[str] | None = None) -> str:
    """The `agent_id:=N` of the ROS arguments, for the node name (parameters are read later)."""
    for arg in argv if argv is not None else sys.argv:
        if arg.startswith("agent_id:="):
            return arg.split(":=", 1)[1].strip()
    return "unset"


def _ids_from_args(argv: list[str]) -> str:
    """The value of `--ids` outside the ROS arguments ('' without one)."""
    for i, arg in enumerate(argv):
        if arg == "--ros-args":
            break
        if arg == "--ids" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--ids="):
            return arg.split("=", 1)[1]
    return ""


def parse_ids(text: str) -> list[int]:
    """`"0-3,7"` -> `[0, 1, 2, 3, 7]`; ValueError naming the mistake."""
    ids: list[int] = []
    usage = "expected distinct ids >= 0 such as 0-7 or 0,2,5"
    for raw in text.split(","):
        part = raw.strip()
        try:
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise ValueError(f"--ids {text}: the range {part} runs backwards; write {hi}-{lo}")
                ids.extend(range(lo, hi + 1))
            elif part:
                ids.append(int(part))
        except ValueError as err:
            if str(err).startswith("--ids"):
                raise
            raise ValueError(f"--ids {text}: {part!r} is not an id or a range; {usage}") from None
    if not ids or min(ids) < 0 or len(set(ids)) != len(ids):
        raise ValueError(f"--ids {text}: {usage}")
    return ids


def main(args=None) -> int:
    argv = sys.argv if args is None else args
    sources = (AGENT_ID, CHECKPOINT, auth.KEY_FILE, AgentConfig)
    parser = params.node_parser("dhc-agent", __doc__, *sources, options=" [--ids IDS]")
    parser.add_argument("--ids", help="host several agents in this process, e.g. 0-7 (default: -p agent_id)")
    try:
        # Before rclpy sees them: it would crash on a missing --params-file and ignore a misspelt parameter.
        ids_text = _ids_from_args(argv)
        ids = parse_ids(ids_text) if ids_text else [None]
        names = [f"dhc_agent_{i if i is not None else _agent_id_from_args(argv)}" for i in ids]
        params.check_ros_args(argv, names, params.known_names(*sources))
    except ValueError as err:
        print(f"dhc-agent: {err}", file=sys.stderr)
        return _exit(2, args)
    parser.parse_args(rclpy.utilities.remove_ros_args(argv)[1:])  # exits on --help or an unknown argument
    setup_ros_env()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopSignals()
    nodes: list[AgentNode] = []
    code = 0
    batched = None
    node_class = AgentNode
    if ids_text:  # several agents in this process: their network calls batched per phase
        from dhc_ros.agent import batch_host as batched

        node_class = batched.node_class(AgentNode)
    try:
        try:
            for i in ids:
                nodes.append(node_class(i))
        except (CheckpointError, ValueError) as err:
            who = f"agent {ids[len(nodes)]}" if ids_text else "agent"
            print(f"dhc-agent: {who}: {err}", file=sys.stderr)
            code = 2
        else:
            _spin(nodes, batched, stop)
            wrong = [node.wrong_id for node in nodes if node.wrong_id]
            if wrong:
                print(f"dhc-agent: {wrong[0]}", file=sys.stderr)
                code = 2
        if stop.requested:
            code = stop.code
    except ExternalShutdownException:
        code = 1
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return _exit(code, args)


def _spin(nodes: list[AgentNode], batched, stop: StopSignals) -> None:
    """Until a signal asks to stop or a node learns its id is not the world's (or is another process's).
    With `batched` (the batch_host module), the nodes' network calls run a phase at a time for all of them."""
    executor = make_executor()
    # spin_once with a timeout, never spin(): EventsExecutor.spin() (rclpy 7.1) runs no callback,
    # busy-loops and ignores SIGTERM; a bounded wait also ends promptly once a signal asked to stop.
    if batched:
        host = batched.host(nodes, executor)
        spin_once = host.spin_once
    else:
        executor.add_node(nodes[0])
        spin_once = lambda: executor.spin_once(timeout_sec=0.5)  # noqa: E731
    try:
        while not stop.requested and not any(node.wrong_id for node in nodes):
            spin_once()
    finally:
        if batched:
            batched.log_summary(host)


def _exit(code: int, args) -> int:
    if args is None:
        _exit_now(code)
    return code


def _exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: with torch loaded it took seconds per process on a busy
    host, which is how stopped agents lingered. Nothing is left to flush but stdout and stderr."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
