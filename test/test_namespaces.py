"""Two simulations in one ROS domain, side by side, each under its own namespace.

Topic names are relative, so `dhc-launch --namespace NAME` moves the world, the agents and
their every topic to `/NAME/dhc/...`. Two real launches (different instances and agent
counts) share this test's domain: each must run its episode with no foreign readiness, no
malformed message and no timeout, while the graph shows both namespaces and nothing at
`/dhc/`; a third launch of a namespace already running is refused.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from core_helpers import exercised

from dhc_msgs_py import topics
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances


def test_topic_names_are_relative_and_resolve_under_a_namespace():
    assert topics.STATUS == "dhc/status" and topics.sensing(3) == "dhc/agent_3/sensing"
    assert topics.resolve(topics.STATUS) == "/dhc/status"
    assert topics.resolve(topics.comm(2), "sim2") == "/sim2/dhc/agent_2/comm"
    assert topics.parse_agent_topic("/sim2/dhc/agent_2/comm", "/sim2") == (2, "comm")
    assert topics.parse_agent_topic("/dhc/agent_2/comm", "/sim2") is None
    assert topics.is_project_topic("/a/dhc/map", "a") and not topics.is_project_topic("/a/dhc/map")
    assert topics.normalize_namespace("") == "/" and topics.normalize_namespace("/fleet/sim2/") == "/fleet/sim2"
    with pytest.raises(ValueError, match="namespace '2x'"):
        topics.normalize_namespace("2x")


def _launch(namespace: str, seed: int, agents: int, out, tick_rate: float = 10.0) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "dhc_ros.tools.launch", "--namespace", namespace, "--random-seed", str(seed)]
    cmd += ["--agents", str(agents), "--size", "10", "--max-steps", "30", "--single-process"]  # the shipped model
    cmd += ["--tick-rate", str(tick_rate), "--result-path", str(out), "--timeout", "150"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_two_simulations_share_a_domain_without_seeing_each_other(tmp_path, ros_context, ros_domain):
    import rclpy

    runs = {"a": (1, 3), "b": (2, 4)}
    # 5 ticks/s: the shipped model solves these in 12 and 16 ticks; a must still run when the second launch comes.
    procs = {ns: _launch(ns, seed, n, tmp_path / f"{ns}.jsonl", 5.0) for ns, (seed, n) in runs.items()}
    node = rclpy.create_node("namespace_probe", context=ros_context)
    seen: set[str] = set()
    try:
        end = time.monotonic() + 120
        # Every topic asserted below: the world starts before its agents, so its status can show up
        # before the agents' topics have been discovered.
        wanted = {"/a/dhc/status", "/b/dhc/status", "/a/dhc/agent_2/sensing", "/b/dhc/agent_3/sensing"}
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            seen |= {name for name, _ in node.get_topic_names_and_types()}
            if wanted <= seen:
                break
            time.sleep(0.2)
        # A second launch of a simulation that runs is refused at once, naming what to change.
        again = subprocess.run(
            [sys.executable, "-m", "dhc_ros.tools.launch", "--namespace", "a", "--random-seed", "1", "--agents", "3"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        outputs = {ns: p.communicate(timeout=150)[0] for ns, p in procs.items()}
    finally:
        node.destroy_node()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for ns, p in procs.items():
        assert p.returncode == 0, f"{ns}:\n{outputs[ns]}"
        assert f"ROS_DOMAIN_ID={ros_domain} dhc-echo --namespace /{ns} /{ns}/dhc/status" in outputs[ns]
    assert wanted <= seen, seen
    assert not any(name.startswith("/dhc/") for name in seen), sorted(n for n in seen if n.startswith("/dhc/"))
    assert "/a/dhc/agent_3/sensing" not in seen, "simulation a has 3 agents: b's agent 3 must not show up there"
    for ns, (_, n) in runs.items():
        data = read_results(str(tmp_path / f"{ns}.jsonl"))
        (episode,) = data["episodes"]
        assert len(episode["positions"][0]) == n
        totals = data["totals"]
        assert totals["malformed"] == {} and totals["action_timeouts"] == 0 and totals["msg_timeouts"] == 0, totals
        # Each simulation decided as if alone (a message of the other one would change the actions), and
        # its agents did act and talk: a network stuck on one action, or agents never in radio range,
        # would hide a leak.
        inst = load_instances(WorldConfig(random_seed=runs[ns][0], agents=n, size=10))[0]
        np.testing.assert_array_equal(np.array(episode["actions"]), run_episode(load_policy(), inst, 30).actions)
        acted = exercised([episode], [inst])
        assert acted["actions"] >= 3 and episode["messages_received_per_agent_tick"] > 1, (acted, episode)
    assert again.returncode == 2, again.stdout + again.stderr
    assert f"another dhc-launch on this host runs the simulation under /a in ROS_DOMAIN_ID={ros_domain}" in (
        again.stderr
    )
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain)
