"""POGEMA text maps: reading them, POGEMA 1.4's placement of agents and its lifelong goal draws.

The golden values were produced by `pogema==1.4.0` itself (GridConfig(map=..., num_agents,
seed, on_target='restart'), its starts and targets, then `_generate_new_target` from each goal
in turn), so these tests pin the equality `benchmarks/pogema_replay.py` checks end to end."""

from __future__ import annotations

import numpy as np
import pytest

from sim_world.instances import InstanceError
from sim_world.lifelong import GoalSequences
from sim_world.pogema_maps import PogemaMap, load_pogema_maps

PLAIN = """
..#.....
.....#..
.#...#..
....##..
#.......
...#..#.
"""
POOL = """
!@@!!!!
!@.$$$!
!!#$#$!
!@.$$$!
"""
# pogema 1.4.0: starts and each agent's first six goals (its first goal, then five draws).
PLAIN_SEED3 = {
    "starts": [[3, 3], [4, 5], [3, 0], [5, 0]],
    "goals": [
        [[4, 7], [5, 4], [5, 1], [0, 7], [3, 7], [0, 3]],
        [[2, 4], [4, 4], [4, 6], [1, 4], [4, 3], [1, 4]],
        [[1, 4], [2, 2], [1, 3], [1, 0], [4, 5], [5, 7]],
        [[0, 3], [0, 1], [4, 6], [2, 6], [5, 2], [5, 5]],
    ],
}
POOL_SEED2 = {
    "starts": [[1, 2], [3, 2], [1, 1]],
    "goals": [
        [[1, 4], [3, 3], [1, 5], [3, 4], [1, 2], [1, 3]],
        [[3, 4], [3, 2], [1, 2], [1, 3], [2, 5], [3, 4]],
        [[1, 2], [1, 3], [1, 4], [3, 4], [1, 3], [1, 2]],
    ],
}


def draws(inst, seed: int, count: int = 5) -> list[list[list[int]]]:
    seqs = GoalSequences(inst, seed)
    out = []
    for i, goal in enumerate(inst.goals):
        seq = [goal.tolist()]
        for _ in range(count):
            seq.append(seqs.next_goal(i, np.array(seq[-1])).tolist())
        out.append(seq)
    return out


@pytest.mark.parametrize(("rows", "agents", "seed", "golden"), [(PLAIN, 4, 3, PLAIN_SEED3), (POOL, 3, 2, POOL_SEED2)])
def test_placement_and_goal_draws_equal_pogema(rows, agents, seed, golden):
    inst = PogemaMap("m", rows.split()).instance(agents, seed)
    assert inst.starts.tolist() == golden["starts"]
    assert inst.goals.tolist() == [g[0] for g in golden["goals"]]
    assert draws(inst, seed) == golden["goals"]


def test_maps_yaml_reads_every_kind_of_map(tmp_path):
    path = tmp_path / "maps.yaml"
    path.write_text(
        '"plain": |-\n'
        + "".join(f"  {r}\n" for r in PLAIN.split())
        + "pool: |-\n"
        + "".join(f"  {r}\n" for r in POOL.split())
        + "letters: |-\n  a.B\n  #.#\n  A.b\n"
    )
    maps = load_pogema_maps(path)
    assert list(maps) == ["plain", "pool", "letters"]
    assert maps["plain"].grid.shape == (6, 8) and int(maps["plain"].grid.sum()) == 9
    pool = maps["pool"].instance(3, 2)
    assert {tuple(c) for c in pool.goal_cells.tolist()} == {
        (1, 2),
        (1, 3),
        (1, 4),
        (1, 5),
        (2, 3),
        (2, 5),
        (3, 2),
        (3, 3),
        (3, 4),
        (3, 5),
    }
    assert maps["plain"].instance(4, 3).goal_cells is None
    letters = maps["letters"].instance(2, 0)
    assert letters.starts.tolist() == [[0, 0], [2, 2]] and letters.goals.tolist() == [[2, 0], [0, 2]]


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("m: |-\n  ..\n  ...\n", "maps.yaml: map 'm': row 1 has 3 cells, row 0 has 2"),
        ("m: |-\n  .%\n", "maps.yaml: map 'm': unsupported character '%' at row 0, col 1"),
        ("m: |-\n  a.A\n  @$.\n", "give agents as letters or start/goal cells as @ and \\$, not both"),
        ("m: |-\n  a..\n", r"agents \['a'\] and goals \[\] do not pair up"),
        ("- just a list\n", "maps.yaml: expected a mapping of map name to map rows"),
        ("m: 3\n", "maps.yaml: map 'm' must be a string of rows, got int"),
        ("m: [unclosed\n", "maps.yaml: not readable YAML"),
    ],
)
def test_bad_maps_are_refused_by_name(tmp_path, text, says):
    path = tmp_path / "maps.yaml"
    path.write_text(text)
    with pytest.raises(InstanceError, match=says):
        load_pogema_maps(path)


def test_too_many_agents_for_a_map_are_refused():
    with pytest.raises(InstanceError, match="map 'm': room for 2 agents, asked for 3"):
        PogemaMap("m", ["...#", "#.##"]).instance(3, 0)
    with pytest.raises(InstanceError, match="6 start and 10 goal cells, too few for 7 agents"):
        PogemaMap("m", POOL.split()).instance(7, 0)
    with pytest.raises(InstanceError, match="names 2 agents, asked for 3"):
        PogemaMap("m", ["a.B", "A.b"]).instance(3, 0)
