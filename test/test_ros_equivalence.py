"""Real world and agent processes over DDS reproduce the centralized runner tick for tick, with the
shipped model acting on crowded instances (the 2-nearest cap binds, agents collide) and the escape
rule's seeded draws on."""

from __future__ import annotations

import re

import numpy as np
import pytest
from core_helpers import exercised

from dhc_ros.policy.action_selection import ESCAPE, SelectionConfig
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime import ros as ros_runtime
from dhc_ros.runtime.centralized import run_episode
from sim_world.instances import random_instance

pytestmark = pytest.mark.timeout(300)
SEED = 11


def _crowded(count: int, agents: int, seed: int):
    rng = np.random.default_rng(seed)
    return [random_instance(rng, 9, agents, 0.2, f"crowded{seed}[{i}]") for i in range(count)]


@pytest.mark.parametrize(
    ("single_process", "agents", "seed"),
    [(False, 6, 8), (True, 10, 5)],
    ids=["one-process-per-agent", "one-process"],
)
def test_ros_runtime_equals_centralized_with_escape(tmp_path, single_process, agents, seed):
    instances = _crowded(2, agents, seed)
    max_steps = 40
    seen = []
    results = ros_runtime.evaluate(
        "",  # the shipped model, as every command runs by default
        instances,
        max_steps,
        single_process=single_process,
        progress=lambda i, r: seen.append(i),
        log_dir=str(tmp_path / "logs"),
        seed=SEED,
        action_selection=ESCAPE,
    )
    assert seen == [0, 1]
    policy = load_policy()
    policy.selection = SelectionConfig(mode=ESCAPE)
    refs = [run_episode(policy, inst, max_steps, seed=SEED, episode=k) for k, inst in enumerate(instances)]
    for got, ref in zip(results, refs, strict=True):
        assert (got.success, got.steps) == (ref.success, ref.steps)
        np.testing.assert_array_equal(got.actions, ref.actions)
        np.testing.assert_array_equal(got.positions, ref.positions)
        assert got.escapes == ref.escapes
    # What this run exercised, so it cannot silently stop testing it.
    did = exercised(refs, instances)
    assert did["actions"] >= 4 and did["collisions"] > 0 and did["capped"] > 0 and did["escapes"] > 0, did
    assert did["solved"] >= 1, did
    if single_process:  # the agents' network calls ran batched per phase, not one call per agent
        log = (tmp_path / "logs" / "group0" / "agents.log").read_text()
        pattern = r"batched network calls: encode (\d+) calls, ([\d.]+) agents each; round (\d+) calls, ([\d.]+)"
        batched = re.search(pattern, log)
        assert batched, log[-2000:]
        assert float(batched[2]) > 2 and float(batched[4]) > 1.5, batched[0]
    counters = ros_runtime.episode_counters(str(tmp_path / "logs" / "group0" / "result.json"))
    for c in counters:
        assert sum(c["action_timeouts"]) == 0 and sum(c["msg_timeouts"]) == 0
        assert c["malformed"] == {} and sum(c["agent_malformed"]) == 0
        assert c["seed"] == SEED
        # An agent hears its own sensing plus the agents in radio range, never all others twice.
        assert 1 <= c["messages_received_per_agent_tick"] < 1 + 2 * (agents - 1)
