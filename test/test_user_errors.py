"""Every user mistake the install issue lists: one line naming the file, flag or value, exit 2, no traceback.

Each runs as a real process, as a user would meet it. Beside them: an agent whose id the
world lacks exits naming the world's agent count; MovingAI instances take their agent count
from the scenario (dhc-launch, dhc-eval); dhc-echo decodes the viz topics and marks off-map
cells; dhc-launch removes its temporary log folder after a good run.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

MODULES = {
    "dhc-eval": "dhc_ros.tools.eval",
    "dhc-launch": "dhc_ros.tools.launch",
    "dhc-render": "dhc_ros.tools.render",
    "dhc-failures": "dhc_ros.tools.failures",
    "dhc-make-instances": "dhc_ros.tools.make_instances",
    "dhc-world": "sim_world.node.world_node",
    "dhc-agent": "dhc_ros.agent.node",
}


def run_tool(tool: str, *args, cwd=None, timeout: float = 120) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", MODULES[tool], *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A good set, a truncated one, a file that is no zip, a text 'checkpoint', a typo'd parameter file."""
    from sim_world.instances import random_instance, save_npz

    tmp = tmp_path_factory.mktemp("mistakes")
    good = tmp / "good.npz"
    save_npz(good, [random_instance(np.random.default_rng(0), 10, 3, 0.2)])
    (tmp / "truncated.npz").write_bytes(good.read_bytes()[:200])
    (tmp / "text.npz").write_text("maps, starts, goals\n")
    (tmp / "notes.txt").write_text("not a checkpoint\n")
    (tmp / "typo.yaml").write_text("dhc_world:\n  ros__parameters:\n    max_stepz: 20\n")
    (tmp / "short.key").write_text("abcd\n")
    return tmp


MISTAKES = [
    # (tool, arguments with {d} for the files' folder, what the one line must say)
    ("dhc-eval", "--instances {d}/truncated.npz", r"truncated\.npz: not a readable \.npz file: damaged or truncated"),
    ("dhc-eval", "--instances {d}/text.npz", r"text\.npz: not a readable \.npz file: it is no zip archive"),
    ("dhc-launch", "--instances {d}/truncated.npz", r"truncated\.npz: not a readable \.npz file"),
    ("dhc-render", "{d}/good.npz --instances {d}/truncated.npz", r"truncated\.npz: not a readable \.npz file"),
    ("dhc-failures", "--instances {d}/truncated.npz --trace {d}/good.npz", r"truncated\.npz: not a readable"),
    ("dhc-world", "--ros-args -p instances:={d}/truncated.npz", r"truncated\.npz: not a readable \.npz file"),
    ("dhc-eval", "--instances {d}/good.npz --limit 0", r"--limit must be >= 1, got 0"),
    ("dhc-eval", "--instances {d}/good.npz --workers 0", r"--workers must be >= 1, got 0"),
    # The wording comes from dhc_ros.policy.checkpoint.read_checkpoint_file; only the file and the exit are checked.
    ("dhc-eval", "--instances {d}/good.npz --checkpoint {d}/notes.txt", r"dhc-eval: .*notes\.txt: "),
    ("dhc-world", "--ros-args -p random_seed:=1 -p density:=1", r"density must be in \[0, 1\), got 1\.0"),
    ("dhc-world", "--ros-args -p random_seed:=1 -p max_steps:=abc", r"parameter 'max_steps' must be an integer"),
    ("dhc-world", "--ros-args --params-file {d}/absent.yaml", r"--params-file .*absent\.yaml: no such file"),
    ("dhc-world", "--ros-args --params-file {d}/typo.yaml", r"unknown parameter 'max_stepz'; did you mean 'max_steps'"),
    ("dhc-world", "--ros-args -p random_seed:=1 -p max_stepz:=3", r"unknown parameter 'max_stepz'; did you mean"),
    ("dhc-agent", "--ids 3-1", r"--ids 3-1: the range 3-1 runs backwards; write 1-3"),
    ("dhc-agent", "--ros-args -p agent_id:=0 -p msg_timeot:=1", r"did you mean 'msg_timeout'"),
    ("dhc-make-instances", "--agents 4 --seed 1 --out-dir {d}/notes.txt", r"--out-dir .*notes\.txt: exists and is not"),
    # The shared key: a missing file, or one too short to be a key.
    ("dhc-launch", "--random-seed 1 --key-file {d}/absent.key", r"key file .*absent\.key: No such file"),
    ("dhc-world", "--ros-args -p random_seed:=1 -p key_file:={d}/short.key", r"short\.key: 4 bytes, need at least 16"),
    ("dhc-agent", "--ros-args -p agent_id:=0 -p key_file:={d}/short.key", r"short\.key: 4 bytes, need at least 16"),
    ("dhc-eval", "--instances {d}/good.npz --key-file {d}/short.key", r"--key-file signs ROS messages; it goes with"),
    ("dhc-eval", "--runtime ros --instances {d}/good.npz --key-file {d}/short.key", r"--key-file: key file .*short"),
]


@pytest.mark.parametrize(("tool", "args", "message"), MISTAKES, ids=[f"{t} {a}" for t, a, _ in MISTAKES])
def test_a_mistake_is_one_line_and_exit_2(files, tool, args, message):
    proc = run_tool(tool, *args.format(d=files).split(), cwd=files)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "RTPS_TRANSPORT_SHM" not in ln]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert lines and re.search(message, lines[-1]), proc.stderr
    said = [ln for ln in lines if ln.startswith(f"{tool}:")]
    assert len(said) == 1 or tool == "dhc-make-instances", proc.stderr  # argparse adds its usage above


def test_an_agent_the_world_lacks_exits_naming_the_worlds_agent_count(tmp_path):
    ros_args = ["-p", "random_seed:=1", "-p", "agents:=2", "-p", "size:=10", "-p", "join_timeout:=60"]
    world = subprocess.Popen(
        [sys.executable, "-m", MODULES["dhc-world"], "--ros-args", *ros_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(0.5)
        proc = run_tool("dhc-agent", "--ros-args", "-p", "agent_id:=5", timeout=90)  # the shipped model
    finally:
        world.terminate()
        world.wait(timeout=20)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "dhc-agent: agent 5: the world has 2 agents (ids 0-1)" in proc.stderr


@pytest.fixture
def movingai(tmp_path):
    rows = ["........", "..@@....", "........", "....@...", "........", "........"]
    (tmp_path / "m.map").write_text("type octile\nheight 6\nwidth 8\nmap\n" + "\n".join(rows) + "\n")
    scen = ["version 1", "0\tm.map\t8\t6\t0\t0\t7\t5\t12", "0\tm.map\t8\t6\t7\t0\t0\t5\t12"]
    (tmp_path / "m.scen").write_text("\n".join(scen) + "\n")
    return tmp_path / "m.map", tmp_path / "m.scen"


def test_dhc_launch_takes_the_agent_count_from_the_scenario_and_cleans_its_logs(movingai, tmp_path):
    map_path, scen_path = movingai
    args = ["--map", map_path, "--scen", scen_path, "--max-steps", "10", "--single-process"]  # the shipped model
    proc = run_tool("dhc-launch", *args, "--timeout", "120", cwd=tmp_path, timeout=150)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "world + 2 agents" in proc.stdout and "1 episode(s) ran" in proc.stdout
    logs = re.search(r"logs in (\S+)", proc.stdout).group(1)
    assert not (tmp_path / logs).exists() and "/tmp/dhc_launch_" in logs, "a good run leaves no log folder"


def test_dhc_eval_reads_movingai(movingai, tmp_path):
    map_path, scen_path = movingai
    out = tmp_path / "r.json"
    proc = run_tool("dhc-eval", "--map", map_path, "--scen", scen_path, "--untrained", "0", "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    assert "| m.map | 2 | 1 |" in proc.stdout, proc.stdout
    proc = run_tool("dhc-eval", "--map", map_path, "--scen", scen_path, "--agents", "1", "--untrained", "0")
    assert proc.returncode == 0 and "| m.map | 1 | 1 |" in proc.stdout, proc.stderr
    assert not out.exists()


def test_dhc_echo_decodes_the_viz_topics_and_marks_off_map_cells():
    from geometry_msgs.msg import PoseArray
    from visualization_msgs.msg import MarkerArray

    from dhc_msgs_py import values
    from dhc_ros.tools.echo import format_sensing, handler_for
    from sim_world.node.visualization import marker_array, pose_array

    kind, _, show = handler_for("/dhc/viz/agents")
    assert kind is PoseArray
    assert show(pose_array(np.array([[1, 2], [3, 4]]))) == "agents (id@(row,col)): 0@(1,2), 1@(3,4)"
    kind, _, show = handler_for("/dhc/viz/markers")
    text = show(marker_array(np.array([[0, 0], [0, 1]]), np.array([[5, 5], [6, 6]]), np.array([[0, 1]])))
    assert kind is MarkerArray and "message links (row,col)-(row,col): (0,0)-(0,1)" in text, text
    assert handler_for("/sim2/dhc/viz/goals", "/sim2")[0] is PoseArray
    window = np.zeros((2, 9, 9), dtype=np.int32)
    s = values.Sensing(0, 0, 0, np.array([0, 0]), window, [])
    rows = format_sensing(s, map_shape=(3, 3)).splitlines()[1:10]
    assert rows[0].strip() == "~" * 9, "above row 0 is off the map"
    assert rows[4].strip() == "~~~~@.." + "~~", "the agent's own row: off-map left, free right up to col 2"
