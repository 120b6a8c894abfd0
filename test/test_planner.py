"""The demonstration planner: its plans run through the world's rules without a collision,
reach every goal, and match the BFS lower bound where nothing interferes."""

import numpy as np
import pytest

from dhc_ros.training.imitation.planner import (
    PlannerConfig,
    blocked_pairs,
    head_on_precedence,
    plan,
    plan_head_on_rule,
    plan_resolving,
    precedence_order,
)
from sim_world.collisions import tick
from sim_world.instances import make_instance, random_instance
from sim_world.sensing import bfs_distances


def execute(inst, actions):
    """Positions after each tick when `actions (T, n)` go through the world's collision rules."""
    pos = inst.starts.copy()
    trace = [pos]
    for t, act in enumerate(actions):
        result = tick(inst.grid, pos, act, inst.goals)
        assert not result.collided.any(), f"{inst.name}: collision at tick {t}: {np.flatnonzero(result.collided)}"
        pos = result.positions
        trace.append(pos)
    return np.stack(trace)


@pytest.mark.parametrize("seed", range(12))
def test_plans_are_collision_free_and_reach_goals(seed):
    rng = np.random.default_rng(seed)
    size = int(rng.choice([8, 10, 15, 20]))
    n = int(rng.integers(2, 13))
    inst = random_instance(rng, size, n, float(rng.uniform(0.0, 0.35)))
    sol = plan(inst.grid, inst.starts, inst.goals, rng=seed)
    assert sol is not None, inst.name
    trace = execute(inst, sol.actions)
    np.testing.assert_array_equal(trace, sol.positions)
    np.testing.assert_array_equal(trace[-1], inst.goals)
    assert sol.makespan >= inst.lower_bound()
    # no idle ticks at the end: someone still moves on the last tick
    assert (sol.actions[-1] != 0).any() or sol.makespan == 0


def test_single_agent_path_is_a_shortest_path():
    rng = np.random.default_rng(7)
    for _ in range(10):
        inst = random_instance(rng, 20, 1, 0.3)
        sol = plan(inst.grid, inst.starts, inst.goals)
        d = bfs_distances(inst.grid, inst.goals)[0, inst.starts[0, 0], inst.starts[0, 1]]
        assert sol.makespan == d == sol.sum_of_costs


def test_a_map_changed_in_place_gets_its_own_adjacency():
    # the adjacency is kept per map's cells, not per array: a wall added to the same array must count
    grid = np.zeros((3, 5), dtype=np.uint8)
    starts, goals = np.array([[1, 0]]), np.array([[1, 4]])
    assert plan(grid, starts, goals).makespan == 4
    grid[1, 2] = 1
    sol = plan(grid, starts, goals)
    assert sol.makespan == 6
    assert not (sol.positions[:, 0] == [1, 2]).all(-1).any()


def test_corridor_swap_needs_a_side_pocket():
    # Two agents must pass each other in a corridor with one pocket: a swap is forbidden,
    # so one of them waits in the pocket. (With the pocket in the middle prioritized planning
    # fails: the first agent plans straight through before the other can reach it.)
    grid = np.ones((3, 7), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 5] = 0
    inst = make_instance(grid, [[1, 0], [1, 6]], [[1, 6], [1, 0]], "corridor")
    sol = plan(inst.grid, inst.starts, inst.goals)
    assert sol is not None
    trace = execute(inst, sol.actions)
    np.testing.assert_array_equal(trace[-1], inst.goals)
    assert (trace[:, :, 0] == 2).any(), "one agent must step into the pocket"
    assert sol.makespan > inst.lower_bound()


def test_impossible_instance_returns_none():
    # A corridor without a pocket: the agents cannot pass each other.
    grid = np.zeros((1, 5), dtype=np.uint8)
    inst = make_instance(grid, [[0, 0], [0, 4]], [[0, 4], [0, 0]], "dead end")
    assert plan(inst.grid, inst.starts, inst.goals, PlannerConfig(max_steps=20, restarts=3)) is None


def test_parked_agent_goal_is_not_crossed():
    # Agent 0's goal sits in the only passage agent 1 needs later: agent 1 must go first.
    grid = np.ones((3, 5), dtype=np.uint8)
    grid[1, :] = 0
    grid[0, 1] = 0
    inst = make_instance(grid, [[0, 1], [1, 0]], [[1, 2], [1, 4]], "passage")
    sol = plan(inst.grid, inst.starts, inst.goals, order=[0, 1])
    assert sol is not None
    trace = execute(inst, sol.actions)
    np.testing.assert_array_equal(trace[-1], inst.goals)


def test_blocked_pairs_are_the_agents_pushing_into_others():
    positions = np.array([[1, 1], [1, 2], [3, 3], [5, 5], [0, 0]])
    actions = np.array([4, 3, 4, 0, 3])  # 0 and 1 head-on, 2 moves freely, 3 stays, 4 into the wall
    new_positions = np.array([[1, 1], [1, 2], [3, 4], [5, 5], [0, 0]])
    assert blocked_pairs(positions, actions, new_positions) == [(0, 1), (1, 0)]


def test_a_head_on_block_is_resolved_by_the_cheaper_agent_giving_way():
    # A corridor with a pocket at each end. Agent 0 (5 from its goal) and agent 1 (4 from its
    # goal) meet head-on. Longest distance first lets 0 pass and sends 1 to the far pocket
    # (sum of costs 17); letting 1 pass sends 0 to the near pocket (15).
    grid = np.ones((3, 9), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 1] = grid[2, 7] = 0
    inst = make_instance(grid, [[1, 3], [1, 4]], [[1, 8], [1, 0]], "pockets")
    default = plan(inst.grid, inst.starts, inst.goals)
    resolved = plan_resolving(inst.grid, inst.starts, inst.goals, [(0, 1), (1, 0)])
    assert (default.sum_of_costs, resolved.sum_of_costs) == (17, 15)
    np.testing.assert_array_equal(execute(inst, resolved.actions)[-1], inst.goals)
    assert resolved.actions[0].tolist() == [3, 3], "agent 0 backs off, agent 1 follows"
    assert plan_resolving(inst.grid, inst.starts, inst.goals, []).sum_of_costs == 17, "no pair: the default order"


@pytest.mark.parametrize("mirrored", [False, True])
def test_in_a_head_on_block_the_agent_pushing_up_or_left_gives_way(mirrored):
    # The pockets corridor: agent 0 pushes right, agent 1 pushes left, so agent 1 gives way (to
    # the far pocket, although that costs more). Mirrored left-right, agent 0 pushes left and
    # gives way instead.
    grid = np.ones((3, 9), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 1] = grid[2, 7] = 0
    starts, goals, actions = [[1, 3], [1, 4]], [[1, 8], [1, 0]], np.array([4, 3])
    if mirrored:
        grid = grid[:, ::-1].copy()
        starts, goals, actions = [[1, 5], [1, 4]], [[1, 0], [1, 8]], np.array([3, 4])
    inst = make_instance(grid, starts, goals, "pockets")
    sol = plan_head_on_rule(inst.grid, inst.starts, inst.goals, [(0, 1), (1, 0)], actions)
    np.testing.assert_array_equal(execute(inst, sol.actions)[-1], inst.goals)
    gives_way = 0 if mirrored else 1
    goes = 1 - gives_way
    assert sol.actions[0][goes] == actions[goes], "the agent pushing down/right keeps its move"
    assert sol.actions[0][gives_way] != actions[gives_way]


def test_precedence_moves_the_first_agent_before_the_second_and_nothing_else():
    grid = np.zeros((1, 8), dtype=np.uint8)
    goals = np.array([[0, 7], [0, 0], [0, 6], [0, 1]])
    starts = np.array([[0, 6], [0, 5], [0, 0], [0, 4]])  # distances 1, 5, 6, 3
    dist = bfs_distances(grid, goals)
    assert precedence_order(dist, starts, []) == [2, 1, 3, 0]
    assert precedence_order(dist, starts, [(0, 1)]) == [2, 0, 3, 1]
    assert precedence_order(dist, starts, [(2, 1)]) == [2, 1, 3, 0]  # already first: unchanged
    # only head-on pairs count, and the one that pushed down (2) or right (4) is first
    actions = np.array([4, 3, 1, 2])
    assert head_on_precedence([(0, 1), (1, 0), (2, 3)], actions) == [(0, 1)]
    assert head_on_precedence([(2, 3), (3, 2)], actions) == [(3, 2)]


def test_the_first_agent_of_the_priority_order_crosses_first():
    # agent 0 crosses the room left to right, agent 1 top to bottom; both reach the centre at tick 1
    grid = np.zeros((3, 3), dtype=np.uint8)
    inst = make_instance(grid, [[1, 0], [0, 1]], [[1, 2], [2, 1]], "cross")
    by_index = plan(inst.grid, inst.starts, inst.goals, PlannerConfig())  # equal distances: index order
    flipped = plan(inst.grid, inst.starts, inst.goals, PlannerConfig(), order=[1, 0])
    assert by_index.arrivals().tolist() == [2, 3]
    assert flipped.arrivals().tolist() == [3, 2]
    for sol in (by_index, flipped):
        np.testing.assert_array_equal(execute(inst, sol.actions)[-1], inst.goals)
