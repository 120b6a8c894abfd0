"""`dhc-eval --runtime ros`: instances run through real world and agent processes.

The instances go to a temporary `.npz`, one `dhc-launch` run (world + one process per
agent, or all agents in one process) plays them as consecutive episodes, and the
world's JSON trace comes back as `EpisodeResult`s, comparable tick for tick with
`dhc_ros.runtime.centralized.run_episode`. Instances with different agent counts run as separate
launches, in order.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence

import numpy as np

from dhc_ros.agent.core import AgentConfig
from dhc_ros.runtime.centralized import EpisodeResult
from dhc_ros.tools.launch import Launch
from sim_world.instances import Instance, save_npz
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig

TRACE_KEYS = ("positions", "actions", "goals")  # an episode's trace in the world's result file


class RosRuntimeError(RuntimeError):
    """The ROS run did not complete; the message says where its logs are."""


def _groups(instances: Sequence[Instance]) -> list[list[int]]:
    groups: list[list[int]] = []
    for i, inst in enumerate(instances):
        if groups and instances[groups[-1][0]].num_agents == inst.num_agents:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _report(progress, index: int, result: EpisodeResult) -> None:
    if progress is None:
        return
    if hasattr(progress, "update"):  # a tqdm bar
        progress.update(1)
    else:
        progress(index, result)


# Many parameters on purpose: keyword-only fault limits and outputs, mirrored from dhc-launch.
def evaluate(  # noqa: PLR0913
    checkpoint: str,
    instances: list[Instance],
    max_steps: int,
    *,
    single_process: bool = False,
    action_timeout: float = 30.0,
    progress=None,
    msg_timeout: float | None = None,
    join_timeout: float = 300.0,
    timeout: float | None = None,
    log_dir: str | None = None,
    counters: list | None = None,
    seed: int = 0,
    action_selection: str = "",
    backend: str = "auto",
    goal_seed: int | None = None,
    key_file: str = "",
    comm: str = "relay",
) -> list[EpisodeResult]:
    """One `EpisodeResult` per instance, in order, from a ROS run of the instances.

    `checkpoint` is a checkpoint value as `load_policy` takes it ('' = the shipped model). The timeouts are fault
    limits, not pacing: generous defaults, so that a busy machine never turns a slow
    tick into a skipped message (which would change the trace). `progress` is a tqdm-like
    object (`update(1)`) or a callable `(index, result)`, called per finished instance.
    `log_dir` keeps the children's logs and each group's results file (`group<g>/result.jsonl`);
    `counters`, a list, receives each instance's counters (timeouts, malformed, relay, timing).
    `comm` is the world's and the agents' comm mode (relay | direct).
    `seed` and `action_selection` set the world's run seed and override the agents' selection;
    episodes are numbered from 0 within each group, as `dhc-eval` numbers the instances of a set.
    `goal_seed` (None: one-shot) runs every episode lifelong with that goal seed.
    `key_file`: sign every message with this shared key (`dhc_msgs_py.auth`).
    """
    if not instances:
        return []
    agent = AgentConfig(
        msg_timeout=msg_timeout if msg_timeout is not None else action_timeout / 3,
        action_selection=action_selection,
        backend=backend,
    )
    results: list[EpisodeResult | None] = [None] * len(instances)
    with tempfile.TemporaryDirectory(prefix="dhc_ros_eval_") as tmp:
        for g, group in enumerate(_groups(instances)):
            path = os.path.join(tmp, f"group{g}.npz")
            save_npz(path, [instances[i] for i in group])
            group_log = os.path.join(log_dir, f"group{g}") if log_dir else None
            if group_log:
                os.makedirs(group_log, exist_ok=True)
            result_path = os.path.join(group_log, "result.jsonl") if group_log else os.path.join(tmp, f"group{g}.jsonl")
            config = WorldConfig(
                instances=path,
                index=0,
                count=len(group),
                max_steps=max_steps,
                action_timeout=action_timeout,
                join_timeout=join_timeout,
                result_path=result_path,
                trace=True,
                progress=False,
                seed=seed,
                lifelong=goal_seed is not None,
                goal_seed=goal_seed or 0,
                comm=comm,
            )

            def on_result(summary: dict, group=group) -> None:
                # The stdout summary has no trace; the file (read below) has. Report progress now.
                index = group[summary["episode"]]
                n = instances[index].num_agents
                stub = EpisodeResult(summary["success"], summary["steps"], np.zeros((0, n, 2)), np.zeros((0, n)))
                _report(progress, index, stub)

            launch = Launch(
                config,
                checkpoint,
                single_process,
                agent,
                log_dir=group_log,
                echo=False,
                on_result=on_result,
                key_file=key_file,
            )
            code = launch.run(timeout)
            if code != 0 or not os.path.exists(result_path):
                raise RosRuntimeError(f"ROS run of group {g} ended with code {code}; logs in {launch.log_dir}")
            data = read_results(result_path)
            if counters is not None:
                counters.extend({k: v for k, v in ep.items() if k not in TRACE_KEYS} for ep in data["episodes"])
            for k, ep in enumerate(data["episodes"]):
                n = instances[group[k]].num_agents
                results[group[k]] = EpisodeResult(
                    success=bool(ep["success"]),
                    steps=int(ep["steps"]),
                    positions=np.asarray(ep["positions"], dtype=np.int64).reshape(-1, n, 2),
                    actions=np.asarray(ep["actions"], dtype=np.int64).reshape(-1, n),
                    escapes=ep["escapes"],
                    goals=np.asarray(ep["goals"], dtype=np.int64).reshape(-1, n, 2) if "goals" in ep else None,
                    arrivals=ep.get("arrivals"),
                )
    missing = [i for i, r in enumerate(results) if r is None]
    if missing:
        raise RosRuntimeError(f"no result for instance(s) {missing}")
    return results  # type: ignore[return-value]


def episode_counters(result_path: str) -> list[dict]:
    """The per-episode counters of a world result file (everything but the trace)."""
    return [{k: v for k, v in ep.items() if k not in TRACE_KEYS} for ep in read_results(result_path)["episodes"]]
