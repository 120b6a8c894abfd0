"""Visualisation messages: built from a World, decoded, checked against its state; and a real
world process that publishes them (no agents: it times them out, so a run takes seconds)."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseArray
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from dhc_msgs_py import codecs, qos, topics, values
from sim_world.instances import make_instance, save_npz
from sim_world.node.visualization import (
    MarkerSet,
    agent_palette,
    decode_links,
    decode_pose_array,
    links,
    marker_array,
    pose_array,
)
from sim_world.sensing import neighbour_mask
from sim_world.world import World

# Agents 0, 1, 2 close together, 3 apart: by the spec's rule (2 nearest, Chebyshev <= 4)
# 0 -> {1, 2}, 1 -> {0, 2}, 2 -> {1, 0}, 3 -> {2} (1 is at Chebyshev 5), so four links.
STARTS = [(1, 1), (1, 2), (2, 4), (6, 7)]
GOALS = [(5, 1), (0, 0), (7, 0), (2, 2)]
EXPECTED_LINKS = {(0, 1), (0, 2), (1, 2), (2, 3)}


def _instance():
    grid = np.zeros((8, 9), dtype=np.uint8)  # not square, so rows and columns cannot be swapped unnoticed
    grid[3, 3] = grid[4, 5] = grid[0, 8] = 1
    return make_instance(grid, STARTS, GOALS, "viz")


def _pairs_of(msg: MarkerArray, positions: np.ndarray) -> set[tuple[int, int]]:
    """Agent-id pairs of the links LINE_LIST, mapping each endpoint cell back to its agent."""
    where = {tuple(p): i for i, p in enumerate(np.asarray(positions).tolist())}
    out = set()
    for a, b in decode_links(msg).tolist():
        i, j = where[tuple(a)], where[tuple(b)]
        out.add((min(i, j), max(i, j)))
    return out


def _by_ns(msg: MarkerArray, ns: str) -> dict[int, Marker]:
    return {m.id: m for m in msg.markers if m.ns == ns}


def test_poses_at_cell_centres_and_in_the_occupancy_grid_cell():
    world = World(_instance())
    world.step(np.array([2, 0, 4, 3]))  # move some agents, so positions differ from the starts
    stamp = codecs.encode_map(world.grid).header.stamp
    msg = deserialize_message(serialize_message(pose_array(world.positions, stamp)), PoseArray)  # real CDR
    assert msg.header.frame_id == "map"
    np.testing.assert_array_equal(decode_pose_array(msg), world.positions)
    grid_msg = codecs.encode_map(world.grid)
    info = grid_msg.info
    for (row, col), p in zip(world.positions.tolist(), msg.poses, strict=True):
        assert (p.position.x, p.position.y, p.position.z) == (col + 0.5, row + 0.5, 0.0)
        assert p.orientation.w == 1.0
        # The OccupancyGrid cell under the pose, by the standard rule (origin, resolution, row-major by y):
        ix = int((p.position.x - info.origin.position.x) // info.resolution)
        iy = int((p.position.y - info.origin.position.y) // info.resolution)
        assert (iy, ix) == (row, col)
        assert grid_msg.data[iy * info.width + ix] == 0  # agents stand on free cells
    goals = decode_pose_array(pose_array(world.goals))
    np.testing.assert_array_equal(goals, GOALS)


def test_marker_array_against_the_world():
    world = World(_instance())
    pairs = links(world.positions)
    assert {tuple(p) for p in pairs.tolist()} == EXPECTED_LINKS
    raw = marker_array(world.positions, world.goals, pairs, codecs.encode_map(world.grid).header.stamp, clear=True)
    msg = deserialize_message(serialize_message(raw), MarkerArray)
    assert msg.markers[0].action == Marker.DELETEALL
    assert all(m.header.frame_id == "map" for m in msg.markers)
    palette = agent_palette(4)
    agents, goals, ids = _by_ns(msg, "agents"), _by_ns(msg, "goals"), _by_ns(msg, "ids")
    assert sorted(agents) == sorted(goals) == sorted(ids) == [0, 1, 2, 3]
    for i in range(4):
        a, g, t = agents[i], goals[i], ids[i]
        assert a.type == Marker.CYLINDER and g.type == Marker.CUBE and t.type == Marker.TEXT_VIEW_FACING
        r, c = world.positions[i]
        gr, gc = world.goals[i]
        assert (a.pose.position.x, a.pose.position.y) == (c + 0.5, r + 0.5)
        assert (t.pose.position.x, t.pose.position.y) == (c + 0.5, r + 0.5) and t.text == str(i)
        assert (g.pose.position.x, g.pose.position.y) == (gc + 0.5, gr + 0.5)
        rgb = tuple(round(v * 255) for v in (a.color.r, a.color.g, a.color.b))
        assert rgb == tuple(int(v) for v in palette[i]) and a.color.a == 1.0
        assert (g.color.r, g.color.g, g.color.b) == (a.color.r, a.color.g, a.color.b)
    (line,) = _by_ns(msg, "links").values()
    assert line.type == Marker.LINE_LIST and line.action == Marker.ADD and len(line.points) == 2 * len(pairs)
    assert _pairs_of(msg, world.positions) == EXPECTED_LINKS


def test_links_follow_the_neighbour_rule_as_agents_move():
    world = World(_instance())
    markers = MarkerSet(4)
    rng = np.random.default_rng(0)
    for _ in range(12):
        mask = neighbour_mask(world.positions)
        expected = {(i, j) for i in range(4) for j in range(i + 1, 4) if mask[i, j] or mask[j, i]}
        msg = markers.build(world.positions, None, links(world.positions))
        assert _pairs_of(msg, world.positions) == expected
        np.testing.assert_array_equal(
            [(m.pose.position.y - 0.5, m.pose.position.x - 0.5) for m in _by_ns(msg, "agents").values()],
            world.positions,
        )
        assert not _by_ns(msg, "goals") and msg.markers[0].action != Marker.DELETEALL
        world.step(rng.integers(0, 5, size=4))


def test_no_exchange_deletes_the_links_and_shapes_are_checked():
    world = World(_instance())
    msg = marker_array(world.positions, world.goals, None)
    (line,) = _by_ns(msg, "links").values()
    assert line.action == Marker.DELETE and len(decode_links(msg)) == 0
    with pytest.raises(ValueError, match="positions"):
        MarkerSet(3).build(world.positions, None, None)
    with pytest.raises(ValueError, match="goals"):
        MarkerSet(4).build(world.positions, world.goals[:2], None)


def test_palette_is_stable_and_distinct():
    a, b = agent_palette(64), agent_palette(80)
    np.testing.assert_array_equal(a, b[:64])
    assert len({tuple(c) for c in a.tolist()}) == 64


def test_world_process_publishes_viz_topics(tmp_path, ros_context):
    """A real dhc-world (no agents join: every tick times out, nobody moves) publishes poses,
    goals and markers in `map` that match its instance."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Int32MultiArray

    inst = _instance()
    path = tmp_path / "viz.npz"
    save_npz(path, [inst])
    node = Node("viz_test", context=ros_context)
    got: dict[str, list] = {"agents": [], "goals": [], "markers": [], "status": []}
    node.create_subscription(PoseArray, topics.VIZ_AGENTS, got["agents"].append, qos.STATUS)
    node.create_subscription(PoseArray, topics.VIZ_GOALS, got["goals"].append, qos.LATCHED)
    node.create_subscription(MarkerArray, topics.VIZ_MARKERS, got["markers"].append, qos.STATUS)
    node.create_subscription(Int32MultiArray, topics.STATUS, got["status"].append, qos.STATUS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    cmd = [sys.executable, "-m", "sim_world.node.world_node", "--ros-args", "-p", f"instances:={path}"]
    # observers:=1 holds tick 0 until this test's status subscription is matched: discovery of a
    # new process can take seconds, and a tick published before that would never arrive here.
    cmd += ["-p", "max_steps:=3", "-p", "join_timeout:=6.0", "-p", "action_timeout:=0.3", "-p", "progress:=false"]
    cmd += ["-p", "observers:=1"]
    world = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + 60
        while world.poll() is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(10):
            executor.spin_once(timeout_sec=0.05)
        out = world.communicate(timeout=10)[0].decode(errors="replace")
    finally:
        if world.poll() is None:
            world.kill()
            world.wait()
        executor.shutdown()
        node.destroy_node()
    assert world.returncode == 0, out
    statuses = [codecs.decode_status(m) for m in got["status"]]
    running = [s for s in statuses if s.state == values.STATE_RUNNING]
    assert [s.tick for s in running] == [0, 1, 2], out
    assert got["goals"] and got["agents"] and got["markers"]
    headers = [m.header for m in got["goals"] + got["agents"]]
    headers += [m.header for arr in got["markers"] for m in arr.markers]
    assert all(h.frame_id == "map" and h.stamp.sec > 0 for h in headers)
    np.testing.assert_array_equal(decode_pose_array(got["goals"][-1]), GOALS)
    for msg in got["agents"]:
        np.testing.assert_array_equal(decode_pose_array(msg), STARTS)  # nobody moved
    assert got["markers"][0].markers[0].action == Marker.DELETEALL  # the episode's first array
    assert all(m.action != Marker.DELETEALL for arr in got["markers"][1:] for m in arr.markers)
    with_links = [arr for arr in got["markers"] if len(decode_links(arr))]
    assert len(with_links) >= 3  # one per running tick
    for arr in with_links:
        assert _pairs_of(arr, np.array(STARTS)) == EXPECTED_LINKS
