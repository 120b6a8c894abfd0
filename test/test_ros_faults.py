"""Faults with real processes: a killed and restarted agent, lossy links, garbage on topics,
bad checkpoints, and Ctrl-C of dhc-launch."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
from core_helpers import exercised, lossy_reference

from dhc_ros.agent.core import AgentConfig
from dhc_ros.policy.action_selection import SelectionConfig
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.launch import Launch
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig, load_instances
from sim_world.world import World

pytestmark = pytest.mark.timeout(240)
PY = sys.executable


def _logged_tick(log_path: str) -> int:
    """The latest tick the world's progress output shows (-1: none yet)."""
    latest = -1
    if os.path.exists(log_path):
        with open(log_path) as f:
            for line in f:
                parts = line.split()
                if len(parts) > 3 and parts[0] == "episode" and parts[2] == "tick":
                    latest = max(latest, int(parts[3].split("/")[0]))
    return latest


def _wait_for_tick(log_path: str, tick: int, timeout: float = 120.0) -> None:
    """Until the world's progress output shows a tick >= `tick` (it prints about twice a second)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if _logged_tick(log_path) >= tick:
            return
        time.sleep(0.2)
    raise AssertionError(f"world never reached tick {tick}; log {log_path}")


def test_bad_checkpoint_path_and_file_exit_before_joining(tmp_path):
    missing = tmp_path / "nope.pt"
    out = subprocess.run(
        [PY, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=0", "-p", f"checkpoint:={missing}"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert str(missing) in out.stderr and "no such checkpoint file" in out.stderr
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a torch file")
    out = subprocess.run(
        [PY, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=1", "-p", f"checkpoint:={garbage}"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert str(garbage) in out.stderr and "not a torch checkpoint" in out.stderr


def test_launch_with_bad_checkpoint_stops_before_any_episode(tmp_path):
    world = WorldConfig(random_seed=0, agents=2, size=10, max_steps=5, progress=False)
    launch = Launch(world, str(tmp_path / "missing.pt"), single_process=True, log_dir=str(tmp_path), echo=False)
    assert launch.run(timeout=120) == 2
    assert launch.results == []
    with open(tmp_path / "agents.log") as f:
        assert "no such checkpoint file" in f.read()


def _near_others(positions, i: int, radius: int = 4) -> int:
    """Ticks of a trace where agent i had another agent within radio range (Chebyshev `radius`)."""
    pos = np.asarray(positions)[:-1]
    gap = np.abs(pos - pos[:, i : i + 1]).max(-1)
    gap[:, i] = radius + 1
    return int((gap <= radius).any(1).sum())


def test_kill_one_agent_mid_episode_then_restart(tmp_path):
    """Agent 1, killed at tick 4 and started again with the same command: the world waits for it once
    (then counts its stays), its neighbours skip its messages without the world timing them out, and
    the restarted process takes up the episode from its next sensing and brings agent 1 to its goal."""
    world = WorldConfig(
        random_seed=0,  # agent 1 needs about 22 ticks to its goal: it is far from it when killed
        agents=4,
        size=12,
        max_steps=60,
        tick_rate=4.0,
        action_timeout=3.0,
        result_path=str(tmp_path / "r.jsonl"),
    )
    launch = Launch(  # the shipped model: agents that move, meet and reach their goals
        world, "", single_process=False, agent=AgentConfig(msg_timeout=1.0), log_dir=str(tmp_path), echo=False
    )
    try:
        launch.start()
        _wait_for_tick(str(tmp_path / "world.log"), 4)
        victim = launch.agents["agent_1"]
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=10)
        # Ticks go on without it before it comes back (the output lags up to ~2 ticks): its neighbours
        # must do without its messages, not only the world without its action.
        _wait_for_tick(str(tmp_path / "world.log"), _logged_tick(str(tmp_path / "world.log")) + 3)
        # Restarted with the same command: it must learn episode and tick from its next sensing. (On the same
        # network too, the shipped model: one of another architecture is refused.)
        cmd = [PY, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=1", "-p", "msg_timeout:=1.0"]
        launch.agents["agent_1_restarted"] = launch._spawn(cmd, "agent_1b")
        assert launch.wait(timeout=200) == 0
    finally:
        launch.stop()
    (res,) = read_results(world.result_path)["episodes"]
    assert res["action_timeouts"][1] == 1  # waited for once, then not until it spoke again
    assert 1 <= res["missing_actions"][1] < 60
    assert res["rejoins"][1] == 1  # the restarted process acted again
    assert res["action_timeouts"][0] == res["action_timeouts"][2] == res["action_timeouts"][3] == 0
    assert res["success"], "the restarted agent 1 must reach its goal (and the others theirs)"
    # Preconditions. Agent 1 reached its goal only well after its dead ticks (the kill comes at tick 4,
    # or up to ~3 ticks later as the progress output is read), so the restarted process moved it there;
    # while dead it was a neighbour of another agent, whose skipped messages the world did not wait for.
    inst = load_instances(world)[0]
    off_goal = np.flatnonzero((np.array(res["positions"])[:, 1] != inst.goals[1]).any(-1))
    assert off_goal.max() + 1 > 4 + 3 + res["missing_actions"][1], (off_goal.max(), res["missing_actions"])
    assert sum(res["msg_timeouts"][j] for j in (0, 2, 3)) > 0, res["msg_timeouts"]
    seen = exercised([res], [inst])
    assert seen["actions"] >= 3, seen


def test_dropped_messages_equal_the_reference_fed_the_same_losses(tmp_path):
    world = WorldConfig(
        random_seed=4, agents=8, size=8, density=0.1, max_steps=10, drop_probability=0.3, drop_seed=2, progress=False
    )
    world.result_path = str(tmp_path / "result.jsonl")  # with the trace
    # Torch on both sides, greedy; generous timeouts so only the relay's drops make an agent skip (a
    # neighbour that timed out is waited for as long as any other: no shorter suspect grace).
    agent = AgentConfig(msg_timeout=1.5, suspect_grace=1.5, backend="torch", action_selection="greedy")
    launch = Launch(world, "", single_process=True, agent=agent, log_dir=str(tmp_path), echo=False)
    assert launch.run(timeout=200) == 0
    (res,) = read_results(world.result_path)["episodes"]
    policy = load_policy("", backend="torch")
    policy.selection = SelectionConfig()  # greedy, as the agents were told
    ref, lost = lossy_reference(policy, load_instances(world)[0], 10, 0.3, 2)
    np.testing.assert_array_equal(np.array(res["actions"]), ref)
    assert res["relay"]["dropped"] > 0 and lost.sum() > 0
    # Every lost neighbour message is skipped and counted, and nothing else is: a neighbour that waited
    # out a lost round-1 message is still waited for in round 2 (AgentCore._deadline).
    assert res["msg_timeouts"] == lost.tolist()
    assert sum(res["action_timeouts"]) == 0
    no_loss = run_episode(policy, load_instances(world)[0], 10)
    assert not np.array_equal(no_loss.actions, ref), "the losses change nothing here: the test would test nothing"


def test_garbage_on_topics_is_dropped_counted_and_harmless(tmp_path, ros_context):
    import rclpy
    from std_msgs.msg import Float32MultiArray, Int32MultiArray, MultiArrayDimension

    from dhc_msgs_py import qos, topics

    # About 27 ticks of the shipped model, with collisions: time for the garbage to come, agents that meet.
    world = WorldConfig(random_seed=14, agents=4, size=12, max_steps=40, tick_rate=5.0, progress=True)
    world.result_path = str(tmp_path / "r.jsonl")
    node = rclpy.create_node("garbage", context=ros_context)
    pubs = {
        "comm": node.create_publisher(Float32MultiArray, topics.comm(1), qos.TICK),
        "inbox": node.create_publisher(Float32MultiArray, topics.inbox(2), qos.INBOX),
        "action": node.create_publisher(Int32MultiArray, topics.action(0), qos.TICK),
    }
    bad_comm = Float32MultiArray(data=[float("nan")] * 3)
    bad_comm.layout.dim = [MultiArrayDimension(label="episode", size=0, stride=0)]
    bad_action = Int32MultiArray(data=[9, 9])
    stop = threading.Event()

    def spam():
        while not stop.is_set():
            pubs["comm"].publish(bad_comm)
            pubs["inbox"].publish(bad_comm)
            pubs["action"].publish(bad_action)
            time.sleep(0.05)

    launch = Launch(world, "", single_process=True, log_dir=str(tmp_path), echo=False)  # the shipped model
    spammer = threading.Thread(target=spam, daemon=True)
    try:
        launch.start()
        spammer.start()
        assert launch.wait(timeout=200) == 0
    finally:
        stop.set()
        launch.stop()
        node.destroy_node()
    (res,) = launch.results
    assert res["malformed"].get(topics.comm(1), 0) > 0
    assert res["malformed"].get(topics.action(0), 0) > 0
    assert res["agent_malformed"][2] > 0
    ep = read_results(world.result_path)["episodes"][0]
    inst = load_instances(world)[0]
    ref = run_episode(load_policy(), inst, 40)
    np.testing.assert_array_equal(np.array(ep["actions"]), ref.actions)
    np.testing.assert_array_equal(np.array(ep["positions"]), ref.positions)
    assert sum(res["action_timeouts"]) == 0
    # Preconditions: the agents act (a network stuck on one action would equal its reference whatever
    # the garbage did), and the spammed agents talk with real neighbours: agent 1's comm topic carries
    # real messages beside the garbage, agent 2's inbox real bundles.
    seen = exercised([ep], [inst])
    assert seen["actions"] >= 3 and seen["collisions"] > 0, seen
    assert _near_others(ep["positions"], 1) > 0 and _near_others(ep["positions"], 2) > 0


def test_sigint_of_launch_leaves_no_process(tmp_path):
    # The shipped model, with more episodes than the test can see end: the signal comes mid-run.
    cmd = [PY, "-m", "dhc_ros.tools.launch", "--random-seed", "1", "--agents", "3", "--size", "12", "--count", "50"]
    cmd += ["--max-steps", "500", "--tick-rate", "5", "--log-dir", str(tmp_path)]
    # As from a script's background job (bash `cmd &`), which starts with SIGINT ignored: dhc-launch
    # still stops on it, as `ros2 launch` does.
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),  # noqa: PLW1509 (one call, no locks)
    )
    try:
        _wait_for_tick(str(tmp_path / "world.log"), 2)
        family = psutil.Process(proc.pid).children(recursive=True)
        assert len(family) >= 4  # the world and three agents
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    _gone, alive = psutil.wait_procs(family, timeout=10)
    assert alive == [], f"left behind: {[p.pid for p in alive]}"


def test_agents_outlive_their_world_take_a_restarted_one_with_another_instance_and_exit_on_sigterm(tmp_path):
    """A world killed mid-episode and started again, announcing episode 0 again but of another
    instance: the agents' latched readiness for the old one does not count (episode keys), they
    begin the new one afresh (the trace equals the centralized runner's), then stop at once on
    SIGTERM (they used to linger for minutes)."""
    from dhc_msgs_py import params

    world = WorldConfig(random_seed=1, agents=3, size=12, max_steps=30, tick_rate=10.0)
    launch = Launch(world, "", single_process=False, log_dir=str(tmp_path), echo=False)  # the shipped model
    host = world2 = None
    try:
        launch.start()
        # Also a process hosting several agent nodes, as --single-process starts it, with ids beyond this
        # world's agents: it exits naming the world's agent count (it would idle forever).
        host = launch._spawn([PY, "-m", "dhc_ros.agent.node", "--ids", "3-4", "--ros-args"], "host")
        _wait_for_tick(str(tmp_path / "world.log"), 2)
        os.killpg(launch.world.pid, signal.SIGKILL)
        launch.world.wait(timeout=10)
        time.sleep(2.5)  # long enough for every agent to see its world gone
        agents = list(launch.agents.values())
        assert all(p.poll() is None for p in agents), "agents must outlive their world (it may come back)"
        assert host.wait(timeout=30) == 2
        assert "the world has 3 agents (ids 0-2)" in (tmp_path / "host.log").read_text()
        again = dataclasses.replace(world, random_seed=2, result_path=str(tmp_path / "again.jsonl"))
        world2 = launch._spawn(
            [PY, "-m", "sim_world.node.world_node", "--ros-args", *params.to_ros_args(again)], "world2"
        )
        assert world2.wait(timeout=150) == 0
        for p in agents:
            os.kill(p.pid, signal.SIGTERM)  # the process only, not its group
        for p in agents:
            p.wait(timeout=20)  # raises TimeoutExpired if one lingers
    finally:
        launch.stop()
        for p in (host, world2):
            if p is not None and p.poll() is None:
                p.kill()
    (ep,) = read_results(str(tmp_path / "again.jsonl"))["episodes"]
    assert load_instances(again)[0].goals.tolist() != load_instances(world)[0].goals.tolist()
    policy = load_policy()
    ref = run_episode(policy, load_instances(again)[0], 30)
    np.testing.assert_array_equal(np.array(ep["actions"]), ref.actions)
    assert sum(ep["action_timeouts"]) == 0 and ep["absent_at_start"] == []
    # Precondition: agents that kept the memory of the first world (killed after 2 ticks or a few
    # more) would have acted otherwise in the second, so the equality above shows a fresh start.
    for warm_ticks in range(2, 9):
        assert not np.array_equal(
            _run_warm(policy, load_instances(world)[0], load_instances(again)[0], warm_ticks), ref.actions
        )


def _run_warm(policy, first, second, warm_ticks: int) -> np.ndarray:
    """Greedy actions on `second` by agents whose hidden state ran `warm_ticks` of `first` (0: fresh)."""
    warm = World(first, warm_ticks)
    hidden = policy.initial_hidden(first.num_agents)
    while not warm.finished:
        out = policy.step(warm.observe(), warm.positions, hidden)
        hidden = out.hidden
        warm.step(out.actions)
    world, actions = World(second, 30), []
    while not world.finished:
        out = policy.step(world.observe(), world.positions, hidden)
        hidden = out.hidden
        world.step(out.actions)
        actions.append(out.actions)
    return np.stack(actions)
