"""Topic names of the stack, in one place.

Per-agent topics live under `/dhc/agent_<i>/` so that a process decodes only what is
addressed to it: an agent subscribes to its own sensing and inbox, never to the other
agents' traffic. The world (with its comm relay) is the only node that subscribes to
every agent's comm and action topics.
"""

from __future__ import annotations

import re

PREFIX = "/dhc"

MAP = f"{PREFIX}/map"  # nav_msgs/OccupancyGrid, latched
EPISODE = f"{PREFIX}/episode"  # std_msgs/Int32MultiArray, latched: episode id, step limit, map crc, goals
READY = f"{PREFIX}/ready"  # std_msgs/Int32MultiArray, latched per writer: an agent's readiness
STATUS = f"{PREFIX}/status"  # std_msgs/Int32MultiArray: episode, tick, agents on goal, positions
RESULT = f"{PREFIX}/result"  # std_msgs/String, latched: JSON summary of the last finished episode

# Standard visualisation types in frame `map`, aligned with MAP (see sim_world.node.visualization).
VIZ_AGENTS = f"{PREFIX}/viz/agents"  # geometry_msgs/PoseArray: poses[i] = agent i, each world status
VIZ_GOALS = f"{PREFIX}/viz/goals"  # geometry_msgs/PoseArray, latched: poses[i] = agent i's goal
VIZ_MARKERS = f"{PREFIX}/viz/markers"  # visualization_msgs/MarkerArray: agents, goals, ids, message links

AGENT_KINDS = ("sensing", "comm", "inbox", "action")

_AGENT_TOPIC = re.compile(rf"^{PREFIX}/agent_(\d+)/({'|'.join(AGENT_KINDS)})$")


def agent_topic(agent: int, kind: str) -> str:
    """`/dhc/agent_<agent>/<kind>` for kind in sensing, comm (agent -> relay), inbox (relay -> agent), action."""
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent topic kind {kind!r}; known: {AGENT_KINDS}")
    if agent < 0:
        raise ValueError(f"agent id must be >= 0, got {agent}")
    return f"{PREFIX}/agent_{agent}/{kind}"


def sensing(agent: int) -> str:
    return agent_topic(agent, "sensing")


def comm(agent: int) -> str:
    return agent_topic(agent, "comm")


def inbox(agent: int) -> str:
    return agent_topic(agent, "inbox")


def action(agent: int) -> str:
    return agent_topic(agent, "action")


def parse_agent_topic(name: str) -> tuple[int, str] | None:
    """`(agent, kind)` of a per-agent topic name, None for any other name."""
    m = _AGENT_TOPIC.match(name)
    return (int(m.group(1)), m.group(2)) if m else None


def is_project_topic(name: str) -> bool:
    return name == PREFIX or name.startswith(PREFIX + "/")
