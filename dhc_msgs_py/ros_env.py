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

_held_locks: dict[int, int] = {}
_held_simulations: list[int] = []  # lock fds, held until the process exits


def claim_free_domain(rng: random.Random | None = None) -> int:
    """Lock and return a domain id no other dhc_ros process on this host holds."""
    os.makedirs(LOCK_DIR, exist_ok=True)
    ids = [d for d in CLAIMABLE if d != DEFAULT_DOMAIN_ID]
    (rng or random.Random(os.getpid() ^ int.from_bytes(os.urandom(4), "little"))).shuffle(ids)
    for domain in ids:
        if domain in _held_locks:
            continue
        fd = os.open(os.path.join(LOCK_DIR, f"{domain}.lock"), os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held_locks[domain] = fd
        return domain
    raise RuntimeError(f"no free ROS domain id in {CLAIMABLE.start}..{CLAIMABLE.stop - 1} (locks in {LOCK_DIR})")


def setup_ros_env(fresh_domain: bool = False, env: dict | None = None) -> dict:
    """Set the two variables in `env` (default `os.environ`) unless already set; return it.

    `fresh_domain`: a domain claimed for this process instead of DEFAULT_DOMAIN_ID.
    """
    env = os.environ if env is None else env
    env.setdefault(RANGE_ENV, "LOCALHOST")
    if not env.get(DOMAIN_ENV):
        env[DOMAIN_ENV] = str(claim_free_domain() if fresh_domain else DEFAULT_DOMAIN_ID)
    return env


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
