"""The terminal view's frame: a pure function of (grid, goals, positions), checked cell by cell.
(`dhc-launch --view` itself runs in test_record.py, on the same launch as the recording test.)"""

from __future__ import annotations

import io
import re

import numpy as np

from dhc_msgs_py import codecs, values
from dhc_ros.tools.terminal_view import TerminalView, agent_glyph, fits, goal_glyph, legend, render_frame
from sim_world.palette import agent_palette

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")

GRID = np.array(
    [
        [0, 0, 1, 0, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 0, 1, 0],
    ],
    dtype=np.uint8,
)
GOALS = np.array([[0, 4], [2, 0], [1, 2]])
POSITIONS = np.array([[0, 0], [2, 4], [1, 2]])  # agent 2 stands on its goal


def test_plain_frame_cell_by_cell():
    text = render_frame(GRID, GOALS, POSITIONS)
    assert text.splitlines() == [
        "A.#.a",
        ".#C..",  # C covers its own goal c
        "b..#B",
    ]


def test_title_and_glyphs_wrap_after_z():
    text = render_frame(GRID, GOALS, POSITIONS, title="episode 0 tick 3/10")
    assert text.splitlines()[0] == "episode 0 tick 3/10" and len(text.splitlines()) == 4
    assert (agent_glyph(0), agent_glyph(25), agent_glyph(26), goal_glyph(27)) == ("A", "Z", "A", "b")
    assert legend(3) == "A-C: agents (colour = id), a-c: their goals, #: obstacle"
    assert legend(64).startswith("A-Z:")


def test_colour_frame_has_the_same_characters_and_the_agent_colours():
    plain = render_frame(GRID, GOALS, POSITIONS)
    coloured = render_frame(GRID, GOALS, POSITIONS, colour=True)
    assert ANSI.sub("", coloured) == plain
    for i, rgb in enumerate(agent_palette(3).tolist()):
        # each agent on a background of its colour, right before its glyph
        assert f"48;2;{rgb[0]};{rgb[1]};{rgb[2]}m{agent_glyph(i)}" in coloured
    r, g, b = agent_palette(2)[0].tolist()
    assert f"38;2;{r};{g};{b}m{goal_glyph(0)}" in coloured  # a goal in its agent's colour
    assert all(line.endswith("\x1b[0m") for line in coloured.splitlines())


def test_fits():
    assert fits((10, 10), (80, 24))
    assert not fits((40, 40), (80, 24))  # too many lines
    assert not fits((20, 100), (80, 60))  # too many columns
    assert fits((21, 80), (80, 24)) and not fits((22, 80), (80, 24))  # title + 2 footer lines


class _FakeNode:
    """Just enough of a node for TerminalView's constructor; callbacks are called by hand."""

    def create_subscription(self, *_args, **_kwargs):
        return None


def _feed(view: TerminalView, grid, goals, statuses):
    view._on_map(codecs.encode_map(grid))
    info = values.EpisodeInfo(0, 10, values.map_crc32(grid), grid.shape, goals)
    view._on_episode(codecs.encode_episode(info))
    for s in statuses:
        view._on_status(codecs.encode_status(s))


def test_view_prints_each_status_into_a_pipe():
    out = io.StringIO()
    view = TerminalView(_FakeNode(), out=out, terminal=(80, 24))
    later = np.array([[0, 1], [2, 4], [1, 2]])
    _feed(
        view,
        GRID,
        GOALS,
        [
            values.Status(0, 0, 10, 1, values.STATE_RUNNING, POSITIONS),
            values.Status(0, 1, 10, 1, values.STATE_RUNNING, later),
        ],
    )
    text = out.getvalue()
    assert "\x1b[" not in text and view.frames == 2
    assert render_frame(GRID, GOALS, POSITIONS, title="episode 0 tick 0/10 on goal 1/3 [running]") in text
    assert render_frame(GRID, GOALS, later) in text


def test_view_of_a_map_too_big_says_so_and_prints_progress():
    out = io.StringIO()
    view = TerminalView(_FakeNode(), out=out, terminal=(20, 10))
    grid = np.zeros((30, 30), dtype=np.uint8)
    goals = np.array([[0, 0], [29, 29]])
    pos = np.array([[5, 5], [6, 6]])
    _feed(view, grid, goals, [values.Status(0, 0, 10, 0, values.STATE_EPISODE_DONE, pos)])
    text = out.getvalue()
    assert "the 30x30 map does not fit this 20x10 terminal" in text
    assert "episode 0 tick 0/10 on goal 0/2 [episode done]" in text
    assert view.frames == 0
