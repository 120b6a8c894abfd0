"""The one-process host's queue (dhc_ros.agent.batch_host) without ROS: what its phases hand the cores.

The ROS runs (test_ros_equivalence.py, one-process case) check the whole host against the
centralized runner; this checks the case those runs rarely meet: a round's wait running out while
the agent's bundle sits in the host's queue."""

from __future__ import annotations

import numpy as np

from dhc_msgs_py import values
from dhc_ros.agent.batch_host import BatchHost, Prepared, QueuingCore
from dhc_ros.agent.core import AgentConfig
from dhc_ros.policy.loader import load_policy


class _Hosted:
    """What BatchHost reads of a node: its core, and `_publish` (collected here)."""

    def __init__(self, core):
        self.core = core
        self.published: list = []

    def _publish(self, outputs) -> None:
        self.published.extend(outputs)


class _NoExecutor:
    def add_node(self, node) -> None:
        pass


def _two_agents():
    policy = load_policy("", backend="numpy")
    grid = np.zeros((6, 6), dtype=np.uint8)
    goals = np.array([[5, 5], [0, 5]])
    info = values.EpisodeInfo(0, 20, values.map_crc32(grid), grid.shape, goals, 0)
    cores = [QueuingCore(i, Prepared(policy), AgentConfig(msg_timeout=1.0)) for i in range(2)]
    hosted = [_Hosted(c) for c in cores]
    host = BatchHost(hosted, _NoExecutor())
    for c in cores:
        c.set_episode(info, grid, 0.0)
    positions = [np.array([2, 2]), np.array([2, 3])]
    window = np.zeros((2, 9, 9), dtype=np.uint8)
    sensings = [
        values.Sensing(0, 0, i, positions[i], window, [(1 - i, *(positions[1 - i] - positions[i]))]) for i in range(2)
    ]
    return cores, hosted, host, sensings


def test_phases_batch_both_agents_and_a_timed_out_wait_takes_the_queued_bundle_first():
    cores, hosted, host, sensings = _two_agents()
    for c, s in zip(cores, sensings, strict=True):
        assert c.on_sensing(s, 0.0) == []  # queued, not run
    host.run_queued()
    assert host.batches["encode"] == [1, 2]
    round1 = [m for h in hosted for m in h.published]
    assert [(m.sender, m.round) for m in round1] == [(0, 1), (1, 1)] and all(c.neighbours for c in cores)
    # Agent 0's bundle (agent 1's round-1 message) is queued when its wait runs out: it still counts.
    cores[0].on_comms([round1[1]], 0.5)
    out = cores[0].on_timer(5.0)
    assert [(m.sender, m.round) for m in out] == [(0, 2)]
    assert cores[0].counters["skipped"] == 0 and host.inboxes == []
    # Agent 1's bundle goes through a batched round, computed from the same inputs as alone.
    cores[1].on_comms([round1[0]], 0.5)
    host.run_queued()
    assert host.batches["round"] == [1, 1]
    alone = cores[1].policy.inner.comm_round(round1[1].vector, round1[0].vector[None])
    np.testing.assert_allclose(hosted[1].published[-1].vector, alone, atol=1e-5)
