"""`dhc-launch`: the world and N agent nodes as separate processes from one command.

    dhc-launch --instances /work/shared/data/dhc_testsets/40x40_8agents_0.3density.npz --index 0
    dhc-launch --random-seed 1 --agents 8 --size 20 --checkpoint models/dhc_default.pt
    dhc-launch ... --single-process      # all agent nodes (one rclpy node each) in one process
    dhc-launch ... --record run.mcap     # also record every project topic (dhc-record) to MCAP
    dhc-launch ... --view                # draw the grid live in this terminal (dhc_ros.tools.terminal_view)
    dhc-launch ... --namespace sim2      # the whole simulation under /sim2/dhc/...: runs side by side in one domain
    dhc-launch ... --comm direct         # agents subscribe to each other's messages; the world relays nothing
    dhc-launch --map M.map --scen S.scen # a MovingAI instance, as many agents as the scenario has (or --agents N)

Each child runs in its own process group (and dies with the launcher via
PR_SET_PDEATHSIG), and every exit path (the world done, a failure, Ctrl-C, SIGTERM, a
dead world) ends with every group signalled and reaped, so no process is left behind.
An agent that exits with an error before the run gets going (a bad checkpoint) stops
the launch; an agent that dies mid-run is reported and the world carries on without it
(that is the fault tolerance under test); once every agent is gone the launch stops.
Progress lines come from the world, which appends each finished episode to --result-path.

Exit codes: 0 every episode ran (solved or not); 1 every agent exited, or the world failed;
2 a mistake on the command line or an agent refusing its configuration; 124 --timeout;
130 SIGINT, 143 SIGTERM (a second one skips the grace period); 128 + N the world was killed
by signal N (named).

The domain is ROS_DOMAIN_ID, else 42, as for every tool (dhc_msgs_py.ros_env); the first line
printed says the exact dhc-echo command that reaches this run from a second shell. The logs
go to a temporary folder that is removed after a successful run (kept, and named, when it fails)
unless --log-dir or --keep-logs asks to keep them.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable

from dhc_msgs_py import auth, params, topics
from dhc_msgs_py.ros_env import DOMAIN_ENV, claim_simulation, describe_env, setup_ros_env
from dhc_ros.agent.core import AgentConfig
from dhc_ros.policy.loader import UNTRAINED, describe
from dhc_ros.tools.record import LINKED_LINE, READY_LINE
from sim_world.instances import InstanceError, count_scenario_agents
from sim_world.node.world_core import WorldConfig, load_instances

RESULT_PREFIX = "DHC_RESULT "
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """preexec_fn: the kernel sends SIGKILL to the child when the launcher dies, even by kill -9."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class Launch:
    """A running world plus agent processes. Use `run()` or start/wait/stop yourself."""

    # Many parameters on purpose: one argument per dhc-launch flag.
    def __init__(  # noqa: PLR0913, PLR0917
        self,
        world: WorldConfig,
        checkpoint: str = "",
        single_process: bool = False,
        agent: AgentConfig | None = None,
        log_dir: str | None = None,
        echo: bool = True,
        on_result: Callable[[dict], None] | None = None,
        env: dict | None = None,
        record: str = "",
        view: bool = False,
        namespace: str = "/",
        keep_logs: bool = False,
        key_file: str = "",
    ):
        self.world_config = world
        # Refused here, before any process starts, as the nodes would refuse it (exit 2).
        self.key_file = os.path.abspath(key_file) if key_file else ""
        if self.key_file:
            auth.load_key(self.key_file)
        self.num_agents = load_instances(world)[0].num_agents  # refuses a bad source before any process starts
        self.checkpoint = checkpoint
        self.single_process = single_process
        # One comm mode for the whole run: the world's (an agent of another mode would refuse its episodes).
        self.agent_config = dataclasses.replace(agent or AgentConfig(), comm=world.comm)
        self.namespace = topics.normalize_namespace(namespace)
        # A folder of our own making goes again after a good run, unless asked to keep it.
        self.temp_logs = log_dir is None and not keep_logs
        self.log_dir = log_dir or tempfile.mkdtemp(prefix="dhc_launch_")
        os.makedirs(self.log_dir, exist_ok=True)
        self.echo = echo
        self.on_result = on_result
        # Library use (tests, benchmarks, dhc-eval --runtime ros) without a domain: a free one of its own;
        # the dhc-launch command resolves the domain first (ROS_DOMAIN_ID, else 42) and passes it in `env`.
        # Its DDS participants (world, agent processes, an observer) decide whether it needs the next
        # domain's ports too (dhc_msgs_py.ros_env).
        participants = 2 + (1 if single_process else self.num_agents)
        env = dict(os.environ if env is None else env)
        self.env = setup_ros_env(fresh_domain=True, env=env, participants=participants)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        # One BLAS/OpenMP thread per process: many agents share few cores, and a numpy agent reads
        # these as it imports numpy, before any code of its own could set them.
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            self.env.setdefault(var, "1")
        self.world: subprocess.Popen | None = None
        self.agents: dict[str, subprocess.Popen] = {}
        self.results: list[dict] = []
        self.dead_agents: list[tuple[str, int]] = []
        self._reader: threading.Thread | None = None
        self.record = os.path.abspath(record) if record else ""
        self.view = view
        # Observers: started before the world so they see tick 0, stopped after it so they see the end.
        self.observers: dict[str, subprocess.Popen] = {}
        self.hurry = False  # set by a second Ctrl-C: stop() skips its grace periods

    # ------------------------------------------------------------------ processes

    def _spawn(self, cmd: list[str], log_name: str | None, stdout=None) -> subprocess.Popen:
        out = stdout
        if out is None:
            out = open(os.path.join(self.log_dir, f"{log_name}.log"), "w")  # noqa: SIM115 - closed with the process
        return subprocess.Popen(
            cmd,
            env=self.env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # its own process group: one killpg ends it and anything it started
            # Only prctl runs in the child before exec, no locks taken, so threads in the parent are harmless.
            preexec_fn=_die_with_parent,  # noqa: PLW1509
        )

    def _ns_ros_args(self) -> list[str]:
        """The remap that moves a node (and its relative topics) into this run's namespace."""
        return ["-r", f"__ns:={self.namespace}"] if self.namespace != "/" else []

    def _key_ros_args(self) -> list[str]:
        return ["-p", f"key_file:={self._quote(self.key_file)}"] if self.key_file else []

    def _ns_flag(self) -> list[str]:
        return ["--namespace", self.namespace] if self.namespace != "/" else []

    def echo_command(self, topic: str = topics.STATUS) -> str:
        """The exact command a second shell runs to see this run's `topic`."""
        env = f"{DOMAIN_ENV}={self.env.get(DOMAIN_ENV)}"
        args = [*self._ns_flag(), topics.resolve(topic, self.namespace)]
        return f"{env} dhc-echo {shlex.join(args)}"

    def cleanup(self, code: int) -> bool:
        """Remove a temporary log folder after a good run (code 0); True if it went."""
        if self.temp_logs and code == 0 and os.path.isdir(self.log_dir):
            shutil.rmtree(self.log_dir, ignore_errors=True)
            return True
        return False

    def _start_observers(self) -> None:
        py = sys.executable
        if self.record:
            cmd = [
                py,
                "-m",
                "dhc_ros.tools.record",
                self.record,
                "--until-done",
                "--expect-agents",
                str(self.num_agents),
                *self._ns_flag(),
            ]
            self.observers["record"] = self._spawn(cmd, "record")
            self._wait_for_line("record", READY_LINE, 60.0)
        if self.view:
            # The view draws on the launcher's own stdout (its terminal), not into a log.
            self.observers["view"] = self._spawn(
                [py, "-m", "dhc_ros.tools.terminal_view", *self._ns_flag()], None, stdout=sys.stdout
            )

    def _wait_for_line(self, name: str, text: str, timeout: float, required: bool = True) -> bool:
        """Until an observer's log holds `text`; False if an agent died or (not `required`) time ran out."""
        path, proc = os.path.join(self.log_dir, f"{name}.log"), self.observers[name]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with contextlib.suppress(OSError), open(path) as f:
                if text in f.read():
                    return True
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with code {proc.returncode}{self._log_tail(name)}")
            if any(p.poll() is not None for p in self.agents.values()):
                return False  # wait() reports it
            time.sleep(0.05)
        if required:
            raise RuntimeError(f"{name} did not start within {timeout:.0f} s{self._log_tail(name)}")
        self._say(f"dhc-launch: {name} has not seen every agent after {timeout:.0f} s; starting the world anyway")
        return False

    def start(self) -> None:
        self._start_observers()
        if not self.record:
            # First, so it holds a low DDS participant id: every agent's discovery reaches ids
            # 0..119 of the domain, so a run of more than 119 agent processes joins only if the
            # world is among them (dhc_msgs_py.ros_env). The world waits for its agents anyway.
            self._start_world()
        py = sys.executable
        agent_args = [
            *self._ns_ros_args(),
            "-p",
            f"checkpoint:={self._quote(self.checkpoint)}",
            *params.to_ros_args(self.agent_config),
            *self._key_ros_args(),
        ]
        if self.single_process:
            ids = f"0-{self.num_agents - 1}"
            self.agents["agents"] = self._spawn(
                [py, "-m", "dhc_ros.agent.node", "--ids", ids, "--ros-args", *agent_args], "agents"
            )
        else:
            for i in range(self.num_agents):
                cmd = [py, "-m", "dhc_ros.agent.node", "--ros-args", "-p", f"agent_id:={i}", *agent_args]
                self.agents[f"agent_{i}"] = self._spawn(cmd, f"agent_{i}")
        if self.record:
            # The world starts ticking once the agents and it see each other; by starting it only once the
            # recorder sees every agent, and (observers, recorder) holding tick 0 until the recorder and the
            # view listen to the world on every topic, the recording has every tick from 0.
            self._wait_for_line("record", LINKED_LINE, 60.0, required=False)
            self._start_world()

    def _start_world(self) -> None:
        world_cmd = [sys.executable, "-m", "sim_world.node.world_node", "--ros-args", *self._ns_ros_args()]
        world_cmd += params.to_ros_args(self.world_config) + self._key_ros_args()
        if self.observers:
            world_cmd += ["-p", f"observers:={len(self.observers)}"]
        if self.record:
            world_cmd += ["-p", "recorder:=true"]
        self.world = self._spawn(world_cmd, None, stdout=subprocess.PIPE)
        self._reader = threading.Thread(target=self._read_world, daemon=True)
        self._reader.start()

    @staticmethod
    def _quote(text: str) -> str:
        return "'" + text.replace("'", "''") + "'"

    def _read_world(self) -> None:
        assert self.world is not None and self.world.stdout is not None
        with open(os.path.join(self.log_dir, "world.log"), "w") as log:
            for raw in self.world.stdout:
                line = raw.decode(errors="replace").rstrip("\n")
                log.write(line + "\n")
                log.flush()  # others (tests, tail -f) follow the world's progress through this file
                if line.startswith(RESULT_PREFIX):
                    summary = json.loads(line[len(RESULT_PREFIX) :])
                    self.results.append(summary)
                    if self.on_result:
                        self.on_result(summary)
                elif self.echo and "RTPS_TRANSPORT_SHM" not in line:
                    print(line, flush=True)

    def wait(self, timeout: float | None = None) -> int:
        """Until the world exits (its code; 128 + N for signal N), an agent fails at start-up (2), every
        agent has exited (1), or `timeout` (124)."""
        assert self.world is not None
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            code = self.world.poll()
            if code is not None:
                if self._reader:
                    self._reader.join(timeout=5)
                return self._world_exit(code)
            for name, proc in self.agents.items():
                rc = proc.poll()
                if rc is not None and (name, rc) not in self.dead_agents:
                    self.dead_agents.append((name, rc))
                    self._say(f"dhc-launch: {name} exited with code {rc}{self._log_tail(name)}")
                    if rc == 2 and not self.results:  # refused its configuration: the run cannot be right
                        return 2
            if self.agents and all(p.poll() is not None for p in self.agents.values()):
                self._say(
                    f"dhc-launch: every agent has exited; stopping the world after {len(self.results)} episode(s)"
                )
                return 1
            if end is not None and time.monotonic() > end:
                self._say(f"dhc-launch: --timeout {timeout:g} s reached; stopping")
                return 124
            time.sleep(0.1)

    def _world_exit(self, code: int) -> int:
        """The world's exit as the launch's: named unless 0, a signal as 128 + its number."""
        if code < 0:
            self._say(f"dhc-launch: the world was killed by {signal.Signals(-code).name}{self._log_tail('world')}")
            return 128 - code
        if code != 0:
            self._say(f"dhc-launch: the world exited with code {code}{self._log_tail('world')}")
        return code

    def _log_tail(self, name: str, lines: int = 5) -> str:
        try:
            with open(os.path.join(self.log_dir, f"{name}.log")) as f:
                tail = [ln for ln in f.read().splitlines() if "RTPS_TRANSPORT_SHM" not in ln][-lines:]
        except OSError:
            return ""
        return ("\n  " + "\n  ".join(tail)) if tail else ""

    def _say(self, text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def pids(self) -> list[int]:
        procs = ([self.world] if self.world else []) + list(self.agents.values()) + list(self.observers.values())
        return [p.pid for p in procs]

    def stop(self, grace: float = 5.0) -> None:
        """SIGTERM every process group, then SIGKILL what is left after `grace`, and reap."""
        procs = ([self.world] if self.world else []) + list(self.agents.values())
        for p in procs:
            self._signal_group(p, signal.SIGTERM)
        self._wait_all(procs, grace)
        for p in procs:
            self._signal_group(p, signal.SIGKILL)  # also anything the child left in its group
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._say(f"dhc-launch: process {p.pid} did not die")
        self._stop_observers(grace)

    def _stop_observers(self, grace: float) -> None:
        """The recorder and the view end by themselves once the world says all done; else SIGTERM
        (the recorder then closes its file properly), SIGKILL after `grace`."""
        self._wait_all(self.observers.values(), 3.0)
        for p in self.observers.values():
            self._signal_group(p, signal.SIGTERM)
        self._wait_all(self.observers.values(), grace)
        for name, p in self.observers.items():
            self._signal_group(p, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)
            if p.returncode not in (0, None, -signal.SIGTERM):
                self._say(f"dhc-launch: {name} exited with code {p.returncode}{self._log_tail(name)}")

    def _wait_all(self, procs, seconds: float) -> None:
        """Until every process exited, `seconds` passed, or a second Ctrl-C asks to hurry."""
        end = time.monotonic() + seconds
        while not self.hurry and time.monotonic() < end and any(p.poll() is None for p in procs):
            time.sleep(0.05)

    @staticmethod
    def _signal_group(p: subprocess.Popen, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, sig)

    def run(self, timeout: float | None = None) -> int:
        """Start, wait, stop: the world's exit code (0 when every episode ran). A temporary log
        folder is removed after a good run and kept after a failed one (its messages name it)."""
        code = 1
        try:
            self.start()
            code = self.wait(timeout)
            return code
        finally:
            self.stop()
            self.cleanup(code)


class _Interrupted(BaseException):  # as KeyboardInterrupt: no `except Exception` swallows it
    """The first SIGINT or SIGTERM: the run stops, every process is signalled and reaped."""


class _Signals:
    """SIGINT and SIGTERM: the first one raises `_Interrupted` while the run goes on (`armed`); any
    later one, or one that comes while stopping, only makes the stop skip its grace periods."""

    def __init__(self, launch: Launch):
        self.launch = launch
        self.signum: int | None = None
        self.armed = True
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self)

    def __call__(self, signum, _frame) -> None:
        first = self.signum is None
        if first:
            self.signum = signum
        if first and self.armed:
            self.armed = False
            raise _Interrupted
        if not self.launch.hurry:
            self.launch.hurry = True
            print("dhc-launch: stopping at once", file=sys.stderr, flush=True)

    @property
    def code(self) -> int:
        return 128 + self.signum if self.signum is not None else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dhc-launch",
        description="Run the DHC world and one ROS node per agent as separate processes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--checkpoint", default="", help="checkpoint of every agent (default: the shipped model)")
    parser.add_argument(
        "--untrained", type=int, metavar="SEED", help="run a randomly initialised network instead (tests, benchmarks)"
    )
    parser.add_argument("--single-process", action="store_true", help="host all agent nodes in one process")
    parser.add_argument("--log-dir", default=None, help="keep the children's logs here (default: a temporary folder)")
    parser.add_argument(
        "--keep-logs",
        action="store_true",
        help="keep the temporary log folder after a good run (a failed run keeps it)",
    )
    parser.add_argument(
        "--namespace",
        default="",
        metavar="NAME",
        help="run the whole simulation under /NAME (topics /NAME/dhc/...), beside others in the same domain",
    )
    parser.add_argument("--timeout", type=float, default=None, help="give up after this many seconds")
    parser.add_argument("--record", default="", metavar="OUT.mcap", help="record every project topic to this MCAP file")
    parser.add_argument("--view", action="store_true", help="draw the grid live in this terminal")
    parser.add_argument(
        "--key-file",
        default="",
        metavar="KEY",
        help="sign every message with this shared key (HMAC-SHA256) and drop unsigned ones (README: threat model)",
    )
    params.add_arguments(parser, WorldConfig)
    params.add_arguments(parser, AgentConfig, skip=("comm",))  # --comm: WorldConfig's, given to both
    # No fixed default: a MovingAI scenario says how many agents it has, random instances get WorldConfig's.
    parser.set_defaults(agents=None)
    for action in parser._actions:
        if action.dest == "agents":
            action.help = f"agents of random instances (default {WorldConfig.agents}) or MovingAI ones (default: all)"
    return parser


def world_config(ns: argparse.Namespace) -> WorldConfig:
    """The world's config from the command line; a MovingAI run without --agents takes the scenario's count."""
    if ns.agents is None:
        ns.agents = count_scenario_agents(ns.scen) if ns.map and ns.scen else WorldConfig.agents
    world = params.from_namespace(WorldConfig, ns)
    if world.result_path:
        world.result_path = os.path.abspath(world.result_path)
    return world


def _launch_from_args(ns: argparse.Namespace) -> Launch:
    """The `Launch` a command line asks for; ValueError / InstanceError for a mistake in it."""
    world = world_config(ns)
    agent = params.from_namespace(AgentConfig, ns)
    if ns.record and not ns.record.endswith(".mcap"):
        raise ValueError(f"--record {ns.record}: the recording must be a .mcap file")
    if ns.log_dir and os.path.exists(ns.log_dir) and not os.path.isdir(ns.log_dir):
        raise ValueError(f"--log-dir {ns.log_dir}: exists and is not a folder")
    namespace = topics.normalize_namespace(ns.namespace)
    # One rule for the domain: ROS_DOMAIN_ID, else the default every standalone tool uses.
    env = setup_ros_env(env=dict(os.environ))
    if not claim_simulation(env[DOMAIN_ENV], namespace):
        raise ValueError(
            f"another dhc-launch on this host runs the simulation under {namespace} in {DOMAIN_ENV}={env[DOMAIN_ENV]}; "
            "give this one --namespace NAME or another ROS_DOMAIN_ID"
        )
    checkpoint = f"{UNTRAINED}:{ns.untrained}" if ns.untrained is not None else ns.checkpoint
    # With the view on, the world's progress lines would scroll the frame away: they stay in world.log.
    return Launch(
        world,
        checkpoint,
        ns.single_process,
        agent,
        ns.log_dir,
        echo=not ns.view,
        env=env,
        record=ns.record,
        view=ns.view,
        namespace=namespace,
        keep_logs=ns.keep_logs,
        key_file=ns.key_file,
    )


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    try:
        launch = _launch_from_args(ns)
    except (ValueError, InstanceError) as err:
        print(f"dhc-launch: {err}", file=sys.stderr)
        return 2
    # SIGINT too, as `ros2 launch` does: a launcher started from a script (`dhc-launch &`) inherits an
    # ignored SIGINT, and `kill -INT` would otherwise do nothing while the whole run goes on.
    signals = _Signals(launch)
    logs = launch.log_dir + (" (removed after a good run; --keep-logs keeps it)" if launch.temp_logs else "")
    print(
        f"dhc-launch: world + {launch.num_agents} agents "
        f"({'one process' if ns.single_process else 'one process each'}, comm {launch.world_config.comm}), "
        f"network: {describe(launch.checkpoint)}, "
        f"{describe_env(launch.env)}, namespace {launch.namespace}, logs in {logs}\n"
        f"dhc-launch: to watch from another shell: {launch.echo_command()}",
        flush=True,
    )
    code = 1
    try:
        launch.start()
        code = launch.wait(ns.timeout)
    except RuntimeError as err:  # an observer (recorder) that could not start
        print(f"dhc-launch: {err}", file=sys.stderr, flush=True)
        code = 2
    except _Interrupted:
        name = signal.Signals(signals.signum).name
        print(f"dhc-launch: {name}, stopping every process (again: at once)", file=sys.stderr, flush=True)
        code = signals.code
    finally:
        signals.armed = False
        launch.stop()
    solved = sum(r["success"] for r in launch.results)
    if launch.record and os.path.exists(launch.record):
        print(f"dhc-launch: recording in {launch.record}", flush=True)
    if not launch.cleanup(code) and launch.temp_logs:
        print(f"dhc-launch: the run failed; its logs stay in {launch.log_dir}", flush=True)
    if any(r.get("lifelong") for r in launch.results):
        mean = sum(r["throughput"] for r in launch.results) / len(launch.results)
        print(
            f"dhc-launch: {len(launch.results)} lifelong episode(s) ran, throughput {mean:.3f}; exit {code}", flush=True
        )
    else:
        print(f"dhc-launch: {len(launch.results)} episode(s) ran, {solved} solved; exit {code}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
