"""`dhc-echo`: print a project topic readably, or list the live ones.

    dhc-echo --list
    dhc-echo /dhc/agent_3/comm          # episode, tick, round, sender, norm, first values
    dhc-echo /dhc/agent_3/sensing       # the window as text: # obstacle, A agent, @ self
    dhc-echo /dhc/agent_3/action -n 5   # the action by name and the agent's counters
    dhc-echo /dhc/status
    dhc-echo /dhc/viz/markers           # markers per namespace, message links as cell pairs
    dhc-echo --namespace sim2 /sim2/dhc/status    # a simulation started with dhc-launch --namespace sim2

Decoding uses the same codecs as the nodes, so a malformed message is shown as such. Every topic
`--list` shows can be echoed. The domain is ROS_DOMAIN_ID, as for every tool (dhc_msgs_py.ros_env).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

import numpy as np

from dhc_msgs_py import auth, codecs, qos, topics, values
from dhc_msgs_py.ros_env import describe_env, setup_ros_env
from dhc_msgs_py.values import MessageError
from sim_world.grid import action_name


def format_comm(m: values.CommMessage) -> str:
    first = ", ".join(f"{v:+.3f}" for v in m.vector[:4])
    return (
        f"episode {m.episode} tick {m.tick} round {m.round} sender {m.sender}: "
        f"|e| = {float(np.linalg.norm(m.vector)):.4f}, D = {m.vector.size}, first [{first}, ...]"
    )


OFF_MAP = "~"
EPISODE_WAIT_S = 2.0  # for the latched announcement before echoing a window


def format_sensing(s: values.Sensing, map_shape: tuple[int, int] | None = None) -> str:
    """The window as text; with the episode's `map_shape`, cells beyond the map read `~` (the
    window is zero-padded there, so without it they would look free)."""
    k = s.window.shape[-1]
    rows = []
    for r in range(k):
        row = ""
        for c in range(k):
            y, x = int(s.position[0]) + r - k // 2, int(s.position[1]) + c - k // 2
            if r == k // 2 and c == k // 2:
                row += "@"
            elif map_shape is not None and not (0 <= y < map_shape[0] and 0 <= x < map_shape[1]):
                row += OFF_MAP
            elif s.window[1, r, c]:
                row += "#"
            elif s.window[0, r, c]:
                row += "A"
            else:
                row += "."
        rows.append("  " + row)
    others = ", ".join(f"{aid}@({dr:+d},{dc:+d})" for aid, dr, dc in s.others) or "none"
    head = f"episode {s.episode} tick {s.tick} agent {s.agent} at (row {s.position[0]}, col {s.position[1]})"
    if s.goal is not None:
        head += f", goal (row {s.goal[0]}, col {s.goal[1]})"
    legend = "  (# obstacle, A agent, @ self, . free" + (", ~ off the map)" if map_shape is not None else ")")
    return "\n".join([head, *rows, legend, f"  sensed agents (id@(d_row,d_col)): {others}"])


def format_action(a: values.ActionMessage) -> str:
    return (
        f"episode {a.episode} tick {a.tick} agent {a.agent}: {action_name(a.action)}{' (escape)' if a.escaped else ''} "
        f"(skipped {a.skipped}, received {a.received}, malformed {a.malformed})"
    )


def format_status(s: values.Status) -> str:
    return (
        f"episode {s.episode} tick {s.tick}/{s.max_steps} [{s.state_name}] on goal {s.on_goal}/{len(s.positions)}; "
        f"positions {s.positions.tolist()}"
    )


def format_episode(e: values.EpisodeInfo) -> str:
    return (
        f"episode {e.episode}: {e.num_agents} agents, {e.map_shape[0]}x{e.map_shape[1]} map "
        f"(crc32 {e.map_crc32:08x}), step limit {e.max_steps}, seed {e.seed}, comm {e.comm}, run {e.run}; "
        f"goals {e.goals.tolist()}"
    )


def format_ready(r: values.Ready) -> str:
    return f"agent {r.agent} (pid {r.pid}): ready for episode {r.episode}, linked {r.linked}"


def format_map(grid: np.ndarray) -> str:
    lines = ["".join("#" if v else "." for v in row) for row in grid]
    return f"map {grid.shape[0]}x{grid.shape[1]}, {int(grid.sum())} obstacles\n" + "\n".join(lines)


def format_cells(label: str, cells: np.ndarray) -> str:
    shown = ", ".join(f"{i}@({r},{c})" for i, (r, c) in enumerate(cells.tolist())) or "none"
    return f"{label} (id@(row,col)): {shown}"


def format_markers(msg) -> str:
    from sim_world.node.visualization import decode_links

    per_ns: dict[str, int] = {}
    cleared = False
    for m in msg.markers:
        if m.action == 3:  # DELETEALL, which opens each episode
            cleared = True
            continue
        per_ns[m.ns] = per_ns.get(m.ns, 0) + 1
    counts = ", ".join(f"{ns} {n}" for ns, n in sorted(per_ns.items())) or "none"
    pairs = decode_links(msg).tolist()
    shown = ", ".join(f"({a[0]},{a[1]})-({b[0]},{b[1]})" for a, b in pairs) or "none"
    return f"markers: {counts}{' (after DELETEALL)' if cleared else ''}; message links (row,col)-(row,col): {shown}"


def viz_handlers() -> dict:
    from geometry_msgs.msg import PoseArray
    from visualization_msgs.msg import MarkerArray

    from sim_world.node.visualization import decode_pose_array

    return {
        topics.VIZ_AGENTS: (PoseArray, qos.STATUS, lambda m: format_cells("agents", decode_pose_array(m))),
        topics.VIZ_GOALS: (PoseArray, qos.LATCHED, lambda m: format_cells("goals", decode_pose_array(m))),
        topics.VIZ_MARKERS: (MarkerArray, qos.STATUS, format_markers),
    }


def handler_for(topic: str, namespace: str = "/", map_shape=None):
    """`(message type, QoS, decode-and-format function)` of a project topic under `namespace`.

    `map_shape`: a callable giving the current episode's map shape (or None), for sensing windows."""
    from nav_msgs.msg import OccupancyGrid
    from std_msgs.msg import Float32MultiArray, Int32MultiArray, String

    rel = topics.relative(topic, namespace)
    if rel is None:
        where = f"under the namespace {namespace}" if namespace != "/" else f"under {topics.PREFIX}/"
        raise ValueError(f"{topic} is not a dhc topic {where}; try dhc-echo --list")
    parsed = topics.parse_agent_topic(rel)
    if parsed is not None:
        kind = parsed[1]
        if kind == "comm":
            return Float32MultiArray, qos.INBOX, lambda m: format_comm(codecs.decode_comm(m))
        if kind == "inbox":  # the relay's bundle: one line per message in it
            return Float32MultiArray, qos.INBOX, lambda m: "\n".join(map(format_comm, codecs.decode_inbox(m)))
        if kind == "sensing":
            shape = map_shape or (lambda: None)
            return Int32MultiArray, qos.TICK, lambda m: format_sensing(codecs.decode_sensing(m), shape())
        return Int32MultiArray, qos.TICK, lambda m: format_action(codecs.decode_action(m))
    table = {
        topics.STATUS: (Int32MultiArray, qos.STATUS, lambda m: format_status(codecs.decode_status(m))),
        topics.EPISODE: (Int32MultiArray, qos.LATCHED, lambda m: format_episode(codecs.decode_episode(m))),
        topics.READY: (Int32MultiArray, qos.LATCHED_MANY_WRITERS, lambda m: format_ready(codecs.decode_ready(m))),
        topics.MAP: (OccupancyGrid, qos.LATCHED, lambda m: format_map(codecs.decode_map(m))),
        topics.RESULT: (String, qos.LATCHED, lambda m: m.data),
        **viz_handlers(),
    }
    if rel not in table:
        raise ValueError(f"{topic} is not a dhc topic; try dhc-echo --list")
    return table[rel]


def _namespace_of(topic: str | None, flag: str) -> str:
    """The simulation's namespace: `--namespace`, else what precedes `/dhc/` in an absolute topic."""
    namespace = topics.normalize_namespace(flag)
    if topic and not flag and topics.relative(topic) is None:
        head, sep, _ = topic.rpartition(topics.PREFIX + "/")  # `/sim2/dhc/status`: namespace /sim2
        if sep and head:
            namespace = topics.normalize_namespace(head)
    return namespace


def _list(node, namespace: str, wait: float) -> int:
    import rclpy

    end = time.monotonic() + wait
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    found = [(n, t) for n, t in node.get_topic_names_and_types() if topics.is_project_topic(n, namespace)]
    if not found:
        where = topics.resolve(topics.BASE, namespace)
        print(f"no dhc topics seen under {where}/ ({describe_env()})", file=sys.stderr)
        return 1
    for name, types in sorted(found):
        print(f"{name}  [{', '.join(types)}]")
    return 0


def _echo(node, topic: str, namespace: str, count: int) -> int:
    import rclpy
    from std_msgs.msg import Int32MultiArray

    shape: list = [None]
    try:
        msg_type, profile, show = handler_for(topic, namespace, lambda: shape[0])
    except ValueError as err:
        print(f"dhc-echo: {err}", file=sys.stderr)
        return 2
    seen = 0

    def callback(msg) -> None:
        nonlocal seen
        seen += 1
        try:
            signed = auth.strip_tag(msg)  # shown, not verified: dhc-echo holds no key
            print(show(msg) + ("\n(signed: hmac tag not checked)" if signed else ""), flush=True)
        except MessageError as err:
            print(f"malformed: {err}", flush=True)
        print("---", flush=True)

    def on_episode(msg) -> None:
        with contextlib.suppress(MessageError):
            auth.strip_tag(msg)
            shape[0] = tuple(codecs.decode_episode(msg).map_shape)

    if topics.parse_agent_topic(topic, namespace) is not None:
        # The announcement (latched) gives the map size, so that a window's off-map cells can be told from
        # free ones: it is awaited briefly before the first window is shown.
        episode = topics.resolve(topics.EPISODE, namespace)
        node.create_subscription(Int32MultiArray, episode, on_episode, qos.LATCHED)
        end = time.monotonic() + EPISODE_WAIT_S
        while rclpy.ok() and shape[0] is None and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    node.create_subscription(msg_type, topic, callback, profile)
    while rclpy.ok() and (count <= 0 or seen < count):
        rclpy.spin_once(node, timeout_sec=0.1)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dhc-echo", description="Print a dhc topic readably, or list them.")
    parser.add_argument("topic", nargs="?", help="e.g. /dhc/agent_0/comm, /dhc/status, /dhc/viz/markers")
    parser.add_argument("--list", action="store_true", help="list the live dhc topics with their types")
    parser.add_argument("-n", "--count", type=int, default=0, help="exit after this many messages (0: never)")
    parser.add_argument("--wait", type=float, default=2.0, help="seconds of discovery before --list answers")
    parser.add_argument(
        "--namespace", default="", help="the simulation's namespace (dhc-launch --namespace NAME); default: the root"
    )
    ns = parser.parse_args(argv)
    if not ns.list and not ns.topic:
        parser.error("give a TOPIC or --list")
    try:
        namespace = _namespace_of(ns.topic, ns.namespace)
    except ValueError as err:
        print(f"dhc-echo: {err}", file=sys.stderr)
        return 2
    topic = topics.resolve(ns.topic, namespace) if ns.topic else ""  # `dhc/status` reads as under the namespace
    setup_ros_env()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node("dhc_echo")
    try:
        return _list(node, namespace, ns.wait) if ns.list else _echo(node, topic, namespace, ns.count)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
