"""QoS profiles, one per kind of traffic.

- Latched (map, episode announcement, readiness, result): reliable + transient local,
  depth 1, so a node that joins late (a restarted agent, `dhc-echo`) still gets the
  current value, and the world never has to re-send it.
- Tick traffic (sensing, comm, action): reliable, volatile. Reliable because a lost
  sample would stall a tick until a timeout; the lossy-link test hook lives in the relay,
  where drops are deliberate and counted. Volatile because a late joiner must not be fed
  old ticks.
- Inbox: like tick traffic but deeper. The relay writes one bundle per receiver and round,
  but a late sender's message follows alone, and a relay without bundling writes one sample
  per in-range sender in a burst; KEEP_LAST must hold a whole burst or the oldest would be
  overwritten before the reader took it.
- The tick topics' publishers and subscriptions are created without rclpy's default QoS
  event handlers (the nodes pass `use_default_callbacks=False`): the profiles here are the
  only ones the stack uses, so an incompatibility cannot arise among its own nodes, and each
  handler is one more entity for the executor to watch (two per endpoint, hundreds at 64
  agents). The latched and status topics, where outside tools connect, keep them.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Seconds a world or an agent listens on a latched topic before it takes its place (a world
# announces, an agent says it is ready): another world's announcement, or another process's
# readiness under the same agent id, must reach a newcomer within this. On a quiet host 1.5 s was
# too short (a second world started beside the first in 3 of 3 runs: discovery with the unicast
# peer list, then the writer's heartbeat to a late reader); 4 s held.
CLAIM_S = 4.0

LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# The world reads everyone's latched readiness on one topic. A keyless topic is one DDS
# instance, so a reader's KEEP_LAST depth is shared by all writers: with depth 1 a burst of
# latched samples from 64 agents would overwrite each other before the callback ran.
LATCHED_MANY_WRITERS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1024,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

TICK = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=16,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# Direct mode: an agent subscribes to a neighbour's comm topic the tick it first senses it, when that
# neighbour may already have published its messages of the tick. Transient local with the last two
# samples (both rounds of a tick) hands them to the new subscription as it matches, instead of the
# agent waiting `msg_timeout` for a message it can no longer get. Readers that are volatile (the
# world's relay, dhc-echo, dhc-record) stay compatible with these writers.
COMM_DIRECT = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=2,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

INBOX = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=128,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

STATUS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def describe(profile: QoSProfile) -> str:
    """Short text such as `reliable, transient local, keep last 1`."""
    rel = "reliable" if profile.reliability == ReliabilityPolicy.RELIABLE else "best effort"
    dur = "transient local" if profile.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile"
    return f"{rel}, {dur}, keep last {profile.depth}"
