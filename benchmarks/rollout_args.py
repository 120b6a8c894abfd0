"""What the benchmarks that replay a checkpoint on an instance set share: their command line, the
DAgger rollout they read, and what counts as an encounter."""

from __future__ import annotations

import argparse

import numpy as np

from dhc_ros.training.demos import Demo, dagger_demo
from dhc_ros.training.planner import PlannerConfig


def checkpoint_parser(doc: str, limit: int) -> argparse.ArgumentParser:
    """`--checkpoint`, `--instances` and `--limit`, with the first paragraph of `doc` as description."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n", maxsplit=1)[0])
    parser.add_argument("--checkpoint", required=True, help="project checkpoint whose greedy policy drives")
    parser.add_argument("--instances", required=True, help=".npz instance set (dhc-make-instances or the test sets)")
    parser.add_argument(
        "--limit", type=int, default=limit, help=f"instances from the start of the set (default {limit})"
    )
    return parser


def local_rollout(net, inst, planner: PlannerConfig, max_steps: int = 200) -> tuple[Demo, bool]:
    """The greedy rollout `dhc-imitate` makes with `config/imitation_local.yaml` (stall 32 ticks,
    head-on rule, rule memory 16), labelled by the local expert; returns (demo, solved)."""
    demo, solved, _ = dagger_demo(
        net, inst, np.random.default_rng(0), planner, max_steps, 0.0, 32, 2, 16, local_radius=4
    )
    return demo, solved


def near_another(demo: Demo) -> np.ndarray:
    """`(T, n)`: another agent within 2 cells (Chebyshev) of the agent, an encounter."""
    c = demo.obs.shape[-1] // 2
    return demo.obs[:, :, 0, c - 2 : c + 3, c - 2 : c + 3].reshape(*demo.obs.shape[:2], -1).any(-1)
