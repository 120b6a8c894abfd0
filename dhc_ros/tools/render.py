"""`dhc-render`: draw a run as an animated GIF (or MP4) and a PNG of its final state.

    dhc-render TRACE.npz --instances SET.npz --index I [--out run.gif|run.mp4] [--png final.png]
               [--fps 8] [--cell PX] [--tail N]
    dhc-render RUN.mcap [--episode E] [--out run.gif] ...

A trace is what `dhc-eval --trace` writes (`positions_{i}` (T+1, n, 2), `actions_{i}` (T, n));
the map and goals come from the test set it was run on. A recording is what `dhc-record`
(or `dhc-launch --record`) writes: the map from /dhc/map, the goals from /dhc/episode and
the positions of every tick from /dhc/status. Each frame shows the map (obstacles
dark), every goal as a hollow square and every agent as a disc in the agent's colour (its id on
the disc when cells are large enough), each agent's path so far as a thin line, agents standing
on their goal on a filled goal square, and the message links of that tick (pairs that are
neighbours by the spec's rule) as faint lines.

Frames are drawn from a `Run` (map, goals, positions per tick, links per tick), so any source
of runs can be rendered: `load_trace` builds one from a trace, `load_recording` from an MCAP
recording; both compute the links from the positions with the spec's rule, so a run renders
the same from either.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
import time
from collections.abc import Iterator, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dhc_msgs_py.params import UsageExit
from sim_world.instances import InstanceError, load_npz, open_npz
from sim_world.palette import agent_palette
from sim_world.sensing import neighbour_mask

TARGET_PX = 800  # automatic cell size aims the map's longer side at about this many pixels
MIN_CELL, MAX_CELL = 3, 40
ID_MIN_CELL = 14  # below this a two-digit id no longer fits on a disc legibly

FREE = (248, 248, 246)
GRID_LINE = (228, 228, 224)
OBSTACLE = (52, 54, 60)
LINK = (150, 160, 196)  # faint blue-grey: visible on free cells and on obstacles, under every agent colour
TITLE_BG = (255, 255, 255)
TEXT = (20, 20, 20)
OUTLINE = (25, 25, 25)


class RenderError(ValueError):
    """A run that cannot be drawn: the message names the file, key and shape at fault."""


@dataclasses.dataclass
class Run:
    """What a frame needs, for ticks 0..T.

    `grid (H, W)` 1 = obstacle; `goals (n, 2)` and `positions (T+1, n, 2)` as (row, col);
    `links[t]` is an `(m, 2)` int array of agent pairs joined by a message line in frame t.
    `goal_trace (T+1, n, 2)`: a lifelong run's goals as each tick began (None: `goals` throughout).
    """

    grid: np.ndarray
    goals: np.ndarray
    positions: np.ndarray
    links: list[np.ndarray]
    name: str = "run"
    goal_trace: np.ndarray | None = None

    def goals_at(self, t: int) -> np.ndarray:
        return self.goals if self.goal_trace is None else self.goal_trace[t]

    @property
    def ticks(self) -> int:
        """T: the number of steps (frames are 0..T)."""
        return self.positions.shape[0] - 1

    @property
    def num_agents(self) -> int:
        return int(self.goals.shape[0])

    def validate(self) -> Run:
        """Check shapes and bounds; raise `RenderError` naming the run; return self."""
        grid, goals, pos = np.asarray(self.grid), np.asarray(self.goals), np.asarray(self.positions)
        if grid.ndim != 2:
            raise RenderError(f"{self.name}: map must be (H, W), got shape {grid.shape}")
        if goals.ndim != 2 or goals.shape[1] != 2:
            raise RenderError(f"{self.name}: goals must be (n, 2), got shape {goals.shape}")
        n = goals.shape[0]
        if pos.ndim != 3 or pos.shape[1:] != (n, 2) or pos.shape[0] < 1:
            raise RenderError(f"{self.name}: positions must be (T+1, {n}, 2), got shape {pos.shape}")
        h, w = grid.shape
        for label, arr in (("positions", pos.reshape(-1, 2)), ("goals", goals)):
            if arr.size and (arr.min() < 0 or (arr[:, 0] >= h).any() or (arr[:, 1] >= w).any()):
                raise RenderError(f"{self.name}: {label} fall outside the {h}x{w} map")
        if len(self.links) != pos.shape[0]:
            raise RenderError(f"{self.name}: {len(self.links)} link lists for {pos.shape[0]} frames")
        if self.goal_trace is not None:
            trace = np.asarray(self.goal_trace)
            if trace.shape != pos.shape:
                raise RenderError(f"{self.name}: goal trace must be {pos.shape} like the positions, got {trace.shape}")
            if trace.min() < 0 or (trace[..., 0] >= h).any() or (trace[..., 1] >= w).any():
                raise RenderError(f"{self.name}: goal trace falls outside the {h}x{w} map")
        for t, links in enumerate(self.links):
            pairs = np.asarray(links)
            if pairs.size and (pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.min() < 0 or pairs.max() >= n):
                raise RenderError(f"{self.name}: links of frame {t} must be (m, 2) agent ids < {n}")
        return self


def neighbour_links(positions: np.ndarray) -> list[np.ndarray]:
    """Per frame, the unordered pairs `(i, j)`, i < j, where either is the other's neighbour."""
    out = []
    for pos in positions:
        mask = neighbour_mask(pos)
        out.append(np.argwhere(np.triu(mask | mask.T, 1)))
    return out


def load_trace(trace_path: str, instances_path: str, index: int = 0) -> Run:
    """A `Run` from a `dhc-eval --trace` file and the test set it was evaluated on."""
    if index < 0:
        raise RenderError(f"--index must be >= 0, got {index}")
    try:
        instances = load_npz(instances_path, index + 1)
    except InstanceError as exc:
        raise RenderError(str(exc)) from None
    if index >= len(instances):
        raise RenderError(f"{instances_path}: has {len(instances)} instances, no index {index}")
    inst = instances[index]
    try:
        data = open_npz(trace_path)
    except InstanceError as exc:
        raise RenderError(str(exc)) from None
    key = f"positions_{index}"
    with data:
        if key not in data.files:
            found = sorted(k for k in data.files if k.startswith("positions_"))
            raise RenderError(
                f"{trace_path}: no key '{key}'; trace holds {found[:8]}{' ...' if len(found) > 8 else ''}"
            )
        positions = data[key]
        goal_key = f"goals_{index}"  # a lifelong run's goals per tick
        goal_trace = data[goal_key].astype(np.int64) if goal_key in data.files else None
    n = inst.num_agents
    if positions.ndim != 3 or positions.shape[1:] != (n, 2) or positions.shape[0] < 1:
        raise RenderError(f"{trace_path}: '{key}' has shape {positions.shape}, expected (T+1, {n}, 2) for {inst.name}")
    if not np.issubdtype(positions.dtype, np.integer):
        raise RenderError(f"{trace_path}: '{key}' must hold integers, got {positions.dtype}")
    if not np.array_equal(positions[0], inst.starts):
        raise RenderError(
            f"{trace_path}: '{key}' does not start at the starts of {inst.name}; wrong --instances or --index?"
        )
    positions = positions.astype(np.int64)
    if goal_trace is not None and goal_trace.shape != positions.shape:
        raise RenderError(f"{trace_path}: '{goal_key}' has shape {goal_trace.shape}, expected {positions.shape}")
    return Run(inst.grid, inst.goals, positions, neighbour_links(positions), inst.name, goal_trace).validate()


def agent_colours(n: int) -> np.ndarray:
    """`(n, 3)` uint8 colours by id: `sim_world.palette.agent_palette`, the one palette of
    the GIFs, the RViz/Foxglove markers and the terminal view."""
    return agent_palette(n)


# Many parameters on purpose: one pass over the recording, topic by topic.
def load_recording(path: str, episode: int | None = None) -> Run:  # noqa: PLR0915
    """A `Run` of one episode (default: the first) of an MCAP recording of the world's topics.

    Needs /dhc/map, /dhc/episode and /dhc/status; every tick 0..T of the episode must have a
    status (a recorder that joined late or dropped one is refused, naming the missing ticks).
    The goals of a tick are the last /dhc/viz/goals before its status (the world sends them
    first), so a lifelong run's moving goals are drawn where they were."""
    from geometry_msgs.msg import PoseArray
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from nav_msgs.msg import OccupancyGrid
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Int32MultiArray, String

    from dhc_msgs_py import codecs, topics, values
    from dhc_msgs_py.auth import strip_tag
    from sim_world.node.visualization import decode_pose_array

    wanted = {topics.MAP: OccupancyGrid, topics.EPISODE: Int32MultiArray, topics.STATUS: Int32MultiArray}
    wanted[topics.RESULT] = String
    wanted[topics.VIZ_GOALS] = PoseArray

    def project_name(name: str) -> str | None:
        # `/dhc/map`, or `/sim2/dhc/map` from a run under a namespace: the relative name it was published as.
        return next((rel for rel in wanted if name == rel or name.endswith("/" + rel)), None)

    maps: dict[int, np.ndarray] = {}
    episodes: dict[int, values.EpisodeInfo] = {}
    positions: dict[int, dict[int, np.ndarray]] = {}  # episode -> tick -> (n, 2)
    goals_at: dict[int, dict[int, np.ndarray]] = {}  # episode -> tick -> (n, 2), from the viz goals
    latest_goals: np.ndarray | None = None
    names: dict[int, str] = {}
    try:
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                name = project_name(channel.topic)
                if name is None:
                    continue
                try:
                    msg = deserialize_message(message.data, wanted[name])
                    if name == topics.MAP:
                        grid = codecs.decode_map(msg)
                        maps[values.map_crc32(grid)] = grid
                    elif name == topics.EPISODE:
                        strip_tag(msg)  # recorded from a keyed run: drawn, not verified
                        info = codecs.decode_episode(msg)
                        episodes[info.episode] = info
                    elif name == topics.STATUS:
                        s = codecs.decode_status(msg)
                        positions.setdefault(s.episode, {})[s.tick] = s.positions
                        if latest_goals is not None:
                            goals_at.setdefault(s.episode, {})[s.tick] = latest_goals
                    elif name == topics.VIZ_GOALS:
                        latest_goals = decode_pose_array(msg)
                    else:
                        r = codecs.decode_result(msg)
                        names[int(r.get("episode", -1))] = str(r.get("instance", ""))
                except values.MessageError as exc:
                    raise RenderError(f"{path}: a message on {channel.topic} is malformed: {exc}") from None
    except FileNotFoundError:
        raise RenderError(f"{path}: no such file") from None
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise RenderError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None
    if not positions:
        raise RenderError(f"{path}: no messages on {topics.resolve(topics.STATUS)}; was it recorded?")
    e = min(positions) if episode is None else episode
    if e not in positions:
        raise RenderError(f"{path}: no episode {e}; the recording has episodes {sorted(positions)}")
    info = episodes.get(e)
    if info is None:
        raise RenderError(f"{path}: no announcement of episode {e} on {topics.resolve(topics.EPISODE)}")
    grid = maps.get(info.map_crc32)
    if grid is None:
        raise RenderError(
            f"{path}: no map on {topics.resolve(topics.MAP)} matching episode {e} (crc32 {info.map_crc32:08x})"
        )
    ticks = positions[e]
    last = max(ticks)
    missing = [t for t in range(last + 1) if t not in ticks]
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise RenderError(f"{path}: episode {e} has no {topics.resolve(topics.STATUS)} for ticks {shown} of 0..{last}")
    pos = np.stack([ticks[t] for t in range(last + 1)]).astype(np.int64)
    if pos.shape[1] != info.num_agents:
        raise RenderError(f"{path}: episode {e} status has {pos.shape[1]} agents, its announcement {info.num_agents}")
    name = names.get(e) or f"{os.path.basename(path)} episode {e}"
    # A tick with no viz goals before its status (a recorder's latched copy can come after the first
    # status) keeps the goals it had: the announced ones at the start.
    seen, held, rows = goals_at.get(e, {}), info.goals.astype(np.int64), []
    for t in range(last + 1):
        g = seen.get(t)
        held = g if g is not None and g.shape == info.goals.shape else held
        rows.append(held)
    trace = np.stack(rows).astype(np.int64)
    if (trace == info.goals).all():
        trace = None  # goals that never moved: a one-shot episode
    return Run(grid, info.goals.astype(np.int64), pos, neighbour_links(pos), name, trace).validate()


def auto_cell(shape: tuple[int, int]) -> int:
    """Cell size in pixels so the map's longer side is about `TARGET_PX`."""
    return int(np.clip(TARGET_PX // max(shape), MIN_CELL, MAX_CELL))


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType: the fixed bitmap font, still legible
        return ImageFont.load_default()


def _blend(rgb, towards, amount: float) -> tuple[int, int, int]:
    return tuple(round(a + (b - a) * amount) for a, b in zip(rgb, towards, strict=True))


class Renderer:
    """Draws frames of one `Run`. The map, grid lines and goals are drawn once."""

    def __init__(self, run: Run, cell: int | None = None, tail: int | None = None):
        self.run = run.validate()
        self.cell = c = int(cell) if cell is not None else auto_cell(run.grid.shape)
        if c < 2:
            raise RenderError(f"--cell must be >= 2 pixels, got {c}")
        self.tail = tail
        h, w = run.grid.shape
        self.font = _font(max(11, min(18, (w * c) // 45)))
        self.title_h = self.font.getbbox("Ag0")[3] + 10
        # Even width and height: video encoders need them, and it costs at most a pixel.
        self.size = (w * c + (w * c) % 2, h * c + self.title_h + (h * c + self.title_h) % 2)
        n = run.num_agents
        self.colours = [tuple(int(v) for v in col) for col in agent_colours(n)]
        self.tints = [_blend(col, (255, 255, 255), 0.45) for col in self.colours]
        self.id_font = _font(max(8, int(c * 0.5))) if c >= ID_MIN_CELL else None
        self.id_text = [(0, 0, 0) if sum(col) > 420 else (255, 255, 255) for col in self.colours]
        self.radius = max(1.0, c * 0.36)
        self.path_w = max(1, round(c / 9))
        self.goal_w = max(1, round(c / 9))
        self.link_w = max(1, round(c / 14))
        self.palette = self._palette()
        self.background = self._background()

    # Pixel centre of cells, (x, y) in image coordinates.
    def _centres(self, cells: np.ndarray) -> np.ndarray:
        c = self.cell
        return np.stack([cells[..., 1] * c + c / 2, cells[..., 0] * c + c / 2 + self.title_h], axis=-1)

    def _goal_box(self, goal) -> list[float]:
        c, inset = self.cell, max(1, round(self.cell * 0.08))
        x0, y0 = goal[1] * c + inset, goal[0] * c + self.title_h + inset
        return [x0, y0, x0 + c - 1 - 2 * inset, y0 + c - 1 - 2 * inset]

    def _background(self) -> Image.Image:
        grid, c = self.run.grid, self.cell
        h, w = grid.shape
        cells = np.where(grid[..., None].astype(bool), np.array(OBSTACLE, np.uint8), np.array(FREE, np.uint8))
        img = np.full((self.size[1], self.size[0], 3), 255, dtype=np.uint8)
        body = np.repeat(np.repeat(cells, c, axis=0), c, axis=1)
        if c >= 6:  # grid lines help count cells; at small sizes they would drown the map
            free = ~np.repeat(np.repeat(grid.astype(bool), c, axis=0), c, axis=1)
            edge = np.zeros((h * c, w * c), dtype=bool)
            edge[c - 1 :: c, :] = True
            edge[:, c - 1 :: c] = True
            body[edge & free] = GRID_LINE
        img[self.title_h : self.title_h + h * c, : w * c] = body
        image = Image.fromarray(img, "RGB")
        draw = ImageDraw.Draw(image)
        if self.run.goal_trace is None:  # a lifelong run's goals move: drawn per frame
            for i, goal in enumerate(self.run.goals):
                draw.rectangle(self._goal_box(goal), outline=self.colours[i], width=self.goal_w)
        return image

    def _palette(self) -> Image.Image | None:
        """A fixed GIF palette of every colour a frame uses (greys for anti-aliased text).

        One palette for all frames keeps colours steady across the animation and lets the
        GIF encoder store only what changed; beyond 256 colours frames fall back to Pillow's
        adaptive palette."""
        greys = [(v, v, v) for v in range(0, 256, 17)]
        fixed = [FREE, GRID_LINE, OBSTACLE, LINK, TITLE_BG, TEXT, OUTLINE, *greys]
        cols = list(dict.fromkeys(fixed + self.colours + self.tints))
        if len(cols) > 256:
            return None
        flat = [v for col in cols for v in col] + [0] * (3 * (256 - len(cols)))
        pal = Image.new("P", (1, 1))
        pal.putpalette(flat)
        return pal

    def frame(self, t: int) -> Image.Image:
        """The RGB image of tick `t` (0..T)."""
        run = self.run
        if not 0 <= t <= run.ticks:
            raise RenderError(f"{run.name}: no tick {t}; the run has ticks 0..{run.ticks}")
        image = self.background.copy()
        draw = ImageDraw.Draw(image)
        pos = run.positions[t]
        if run.goal_trace is None:
            reached = run.goals
        else:  # lifelong: the current goals, and filled, the ones reached this tick (already replaced)
            for i, goal in enumerate(run.goal_trace[t]):
                draw.rectangle(self._goal_box(goal), outline=self.colours[i], width=self.goal_w)
            reached = run.goal_trace[max(t - 1, 0)]
        on_goal = (pos == reached).all(axis=1) if run.goal_trace is None or t > 0 else np.zeros(len(pos), bool)
        for i in np.flatnonzero(on_goal):
            box = self._goal_box(reached[i])
            draw.rectangle(box, fill=self.tints[i], outline=self.colours[i], width=self.goal_w)
        start = 0 if self.tail is None else max(0, t - self.tail)
        if t > start:
            path = self._centres(run.positions[start : t + 1])
            for i in range(run.num_agents):
                pts = path[:, i]
                # Only the cells where the agent moved: a long wait would otherwise add no-op points.
                keep = np.ones(len(pts), dtype=bool)
                keep[1:] = (pts[1:] != pts[:-1]).any(axis=1)
                pts = pts[keep]
                if len(pts) > 1:
                    draw.line([tuple(p) for p in pts.tolist()], fill=self.colours[i], width=self.path_w, joint="curve")
        centres = self._centres(pos)
        for i, j in np.asarray(run.links[t]).reshape(-1, 2).tolist():
            draw.line([tuple(centres[i]), tuple(centres[j])], fill=LINK, width=self.link_w)
        r = self.radius
        outline_w = max(1, round(self.cell / 16))
        for i, (x, y) in enumerate(centres.tolist()):
            draw.ellipse([x - r, y - r, x + r, y + r], fill=self.colours[i], outline=OUTLINE, width=outline_w)
            if self.id_font is not None:
                draw.text((x, y), str(i), fill=self.id_text[i], font=self.id_font, anchor="mm")
        done = int(on_goal.sum())
        if run.goal_trace is not None:
            arrived = (run.positions[1 : t + 1] == run.goal_trace[:t]).all(axis=-1).sum()
            title = f"{run.name}   tick {t}/{run.ticks}   goals reached {int(arrived)}"
        else:
            title = f"{run.name}   tick {t}/{run.ticks}   on goal {done}/{run.num_agents}"
        if done == run.num_agents and run.goal_trace is None:
            title += "   solved"
        draw.text((6, self.title_h // 2), title, fill=TEXT, font=self.font, anchor="lm")
        return image

    def frames(self) -> Iterator[Image.Image]:
        for t in range(self.run.ticks + 1):
            yield self.frame(t)

    def to_palette(self, image: Image.Image) -> Image.Image:
        if self.palette is None:
            return image.convert("P", palette=Image.Palette.ADAPTIVE)
        return image.quantize(palette=self.palette, dither=Image.Dither.NONE)


def mp4_available() -> bool:
    """Whether imageio's ffmpeg plugin (the `imageio-ffmpeg` package, which bundles ffmpeg) is installed."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def check_animation_path(path: str) -> str:
    """The animation type of `path` ('.gif' or '.mp4'); raise `RenderError` if it cannot be written here."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise RenderError(f"{path}: unknown animation type '{ext}'; use .gif or .mp4")
    if ext == ".mp4" and not mp4_available():
        raise RenderError(
            f"{path}: writing MP4 needs imageio's ffmpeg plugin (pip install imageio-ffmpeg), "
            "which is not installed; write a GIF instead (--out run.gif)"
        )
    return ext


def write_animation(renderer: Renderer, path: str, fps: float = 8.0) -> int:
    """Write every frame to `path` (.gif, or .mp4 where ffmpeg is available); return the frame count."""
    ext = check_animation_path(path)
    if fps <= 0:
        raise RenderError(f"--fps must be > 0, got {fps}")
    if ext == ".gif":
        frames = [renderer.to_palette(f) for f in renderer.frames()]
        # GIF delays are in hundredths of a second: 20 ms is the shortest most viewers honour.
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=max(20, round(1000 / fps)), loop=0)
        return len(frames)
    import imageio.v2 as imageio

    count = 0
    # Frame sides are even (see Renderer.size), so no rescaling to the encoder's 16-pixel blocks.
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=2, pixelformat="yuv420p") as writer:
        for f in renderer.frames():
            writer.append_data(np.asarray(f))
            count += 1
    return count


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dhc-render", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "trace", metavar="TRACE.npz|RUN.mcap", help="trace written by dhc-eval --trace, or a dhc-record recording"
    )
    p.add_argument("--instances", metavar="SET.npz", help="the test set the trace was run on (traces only)")
    p.add_argument("--index", type=int, default=0, help="instance index in the set and the trace (default 0)")
    p.add_argument("--episode", type=int, help="episode of a recording (default: its first)")
    p.add_argument("--out", metavar="run.gif|run.mp4", help="animation to write (default TRACE_<index>.gif)")
    p.add_argument("--png", metavar="final.png", help="also write the final state as a PNG")
    p.add_argument("--fps", type=float, default=8.0, help="animation frames per second (default 8)")
    p.add_argument("--cell", type=int, help=f"cell size in pixels (default: map side ~{TARGET_PX} px)")
    p.add_argument("--tail", type=int, metavar="N", help="draw only the last N ticks of each path (default: all)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.tail is not None and args.tail < 1:
        raise UsageExit("dhc-render: --tail must be >= 1")
    recording = args.trace.lower().endswith(".mcap")
    if not recording and not args.instances:
        raise UsageExit("dhc-render: a trace needs --instances SET.npz (the test set it was run on)")
    suffix = ("" if args.episode is None else args.episode) if recording else args.index
    out = args.out or f"{os.path.splitext(args.trace)[0]}{f'_{suffix}' if suffix != '' else ''}.gif"
    try:
        check_animation_path(out)  # before any loading or drawing
        run = (
            load_recording(args.trace, args.episode)
            if recording
            else load_trace(args.trace, args.instances, args.index)
        )
        renderer = Renderer(run, args.cell, args.tail)
        t0 = time.perf_counter()
        count = write_animation(renderer, out, args.fps)
        print(f"{out}: {count} frames, {renderer.size[0]}x{renderer.size[1]} px, {time.perf_counter() - t0:.1f} s")
        if args.png:
            renderer.frame(run.ticks).save(args.png)
            print(f"{args.png}: final state, tick {run.ticks}")
    except RenderError as exc:
        raise UsageExit(f"dhc-render: {exc}") from None  # one line, exit code 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
