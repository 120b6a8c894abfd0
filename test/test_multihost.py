"""The README's "agents on several machines", on one machine: three hosts as network namespaces.

Each test builds its own namespaces (unique names): a bridge namespace holding a Linux bridge, and
three host namespaces, each joined to the bridge by one veth pair created inside the bridge namespace
(nothing is added to the root namespace). The hosts carry private addresses 10.203.<x>.1/.2/.3 that
exist only inside them; there is no default route anywhere, so nothing can leave. The world runs
on host 1, agents 0-3 in one process on host 2, agents 4-7 in one process on host 3, all in a ROS
domain claimed for the test (/dev/shm is shared across namespaces), with UDPv4 as Fast DDS's only
transport, so every message crosses the veths. Discovery: SUBNET, or LOCALHOST plus ROS_STATIC_PEERS
(the other hosts' addresses). Processes are killed and namespaces deleted in `finally`.

With `comm` direct the agents subscribe to each other's comm topics, so agents 0-3 and 4-7 talk
across the bridge without the world in between. Each node process is checked to run in its host's
namespace, so nothing of a run can reach the root namespace's interfaces (eth0); the root
namespace's default-route counters are printed beside the veths' (they move only with the
machine's other traffic).

Needs root and `ip netns`; skipped with the reason otherwise. Run only these: `pytest -m netns -s`
(`-s` shows the packet counts and the root namespace's default-route interface counters).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dhc_msgs_py.ros_env import claim_free_domain
from dhc_ros.policy.loader import load_policy
from dhc_ros.runtime.centralized import run_episode
from sim_world.node.world_core import WorldConfig, load_instances

pytestmark = [pytest.mark.netns, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
INSTANCES = str(ROOT / "data" / "quickstart_40x40_8agents.npz")
MAX_STEPS = 256
RUN_DEADLINE = 150.0  # seconds for one run: agents starting (torch, model) on a loaded machine, then the episode
HOST_IF = "dhc0"  # the veth end inside each host namespace
ROS_VARS = (
    "ROS_DOMAIN_ID",
    "ROS_AUTOMATIC_DISCOVERY_RANGE",
    "ROS_STATIC_PEERS",
    "ROS_LOCALHOST_ONLY",
    "FASTDDS_BUILTIN_TRANSPORTS",
    "FASTRTPS_DEFAULT_PROFILES_FILE",
    "FASTDDS_DEFAULT_PROFILES_FILE",
)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=20)


def _netns_unavailable() -> str | None:
    """Why namespaces cannot be built here, or None: a scratch namespace with a veth pair is tried."""
    if os.name != "posix" or os.geteuid() != 0:
        return "needs root (builds network namespaces)"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip`"
    probe = f"dhcprobe{secrets.token_hex(3)}"
    try:
        made = _ip("netns", "add", probe, check=False)
        if made.returncode != 0:
            return f"`ip netns add` failed: {made.stderr.strip()}"
        veth = _ip("-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1", check=False)
        if veth.returncode != 0:
            return f"no veth pairs in a namespace: {veth.stderr.strip()}"
        return None
    finally:
        _ip("netns", "del", probe, check=False)


@pytest.fixture(scope="module")
def netns_ok():
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)


class Topology:
    """A bridge namespace and host namespaces `w` (world), `a`, `b` (agents), veth pairs between them."""

    HOSTS = ("w", "a", "b")

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.subnet = random.randint(0, 255)
        self.bridge = f"dhcbr{tag}"
        self.ns = {h: f"dhc{h}{tag}" for h in self.HOSTS}
        self.addr = {h: f"10.203.{self.subnet}.{k + 1}" for k, h in enumerate(self.HOSTS)}
        self.port = {h: f"v{h}" for h in self.HOSTS}  # the veth end in the bridge namespace
        self.made: list[str] = []

    def create(self) -> None:
        for ns in (self.bridge, *self.ns.values()):
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
        _ip("-n", self.bridge, "link", "set", "br0", "up")
        for h in self.HOSTS:
            # Created in the bridge namespace with its peer placed straight into the host's: no end
            # ever exists in the root namespace.
            port = self.port[h]
            _ip("-n", self.bridge, "link", "add", port, "type", "veth", "peer", "name", HOST_IF, "netns", self.ns[h])
            _ip("-n", self.bridge, "link", "set", port, "master", "br0")
            _ip("-n", self.bridge, "link", "set", port, "up")
            _ip("-n", self.ns[h], "addr", "add", f"{self.addr[h]}/24", "dev", HOST_IF)
            _ip("-n", self.ns[h], "link", "set", HOST_IF, "up")

    def remove(self) -> list[str]:
        """Delete every namespace made (their veths go with them); the names that would not go."""
        left = []
        for ns in reversed(self.made):
            if _ip("netns", "del", ns, check=False).returncode != 0:
                left.append(ns)
        self.made = left
        return left

    def links(self, ns: str) -> dict[str, dict]:
        return {d["ifname"]: d for d in json.loads(_ip("-n", ns, "-s", "-j", "link", "show").stdout)}

    def routes(self, ns: str) -> list[dict]:
        return json.loads(_ip("-n", ns, "-j", "route", "show", "table", "all").stdout)

    def counters(self) -> dict[str, tuple[int, int]]:
        """(rx, tx) packets of each bridge port (`w`, `a`, `b`) and each host end (`w:dhc0`, ...)."""
        out = {}
        ports = self.links(self.bridge)
        for h in self.HOSTS:
            s = ports[self.port[h]]["stats64"]
            out[h] = (s["rx"]["packets"], s["tx"]["packets"])
            s = self.links(self.ns[h])[HOST_IF]["stats64"]
            out[f"{h}:{HOST_IF}"] = (s["rx"]["packets"], s["tx"]["packets"])
        return out

    def set_link(self, host: str, up: bool) -> None:
        _ip("-n", self.ns[host], "link", "set", HOST_IF, "up" if up else "down")


class Terminated(BaseException):
    """SIGTERM arrived during a test: it unwinds through every `finally` (processes killed, namespaces
    deleted), then the fixture stops the session."""


_signalled: list[int] = []


def _terminated(signum, _frame):
    _signalled.append(signum)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the clean-up short
    raise Terminated(f"signal {signum}")


@pytest.fixture
def topology(netns_ok):
    root_links = _root_links()
    topo = Topology()
    # A CI job stopped with SIGTERM would otherwise end pytest at once and leave the namespaces behind.
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        topo.create()
        yield topo
    finally:
        left = topo.remove()
        signal.signal(signal.SIGTERM, previous)
        assert not left, f"namespaces not removed: {left}"
        if _signalled:
            pytest.exit("SIGTERM: processes stopped and namespaces removed", returncode=128 + signal.SIGTERM)
    assert _root_links() == root_links  # nothing was added to (or left in) the root namespace


def _root_links() -> list[str]:
    return sorted(d["ifname"] for d in json.loads(_ip("-j", "link", "show").stdout))


def _root_uplink() -> tuple[str, int, int]:
    """The root namespace's default-route interface and its (rx, tx) packet counters."""
    routes = json.loads(_ip("-j", "route", "show", "default").stdout)
    dev = routes[0]["dev"] if routes else "eth0"
    stats = Path(f"/sys/class/net/{dev}/statistics")
    if not stats.exists():
        return dev, -1, -1
    return dev, int((stats / "rx_packets").read_text()), int((stats / "tx_packets").read_text())


@pytest.fixture(scope="module")
def reference(netns_ok):
    """The centralized runner on the quickstart instance, the shipped model."""
    (instance,) = load_instances(WorldConfig(instances=INSTANCES, index=0))
    return run_episode(load_policy(), instance, MAX_STEPS)


def _env(domain: int, discovery: str, peers: list[str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ROS_VARS}
    env.update(
        ROS_DOMAIN_ID=str(domain),
        ROS_AUTOMATIC_DISCOVERY_RANGE=discovery,
        FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
        OMP_NUM_THREADS="1",
        PYTHONUNBUFFERED="1",
    )
    if peers:
        env["ROS_STATIC_PEERS"] = ";".join(peers)
    return env


class Run:
    """The world on host `w`, agents 0-3 on `a`, 4-7 on `b`; logs in `tmp`."""

    def __init__(self, topo: Topology, tmp: Path, *, static_peers: bool, world: dict, agent: dict) -> None:
        self.topo = topo
        self.tmp = tmp
        self.static_peers = static_peers
        self.domain = claim_free_domain()  # held by this pytest process until it exits
        self.result_path = tmp / "result.json"
        self.world_params = {"instances": INSTANCES, "index": 0, "result_path": str(self.result_path), **world}
        self.agent_params = agent
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def _spawn(self, name: str, host: str, module: str, extra: list[str], params: dict) -> None:
        others = [self.topo.addr[h] for h in Topology.HOSTS if h != host]
        env = _env(self.domain, "LOCALHOST" if self.static_peers else "SUBNET", others if self.static_peers else [])
        cmd = ["ip", "netns", "exec", self.topo.ns[host], PY, "-m", module, *extra, "--ros-args"]
        for k, v in params.items():
            cmd += ["-p", f"{k}:={v}"]
        self.logs[name] = self.tmp / f"{name}.log"
        with open(self.logs[name], "w") as log:
            self.procs[name] = subprocess.Popen(
                cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

    def start(self) -> None:
        self._spawn("world", "w", "sim_world.node.world_node", [], self.world_params)
        self._spawn("agents_a", "a", "dhc_ros.agent.node", ["--ids", "0-3"], self.agent_params)
        self._spawn("agents_b", "b", "dhc_ros.agent.node", ["--ids", "4-7"], self.agent_params)

    def check_namespaces(self, deadline: float) -> None:
        """Each node process runs in its host's namespace, not the root one: none of its packets can
        reach the root namespace's interfaces (eth0). Checked once `ip netns exec` has become python."""
        root = os.stat("/proc/self/ns/net").st_ino
        for name, proc in self.procs.items():
            host = {"world": "w", "agents_a": "a", "agents_b": "b"}[name]
            while "python" not in os.path.basename(os.readlink(f"/proc/{proc.pid}/exe")):
                assert time.monotonic() < deadline and proc.poll() is None, f"{name} never started\n{self.tails()}"
                time.sleep(0.05)
            inode = os.stat(f"/proc/{proc.pid}/ns/net").st_ino
            assert inode == os.stat(f"/run/netns/{self.topo.ns[host]}").st_ino and inode != root, name

    def wait_world(self, deadline: float) -> int:
        world = self.procs["world"]
        while time.monotonic() < deadline:
            if world.poll() is not None:
                return world.returncode
            for name in ("agents_a", "agents_b"):
                code = self.procs[name].poll()
                assert code is None, f"{name} exited with {code} before the world finished\n{self.tails()}"
            time.sleep(0.2)
        raise AssertionError(f"the world did not finish in time\n{self.tails()}")

    def wait_tick(self, tick: int, deadline: float) -> None:
        """Until the world's progress output shows a tick >= `tick` (it prints about twice a second)."""
        while time.monotonic() < deadline:
            for line in self.logs["world"].read_text(errors="replace").splitlines():
                parts = line.split()
                is_tick = len(parts) > 3 and parts[0] == "episode" and parts[2] == "tick"
                if is_tick and int(parts[3].split("/")[0]) >= tick:
                    return
            assert self.procs["world"].poll() is None, f"the world ended before tick {tick}\n{self.tails()}"
            time.sleep(0.2)
        raise AssertionError(f"the world never reached tick {tick}\n{self.tails()}")

    def stop(self) -> None:
        """SIGTERM every process group, SIGKILL what is left after a few seconds; bounded."""
        for proc in self.procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        end = time.monotonic() + 8.0
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, end - time.monotonic()))
        for proc in self.procs.values():
            _signal_group(proc, signal.SIGKILL)  # the group may hold children even if the leader is gone
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)

    def result(self) -> dict:
        assert self.result_path.exists(), f"no result file\n{self.tails()}"
        data = json.loads(self.result_path.read_text())
        (episode,) = data["episodes"]
        return episode

    def tails(self, lines: int = 25) -> str:
        out = []
        for name, path in self.logs.items():
            text = path.read_text(errors="replace").splitlines() if path.exists() else []
            out.append(f"--- {name} ({path}):\n" + "\n".join(text[-lines:]))
        return "\n".join(out)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def _check_isolated(topo: Topology) -> None:
    """Each namespace holds only loopback and its veth (the bridge: the bridge and its ports), and no
    route leads anywhere but the private subnet and loopback."""
    assert set(topo.links(topo.bridge)) == {"lo", "br0", *topo.port.values()}
    for h in Topology.HOSTS:
        assert set(topo.links(topo.ns[h])) == {"lo", HOST_IF}
        for r in topo.routes(topo.ns[h]):
            assert r["dst"] != "default", r
    for r in topo.routes(topo.bridge):
        assert r["dst"] != "default", r


def _report(label: str, counters: tuple[dict, dict], uplinks: tuple[tuple, tuple], wall: float) -> dict:
    """Print the packet deltas of one run; return those of the veths."""
    before, after = counters
    uplink0, uplink1 = uplinks
    delta = {k: (after[k][0] - before[k][0], after[k][1] - before[k][1]) for k in before}
    dev = uplink0[0]
    print(
        f"\n[{label}] wall {wall:.1f} s; packets (rx, tx) per veth: "
        + ", ".join(f"{k} {v}" for k, v in delta.items())
        + f"; root namespace {dev}: rx +{uplink1[1] - uplink0[1]}, tx +{uplink1[2] - uplink0[2]}"
        " (the machine's other traffic included)"
    )
    return delta


def _check_crossed(delta: dict, minimum: int) -> None:
    for h in Topology.HOSTS:
        rx, tx = delta[h]  # at the bridge port: rx = what host h sent, tx = what it was delivered
        assert rx >= minimum and tx >= minimum, f"host {h}: only {delta[h]} packets on its link"
        assert delta[f"{h}:{HOST_IF}"][1] >= minimum and delta[f"{h}:{HOST_IF}"][0] >= minimum


@pytest.mark.parametrize(
    ("static_peers", "comm"),
    [(False, "relay"), (True, "relay"), (False, "direct")],
    ids=["subnet", "localhost_static_peers", "subnet_direct"],
)
def test_three_hosts_equal_centralized(topology, tmp_path, reference, static_peers, comm):
    """World, agents 0-3 and agents 4-7 on three hosts solve the quickstart instance exactly as the
    centralized runner does, tick for tick, with no timeout, every message over the veths; with comm
    direct the agents of the two agent hosts subscribe to each other across the bridge."""
    uplink0 = _root_uplink()
    _check_isolated(topology)
    before = topology.counters()
    run = Run(
        topology,
        tmp_path,
        static_peers=static_peers,
        # Fault limits, not pacing: a loaded machine must not turn a slow tick into a skipped message.
        world={"max_steps": MAX_STEPS, "action_timeout": 30.0, "join_timeout": 120.0, "trace": "true", "comm": comm},
        agent={"msg_timeout": 10.0, "comm": comm},
    )
    t0 = time.monotonic()
    try:
        run.start()
        run.check_namespaces(t0 + RUN_DEADLINE)
        code = run.wait_world(t0 + RUN_DEADLINE)
        wall = time.monotonic() - t0
        assert code == 0, run.tails()
        ep = run.result()
    finally:
        run.stop()
    after = topology.counters()
    label = ("static peers" if static_peers else "subnet") + f", comm {comm}"
    delta = _report(label, (before, after), (uplink0, _root_uplink()), wall)

    assert ep["absent_at_start"] == [], run.tails()
    assert (ep["success"], ep["steps"]) == (reference.success, reference.steps)
    np.testing.assert_array_equal(np.asarray(ep["actions"]).reshape(-1, 8), reference.actions)
    np.testing.assert_array_equal(np.asarray(ep["positions"]).reshape(-1, 8, 2), reference.positions)
    for key in ("action_timeouts", "msg_timeouts", "missing_actions", "late_actions", "rejoins"):
        assert ep[key] == [0] * 8, (key, ep[key])
    assert ep["malformed"] == {}
    assert ep["comm"] == comm
    if comm == "direct":
        assert ep["relay"]["received"] == 0 and ep["relay"]["forwarded"] == 0  # the world carried no message
    # Every tick sends each agent a sensing and takes its action, and every message crosses a veth:
    # each link carried at least one packet per tick and direction.
    _check_crossed(delta, reference.steps)


def test_agents_link_down_two_seconds(topology, tmp_path):
    """Agents 4-7's link goes down for two seconds mid-episode: their actions time out, they rejoin
    once it is back, and the episode still finishes."""
    max_steps = 60
    uplink0 = _root_uplink()
    before = topology.counters()
    run = Run(
        topology,
        tmp_path,
        static_peers=False,
        # Slow ticks, so that the outage falls mid-episode, and an action timeout well inside it; the
        # relay's bundle wait and the agents' message timeout short enough that agents 0-3, waiting for
        # their silent neighbours in both rounds of a tick, still answer inside the action timeout.
        world={
            "max_steps": max_steps,
            "tick_rate": 5.0,
            "action_timeout": 1.2,
            "bundle_wait": 0.1,
            "join_timeout": 120.0,
        },
        agent={"msg_timeout": 0.3},
    )
    t0 = time.monotonic()
    down = False
    try:
        run.start()
        run.wait_tick(8, t0 + RUN_DEADLINE)
        topology.set_link("b", up=False)
        down = True
        time.sleep(2.0)
        topology.set_link("b", up=True)
        down = False
        code = run.wait_world(t0 + RUN_DEADLINE)
        wall = time.monotonic() - t0
        assert code == 0, run.tails()
        ep = run.result()
    finally:
        if down:
            topology.set_link("b", up=True)
        run.stop()
    after = topology.counters()
    delta = _report("link down", (before, after), (uplink0, _root_uplink()), wall)
    print(
        f"[link down] steps {ep['steps']} success {ep['success']}; action_timeouts {ep['action_timeouts']}, "
        f"rejoins {ep['rejoins']}, missing_actions {ep['missing_actions']}, msg_timeouts {ep['msg_timeouts']}"
    )

    assert ep["success"] or ep["steps"] == max_steps
    assert len(ep["positions"]) == ep["steps"] + 1
    for i in range(4, 8):
        assert ep["action_timeouts"][i] >= 1, (i, ep["action_timeouts"])
        assert ep["rejoins"][i] >= 1, (i, ep["rejoins"])
        assert ep["missing_actions"][i] >= 1
    # Agents 4-7 acted again after the outage: they did not stay for the rest of the episode.
    assert max(ep["missing_actions"][4:]) < ep["steps"] - 8
    _check_crossed(delta, 8)
