"""DHC inference two ways over the same weights.

- `DHCPolicy.step`: all agents of a world at once (the reference's batched step).
- `encode` / `comm_round` / `q_values`: one agent at a time, as a ROS agent node runs
  it with its neighbours' messages. The test suite checks both give the same actions
  and Q-values.
"""

from __future__ import annotations

import numpy as np
import torch

from dhc_ros.policy.action_selection import SelectionConfig, greedy
from dhc_ros.policy.contract import NetConfig, StepOutput, group_keys
from dhc_ros.policy.network import DHCNet
from sim_world.sensing import neighbour_mask


def _f32(x) -> np.ndarray:
    # Messages decoded from ROS or saved traces may be float64; the network is float32.
    return np.ascontiguousarray(x, dtype=np.float32)


class DHCPolicy:
    """A network plus the spec's neighbour rule and the action selection it was measured with."""

    backend = "torch"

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

    # ------------------------------------------------------------------ many agents, each with its own neighbours

    @torch.inference_mode()
    def encode_many(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """`encode` of n agents in one call: `obs (n, 6, k, k)`, `hidden (n, D)` -> `(n, D)`."""
        e = self.net.encode(torch.from_numpy(np.asarray(obs, dtype=np.float32)), torch.from_numpy(_f32(hidden)))
        return e.numpy()

    @torch.inference_mode()
    def comm_round_many(self, owns: np.ndarray, neighbour_messages: list[np.ndarray]) -> np.ndarray:
        """`comm_round` of n agents in one call: `owns (n, D)`, agent i's neighbours' messages
        `neighbour_messages[i] (k_i, D)` -> `(n, D)`; an agent with k_i = 0 keeps its message."""
        owns = _f32(owns)
        keys, allowed = group_keys(owns, neighbour_messages)
        own = torch.from_numpy(owns)
        comm = self.net.comm
        info = comm.self_attn(own[:, None], torch.from_numpy(keys), torch.from_numpy(allowed[:, None, :]))[:, 0]
        has_neighbour = torch.from_numpy(allowed[:, 1:].any(1, keepdims=True))
        return torch.where(has_neighbour, comm.update_cell(info, own), own).numpy()

    @torch.inference_mode()
    def q_values(self, message: np.ndarray) -> np.ndarray:
        """Q `(5,)` (or `(n, 5)`) from the final message(s) `e''`."""
        return self.net.q_values(torch.from_numpy(np.asarray(message, dtype=np.float32))).numpy()
