"""Recording: schemas that decode real CDR, and one real `dhc-launch --record --view` run whose
recording is read back (every topic, every tick, every message the relay forwarded), rendered,
and whose terminal view drew every tick. One launch serves all three: ROS tests must stay short."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from core_helpers import exercised
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image
from rclpy.serialization import serialize_message

from dhc_msgs_py import codecs, qos, topics, values
from dhc_ros.tools.record import McapSink, main, message_definition, qos_yaml
from dhc_ros.tools.render import RenderError, load_recording
from dhc_ros.tools.render import main as render_main
from dhc_ros.tools.terminal_view import render_frame
from sim_world.instances import make_instance
from sim_world.node.results import read_results
from sim_world.node.visualization import links, marker_array, pose_array
from sim_world.node.world_core import WorldConfig, load_instances
from sim_world.node.world_node import RESULT_PREFIX

AGENTS, SIZE, SEED, STEPS = 3, 10, 5, 12  # the shipped model solves it in 10 ticks


def _read(path: str):
    """(channel, schema, decoded message) of every message, decoded with the file's own schemas."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch, schema, msg) for schema, ch, _raw, msg in reader.iter_decoded_messages()]


def _dims(msg) -> dict[str, int]:
    return {d.label: d.size for d in msg.layout.dim}


# ------------------------------------------------------------------ without a graph


def test_definitions_decode_real_cdr(tmp_path):
    """Each type's schema, written the way dhc-record writes it, decodes rclpy's own CDR bytes."""
    grid = np.zeros((4, 5), dtype=np.uint8)
    grid[1, 2] = 1
    inst = make_instance(grid, [(0, 0), (3, 4)], [(2, 2), (0, 4)])
    status = values.Status(0, 3, 10, 1, values.STATE_RUNNING, inst.starts)
    comm = values.CommMessage(0, 3, 2, 1, np.linspace(-1, 1, 6, dtype=np.float32))
    samples = {
        "/dhc/map": ("nav_msgs/msg/OccupancyGrid", codecs.encode_map(grid)),
        "/dhc/status": ("std_msgs/msg/Int32MultiArray", codecs.encode_status(status)),
        "/dhc/agent_1/comm": ("std_msgs/msg/Float32MultiArray", codecs.encode_comm(comm)),
        "/dhc/result": ("std_msgs/msg/String", codecs.encode_result({"episode": 0, "success": True})),
        "/dhc/viz/agents": ("geometry_msgs/msg/PoseArray", pose_array(inst.starts)),
        "/dhc/viz/markers": (
            "visualization_msgs/msg/MarkerArray",
            marker_array(inst.starts, inst.goals, links(inst.starts), clear=True),
        ),
    }
    path = str(tmp_path / "schemas.mcap")
    sink = McapSink(path)
    for k, (topic, (type_name, msg)) in enumerate(samples.items()):
        ch = sink.channel(topic, type_name, [qos.LATCHED])
        sink.write(ch, topic, serialize_message(msg), 1000 + k, 1000 + k)
    sink.close()
    got = {ch.topic: (schema.name, msg) for ch, schema, msg in _read(path)}
    assert {t: name for t, (name, _) in got.items()} == {t: name for t, (name, _) in samples.items()}
    np.testing.assert_array_equal(codecs.decode_map(got["/dhc/map"][1]), grid)
    s = codecs.decode_status(got["/dhc/status"][1])
    assert (s.episode, s.tick, s.state) == (0, 3, values.STATE_RUNNING)
    np.testing.assert_array_equal(s.positions, inst.starts)
    np.testing.assert_allclose(codecs.decode_comm(got["/dhc/agent_1/comm"][1]).vector, comm.vector)
    assert json.loads(got["/dhc/result"][1].data) == {"episode": 0, "success": True}
    poses = got["/dhc/viz/agents"][1]
    assert poses.header.frame_id == "map" and [(p.position.x, p.position.y) for p in poses.poses] == [
        (0.5, 0.5),
        (4.5, 3.5),
    ]
    markers = got["/dhc/viz/markers"][1].markers
    assert markers[0].action == 3 and {m.ns for m in markers[1:]} == {"agents", "goals", "ids", "links"}


def _write_episode(path: str, inst, trace, skip_tick: int | None = None, episode: int = 0) -> None:
    """A recording as dhc-record writes it, of world messages built here (map, episode, status)."""
    sink = McapSink(path)
    info = values.EpisodeInfo(episode, len(trace) - 1, values.map_crc32(inst.grid), inst.shape, inst.goals)
    msgs = [(topics.MAP, "nav_msgs/msg/OccupancyGrid", codecs.encode_map(inst.grid))]
    msgs.append((topics.EPISODE, "std_msgs/msg/Int32MultiArray", codecs.encode_episode(info)))
    for t, pos in enumerate(trace):
        if t != skip_tick:
            state = values.STATE_RUNNING if t < len(trace) - 1 else values.STATE_EPISODE_DONE
            status = values.Status(episode, t, len(trace) - 1, 0, state, pos)
            msgs.append((topics.STATUS, "std_msgs/msg/Int32MultiArray", codecs.encode_status(status)))
    for k, (topic, type_name, msg) in enumerate(msgs):
        sink.write(sink.channel(topic, type_name, [qos.STATUS]), topic, serialize_message(msg), k, k)
    sink.close()


def test_load_recording_refuses_gaps_and_other_files(tmp_path):
    grid = np.zeros((5, 5), dtype=np.uint8)
    inst = make_instance(grid, [(0, 0), (4, 4)], [(0, 2), (4, 2)])
    trace = np.array([[[0, 0], [4, 4]], [[0, 1], [4, 3]], [[0, 2], [4, 2]]])
    good, gap = str(tmp_path / "good.mcap"), str(tmp_path / "gap.mcap")
    _write_episode(good, inst, trace)
    run = load_recording(good)
    np.testing.assert_array_equal(run.positions, trace)
    assert len(run.links) == 3
    _write_episode(gap, inst, trace, skip_tick=1)
    with pytest.raises(RenderError, match=r"no /dhc/status for ticks 1 of 0..2"):
        load_recording(gap)
    with pytest.raises(RenderError, match="no episode 3; the recording has episodes \\[0\\]"):
        load_recording(good, 3)
    other = tmp_path / "other.mcap"
    other.write_bytes(b"not an mcap file at all")
    with pytest.raises(RenderError, match="not a readable MCAP recording"):
        load_recording(str(other))
    with pytest.raises(RenderError, match="no such file"):
        load_recording(str(tmp_path / "missing.mcap"))


def test_definition_text_and_qos_metadata():
    text = message_definition("visualization_msgs/msg/MarkerArray")
    sections = [line for line in text.splitlines() if line.startswith("MSG: ")]
    for dep in ("visualization_msgs/Marker", "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose"):
        assert f"MSG: {dep}" in sections
    assert len(sections) == len(set(sections))  # each dependency once
    assert f"\n{'=' * 80}\nMSG: visualization_msgs/Marker\n" in text
    with pytest.raises(Exception, match="no definition of std_msgs/msg/Nope"):
        message_definition("std_msgs/msg/Nope")
    (profile,) = yaml.safe_load(qos_yaml([qos.LATCHED]))
    assert profile["durability"] == "transient_local" and profile["reliability"] == "reliable"
    assert profile["history"] == "keep_last" and profile["depth"] == 1


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    assert main([str(tmp_path / "out.bag")]) == 2
    assert "must be a .mcap file" in capsys.readouterr().err
    assert main([str(tmp_path / "out.mcap"), "--topics", "/chatter"]) == 2
    assert "/chatter" in capsys.readouterr().err
    assert main([str(tmp_path / "out.mcap"), "--duration", "0"]) == 2


# ------------------------------------------------------------------ one real run


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """`dhc-launch --record --view` on a seeded 10x10 run with 3 agents in one process (the shipped model)."""
    tmp = tmp_path_factory.mktemp("recorded")
    mcap, result = str(tmp / "run.mcap"), str(tmp / "result.jsonl")
    cmd = [
        sys.executable,
        "-m",
        "dhc_ros.tools.launch",
        "--random-seed",
        str(SEED),
        "--agents",
        str(AGENTS),
    ]
    cmd += ["--size", str(SIZE), "--max-steps", str(STEPS), "--single-process", "--view", "--record", mcap]
    cmd += ["--result-path", result, "--log-dir", str(tmp / "logs")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    episode = read_results(result)["episodes"][0]
    (inst,) = load_instances(WorldConfig(random_seed=SEED, agents=AGENTS, size=SIZE))
    trace = np.asarray(episode["positions"], dtype=np.int64)
    # Preconditions of every check on this run: agents that move (each tick's frame and status differ
    # from the last), an agent with radio neighbours at some ticks and none at others (so the inbox
    # check tells a relay that forwards from one that sends every tick or never), a solved episode.
    seen = exercised([episode], [inst])
    assert seen["actions"] >= 3 and seen["solved"] == 1, seen
    assert all((trace[t + 1] != trace[t]).any() for t in range(len(trace) - 1))
    gap = np.abs(trace[:-1, :, None] - trace[:-1, None]).max(-1)
    heard = ((gap <= 4).sum(-1) > 1).sum(0)  # per agent: ticks with another agent in range
    assert ((heard > 0) & (heard < len(trace) - 1)).any(), heard
    return mcap, out.stdout, inst, trace, tmp


def test_recording_has_every_topic_and_tick(recorded_run):
    path, _, inst, trace, _ = recorded_run
    ticks = len(trace) - 1
    by_topic: dict[str, list] = {}
    schemas = {}
    for ch, schema, msg in _read(path):  # recorded by absolute name, compared by the relative one
        by_topic.setdefault(topics.relative(ch.topic), []).append(msg)
        schemas[topics.relative(ch.topic)] = schema.name
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {topics.relative(c.topic) for c in summary.channels.values()}
    expected = {topics.MAP, topics.EPISODE, topics.READY, topics.STATUS, topics.RESULT}
    expected |= {topics.VIZ_AGENTS, topics.VIZ_GOALS, topics.VIZ_MARKERS}
    expected |= {topics.agent_topic(i, k) for i in range(AGENTS) for k in topics.AGENT_KINDS}
    assert expected <= channels, f"missing {sorted(expected - channels)}"
    assert schemas[topics.VIZ_MARKERS] == "visualization_msgs/msg/MarkerArray"
    assert schemas[topics.MAP] == "nav_msgs/msg/OccupancyGrid"

    np.testing.assert_array_equal(codecs.decode_map(by_topic[topics.MAP][0]), inst.grid)
    np.testing.assert_array_equal(codecs.decode_episode(by_topic[topics.EPISODE][0]).goals, inst.goals)
    statuses = [codecs.decode_status(m) for m in by_topic[topics.STATUS]]
    assert sorted({s.tick for s in statuses}) == list(range(ticks + 1)), "a tick is missing in /dhc/status"
    for s in statuses:
        np.testing.assert_array_equal(s.positions, trace[s.tick])
    # (The world's first "joining" status may precede the recorder; tick 0 waits for it.)
    assert statuses[0].tick == 0 and statuses[-1].state == values.STATE_ALL_DONE

    # Every message of the run: per agent and tick one sensing, two comm rounds, one action; an
    # inbox sample for the ticks where another agent was within the relay's range (Chebyshev 4).
    for i in range(AGENTS):
        sensing = [_dims(m)["tick"] for m in by_topic[topics.sensing(i)]]
        action = [_dims(m)["tick"] for m in by_topic[topics.action(i)]]
        comm = Counter(_dims(m)["tick"] for m in by_topic[topics.comm(i)])
        assert sensing == action == list(range(ticks)), i
        assert comm == {t: 2 for t in range(ticks)}, i
        in_range = {t for t in range(ticks) if (np.abs(trace[t] - trace[t, i]).max(axis=1) <= 4).sum() > 1}
        inbox = {_dims(m)["tick"] for m in by_topic.get(topics.inbox(i), [])}
        assert inbox == in_range, i

    poses = by_topic[topics.VIZ_AGENTS]
    assert len(poses) == len(statuses)
    for p, s in zip(poses, statuses, strict=True):
        assert p.header.frame_id == "map"
        cells = [(int(q.position.y), int(q.position.x)) for q in p.poses]
        assert cells == [tuple(c) for c in s.positions.tolist()]
    markers = by_topic[topics.VIZ_MARKERS]
    assert markers[0].markers[0].action == 3  # DELETEALL opens the episode
    assert len(by_topic[topics.VIZ_GOALS]) >= 1


def test_an_independent_rosbag2_reader_decodes_the_recording(recorded_run):
    """rosbags (its own MCAP storage plugin and CDR decoder, types built from the schemas in the file)
    reads what ros2 bag would: every channel with the QoS it was offered, every message decoded."""
    from rosbags.highlevel import AnyReader

    def content(msg):  # a multi-array as plain values, whichever reader made it
        return [(d.label, d.size) for d in msg.layout.dim], [float(v) for v in msg.data]

    path = recorded_run[0]
    compared = (topics.STATUS, topics.comm(0))
    ours: dict[str, list] = {}
    for ch, _, msg in _read(path):
        name = topics.relative(ch.topic)
        ours.setdefault(name, []).append(content(msg) if name in compared else None)
    theirs: dict[str, list] = {}
    with AnyReader([Path(path)]) as reader:
        qos_of = {topics.relative(c.topic): c.ext.offered_qos_profiles for c in reader.connections}
        for conn, _stamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            name = topics.relative(conn.topic)
            theirs.setdefault(name, []).append(content(msg) if name in compared else None)
    assert {t: len(v) for t, v in theirs.items()} == {t: len(v) for t, v in ours.items()}
    for t in compared:
        assert theirs[t] == ours[t], t
    assert all(qos_of[t] for t in ours), "a channel without offered_qos_profiles"
    assert qos_of[topics.MAP][0].durability.name == "TRANSIENT_LOCAL"


def test_render_the_recording(recorded_run):
    path, _, inst, trace, tmp = recorded_run
    run = load_recording(path)
    np.testing.assert_array_equal(run.positions, trace)
    np.testing.assert_array_equal(run.grid, inst.grid)
    np.testing.assert_array_equal(run.goals, inst.goals)
    gif, png = str(tmp / "run.gif"), str(tmp / "final.png")
    assert render_main([path, "--out", gif, "--png", png, "--cell", "12"]) == 0
    anim = Image.open(gif)
    assert anim.n_frames == len(trace)
    assert anim.size[0] == SIZE * 12 and anim.size[1] > SIZE * 12
    assert Image.open(png).size == anim.size
    with pytest.raises(SystemExit, match="no episode 5"):
        render_main([path, "--episode", "5", "--out", gif])


def test_launch_view_drew_every_tick(recorded_run):
    """The view, drawing into a pipe, printed a plain frame for every tick (0..T) of the run."""
    _, stdout, inst, trace, _ = recorded_run
    for t, pos in enumerate(trace):
        frame = render_frame(inst.grid, inst.goals, pos)
        assert frame in stdout, f"no frame of tick {t}:\n{frame}\n--- output:\n{stdout[-2000:]}"
    # No escape codes from the view into a pipe (Fast DDS's own coloured warnings, which a busy host's
    # shared-memory ports can provoke, are the middleware's, not the view's).
    own = "\n".join(line for line in stdout.splitlines() if "RTPS_" not in line)
    assert "\x1b[" not in own
    assert f"episode 0 tick {len(trace) - 1}/{STEPS}" in stdout
    assert os.path.basename("run.mcap") in stdout  # the launcher says where the recording is


def test_world_waiting_for_a_recorder_that_never_comes_starts_anyway(tmp_path):
    """recorder:=true holds tick 0 for a while only: a recorder that died must not stop the run."""
    agents = subprocess.Popen(
        [sys.executable, "-m", "dhc_ros.agent.node", "--ids", "0-1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    world = [sys.executable, "-m", "sim_world.node.world_node", "--ros-args", "-p", "random_seed:=2", "-p", "agents:=2"]
    world += ["-p", "size:=8", "-p", "max_steps:=4", "-p", "join_timeout:=8.0", "-p", "progress:=false"]
    world += ["-p", "recorder:=true"]
    try:
        out = subprocess.run(world, check=False, capture_output=True, text=True, timeout=120)
    finally:
        os.killpg(agents.pid, signal.SIGKILL)
        agents.wait()
    log = out.stdout + out.stderr
    assert out.returncode == 0, log
    assert "observers not all seen on /dhc/viz/agents, /dhc/viz/markers" in log, log
    assert "starting anyway" in log and "not ready" not in log, log  # the agents did join
    (result,) = [
        json.loads(line.removeprefix(RESULT_PREFIX))
        for line in out.stdout.splitlines()
        if line.startswith(RESULT_PREFIX)
    ]
    assert result["steps"] == 4 or result["success"]
