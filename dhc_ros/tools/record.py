"""`dhc-record`: write the project's topics to an MCAP file with ROS 2 message schemas.

    dhc-record run.mcap                              # every /dhc topic, until Ctrl-C
    dhc-record run.mcap --until-done                 # ... until the world says all episodes ran
    dhc-record run.mcap --topics /dhc/status '/dhc/viz/*' --duration 60
    dhc-record run.mcap --namespace sim2             # the simulation of dhc-launch --namespace sim2

The file follows the layout `ros2 bag record -s mcap` uses, for Foxglove and `ros2 bag play
run.mcap` on a full ROS install: profile `ros2`; one `ros2msg` schema per type (the type's
`.msg` text, then every type it uses, each after a line of 80 `=` and `MSG: pkg/Type`, read
from the installed packages' `share/<pkg>/msg/`); messages as the CDR bytes that came off
the wire (raw subscriptions: nothing is decoded and encoded again), stamped with their
receive (log) and source (publish) times; and each channel's offered QoS in
`offered_qos_profiles` (rosbag2's YAML), so a player can latch what the run latched.

Topics: the known ones are subscribed at start by name (the latched map, episode,
readiness and result, status, the visualisation topics), the four per-agent topics of
every agent as soon as an episode announcement says how many there are (or at start with
`--expect-agents N`), and anything else under `/dhc` that the graph shows (polled twice a
second). A channel is registered when it is subscribed, so a topic without traffic is
still listed. A latched topic is read transient local, so a recorder started late still
gets the current map and goals; tick traffic before it started is not recorded
(`dhc-launch --record` starts it first and holds tick 0 until it listens).
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib
import os
import signal
import sys
import time
from collections.abc import Iterable, Sequence
from functools import partial

from dhc_msgs_py import auth, codecs, qos, topics, values

SEPARATOR = "=" * 80
READER_DEPTH = 1000  # the recorder's own queue: a busy machine must not make it drop bursts
READY_LINE = "dhc-record: recording"  # printed once the known topics are subscribed (dhc-launch waits for it)
LINKED_LINE = "dhc-record: linked"  # printed once every expected agent's publishers are seen (--expect-agents)
DRAIN_S = 1.0  # after the world's last status, time for the result and late samples


class RecordError(RuntimeError):
    """Something a recording cannot be made with; the message names it (type, file, topic)."""


# --------------------------------------------------------------------------- message definitions

PRIMITIVES = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}


def share_dirs() -> list[str]:
    """Where installed ROS packages keep `share/<pkg>`: this environment first, then AMENT_PREFIX_PATH."""
    prefixes = [sys.prefix, *os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)]
    out = []
    for p in prefixes:
        d = os.path.join(p, "share")
        if p and os.path.isdir(d) and d not in out:
            out.append(d)
    return out


def _split_type(name: str) -> tuple[str, str]:
    """`(pkg, Type)` of `pkg/msg/Type` or `pkg/Type`."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise RecordError(f"message type '{name}' is not pkg/msg/Type")


def _msg_text(pkg: str, typ: str, dirs: Sequence[str]) -> str:
    for d in dirs:
        path = os.path.join(d, pkg, "msg", f"{typ}.msg")
        if os.path.isfile(path):
            with open(path, encoding="utf-8") as f:
                return f.read()
    raise RecordError(f"no definition of {pkg}/msg/{typ}: {pkg}/msg/{typ}.msg is in none of {list(dirs)}")


def _field_types(text: str, pkg: str) -> list[tuple[str, str]]:
    """`(pkg, Type)` of the non-primitive fields of a `.msg` text, in order; constants are skipped."""
    out = []
    for line in text.splitlines():
        body = line.split("#", 1)[0].strip()
        tokens = body.split()
        if len(tokens) < 2 or "=" in tokens[1]:
            continue  # blank, comment or constant (`int32 ADD=0`)
        base = tokens[0].split("[", 1)[0].split("<=", 1)[0]
        if base in PRIMITIVES:
            continue
        if "/" in base:
            out.append(_split_type(base))
        elif base == "Header":
            out.append(("std_msgs", "Header"))
        else:
            out.append((pkg, base))
    return out


def message_definition(type_name: str, dirs: Sequence[str] | None = None) -> str:
    """The `ros2msg` schema of `pkg/msg/Type`: its text, then each dependency once, depth first."""
    dirs = list(dirs) if dirs is not None else share_dirs()
    root = _split_type(type_name)
    texts: dict[tuple[str, str], str] = {}
    order: list[tuple[str, str]] = []
    stack = [root]
    while stack:
        key = stack.pop()
        if key in texts:
            continue
        texts[key] = _msg_text(*key, dirs)
        order.append(key)
        stack.extend(reversed([t for t in _field_types(texts[key], key[0]) if t not in texts]))
    parts = [texts[root].rstrip("\n") + "\n"]
    for pkg, typ in order[1:]:
        parts.append(f"{SEPARATOR}\nMSG: {pkg}/{typ}\n{texts[(pkg, typ)].rstrip(chr(10))}\n")
    return "".join(parts)


def message_class(type_name: str):
    """The rclpy class of `pkg/msg/Type`."""
    pkg, typ = _split_type(type_name)
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), typ)
    except (ImportError, AttributeError):
        raise RecordError(f"message type {type_name} is not installed (no {pkg}.msg.{typ})") from None


# --------------------------------------------------------------------------- QoS as rosbag2 stores it


def _duration_yaml(d) -> str:
    ns = int(getattr(d, "nanoseconds", 0))
    return f"\n    sec: {ns // 1_000_000_000}\n    nsec: {ns % 1_000_000_000}"


def qos_yaml(profiles: Iterable) -> str:
    """`offered_qos_profiles` as rosbag2 (Jazzy) writes it: a YAML list, policies by name."""
    items = []
    for p in profiles:
        items.append(
            f"- history: {p.history.short_key}\n"
            f"  depth: {int(p.depth)}\n"
            f"  reliability: {p.reliability.short_key}\n"
            f"  durability: {p.durability.short_key}\n"
            f"  deadline:{_duration_yaml(p.deadline)}\n"
            f"  lifespan:{_duration_yaml(p.lifespan)}\n"
            f"  liveliness: {p.liveliness.short_key}\n"
            f"  liveliness_lease_duration:{_duration_yaml(p.liveliness_lease_duration)}\n"
            f"  avoid_ros_namespace_conventions: {'true' if p.avoid_ros_namespace_conventions else 'false'}"
        )
    return "\n".join(items) if items else "[]"


# --------------------------------------------------------------------------- which topics


def known_topics() -> dict[str, tuple[str, object]]:
    """The project's fixed topics: name -> (type, the QoS its publisher offers)."""
    return {
        topics.MAP: ("nav_msgs/msg/OccupancyGrid", qos.LATCHED),
        topics.EPISODE: ("std_msgs/msg/Int32MultiArray", qos.LATCHED),
        topics.READY: ("std_msgs/msg/Int32MultiArray", qos.LATCHED),
        topics.STATUS: ("std_msgs/msg/Int32MultiArray", qos.STATUS),
        topics.RESULT: ("std_msgs/msg/String", qos.LATCHED),
        topics.VIZ_AGENTS: ("geometry_msgs/msg/PoseArray", qos.STATUS),
        topics.VIZ_GOALS: ("geometry_msgs/msg/PoseArray", qos.LATCHED),
        topics.VIZ_MARKERS: ("visualization_msgs/msg/MarkerArray", qos.STATUS),
    }


def agent_topics(agent: int) -> dict[str, tuple[str, object]]:
    """The four per-agent topics of one agent: name -> (type, offered QoS)."""
    return {
        topics.sensing(agent): ("std_msgs/msg/Int32MultiArray", qos.TICK),
        topics.comm(agent): ("std_msgs/msg/Float32MultiArray", qos.TICK),
        topics.inbox(agent): ("std_msgs/msg/Float32MultiArray", qos.INBOX),
        topics.action(agent): ("std_msgs/msg/Int32MultiArray", qos.TICK),
    }


def reader_qos(offered):
    """A subscription that matches `offered` and keeps up: same reliability and durability, deep queue."""
    from rclpy.qos import HistoryPolicy, QoSProfile

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=READER_DEPTH,
        reliability=offered.reliability,
        durability=offered.durability,
    )


def _offered_by_graph(endpoints: list):
    """One profile a subscription can match every listed publisher with, or None without publishers."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    if not endpoints:
        return None
    profiles = [e.qos_profile for e in endpoints]
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    return QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


# --------------------------------------------------------------------------- the recorder


class McapSink:
    """An MCAP file in the ros2 profile: schemas and channels registered on first use."""

    def __init__(self, path: str):
        from mcap.writer import CompressionType, Writer

        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        # Small chunks: a recorder killed hard loses at most this much at the end of the file.
        self.writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self.writer.start(profile="ros2", library="dhc-record")
        self.writer.add_metadata("rosbag2", {"ROS_DISTRO": "jazzy"})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._dirs = share_dirs()

    def channel(self, topic: str, type_name: str, offered: list) -> int:
        if topic not in self._channels:
            if type_name not in self._schemas:
                text = message_definition(type_name, self._dirs)
                self._schemas[type_name] = self.writer.register_schema(type_name, "ros2msg", text.encode())
            meta = {"offered_qos_profiles": qos_yaml(offered)}
            self._channels[topic] = self.writer.register_channel(topic, "cdr", self._schemas[type_name], meta)
            self.counts[topic] = 0
        return self._channels[topic]

    def write(self, channel: int, topic: str, data: bytes, log_ns: int, publish_ns: int) -> None:
        self.writer.add_message(channel, log_ns, data, publish_ns, sequence=self.counts[topic])
        self.counts[topic] += 1

    def close(self) -> None:
        if self._file.closed:
            return
        self.writer.finish()
        self._file.close()


class Recorder:
    """Subscribes and writes; `node` is an rclpy node the caller spins."""

    def __init__(self, node, sink: McapSink, patterns: Sequence[str] = (), expect_agents: int = 0):
        self.node = node
        self.namespace = node.get_namespace()  # topics are recorded by their absolute names under it
        self.sink = sink
        self.patterns = list(patterns)
        self.subscribed: dict[str, str] = {}  # topic -> type
        self.subscriptions: dict[str, object] = {}
        self.expect_agents = expect_agents
        self.linked = expect_agents == 0
        self.channels: dict[str, int] = {}  # topic -> MCAP channel id
        self.agents_known = 0
        self.all_done_at: float | None = None
        self.errors: list[str] = []
        for name, (type_name, offered) in known_topics().items():
            self._subscribe(name, type_name, offered)
        self._add_agents(expect_agents)
        self.timer = node.create_timer(0.5, self.discover)
        if not self.linked:
            self.link_timer = node.create_timer(0.1, self._check_linked)

    def _check_linked(self) -> None:
        """Whether every expected agent's publishers (readiness, comm, action) are matched."""
        if self.linked:
            return
        n = self.expect_agents
        names = [topics.comm(i) for i in range(n)] + [topics.action(i) for i in range(n)]
        subs = [self.subscriptions.get(self._abs(t)) for t in [topics.READY, *names]]
        if any(s is None for s in subs):
            self.linked = True  # filtered out by --topics: nothing to wait for there
        elif subs[0].get_publisher_count() >= n and all(s.get_publisher_count() > 0 for s in subs[1:]):
            self.linked = True
        if self.linked:
            self.link_timer.cancel()
            print(f"{LINKED_LINE} to {n} agents", flush=True)

    def _abs(self, topic: str) -> str:
        return topics.resolve(topic, self.namespace)

    def wanted(self, topic: str) -> bool:
        if not topics.is_project_topic(topic, self.namespace):
            return False
        return not self.patterns or any(fnmatch.fnmatchcase(topic, p) for p in self.patterns)

    def _subscribe(self, topic: str, type_name: str, offered, profiles: list | None = None) -> None:
        """Subscribe matching `offered` and register the channel at once (as rosbag2 does: a topic
        without traffic is still in the file), with `profiles` (default `[offered]`) as its QoS."""
        topic = self._abs(topic)
        if topic in self.subscribed or not self.wanted(topic):
            return
        try:
            cls = message_class(type_name)
            self.channels[topic] = self.sink.channel(topic, type_name, profiles or [offered])
        except RecordError as err:
            if topic not in self.errors:
                self.errors.append(topic)
                print(f"dhc-record: not recording {topic}: {err}", file=sys.stderr, flush=True)
            return
        self.subscriptions[topic] = self.node.create_subscription(
            cls, topic, partial(self._on_message, topic), reader_qos(offered), raw=True
        )
        self.subscribed[topic] = type_name

    def discover(self) -> None:
        """Subscribe to project topics the graph shows that are not recorded yet."""
        for name, types in self.node.get_topic_names_and_types():
            if name in self.subscribed or not types or not self.wanted(name):
                continue
            endpoints = self.node.get_publishers_info_by_topic(name)
            offered = _offered_by_graph(endpoints)
            if offered is not None:  # a topic with subscribers only has nothing to record yet
                self._subscribe(name, types[0], offered, [e.qos_profile for e in endpoints])

    def _add_agents(self, n: int) -> None:
        for i in range(self.agents_known, n):
            for name, (type_name, offered) in agent_topics(i).items():
                self._subscribe(name, type_name, offered)
        self.agents_known = max(self.agents_known, n)

    def _on_message(self, topic: str, data: bytes, info) -> None:
        received = int(info.get("received_timestamp", 0)) or time.time_ns()
        published = int(info.get("source_timestamp", 0)) or received
        self.sink.write(self.channels[topic], topic, data, received, published)
        if topic in (self._abs(topics.EPISODE), self._abs(topics.STATUS)):
            self._watch(topic, data)

    def _watch(self, topic: str, data: bytes) -> None:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Int32MultiArray

        try:
            msg = deserialize_message(data, Int32MultiArray)
            auth.strip_tag(msg)  # a keyed run's announcement: read, not verified
            if topic == self._abs(topics.EPISODE):
                self._add_agents(codecs.decode_episode(msg).num_agents)
            else:
                status = codecs.decode_status(msg)
                self._add_agents(len(status.positions))
                if status.state == values.STATE_ALL_DONE and self.all_done_at is None:
                    self.all_done_at = time.monotonic()
        except values.MessageError:
            pass  # recorded as it came; only the recorder's bookkeeping skips it


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dhc-record", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("out", metavar="OUT.mcap", help="recording to write (replaced if it exists)")
    p.add_argument(
        "--topics",
        nargs="+",
        default=[],
        metavar="TOPIC",
        help="record only these topics (names or shell patterns such as '/dhc/agent_*/action'); default all /dhc",
    )
    p.add_argument(
        "--namespace", default="", metavar="NAME", help="the simulation's namespace (dhc-launch --namespace NAME)"
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--until-done", action="store_true", help="stop once the world reports that every episode ran")
    p.add_argument(
        "--expect-agents",
        type=int,
        default=0,
        metavar="N",
        help=f"subscribe to agents 0..N-1 at once and print '{LINKED_LINE}' when all their publishers are seen",
    )
    return p


def _checked_namespace(args: argparse.Namespace) -> str:
    """The namespace of a valid command line; ValueError naming the mistake otherwise."""
    if not args.out.endswith(".mcap"):
        raise ValueError(f"{args.out}: the recording must be a .mcap file")
    if args.duration is not None and args.duration <= 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    namespace = topics.normalize_namespace(args.namespace)
    head = topics.resolve(topics.BASE, namespace) + "/"
    bad = [t for t in args.topics if not t.startswith(head)]
    if bad:
        raise ValueError(f"not project topics (they start with {head}): {bad}")
    return namespace


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        namespace = _checked_namespace(args)
    except ValueError as err:
        print(f"dhc-record: {err}", file=sys.stderr)
        return 2
    from dhc_msgs_py.ros_env import describe_env, make_executor, setup_ros_env

    setup_ros_env()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    try:
        sink = McapSink(args.out)
    except OSError as err:
        print(f"dhc-record: cannot write {args.out}: {err}", file=sys.stderr)
        return 2
    # A signal only sets a flag: raised inside a callback it could cut a write to the file in half.
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("dhc_record", namespace=namespace)
    code = 0
    try:
        recorder = Recorder(node, sink, args.topics, max(0, args.expect_agents))
        executor = make_executor(message_info=True)  # _on_message takes the MessageInfo (timestamps)
        executor.add_node(node)
        print(f"{READY_LINE} {args.out} ({describe_env()})", flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.1)
            now = time.monotonic()
            if end is not None and now >= end:
                break
            if args.until_done and recorder.all_done_at is not None and now - recorder.all_done_at >= DRAIN_S:
                break
        drain_end = time.monotonic() + 0.3  # what already arrived still goes into the file
        while rclpy.ok() and time.monotonic() < drain_end:
            executor.spin_once(timeout_sec=0.02)
    except ExternalShutdownException:
        code = 1
    finally:
        sink.close()
        node.destroy_node()
        rclpy.try_shutdown()
    total = sum(sink.counts.values())
    print(f"dhc-record: {args.out}: {total} messages on {len(sink.counts)} topics", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
