"""dhc-render on real traces: a set saved like the test sets, a trace saved like dhc-eval saves it."""

import time

import numpy as np
import pytest
from PIL import Image

from dhc_ros.runtime.centralized import replay_episode
from dhc_ros.tools import render
from dhc_ros.tools.eval import write_trace
from dhc_ros.tools.render import Renderer, agent_colours, load_trace, main, mp4_available, neighbour_links
from sim_world.grid import ACTION_DELTAS
from sim_world.instances import random_instance, save_npz
from sim_world.sensing import bfs_distances


def scripted_actions(inst, ticks):
    """Each agent takes the lowest-numbered move that brings it closer to its goal (no policy)."""
    dist = bfs_distances(inst.grid, inst.goals)
    h, w = inst.grid.shape
    pos = inst.starts.copy()
    out = []
    for _ in range(ticks):
        act = np.zeros(inst.num_agents, dtype=np.int64)
        for i, (r, c) in enumerate(pos):
            for k in range(1, 5):
                rr, cc = r + ACTION_DELTAS[k][0], c + ACTION_DELTAS[k][1]
                if 0 <= rr < h and 0 <= cc < w and dist[i, rr, cc] < dist[i, r, c]:
                    act[i] = k
                    break
        out.append(act)
        pos = replay_episode(inst, np.array(out), len(out)).positions[-1]
    return np.array(out)


@pytest.fixture
def small_run(tmp_path):
    """Two 12x12 instances with 3 agents; the trace holds both, as `dhc-eval --trace` writes it."""
    instances = [random_instance(seed, 12, 3, 0.2) for seed in (11, 12)]
    results = [replay_episode(inst, scripted_actions(inst, 30), 30) for inst in instances]
    set_path, trace_path = tmp_path / "set.npz", tmp_path / "trace.npz"
    save_npz(set_path, instances)
    write_trace(str(trace_path), results)
    return set_path, trace_path, instances, results


def cell_pixel(img, cell, title_h, rc):
    """Colour at a point inside the disc of an agent at cell `rc`, off its path lines (diagonal of centre)."""
    x = int(rc[1] * cell + cell / 2 + cell * 0.2)
    y = int(rc[0] * cell + cell / 2 + cell * 0.2 + title_h)
    return tuple(int(v) for v in img[y, x])


def test_gif_and_png_of_a_small_run(small_run, tmp_path):
    set_path, trace_path, _, results = small_run
    res = results[1]
    assert res.steps > 2 and (res.positions[0] != res.positions[-1]).any(axis=1).all(), "every agent must move"
    gif, png = tmp_path / "run.gif", tmp_path / "final.png"
    cell = 12  # below the id size, so frames hold only palette colours and the last frame equals the PNG
    args = [str(trace_path), "--instances", str(set_path), "--index", "1", "--out", str(gif), "--png", str(png)]
    assert main([*args, "--cell", str(cell), "--fps", "10"]) == 0

    anim = Image.open(gif)
    assert anim.n_frames == res.steps + 1
    width, height = anim.size
    assert width == 12 * cell and 12 * cell + 10 < height < 12 * cell + 40 and height % 2 == 0
    title_h = Renderer(load_trace(str(trace_path), str(set_path), 1), cell).title_h
    first = np.asarray(anim.convert("RGB"))
    anim.seek(anim.n_frames - 1)
    last = np.asarray(anim.convert("RGB"))

    colours = [tuple(int(v) for v in c) for c in agent_colours(3)]
    for i in range(3):
        start, end = res.positions[0, i], res.positions[-1, i]
        assert cell_pixel(first, cell, title_h, start) == colours[i]
        assert cell_pixel(last, cell, title_h, end) == colours[i]
        assert cell_pixel(last, cell, title_h, start) != colours[i], f"agent {i} still drawn at its start"

    final = Image.open(png)
    assert final.size == (width, height)
    body = slice(title_h, None)
    assert np.array_equal(np.asarray(final.convert("RGB"))[body], last[body])


def test_default_cell_and_output_name(small_run, capsys):
    set_path, trace_path, _, results = small_run
    assert main([str(trace_path), "--instances", str(set_path)]) == 0
    gif = trace_path.with_name("trace_0.gif")
    anim = Image.open(gif)
    assert anim.n_frames == results[0].steps + 1
    assert anim.size[0] == 12 * 40  # a small map gets the largest cell, with ids on the discs
    assert str(gif) in capsys.readouterr().out


def test_links_are_the_neighbour_pairs():
    # 0 and 1 adjacent; 2 is 3 rows below 1 (in view); 3 is far away and talks to nobody.
    positions = np.array([[[0, 0], [0, 1], [3, 1], [20, 20]]])
    (links,) = neighbour_links(positions)
    assert sorted(map(tuple, links.tolist())) == [(0, 1), (0, 2), (1, 2)]


def test_bad_inputs_are_named(small_run, tmp_path):
    set_path, trace_path, _, _ = small_run
    gif = str(tmp_path / "x.gif")
    with pytest.raises(SystemExit, match="has 2 instances, no index 5"):
        main([str(trace_path), "--instances", str(set_path), "--index", "5", "--out", gif])
    short = tmp_path / "short.npz"
    write_trace(str(short), [replay_episode(random_instance(11, 12, 3, 0.2), np.zeros((2, 3), int), 2)])
    with pytest.raises(SystemExit, match="no key 'positions_1'"):
        main([str(short), "--instances", str(set_path), "--index", "1", "--out", gif])
    other = tmp_path / "other.npz"
    save_npz(other, [random_instance(99, 12, 3, 0.2)])
    with pytest.raises(SystemExit, match="does not start at the starts of other"):
        main([str(trace_path), "--instances", str(other), "--out", gif])
    with pytest.raises(SystemExit, match=r"unknown animation type '\.avi'"):
        main([str(trace_path), "--instances", str(set_path), "--out", str(tmp_path / "x.avi")])
    with pytest.raises(SystemExit, match="no such file"):
        main([str(tmp_path / "missing.npz"), "--instances", str(set_path), "--out", gif])


def test_mp4_without_ffmpeg_says_use_gif(small_run, tmp_path, monkeypatch):
    monkeypatch.setattr(render, "mp4_available", lambda: False)  # as on a machine without imageio-ffmpeg
    set_path, trace_path, _, _ = small_run
    with pytest.raises(SystemExit, match=r"ffmpeg.*--out run\.gif"):
        main([str(trace_path), "--instances", str(set_path), "--out", str(tmp_path / "x.mp4")])
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.skipif(not mp4_available(), reason="imageio-ffmpeg is not installed")
def test_mp4_when_ffmpeg_is_installed(small_run, tmp_path):
    import imageio.v2 as imageio

    set_path, trace_path, _, results = small_run
    mp4 = tmp_path / "run.mp4"
    main([str(trace_path), "--instances", str(set_path), "--out", str(mp4), "--cell", "12"])
    with imageio.get_reader(mp4) as reader:
        assert reader.count_frames() == results[0].steps + 1
        assert reader.get_meta_data()["size"][0] == 12 * 12


def test_80x80_with_64_agents(tmp_path):
    inst = random_instance(5, 80, 64, 0.3)
    rng = np.random.default_rng(0)
    res = replay_episode(inst, rng.integers(0, 5, size=(60, 64)), 60)
    set_path, trace_path, gif, png = (tmp_path / f for f in ("set.npz", "trace.npz", "big.gif", "big.png"))
    save_npz(set_path, [inst])
    write_trace(str(trace_path), [res])
    t0 = time.perf_counter()
    main([str(trace_path), "--instances", str(set_path), "--out", str(gif), "--png", str(png)])
    print(f"80x80, 64 agents, {res.steps + 1} frames: {time.perf_counter() - t0:.2f} s, {gif.stat().st_size} bytes")
    anim = Image.open(gif)
    assert anim.n_frames == 61
    assert 700 <= anim.size[0] <= 900 and 700 <= anim.size[1] <= 950
    assert gif.stat().st_size < 5_000_000


def test_a_lifelong_trace_draws_the_current_goals(tmp_path):
    from dhc_ros.policy.loader import load_policy
    from dhc_ros.runtime.centralized import run_episode

    inst = random_instance(13, 10, 3, 0.1)
    res = run_episode(load_policy(backend="numpy"), inst, 40, goal_seed=2)
    set_path, trace_path = tmp_path / "set.npz", tmp_path / "trace.npz"
    save_npz(set_path, [inst])
    write_trace(str(trace_path), [res])
    run = load_trace(str(trace_path), str(set_path), 0)
    np.testing.assert_array_equal(run.goal_trace, res.goals)
    moved = [(t, i) for t in range(1, 41) for i in range(3) if (res.goals[t, i] != res.goals[t - 1, i]).any()]
    assert moved  # precondition: a goal moved
    t, i = moved[0]
    renderer = Renderer(run, 12)
    colour = tuple(int(v) for v in agent_colours(3)[i])

    def outline(frame: int, goal) -> tuple[int, ...]:
        x0, y0, _, _ = renderer._goal_box(goal)
        return tuple(int(v) for v in np.asarray(renderer.frame(frame))[int(y0), int(x0) + 3])

    new, old = res.goals[t, i], res.goals[t - 1, i]
    assert outline(t, new) == colour and outline(t - 1, old) == colour
    assert outline(t - 1, new) != colour  # not drawn before it was drawn
