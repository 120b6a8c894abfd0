"""Benchmark of the decentralised ROS 2 execution against the centralized runner, in one run.

For 4, 16 and 64 agents on 40x40 (the shared test sets' instance `--index`, or seeded random
maps when a set is missing) and, with `--big`, 128 agents on a random 80x80 map, in both
hosting modes (one process per agent; `--single-process`: every agent node in one process
on one executor), it runs the world and the agent nodes as real processes over DDS for
`--warmup` + `--ticks` ticks and prints two markdown tables:

- timing: ticks per second; the tick time p50 / p99 and its split into phases (below);
  the centralized runner's step time on the same instance and weights as the compute
  floor, and the ratio ROS tick / centralized step;
- resources: messages received per agent per tick beside the all-to-all figure; memory
  per agent process (RSS, PSS; single-process: the process total / n); CPU per tick (user
  + sys of every process of the run) beside the centralized step's CPU.

The nodes are the stock `sim_world.node.world_node` and `dhc_ros.agent.node` with time stamps
added by `ros_bench_helpers.py` (a clock read per event, nothing else changes). Phases of
tick t, each the time from one milestone to the next, every milestone the moment the LAST
agent (or the world) gets there, so the six phases of a tick add up to its tick time:

- world:   the world resolved tick t-1 (its last action arrived) -> it starts publishing
           tick t's sensings (World.step, collision rules, computing every sensing);
- sensing: -> every agent's sensing callback has run (encode to ROS, DDS, executor queue);
- encode:  -> every agent has published its round-1 message (observation, CNN, GRU);
- round 1: -> every agent has published round 2 (relay via the world, gather, attention);
- round 2: -> every agent has published its action (relay, gather, attention, Q);
- action:  -> the world has every action.

    .venv/bin/python benchmarks/bench_ros.py                       # 4, 16, 64 agents, both modes
    .venv/bin/python benchmarks/bench_ros.py --big                 # and 128 agents on 80x80
    .venv/bin/python benchmarks/bench_ros.py --agents 4 --modes processes --ticks 20
    .venv/bin/python benchmarks/bench_ros.py --agents 16 --comm relay direct   # the comm modes side by side

Every process it starts is stopped on every exit path (Ctrl-C included) and checked gone.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import os
import platform
import secrets
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import psutil
import torch

from dhc_msgs_py import params
from dhc_msgs_py.ros_env import describe_env
from dhc_ros.agent.core import AgentConfig
from dhc_ros.policy.action_selection import TeamSelector
from dhc_ros.tools.launch import Launch
from sim_world.instances import Instance, load_npz, random_instance
from sim_world.node.results import read_results
from sim_world.node.world_core import WorldConfig
from sim_world.world import World

HERE = os.path.dirname(os.path.abspath(__file__))
HELPERS = os.path.join(HERE, "ros_bench_helpers.py")
STAMPS_ENV = "DHC_BENCH_STAMPS"
TESTSET = "/work/shared/data/dhc_testsets/40x40_{n}agents_0.3density.npz"
PHASES = ("world", "sensing", "encode", "round1", "round2", "action")
MIB = 2**20
# Memory one agent process needs (torch + the network + rclpy), for the check before a run.
AGENT_PROCESS_MIB = 200  # torch backend: PSS measured ~180 MiB (RSS ~290: torch's libraries are shared)
TORCH_FREE_AGENT_PROCESS_MIB = 80  # onnx and numpy backends: no torch in the process
MODES = {"processes": False, "single": True}
SNAPSHOT_EVERY = 0.1  # s between CPU snapshots (each reads /proc of every process of the run)


# --------------------------------------------------------------------------- cases


@dataclasses.dataclass
class Case:
    agents: int
    size: int
    instance: Instance
    source: str  # the .npz path (with index) or "random"
    config: dict  # WorldConfig fields naming the instance


def make_case(agents: int, size: int, index: int, seed: int) -> Case:
    path = TESTSET.format(n=agents)
    if size == 40 and os.path.exists(path):
        inst = load_npz(path)[index]
        return Case(agents, size, inst, f"{os.path.basename(path)}[{index}]", {"instances": path, "index": index})
    rng = np.random.default_rng(seed)
    inst = random_instance(rng, size, agents, 0.3, f"random_s{seed}[0]")
    cfg = {"random_seed": seed, "agents": agents, "size": size, "density": 0.3}
    return Case(agents, size, inst, f"random {size}x{size} seed {seed}", cfg)


# --------------------------------------------------------------------------- centralized floor


def centralized(policy, inst: Instance, steps: int, warmup: int) -> dict:
    """The centralized runner's tick (observe + the policy's step and action selection + World.step),
    wall and CPU, one thread; its draws keyed as the world's first episode with seed 0."""
    world = World(inst, steps)
    hidden = policy.initial_hidden(world.num_agents)
    selector = TeamSelector(policy.selection, world.num_agents)
    wall, cpu, actions = [], [], []
    while not world.finished:
        w0, c0 = time.perf_counter(), time.process_time()
        out = policy.step(world.observe(policy.config.fov_radius), world.positions, hidden)
        hidden = out.hidden
        act = selector.choose(out.q_values, world)
        world.step(act)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        actions.append(act)
    return {
        "wall_s": wall[warmup:] or wall,
        "cpu_s": cpu[warmup:] or cpu,
        "actions": np.stack(actions) if actions else np.zeros((0, inst.num_agents), np.int64),
    }


# --------------------------------------------------------------------------- processes


class StampedLaunch(Launch):
    """`dhc-launch`'s process handling, with the stamped node modules in place of the stock ones."""

    def start(self) -> None:
        py = sys.executable
        world_cmd = [py, HELPERS, "world", "--ros-args", *params.to_ros_args(self.world_config), *self._key_ros_args()]
        self.world = self._spawn(world_cmd, None, stdout=subprocess.PIPE)  # first, as dhc-launch: a low DDS id
        self._reader = threading.Thread(target=self._read_world, daemon=True)
        self._reader.start()
        agent_args = ["-p", f"checkpoint:={self._quote(self.checkpoint)}", *params.to_ros_args(self.agent_config)]
        agent_args += self._key_ros_args()
        if self.single_process:
            ids = f"0-{self.num_agents - 1}"
            self.agents["agents"] = self._spawn(
                [py, HELPERS, "agent", "--ids", ids, "--ros-args", *agent_args], "agents"
            )
        else:
            for i in range(self.num_agents):
                cmd = [py, HELPERS, "agent", "--ros-args", "-p", f"agent_id:={i}", *agent_args]
                self.agents[f"agent_{i}"] = self._spawn(cmd, f"agent_{i}")


class Processes:
    """Every process a run started (and their descendants), for CPU, memory and the final check."""

    def __init__(self):
        self.seen: dict[int, psutil.Process] = {}

    def add(self, pids: list[int]) -> list[psutil.Process]:
        procs = []
        for pid in pids:
            with contextlib.suppress(psutil.Error):
                p = self.seen.get(pid) or psutil.Process(pid)
                self.seen[pid] = p
                procs.append(p)
                for c in p.children(recursive=True):
                    self.seen.setdefault(c.pid, c)
                    procs.append(c)
        return procs

    def alive(self) -> list[psutil.Process]:
        left = []
        for p in self.seen.values():
            with contextlib.suppress(psutil.Error):
                if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                    left.append(p)
        return left


def cpu_seconds(procs: list[psutil.Process]) -> dict[int, tuple[float, float]]:
    """(user, system) CPU seconds of each live process."""
    out = {}
    for p in procs:
        with contextlib.suppress(psutil.Error):
            t = p.cpu_times()
            out[p.pid] = (t.user, t.system)
    return out


def pss_bytes(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def memory(p: psutil.Process) -> dict | None:
    try:
        rss = p.memory_info().rss
    except psutil.Error:
        return None
    pss = pss_bytes(p.pid)
    if pss is None:
        with contextlib.suppress(psutil.Error, AttributeError):
            pss = p.memory_full_info().pss
    return {"rss": rss, "pss": pss}


class JsonLines:
    """Lines appended to a file by another process, read as they come."""

    def __init__(self, path: str):
        self.path = path
        self.rows: list[dict] = []
        self._pos = 0
        self._rest = b""

    def poll(self) -> list[dict]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._pos)
                data = f.read()
        except FileNotFoundError:
            return []
        self._pos += len(data)
        *lines, self._rest = (self._rest + data).split(b"\n")
        new = [json.loads(line) for line in lines if line.strip()]
        self.rows.extend(new)
        return new


def read_lines(path: str) -> list[dict]:
    reader = JsonLines(path)
    reader.poll()
    return reader.rows


# --------------------------------------------------------------------------- one ROS run


class RunFailed(RuntimeError):
    pass


# Many parameters on purpose: one launch, measured top to bottom: splitting it would scatter the timing.
def run_ros(  # noqa: PLR0913, PLR0915, PLR0917
    case: Case,
    single: bool,
    checkpoint: str,
    backend: str,
    comm: str,
    args,
    registry: list,
    processes: Processes,
    key_file: str = "",
) -> dict:
    """One launch of the world and the agents; measurements of ticks warmup .. warmup+ticks-1."""
    steps = args.warmup + args.ticks
    tmp = tempfile.mkdtemp(prefix="dhc_bench_ros_")
    stamps = os.path.join(tmp, "stamps")
    os.makedirs(stamps)
    os.makedirs(os.path.join(tmp, "logs"))
    result_path = os.path.join(tmp, "result.jsonl")
    world = WorldConfig(
        **case.config,
        count=1,
        max_steps=steps,
        action_timeout=args.action_timeout,
        join_timeout=args.join_timeout,
        bundle_wait=args.bundle_wait,
        result_path=result_path,
        trace=True,
        progress=False,
        comm=comm,
    )
    env = dict(os.environ)
    env[STAMPS_ENV] = stamps
    launch = StampedLaunch(
        world,
        checkpoint,
        single,
        AgentConfig(msg_timeout=args.msg_timeout, backend=backend),
        os.path.join(tmp, "logs"),
        False,
        env=env,
        key_file=key_file,
    )
    registry.append(launch)
    where = f"{case.agents} agents, {'single process' if single else 'one process each'}, comm {comm}"
    print(f"# ROS run: {where}, {describe_env(launch.env)}, logs in {launch.log_dir}", file=sys.stderr, flush=True)
    world_lines = JsonLines(os.path.join(stamps, "world.jsonl"))
    started = time.monotonic()
    snaps: list[dict] = []
    keep = args.keep
    mem = {}
    try:
        launch.start()
        procs = processes.add(launch.pids())
        # CPU snapshots from the resolve of tick warmup-1 on, every SNAPSHOT_EVERY s; the analysis keeps the
        # first and the last one taken while ticks still ran (an episode may be solved before the step limit).
        first = args.warmup - 1
        while True:
            world_lines.poll()
            ticks_done = [r["t"] for r in world_lines.rows if r.get("e") == 0]
            running = bool(ticks_done) and max(ticks_done) >= first
            if running and (not snaps or time.monotonic() - snaps[-1]["t"] >= SNAPSHOT_EVERY):
                snaps.append(snapshot(procs))
            if running and ((ticks_done and max(ticks_done) >= steps - 1) or launch.results):
                mem = {
                    name: memory(p) for name, p in zip(["world", *launch.agents], _named(launch, procs), strict=True)
                }
                break
            if launch.world.poll() is not None:
                raise RunFailed(f"the world exited with code {launch.world.returncode} before the measured ticks ran")
            dead = [(n, p.returncode) for n, p in launch.agents.items() if p.poll() is not None]
            if dead:
                raise RunFailed(f"agent process(es) exited: {dead[:5]}{_tail(launch, dead[0][0])}")
            if time.monotonic() - started > args.timeout:
                raise RunFailed(f"no result within --timeout {args.timeout} s (ticks resolved: {len(ticks_done)})")
            time.sleep(0.01 if snaps else 0.05)
        code = launch.wait(timeout=60 + 2 * case.agents)  # a world of many agents takes a while to write up
        if code != 0 or not os.path.exists(result_path):
            raise RunFailed(f"the world ended with code {code}{_tail(launch, None)}")
        result = read_results(result_path)["episodes"][0]
        agents_rows = []
        for name in os.listdir(stamps):
            if name.startswith("agent_"):
                agents_rows.extend(read_lines(os.path.join(stamps, name)))
        world_lines.poll()
    except RunFailed:
        keep = True  # the logs are what tells why
        raise
    finally:
        launch.stop()
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
    out = analyse(case, world_lines.rows, agents_rows, snaps, args.warmup, launch, mem, single)
    begins = [row["begin"] for row in world_lines.rows if row.get("e") == 0 and "begin" in row]
    # From the launch (world first, then the agents) until the world begins tick 0: every agent up and linked.
    out["startup_s"] = min(begins) - started if begins else None
    out["result"] = {k: v for k, v in result.items() if k not in ("positions", "actions")}
    out["actions"] = np.asarray(result["actions"], dtype=np.int64).reshape(-1, case.agents)
    out["domain"] = launch.env.get("ROS_DOMAIN_ID")
    if args.keep:
        out["dir"] = tmp
    return out


def _named(launch: Launch, procs: list[psutil.Process]) -> list[psutil.Process]:
    by_pid = {p.pid: p for p in procs}
    return [by_pid[launch.world.pid], *(by_pid[p.pid] for p in launch.agents.values())]


def _tail(launch: Launch, name: str | None) -> str:
    path = os.path.join(launch.log_dir, f"{name}.log" if name else "world.log")
    try:
        with open(path) as f:
            lines = [ln for ln in f.read().splitlines() if "RTPS_TRANSPORT_SHM" not in ln][-6:]
    except OSError:
        return ""
    return f"; {path}:\n  " + "\n  ".join(lines)


def snapshot(procs: list[psutil.Process]) -> dict:
    t0 = time.monotonic()
    cpu = cpu_seconds(procs)
    return {"t": (t0 + time.monotonic()) / 2, "cpu": cpu}


# Many parameters on purpose: the measurements of one run, passed as the run made them.
def analyse(case, world_rows, agent_rows, snaps, warmup, launch, mem, single) -> dict:  # noqa: PLR0913, PLR0917
    n = case.agents
    ticks = {r["t"]: r for r in world_rows if r.get("e") == 0}
    per_tick: dict[int, list[dict]] = {}
    for r in agent_rows:
        if r.get("e") == 0:
            per_tick.setdefault(r["t"], []).append(r)
    resolved = sorted(ticks)
    measured = [t for t in resolved if t >= warmup]
    phases = {p: [] for p in PHASES}
    publish_s = [ticks[t]["pub1"] - ticks[t]["pub0"] for t in measured if "pub0" in ticks[t] and "pub1" in ticks[t]]
    tick_s = []
    incomplete = 0
    for t in measured:
        w = ticks[t]
        rows = per_tick.get(t, [])
        stamps = [w.get("begin"), w.get("pub0")]
        for key in ("s", "p1", "p2", "pa"):
            vals = [r[key] for r in rows if r.get(key) is not None]
            stamps.append(max(vals) if len(vals) == n else None)
        stamps.append(w.get("resolve"))
        if None in stamps or len(rows) < n:
            incomplete += 1  # an agent missed the tick (timeout) or a stamp is absent: no split for it
            if w.get("begin") is not None:
                tick_s.append(w["resolve"] - w["begin"])
            continue
        for p, a, b in zip(PHASES, stamps[:-1], stamps[1:], strict=True):
            phases[p].append(b - a)
        tick_s.append(stamps[-1] - stamps[0])
    calls = [
        (1 + r.get("inbox", 0) + r.get("wait_timer", 0) + r.get("ready", 0), r.get("wait_timer", 0))
        for t in measured
        for r in per_tick.get(t, [])
    ]
    times = [ticks[t]["resolve"] for t in resolved]
    span = ticks[measured[-1]]["resolve"] - ticks[measured[0] - 1]["resolve"] if measured and warmup > 0 else None
    cpu_ticks = None
    cpu = {}
    # A snapshot after the final resolve would count the world's wind-down as ticks.
    inside = [sn for sn in snaps if times and sn["t"] <= times[-1]]
    if len(inside) >= 2 and len(times) >= 2:
        snap0, snap1 = inside[0], inside[-1]
        # Fractional ticks between the two snapshots, interpolated between resolve times.
        index = np.arange(len(times), dtype=float)
        cpu_ticks = float(np.interp(snap1["t"], times, index) - np.interp(snap0["t"], times, index))
        world_pid = launch.world.pid
        for role in ("world", "agents"):
            pids = [p for p in snap1["cpu"] if (p == world_pid) == (role == "world")]
            for k, name in enumerate(("user", "sys")):
                cpu[f"{role}_{name}"] = sum(snap1["cpu"][p][k] - snap0["cpu"].get(p, (0.0, 0.0))[k] for p in pids)
            cpu[role] = cpu[f"{role}_user"] + cpu[f"{role}_sys"]
    agent_mem = [m for name, m in mem.items() if name != "world" and m]
    return {
        "ticks_measured": len(measured),
        "ticks_per_s": len(measured) / span if span else None,
        "tick_s": tick_s,
        "phases_s": phases,
        "world_publish_s": publish_s,
        "ticks_without_split": incomplete,
        "callbacks_per_agent_tick": statistics.mean(c for c, _ in calls) if calls else None,
        "wait_timer_per_agent_tick": statistics.mean(w for _, w in calls) if calls else None,
        "cpu_ticks": cpu_ticks,
        "cpu_s": cpu,
        "world_mem": mem.get("world"),
        "agent_mem": agent_mem,
        "single": single,
    }


# --------------------------------------------------------------------------- report


def pct(values, q) -> float | None:
    return float(np.percentile(values, q)) if values else None


def ms_pair(values) -> str:
    if not values:
        return "n/a"
    return f"{1e3 * pct(values, 50):.1f} / {1e3 * pct(values, 99):.1f}"


def mib(x) -> str:
    return "n/a" if x is None else f"{x / MIB:.0f}"


def row_timing(case: Case, mode: str, comm: str, r: dict, floor: dict) -> str:
    ros_p50 = pct(r["tick_s"], 50)
    floor_p50 = statistics.median(floor["wall_s"])
    ratio = f"{ros_p50 / floor_p50:.1f}x" if ros_p50 and floor_p50 else "n/a"
    tps = f"{r['ticks_per_s']:.1f}" if r["ticks_per_s"] else "n/a"
    cells = [
        f"{case.agents} ({case.size}x{case.size})",
        mode,
        comm,
        str(r["ticks_measured"]),
        "n/a" if r.get("startup_s") is None else f"{r['startup_s']:.1f}",
        tps,
        ms_pair(r["tick_s"]),
        *(ms_pair(r["phases_s"][p]) for p in PHASES),
        f"{1e3 * floor_p50:.1f}",
        ratio,
    ]
    return "| " + " | ".join(cells) + " |"


def row_resources(case: Case, mode: str, comm: str, r: dict, floor: dict, agrees: str) -> str:  # noqa: PLR0913, PLR0917
    n = case.agents
    res = r["result"]
    recv = res.get("messages_received_per_agent_tick")
    recv_max = res.get("messages_received_max_agent_tick")
    per_round = f"{(recv - 1) / 2:.1f}" if recv is not None else "n/a"
    recv_txt = f"{recv:.1f} (max {recv_max:.1f})" if recv is not None else "n/a"
    if r["single"]:
        total = r["agent_mem"][0] if r["agent_mem"] else None
        rss = total["rss"] / n if total else None
        pss = total["pss"] / n if total and total["pss"] is not None else None
        mem_txt = [
            f"{mib(rss)} (total {mib(total and total['rss'])})",
            f"{mib(pss)} (total {mib(total and total['pss'])})",
        ]
    else:
        rss = [m["rss"] for m in r["agent_mem"]]
        pss = [m["pss"] for m in r["agent_mem"] if m["pss"] is not None]
        mem_txt = [
            f"{mib(statistics.mean(rss)) if rss else 'n/a'} (max {mib(max(rss)) if rss else 'n/a'})",
            f"{mib(statistics.mean(pss)) if pss else 'n/a'} (max {mib(max(pss)) if pss else 'n/a'})",
        ]
    wm = r["world_mem"] or {}
    if r["cpu_ticks"]:
        per = {k: 1e3 * v / r["cpu_ticks"] for k, v in r["cpu_s"].items()}
        cpu_txt = f"{per['world'] + per['agents']:.1f} ({per['world']:.1f} + {per['agents']:.1f})"
        world_cpu_txt = f"{per['world']:.1f}"
    else:
        cpu_txt = world_cpu_txt = "n/a"
    floor_cpu = statistics.median(floor["cpu_s"])
    steps = res.get("steps") or 1
    cells = [
        f"{n} ({case.size}x{case.size})",
        mode,
        comm,
        recv_txt,
        per_round,
        str(n - 1),
        f"{res['relay']['forwarded'] / steps:.0f} ({res['relay'].get('bundles', 0) / steps:.0f})",
        *mem_txt,
        f"{mib(wm.get('rss'))} / {mib(wm.get('pss'))}",
        world_cpu_txt,
        cpu_txt,
        f"{1e3 * floor_cpu:.1f}",
        _calls_text(r),
        f"{sum(res['msg_timeouts'])} / {sum(res['action_timeouts'])}",
        agrees,
    ]
    return "| " + " | ".join(cells) + " |"


def _calls_text(r: dict) -> str:
    if r["callbacks_per_agent_tick"] is None:
        return "n/a"
    return f"{r['callbacks_per_agent_tick']:.1f} ({r['wait_timer_per_agent_tick']:.1f})"


TIMING_HEADER = (
    "| agents (map) | hosting | comm | ticks | start-up s | ticks/s | tick p50 / p99 ms | world | sensing | encode "
    "| round 1 | round 2 | action | centralized step p50 ms | ROS / centralized |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)
RESOURCE_HEADER = (
    "| agents (map) | hosting | comm | msgs received / agent / tick | comm msgs / agent / round "
    "| all-to-all / round (n-1) | relay deliveries (inbox samples) / tick | RSS / agent MiB | PSS / agent MiB "
    "| world RSS / PSS MiB | world CPU ms / tick | CPU ms / tick (world + agents) | centralized CPU ms / step "
    "| agent callbacks / tick (wait timer) | msg / action timeouts | trace = centralized |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)

NOTES = """\
Columns. start-up: from the launch (the world first, then the agents) until the world begins tick 0, every
agent up and linked. ticks/s: measured ticks / wall time from the resolve of tick warmup-1 to the resolve of the last
tick. tick: from the world resolving tick t-1 to it having every action of tick t (= the world's own
tick time); the six phases split it at milestones, each reached when the LAST agent (or the world) gets
there, so per tick they add up to the tick (their p50s need not): world = World.step + collision rules +
computing the sensings; sensing = publishing the n sensings until every agent's sensing callback ran;
encode = until every agent published round 1 (observation + CNN + GRU); round 1 = until every agent
published round 2 (relay through the world, waiting for the neighbours, attention update); round 2 =
until every agent published its action (same, plus Q); action = until the world had every action.
p99 over a few dozen ticks is close to the maximum. Centralized step: observe + DHCPolicy.step +
World.step in this process, one torch thread, same instance, weights and ticks, wall (timing table) and
CPU (resources table) medians; ratio = ROS tick p50 / centralized step p50. msgs received: sensing +
inbox messages per agent per tick as the agents report them (mean over agents, and the busiest agent);
comm msgs / round = (received - 1) / 2, beside n-1, what every agent would receive per round if all
heard all; comm direct: an agent receives the messages of every agent it senses (Chebyshev 5), the relay
those of every agent within its radio range (4). relay deliveries: messages the relay delivered (one
message to one receiver) per tick; in
brackets the inbox samples that carried them (one bundle per receiver and round; --bundle-wait 0: one per
delivery). RSS / PSS: per agent process at the last measured tick (mean and max over processes);
single process: the process's total / n. PSS from /proc/PID/smaps_rollup. CPU / tick: user + sys CPU
of every process of the run (world + agents) between the two measurement points / ticks between them;
world CPU / tick: the world process's share alone (with comm relay it carries every message).
agent callbacks / tick: executor callbacks an agent node ran per tick (sensing + inbox messages + wait
timer + readiness timer), mean over agents; in brackets the wait timer's share (50 Hz while it waits).
msg / action timeouts: neighbour messages skipped / actions missed over the episode (0 when nothing
was late). trace = centralized: the ROS run's actions equal the centralized runner's, tick for tick."""


def machine() -> str:
    cpu = platform.processor() or "cpu"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = psutil.virtual_memory()
    return f"{cpu}, {os.cpu_count()} cores, {mem.total / 2**30:.0f} GiB RAM"


def load_text() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def memory_needed(n: int, single: bool, backend: str) -> int:
    per_process = AGENT_PROCESS_MIB if backend == "torch" else TORCH_FREE_AGENT_PROCESS_MIB
    return (1024 + (20 * n if single else per_process * n)) * MIB


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--agents", type=int, nargs="+", default=[4, 16, 64], help="agent counts on 40x40 (default 4 16 64)")
    p.add_argument("--big", action="store_true", help="also 128 agents on a random 80x80 map (if memory allows)")
    p.add_argument("--modes", choices=["both", *MODES], default="both", help="hosting modes to run")
    p.add_argument(
        "--backends",
        nargs="+",
        choices=["torch", "onnx", "numpy"],
        default=["torch", "onnx", "numpy"],
        help="agents' backends to run",
    )
    p.add_argument(
        "--comm",
        nargs="+",
        choices=["relay", "direct"],
        default=["relay", "direct"],
        help="comm modes to run, side by side per case (relay: through the world; direct: agent to agent)",
    )
    p.add_argument("--ticks", type=int, default=30, help="measured ticks per run (after --warmup)")
    p.add_argument("--warmup", type=int, default=3, help="ticks run before the measurement starts (>= 1)")
    p.add_argument("--index", type=int, default=0, help="instance of the shared test sets")
    p.add_argument("--seed", type=int, default=0, help="seed of random instances (80x80, or a missing set)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--checkpoint", default=None, help="network (default: the shipped model)")
    group.add_argument("--untrained", action="store_true", help="the paper-size untrained network (seed 0)")
    p.add_argument("--msg-timeout", type=float, default=AgentConfig.msg_timeout, help="agents' neighbour timeout s")
    p.add_argument("--action-timeout", type=float, default=30.0, help="world's action timeout s")
    p.add_argument("--join-timeout", type=float, default=900.0, help="world's wait for all agents to start, s")
    p.add_argument(
        "--bundle-wait",
        type=float,
        default=WorldConfig.bundle_wait,
        help="relay's bundle deadline s (0: every message in an inbox sample of its own)",
    )
    p.add_argument("--timeout", type=float, default=1800.0, help="give up on one run after this many seconds")
    p.add_argument(
        "--executor",
        choices=["single", "events"],
        default=None,
        help="executor of every node (DHC_EXECUTOR; default: as set, else events)",
    )
    p.add_argument(
        "--key",
        choices=["off", "on", "both"],
        default="off",
        help="the shared-key mode (every message signed, HMAC-SHA256): off, on, or both side by side",
    )
    p.add_argument("--no-memory-check", action="store_true", help="run even when free memory looks too small")
    p.add_argument("--json", default=None, help="also write the measurements here")
    p.add_argument("--keep", action="store_true", help="keep each run's logs and time stamps (paths on stderr)")
    return p


def _raise_interrupt(signum, _frame):
    raise KeyboardInterrupt(signum)


# Many parameters on purpose: the benchmark's script reads top to bottom.
def main(argv: list[str] | None = None) -> int:  # noqa: PLR0915
    args = build_parser().parse_args(argv)
    if args.warmup < 1 or args.ticks < 2:
        print("bench_ros: --warmup must be >= 1 and --ticks >= 2", file=sys.stderr)
        return 2
    from dhc_ros.policy.loader import UNTRAINED, describe, load_policy

    checkpoint = UNTRAINED if args.untrained else os.path.abspath(args.checkpoint) if args.checkpoint else ""
    if args.executor:
        os.environ["DHC_EXECUTOR"] = args.executor  # read by dhc_msgs_py.ros_env.make_executor in every child
    torch.set_num_threads(1)
    from dhc_ros.policy.contract import CheckpointError

    try:  # the agents' own loader: same weights, same refusals
        policies = {b: load_policy(checkpoint, backend=b) for b in args.backends}
    except CheckpointError as err:
        print(f"bench_ros: {err}", file=sys.stderr)
        return 2
    params_count = sum(p.numel() for p in load_policy(checkpoint, backend="torch").net.parameters())
    net = f"{describe(checkpoint)}, {params_count:,} parameters"

    cases = [make_case(n, 40, args.index, args.seed) for n in args.agents]
    if args.big:
        cases.append(make_case(128, 80, args.index, args.seed))
    modes = list(MODES) if args.modes == "both" else [args.modes]
    keys = {"off": [""], "on": ["key"], "both": ["", "key"]}[args.key]
    key_file = ""
    if "key" in keys:
        key_file = os.path.join(tempfile.mkdtemp(prefix="dhc_bench_key_"), "dhc.key")
        with open(key_file, "w") as f:
            f.write(secrets.token_hex(32))

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise_interrupt)
    registry: list[Launch] = []
    processes = Processes()
    timing_rows, resource_rows, skipped, records = [], [], [], []
    load_before = load_text()
    code = 0
    try:
        for case, backend in itertools.product(cases, args.backends):
            # The floor computes with the agents' backend, so the traces compare exactly.
            floor = centralized(policies[backend], case.instance, args.warmup + args.ticks, args.warmup)
            for mode, comm, keyed in itertools.product(modes, args.comm, keys):
                single = MODES[mode]
                label = f"{mode}, {backend}" + (", key" if keyed else "")
                need = memory_needed(case.agents, single, backend)
                avail = psutil.virtual_memory().available
                if need > avail and not args.no_memory_check:
                    skipped.append(
                        f"{case.agents} agents, {label}, {comm}: needs about {need / 2**30:.1f} GiB, "
                        f"{avail / 2**30:.1f} GiB available (--no-memory-check runs it anyway)"
                    )
                    continue
                try:
                    r = run_ros(
                        case, single, checkpoint, backend, comm, args, registry, processes, key_file if keyed else ""
                    )
                except RunFailed as err:
                    skipped.append(f"{case.agents} agents, {label}, {comm}: FAILED: {err}")
                    code = 1
                    continue
                common = min(len(r["actions"]), len(floor["actions"]))
                same = bool(np.array_equal(r["actions"][:common], floor["actions"][:common]))
                agrees = "yes" if same and common == len(r["actions"]) else f"NO ({common} ticks compared)"
                timing_rows.append(row_timing(case, label, comm, r, floor))
                resource_rows.append(row_resources(case, label, comm, r, floor, agrees))
                records.append(_record(case, label, comm, r, floor, agrees))
                print(f"# done: {case.agents} agents, {label}, {comm}; load {load_text()}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print("bench_ros: interrupted, stopping every process", file=sys.stderr, flush=True)
        code = 130
    finally:
        for launch in registry:
            launch.stop()
        left = processes.alive()
        for p in left:
            with contextlib.suppress(psutil.Error):
                p.kill()
        check = f"{len(processes.seen)} processes started, {len(left)} left running" + (
            f" (killed: {[p.pid for p in left]})" if left else ""
        )
        print(f"# cleanup: {check}", file=sys.stderr, flush=True)

    print(
        f"## ROS execution benchmark\n\nMachine: {machine()}; load average (1/5/15 min) {load_before} at start, "
        f"{load_text()} at end.  "
    )
    print(
        f"Network: {net}. Executor: {os.environ.get('DHC_EXECUTOR', 'events')}. Relay bundle wait: "
        f"{args.bundle_wait} s. "
        f"{args.ticks} measured ticks after {args.warmup} warm-up per run; "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a private ROS_DOMAIN_ID per run; one torch/BLAS thread everywhere.\n"
    )
    print("Timing (ms, p50 / p99 over the measured ticks):\n")
    print(TIMING_HEADER)
    print("\n".join(timing_rows))
    print("\nResources:\n")
    print(RESOURCE_HEADER)
    print("\n".join(resource_rows))
    print()
    for line in skipped:
        print(f"- skipped {line}")
    print("\n" + NOTES)
    print(f"\nInstances: {'; '.join(f'{c.agents} agents: {c.source}' for c in cases)}. Cleanup: {check}.")
    if args.json:
        with open(args.json, "w") as f:
            setup = {"executor": os.environ.get("DHC_EXECUTOR", "events"), "bundle_wait": args.bundle_wait}
            json.dump({"machine": machine(), "network": net, **setup, "runs": records, "skipped": skipped}, f, indent=1)
    return code


def _record(case: Case, mode: str, comm: str, r: dict, floor: dict, agrees: str) -> dict:  # noqa: PLR0913, PLR0917
    def stats(values):
        return {"p50_ms": 1e3 * pct(values, 50), "p99_ms": 1e3 * pct(values, 99)} if values else None

    return {
        "agents": case.agents,
        "map": case.size,
        "instance": case.source,
        "mode": mode,
        "comm": comm,
        "domain": r["domain"],
        "ticks_measured": r["ticks_measured"],
        "ticks_per_s": r["ticks_per_s"],
        "tick": stats(r["tick_s"]),
        "phases": {p: stats(v) for p, v in r["phases_s"].items()},
        "world_sensing_publish_loop": stats(r["world_publish_s"]),  # part of the sensing phase
        "ticks_without_split": r["ticks_without_split"],
        "callbacks_per_agent_tick": r["callbacks_per_agent_tick"],
        "wait_timer_per_agent_tick": r["wait_timer_per_agent_tick"],
        "cpu_ticks": r["cpu_ticks"],
        "cpu_s": r["cpu_s"],
        "world_mem": r["world_mem"],
        "agent_mem": r["agent_mem"],
        "centralized_wall": stats(floor["wall_s"]),
        "centralized_cpu": stats(floor["cpu_s"]),
        "trace_equal": agrees,
        "result": r["result"],
    }


if __name__ == "__main__":
    sys.exit(main())
