"""dhc-failures: each failure class from a scripted run through the real collision rules, and the
tool end to end on a real `dhc-eval --trace` file."""

import json
import subprocess
import sys

import numpy as np
import pytest
from core_helpers import parse_actions, parse_world

from dhc_ros.tools.failures import CLASSES, classify_agents, joint_cycle, main
from sim_world.collisions import resolve
from sim_world.instances import make_instance, save_npz


def roll(rows: list[str], script: list[str], ticks: int = 20):
    """Positions (T+1, n, 2) and actions (T, n) of `script` repeated: one letter per agent per tick."""
    grid, pos = parse_world(rows)
    positions, actions = [pos], []
    for t in range(ticks):
        act = parse_actions(script[t % len(script)])
        pos, _ = resolve(grid, pos, act)
        positions.append(pos)
        actions.append(act)
    return grid, np.stack(positions), np.stack(actions)


def classes_of(rows, goals, script, ticks=20, **kwargs):
    grid, positions, actions = roll(rows, script, ticks)
    records = classify_agents(grid, np.array(goals), positions, actions, **kwargs)
    return {r["agent"]: r for r in records}


def test_head_on_in_a_corridor():
    got = classes_of([".01.."], [(0, 4), (0, 0)], ["RL"])
    assert {i: r["class"] for i, r in got.items()} == {0: "head-on", 1: "head-on"}
    assert got[0]["other"] == 1 and got[1]["other"] == 0
    assert got[0]["free_beside"] == 1 and got[1]["free_beside"] == 1  # each can only back up


def test_head_on_in_the_open_has_room_beside():
    got = classes_of(["....", ".01.", "...."], [(1, 3), (1, 0)], ["RL"])
    assert got[0]["class"] == "head-on" and got[0]["free_beside"] == 3


def test_pushing_into_a_parked_agent_and_into_a_queue():
    # Agent 1 sits on its goal: 0 pushes into a parked agent; agent 2 stays off its goal, 3 pushes into it.
    got = classes_of(["01..", "#...", "23.."], [(0, 3), (0, 1), (2, 3), (1, 3)], ["RSSL"])
    assert 1 not in got  # on its goal: never a failure
    assert got[0]["class"] == "parked" and got[0]["other"] == 1
    assert got[2]["class"] == "stays"
    assert got[3]["class"] == "queue" and got[3]["other"] == 2


def test_obstacle_edge_and_contested_cell():
    got = classes_of(["0#.", "...", "2.1"], [(0, 2), (0, 0), (1, 1)], ["RLR"], ticks=1, window=1)
    assert got[0]["class"] == "obstacle"  # into '#'
    # 1 and 2 both want (2, 1); the lower index takes it (the spec's vertex rule), 2 lost it.
    assert got[1]["class"] == "wandering" and got[2]["class"] == "contested"
    edge = classes_of(["0.."], [(0, 2)], ["U"])
    assert edge[0]["class"] == "obstacle"  # off the map counts as an obstacle, as in the world


def test_swinging_and_wandering_are_told_apart():
    swing = classes_of(["0..."], [(0, 3)], ["R", "L"])
    assert swing[0]["class"] == "swinging"
    loop = classes_of(["0.", "..", ".."], [(2, 0)], ["R", "D", "L", "U"])
    assert loop[0]["class"] == "wandering"  # four cells: not a swing


def test_window_decides_what_counts_as_stuck():
    # Moves right once, then pushes into the wall for 5 ticks.
    grid, positions, actions = roll(["0.#."], ["R", "R", "R", "R", "R", "R"], ticks=6)
    goals = np.array([(0, 3)])
    assert classify_agents(grid, goals, positions, actions, window=5)[0]["class"] == "obstacle"
    assert classify_agents(grid, goals, positions, actions, window=6)[0]["class"] == "wandering"  # no way back


def test_solved_run_has_no_records_and_shapes_are_checked():
    grid, positions, actions = roll(["0."], ["R", "S"], ticks=2)
    assert classify_agents(grid, np.array([(0, 1)]), positions, actions) == []
    with pytest.raises(ValueError, match="actions must have shape"):
        classify_agents(grid, np.array([(0, 1)]), positions, actions[:1])


def test_joint_cycle_period_and_start():
    _, frozen, _ = roll([".01.."], ["RL"])  # a head-on push: no agent ever moves
    assert joint_cycle(frozen) == {"period": 1, "since": 0}
    _, swing, _ = roll(["0..."], ["R", "L"])
    assert joint_cycle(swing) == {"period": 2, "since": 0}
    # Walks right, then swings between two cells: the cycle starts at its first tick in one of them.
    _, walk_then_swing, _ = roll(["0......"], ["R", "R", "R", "R", "L"] + ["R", "L"] * 20, ticks=30)
    assert joint_cycle(walk_then_swing) == {"period": 2, "since": 3}
    # Out and back, then 10 ticks of standing: the run ends in a pause that also repeats with
    # period 1, but the cycle is the 12 ticks of out, back and pause.
    _, paused, _ = roll(["0.."], ["R", "L"] + ["S"] * 10, ticks=48)
    assert joint_cycle(paused, window=10) == {"period": 12, "since": 0}
    _, walk, _ = roll(["0" + "." * 30], ["R"], ticks=20)
    assert joint_cycle(walk) is None


def test_cli_on_a_real_eval_trace(tmp_path):
    rng = np.random.default_rng(3)
    grid = np.zeros((8, 8), dtype=np.uint8)
    insts = []
    for _ in range(3):
        cells = rng.permutation(64)[:8]
        starts = np.stack(np.divmod(cells[:4], 8), axis=1)
        goals = np.stack(np.divmod(cells[4:], 8), axis=1)
        insts.append(make_instance(grid, starts, goals))
    sets = tmp_path / "set.npz"
    save_npz(sets, insts)
    trace = tmp_path / "trace.npz"
    # An untrained network with a 12-step limit fails these, so every failure path is real; its stuck
    # agents take escape moves, which the report counts.
    cmd = [sys.executable, "-m", "dhc_ros.tools.eval", "--untrained", "0", "--instances", str(sets)]
    cmd += ["--action-selection", "escape"]
    subprocess.run(
        [*cmd, "--max-steps", "12", "--workers", "1", "--trace", str(trace)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    out = tmp_path / "failures.json"
    assert main(["--instances", str(sets), "--trace", str(trace), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["runs"] == 3 and rep["failed"] >= 1
    assert set(rep["classes"]) == set(CLASSES)
    assert sum(rep["classes"].values()) == rep["off_goal"] == sum(len(f["agents"]) for f in rep["failures"])
    assert rep["in_cycle"] == sum(f["cycle"] is not None for f in rep["failures"])
    assert rep["frozen"] <= rep["in_cycle"] <= rep["failed"]
    assert rep["escapes"] > 0 and all(len(f["escapes"]) == 4 for f in rep["failures"])
    assert rep["escapes_failed"] == sum(sum(f["escapes"]) for f in rep["failures"]) <= rep["escapes"]
    with np.load(trace) as t:
        for f in rep["failures"]:
            final = t[f"positions_{f['index']}"][-1]
            for a in f["agents"]:
                assert final[a["agent"]].tolist() == a["cell"]
                assert a["cell"] != insts[f["index"]].goals[a["agent"]].tolist()


def test_cli_refuses_a_trace_of_another_set(tmp_path, capsys):
    grid = np.zeros((4, 4), dtype=np.uint8)
    sets = tmp_path / "one.npz"
    save_npz(sets, [make_instance(grid, np.array([(0, 0)]), np.array([(3, 3)]))])
    trace = tmp_path / "trace.npz"
    np.savez(trace, positions_5=np.zeros((2, 1, 2), np.int32), actions_5=np.zeros((1, 1), np.int8))
    assert main(["--instances", str(sets), "--trace", str(trace)]) == 2
    assert "has instance 5" in capsys.readouterr().err
    np.savez(trace, other=np.zeros(1))
    assert main(["--instances", str(sets), "--trace", str(trace)]) == 2
    assert "no positions_<i>" in capsys.readouterr().err
