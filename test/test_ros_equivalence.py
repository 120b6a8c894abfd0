"""Real world and agent processes over DDS reproduce the centralized runner tick for tick."""

from __future__ import annotations

import numpy as np
import pytest

from dhc_ros.policy.inference import UNTRAINED, DHCPolicy
from dhc_ros.runtime import ros as ros_runtime
from dhc_ros.runtime.centralized import run_episode

pytestmark = pytest.mark.timeout(240)


def test_ros_runtime_equals_centralized(saved_instances, tmp_path):
    _, instances = saved_instances(6, count=2, size=20, seed=11)
    max_steps = 24
    seen = []
    results = ros_runtime.evaluate(
        UNTRAINED, instances, max_steps, progress=lambda i, r: seen.append(i), log_dir=str(tmp_path / "logs")
    )
    assert seen == [0, 1]
    policy = DHCPolicy.untrained(0)
    for inst, got in zip(instances, results, strict=True):
        ref = run_episode(policy, inst, max_steps)
        assert (got.success, got.steps) == (ref.success, ref.steps)
        np.testing.assert_array_equal(got.actions, ref.actions)
        np.testing.assert_array_equal(got.positions, ref.positions)
    counters = ros_runtime.episode_counters(str(tmp_path / "logs" / "group0" / "result.json"))
    for c in counters:
        assert sum(c["action_timeouts"]) == 0 and sum(c["msg_timeouts"]) == 0
        assert c["malformed"] == {} and sum(c["agent_malformed"]) == 0
        # An agent hears its own sensing plus the few agents in radio range, never all 5 others twice.
        assert 1 <= c["messages_received_per_agent_tick"] < 1 + 2 * 5
