"""`dhc-world`: the simulated grid as a ROS node, and the comm relay (the radio medium) beside it.

    dhc-world --ros-args -p instances:=set.npz -p index:=0 -p count:=20 -p result_path:=out.json
    dhc-world --ros-args -p random_seed:=1 -p agents:=8 -p size:=20

The episode logic is `sim_world.node.world_core.WorldCore`; this node adapts it to topics
(names in `dhc_msgs_py.topics`, QoS in `dhc_msgs_py.qos`) and checks discovery: an agent
counts as ready only once this node also sees it on its per-agent topics (sensing and action,
and with the relay its comm and inbox). The relay runs on the same executor because it needs
each tick's positions, which only the world has. With `comm:=direct` the agents subscribe to
each other's comm topics and this node neither reads their messages nor writes inboxes. Each
status also goes out on the standard visualisation topics (PoseArray, MarkerArray in `map`, see
`sim_world.node.visualization`) for RViz2 and Foxglove.

One world per domain and namespace: before its first announcement the node listens on the
(latched) episode topic for `qos.CLAIM_S`; another world's announcement there (another run
id) makes it refuse to start, exit 2, instead of taking the agents over. One that comes
later is logged as an error and answered with this world's announcement again; a live world
never yields to a message. Each finished episode is appended to `result_path` at once
(`sim_world.node.results`). Exits 0 when every episode ran (solved or not), 2 on a bad
configuration or another world in its place, 130 on SIGINT, 143 on SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from functools import partial

import numpy as np
import rclpy
from nav_msgs.msg import OccupancyGrid
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float32MultiArray, Int32MultiArray, String

from dhc_msgs_py import auth, cdr, codecs, params, qos, topics, values
from dhc_msgs_py.auth import AuthError
from dhc_msgs_py.intake import Intake
from dhc_msgs_py.ros_env import DOMAIN_ENV, StopSignals, make_executor, setup_ros_env
from sim_world.instances import InstanceError, count_scenario_agents
from sim_world.node.results import ResultsWriter, check_writable
from sim_world.node.visualization import VizPublisher
from sim_world.node.world_core import WorldConfig, WorldCore, load_instances

# The per-agent tick topics carry most of the traffic: they travel serialized (codecs' CDR fast
# path, when this middleware's CDR is the one it writes) and without the default QoS event
# handlers, each of which would otherwise sit in the executor's wait set.
QUIET_PUB = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUB = SubscriptionEventCallbacks(use_default_callbacks=False)

RESULT_PREFIX = "DHC_RESULT "  # machine-readable line per episode on stdout (no trace)

# The node's own parameters beside WorldConfig's (the core never sees them): one tuple each, so
# the declaration and `--help` cannot disagree.
OBSERVERS = ("observers", 0, "status subscribers (a recorder, a viewer) to wait for before tick 0")
RECORDER = ("recorder", False, "hold tick 0 until a subscriber beyond the agents is on every tick topic")


class WorldNode(Node):
    def __init__(self, config: WorldConfig | None = None, **node_kwargs):
        super().__init__("dhc_world", **node_kwargs)
        if config is None:
            config = params.declare(self, WorldConfig)
            # A MovingAI scenario says how many agents it has: that many, unless `agents` was given.
            if config.map and config.scen and "agents" not in self._parameter_overrides:
                config.agents = count_scenario_agents(config.scen)
        self.config = config.validate()
        self.auth = auth.from_file(params.declare_one(self, auth.KEY_FILE))
        self._contexts: list[bytes] = []  # key mode: the tick contexts of this world's last two announcements
        instances = load_instances(self.config)
        self.core = WorldCore(instances, self.config, linked=self._linked)
        # Checked now, opened (and truncated) at the start: a world that refuses to start leaves it alone.
        if self.config.result_path:
            check_writable(self.config.result_path)
        self.results: ResultsWriter | None = None
        n = self.core.num_agents
        self.pub_map = self.create_publisher(OccupancyGrid, topics.MAP, qos.LATCHED)
        self.pub_episode = self.create_publisher(Int32MultiArray, topics.EPISODE, qos.LATCHED)
        self.pub_status = self.create_publisher(Int32MultiArray, topics.STATUS, qos.STATUS)
        self.pub_result = self.create_publisher(String, topics.RESULT, qos.LATCHED)
        self.viz = VizPublisher(self, topics.VIZ_AGENTS, topics.VIZ_GOALS, topics.VIZ_MARKERS, qos.STATUS, qos.LATCHED)
        self.raw = codecs.raw_supported()
        self.pub_sensing = [
            self.create_publisher(Int32MultiArray, topics.sensing(i), qos.TICK, event_callbacks=QUIET_PUB)
            for i in range(n)
        ]
        # Direct mode: the agents subscribe to each other's comm topics; this node has no part in it.
        relaying = self.core.relaying
        self.pub_inbox = [
            self.create_publisher(Float32MultiArray, topics.inbox(i), qos.INBOX, event_callbacks=QUIET_PUB)
            for i in range(n if relaying else 0)
        ]
        # Every callback guarded: a message it cannot use is counted per topic and sender, and dropped.
        self.intake = Intake(self, self._on_drop)
        self.sub_action = [
            self.intake.subscribe(
                Int32MultiArray,
                topics.action(i),
                partial(self._on_action, i),
                qos.TICK,
                event_callbacks=QUIET_SUB,
                raw=self.raw,
            )
            for i in range(n)
        ]
        self.sub_comm = [
            self.intake.subscribe(
                Float32MultiArray,
                topics.comm(i),
                partial(self._on_comm, i),
                qos.TICK,
                event_callbacks=QUIET_SUB,
                raw=self.raw,
            )
            for i in range(n if relaying else 0)
        ]
        self.sub_ready = self.intake.subscribe(Int32MultiArray, topics.READY, self._on_ready, qos.LATCHED_MANY_WRITERS)
        # Other worlds' announcements: latched, so a world already running answers at discovery.
        self.sub_episode = self.intake.subscribe(Int32MultiArray, topics.EPISODE, self._on_episode, qos.LATCHED)
        self.refused = ""  # why this world must not run (another holds its place, ...): main() exits 2
        self._rivals: set[int] = set()
        self._reannounced = 0.0  # at most once a second: two live worlds would answer each other forever
        self._announcement: dict[str, object] = {}  # the current map and episode messages, to send again
        self._claim_until = time.monotonic() + qos.CLAIM_S
        self._last_progress = 0.0
        self.finished = False
        # Observers (dhc-launch --record / --view) must see tick 0, but only the agents may stop a run:
        # they are waited for at most half the join timeout, then the run starts without them.
        self.observers = params.declare_one(self, OBSERVERS)
        # A recorder subscribes to every topic, and each of its subscriptions is matched on its own:
        # seeing it on the status alone does not mean the first inbox samples would reach it.
        self.recorder = params.declare_one(self, RECORDER)
        self._observers_until = time.monotonic() + min(30.0, self.config.join_timeout / 2)
        self.get_logger().info(
            f"{len(instances)} instance(s), {n} agents, step limit {self.config.max_steps}, run {self.core.run_id}; "
            "waiting for agents"
        )
        self.started = False  # the first announcement goes out once the claim window passed
        self.timer = self.create_timer(0.02, self._on_timer)

    # ------------------------------------------------------------------ callbacks

    def _observers_missing(self) -> Iterator[str]:
        """Lazily: while waiting, the first gap is enough (this runs per agent and poll)."""
        if self.pub_status.get_subscription_count() < self.observers:
            yield f"{self.observers} observer(s) of {topics.STATUS}"
        if self.recorder:
            for p in (self.viz.pub_agents, self.viz.pub_markers):
                if p.get_subscription_count() < 1:
                    yield p.topic_name
            # Each agent is one subscriber of its own sensing and inbox; the recorder is the second.
            for p in self.pub_sensing + self.pub_inbox:
                if p.get_subscription_count() < 2:
                    yield p.topic_name

    def _observers_linked(self) -> bool:
        """Only until tick 0: an observer that leaves later must not make its agents look gone."""
        if not (self.observers or self.recorder):
            return True
        if next(self._observers_missing(), None) is not None:
            if time.monotonic() < self._observers_until:
                return False
            missing = list(self._observers_missing())
            shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
            self.get_logger().warning(f"observers not all seen on {shown}; starting anyway")
        self.observers, self.recorder = 0, False
        return True

    def _linked(self, i: int) -> bool:
        return (
            self._observers_linked()
            and self.pub_sensing[i].get_subscription_count() > 0
            and self.sub_action[i].get_publisher_count() > 0
            and (
                not self.core.relaying
                or (self.pub_inbox[i].get_subscription_count() > 0 and self.sub_comm[i].get_publisher_count() > 0)
            )
        )

    def _on_drop(self, topic: str, sender: int | None, err: Exception) -> None:
        self.core.on_malformed(topic, sender, auth=isinstance(err, AuthError))

    def _verified(self, kind: str, sub, msg, contexts):
        """Key mode: `msg` without its tag once it verifies in one of `contexts`."""
        return msg if self.auth is None else self.auth.verify(kind, sub.topic_name, msg, contexts)

    def _sign(self, pub, context: bytes):
        return None if self.auth is None else self.auth.signer(pub.topic_name, context)

    def _on_ready(self, msg) -> None:
        r = codecs.decode_ready(self._verified("ready", self.sub_ready, msg, (b"",)), self.core.num_agents)
        self._emit(self.core.on_ready(r, time.monotonic()))

    def _on_action(self, i: int, msg) -> None:
        if self.raw:
            msg = cdr.parse_multiarray(msg, np.int32, "action")
        a = codecs.decode_action(
            self._verified("action", self.sub_action[i], msg, self._contexts),
            agent=i,
            num_agents=self.core.num_agents,
            rounds=self.core.rounds,
        )
        self._emit(self.core.on_action(a, time.monotonic()))

    def _on_comm(self, i: int, msg) -> None:
        if self.raw:
            msg = cdr.parse_multiarray(msg, np.float32, "comm")
        m = codecs.decode_comm(
            self._verified("comm", self.sub_comm[i], msg, self._contexts),
            dim=self.core.message_dim,
            num_agents=self.core.num_agents,
            rounds=self.core.rounds,
            sender=i,
        )
        self._emit(self.core.on_comm(m, time.monotonic()))

    def _on_episode(self, msg) -> None:
        # Read, not verified (a keyed rival signs in the context of its own map): only its run id counts.
        auth.strip_tag(msg)
        info = codecs.decode_episode(msg)
        if info.run == self.core.run_id:
            return
        where = f"{self.get_namespace()} in {DOMAIN_ENV}={os.environ.get(DOMAIN_ENV)}"
        if not self.started:
            self.refused = (
                f"another world (run {info.run}, episode {info.episode}, {info.num_agents} agents) already runs "
                f"under {where}; stop it, or give this one another namespace (-r __ns:=/NAME) or ROS_DOMAIN_ID"
            )
            return
        self.core.on_foreign_announcement()
        if info.run not in self._rivals:  # a world that started with this one, or a forged announcement
            self._rivals.add(info.run)
            self.get_logger().error(
                f"another world announced episode {info.episode} as run {info.run} under {where}; "
                f"this world (run {self.core.run_id}) goes on and announces its episode again"
            )
        if self._announcement and time.monotonic() - self._reannounced >= 1.0:
            self._reannounced = time.monotonic()
            self.pub_map.publish(self._announcement["map"])
            self.pub_episode.publish(self._announcement["episode"])

    def _on_timer(self) -> None:
        if not self.started:
            if self.refused or time.monotonic() < self._claim_until:
                return
            self.started = True
            if self.config.result_path:
                try:
                    self.results = ResultsWriter(self.config.result_path, self.config, self.core.run_id)
                except OSError as err:
                    self.refused = f"result_path {self.config.result_path}: {err.strerror}"
                    return
            self._emit(self.core.start(time.monotonic()))
            return
        self._emit(self.core.poll(time.monotonic()))

    # ------------------------------------------------------------------ outputs

    def _emit(self, outputs) -> None:
        for out in outputs:
            kind = out[0]
            if kind in ("inbox", "sensing"):
                pub = (self.pub_inbox if kind == "inbox" else self.pub_sensing)[out[1]]
                encode = getattr(codecs, f"encode_{kind}_raw" if self.raw else f"encode_{kind}")
                pub.publish(encode(out[2], sign=self._sign(pub, self._contexts[0]) if self.auth else None))
            elif kind == "status":
                self._publish_viz(out[1])  # first: a viewer then has a tick's (lifelong: moved) goals by its status
                self.pub_status.publish(codecs.encode_status(out[1]))
                self._progress(out[1])
            elif kind == "map":
                self._announcement["map"] = codecs.encode_map(out[1], self.get_clock().now().to_msg())
                self.pub_map.publish(self._announcement["map"])
            elif kind == "episode":
                info = out[1]
                self._contexts = [auth.episode_context(values.episode_key(info)), *self._contexts][:2]
                grid = self.core.instances[info.episode].grid
                sign = self._sign(self.pub_episode, auth.map_context(grid)) if self.auth else None
                self._announcement["episode"] = codecs.encode_episode(info, sign=sign)
                self.pub_episode.publish(self._announcement["episode"])
            elif kind == "result":
                self._report(out[1])
            elif kind == "log":
                self.get_logger().warning(out[1])
        if self.core.done:
            self.finished = True

    def _publish_viz(self, s: values.Status) -> None:
        # Goals by the status's own episode: when one episode ends, the core is already on the next.
        goals = self.core.goals_of(s.episode)
        self.viz.publish(s.episode, s.tick, s.positions, goals, exchanged=s.state == values.STATE_RUNNING)

    def _progress(self, s: values.Status) -> None:
        if not self.config.progress:
            return
        now = time.monotonic()
        if s.state == values.STATE_RUNNING and now - self._last_progress < 0.5:
            return
        self._last_progress = now
        n = self.core.num_agents
        print(f"episode {s.episode} tick {s.tick}/{s.max_steps} on goal {s.on_goal}/{n} [{s.state_name}]", flush=True)

    def _report(self, summary: dict) -> None:
        brief = {k: v for k, v in summary.items() if k not in ("positions", "actions", "goals")}
        self.pub_result.publish(codecs.encode_result(brief))
        if summary.get("lifelong"):
            reached = sum(summary["arrivals"])
            outcome = f"{reached} goals reached in {summary['steps']} steps, throughput {summary['throughput']}"
        else:
            outcome = (
                f"solved in {summary['steps']} steps"
                if summary["success"]
                else f"not solved ({summary['steps']} steps)"
            )
        comm = f"relay drops {summary['relay']['dropped']}" if summary["comm"] == "relay" else "comm direct"
        print(
            f"episode {summary['episode']} ({summary['instance']}): {outcome}, {summary['ticks_per_s']} ticks/s; "
            f"action timeouts {sum(summary['action_timeouts'])}, message timeouts {sum(summary['msg_timeouts'])}, "
            f"malformed {sum(summary['malformed'].values()) + sum(summary['agent_malformed'])}, {comm}"
            + (f", unsigned or forged {sum(summary['auth_rejected'].values())}" if self.auth else "")
            + (f", REFUSED agents {summary['refused']}" if summary["refused"] else ""),
            flush=True,
        )
        if self.results is not None:
            self.results.append(summary)
        print(RESULT_PREFIX + json.dumps(brief, sort_keys=True), flush=True)

    def close_results(self) -> None:
        if self.results is not None:
            self.results.close()
            print(f"results of {len(self.core.results)} episode(s) in {self.results.path}", flush=True)


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line outside `--ros-args`: only `--help`, which lists the ROS parameters."""
    parser = params.node_parser("dhc-world", __doc__, WorldConfig, OBSERVERS, RECORDER, auth.KEY_FILE)
    return parser.parse_args(rclpy.utilities.remove_ros_args(argv)[1:])


def main(args=None) -> int:
    argv = sys.argv if args is None else args
    try:
        # Before rclpy sees them: it would crash on a missing --params-file and ignore a misspelt parameter.
        params.check_ros_args(argv, ["dhc_world"], params.known_names(WorldConfig, OBSERVERS, RECORDER, auth.KEY_FILE))
    except ValueError as err:
        print(f"dhc-world: {err}", file=sys.stderr)
        return 2
    parse_args(argv)  # exits on --help or an unknown argument
    setup_ros_env()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopSignals()
    node = None
    code = 0
    try:
        try:
            node = WorldNode()
        except (ValueError, InstanceError, OSError) as err:
            print(f"dhc-world: {err}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(node)
        while not (stop.requested or node.finished or node.refused):
            executor.spin_once(timeout_sec=0.1)
        if node.refused:
            print(f"dhc-world: {node.refused}", file=sys.stderr, flush=True)
            return 2
        code = stop.code  # 0 when every episode ran; what finished is in the results file either way
        t_end = time.monotonic() + 0.5  # let the latched result and last status reach subscribers
        while not stop.requested and time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:
        code = 1
    finally:
        if node is not None:
            node.close_results()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
