"""What a direct-mode agent pays for a neighbour it has just sensed: creating a subscription to its
comm topic, the subscription matching the neighbour's writer, and the first sample arriving.

One process hosts `--peers` publisher nodes (one DDS participant, as `dhc-agent --ids` has), each
writing a 256-float message on its own `dhc/agent_<j>/comm` every `--period` seconds, with the
direct mode's QoS (reliable, transient local, keep last 2). This process then, peer after peer,
creates a subscription with that QoS and times

- create: the `create_subscription` call itself (what the agent's sensing callback spends on it);
- matched: from before the call until the subscription sees the writer (`get_publisher_count()`);
- first: from before the call until the first sample is taken: with transient local it is the
  writer's latest history, delivered on matching, so it does not wait for the next publish;
- destroy: the `destroy_subscription` call;

and the same for a volatile subscription (keep last 16), whose first sample is the first one
written after matching: `first - matched` is what a volatile topic would make the agent wait.

    .venv/bin/python benchmarks/bench_comm_subscribe.py --peers 16 --repeat 3

Prints a markdown table (p50 / p90 / max ms per step and QoS). Uses ROS_DOMAIN_ID if set, else a
free one of its own; ROS_AUTOMATIC_DISCOVERY_RANGE as set (default LOCALHOST).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

PUBLISHER_ROLE = "--publishers"


def _profiles():
    from dhc_msgs_py import qos

    return {"transient local (direct)": qos.COMM_DIRECT, "volatile (tick)": qos.TICK}


def run_publishers(peers: int, period: float) -> int:
    """The publisher side, in its own process: `peers` nodes, each writing its comm topic."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from std_msgs.msg import Float32MultiArray

    from dhc_msgs_py import qos, topics
    from dhc_msgs_py.ros_env import make_executor

    rclpy.init()
    nodes, pubs = [], []
    for j in range(peers):
        node = Node(f"bench_peer_{j}")
        nodes.append(node)
        pubs.append(node.create_publisher(Float32MultiArray, topics.comm(j), qos.COMM_DIRECT))
    executor = make_executor()
    for node in nodes:
        executor.add_node(node)
    msg = Float32MultiArray()
    count = 0
    print("publishing", flush=True)
    try:
        while rclpy.ok():
            count += 1
            msg.data = [float(count)] * 256
            for p in pubs:
                p.publish(msg)
            end = time.monotonic() + period
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=max(0.0, end - time.monotonic()))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # terminated by the measuring process
    finally:
        rclpy.try_shutdown()
    return 0


def measure(peers: int, repeat: int, timeout: float) -> dict[str, dict[str, list[float]]]:
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Float32MultiArray

    from dhc_msgs_py import topics
    from dhc_msgs_py.ros_env import make_executor

    rclpy.init()
    node = Node("bench_subscriber")
    executor = make_executor()
    executor.add_node(node)
    out: dict[str, dict[str, list[float]]] = {}
    try:
        # Discovery of the publishers' participant first, so the first sample is not its cost.
        warm = node.create_subscription(Float32MultiArray, topics.comm(0), lambda _m: None, 1)
        end = time.monotonic() + 60.0
        while warm.get_publisher_count() == 0 and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        node.destroy_subscription(warm)
        for label, profile in _profiles().items():
            rows: dict[str, list[float]] = {"create": [], "matched": [], "first": [], "destroy": [], "missed": []}
            for _ in range(repeat):
                for j in range(peers):
                    got: list[float] = []
                    t0 = time.monotonic()
                    sub = node.create_subscription(
                        Float32MultiArray, topics.comm(j), lambda _m, got=got: got.append(time.monotonic()), profile
                    )
                    t1 = time.monotonic()
                    matched = None
                    end = t0 + timeout
                    while not got and time.monotonic() < end:
                        if matched is None and sub.get_publisher_count() > 0:
                            matched = time.monotonic()
                        executor.spin_once(timeout_sec=0.001)
                    if matched is None and sub.get_publisher_count() > 0:
                        matched = time.monotonic()
                    d0 = time.monotonic()
                    node.destroy_subscription(sub)
                    d1 = time.monotonic()
                    rows["create"].append(t1 - t0)
                    rows["destroy"].append(d1 - d0)
                    if matched is not None:
                        rows["matched"].append(matched - t0)
                    if got:
                        rows["first"].append(got[0] - t0)
                    else:
                        rows["missed"].append(1.0)
            out[label] = rows
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--peers", type=int, default=16, help="publisher nodes (topics) to subscribe to in turn")
    p.add_argument("--repeat", type=int, default=3, help="rounds over all peers per QoS")
    p.add_argument("--period", type=float, default=0.05, help="seconds between two samples of one peer")
    p.add_argument("--timeout", type=float, default=5.0, help="give up on one first sample after this many s")
    p.add_argument(PUBLISHER_ROLE, action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from dhc_msgs_py.ros_env import describe_env, setup_ros_env

    setup_ros_env(fresh_domain=True)
    if args.publishers:
        return run_publishers(args.peers, args.period)
    cmd = [sys.executable, __file__, PUBLISHER_ROLE, "--peers", str(args.peers), "--period", str(args.period)]
    pub = subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert pub.stdout is not None
        pub.stdout.readline()  # "publishing"
        results = measure(args.peers, args.repeat, args.timeout)
    finally:
        pub.terminate()
        try:
            pub.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pub.kill()
            pub.wait()
    print(
        f"## Subscribing to a neighbour's comm topic\n\n{describe_env()}; {args.peers} peers in one publisher "
        f"process, a sample every {args.period * 1e3:.0f} ms; {args.repeat} rounds; load average "
        f"{'/'.join(f'{x:.1f}' for x in os.getloadavg())}.\n"
    )
    print("| QoS | create ms | matched ms | first sample ms | destroy ms | no sample within timeout |")
    print("|---|---|---|---|---|---|")
    for label, rows in results.items():

        def cell(values):
            if not values:
                return "n/a"
            v = 1e3 * np.asarray(values)
            return f"{np.percentile(v, 50):.2f} / {np.percentile(v, 90):.2f} / {v.max():.2f}"

        cells = [label, *(cell(rows[k]) for k in ("create", "matched", "first", "destroy")), str(len(rows["missed"]))]
        print("| " + " | ".join(cells) + " |")
    print("\nCells: p50 / p90 / max over every subscription, ms from before create_subscription.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
