"""Topic names of the stack, in one place.

The names are relative (`dhc/map`, `dhc/agent_3/sensing`), so ROS resolves them under each
node's namespace: in the root namespace they read `/dhc/...`, and `--ros-args -r __ns:=/sim2`
(or `dhc-launch --namespace sim2`) moves a whole simulation to `/sim2/dhc/...`, where another
one in the same domain never sees it. Tools that subscribe by absolute name (dhc-echo,
dhc-record, the terminal view) resolve these with `resolve(name, namespace)`.

Per-agent topics live under `dhc/agent_<i>/` so that a process decodes only what is
addressed to it: an agent subscribes to its own sensing and inbox, never to the other
agents' traffic. The world (with its comm relay) is the only node that subscribes to
every agent's comm and action topics.
"""

from __future__ import annotations

import re

BASE = "dhc"  # the relative prefix of every project topic
PREFIX = "/" + BASE  # ... as it reads in the root namespace

MAP = f"{BASE}/map"  # nav_msgs/OccupancyGrid, latched
EPISODE = f"{BASE}/episode"  # std_msgs/Int32MultiArray, latched: episode id, step limit, map crc, goals
READY = f"{BASE}/ready"  # std_msgs/Int32MultiArray, latched per writer: an agent's readiness
STATUS = f"{BASE}/status"  # std_msgs/Int32MultiArray: episode, tick, agents on goal, positions
RESULT = f"{BASE}/result"  # std_msgs/String, latched: JSON summary of the last finished episode

# Standard visualisation types in frame `map`, aligned with MAP (see sim_world.node.visualization).
VIZ_AGENTS = f"{BASE}/viz/agents"  # geometry_msgs/PoseArray: poses[i] = agent i, each world status
VIZ_GOALS = f"{BASE}/viz/goals"  # geometry_msgs/PoseArray, latched: poses[i] = agent i's goal
VIZ_MARKERS = f"{BASE}/viz/markers"  # visualization_msgs/MarkerArray: agents, goals, ids, message links

AGENT_KINDS = ("sensing", "comm", "inbox", "action")

_AGENT_TOPIC = re.compile(rf"^{BASE}/agent_(\d+)/({'|'.join(AGENT_KINDS)})$")
_NAMESPACE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)*$")


def normalize_namespace(namespace: str) -> str:
    """A user's namespace (`sim2`, `/sim2/`, `''`) as ROS writes it (`/sim2`, `/`); ValueError if invalid."""
    text = "/" + namespace.strip().strip("/") if namespace.strip().strip("/") else ""
    if not _NAMESPACE.match(text):
        raise ValueError(
            f"namespace {namespace!r}: use names of letters, digits and '_' (not starting with a digit), "
            "separated by '/', such as sim2 or fleet/sim2"
        )
    return text or "/"


def resolve(name: str, namespace: str = "/") -> str:
    """The absolute name of a relative project topic under `namespace` (an absolute name stays)."""
    if name.startswith("/"):
        return name
    return f"{normalize_namespace(namespace).rstrip('/')}/{name}"


def relative(name: str, namespace: str = "/") -> str | None:
    """The relative project name of an absolute `name` under `namespace`, None if it is none."""
    head = normalize_namespace(namespace).rstrip("/") + "/"
    if not name.startswith(head):
        return None
    rest = name[len(head) :]
    return rest if rest == BASE or rest.startswith(BASE + "/") else None


def agent_topic(agent: int, kind: str) -> str:
    """`dhc/agent_<agent>/<kind>` for kind in sensing, comm (agent -> relay), inbox (relay -> agent), action."""
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent topic kind {kind!r}; known: {AGENT_KINDS}")
    if agent < 0:
        raise ValueError(f"agent id must be >= 0, got {agent}")
    return f"{BASE}/agent_{agent}/{kind}"


def sensing(agent: int) -> str:
    return agent_topic(agent, "sensing")


def comm(agent: int) -> str:
    return agent_topic(agent, "comm")


def inbox(agent: int) -> str:
    return agent_topic(agent, "inbox")


def action(agent: int) -> str:
    return agent_topic(agent, "action")


def parse_agent_topic(name: str, namespace: str = "/") -> tuple[int, str] | None:
    """`(agent, kind)` of a per-agent topic name (relative, or absolute under `namespace`), None for any other."""
    rel = name if not name.startswith("/") else relative(name, namespace)
    m = _AGENT_TOPIC.match(rel or "")
    return (int(m.group(1)), m.group(2)) if m else None


def is_project_topic(name: str, namespace: str = "/") -> bool:
    """Whether an absolute topic name belongs to the simulation under `namespace`."""
    return relative(name, namespace) is not None
