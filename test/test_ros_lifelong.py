"""Lifelong mode over ROS: real world and agent processes over DDS reproduce the centralized runner
tick for tick, arrivals and goal changes included (the agents learn each new goal from their
sensing, keep their hidden state and recompute their own heuristic), with the shipped model."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dhc_ros.policy.action_selection import ESCAPE, SelectionConfig
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime import ros as ros_runtime
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.render import load_recording
from dhc_ros.tools.terminal_view import render_frame
from sim_world.instances import random_instance
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances

pytestmark = pytest.mark.timeout(300)
SEED, GOAL_SEED = 4, 17


def test_ros_runtime_equals_centralized_in_lifelong_mode(tmp_path):
    rng = np.random.default_rng(6)
    instances = [random_instance(rng, 9, 5, 0.2, f"lifelong[{i}]") for i in range(2)]
    max_steps = 40
    results = ros_runtime.evaluate(
        "",
        instances,
        max_steps,
        log_dir=str(tmp_path / "logs"),
        seed=SEED,
        action_selection=ESCAPE,
        goal_seed=GOAL_SEED,
    )
    policy = load_policy()
    policy.selection = SelectionConfig(mode=ESCAPE)
    refs = [run_episode(policy, inst, max_steps, SEED, k, GOAL_SEED) for k, inst in enumerate(instances)]
    for got, ref in zip(results, refs, strict=True):
        assert got.steps == ref.steps == max_steps and not got.success
        np.testing.assert_array_equal(got.actions, ref.actions)
        np.testing.assert_array_equal(got.positions, ref.positions)
        np.testing.assert_array_equal(got.goals, ref.goals)
        assert got.arrivals == ref.arrivals and got.escapes == ref.escapes
    # Preconditions: goals moved mid-episode, some agent reached at least two.
    assert max(max(r.arrivals) for r in refs) >= 2
    assert sum(sum(r.arrivals) for r in refs) >= 6
    counters = ros_runtime.episode_counters(str(tmp_path / "logs" / "group0" / "result.jsonl"))
    for c, ref in zip(counters, refs, strict=True):
        assert c["lifelong"] is True and c["goal_seed"] == GOAL_SEED
        assert c["throughput"] == pytest.approx(ref.throughput)
        assert sum(c["action_timeouts"]) == 0 and sum(c["msg_timeouts"]) == 0


def test_launch_lifelong_records_and_views_the_moving_goals(tmp_path):
    """`dhc-launch --lifelong --record --view`: the result carries arrivals and the goal trace, the
    centralized runner agrees, dhc-render reads the moving goals back from the recording (its
    /dhc/viz/goals), and the terminal view drew frames with goals that had moved."""
    mcap, result = str(tmp_path / "run.mcap"), str(tmp_path / "result.jsonl")
    flags = ["--random-seed", "3", "--agents", "3", "--size", "8", "--density", "0.1", "--max-steps", "30"]
    cmd = [sys.executable, "-m", "dhc_ros.tools.launch", *flags, "--lifelong", "--goal-seed", "2"]
    cmd += ["--single-process", "--view", "--record", mcap, "--result-path", result, "--log-dir", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=240, check=False)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "lifelong episode(s) ran, throughput" in out.stdout
    episode = read_results(result)["episodes"][0]
    (inst,) = load_instances(WorldConfig(random_seed=3, agents=3, size=8, density=0.1))
    ref = run_episode(load_policy(), inst, 30, goal_seed=2)
    np.testing.assert_array_equal(episode["positions"], ref.positions)
    np.testing.assert_array_equal(episode["goals"], ref.goals)
    assert episode["arrivals"] == ref.arrivals and max(ref.arrivals) >= 2  # precondition: goals moved
    run = load_recording(mcap)
    np.testing.assert_array_equal(run.goal_trace, ref.goals)
    moved = [t for t in range(31) if (ref.goals[t] != ref.goals[0]).any()]
    drawn = [t for t in moved if render_frame(inst.grid, ref.goals[t], ref.positions[t]) in out.stdout]
    assert drawn, "the view drew no frame with a moved goal"
