"""Measurement hooks for `bench_ros.py`: the stock world and agent nodes with time stamps added.

Run as a script in place of the stock modules:

    python benchmarks/ros_bench_helpers.py world --ros-args ...   # = python -m sim_world.node.world_node
    python benchmarks/ros_bench_helpers.py agent [--ids 0-7] --ros-args ...   # = python -m dhc_ros.agent.node

The stock `main()` runs unchanged with its node class swapped for a subclass that only
records `time.monotonic()` (CLOCK_MONOTONIC, comparable across processes on one host) at
the points of a tick, counts callbacks, and appends one JSON line per tick to
`$DHC_BENCH_STAMPS/<who>.jsonl`:

- world (`world.jsonl`), per resolved tick: `pub0`/`pub1` before/after it published that
  tick's sensings, `r1`/`r2` the arrival of the last round-1/round-2 comm message the relay
  got for the tick, `act` the arrival of the last action, `resolve` the `now` the world
  resolved the tick with, `begin` the `now` it began the tick with;
- agent (`agent_<i>.jsonl`), per action sent: `s` the entry of the sensing callback that
  started the tick, `p1`/`p2` after round 1/2 was published, `pa` after the action was
  published; `inbox`, `wait_timer`, `ready`: how often the node's inbox (comm direct: its
  subscriptions to the sensed agents' comm topics), wait-timer and
  readiness (link timer) callbacks ran since its previous action, to explain the CPU per tick.

The hooks add a clock read per event and one line written per tick; they change no
decision of the nodes. They rely on these names of the stock nodes (a rename breaks the
benchmark, loudly): `WorldNode._emit`, `WorldNode.core`, `WorldCore._begin_tick`,
`WorldCore._resolve`, `WorldCore.on_comm`, `WorldCore.on_action`, `AgentNode._on_sensing`,
`AgentNode._on_inbox`, `AgentNode._on_peer_comm`, `AgentNode._on_wait_timer`, `AgentNode._publish_ready`,
`AgentNode._publish`.
"""

from __future__ import annotations

import json
import os
import sys
import time

STAMPS_ENV = "DHC_BENCH_STAMPS"


def _stamp_file(name: str):
    folder = os.environ.get(STAMPS_ENV)
    if not folder:
        raise RuntimeError(f"{STAMPS_ENV} must name a folder for the time stamps")
    return open(os.path.join(folder, name), "a", buffering=1)


def _require(obj, *names: str) -> None:
    missing = [n for n in names if not hasattr(obj, n)]
    if missing:
        raise RuntimeError(
            f"bench hooks: {type(obj).__name__} has no {missing}; update benchmarks/ros_bench_helpers.py"
        )


def stamped_world_node_class():
    from sim_world.node.world_node import WorldNode

    class StampedWorldNode(WorldNode):
        """WorldNode that time-stamps every tick's phases as seen by the world (and its relay)."""

        def __init__(self, *args, **kwargs):
            self._bench_out = _stamp_file("world.jsonl")
            self._bench_ticks: dict[tuple[int, int], dict] = {}
            self._bench_hooked = False
            super().__init__(*args, **kwargs)

        def _bench_hook(self) -> None:
            core = self.core
            _require(core, "_begin_tick", "_resolve", "on_comm", "on_action", "world", "episode")
            begin, resolve, on_comm, on_action = core._begin_tick, core._resolve, core.on_comm, core.on_action

            def key():
                return (core.episode, core.world.tick)

            def stamped_begin(now):
                self._bench_ticks[key()] = {"begin": now}
                return begin(now)

            def stamped_resolve(now):
                ep, tick = key()
                entry = self._bench_ticks.pop((ep, tick), {})
                entry.update(e=ep, t=tick, resolve=now)
                self._bench_out.write(json.dumps(entry) + "\n")
                return resolve(now)

            def stamped_comm(m, now):
                entry = self._bench_ticks.get((m.episode, m.tick))
                if entry is not None:
                    name = f"r{m.round}"
                    entry[name] = max(entry.get(name, 0.0), now)
                return on_comm(m, now)

            def stamped_action(a, now):
                entry = self._bench_ticks.get((a.episode, a.tick))
                if entry is not None:
                    entry["act"] = max(entry.get("act", 0.0), now)
                return on_action(a, now)

            core._begin_tick, core._resolve = stamped_begin, stamped_resolve
            core.on_comm, core.on_action = stamped_comm, stamped_action
            self._bench_hooked = True

        def _emit(self, outputs) -> None:
            if not self._bench_hooked and hasattr(self, "core"):
                # The first tick can begin inside WorldCore.start(), before the hooks exist; it is warm-up anyway.
                self._bench_hook()
            outputs = list(outputs)
            sensing = any(o[0] == "sensing" for o in outputs)
            t0 = time.monotonic()
            super()._emit(outputs)
            if sensing and self.core.world is not None:
                entry = self._bench_ticks.get((self.core.episode, self.core.world.tick))
                if entry is not None:
                    entry.update(pub0=t0, pub1=time.monotonic())

    return StampedWorldNode


def stamped_agent_node_class():
    from dhc_msgs_py.values import ActionMessage, CommMessage
    from dhc_ros.agent.node import AgentNode

    class StampedAgentNode(AgentNode):
        """AgentNode that time-stamps its sensing, both rounds and its action, per tick."""

        def __init__(self, agent_id=None, **kwargs):
            super().__init__(agent_id, **kwargs)
            _require(
                self,
                "core",
                "_on_sensing",
                "_on_inbox",
                "_on_peer_comm",
                "_on_wait_timer",
                "_publish_ready",
                "_publish",
            )
            self._bench_out = _stamp_file(f"agent_{self.agent_id}.jsonl")
            self._bench_sensed = 0.0
            self._bench_pub: dict[str, float] = {}
            self._bench_calls = {"inbox": 0, "wait_timer": 0, "ready": 0}  # executor callbacks since the last action

        def _on_inbox(self, msg) -> None:
            self._bench_calls["inbox"] += 1
            super()._on_inbox(msg)

        def _on_peer_comm(self, j, msg) -> None:  # comm direct: a sensed agent's message, counted as inbox
            self._bench_calls["inbox"] += 1
            super()._on_peer_comm(j, msg)

        def _on_wait_timer(self) -> None:
            self._bench_calls["wait_timer"] += 1
            super()._on_wait_timer()

        def _publish_ready(self) -> None:
            self._bench_calls["ready"] += 1
            super()._publish_ready()

        def _on_sensing(self, msg) -> None:
            # Set before the stock callback runs: an agent without neighbours publishes its action inside it.
            self._bench_sensed = time.monotonic()
            super()._on_sensing(msg)

        def _publish(self, outputs) -> None:
            for m in outputs:
                super()._publish([m])
                done = time.monotonic()
                if isinstance(m, CommMessage):
                    if m.round == 1:  # round 1 goes out from the sensing callback (or the episode set-up)
                        self._bench_pub = {"s": self._bench_sensed}
                    self._bench_pub[f"p{m.round}"] = done
                elif isinstance(m, ActionMessage):
                    line = {"a": self.agent_id, "e": m.episode, "t": m.tick}
                    line.update(self._bench_pub, pa=done, **self._bench_calls)
                    self._bench_pub = {}
                    self._bench_calls = dict.fromkeys(self._bench_calls, 0)
                    self._bench_out.write(json.dumps(line) + "\n")
            if not outputs:
                super()._publish(outputs)

    return StampedAgentNode


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] not in ("world", "agent"):
        print("usage: ros_bench_helpers.py world|agent [args of dhc-world / dhc-agent]", file=sys.stderr)
        return 2
    role = sys.argv.pop(1)
    if role == "world":
        from sim_world.node import world_node

        world_node.WorldNode = stamped_world_node_class()  # main() looks the class up at call time
        return world_node.main()
    from dhc_ros.agent import node as agent_node

    agent_node.AgentNode = stamped_agent_node_class()
    return agent_node.main()


if __name__ == "__main__":
    sys.exit(main())
