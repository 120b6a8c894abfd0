"""Lifelong episodes in the centralized runner and `dhc-eval --lifelong`, with the shipped model:
the hidden state carries on across goal changes, replays reproduce runs, both action selections
work, and the table and JSON give throughput instead of the one-shot columns."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_eval_cli import dhc_eval

from dhc_ros.policy.action_selection import ESCAPE, GREEDY, TeamSelector
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import replay_episode, run_episode
from sim_world.instances import random_instance, save_npz
from sim_world.world import World


@pytest.fixture(scope="module")
def shipped():
    return load_policy(backend="numpy")


def test_the_hidden_state_is_kept_across_goal_changes(shipped):
    inst = random_instance(21, 12, 4, 0.2)
    run = run_episode(shipped, inst, 40, goal_seed=5)
    changed_at = [t for t in range(1, 40) if (run.goals[t] != run.goals[t - 1]).any()]
    assert len(changed_at) >= 2  # precondition: goals changed mid-episode

    def replay(reset_on_change: bool):
        """The runner's loop written out, optionally zeroing an agent's hidden state at its new goal."""
        world = World(inst, 40, goal_seed=5)
        hidden = shipped.initial_hidden(4)
        selector = TeamSelector(shipped.selection, 4)
        actions, qs = [], []
        while not world.finished:
            if reset_on_change:
                hidden[world.changed] = 0.0
            out = shipped.step(world.observe(), world.positions, hidden)
            hidden = out.hidden
            qs.append(out.q_values)
            act = selector.choose(out.q_values, world)
            world.step(act)
            actions.append(act)
        return np.stack(actions), qs

    kept, kept_q = replay(False)
    np.testing.assert_array_equal(kept, run.actions)
    _, reset_q = replay(True)
    # What is kept matters: a reset would change the Q-values of the agents with a new goal.
    t = changed_at[0]
    movers = np.flatnonzero((run.goals[t] != run.goals[t - 1]).any(axis=1))
    assert not np.allclose(reset_q[t][movers], kept_q[t][movers])


@pytest.mark.parametrize("mode", [GREEDY, ESCAPE])
def test_replay_reproduces_a_lifelong_run_with_either_selection(shipped, mode, monkeypatch):
    monkeypatch.setattr(shipped, "selection", shipped.selection.with_mode(mode))
    inst = random_instance(22, 14, 10, 0.2)
    run = run_episode(shipped, inst, 80, seed=3, goal_seed=9)
    assert run.steps == 80 and not run.success
    assert sum(run.arrivals) > 10 and max(run.arrivals) >= 2
    assert run.throughput == pytest.approx(sum(run.arrivals) / 80)
    again = replay_episode(inst, run.actions, 80, goal_seed=9)
    np.testing.assert_array_equal(again.positions, run.positions)
    np.testing.assert_array_equal(again.goals, run.goals)
    assert again.arrivals == run.arrivals
    if mode == ESCAPE:
        assert run.escapes is not None
    # Arrivals are exactly the ticks an agent ended on the goal it had as the tick began.
    reached = (run.positions[1:] == run.goals[:-1]).all(axis=2).sum(axis=0)
    assert reached.tolist() == run.arrivals


def test_dhc_eval_lifelong_table_json_trace_and_replay(tmp_path):
    sets = tmp_path / "set.npz"
    save_npz(sets, [random_instance(30 + k, 12, 6, 0.2) for k in range(2)])
    out, trace = tmp_path / "out.json", tmp_path / "trace.npz"
    common = ("--instances", sets, "--lifelong", "--goal-seed", 4, "--max-steps", 60, "--workers", 1)
    proc = dhc_eval(*common, "--backend", "numpy", "--json", out, "--trace", trace)
    head = proc.stdout.splitlines()[0]
    assert "throughput" in head and "per agent" in head and "goals per agent" in head
    assert "paper DHC" not in proc.stdout and "lower bound" not in proc.stdout
    data = json.loads(out.read_text())
    assert data["lifelong"] is True and data["goal_seed"] == 4
    assert "lower_bound" not in data and "paper_dhc_avg_steps" not in data and "success_rate" not in data
    per = [r["throughput"] for r in data["instances"]]
    assert data["avg_throughput"] == pytest.approx(np.mean(per))
    assert data["throughput_per_agent"] == pytest.approx(data["avg_throughput"] / 6)
    for r in data["instances"]:
        assert len(r["arrivals"]) == 6 and r["throughput"] == pytest.approx(sum(r["arrivals"]) / 60)
    assert data["goals_per_agent"] == pytest.approx(np.mean([r["arrivals"] for r in data["instances"]], axis=0))
    assert sum(sum(r["arrivals"]) for r in data["instances"]) > 0
    with np.load(trace) as t:
        assert t["goals_0"].shape == (61, 6, 2) and t["positions_1"].shape == (61, 6, 2)
    replayed = tmp_path / "replayed.json"
    dhc_eval(*common, "--actions", trace, "--json", replayed)
    assert json.loads(replayed.read_text())["instances"] == [{**r, "escapes": None} for r in data["instances"]]


def test_dhc_eval_lifelong_refusals(tmp_path):
    sets = tmp_path / "set.npz"
    save_npz(sets, [random_instance(1, 8, 2, 0.1)])
    for extra, says in (
        (("--goal-seed", -1), "--goal-seed must be in"),
        (("--plot", tmp_path / "p.png"), "--plot draws the one-shot figures"),
    ):
        proc = dhc_eval("--instances", sets, "--lifelong", *extra, check=False)
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr


def test_dhc_eval_places_pogema_maps_with_each_seed(tmp_path):
    maps = tmp_path / "maps.yaml"
    maps.write_text("one: |-\n  ......\n  .#..#.\n  ......\ntwo: |-\n  .....\n  ..#..\n  .....\n")
    out = tmp_path / "out.json"
    args = ("--pogema-maps", maps, "--agents", 3, "--lifelong", "--max-steps", 30, "--workers", 1)
    dhc_eval(*args, "--seeds", 2, "--goal-seed", 5, "--backend", "numpy", "--json", out)
    data = json.loads(out.read_text())
    assert data["set"] == "maps.yaml, 3 agents" and data["goal_seed"] == [5, 6, 5, 6]
    assert len(data["instances"]) == 4 and data["agents"] == 3
    only = tmp_path / "only.json"
    dhc_eval(*args, "--map-names", "two", "--backend", "numpy", "--json", only)
    assert json.loads(only.read_text())["map_size"] == [3, 5]
    for extra, says in (
        (("--map-names", "three"), "--map-names ['three'] not in"),
        (("--agents", 40), "map 'one': room for"),
    ):
        proc = dhc_eval(*args, *extra, check=False)
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr
    proc = dhc_eval("--pogema-maps", maps, "--lifelong", check=False)
    assert proc.returncode == 2 and "--pogema-maps needs --agents N" in proc.stderr
