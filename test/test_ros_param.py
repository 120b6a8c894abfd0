"""Swapping the checkpoint of running agent nodes by parameter: bad refused, good used from the next episode."""

from __future__ import annotations

import time

import numpy as np
import pytest
from core_helpers import exercised, perturbed_shipped_checkpoint

from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.launch import Launch
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances

pytestmark = pytest.mark.timeout(240)


def test_checkpoint_parameter_swap(tmp_path, ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Int32MultiArray

    from dhc_msgs_py import codecs, qos, topics, values

    # The agents start on the shipped model and are swapped to a noisy copy of it: both act (turn, meet),
    # and their traces tell them apart.
    good = tmp_path / "noisy.pt"
    perturbed_shipped_checkpoint(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    n = 3
    # Episode 0 runs its 30 ticks (the shipped model does not solve it), time enough for the swap to land in it.
    # The agents (onnx backend) import torch to read the .pt while their executor waits: on a busy host that
    # can take longer than the default action timeout, which would make the world move on without them.
    world = WorldConfig(
        random_seed=8,
        agents=n,
        size=16,
        count=2,
        max_steps=30,
        tick_rate=5.0,
        action_timeout=60.0,
        result_path=str(tmp_path / "r.jsonl"),
    )
    node = rclpy.create_node("swapper", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    status: list[values.Status] = []
    node.create_subscription(
        Int32MultiArray, topics.STATUS, lambda m: status.append(codecs.decode_status(m)), qos.STATUS
    )
    clients = [AsyncParameterClient(node, f"dhc_agent_{i}") for i in range(n)]

    def spin_until(cond, timeout=120.0):
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, "timed out"
            executor.spin_once(timeout_sec=0.1)

    def set_all(path) -> list:
        futures = [c.set_parameters([Parameter("checkpoint", value=str(path))]) for c in clients]
        spin_until(lambda: all(f.done() for f in futures), 60)
        return [f.result().results[0] for f in futures]

    launch = Launch(world, "", single_process=True, log_dir=str(tmp_path), echo=False)
    try:
        launch.start()
        spin_until(lambda: any(s.episode == 0 and s.tick >= 2 for s in status))
        for c in clients:
            spin_until(lambda c=c: c.services_are_ready(), 30)
        for r in set_all(tmp_path / "missing.pt"):
            assert not r.successful and "no such checkpoint file" in r.reason
        for r in set_all(truncated):
            assert not r.successful and str(truncated) in r.reason
        for r in set_all(good):
            assert r.successful, r.reason
        executor.spin_once(timeout_sec=0.05)
        assert status[-1].episode == 0, "the swap must land during episode 0 for this test to mean anything"
        assert launch.wait(timeout=200) == 0
    finally:
        launch.stop()
        node.destroy_node()
    episodes = read_results(world.result_path)["episodes"]
    instances = load_instances(world)
    old, new = load_policy(), load_policy(str(good))
    for k, policy in ((0, old), (1, new)):
        ref = run_episode(policy, instances[k], 30, episode=k)
        np.testing.assert_array_equal(np.array(episodes[k]["actions"]), ref.actions)
    # Preconditions: both networks act, and each episode's trace is one the other network would not
    # have made, so the comparisons above tell old from new.
    for k, other in ((0, new), (1, old)):
        seen = exercised([episodes[k]], [instances[k]])
        assert seen["actions"] >= 3 and seen["collisions"] > 0, (k, seen)
        assert not np.array_equal(run_episode(other, instances[k], 30, episode=k).actions, episodes[k]["actions"])
