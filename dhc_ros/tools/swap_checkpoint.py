"""`dhc-swap-checkpoint PATH --agents 0-7`: point running agent nodes at another checkpoint.

It sets each agent node's `checkpoint` parameter (what `ros2 param set /dhc_agent_3
checkpoint PATH` does on a full ROS install). Each agent loads and validates the file
itself: a bad one is refused with the reason and the old network keeps running; a good
one takes effect at the agent's next episode. Exits 1 if any agent refused or did not answer.
"""

from __future__ import annotations

import argparse
import os
import sys

from dhc_msgs_py import topics
from dhc_msgs_py.ros_env import setup_ros_env


def agent_node_name(agent_id: int, namespace: str = "/") -> str:
    """The agent node's fully qualified name: `/dhc_agent_3`, or `/sim2/dhc_agent_3` under a namespace."""
    return f"{topics.normalize_namespace(namespace).rstrip('/')}/dhc_agent_{agent_id}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dhc-swap-checkpoint", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="checkpoint file as the agents' machines see it ('' = the shipped model)")
    parser.add_argument("--agents", required=True, help="agent ids, e.g. 0-7 or 0,2,5")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each agent (default 10)")
    parser.add_argument("--namespace", default="", help="the simulation's namespace (dhc-launch --namespace NAME)")
    args = parser.parse_args(argv)
    from dhc_ros.agent.node import parse_ids

    try:
        ids = parse_ids(args.agents)
        topics.normalize_namespace(args.namespace)
    except ValueError as exc:
        parser.error(str(exc))
    # A path is sent as the agents will open it; absolute unless it is meant for another machine.
    path = os.path.abspath(args.checkpoint) if args.checkpoint and os.path.exists(args.checkpoint) else args.checkpoint

    setup_ros_env()
    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    rclpy.init()
    node = rclpy.create_node("dhc_swap_checkpoint")
    failures = 0
    try:
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=path)
        request = SetParameters.Request(parameters=[Parameter(name="checkpoint", value=value)])
        for agent in ids:
            name = agent_node_name(agent, args.namespace)
            client = node.create_client(SetParameters, f"{name}/set_parameters")
            if not client.wait_for_service(timeout_sec=args.timeout):
                print(f"agent {agent}: no answer from {name} within {args.timeout:g} s")
                failures += 1
                continue
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=args.timeout)
            result = future.result()
            if result is None:
                print(f"agent {agent}: set_parameters did not complete within {args.timeout:g} s")
                failures += 1
            elif result.results[0].successful:
                print(f"agent {agent}: accepted {path or 'the shipped model'} (used from its next episode)")
            else:
                print(f"agent {agent}: refused: {result.results[0].reason}")
                failures += 1
            node.destroy_client(client)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
