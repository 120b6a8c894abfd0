"""Swapping the checkpoint of running agent nodes by parameter: bad refused, good used from the next episode."""

from __future__ import annotations

import time

import numpy as np
import pytest

from dhc_ros.policy.checkpoint import save_checkpoint
from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.loader import UNTRAINED, load_policy
from dhc_ros.policy.network import DHCNet
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.launch import Launch
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances

pytestmark = pytest.mark.timeout(240)


def test_checkpoint_parameter_swap(tmp_path, ros_context):
    import rclpy
    import torch
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Int32MultiArray

    from dhc_msgs_py import codecs, qos, topics, values

    torch.manual_seed(1)
    good = tmp_path / "seed1.pt"
    save_checkpoint(good, DHCNet(), {"source": "untrained, seed 1 (test)"})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    n = 3
    world = WorldConfig(
        random_seed=4, agents=n, size=12, count=2, max_steps=20, tick_rate=4.0, result_path=str(tmp_path / "r.jsonl")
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

    launch = Launch(world, UNTRAINED, single_process=True, log_dir=str(tmp_path), echo=False)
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
    old, new = DHCPolicy.untrained(0), load_policy(str(good))
    for ep, inst, policy in ((episodes[0], instances[0], old), (episodes[1], instances[1], new)):
        ref = run_episode(policy, inst, 20)
        np.testing.assert_array_equal(np.array(ep["actions"]), ref.actions)
    # ...and the swap made a difference, so the comparison above tells old from new.
    assert not np.array_equal(run_episode(old, instances[1], 20).actions, np.array(episodes[1]["actions"]))
