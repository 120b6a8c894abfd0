"""ROS environment for every script and test: discovery stays on this host, in a domain of our own.

DDS discovery stays on this host unless the user widens it (ROS_AUTOMATIC_DISCOVERY_RANGE,
default LOCALHOST). One rule for the domain: every tool (dhc-launch, dhc-world, dhc-agent,
dhc-echo, dhc-record, dhc-swap-checkpoint) uses ROS_DOMAIN_ID when it is set and
DEFAULT_DOMAIN_ID otherwise, so a second shell finds a run without being told more. Runs
that nobody watches from outside (dhc-eval --runtime ros, the library's `Launch` for tests
and benchmarks) claim a free domain of their own when none is set, so they never meet a
user's run. Two simulations can share one domain under different namespaces
(`dhc-launch --namespace NAME`); `claim_simulation` keeps two launches from running the
same one.

A claim is an exclusive `flock` on /tmp/dhc_ros_domains/<id>.lock held for the life of
the process (children inherit the variable, not the lock; the parent outlives them).

Many processes on one host: with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps (Jazzy)
turns multicast off and sends its discovery announcements to 127.0.0.1 on the ports of
participant ids 0..31 only (its UDP transport's `maxInitialPeersRange = 32`). Two participants
with ids of 32 and above never hear of each other: since the world starts after its agents,
a run of 33 or more agent processes never joined (agent 32 onwards never saw the world).
`setup_ros_env` therefore gives Fast DDS a default profile (FASTRTPS_DEFAULT_PROFILES_FILE,
unless the user set one) listing the discovery ports of every participant id of the domain,
0..PARTICIPANT_IDS - 1, as initial peers; the ports of one domain hold no more ids than that
without reaching into the next domain's. A participant takes the first free slot (Fast DDS
tries `mutation_tries` ports, 100 by default: the 102nd process of a domain got no discovery
port at all, so a 128-agent run never joined); the profile lets it try MUTATION_TRIES, so
participants past the 120th take slots of the next domain's ports, where the world (started
first, a low id) still hears them and answers. Fast DDS 2.14 does not check a participant's
domain in discovery, so a launch of more than PARTICIPANT_IDS processes claims the next
domain as well (`claim_free_domain(span=2)`), keeping other runs off those ports.

The same profile carries the data over loopback UDP instead of Fast DDS's shared memory
(the participants announce a 127.0.0.1 UDP locator only, so no peer pushes into their
shared-memory ports). With tens of processes on a loaded host a listener is often not
scheduled within the shared-memory port's health-check timeout (1 s); the port is then
"regenerated", and Fast DDS 2.14 could hang for good there (seen: processes stuck in
SharedMemManager::Port::regenerate_port at start-up; eProsima/Fast-DDS#6484).

`StopSignals` is how every node process ends on a signal: rclpy's own handlers shut the
context down and leave the cause unknown, so a tool could not exit 130 on SIGINT and 143
on SIGTERM as shells and supervisors expect.
"""

from __future__ import annotations

import fcntl
import os
import random
import signal

DOMAIN_ENV = "ROS_DOMAIN_ID"
RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DEFAULT_DOMAIN_ID = 42
# Ids above 101 collide with Linux's ephemeral port range under the default DDS port mapping.
CLAIMABLE = range(1, 102)
LOCK_DIR = "/tmp/dhc_ros_domains"
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
RMW_ENV = "RMW_IMPLEMENTATION"
STATIC_PEERS_ENV = "ROS_STATIC_PEERS"
PEERS_PREFIX = "fastdds_localhost_v3_"  # + domain + ".xml", in LOCK_DIR
# RTPS's port mapping (spec 9.6.1.1, Fast DDS's defaults): discovery unicast port of participant p
# in domain d = PORT_BASE + DOMAIN_GAIN * d + UNICAST_OFFSET + PARTICIPANT_GAIN * p.
PORT_BASE, DOMAIN_GAIN, UNICAST_OFFSET, PARTICIPANT_GAIN = 7400, 250, 10, 2
PARTICIPANT_IDS = (DOMAIN_GAIN - UNICAST_OFFSET) // PARTICIPANT_GAIN  # 120: ids 0..119 stay in their domain
MUTATION_TRIES = 2 * PARTICIPANT_IDS  # ports a participant tries for its discovery slot

_held_locks: dict[int, int] = {}
_held_simulations: list[int] = []  # lock fds, held until the process exits


def claim_free_domain(rng: random.Random | None = None, span: int = 1) -> int:
    """Lock and return a domain id no other dhc_ros process on this host holds; with `span` > 1 the
    `span - 1` domains after it are locked too (a run whose participants fill more than one domain's
    ports, module docstring)."""
    os.makedirs(LOCK_DIR, exist_ok=True)
    ids = [d for d in CLAIMABLE if d != DEFAULT_DOMAIN_ID and DEFAULT_DOMAIN_ID not in range(d, d + span)]
    ids = [d for d in ids if d + span - 1 in CLAIMABLE]
    (rng or random.Random(os.getpid() ^ int.from_bytes(os.urandom(4), "little"))).shuffle(ids)
    for domain in ids:
        got = []
        for d in range(domain, domain + span):
            fd = _lock(d) if d not in _held_locks else None
            if fd is None:
                break
            got.append((d, fd))
        if len(got) == span:
            _held_locks.update(got)
            return domain
        for _, fd in got:
            os.close(fd)  # closing the descriptor releases its lock
    raise RuntimeError(f"no free ROS domain id in {CLAIMABLE.start}..{CLAIMABLE.stop - 1} (locks in {LOCK_DIR})")


def _lock(domain: int) -> int | None:
    fd = os.open(os.path.join(LOCK_DIR, f"{domain}.lock"), os.O_CREAT | os.O_RDWR, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def setup_ros_env(fresh_domain: bool = False, env: dict | None = None, participants: int = 1) -> dict:
    """Set the two variables in `env` (default `os.environ`) unless already set; return it.

    `fresh_domain`: a domain claimed for this process instead of DEFAULT_DOMAIN_ID; `participants`
    (processes of the run) beyond PARTICIPANT_IDS claim the next domain too.
    """
    env = os.environ if env is None else env
    env.setdefault(RANGE_ENV, "LOCALHOST")
    if not env.get(DOMAIN_ENV):
        span = 1 + (participants - 1) // PARTICIPANT_IDS
        env[DOMAIN_ENV] = str(claim_free_domain(span=span) if fresh_domain else DEFAULT_DOMAIN_ID)
    _set_localhost_peers(env)
    return env


def _set_localhost_peers(env: dict) -> None:
    """Point Fast DDS at the profile listing every participant id of the domain as an initial peer
    (module docstring), for a LOCALHOST run on Fast DDS; a profile of the user's own is left alone.
    So are runs with ROS_STATIC_PEERS: those peers are other hosts, and the profile's loopback-only
    locators would hide this participant from them (seen: no agent of a three-namespace run joined)."""
    if env.get(RANGE_ENV, "").upper() != "LOCALHOST" or env.get(RMW_ENV, "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return
    if env.get(STATIC_PEERS_ENV, "").strip():
        if os.path.basename(env.get(PROFILES_ENV, "")).startswith(PEERS_PREFIX):
            del env[PROFILES_ENV]  # inherited from a parent that had no static peers
        return
    current = env.get(PROFILES_ENV, "")
    if current and not os.path.basename(current).startswith(PEERS_PREFIX):
        return
    try:
        domain = int(env[DOMAIN_ENV])
    except ValueError:
        return  # rcl refuses a bad ROS_DOMAIN_ID itself, naming it
    env[PROFILES_ENV] = localhost_peers_profile(domain)


def discovery_port(domain: int, participant: int) -> int:
    return PORT_BASE + DOMAIN_GAIN * domain + UNICAST_OFFSET + PARTICIPANT_GAIN * participant


def localhost_peers_profile(domain: int) -> str:
    """The path of the Fast DDS profile for `domain` (written once, atomically, if missing)."""
    path = os.path.join(LOCK_DIR, f"{PEERS_PREFIX}{domain}.xml")
    if os.path.isfile(path):
        return path
    locators = "".join(
        f"<locator><udpv4><address>127.0.0.1</address><port>{discovery_port(domain, p)}</port></udpv4></locator>"
        for p in range(PARTICIPANT_IDS)
    )
    text = (
        '<?xml version="1.0" encoding="UTF-8" ?>\n'
        '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
        f'<participant profile_name="dhc_ros_localhost_peers_{domain}" is_default_profile="true">'
        "<rtps><defaultUnicastLocatorList><locator><udpv4><address>127.0.0.1</address></udpv4></locator>"
        f"</defaultUnicastLocatorList><builtin><initialPeersList>{locators}</initialPeersList>"
        f"<mutation_tries>{MUTATION_TRIES}</mutation_tries></builtin></rtps>"
        "</participant>\n"
        "</profiles>\n"
    )
    os.makedirs(LOCK_DIR, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
    return path


def claim_simulation(domain: str, namespace: str) -> bool:
    """Lock (domain, namespace) for this process: False if another dhc-launch on this host runs it."""
    os.makedirs(LOCK_DIR, exist_ok=True)
    name = f"sim-{domain}{namespace.replace('/', '_')}.lock"
    fd = os.open(os.path.join(LOCK_DIR, name), os.O_CREAT | os.O_RDWR, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    _held_simulations.append(fd)
    return True


def describe_env(env: dict | None = None) -> str:
    env = os.environ if env is None else env
    return f"{DOMAIN_ENV}={env.get(DOMAIN_ENV)} {RANGE_ENV}={env.get(RANGE_ENV)}"


def make_executor(context=None, message_info: bool = False):
    """`rclpy.experimental.EventsExecutor`, or the SingleThreadedExecutor with DHC_EXECUTOR=single.

    EventsExecutor queues events instead of rebuilding a wait set of every entity on each
    spin, which made a 64-agent world spend most of its time in the executor. Drive it with
    `spin_once(timeout_sec=...)` only: its `spin()` and a `spin_once()` without a timeout
    (rclpy 7.1.6) run no callback, busy-loop and ignore SIGTERM. `message_info`: the node has
    subscription callbacks that take a MessageInfo, which EventsExecutor cannot pass (its
    spin_once raises SystemError): such a node gets the SingleThreadedExecutor."""
    if message_info or os.environ.get("DHC_EXECUTOR", "events") == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


class StopSignals:
    """SIGINT and SIGTERM ask the spin loop to stop (`requested`); `code` is 128 + the first one's
    number. Install it with `rclpy.init(..., signal_handler_options=SignalHandlerOptions.NO)`:
    the loop, spinning with a timeout, then ends on its own, callbacks never see the context go."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        for sig in self.SIGNALS:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame) -> None:
        if self.signum is None:
            self.signum = signum

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def code(self) -> int:
        return 128 + self.signum if self.signum is not None else 0
