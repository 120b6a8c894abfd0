"""dhc-swap-checkpoint against real agent processes: a good file is accepted, a bad one refused by name,
and the next episode runs the accepted network."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import torch
from core_helpers import exercised, perturbed_shipped_checkpoint

from dhc_msgs_py import params
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances


def swap(path, agents="0-1", timeout=30):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "dhc_ros.tools.swap_checkpoint",
            str(path),
            "--agents",
            agents,
            "--timeout",
            str(timeout),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_swap_accepts_good_and_refuses_bad(tmp_path):
    # The agents run the shipped model (every command's default); a swap must keep its architecture.
    # The good file is a noisy copy of it: a network that acts, otherwise than the shipped one.
    good = tmp_path / "good.pt"
    perturbed_shipped_checkpoint(good)
    bad = tmp_path / "bad.pt"
    payload = torch.load(good, weights_only=True)
    del payload["state_dict"]["state.bias"]
    torch.save(payload, bad)
    world = WorldConfig(random_seed=3, agents=2, size=10, max_steps=20, result_path=str(tmp_path / "r.jsonl"))
    agents = subprocess.Popen(
        [sys.executable, "-m", "dhc_ros.agent.node", "--ids", "0-1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        accepted = swap(good)
        assert accepted.returncode == 0, accepted.stdout + accepted.stderr
        assert accepted.stdout.count("accepted") == 2
        refused = swap(bad)
        assert refused.returncode == 1
        assert refused.stdout.count("refused") == 2 and "state.bias" in refused.stdout
        absent = swap(good, agents="7", timeout=2)
        assert absent.returncode == 1 and "no answer" in absent.stdout
        # An episode now: the agents run the accepted network (the refused file changed nothing).
        run = subprocess.run(
            [sys.executable, "-m", "sim_world.node.world_node", "--ros-args", *params.to_ros_args(world)],
            capture_output=True,
            text=True,
            timeout=150,
            check=False,
        )
        assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    finally:
        os.killpg(agents.pid, signal.SIGTERM)
        deadline = time.monotonic() + 20
        while agents.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        if agents.poll() is None:
            os.killpg(agents.pid, signal.SIGKILL)
        agents.wait()
    (ep,) = read_results(world.result_path)["episodes"]
    inst = load_instances(world)[0]
    ref = run_episode(load_policy(str(good)), inst, 20)
    np.testing.assert_array_equal(np.array(ep["actions"]), ref.actions)
    # Preconditions: the swapped-in network acts, and the shipped one would have acted otherwise.
    seen = exercised([ep], [inst])
    assert seen["actions"] >= 3 and seen["collisions"] > 0, seen
    assert not np.array_equal(run_episode(load_policy(), inst, 20).actions, ref.actions)
