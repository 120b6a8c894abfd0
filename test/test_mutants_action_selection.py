"""Tests that kill mutants of `dhc_ros.policy.action_selection` the rest of the suite let survive
(found by `benchmarks/mutation_score.py`)."""

from __future__ import annotations

import numpy as np

from dhc_ros.policy.action_selection import (
    ESCAPE,
    GREEDY,
    AgentSelector,
    SelectionConfig,
    _splitmix64,
    free_moves,
    uniform,
)

Q = np.array([0.0, 5.0, 4.0, 1.0, -2.0], dtype=np.float32)  # argmax 1 (up)
OPEN = np.zeros((2, 9, 9), dtype=np.uint8)
MAP = (20, 20)


def test_the_mixer_is_splitmix64():
    """The hash is Vigna's SplitMix64: its first three outputs from state 0 are the published ones."""
    golden = 0x9E3779B97F4A7C15
    assert _splitmix64(0) == 0xE220A8397B1DCDAF
    assert _splitmix64(golden) == 0x6E789E6AA1B965F4
    assert _splitmix64(2 * golden % 2**64) == 0x06C45D188009454F


def test_draws_are_pinned():
    """The draws never change across versions: a run recorded with a seed replays with the same escapes."""
    assert uniform(0, 0, 0, 0, 0) == 0.47141042966848024
    assert uniform(7, 2, 3, 5, 1) == 0.6057999441020483
    assert uniform(2**64 + 7, 2, 3, 5, 1) == uniform(7, 2, 3, 5, 1)  # keys are taken modulo 2^64


def test_stuck_is_judged_on_the_last_window_cells_only():
    """An agent that walked far and then stands still is stuck once its last `window` cells are one cell."""
    sel = AgentSelector(SelectionConfig(mode=ESCAPE, window=3, max_cells=1, probability=1.0, hold=0), agent=0)
    sel.start_episode(seed=0, episode=0)
    assert [sel.choose(Q, (r, 5), False, r, OPEN, MAP) for r in range(10)] == [1] * 10  # walking: never stuck
    assert sel.escapes == 0
    sel.choose(Q, (9, 5), False, 10, OPEN, MAP)  # window (8, 5) (9, 5) (9, 5): two cells
    assert sel.escapes == 0
    sel.choose(Q, (9, 5), False, 11, OPEN, MAP)  # window (9, 5) three times: it fires
    assert sel.escapes == 1


def test_each_escape_move_counts_once():
    """`escapes` counts escape moves, one per tick: the first move and each held repeat."""
    sel = AgentSelector(SelectionConfig(mode=ESCAPE, window=2, max_cells=1, probability=1.0, hold=1), agent=1)
    sel.start_episode(seed=3, episode=0)
    counts = []
    for t in range(4):
        sel.choose(Q, (5, 5), False, t, OPEN, MAP)
        counts.append(sel.escapes)
    # tick 0: one cell seen, not stuck; tick 1: fires; tick 2: held repeat; tick 3: stuck again, fires.
    assert counts == [0, 1, 2, 3]


def test_with_mode_overrides_the_mode_only():
    """`--action-selection` replaces the checkpoint's mode and keeps its other fields; '' or None keeps it all."""
    tuned = SelectionConfig(mode=GREEDY, window=5, max_cells=3, probability=0.7, hold=4)
    escape = tuned.with_mode(ESCAPE)
    assert escape == SelectionConfig(mode=ESCAPE, window=5, max_cells=3, probability=0.7, hold=4)
    assert escape.with_mode(GREEDY) == tuned
    assert tuned.with_mode("") is tuned and tuned.with_mode(None) is tuned


def test_free_moves_reads_row_and_column_apart():
    """Off-map moves are judged on the row for up/down and on the column for left/right."""
    assert free_moves(OPEN, (0, 7), MAP) == [2, 3, 4]  # top edge: no up
    assert free_moves(OPEN, (7, 0), MAP) == [1, 2, 4]  # left edge: no left
    assert free_moves(OPEN, (19, 3), (20, 4)) == [1, 3]  # bottom-right corner of a 20x4 map


def test_a_selector_never_started_draws_as_seed_0_episode_0():
    """Before `start_episode` a selector is that of run seed 0, episode 0 (not an error)."""
    cfg = SelectionConfig(mode=ESCAPE, window=2, max_cells=1, probability=0.5, hold=0)
    fresh, started = AgentSelector(cfg, agent=3), AgentSelector(cfg, agent=3)
    started.start_episode(0, 0)
    got = [fresh.choose(Q, (5, 5), False, t, OPEN, MAP) for t in range(40)]
    assert got == [started.choose(Q, (5, 5), False, t, OPEN, MAP) for t in range(40)]
    assert fresh.escapes > 0
