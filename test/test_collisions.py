"""Collision resolution and rewards of one tick, against hand-made cases and a literal
sequential version of the spec's rules."""

from __future__ import annotations

import random

import numpy as np
import pytest
from core_helpers import parse_actions, parse_world, worlds_and_actions
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_world.collisions import (
    COLLISION_REWARD,
    FINISH_REWARD,
    MOVE_REWARD,
    STAY_OFF_GOAL_REWARD,
    STAY_ON_GOAL_REWARD,
    resolve,
    rewards,
    tick,
)
from sim_world.grid import ACTION_DELTAS

# --------------------------------------------------------------------------- literal reference


def sequential_resolve(grid, positions, actions, pick=None):
    """The spec's resolution, one conflict at a time, in plain Python.

    `pick(conflicts)` chooses which pending conflict to settle next (default: the first);
    the rules promise the outcome does not depend on that choice.
    """
    pick = pick or (lambda options: options[0])
    h, w = grid.shape
    n = len(positions)
    current = [(int(r), int(c)) for r, c in positions]
    proposed = list(current)
    moving = [False] * n
    collided = [False] * n

    def revert(i):
        proposed[i] = current[i]
        moving[i] = False
        collided[i] = True

    # 1-2: proposals; stayers are fixed, movers into a wall or an obstacle revert.
    for i in range(n):
        if actions[i] == 0:
            continue
        dr, dc = ACTION_DELTAS[actions[i]]
        r, c = current[i][0] + int(dr), current[i][1] + int(dc)
        if not (0 <= r < h and 0 <= c < w) or grid[r, c]:
            collided[i] = True
            continue
        proposed[i] = (r, c)
        moving[i] = True

    # 3: swaps, one pair at a time, until none remains.
    while True:
        swaps = [
            (i, j)
            for i in range(n)
            for j in range(n)
            if i < j and moving[i] and proposed[i] == current[j] and proposed[j] == current[i]
        ]
        if not swaps:
            break
        i, j = pick(swaps)
        revert(i)
        revert(j)

    # 4: vertex conflicts, one cell at a time, until no two agents propose the same cell.
    while True:
        by_cell: dict[tuple[int, int], list[int]] = {}
        for i in range(n):
            by_cell.setdefault(proposed[i], []).append(i)
        conflicts = sorted(cell for cell, agents in by_cell.items() if len(agents) > 1)
        if not conflicts:
            break
        agents = by_cell[pick(conflicts)]
        if all(moving[i] for i in agents):
            winner = min(agents)
            for i in agents:
                if i != winner:
                    revert(i)
        else:
            for i in agents:
                if moving[i]:
                    revert(i)

    return np.array(proposed, dtype=np.int64).reshape(-1, 2), np.array(collided, dtype=bool)


def check(rows, letters, expected_rows, expected_collided):
    """Resolve an ASCII world and compare with the expected ASCII world and collision flags."""
    grid, positions = parse_world(rows)
    _, expected = parse_world(expected_rows)
    actions = parse_actions(letters)
    new_pos, collided = resolve(grid, positions, actions)
    ref_pos, ref_collided = sequential_resolve(grid, positions, actions)
    np.testing.assert_array_equal(new_pos, expected)
    np.testing.assert_array_equal(collided, np.array(expected_collided, dtype=bool))
    np.testing.assert_array_equal(ref_pos, expected)
    np.testing.assert_array_equal(ref_collided, collided)


# --------------------------------------------------------------------------- hand-made cases


def test_wall_reverts_mover():
    check(["0.", ".."], "U", ["0.", ".."], [True])
    check(["0.", ".."], "L", ["0.", ".."], [True])
    check(["..", ".0"], "D", ["..", ".0"], [True])
    check(["..", ".0"], "R", ["..", ".0"], [True])


def test_obstacle_reverts_mover():
    check(["0#", ".."], "R", ["0#", ".."], [True])
    check(["0#", ".."], "D", [".#", "0."], [False])


def test_free_move():
    check(["...", ".0.", "..."], "U", [".0.", "...", "..."], [False])
    check(["...", ".0.", "..."], "S", ["...", ".0.", "..."], [False])


def test_swap_reverts_both():
    check(["01"], "RL", ["01"], [True, True])
    check(["0", "1"], "DU", ["0", "1"], [True, True])


def test_swap_blocked_by_obstacle_side_is_not_a_swap():
    # Agent 1 wants to leave left, but agent 0 is not moving into it: 0 is blocked by the wall.
    # 1 then moves into 0's cell, which 0 holds after reverting: 1 reverts too.
    check(["01"], "UL", ["01"], [True, True])


def test_three_movers_into_one_cell_lowest_index_wins():
    # Cell (1, 1) is wanted by agents 0 (from the right), 1 (from above), 2 (from the left).
    grid, positions = parse_world(["#1#", "2.0", "###"])
    new_pos, collided = resolve(grid, positions, parse_actions("LDR"))
    np.testing.assert_array_equal(new_pos, [[1, 1], [0, 1], [1, 0]])
    np.testing.assert_array_equal(collided, [False, True, True])
    # Same cells, other numbering: whichever direction it comes from, the lowest index wins.
    grid, positions = parse_world(["#0#", "1.2", "###"])
    new_pos, collided = resolve(grid, positions, parse_actions("DRL"))
    np.testing.assert_array_equal(new_pos, [[1, 1], [1, 0], [1, 2]])
    np.testing.assert_array_equal(collided, [False, True, True])


def test_cell_held_by_stayer_reverts_every_mover():
    # The stayer has the highest index and still keeps its cell against both movers.
    grid, positions = parse_world(["#0#", "12.", "###"])
    new_pos, collided = resolve(grid, positions, parse_actions("DRS"))
    np.testing.assert_array_equal(new_pos, positions)
    np.testing.assert_array_equal(collided, [True, True, False])


def test_cell_held_by_reverted_agent():
    # Agent 1 runs into the wall and stays; agent 0, following it, must revert as well.
    check(["01"], "RR", ["01"], [True, True])


def test_cascade_of_reverts_along_a_line():
    # The front agent hits an obstacle; everyone behind it reverts in turn.
    check(["0123#"], "RRRR", ["0123#"], [True, True, True, True])
    # The front agent loses a vertex conflict to agent 0; its followers revert behind it.
    check(["...0", "321.", "...."], "DRRR", ["....", "3210", "...."], [False, True, True, True])


def test_cascade_from_a_swap():
    # 1 and 2 swap and revert; 0 follows 1 and reverts; 3 follows 2 and reverts.
    check(["0123"], "RRLL", ["0123"], [True, True, True, True])


def test_following_is_allowed():
    check(["012."], "RRR", [".012"], [False, False, False])
    check([".", "0", "1", "2"], "UUU", ["0", "1", "2", "."], [False, False, False])


def test_following_a_stayer_is_not():
    check(["012."], "RRS", ["012."], [True, True, False])


def test_three_agents_turning_round_a_block():
    # Three agents follow each other round a 2x2 block into its empty cell.
    # 0 enters 1's cell as 1 leaves down into the empty cell; 2 enters the cell 0 left.
    check(["01", "2."], "RDU", ["20", ".1"], [False, False, False])


def test_rotation_is_allowed():
    # On a 4-connected grid every cycle has even length, so the smallest rotation is four agents
    # round a 2x2 block; eight agents round a 3x3 ring with an obstacle in the middle.
    grid, positions = parse_world(["01", "32"])
    new_pos, collided = resolve(grid, positions, parse_actions("RDLU"))
    np.testing.assert_array_equal(new_pos, [[0, 1], [1, 1], [1, 0], [0, 0]])
    assert not collided.any()
    grid, positions = parse_world(["012", "7#3", "654"])
    new_pos, collided = resolve(grid, positions, parse_actions("RRDDLLUU"))
    np.testing.assert_array_equal(new_pos, np.roll(positions, -1, axis=0))
    assert not collided.any()


def test_no_agents_and_bad_actions():
    new_pos, collided = resolve(np.zeros((3, 3)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64))
    assert new_pos.shape == (0, 2)
    assert collided.shape == (0,)
    grid, positions = parse_world(["01"])
    with pytest.raises(ValueError, match="shape"):
        resolve(grid, positions, [0])
    with pytest.raises(ValueError, match=r"0\.\.4"):
        resolve(grid, positions, [0, 5])
    with pytest.raises(ValueError, match="integers"):
        resolve(grid, positions, [0.0, 1.0])


# --------------------------------------------------------------------------- rewards and done


def test_rewards_each_case():
    grid, positions = parse_world(["0.1", "..#", "2.3"])
    goals = np.array([[0, 0], [2, 1], [1, 0], [1, 1]])
    actions = parse_actions("SLSR")  # 0 stays on goal, 1 moves, 2 stays off goal, 3 hits the wall
    result = tick(grid, positions, actions, goals)
    np.testing.assert_array_equal(result.positions, [[0, 0], [0, 1], [2, 0], [2, 2]])
    np.testing.assert_array_equal(result.collided, [False, False, False, True])
    np.testing.assert_allclose(
        result.rewards, [STAY_ON_GOAL_REWARD, MOVE_REWARD, STAY_OFF_GOAL_REWARD, COLLISION_REWARD]
    )
    assert result.rewards.dtype == np.float32
    assert not result.done
    assert (MOVE_REWARD, STAY_ON_GOAL_REWARD, STAY_OFF_GOAL_REWARD, COLLISION_REWARD, FINISH_REWARD) == (
        -0.075,
        0.0,
        -0.075,
        -0.5,
        3.0,
    )


def test_moving_onto_goal_is_a_move_until_everyone_is_there():
    grid, positions = parse_world(["0.1"])
    result = tick(grid, positions, parse_actions("RS"), np.array([[0, 1], [0, 0]]))
    np.testing.assert_allclose(result.rewards, [MOVE_REWARD, STAY_OFF_GOAL_REWARD])
    assert not result.done


def test_finish_gives_everyone_the_finish_reward():
    grid, positions = parse_world(["0.1", "..."])
    goals = np.array([[0, 1], [0, 2]])  # 1 already there, 0 arrives now
    result = tick(grid, positions, parse_actions("RS"), goals)
    assert result.done
    np.testing.assert_array_equal(result.rewards, [FINISH_REWARD, FINISH_REWARD])
    r, done = rewards(parse_actions("SS"), np.zeros(2, bool), goals, goals)
    assert done
    np.testing.assert_array_equal(r, [FINISH_REWARD] * 2)


def test_collision_reward_replaces_the_move_reward():
    grid, positions = parse_world(["01"])
    result = tick(grid, positions, parse_actions("RL"), np.array([[0, 1], [0, 0]]))
    np.testing.assert_allclose(result.rewards, [COLLISION_REWARD, COLLISION_REWARD])
    assert not result.done


# --------------------------------------------------------------------------- properties


@settings(max_examples=300, deadline=None)
@given(worlds_and_actions(), st.randoms(use_true_random=False))
def test_resolve_equals_sequential_rules(world, rnd: random.Random):
    grid, positions, actions = world
    new_pos, collided = resolve(grid, positions, actions)
    ref_pos, ref_collided = sequential_resolve(grid, positions, actions)
    np.testing.assert_array_equal(new_pos, ref_pos)
    np.testing.assert_array_equal(collided, ref_collided)
    # Settling the conflicts in another order gives the same tick.
    any_pos, any_collided = sequential_resolve(grid, positions, actions, pick=rnd.choice)
    np.testing.assert_array_equal(any_pos, ref_pos)
    np.testing.assert_array_equal(any_collided, ref_collided)


@settings(max_examples=300, deadline=None)
@given(worlds_and_actions(max_side=6, max_agents=20))
def test_resolution_invariants(world):
    grid, positions, actions = world
    h, w = grid.shape
    new_pos, collided = resolve(grid, positions, actions)
    n = len(positions)
    assert new_pos.shape == (n, 2)
    # No shared cells.
    assert len({tuple(p) for p in new_pos.tolist()}) == n
    # Only legal moves: the chosen delta or nothing, onto a free cell of the map.
    moved = (new_pos != positions).any(axis=1)
    np.testing.assert_array_equal(new_pos[moved], positions[moved] + ACTION_DELTAS[actions[moved]])
    assert ((new_pos >= 0) & (new_pos < (h, w))).all()
    assert not grid[new_pos[:, 0], new_pos[:, 1]].any()
    # Stayers never move and never collide.
    stay = actions == 0
    np.testing.assert_array_equal(new_pos[stay], positions[stay])
    assert not collided[stay].any()
    # A mover collided exactly when it did not move.
    np.testing.assert_array_equal(collided, ~stay & ~moved)
    # No swaps.
    for i in np.flatnonzero(moved):
        for j in np.flatnonzero(moved):
            assert not (i != j and (new_pos[i] == positions[j]).all() and (new_pos[j] == positions[i]).all())


@settings(max_examples=100, deadline=None)
@given(worlds_and_actions(max_side=5, max_agents=8))
def test_rewards_follow_the_flags(world):
    grid, positions, actions = world
    goals = positions[::-1].copy()
    result = tick(grid, positions, actions, goals)
    on_goal = (result.positions == goals).all(axis=1)
    assert result.done == bool(on_goal.all())
    if result.done:
        assert (result.rewards == FINISH_REWARD).all()
        return
    for i in range(len(actions)):
        if result.collided[i]:
            expected = COLLISION_REWARD
        elif actions[i] != 0:
            expected = MOVE_REWARD
        else:
            expected = STAY_ON_GOAL_REWARD if on_goal[i] else STAY_OFF_GOAL_REWARD
        assert result.rewards[i] == pytest.approx(expected)
