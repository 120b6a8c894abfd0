"""`dhc-plot-training RUN_DIR`: training curves of a run as PNG files.

Reads `RUN_DIR/metrics.csv` and writes into `RUN_DIR/plots/` (or `--out`):
- a `dhc-train` run: `loss.png`, `mean_q.png`, `success.png` (one line per curriculum task)
  and `throughput.png` (actor env steps/s, learner updates/s);
- an imitation run (`dhc_ros.training.imitation`): `loss.png` (cross-entropy, Huber term),
  `accuracy.png` (agreement with the planner, overall and right after a push into another
  agent, DAgger rollouts solved), `validation.png`
  (success and average steps per agent count at each evaluation) and `throughput.png`
  (trained agent-ticks/s).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys

PLOTS = ("loss", "mean_q", "success", "throughput")


class PlotError(ValueError):
    """A run folder without usable metrics; the message names the file."""


def read_metrics(path: str) -> dict[str, list[float]]:
    """Columns of `metrics.csv` as float lists (empty cells are NaN)."""
    if not os.path.isfile(path):
        raise PlotError(f"{path}: no such file (is this a dhc-train run folder?)")
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"learner_step", "update"} & set(reader.fieldnames):
            raise PlotError(f"{path}: no 'learner_step' or 'update' column; not a training metrics file")
        rows = list(reader)
    if not rows:
        raise PlotError(f"{path}: no rows yet (the run has not logged anything)")
    cols: dict[str, list[float]] = {}
    for name in reader.fieldnames:
        values = []
        for r in rows:
            try:
                values.append(float(r.get(name) or "nan"))
            except ValueError:
                values.append(math.nan)  # text columns such as hardest_task
        cols[name] = values
    if "eval_detail" in reader.fieldnames:
        parsed = [parse_eval_detail(r.get("eval_detail") or "") for r in rows]
        for n in sorted({n for p in parsed for n in p}):
            cols[f"val_success_{n}"] = [p.get(n, (math.nan, math.nan))[0] for p in parsed]
            cols[f"val_steps_{n}"] = [p.get(n, (math.nan, math.nan))[1] for p in parsed]
    return cols


def parse_eval_detail(text: str) -> dict[int, tuple[float, float]]:
    """`"4:0.90/68.2 8:0.20/215.6"` -> `{4: (0.9, 68.2), 8: (0.2, 215.6)}`."""
    out = {}
    for part in text.split():
        agents, _, figures = part.partition(":")
        success, _, steps = figures.partition("/")
        try:
            out[int(agents)] = (float(success), float(steps))
        except ValueError:
            continue
    return out


def task_label(column: str) -> str:
    """`success_4a_20` -> `4 agents, 20x20`."""
    agents, _, size = column.removeprefix("success_").partition("a_")
    return f"{agents} agent{'s' if agents != '1' else ''}, {size}x{size}"


def plot_run(run_dir: str, out_dir: str | None = None, x_axis: str = "learner_step") -> list[str]:
    """Write the PNG curves; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    cols = read_metrics(os.path.join(run_dir, "metrics.csv"))
    imitation = "learner_step" not in cols
    if imitation and x_axis == "learner_step":
        x_axis = "update"
    if x_axis not in cols:
        raise PlotError(f"{run_dir}/metrics.csv: no column '{x_axis}' for the x axis")
    out_dir = out_dir or os.path.join(run_dir, "plots")
    os.makedirs(out_dir, exist_ok=True)
    x = cols[x_axis]
    xlabel = {
        "learner_step": "learner step",
        "update": "update (optimizer step)",
        "wall_time_s": "wall time (s)",
        "wall_s": "wall time (s)",
        "env_steps": "env steps",
    }.get(x_axis, x_axis)
    title = os.path.basename(os.path.normpath(run_dir))

    def draw(ax, series: list[tuple[str, list[float]]], ylabel: str, **kw) -> None:
        for label, ys in series:
            pts = [(a, b) for a, b in zip(x, ys, strict=True) if not (math.isnan(a) or math.isnan(b))]
            if pts:
                ax.plot(*zip(*pts, strict=True), label=label, **kw)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)

    def save(fig, name: str) -> str:
        path = os.path.join(out_dir, f"{name}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path

    def figure(name: str, series: list[tuple[str, list[float]]], ylabel: str, **kw) -> str:
        fig, ax = plt.subplots(figsize=(7, 4))
        draw(ax, series, ylabel, **kw)
        ax.set_title(f"{title}: {name}")
        if len(series) > 1 or name == "success":
            ax.legend(fontsize="small", ncol=2 if len(series) > 6 else 1)
        return save(fig, name)

    if imitation:
        return plot_imitation(cols, x, figure, draw, save, title)

    success = [(task_label(c), v) for c, v in cols.items() if c.startswith("success_")]
    paths = [
        figure("loss", [("Huber TD loss", cols.get("loss", []))], "loss"),
        figure("mean_q", [("mean max Q", cols.get("mean_q", []))], "Q"),
        figure("success", success, "success rate (training episodes, moving window)"),
        figure(
            "throughput",
            [
                ("actor env steps/s", cols.get("actor_steps_per_s", [])),
                ("learner updates/s x 100", [v * 100 for v in cols.get("learner_steps_per_s", [])]),
            ],
            "per second",
        ),
    ]
    return paths


def plot_imitation(cols, x, figure, draw, save, title) -> list[str]:  # noqa: PLR0913, PLR0917 - plot_run's helpers, passed in
    from matplotlib import pyplot as plt

    counts = sorted(int(c.removeprefix("val_success_")) for c in cols if c.startswith("val_success_"))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    draw(top, [(f"{n} agents", cols[f"val_success_{n}"]) for n in counts], "success rate", marker="o")
    draw(bottom, [(f"{n} agents", cols[f"val_steps_{n}"]) for n in counts], "average steps", marker="o")
    top.set_title(f"{title}: validation")
    if counts:
        top.legend(fontsize="small")
    samples, wall = cols.get("samples", []), cols.get("wall_s", [])
    rate = [math.nan] + [
        (s1 - s0) / (w1 - w0) if w1 > w0 else math.nan
        for s0, s1, w0, w1 in zip(samples, samples[1:], wall, wall[1:], strict=False)
    ]
    return [
        figure("loss", [("cross-entropy", cols.get("ce", [])), ("Huber term", cols.get("td", []))], "loss"),
        figure(
            "accuracy",
            [
                ("argmax Q = planner", cols.get("accuracy", [])),
                ("same, right after a push into an agent", cols.get("blocked_accuracy", [])),
                ("same, just back on a cell it recently left", cols.get("returned_accuracy", [])),
                ("same, where the rollout's policy chose otherwise", cols.get("differed_accuracy", [])),
                ("DAgger rollouts solved", cols.get("dagger_success", [])),
            ],
            "share",
        ),
        save(fig, "validation"),
        figure("throughput", [("trained agent-ticks/s", rate[: len(x)])], "per second"),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dhc-plot-training", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder written by dhc-train or the imitation trainer")
    p.add_argument("--out", help="folder for the PNG files (default RUN_DIR/plots)")
    p.add_argument(
        "--x",
        default="learner_step",
        choices=("learner_step", "wall_time_s", "env_steps", "update", "wall_s"),
        help="x axis (an imitation run plots against update unless wall_s is given)",
    )
    args = p.parse_args(argv)
    try:
        paths = plot_run(args.run_dir, args.out, args.x)
    except PlotError as exc:
        print(f"dhc-plot-training: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
