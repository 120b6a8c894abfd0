"""DHC inference two ways over the same weights.

- `DHCPolicy.step`: all agents of a world at once (the reference's batched step).
- `encode` / `comm_round` / `q_values`: one agent at a time, as a ROS agent node runs
  it with its neighbours' messages. The test suite checks both give the same actions
  and Q-values.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from dhc_ros.policy.action_selection import SelectionConfig, greedy
from dhc_ros.policy.checkpoint import CheckpointError, default_checkpoint, load_checkpoint
from dhc_ros.policy.network import DHCNet, NetConfig
from sim_world.sensing import neighbour_mask


@dataclasses.dataclass
class StepOutput:
    actions: np.ndarray  # (n,) int64
    q_values: np.ndarray  # (n, 5) float32
    hidden: np.ndarray  # (n, D) float32, e'' = next tick's GRU state
    neighbours: np.ndarray  # (n, n) bool, [i, j] j talked to i


def _f32(x) -> np.ndarray:
    # Messages decoded from ROS or saved traces may be float64; the network is float32.
    return np.ascontiguousarray(x, dtype=np.float32)


# The checkpoint value that asks for a randomly initialised network (`untrained:SEED` for
# another seed than 0): for tests and benchmarks, never a default.
UNTRAINED = "untrained"


def is_untrained(spec: str) -> bool:
    return spec == UNTRAINED or spec.startswith(UNTRAINED + ":")


def describe(spec: str) -> str:
    """How a checkpoint value reads in a log line."""
    if is_untrained(spec):
        return f"an UNTRAINED network (seed {_untrained_seed(spec)}), not the shipped model"
    return spec or default_checkpoint()


def _untrained_seed(spec: str) -> int:
    _, _, seed = spec.partition(":")
    try:
        return int(seed) if seed else 0
    except ValueError:
        raise CheckpointError(f"{spec}: expected '{UNTRAINED}' or '{UNTRAINED}:SEED' with an integer seed") from None


def load_policy(spec: str = "", expect: NetConfig | None = None) -> DHCPolicy:
    """The one way every runtime gets a policy from a checkpoint value.

    `spec` is a checkpoint path of either format, '' for the shipped model, or `untrained` /
    `untrained:SEED`. `expect` refuses a network of another architecture (a running agent's
    neighbours must understand its messages). Raises `CheckpointError` naming the file."""
    if is_untrained(spec):
        policy = DHCPolicy.untrained(_untrained_seed(spec))
        if expect is not None and policy.config != expect:
            raise CheckpointError(f"{spec}: architecture differs from the running one")
        return policy
    path = spec or default_checkpoint()
    ckpt = load_checkpoint(path, expect=expect)
    try:
        return DHCPolicy(ckpt.net, ckpt.metadata)
    except ValueError as err:  # a malformed `action_selection` in the metadata
        raise CheckpointError(f"{path}: metadata: {err}") from None


class DHCPolicy:
    """A network plus the spec's neighbour rule and the action selection it was measured with."""

    def __init__(self, net: DHCNet, metadata: dict | None = None):
        self.net = net.eval()
        self.config: NetConfig = net.config
        self.metadata = metadata or {}
        self.selection = SelectionConfig.from_metadata(self.metadata)

    @classmethod
    def untrained(cls, seed: int = 0, config: NetConfig | None = None) -> DHCPolicy:
        torch.manual_seed(seed)
        return cls(DHCNet(config), {"source": f"untrained, seed {seed}"})

    def initial_hidden(self, num_agents: int) -> np.ndarray:
        return np.zeros((num_agents, self.config.hidden_dim), dtype=np.float32)

    # ------------------------------------------------------------------ batched

    @torch.inference_mode()
    def step(self, obs: np.ndarray, positions: np.ndarray, hidden: np.ndarray) -> StepOutput:
        """One tick for every agent: `obs (n, 6, k, k)`, `positions (n, 2)`, `hidden (n, D)`."""
        nbr = neighbour_mask(positions, self.config.max_neighbours, self.config.fov_radius)
        comm = torch.from_numpy(nbr | np.eye(len(nbr), dtype=bool))
        q, e = self.net(torch.from_numpy(np.asarray(obs, dtype=np.float32)), torch.from_numpy(_f32(hidden)), comm)
        q = q.numpy()
        return StepOutput(greedy(q), q, e.numpy(), nbr)

    # ------------------------------------------------------------------ per agent

    @torch.inference_mode()
    def encode(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """This tick's message `e (D,)` from the agent's `obs (6, k, k)` and previous `hidden (D,)`."""
        e = self.net.encode(
            torch.from_numpy(np.asarray(obs, dtype=np.float32))[None], torch.from_numpy(_f32(hidden))[None]
        )
        return e[0].numpy()

    @torch.inference_mode()
    def comm_round(self, own: np.ndarray, neighbour_messages: np.ndarray) -> np.ndarray:
        """One round: the agent's message and its neighbours' `(k, D)` -> updated message.
        With no neighbour (k = 0) the message is returned unchanged."""
        msgs = np.asarray(neighbour_messages, dtype=np.float32).reshape(-1, self.config.hidden_dim)
        if len(msgs) == 0:
            return np.asarray(own, dtype=np.float32)
        return self.net.comm.round_one(torch.from_numpy(_f32(own)), torch.from_numpy(msgs)).numpy()

    @torch.inference_mode()
    def q_values(self, message: np.ndarray) -> np.ndarray:
        """Q `(5,)` from the final message `e''`."""
        return self.net.q_values(torch.from_numpy(np.asarray(message, dtype=np.float32))).numpy()
