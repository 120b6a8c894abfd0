"""Success rate and average step against agent count, beside the paper's DHC and the lower bound.

`plot_summaries` takes the dicts `dhc_ros.tools.eval.summarize` returns (one per test set) and
draws one measured line per map size; `dhc-eval --plot OUT.png` calls it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from dhc_ros.tools.paper import PAPER_DHC_AVG_STEPS

FIGSIZE = (10.0, 4.2)  # inches; at DPI the PNG is 1000 x 420 px
DPI = 100


def _map_label(shape: Sequence[int]) -> str:
    return f"{shape[0]}x{shape[1]}"


def plot_summaries(summaries: Sequence[dict], out_png: str | os.PathLike) -> None:
    """Write a two-panel PNG: success rate vs agents, and average step vs agents.

    Each map size gets its measured line, its lower bound (mean longest single-agent
    shortest path of the set) and, for square maps the paper reports, the paper's DHC
    average steps. Keys read: agents, map_size, success_rate, avg_steps, lower_bound,
    and max_steps when present (the step limit, drawn as a dotted line)."""
    if not summaries:
        raise ValueError("plot_summaries: no summaries to plot")
    missing = [k for k in ("agents", "map_size", "success_rate", "avg_steps", "lower_bound") if k not in summaries[0]]
    if missing:
        raise ValueError(f"plot_summaries: summary lacks {missing}; pass dicts from dhc_ros.tools.eval.summarize")
    import matplotlib

    matplotlib.use("Agg")  # files only; never a display
    import matplotlib.pyplot as plt

    groups: dict[tuple[int, ...], list[dict]] = {}
    for s in summaries:
        groups.setdefault(tuple(s["map_size"]), []).append(s)

    fig, (ax_sr, ax_st) = plt.subplots(1, 2, figsize=FIGSIZE, dpi=DPI)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    all_agents: set[int] = set()
    for k, (shape, members) in enumerate(sorted(groups.items())):
        group = sorted(members, key=lambda s: s["agents"])
        colour = colours[k % len(colours)]
        agents = [s["agents"] for s in group]
        all_agents.update(agents)
        label = _map_label(shape)
        ax_sr.plot(agents, [s["success_rate"] for s in group], "o-", color=colour, label=f"measured {label}")
        ax_st.plot(agents, [s["avg_steps"] for s in group], "o-", color=colour, label=f"measured {label}")
        ax_st.plot(
            agents, [s["lower_bound"] for s in group], "v:", color=colour, alpha=0.8, label=f"lower bound {label}"
        )
        paper = PAPER_DHC_AVG_STEPS.get(shape[0], {}) if shape[0] == shape[-1] else {}
        if paper:
            pa = sorted(paper)
            ax_st.plot(pa, [paper[a] for a in pa], "s--", color=colour, alpha=0.6, label=f"paper DHC {label}")
        limits = {s.get("max_steps") for s in group} - {None}
        if len(limits) == 1:
            limit = limits.pop()
            ax_st.axhline(limit, color=colour, lw=0.8, ls=(0, (1, 3)), alpha=0.6, label=f"step limit {label} ({limit})")

    ticks = sorted(all_agents | {a for s in summaries for a in PAPER_DHC_AVG_STEPS.get(s["map_size"][0], {})})
    for ax in (ax_sr, ax_st):
        ax.set_xscale("log", base=2)
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("agents")
        ax.grid(True, alpha=0.3)
    ax_sr.set_ylim(-0.03, 1.03)
    ax_sr.set_ylabel("success rate")
    ax_sr.set_title("success rate")
    ax_st.set_ylabel("average step (failures count as the limit)")
    ax_st.set_title("average step")
    ax_sr.legend(fontsize=8, loc="lower left")
    ax_st.legend(fontsize=7 if len(groups) > 1 else 8, loc="upper left", ncol=len(groups))
    policy = summaries[0].get("policy")
    if policy:
        fig.suptitle(f"policy: {os.path.basename(str(policy))}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png, dpi=DPI)
    plt.close(fig)
