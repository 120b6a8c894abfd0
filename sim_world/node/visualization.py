"""The world's state as standard visualisation messages, for RViz2 and Foxglove.

Everything is in the `map` frame of the world's `nav_msgs/OccupancyGrid` (see
`dhc_msgs_py.codecs.encode_map`: origin (0, 0), 1 m cells, cell (row, col) spans
x in [col, col + 1), y in [row, row + 1)). A pose sits at the centre of its cell:

    x = col + 0.5,  y = row + 0.5,  z = 0,  identity orientation

so an agent drawn at its pose lands in the middle of the grid square the OccupancyGrid
shows for (row, col). (RViz's y axis points up, so row 0 is at the bottom there, while
`dhc-render` and `dhc-launch --view` draw row 0 at the top, as the arrays print.)

Messages, one set per world status (each tick):
- agents: `geometry_msgs/PoseArray`, `poses[i]` = agent i;
- goals: `geometry_msgs/PoseArray`, `poses[i]` = agent i's goal;
- markers: `visualization_msgs/MarkerArray` with, per agent i, a cylinder (ns "agents",
  id i) in the agent's colour, a flat cube on its goal in the same colour (ns "goals",
  id i) and its id as text (ns "ids", id i); and one LINE_LIST (ns "links", id 0) with a
  segment for each pair of agents that exchanged messages this tick: the spec's neighbour
  relation (`sim_world.sensing.neighbour_mask`, either direction) of the positions the
  agents sensed. Ticks without an exchange (joining, episode done) send DELETE for it:
  RViz warns on an empty LINE_LIST. The first array of an episode starts with DELETEALL,
  so a viewer drops the previous episode's markers.

The functions here are pure (state in, messages out); `VizPublisher` is the thin part a
node owns. Colours come from `sim_world.palette`, as in `dhc-render` and the terminal view.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseArray
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from dhc_msgs_py.codecs import MAP_FRAME
from sim_world.palette import agent_palette
from sim_world.sensing import neighbour_mask

AGENT_HEIGHT = 0.5  # cylinder height (m); its centre sits at half of it
AGENT_DIAMETER = 0.8
GOAL_SIDE = 0.7
GOAL_HEIGHT = 0.05
TEXT_HEIGHT = 0.45
LINK_WIDTH = 0.06
LINK_Z = 0.3
LINK_RGBA = (0.59, 0.63, 0.77, 0.9)  # the GIF's faint blue-grey
MARKER_NAMESPACES = ("agents", "goals", "ids", "links")


def cell_centre(row: int, col: int) -> tuple[float, float]:
    """`(x, y)` in the map frame of the centre of cell (row, col)."""
    return float(col) + 0.5, float(row) + 0.5


def cell_of(x: float, y: float) -> tuple[int, int]:
    """`(row, col)` of the cell holding map point (x, y): the inverse of `cell_centre`."""
    return int(np.floor(y)), int(np.floor(x))


def links(positions: np.ndarray) -> np.ndarray:
    """`(m, 2)` int64 pairs (i, j), i < j, where j is i's neighbour or i is j's, by the spec's rule."""
    mask = neighbour_mask(np.asarray(positions, dtype=np.int64).reshape(-1, 2))
    return np.argwhere(np.triu(mask | mask.T, 1)).astype(np.int64)


def _header(stamp) -> Header:
    h = Header(frame_id=MAP_FRAME)
    if stamp is not None:
        h.stamp = stamp
    return h


def _pose(row: int, col: int, z: float = 0.0) -> Pose:
    p = Pose()
    p.position.x, p.position.y = cell_centre(row, col)
    p.position.z = z
    p.orientation.w = 1.0
    return p


def pose_array(cells: np.ndarray, stamp=None) -> PoseArray:
    """`PoseArray` in `map` with `poses[i]` at the centre of `cells[i]` (row, col)."""
    msg = PoseArray(header=_header(stamp))
    msg.poses = [_pose(r, c) for r, c in np.asarray(cells, dtype=np.int64).reshape(-1, 2).tolist()]
    return msg


def decode_pose_array(msg: PoseArray) -> np.ndarray:
    """`(n, 2)` int64 cells (row, col) of a pose array built by `pose_array`."""
    return np.array([cell_of(p.position.x, p.position.y) for p in msg.poses], dtype=np.int64).reshape(-1, 2)


def _rgba(rgb, alpha: float = 1.0) -> ColorRGBA:
    r, g, b = (float(v) / 255.0 for v in rgb)
    return ColorRGBA(r=r, g=g, b=b, a=float(alpha))


class MarkerSet:
    """Reusable markers of n agents, updated in place each tick.

    Building ~200 rclpy `Marker`s from scratch costs ~20 ms at 64 agents; updating kept
    ones costs well under a millisecond. The array `build` returns holds the kept objects:
    publish (serialize) it before the next call."""

    def __init__(self, num_agents: int):
        self.num_agents = n = int(num_agents)
        palette = agent_palette(n)
        self._delete_all = Marker(action=Marker.DELETEALL)
        self._agents, self._goals, self._ids = [], [], []
        for i in range(n):
            agent = Marker(ns="agents", id=i, type=Marker.CYLINDER, action=Marker.ADD)
            agent.scale.x = agent.scale.y = AGENT_DIAMETER
            agent.scale.z = AGENT_HEIGHT
            agent.color = _rgba(palette[i])
            agent.pose.orientation.w = 1.0
            goal = Marker(ns="goals", id=i, type=Marker.CUBE, action=Marker.ADD)
            goal.scale.x = goal.scale.y = GOAL_SIDE
            goal.scale.z = GOAL_HEIGHT
            goal.color = _rgba(palette[i], 0.6)
            goal.pose.orientation.w = 1.0
            goal.pose.position.z = GOAL_HEIGHT / 2
            text = Marker(ns="ids", id=i, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, text=str(i))
            text.scale.z = TEXT_HEIGHT
            text.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
            text.pose.orientation.w = 1.0
            self._agents.append(agent)
            self._goals.append(goal)
            self._ids.append(text)
        self._links = Marker(ns="links", id=0, type=Marker.LINE_LIST)
        self._links.pose.orientation.w = 1.0
        self._links.scale.x = LINK_WIDTH
        self._links.color = ColorRGBA(r=LINK_RGBA[0], g=LINK_RGBA[1], b=LINK_RGBA[2], a=LINK_RGBA[3])

    def build(
        self,
        positions: np.ndarray,
        goals: np.ndarray | None,
        pairs: np.ndarray | None,
        stamp=None,
        clear: bool = False,
    ) -> MarkerArray:
        """The markers of one tick (see the module docstring). `goals` None leaves the goal
        cubes out (viewers keep the last ones); `pairs` None: no exchange this tick; `clear`:
        start with DELETEALL (the first array of an episode)."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
        if len(pos) != self.num_agents:
            raise ValueError(f"positions {pos.shape}: expected ({self.num_agents}, 2)")
        header = _header(stamp)
        out: list[Marker] = []
        if clear:
            self._delete_all.header = header
            out.append(self._delete_all)
        xy = pos[:, ::-1] + 0.5  # (x, y) = (col + 0.5, row + 0.5), see cell_centre
        for i, (x, y) in enumerate(xy.tolist()):
            agent, text = self._agents[i], self._ids[i]
            agent.header = text.header = header
            agent.pose.position.x = text.pose.position.x = x
            agent.pose.position.y = text.pose.position.y = y
            agent.pose.position.z = AGENT_HEIGHT / 2
            text.pose.position.z = AGENT_HEIGHT + 0.3
            out += [agent, text]
        if goals is not None:
            gls = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
            if gls.shape != pos.shape:
                raise ValueError(f"goals {gls.shape} and positions {pos.shape} must both be (n, 2)")
            for goal, (gx, gy) in zip(self._goals, (gls[:, ::-1] + 0.5).tolist(), strict=True):
                goal.header = header
                goal.pose.position.x, goal.pose.position.y = gx, gy
                out.append(goal)
        line = self._links
        line.header = header
        segs = np.zeros((0, 2), dtype=np.int64) if pairs is None else np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if len(segs):
            line.action = Marker.ADD
            ends = xy[segs.reshape(-1)]
            line.points = [Point(x=x, y=y, z=LINK_Z) for x, y in ends.tolist()]
        else:
            line.action = Marker.DELETE
            line.points = []
        out.append(line)
        return MarkerArray(markers=out)


def marker_array(
    positions: np.ndarray,
    goals: np.ndarray,
    pairs: np.ndarray | None,
    stamp=None,
    clear: bool = False,
) -> MarkerArray:
    """A fresh `MarkerSet(n).build(...)` with the goal cubes: the markers of one tick."""
    return MarkerSet(len(np.asarray(positions).reshape(-1, 2))).build(positions, goals, pairs, stamp, clear)


def decode_links(msg: MarkerArray) -> np.ndarray:
    """The links LINE_LIST as `(m, 2, 2)` int64 endpoint cells (row, col), empty when it is deleted."""
    for m in msg.markers:
        if m.ns == "links" and m.action == Marker.ADD:
            cells = [cell_of(p.x, p.y) for p in m.points]
            return np.array(cells, dtype=np.int64).reshape(-1, 2, 2)
    return np.zeros((0, 2, 2), dtype=np.int64)


class VizPublisher:
    """The three visualisation topics of a node. A message is built only while someone
    listens, so an unwatched run pays for the latched goals once per episode (and per goal change in
    lifelong mode) and nothing else."""

    GOALS_EVERY = 10  # ticks between re-sent goal cubes (a player seeking into a recording finds them)

    # Many parameters on purpose: three topics and their two QoS profiles.
    def __init__(self, node, agents_topic: str, goals_topic: str, markers_topic: str, tick_qos, latched_qos):  # noqa: PLR0913, PLR0917
        self.node = node
        self.pub_agents = node.create_publisher(PoseArray, agents_topic, tick_qos)
        # Latched so a viewer that starts mid-episode gets the goals at once.
        self.pub_goals = node.create_publisher(PoseArray, goals_topic, latched_qos)
        self.pub_markers = node.create_publisher(MarkerArray, markers_topic, tick_qos)
        self._markers: MarkerSet | None = None
        self._episode: int | None = None  # episode of the last goals / DELETEALL
        self._marker_episode: int | None = None
        self._marker_readers = 0
        self._goals_sent_at = 0
        self._goals: np.ndarray | None = None  # the goals last published (lifelong: they move)

    def publish(self, episode: int, tick: int, positions: np.ndarray, goals: np.ndarray, exchanged: bool) -> None:
        """One world status: `exchanged` when the agents message each other at these positions."""
        stamp = self.node.get_clock().now().to_msg()
        moved = self._goals is None or not np.array_equal(self._goals, goals)
        if self._episode != episode or moved:
            # Latched: once per episode and whenever a goal moves (lifelong), even unwatched.
            self.pub_goals.publish(pose_array(goals, stamp))
            self._episode = episode
            self._goals = np.array(goals, copy=True)
        if self.pub_agents.get_subscription_count():
            self.pub_agents.publish(pose_array(positions, stamp))
        readers = self.pub_markers.get_subscription_count()
        if readers:
            n = len(np.asarray(positions).reshape(-1, 2))
            if self._markers is None or self._markers.num_agents != n:
                self._markers = MarkerSet(n)
            clear = self._marker_episode != episode
            with_goals = (
                clear or moved or readers > self._marker_readers or tick - self._goals_sent_at >= self.GOALS_EVERY
            )
            if with_goals:
                self._goals_sent_at = tick
            self._marker_episode = episode
            pairs = links(positions) if exchanged else None
            self.pub_markers.publish(self._markers.build(positions, goals if with_goals else None, pairs, stamp, clear))
        self._marker_readers = readers
