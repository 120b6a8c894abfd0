"""How a run begins and ends: no live agent left, results that survive every end, clashes refused
(a second world, a second agent of one id, another run under the same episode number), exit codes
on signals, and an instance solved at its start. The ROS tests run real processes over DDS."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from dhc_msgs_py import codecs, values
from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.loader import UNTRAINED
from dhc_ros.runtime.centralized import run_episode
from dhc_ros.tools.launch import Launch
from sim_world.instances import make_instance, random_instance, save_npz
from sim_world.node.results import ResultsWriter, read_results
from sim_world.node.world_core import END_NO_AGENT, END_SOLVED, END_STEP_LIMIT, WorldConfig, WorldCore, load_instances

pytestmark = pytest.mark.timeout(300)
PY = sys.executable
LAUNCH = [PY, "-m", "dhc_ros.tools.launch", "--untrained", "0", "--single-process"]


def _instances(n: int, count: int = 1, seed: int = 0):
    return load_instances(WorldConfig(random_seed=seed, agents=n, size=8, count=count))


def _ready_all(world: WorldCore, now: float) -> list:
    out = []
    for i in range(world.num_agents):
        out = world.on_ready(values.Ready(i, world.episode, True, key=world.key), now)
    return out


# ---------------------------------------------------------------------------------------- the core


def test_with_no_live_agent_the_episode_ends_failed_after_no_agent_timeout():
    config = WorldConfig(random_seed=0, max_steps=200, action_timeout=10.0, no_agent_timeout=25.0)
    world = WorldCore(_instances(3, count=2), config)
    world.start(0.0)
    assert any(o[0] == "sensing" for o in _ready_all(world, 0.0))  # tick 0 began: every agent was ready
    world.poll(10.0)  # nobody answers tick 0: all three lost at t=10 (one timeout each)
    assert world.lost == [True] * 3 and world.world.tick == 1
    world.poll(20.0)  # ticks go on while a rejoin is possible...
    assert world.world.tick == 2 and not world.results
    out = world.poll(35.0)  # ...but not past no_agent_timeout without a live agent
    first = world.results[0]
    assert (first["end"], first["success"], first["steps"]) == (END_NO_AGENT, False, 2)
    assert first["action_timeouts"] == [1, 1, 1]  # one timeout per agent, not one per tick
    assert any(o[0] == "log" and "no live agent" in o[1] for o in out)
    # The next episode has nobody to wait for: it ends at its first poll, no tick played.
    world.poll(35.1)
    assert world.done and world.results[1]["end"] == END_NO_AGENT and world.results[1]["steps"] == 0


def test_an_agent_that_speaks_again_keeps_the_episode_going():
    config = WorldConfig(random_seed=0, max_steps=4, action_timeout=10.0, no_agent_timeout=15.0)
    world = WorldCore(_instances(2), config)
    world.start(0.0)
    _ready_all(world, 0.0)
    world.poll(10.0)  # both lost
    world.on_action(values.ActionMessage(0, 1, 0, 0), 12.0)  # agent 0 answers tick 1: alive again
    assert world.world.tick == 2  # (agent 1 is lost: not waited for)
    world.on_action(values.ActionMessage(0, 2, 0, 0), 26.0)  # 16 s after all were lost, but one is live
    world.poll(26.5)
    assert not world.results and world.world.tick == 3
    world.on_action(values.ActionMessage(0, 3, 0, 0), 27.0)
    (res,) = world.results
    assert res["end"] == END_STEP_LIMIT and res["steps"] == 4 and res["rejoins"] == [1, 0]


def test_an_agent_refused_for_its_network_counts_as_no_live_agent():
    """The last live agent comes back with another network: refused, so nobody is left to wait for."""
    config = WorldConfig(random_seed=0, max_steps=200, action_timeout=10.0, no_agent_timeout=5.0)
    world = WorldCore(_instances(2), config)
    world.start(0.0)

    def ready(agent: int, dim: int) -> values.Ready:
        return values.Ready(agent, 0, True, key=world.key, fingerprint=dim, message_dim=dim, rounds=2)

    world.on_ready(ready(0, 256), 0.0)
    world.on_ready(ready(1, 256), 0.0)
    world.on_action(values.ActionMessage(0, 0, 1, 0), 1.0)  # agent 0 is silent from the start
    world.poll(10.0)  # agent 0 lost; agent 1 acted and is live
    assert world.lost == [True, False] and world.world.tick == 1
    world.on_ready(ready(1, 128), 11.0)  # agent 1 restarted on a network of another size
    assert world.refused == {1: (128, 128, 2)} and not world.results
    world.poll(16.5)
    (res,) = world.results
    assert (res["end"], res["success"], res["refused"]) == (END_NO_AGENT, False, [1])


def test_no_agent_ready_at_the_join_timeout_counts_as_no_live_agent():
    config = WorldConfig(random_seed=0, join_timeout=5.0, action_timeout=1.0, no_agent_timeout=2.5)
    world = WorldCore(_instances(2), config)
    world.start(0.0)
    assert any(o[0] == "sensing" for o in world.poll(5.0))  # ticks without them: one may still come
    world.poll(6.0)
    world.poll(7.0)
    out = world.poll(7.5)
    (res,) = world.results
    assert (res["end"], res["steps"], res["absent_at_start"]) == (END_NO_AGENT, 2, [0, 1])
    assert not any(o[0] == "sensing" for o in out)


def test_an_instance_solved_at_start_counts_zero_steps_as_the_centralized_runner():
    solved = make_instance(np.zeros((6, 6)), [[0, 0], [5, 5]], [[0, 0], [5, 5]], "solved")
    other = random_instance(np.random.default_rng(0), 6, 2, 0.0, "other")
    world = WorldCore([solved, other], WorldConfig(random_seed=0, max_steps=10))
    out = world.start(0.0)
    assert [o[1].episode for o in out if o[0] == "episode"] == [0, 1]  # announced, ended, the next one announced
    assert (world.results[0]["end"], world.results[0]["steps"], world.results[0]["success"]) == (END_SOLVED, 0, True)
    assert world.results[0]["positions"] == [solved.starts.tolist()] and world.results[0]["actions"] == []
    assert run_episode(DHCPolicy.untrained(0), solved, 10).steps == 0


def test_each_run_has_its_own_id_in_the_announcement_and_the_key():
    inst = _instances(2)
    a, b = WorldCore(inst, WorldConfig(random_seed=0)), WorldCore(inst, WorldConfig(random_seed=0))
    (info_a,) = [o[1] for o in a.start(0.0) if o[0] == "episode"]
    (info_b,) = [o[1] for o in b.start(0.0) if o[0] == "episode"]
    assert info_a.run == a.run_id != b.run_id == info_b.run and 0 < a.run_id < 2**31
    assert a.key != b.key  # the same instance, the same episode number: readiness for one never counts for the other
    assert codecs.decode_episode(codecs.encode_episode(info_a)).run == a.run_id
    ready_for_a = values.Ready(0, 0, True, key=a.key)
    b.on_ready(ready_for_a, 0.1)
    b.on_ready(values.Ready(1, 0, True, key=a.key), 0.1)
    assert b.state == values.STATE_JOINING


def test_results_file_holds_each_episode_as_it_ends_and_reads_back(tmp_path):
    path = str(tmp_path / "r.jsonl")
    config = WorldConfig(random_seed=0, max_steps=3)
    world = WorldCore(_instances(2, count=2), config)
    writer = ResultsWriter(path, config, world.run_id)
    assert read_results(path)["episodes"] == []  # valid from the first moment
    world.start(0.0)
    _ready_all(world, 0.0)
    for t in range(3):
        for i in range(2):
            world.on_action(values.ActionMessage(0, t, i, 0), 1.0 + t)
    writer.append(world.results[0])
    data = read_results(path)
    assert data["run"] == world.run_id and data["config"]["max_steps"] == 3
    assert data["episodes"] == world.results[:1] and data["totals"]["episodes"] == 1
    with open(path, "a") as f:
        f.write('{"episode": 1, "cut')  # an unfinished last line is not an episode
    assert len(read_results(path)["episodes"]) == 1
    with open(path, "a") as f:
        f.write("\n")
    with pytest.raises(ValueError, match=r"r\.jsonl: line 3 is not JSON"):
        read_results(path)
    (tmp_path / "old.json").write_text('{"episodes": []}\n')
    with pytest.raises(ValueError, match=r"old\.json: line 1 is not a results header"):
        read_results(str(tmp_path / "old.json"))


# ----------------------------------------------------------------------------- real processes


def _wait_for(predicate, what: str, timeout: float = 150.0, interval: float = 0.2):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def _tick_at_least(log: str, tick: int):
    def seen() -> bool:
        if not os.path.exists(log):
            return False
        with open(log) as f:
            ticks = [int(m.group(1)) for m in re.finditer(r"^episode \d+ tick (\d+)/", f.read(), re.M)]
        return bool(ticks) and max(ticks) >= tick

    return seen


def _episodes(path: str) -> int:
    try:
        return len(read_results(path)["episodes"])
    except (OSError, ValueError):
        return 0


def _agent_processes(launcher: int) -> list[psutil.Process]:
    return [p for p in psutil.Process(launcher).children(recursive=True) if "dhc_ros.agent.node" in p.cmdline()]


def test_world_ends_episodes_without_agents_and_launch_stops_when_every_agent_exits(tmp_path):
    # The world alone: its agents killed mid-episode, it ends the episode after no_agent_timeout, not
    # after 200 ticks of a full action timeout each, and the next episode at once.
    world = WorldConfig(
        random_seed=2, agents=3, size=10, count=2, max_steps=200, tick_rate=4.0, action_timeout=2.0,
        no_agent_timeout=3.0, result_path=str(tmp_path / "alone.jsonl"), progress=True,
    )  # fmt: skip
    launch = Launch(world, UNTRAINED, single_process=True, log_dir=str(tmp_path / "alone"), echo=False)
    try:
        launch.start()
        _wait_for(_tick_at_least(str(tmp_path / "alone" / "world.log"), 3), "tick 3")
        os.killpg(launch.agents["agents"].pid, signal.SIGKILL)
        assert launch.world.wait(timeout=120) == 0
    finally:
        launch.stop()
    first, second = read_results(world.result_path)["episodes"]
    assert first["end"] == END_NO_AGENT and not first["success"] and 3 <= first["steps"] < 200
    assert first["action_timeouts"] == [1, 1, 1]
    assert (second["end"], second["steps"]) == (END_NO_AGENT, 0)

    # dhc-launch: once every agent process is gone it stops, says so, exits 1; the file keeps what ended.
    result = tmp_path / "launch.jsonl"
    cmd = [*LAUNCH, "--random-seed", "3", "--agents", "3", "--size", "10", "--count", "5", "--max-steps", "6"]
    cmd += ["--tick-rate", "4", "--result-path", str(result), "--log-dir", str(tmp_path / "launch")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for(lambda: _episodes(str(result)) >= 1, "a finished episode")
        for p in _agent_processes(proc.pid):
            p.kill()
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out
    assert "every agent has exited; stopping the world" in out
    assert 1 <= _episodes(str(result)) < 5


@pytest.mark.parametrize(
    ("how", "code"),
    [("SIGINT", 130), ("SIGTERM", 143), ("world SIGKILL", 137), ("--timeout", 124)],
)
def test_results_survive_every_end_of_the_launch(tmp_path, how, code):
    result = str(tmp_path / "r.jsonl")
    # 200 episodes of about 1.5 s each: every end below comes well before the last one.
    cmd = [*LAUNCH, "--random-seed", "1", "--agents", "3", "--size", "10", "--count", "200", "--max-steps", "6"]
    cmd += ["--tick-rate", "4", "--result-path", result, "--log-dir", str(tmp_path / "logs")]
    if how == "--timeout":
        cmd += ["--timeout", "30"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for(lambda: _episodes(result) >= 1, "a finished episode")
        if how in ("SIGINT", "SIGTERM"):
            proc.send_signal(getattr(signal, how))
            if how == "SIGINT":  # a second Ctrl-C while stopping: straight to the hard stop, no traceback
                time.sleep(0.1)
                proc.send_signal(signal.SIGINT)
        elif how == "world SIGKILL":
            (world,) = [p for p in psutil.Process(proc.pid).children() if "sim_world.node.world_node" in p.cmdline()]
            world.kill()
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, out
    assert "Traceback" not in out
    if how == "world SIGKILL":
        assert "the world was killed by SIGKILL" in out
    if how == "SIGINT":
        assert "dhc-launch: SIGINT, stopping every process" in out and "stopping at once" in out
    episodes = read_results(result)["episodes"]
    assert 1 <= len(episodes) < 200, "the run must have been cut short after an episode ended"
    launched = [int(m) for m in re.findall(r"^dhc-launch: (\d+) episode\(s\) ran", out, re.M)]
    assert launched and len(episodes) >= launched[0]  # nothing the launcher saw finish is missing
    for ep in episodes:
        assert len(ep["positions"]) == ep["steps"] + 1 and len(ep["actions"]) == ep["steps"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_world_and_agent_exit_with_128_plus_the_signal(tmp_path, sig):
    world = subprocess.Popen(
        [PY, "-m", "sim_world.node.world_node", "--ros-args", "-p", "random_seed:=1", "-p", "agents:=2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    agent = subprocess.Popen(
        [PY, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=0", "-p", f"checkpoint:={UNTRAINED}:0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        for proc, line in ((world, "waiting for agents"), (agent, "agent 0 up")):
            assert proc.stdout is not None
            _wait_for(lambda proc=proc, line=line: line in proc.stdout.readline(), line, interval=0)
        time.sleep(2.0)  # spinning, past the claim window
        for proc in (world, agent):
            proc.send_signal(sig)
        outs = [proc.communicate(timeout=60)[0] for proc in (world, agent)]
    finally:
        for proc in (world, agent):
            if proc.poll() is None:
                proc.kill()
    assert (world.returncode, agent.returncode) == (128 + sig, 128 + sig), outs
    assert not any("Traceback" in out for out in outs)


def test_a_second_world_and_a_second_agent_of_one_id_are_refused(tmp_path):
    # Short episodes, 200 of them (about 1.5 s each): the run lasts as long as the newcomers need
    # to start and refuse on a busy host, and is then stopped; the episodes it finished are checked.
    world = WorldConfig(
        random_seed=4, agents=3, size=10, count=200, max_steps=6, tick_rate=4.0, result_path=str(tmp_path / "r.jsonl")
    )
    launch = Launch(world, UNTRAINED, single_process=False, log_dir=str(tmp_path), echo=False)
    newcomers = {}
    try:
        launch.start()
        log = str(tmp_path / "world.log")
        _wait_for(_tick_at_least(log, 2), "tick 2")
        with open(log) as f:
            (run_id,) = {int(m) for m in re.findall(r", run (\d+); waiting for agents", f.read())}
        # A second world in the same domain and namespace (as from another shell), and a second process
        # claiming agent 1: both refuse to start.
        commands = {
            "world": ["sim_world.node.world_node", "random_seed:=9", "agents:=3", f"result_path:={world.result_path}"],
            "agent": ["dhc_ros.agent.node", "agent_id:=1", f"checkpoint:={UNTRAINED}:0"],
        }
        for name, (module, *ros_params) in commands.items():
            cmd = [PY, "-m", module, "--ros-args", *(arg for p in ros_params for arg in ("-p", p))]
            newcomers[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        outs = {name: p.communicate(timeout=150) for name, p in newcomers.items()}
        assert launch.world.poll() is None, "the first world was still running"
        then = _episodes(world.result_path)
        _wait_for(lambda: _episodes(world.result_path) > then, "an episode after the refusals")
    finally:
        launch.stop()
        for p in newcomers.values():
            if p.poll() is None:
                p.kill()
    assert newcomers["world"].returncode == 2, outs["world"]
    assert re.search(rf"another world \(run {run_id}, episode \d+, 3 agents\) already runs under /", outs["world"][1])
    assert newcomers["agent"].returncode == 2, outs["agent"]
    holder = launch.agents["agent_1"].pid
    assert f"another process (pid {holder}) already runs agent 1" in outs["agent"][1]
    episodes = read_results(world.result_path)["episodes"]  # the refused world left the file it was given alone
    assert episodes
    for ep in episodes:  # and the run beside it went on undisturbed
        assert ep["run"] == run_id and ep["end"] in (END_SOLVED, END_STEP_LIMIT)
        assert sum(ep["duplicate_actions"]) == sum(ep["action_timeouts"]) == sum(ep["late_actions"]) == 0
        assert ep["absent_at_start"] == [] and sum(ep["rejoins"]) == 0


def test_an_instance_solved_at_start_counts_zero_steps_under_ros_and_dhc_eval(tmp_path):
    from dhc_ros.runtime import ros as ros_runtime

    solved = make_instance(np.zeros((8, 8)), [[0, 0], [7, 7], [3, 4]], [[0, 0], [7, 7], [3, 4]], "solved")
    other = random_instance(np.random.default_rng(5), 8, 3, 0.1, "other")
    path = str(tmp_path / "set.npz")
    save_npz(path, [solved, other])
    instances = load_instances(WorldConfig(instances=path, count=-1))
    ros = ros_runtime.evaluate(f"{UNTRAINED}:0", instances, 20, single_process=True, action_timeout=20.0)
    central = [run_episode(DHCPolicy.untrained(0), inst, 20) for inst in instances]  # what dhc-eval runs
    assert [r.steps for r in ros] == [r.steps for r in central] and ros[0].steps == 0 and ros[0].success
    assert ros[1].steps > 0, "precondition: the other instance needs ticks"


def test_a_results_path_that_cannot_be_written_is_refused_before_the_run(tmp_path):
    missing = tmp_path / "nope" / "r.jsonl"
    out = subprocess.run(
        [PY, "-m", "sim_world.node.world_node", "--ros-args", "-p", "random_seed:=1", "-p", f"result_path:={missing}"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"dhc-world: result_path {missing}: no folder {missing.parent}" in out.stderr
