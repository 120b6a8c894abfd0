"""Direct communication (`comm: direct`): each agent subscribes to the comm topics of the agents it
senses and the world relays nothing; real world and agent processes over DDS, the shipped model,
equal to the centralized runner tick for tick (the one-process case signed with a shared key, so
the agents verify each other's messages). Preconditions asserted: neighbours appear mid-episode
(some not even sensed the tick before, so their subscription is made in the tick it is needed) and
the 2-nearest cap binds."""

from __future__ import annotations

import secrets
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from core_helpers import exercised, neighbour_arrivals

from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime import ros as ros_runtime
from dhc_ros.runtime.centralized import run_episode
from sim_world.instances import load_npz, random_instance
from sim_world.node.world_core import WorldConfig

pytestmark = pytest.mark.timeout(300)
QUICKSTART = Path(__file__).resolve().parent.parent / "data" / "quickstart_40x40_8agents.npz"


def _instances(single_process: bool):
    if single_process:  # 20x20: the cap binds often, neighbours come and go every few ticks
        rng = np.random.default_rng(2024)
        return [random_instance(rng, 20, 8, 0.3, f"random20_s2024[{i}]") for i in range(2)], 64
    return load_npz(str(QUICKSTART)), 256  # 8 agents that meet mid-episode on 40x40


@pytest.mark.parametrize("single_process", [False, True], ids=["one-process-per-agent", "one-process"])
def test_direct_comm_equals_centralized(tmp_path, single_process):
    instances, max_steps = _instances(single_process)
    key_file = ""
    if single_process:  # and signed: the agents verify each other's comm messages with the shared key
        key_file = str(tmp_path / "dhc.key")
        Path(key_file).write_text(secrets.token_hex(32))
    results = ros_runtime.evaluate(
        "",
        instances,
        max_steps,
        single_process=single_process,
        log_dir=str(tmp_path / "logs"),
        comm="direct",
        key_file=key_file,
    )
    policy = load_policy()
    refs = [run_episode(policy, inst, max_steps, episode=k) for k, inst in enumerate(instances)]
    for got, ref in zip(results, refs, strict=True):
        assert (got.success, got.steps) == (ref.success, ref.steps)
        np.testing.assert_array_equal(got.actions, ref.actions)
        np.testing.assert_array_equal(got.positions, ref.positions)
    arrivals = neighbour_arrivals(refs, instances)
    assert arrivals["appeared"] > 0 and arrivals["unsensed"] > 0, arrivals
    assert exercised(refs, instances)["capped"] > 0
    for c in ros_runtime.episode_counters(str(tmp_path / "logs" / "group0" / "result.json")):
        assert c["comm"] == "direct"
        assert sum(c["msg_timeouts"]) == 0 and sum(c["action_timeouts"]) == 0, c
        assert c["malformed"] == {} and sum(c["agent_malformed"]) == 0
        assert not any(c.get("auth_rejected", {}).values()), c.get("auth_rejected")
        assert all(v == 0 for v in c["relay"].values()), c["relay"]  # the world carried no message
        # Each agent heard its own sensing and the messages of the agents it sensed.
        assert c["messages_received_per_agent_tick"] > 1, c


def test_an_agent_of_the_other_comm_mode_exits_naming_both(tmp_path):
    ros_args = ["-p", "random_seed:=1", "-p", "agents:=2", "-p", "size:=10", "-p", "comm:=direct"]
    world = subprocess.Popen(
        [sys.executable, "-m", "sim_world.node.world_node", "--ros-args", *ros_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(0.5)
        agent = [sys.executable, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=0"]
        proc = subprocess.run(agent, capture_output=True, text=True, timeout=90, check=False)
    finally:
        world.terminate()
        world.wait(timeout=20)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "agent 0: the world runs comm direct, this agent comm relay; start it with -p comm:=direct" in proc.stderr


def test_drops_need_the_relay():
    with pytest.raises(ValueError, match=r"drop_probability 0\.1 needs comm relay"):
        WorldConfig(random_seed=0, comm="direct", drop_probability=0.1).validate()
    with pytest.raises(ValueError, match="comm must be one of"):
        WorldConfig(random_seed=0, comm="radio").validate()
