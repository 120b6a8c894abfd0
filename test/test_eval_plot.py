"""The evaluation plot: from hand-made summaries, and from `dhc-eval --plot` on a tiny real set."""

import subprocess
import sys

import pytest
from PIL import Image

from dhc_ros.tools.eval_plot import DPI, FIGSIZE, plot_summaries
from sim_world.instances import random_instance, save_npz

SIZE = (round(FIGSIZE[0] * DPI), round(FIGSIZE[1] * DPI))


def summary(agents, success, steps, bound, side=40):
    return {
        "agents": agents,
        "map_size": [side, side],
        "max_steps": 256,
        "success_rate": success,
        "avg_steps": steps,
        "lower_bound": bound,
        "paper_dhc_avg_steps": None,
        "policy": "models/dhc_default.pt",
    }


def test_hand_made_summaries_make_a_png(tmp_path):
    out = tmp_path / "plot.png"
    rows = [(4, 0.99, 53.1, 49.51), (8, 0.97, 65.0, 54.38), (16, 0.93, 82.4, 60.22), (32, 0.8, 110.2, 64.22)]
    summaries = [summary(*r) for r in rows] + [summary(16, 0.9, 130.0, 110.0, side=80)]
    plot_summaries(summaries, out)
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size == SIZE


def test_summaries_must_come_from_summarize(tmp_path):
    with pytest.raises(ValueError, match="no summaries"):
        plot_summaries([], tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"lacks \['lower_bound'\]"):
        plot_summaries([{"agents": 4, "map_size": [40, 40], "success_rate": 1.0, "avg_steps": 9.0}], tmp_path / "x.png")


def test_dhc_eval_plot_flag(tmp_path):
    sets = []
    for n in (2, 3):
        path = tmp_path / f"10x10_{n}agents.npz"
        save_npz(path, [random_instance(seed, 10, n, 0.2) for seed in range(2)])
        sets.append(path)
    out = tmp_path / "eval.png"
    cmd = [sys.executable, "-m", "dhc_ros.tools.eval", "--untrained", "0", "--max-steps", "3", "--workers", "1"]
    proc = subprocess.run(
        [*cmd, "--instances", *map(str, sets), "--plot", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    with Image.open(out) as img:
        assert img.size == SIZE
