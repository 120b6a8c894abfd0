"""The decentralised expert: each agent plans among the agents in its view."""

import numpy as np
import pytest
import torch
from test_imitation import TINY

from dhc_ros.training.config import ConfigError
from dhc_ros.training.demos import NO_LABEL, InstanceSampler, dagger_demo, local_expert_demo
from dhc_ros.training.imitation import ImitationConfig, Trainer, make_demo, parse_args
from dhc_ros.training.local_expert import LocalExpert
from dhc_ros.training.planner import PlannerConfig
from sim_world.collisions import tick
from sim_world.grid import ACTION_DELTAS
from sim_world.instances import make_instance
from sim_world.sensing import bfs_distances

torch.set_num_threads(1)


def local_actions(grid, positions, goals, dist, rng):
    """A fresh expert's actions: every view planned from here."""
    return LocalExpert(grid, goals, dist, rng).actions(positions)


def open_room(starts, goals, size=12):
    return make_instance(np.zeros((size, size), dtype=np.uint8), starts, goals, "room")


def test_an_agent_ignores_the_agents_out_of_its_view():
    # agent 0 walks right along row 0; agent 1 is 6 rows down (out of view), agent 2 is beside it
    inst = open_room([[0, 0], [6, 0], [11, 11]], [[0, 8], [6, 8], [11, 11]])
    dist = bfs_distances(inst.grid, inst.goals)
    rng = np.random.default_rng(0)
    act = local_actions(inst.grid, inst.starts, inst.goals, dist, rng)
    alone = local_actions(inst.grid, inst.starts[:1], inst.goals[:1], dist[:1], rng)
    assert act[0] == alone[0]
    for i in (0, 1):  # each is alone in its view: a step along a shortest path
        step = inst.starts[i] + ACTION_DELTAS[act[i]]
        assert dist[i][tuple(step)] == dist[i][tuple(inst.starts[i])] - 1
    assert act[2] == 0, "on its goal with nobody in view: stays"


@pytest.mark.parametrize("keep_plans", [True, False])
def test_agents_that_see_each_other_share_one_plan_and_pass_only_if_it_is_kept(keep_plans):
    # a corridor with a lane beside it: the two agents must agree on who takes the lane
    grid = np.ones((3, 7), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 2:5] = 0
    inst = make_instance(grid, [[1, 1], [1, 5]], [[1, 6], [1, 0]], "lane")
    dist = bfs_distances(inst.grid, inst.goals)
    rng = np.random.default_rng(0)
    expert = LocalExpert(inst.grid, inst.goals, dist, rng)
    positions = inst.starts.copy()
    for _ in range(20):
        if (positions == inst.goals).all():
            break
        act = expert.actions(positions) if keep_plans else local_actions(inst.grid, positions, inst.goals, dist, rng)
        assert (act != NO_LABEL).all()
        result = tick(inst.grid, positions, act, inst.goals)
        assert not result.collided.any(), "one plan for both: no collision"
        positions = result.positions
    # planned afresh each tick, the longest-distance-first order flips as they move: they swing
    assert (positions == inst.goals).all() == keep_plans


@pytest.mark.parametrize("first", [0, 1])
def test_a_head_on_precedence_orders_the_pairs_new_plan(first):
    # the first of the pair keeps to the corridor, the second takes the lane beside it
    grid = np.ones((3, 7), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 2:5] = 0
    inst = make_instance(grid, [[1, 1], [1, 5]], [[1, 6], [1, 0]], "lane")
    expert = LocalExpert(inst.grid, inst.goals, bfs_distances(inst.grid, inst.goals), np.random.default_rng(0))
    positions, rows = inst.starts.copy(), []
    for t in range(12):
        act = expert.actions(positions, [(first, 1 - first)] if t == 0 else [])
        positions = tick(inst.grid, positions, act, inst.goals).positions
        rows.append(positions[:, 0].copy())
    assert (positions == inst.goals).all()
    rows = np.array(rows)
    assert (rows[:, first] == 1).all() and (rows[:, 1 - first] == 2).any()


def test_the_local_experts_demo_replays_to_the_goals():
    rng = np.random.default_rng(3)
    inst = InstanceSampler(sizes=(15,), size_weights=(1,)).sample(rng, 8)
    demo, solved = local_expert_demo(inst, rng, max_steps=80)
    assert solved and demo.source == "local"
    positions = inst.starts.copy()
    for t in range(demo.length):
        assert (demo.labels[t] != NO_LABEL).all()
        positions = tick(inst.grid, positions, demo.labels[t], inst.goals).positions
    assert (positions == inst.goals).all()
    assert np.isfinite(demo.returns).all()
    assert demo.returns[0].max() > 0, "the finish reward of a solved episode is in the returns"


def test_a_stalled_local_expert_episode_ends_and_has_no_returns():
    # two agents in a dead-end corridor, each goal behind the other: no plan, nobody moves
    grid = np.ones((3, 5), dtype=np.uint8)
    grid[1, :] = 0
    inst = make_instance(grid, [[1, 1], [1, 3]], [[1, 4], [1, 0]], "deadlock")
    demo, solved = local_expert_demo(inst, np.random.default_rng(0), max_steps=50, stall_ticks=5)
    assert not solved and demo.length == 5
    assert np.isnan(demo.returns).all()


def test_local_dagger_labels_come_from_the_local_expert(tmp_path):
    torch.manual_seed(0)
    net = Trainer(ImitationConfig(run_dir=str(tmp_path), **TINY)).net
    rng = np.random.default_rng(5)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 6)
    demo, _solved, steps = dagger_demo(net, inst, np.random.default_rng(1), max_steps=20, local_radius=4)
    assert demo.length == steps
    expected = local_actions(inst.grid, inst.starts, inst.goals, bfs_distances(inst.grid, inst.goals), rng)
    np.testing.assert_array_equal(demo.labels[0], expected)


def test_the_local_expert_lets_the_agent_higher_up_cross_first_with_cell_priority():
    # agent 0 crosses left to right, agent 1 top to bottom; both reach cell (5, 5) at tick 1
    inst = open_room([[5, 4], [4, 5]], [[5, 8], [8, 5]])
    dist = bfs_distances(inst.grid, inst.goals)
    for priority, first in (("distance", 0), ("cell", 1)):
        expert = LocalExpert(
            inst.grid, inst.goals, dist, np.random.default_rng(0), planner=PlannerConfig(priority=priority)
        )
        act = expert.actions(inst.starts)
        assert act[first] == (4, 2)[first], priority  # the first one moves on towards its goal
        assert act[1 - first] != (4, 2)[1 - first], priority


def test_the_imitation_config_names_an_unknown_priority():
    with pytest.raises(ConfigError, match="planner_priority must be one of distance, cell"):
        ImitationConfig(planner_priority="random")
    assert ImitationConfig(planner_priority="cell").planner_config().priority == "cell"


def test_make_demo_uses_the_local_expert_for_both_kinds(tmp_path):
    config = ImitationConfig(run_dir=str(tmp_path), **{**TINY, "local_radius": 4})
    net = Trainer(config).net
    rng = np.random.default_rng(2)
    sources = set()
    for share in (0.0, 1.0):
        demo, _, _ = make_demo(net, config, rng, 4, share)
        sources.add(demo.source)
    assert sources == {"local", "dagger"}


@pytest.mark.parametrize(
    "flag", ["--dagger-resolve-blocks 1", "--dagger-repair-plans 1", "--rescue-share 0.5 --dagger-epsilon 0"]
)
def test_the_centralized_plans_options_are_refused_with_the_local_expert(flag, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--local-radius", "4", *flag.split()])
    err = capsys.readouterr().err
    assert "local_radius 4" in err and flag.split()[0][2:].replace("-", "_") in err
    with pytest.raises(ConfigError, match="local_radius must be 0 or more"):
        ImitationConfig(local_radius=-1)
