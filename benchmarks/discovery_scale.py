"""How many ROS processes on this host find each other under LOCALHOST discovery, with and without
the project's Fast DDS profile (dhc_msgs_py.ros_env).

N plain rclpy processes each create one node with a publisher and a subscription on one topic and
spin until a common deadline; then each counts the subscriptions its publisher matched and the
publishers its subscription matched (N each when every process found every other). Printed per
setup: processes that came up, processes that matched all N, the lowest count, and processes still
running a while after the deadline (hung: seen in Fast DDS's shared-memory port recovery).

    .venv/bin/python benchmarks/discovery_scale.py --processes 40            # stock rmw setup, then the profile
    .venv/bin/python benchmarks/discovery_scale.py --processes 48 --setups profile

Each setup runs in a domain of its own (claimed like the tests'); every process is stopped at the end.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from dhc_msgs_py.ros_env import PROFILES_ENV, RANGE_ENV, claim_free_domain, setup_ros_env

SETUPS = ("stock", "profile")
HANG_GRACE_S = 30.0  # after the deadline, a process still running this long is counted as hung
HOLD_S = 15.0  # each process stays this long after counting, so the later ones still see it


def child(deadline: float, out: str) -> None:
    import rclpy
    from std_msgs.msg import Empty

    rclpy.init()
    node = rclpy.create_node(f"probe_{os.getpid()}")
    pub = node.create_publisher(Empty, "/dhc/discovery_probe", 10)
    sub = node.create_subscription(Empty, "/dhc/discovery_probe", lambda _msg: None, 10)
    with open(f"{out}.up", "w") as f:
        f.write(f"{time.time()}\n")
    while time.time() < deadline:
        rclpy.spin_once(node, timeout_sec=0.2)
    with open(out, "w") as f:
        f.write(f"{pub.get_subscription_count()} {sub.get_publisher_count()}\n")
    while time.time() < deadline + HOLD_S:
        rclpy.spin_once(node, timeout_sec=0.2)
    node.destroy_node()
    rclpy.shutdown()


def run_setup(setup: str, n: int, wait: float, folder: str) -> dict:
    env = dict(os.environ)
    env.pop(PROFILES_ENV, None)
    env[RANGE_ENV] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(claim_free_domain())
    if setup == "profile":
        setup_ros_env(env=env)
    deadline = time.time() + wait
    with open(os.path.join(folder, f"{setup}.log"), "w") as log:
        procs = [
            subprocess.Popen(
                [sys.executable, __file__, "--child", str(deadline), os.path.join(folder, f"{setup}_{k}")],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            for k in range(n)
        ]
        try:
            while time.time() < deadline + HOLD_S + HANG_GRACE_S and any(p.poll() is None for p in procs):
                time.sleep(0.5)
        finally:
            hung = sum(p.poll() is None for p in procs)
            for p in procs:
                if p.poll() is None:
                    p.kill()
                p.wait()
    counts = []
    for k in range(n):
        try:
            with open(os.path.join(folder, f"{setup}_{k}")) as f:
                counts.append(tuple(int(v) for v in f.read().split()))
        except (OSError, ValueError):
            counts.append(None)
    up = sum(os.path.exists(os.path.join(folder, f"{setup}_{k}.up")) for k in range(n))
    seen = [min(c) for c in counts if c]
    return {
        "setup": setup,
        "domain": env["ROS_DOMAIN_ID"],
        "up": up,
        "all": sum(c == (n, n) for c in counts),
        "lowest": min(seen) if seen else None,
        "hung": hung,
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        child(float(argv[1]), argv[2])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--processes", type=int, default=40, help="processes per setup (default 40; above 32 shows it)")
    p.add_argument("--wait", type=float, default=150.0, help="seconds from the first start to the count")
    p.add_argument("--setups", nargs="+", choices=SETUPS, default=list(SETUPS))
    args = p.parse_args(argv)
    load0 = "/".join(f"{x:.1f}" for x in os.getloadavg())
    rows = []
    with tempfile.TemporaryDirectory(prefix="dhc_discovery_") as folder:
        for setup in args.setups:
            rows.append(run_setup(setup, args.processes, args.wait, folder))
            print(f"# done: {setup}", file=sys.stderr, flush=True)
    n = args.processes
    load1 = "/".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{n} processes, counted {args.wait:g} s after the first start; load average {load0} -> {load1}")
    print()
    print(f"| setup | domain | came up | matched all {n} | lowest count | hung |")
    print("|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['setup']} | {r['domain']} | {r['up']} | {r['all']} | {r['lowest']} | {r['hung']} |")
    return 0 if all(r["all"] == n for r in rows if r["setup"] == "profile") else 1


if __name__ == "__main__":
    sys.exit(main())
