"""The live terminal view of `dhc-launch --view`: the grid redrawn each tick, one character per cell.

    python -m dhc_ros.tools.terminal_view            # in any shell of the run's ROS domain
    python -m dhc_ros.tools.terminal_view --namespace sim2   # the run of dhc-launch --namespace sim2

Cells: `#` obstacle, `.` free, agent i as a capital letter (`A` for 0, ... `Z` for 25, then
again from `A`) on a background of its colour (the palette of `dhc-render` and the RViz
markers), its goal as the same letter in lower case in its colour. Row 0 is the top line,
as the arrays print. `render_frame` is a pure function (grid, goals, positions -> text);
the node only feeds it from `/dhc/map`, `/dhc/episode` and `/dhc/status`.

On a terminal the frame is redrawn in place; into a pipe or file each frame is printed
after the last, without escape codes. A map larger than the terminal gets a clear message
and plain progress lines instead.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np

from dhc_msgs_py import auth, codecs, qos, topics, values
from sim_world.palette import agent_palette

OBSTACLE, FREE = "#", "."
LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
OBSTACLE_BG = (52, 54, 60)  # the GIF's obstacle colour
OBSTACLE_FG = (110, 112, 120)
FREE_FG = (150, 150, 150)
HEADER_LINES = 1
FOOTER_LINES = 2  # legend + one result line
RESET = "\x1b[0m"


def agent_glyph(i: int) -> str:
    return LETTERS[i % len(LETTERS)]


def goal_glyph(i: int) -> str:
    return agent_glyph(i).lower()


def _style(fg=None, bg=None, bold: bool = False) -> str:
    codes = ["0"]
    if bold:
        codes.append("1")
    if fg is not None:
        codes.append("38;2;{};{};{}".format(*fg))
    if bg is not None:
        codes.append("48;2;{};{};{}".format(*bg))
    return "\x1b[" + ";".join(codes) + "m"


def render_frame(
    grid: np.ndarray,
    goals: np.ndarray,
    positions: np.ndarray,
    colour: bool = False,
    title: str | None = None,
) -> str:
    """The map as text, one line per row and one character per cell (see the module docstring).

    An agent hides a goal under it. `colour` adds 24-bit ANSI colour; without it the text is
    plain ASCII. `title`, if given, is the first line."""
    grid = np.asarray(grid)
    gls = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    h, w = grid.shape
    chars = np.where(grid.astype(bool), OBSTACLE, FREE).astype(object)
    owner = np.full((h, w), -1, dtype=np.int64)  # agent whose glyph the cell shows
    is_agent = np.zeros((h, w), dtype=bool)
    for i, (r, c) in enumerate(gls.tolist()):
        chars[r, c] = goal_glyph(i)
        owner[r, c] = i
    for i, (r, c) in enumerate(pos.tolist()):
        chars[r, c] = agent_glyph(i)
        owner[r, c] = i
        is_agent[r, c] = True
    lines = [] if title is None else [title]
    if not colour:
        lines += ["".join(row) for row in chars.tolist()]
        return "\n".join(lines)
    palette = [tuple(int(v) for v in col) for col in agent_palette(len(pos))]
    ink = [(0, 0, 0) if sum(col) > 420 else (255, 255, 255) for col in palette]
    for r in range(h):
        out, last = [], None
        for c in range(w):
            i = int(owner[r, c])
            if is_agent[r, c]:
                style = _style(ink[i], palette[i], bold=True)
            elif i >= 0:
                style = _style(palette[i], bold=True)
            elif grid[r, c]:
                style = _style(OBSTACLE_FG, OBSTACLE_BG)
            else:
                style = _style(FREE_FG)
            if style != last:  # escape codes only where the style changes
                out.append(style)
                last = style
            out.append(chars[r, c])
        lines.append("".join(out) + RESET)
    return "\n".join(lines)


def legend(num_agents: int) -> str:
    last = agent_glyph(min(num_agents, len(LETTERS)) - 1)
    return f"A-{last}: agents (colour = id), a-{last.lower()}: their goals, {OBSTACLE}: obstacle"


def fits(shape: tuple[int, int], terminal: tuple[int, int]) -> bool:
    """Whether an (H, W) map with its title and footer fits a (columns, lines) terminal."""
    h, w = shape
    columns, rows = terminal
    return w <= columns and h + HEADER_LINES + FOOTER_LINES <= rows


def status_line(s: values.Status) -> str:
    return f"episode {s.episode} tick {s.tick}/{s.max_steps} on goal {s.on_goal}/{len(s.positions)} [{s.state_name}]"


class TerminalView:
    """Draws each status it gets; `node` is an rclpy node the caller spins."""

    MAX_FPS = 30.0  # a terminal redrawn faster than this only flickers
    PROGRESS_EVERY = 0.5  # seconds between plain progress lines

    def __init__(self, node, out=None, colour: bool | None = None, terminal: tuple[int, int] | None = None):
        from geometry_msgs.msg import PoseArray
        from nav_msgs.msg import OccupancyGrid
        from std_msgs.msg import Int32MultiArray, String

        self.out = out or sys.stdout
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.colour = (self.tty and not os.environ.get("NO_COLOR")) if colour is None else colour
        self.terminal = terminal or tuple(shutil.get_terminal_size())
        self.maps: dict[int, np.ndarray] = {}  # crc32 -> grid
        self.episodes: dict[int, values.EpisodeInfo] = {}
        self.results: list[str] = []
        self.done_at: float | None = None
        self.frames = 0
        self._last_draw = 0.0
        self._pending: values.Status | None = None
        self._backlog: list[values.Status] = []
        self._told_too_big = False
        self._cleared = False
        self.goals: np.ndarray | None = None  # the world's current goals (/dhc/viz/goals; lifelong: they move)
        node.create_subscription(OccupancyGrid, topics.MAP, self._on_map, qos.LATCHED)
        node.create_subscription(PoseArray, topics.VIZ_GOALS, self._on_goals, qos.LATCHED)
        node.create_subscription(Int32MultiArray, topics.EPISODE, self._on_episode, qos.LATCHED)
        node.create_subscription(Int32MultiArray, topics.STATUS, self._on_status, qos.STATUS)
        node.create_subscription(String, topics.RESULT, self._on_result, qos.LATCHED)

    def _on_map(self, msg) -> None:
        try:
            grid = codecs.decode_map(msg)
        except values.MessageError:
            return
        self.maps[values.map_crc32(grid)] = grid

    def _on_goals(self, msg) -> None:
        from sim_world.node.visualization import decode_pose_array

        self.goals = decode_pose_array(msg)

    def _on_episode(self, msg) -> None:
        try:
            auth.strip_tag(msg)  # a keyed run's announcement: shown, not verified
            info = codecs.decode_episode(msg)
        except values.MessageError:
            return
        self.episodes[info.episode] = info
        self.goals = None  # the announced goals, until the world says where they moved

    def _on_result(self, msg) -> None:
        try:
            r = codecs.decode_result(msg)
        except values.MessageError:
            return
        outcome = f"solved in {r.get('steps')} steps" if r.get("success") else f"not solved ({r.get('steps')} steps)"
        line = f"episode {r.get('episode')} ({r.get('instance')}): {outcome}"
        if line not in self.results:
            self.results.append(line)
            if not self.tty or self._told_too_big:
                self._write(line + "\n")

    def _on_status(self, msg) -> None:
        try:
            s = codecs.decode_status(msg)
        except values.MessageError:
            return
        if s.state == values.STATE_ALL_DONE and self.done_at is None:
            self.done_at = time.monotonic()
        if not self.tty:
            self._backlog.append(s)
            self.flush()
            return
        self._pending = s
        final = s.state in (values.STATE_EPISODE_DONE, values.STATE_ALL_DONE)
        if final or time.monotonic() - self._last_draw >= 1.0 / self.MAX_FPS:
            self.flush()

    def flush(self) -> None:
        """Draw what is due (the timer calls this for throttled statuses and late maps).

        On a terminal only the newest status is drawn. Into a pipe every status is, in order:
        one that came before its map or goals waits in the backlog instead of being replaced."""
        if not self.tty:
            while self._backlog and self._draw(self._backlog[0]):
                self._backlog.pop(0)
            return
        s, self._pending = self._pending, None
        if s is not None and not self._draw(s):
            self._pending = s

    def _draw(self, s: values.Status) -> bool:
        """Draw one status; False while its map or goals are still on the way."""
        info = self.episodes.get(s.episode)
        grid = self.maps.get(info.map_crc32) if info is not None else None
        if grid is None or info is None or len(info.goals) != len(s.positions):
            return False
        now = time.monotonic()
        if not fits(grid.shape, self.terminal):
            if not self._told_too_big:
                self._told_too_big = True
                h, w = grid.shape
                cols, rows = self.terminal
                self._write(
                    f"dhc-view: the {h}x{w} map does not fit this {cols}x{rows} terminal (it needs {w} columns and "
                    f"{h + HEADER_LINES + FOOTER_LINES} lines); showing progress only\n"
                )
            final = s.state != values.STATE_RUNNING
            if final or now - self._last_draw >= self.PROGRESS_EVERY:
                self._last_draw = now
                self._write(status_line(s) + "\n")
            return True
        self._last_draw = now
        goals = self.goals if self.goals is not None and len(self.goals) == len(info.goals) else info.goals
        frame = render_frame(grid, goals, s.positions, self.colour, status_line(s))
        footer = legend(len(s.positions)) + ("\n" + self.results[-1] if self.results else "")
        if self.tty:
            head = "\x1b[?25l" + ("" if self._cleared else "\x1b[2J")  # hide the cursor; clear once
            self._cleared = True
            self._write(head + "\x1b[H" + frame + "\n" + footer + "\x1b[J")
        else:
            self._write(frame + "\n\n")
        self.frames += 1
        return True

    def close(self) -> None:
        self.flush()
        if self.tty:
            self._write("\x1b[?25h\n")  # the cursor back, below the last frame
            for line in self.results:
                self._write(line + "\n")

    def _write(self, text: str) -> None:
        self.out.write(text)
        self.out.flush()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dhc-view", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--no-colour", action="store_true", help="plain text even on a terminal")
    p.add_argument("--keep-running", action="store_true", help="stay after the world reports all episodes ran")
    p.add_argument("--namespace", default="", help="the simulation's namespace (dhc-launch --namespace NAME)")
    args = p.parse_args(argv)
    try:
        namespace = topics.normalize_namespace(args.namespace)
    except ValueError as err:
        print(f"dhc-view: {err}", file=sys.stderr)
        return 2
    from dhc_msgs_py.ros_env import make_executor, setup_ros_env

    setup_ros_env()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("dhc_view", namespace=namespace)  # the view's relative topic names resolve under it
    view = TerminalView(node, colour=False if args.no_colour else None)
    node.create_timer(1.0 / TerminalView.MAX_FPS, view.flush)
    executor = make_executor()
    executor.add_node(node)
    code = 0
    try:
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.05)
            if not args.keep_running and view.done_at is not None and time.monotonic() - view.done_at > 0.5:
                break
    except ExternalShutdownException:
        code = 1
    finally:
        view.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
