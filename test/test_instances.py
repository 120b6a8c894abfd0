"""Instances: validation errors, `.npz` test sets, MovingAI import, random generation."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from sim_world.instances import (
    InstanceError,
    load_movingai,
    load_npz,
    make_instance,
    random_instance,
    save_npz,
)
from sim_world.sensing import UNREACHABLE, bfs_distances

TESTSETS = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "dhc_testsets"
if not TESTSETS.is_dir():
    TESTSETS = pathlib.Path("/work/shared/data/dhc_testsets")

GRID = np.array(
    [
        [0, 0, 0, 1],
        [0, 1, 0, 1],
        [0, 0, 0, 1],
        [1, 1, 1, 0],
    ],
    dtype=np.uint8,
)
STARTS = np.array([[0, 0], [2, 2]])
GOALS = np.array([[2, 0], [0, 2]])


def test_valid_instance_has_canonical_dtypes():
    inst = make_instance(GRID.astype(bool), STARTS.astype(np.int32), GOALS, "ok")
    assert inst.grid.dtype == np.uint8
    assert inst.starts.dtype == np.int64 and inst.goals.dtype == np.int64
    assert inst.num_agents == 2 and inst.shape == (4, 4)
    assert inst.lower_bound() == 2
    assert inst.validate() is inst


@pytest.mark.parametrize(
    ("grid", "starts", "goals", "pattern"),
    [
        (GRID[0], STARTS, GOALS, r"case: map must be a 2-D \(H, W\) array, got shape \(4,\)"),
        (GRID * 2, STARTS, GOALS, r"case: map values must be 0 \(free\) or 1"),
        (GRID, STARTS[:, :1], GOALS, r"case: starts must have shape \(n, 2\)"),
        (GRID, STARTS, GOALS.reshape(-1), r"case: goals must have shape \(n, 2\)"),
        (GRID, STARTS, GOALS[:1], r"case: starts \(2, 2\) and goals \(1, 2\) differ"),
        (GRID, STARTS.astype(float), GOALS, "case: starts must be integers"),
        (GRID, np.zeros((0, 2), int), np.zeros((0, 2), int), "case: no agents"),
        (GRID, [[0, 0], [4, 2]], GOALS, r"case: agent 1 start \(row 4, col 2\) is off the 4x4 map"),
        (GRID, [[0, 0], [2, -1]], GOALS, r"case: agent 1 start \(row 2, col -1\) is off the 4x4 map"),
        (GRID, STARTS, [[2, 0], [0, 4]], r"case: agent 1 goal \(row 0, col 4\) is off the 4x4 map"),
        (GRID, [[1, 1], [2, 2]], GOALS, r"case: agent 0 start \(row 1, col 1\) is on an obstacle"),
        (GRID, STARTS, [[2, 0], [0, 3]], r"case: agent 1 goal \(row 0, col 3\) is on an obstacle"),
        (GRID, [[0, 0], [0, 0]], GOALS, r"case: agents 0 and 1 share start \(row 0, col 0\)"),
        (GRID, STARTS, [[0, 2], [0, 2]], r"case: agents 0 and 1 share goal \(row 0, col 2\)"),
        (GRID, [[0, 0], [3, 3]], GOALS, r"case: agent 1 goal \(row 0, col 2\) is unreachable from its start \(row 3"),
    ],
)
def test_validation_errors_name_instance_and_agent(grid, starts, goals, pattern):
    with pytest.raises(InstanceError, match=pattern):
        make_instance(grid, np.asarray(starts), np.asarray(goals), "case")


def test_npz_round_trip(tmp_path):
    insts = [random_instance(seed, 12, 5, 0.3) for seed in range(4)]
    path = tmp_path / "set.npz"
    save_npz(path, insts)
    with np.load(path) as data:
        assert data["maps"].dtype == np.uint8 and data["maps"].shape == (4, 12, 12)
        assert data["starts"].dtype == np.int32 and data["starts"].shape == (4, 5, 2)
        assert data["goals"].dtype == np.int32
    loaded = load_npz(path)
    assert [i.name for i in loaded] == [f"set[{k}]" for k in range(4)]
    for a, b in zip(insts, loaded, strict=True):
        np.testing.assert_array_equal(a.grid, b.grid)
        np.testing.assert_array_equal(a.starts, b.starts)
        np.testing.assert_array_equal(a.goals, b.goals)
    assert len(load_npz(path, limit=2)) == 2


def test_save_npz_refuses_mixed_sets(tmp_path):
    with pytest.raises(InstanceError, match="no instances"):
        save_npz(tmp_path / "x.npz", [])
    with pytest.raises(InstanceError, match="differ in map size or agent count"):
        save_npz(tmp_path / "x.npz", [random_instance(0, 8, 2, 0.2), random_instance(0, 8, 3, 0.2)])


def test_npz_errors_name_file_and_key(tmp_path):
    maps = np.zeros((2, 5, 5), np.uint8)
    starts = np.array([[[0, 0]], [[1, 1]]], np.int32)
    goals = np.array([[[4, 4]], [[3, 3]]], np.int32)
    path = tmp_path / "bad.npz"
    np.savez(path, maps=maps, starts=starts)
    with pytest.raises(InstanceError, match=r"bad\.npz: missing key\(s\) \['goals'\]"):
        load_npz(path)
    np.savez(path, maps=maps[0], starts=starts, goals=goals)
    with pytest.raises(InstanceError, match=r"bad\.npz: 'maps' must be \(N, H, W\), got \(5, 5\)"):
        load_npz(path)
    np.savez(path, maps=maps, starts=starts[:, :, :1], goals=goals)
    with pytest.raises(InstanceError, match=r"'starts' must be \(N=2, n, 2\), got \(2, 1, 1\)"):
        load_npz(path)
    np.savez(path, maps=maps, starts=starts, goals=goals[:1])
    with pytest.raises(InstanceError, match=r"'goals' must be \(N=2, n, 2\), got \(1, 1, 2\)"):
        load_npz(path)
    bad_goal = goals.copy()
    bad_goal[1, 0] = [5, 5]
    np.savez(path, maps=maps, starts=starts, goals=bad_goal)
    with pytest.raises(InstanceError, match=r"bad\[1\]: agent 0 goal \(row 5, col 5\) is off the 5x5 map"):
        load_npz(path)
    np.savez(path, maps=maps, starts=np.array([None, 1], dtype=object), goals=goals)
    with pytest.raises(InstanceError, match=r"bad\.npz: key 'starts' cannot be read \(Object arrays"):
        load_npz(path)  # a pickled array is refused, not unpickled
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(InstanceError, match=r"junk\.npz: not a readable \.npz"):
        load_npz(tmp_path / "junk.npz")
    with pytest.raises(InstanceError, match="no such file"):
        load_npz(tmp_path / "absent.npz")


EXPECTED_LOWER_BOUNDS = {4: 49.51, 8: 54.38, 16: 60.22, 32: 64.22, 64: 67.19}


@pytest.mark.parametrize("agents", sorted(EXPECTED_LOWER_BOUNDS))
def test_shared_test_sets(agents):
    insts = load_npz(TESTSETS / f"40x40_{agents}agents_0.3density.npz")
    assert len(insts) == 200
    assert all(i.shape == (40, 40) and i.num_agents == agents for i in insts)
    mean = sum(i.lower_bound() for i in insts) / len(insts)
    # The means are exact halves of a cent (e.g. 49.505): round half up, as the figures were.
    assert math.floor(mean * 100 + 0.5) / 100 == EXPECTED_LOWER_BOUNDS[agents]


def write_movingai(tmp_path, rows, scen_lines, header=None):
    map_path = tmp_path / "tiny.map"
    head = header if header is not None else ["type octile", f"height {len(rows)}", f"width {len(rows[0])}"]
    map_path.write_text("\n".join([*head, "map", *rows]) + "\n")
    scen_path = tmp_path / "tiny.map.scen"
    scen_path.write_text("\n".join(["version 1", *scen_lines]) + "\n")
    return map_path, scen_path


def test_movingai_import_x_is_column_y_is_row(tmp_path):
    rows = [
        "..@...",
        ".T..W.",
        "......",
    ]
    scen = [
        "0\ttiny.map\t6\t3\t0\t0\t5\t2\t7.0",  # start x=0 y=0, goal x=5 y=2
        "0\ttiny.map\t6\t3\t3\t0\t0\t2\t5.0",  # start x=3 y=0, goal x=0 y=2
        "0\ttiny.map\t6\t3\t5\t0\t2\t1\t4.0",
    ]
    map_path, scen_path = write_movingai(tmp_path, rows, scen)
    inst = load_movingai(map_path, scen_path)
    expected_grid = np.array([[0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(inst.grid, expected_grid)
    np.testing.assert_array_equal(inst.starts, [[0, 0], [0, 3], [0, 5]])
    np.testing.assert_array_equal(inst.goals, [[2, 5], [2, 0], [1, 2]])
    assert inst.name == "tiny.map+tiny.map.scen"
    two = load_movingai(map_path, scen_path, num_agents=2)
    assert two.num_agents == 2
    with pytest.raises(InstanceError, match=r"asked for 5 agents, file has 3"):
        load_movingai(map_path, scen_path, num_agents=5)


def test_movingai_errors(tmp_path):
    rows = ["...", "..."]
    map_path, scen_path = write_movingai(tmp_path, rows, ["0\ttiny.map\t3\t2\t0\t0\t2"])
    with pytest.raises(InstanceError, match=r"tiny\.map\.scen:2: expected 9 columns, got 7"):
        load_movingai(map_path, scen_path)
    map_path, scen_path = write_movingai(tmp_path, rows, ["0\ttiny.map\t3\t2\t0\t0\t1\t1\t1.4"], header=["type octile"])
    with pytest.raises(InstanceError, match="header needs 'height H' and 'width W'"):
        load_movingai(map_path, scen_path)
    map_path, scen_path = write_movingai(
        tmp_path, rows, ["0\ttiny.map\t3\t2\t0\t0\t1\t1\t1.4"], header=["height 3", "width 3"]
    )
    with pytest.raises(InstanceError, match="expected 3 map rows of 3 characters"):
        load_movingai(map_path, scen_path)
    map_path, scen_path = write_movingai(tmp_path, rows, ["version 1", "0\ttiny.map\t3\t2\t0\tone\t1\t1\t1.4"])
    with pytest.raises(InstanceError, match=r"tiny\.map\.scen:3: start x, start y, goal x, goal y must be integers"):
        load_movingai(map_path, scen_path)
    with pytest.raises(InstanceError, match=r"absent\.scen: no such file"):
        load_movingai(map_path, tmp_path / "absent.scen")
    with pytest.raises(InstanceError, match=r"absent\.map: no such file"):
        load_movingai(tmp_path / "absent.map", scen_path)
    scen_path.write_bytes("version 1\n0\tcarte\u00e9.map\t3\t2\t0\t0\t1\t1\t1.4\n".encode())
    with pytest.raises(InstanceError, match=r"tiny\.map\.scen: not an ASCII MovingAI file"):
        load_movingai(map_path, scen_path)
    map_path, scen_path = write_movingai(tmp_path, ["..@", "..."], ["0\ttiny.map\t3\t2\t2\t0\t0\t0\t2"])
    with pytest.raises(InstanceError, match=r"agent 0 start \(row 0, col 2\) is on an obstacle"):
        load_movingai(map_path, scen_path)


def test_random_instance_is_seeded_and_solvable():
    a = random_instance(123, 20, 16, 0.3)
    b = random_instance(np.random.default_rng(123), 20, 16, 0.3)
    np.testing.assert_array_equal(a.grid, b.grid)
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.goals, b.goals)
    c = random_instance(124, 20, 16, 0.3)
    assert not (np.array_equal(a.grid, c.grid) and np.array_equal(a.starts, c.starts))
    assert a.name == "random_20x20_16a_d0.30"
    for seed in range(20):
        inst = random_instance(seed, (9, 13), 12, 0.35)
        assert inst.shape == (9, 13)
        cells = {tuple(p) for p in np.concatenate([inst.starts, inst.goals]).tolist()}
        assert len(cells) == 2 * inst.num_agents, "starts and goals never overlap"
        dist = bfs_distances(inst.grid, inst.goals)
        assert (dist[np.arange(12), inst.starts[:, 0], inst.starts[:, 1]] < UNREACHABLE).all()


def test_random_instance_density_and_errors():
    inst = random_instance(0, 80, 4, 0.3)
    assert abs(inst.grid.mean() - 0.3) < 0.02
    with pytest.raises(InstanceError, match="density"):
        random_instance(0, 10, 2, 1.0)
    with pytest.raises(InstanceError, match="num_agents"):
        random_instance(0, 10, 0, 0.3)
    with pytest.raises(InstanceError, match="could not place 5 agents on a 3x3 map"):
        random_instance(0, 3, 5, 0.0, max_tries=3)
