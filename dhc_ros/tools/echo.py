"""`dhc-echo`: print a project topic readably, or list the live ones.

    dhc-echo --list
    dhc-echo /dhc/agent_3/comm          # episode, tick, round, sender, norm, first values
    dhc-echo /dhc/agent_3/sensing       # the window as text: # obstacle, A agent, @ self
    dhc-echo /dhc/agent_3/action -n 5   # the action by name and the agent's counters
    dhc-echo /dhc/status

Decoding uses the same codecs as the nodes, so a malformed message is shown as such.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from dhc_msgs_py import codecs, qos, topics, values
from dhc_msgs_py.ros_env import describe_env, setup_ros_env
from dhc_msgs_py.values import MessageError
from sim_world.grid import action_name


def format_comm(m: values.CommMessage) -> str:
    first = ", ".join(f"{v:+.3f}" for v in m.vector[:4])
    return (
        f"episode {m.episode} tick {m.tick} round {m.round} sender {m.sender}: "
        f"|e| = {float(np.linalg.norm(m.vector)):.4f}, D = {m.vector.size}, first [{first}, ...]"
    )


def format_sensing(s: values.Sensing) -> str:
    k = s.window.shape[-1]
    rows = []
    for r in range(k):
        row = ""
        for c in range(k):
            if r == k // 2 and c == k // 2:
                row += "@"
            elif s.window[1, r, c]:
                row += "#"
            elif s.window[0, r, c]:
                row += "A"
            else:
                row += "."
        rows.append("  " + row)
    others = ", ".join(f"{aid}@({dr:+d},{dc:+d})" for aid, dr, dc in s.others) or "none"
    head = f"episode {s.episode} tick {s.tick} agent {s.agent} at (row {s.position[0]}, col {s.position[1]})"
    return "\n".join([head, *rows, f"  sensed agents (id@(d_row,d_col)): {others}"])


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
        f"(crc32 {e.map_crc32:08x}), step limit {e.max_steps}, seed {e.seed}; goals {e.goals.tolist()}"
    )


def format_ready(r: values.Ready) -> str:
    return f"agent {r.agent} (pid {r.pid}): ready for episode {r.episode}, linked {r.linked}"


def format_map(grid: np.ndarray) -> str:
    lines = ["".join("#" if v else "." for v in row) for row in grid]
    return f"map {grid.shape[0]}x{grid.shape[1]}, {int(grid.sum())} obstacles\n" + "\n".join(lines)


def handler_for(topic: str):
    """`(message type, QoS, decode-and-format function)` of a project topic."""
    from nav_msgs.msg import OccupancyGrid
    from std_msgs.msg import Float32MultiArray, Int32MultiArray, String

    parsed = topics.parse_agent_topic(topic)
    if parsed is not None:
        kind = parsed[1]
        if kind == "comm":
            return Float32MultiArray, qos.INBOX, lambda m: format_comm(codecs.decode_comm(m))
        if kind == "inbox":  # the relay's bundle: one line per message in it
            return Float32MultiArray, qos.INBOX, lambda m: "\n".join(map(format_comm, codecs.decode_inbox(m)))
        if kind == "sensing":
            return Int32MultiArray, qos.TICK, lambda m: format_sensing(codecs.decode_sensing(m))
        return Int32MultiArray, qos.TICK, lambda m: format_action(codecs.decode_action(m))
    table = {
        topics.STATUS: (Int32MultiArray, qos.STATUS, lambda m: format_status(codecs.decode_status(m))),
        topics.EPISODE: (Int32MultiArray, qos.LATCHED, lambda m: format_episode(codecs.decode_episode(m))),
        topics.READY: (Int32MultiArray, qos.LATCHED_MANY_WRITERS, lambda m: format_ready(codecs.decode_ready(m))),
        topics.MAP: (OccupancyGrid, qos.LATCHED, lambda m: format_map(codecs.decode_map(m))),
        topics.RESULT: (String, qos.LATCHED, lambda m: m.data),
    }
    if topic not in table:
        raise ValueError(f"{topic} is not a dhc topic; try dhc-echo --list")
    return table[topic]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dhc-echo", description="Print a dhc topic readably, or list them.")
    parser.add_argument("topic", nargs="?", help="e.g. /dhc/agent_0/comm, /dhc/status")
    parser.add_argument("--list", action="store_true", help="list the live dhc topics with their types")
    parser.add_argument("-n", "--count", type=int, default=0, help="exit after this many messages (0: never)")
    parser.add_argument("--wait", type=float, default=2.0, help="seconds of discovery before --list answers")
    ns = parser.parse_args(argv)
    if not ns.list and not ns.topic:
        parser.error("give a TOPIC or --list")
    setup_ros_env()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node("dhc_echo")
    try:
        if ns.list:
            end = time.monotonic() + ns.wait
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.1)
            found = [(n, t) for n, t in node.get_topic_names_and_types() if topics.is_project_topic(n)]
            if not found:
                print(f"no dhc topics seen ({describe_env()})", file=sys.stderr)
                return 1
            for name, types in sorted(found):
                print(f"{name}  [{', '.join(types)}]")
            return 0
        try:
            msg_type, profile, show = handler_for(ns.topic)
        except ValueError as err:
            print(f"dhc-echo: {err}", file=sys.stderr)
            return 2
        seen = 0

        def callback(msg) -> None:
            nonlocal seen
            seen += 1
            try:
                print(show(msg), flush=True)
            except MessageError as err:
                print(f"malformed: {err}", flush=True)
            print("---", flush=True)

        node.create_subscription(msg_type, ns.topic, callback, profile)
        while rclpy.ok() and (ns.count <= 0 or seen < ns.count):
            rclpy.spin_once(node, timeout_sec=0.1)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
