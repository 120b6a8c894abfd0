"""The DHC network, with the parameter names and shapes of the authors' checkpoints.

State (the GRU hidden state) and the communication graph are passed in and
returned, never kept in the module, so the same weights serve the batched
runner, the trainer (batches of sequences) and one ROS node per agent.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from dhc_ros.policy.contract import MASKED_SCORE, NUM_ACTIONS, NetConfig


class ResBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.block1 = nn.Conv2d(channels, channels, 3, 1, 1)
        self.block2 = nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.block2(F.relu(self.block1(x))) + x)


class MultiHeadAttention(nn.Module):
    """Attention of each query over a set of keys; which keys count is given by a mask."""

    def __init__(self, input_dim: int, head_dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.W_Q = nn.Linear(input_dim, head_dim * num_heads)
        self.W_K = nn.Linear(input_dim, head_dim * num_heads)
        self.W_V = nn.Linear(input_dim, head_dim * num_heads)
        self.W_O = nn.Linear(head_dim * num_heads, head_dim, bias=False)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """`query (..., Q, D)`, `keys (..., K, D)`, `allowed (..., Q, K)` bool -> `(..., Q, head_dim)`."""
        q = self._heads(self.W_Q(query))
        k = self._heads(self.W_K(keys))
        v = self._heads(self.W_V(keys))
        scores = q @ k.transpose(-1, -2) / (self.head_dim**0.5)
        scores = scores.masked_fill(~allowed.unsqueeze(-3), MASKED_SCORE)
        context = torch.softmax(scores, dim=-1) @ v  # (..., heads, Q, head_dim)
        context = context.transpose(-3, -2).flatten(-2)  # heads concatenated, head h at 64h..64h+63
        return self.W_O(context)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.num_heads, self.head_dim)).transpose(-3, -2)


class CommBlock(nn.Module):
    def __init__(self, hidden_dim: int, head_dim: int, num_heads: int):
        super().__init__()
        self.hidden_dim = hidden_dim
        self.self_attn = MultiHeadAttention(hidden_dim, head_dim, num_heads)
        self.update_cell = nn.GRUCell(head_dim, hidden_dim)

    def round(self, messages: torch.Tensor, comm_mask: torch.Tensor) -> torch.Tensor:
        """One round over a group: `messages (..., n, D)`, `comm_mask (..., n, n)` with True on
        the diagonal. Agents without a neighbour keep their message."""
        info = self.self_attn(messages, messages, comm_mask)
        updated = self.update_cell(info.reshape(-1, info.shape[-1]), messages.reshape(-1, self.hidden_dim))
        has_neighbour = comm_mask.sum(-1, keepdim=True) > 1
        return torch.where(has_neighbour, updated.view_as(messages), messages)

    def round_one(self, own: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        """One round for one agent: `own (D,)`, `neighbours (k, D)` messages; k = 0 keeps `own`."""
        if neighbours.shape[0] == 0:
            return own
        keys = torch.cat([own[None], neighbours], 0)
        allowed = torch.ones(1, keys.shape[0], dtype=torch.bool)
        info = self.self_attn(own[None], keys, allowed)
        return self.update_cell(info, own[None])[0]


class DHCNet(nn.Module):
    """Encoder -> GRU -> communication rounds -> dueling Q head."""

    def __init__(self, config: NetConfig | None = None):
        super().__init__()
        self.config = config = config or NetConfig()
        c = config.cnn_channels
        self.obs_encoder = nn.Sequential(
            nn.Conv2d(config.obs_channels, c, 3, 1),
            nn.ReLU(True),
            *[ResBlock(c) for _ in range(config.res_blocks)],
            nn.Conv2d(c, config.latent_channels, 1, 1),
            nn.ReLU(True),
            nn.Flatten(),
        )
        self.recurrent = nn.GRUCell(config.latent_dim, config.hidden_dim)
        self.comm = CommBlock(config.hidden_dim, config.head_dim, config.num_heads)
        self.adv = nn.Linear(config.hidden_dim, NUM_ACTIONS)
        self.state = nn.Linear(config.hidden_dim, 1)

    def encode(self, obs: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        """`obs (..., C, k, k)`, previous `hidden (..., D)` -> this tick's message `e (..., D)`."""
        lead = obs.shape[:-3]
        latent = self.obs_encoder(obs.reshape(-1, *obs.shape[-3:]))
        e = self.recurrent(latent, hidden.reshape(-1, self.config.hidden_dim))
        return e.view(*lead, self.config.hidden_dim)

    def communicate(
        self, e: torch.Tensor, comm_mask: torch.Tensor, keep: Callable[[], torch.Tensor] | None = None
    ) -> torch.Tensor:
        """All rounds for a group: `e (..., n, D)`, `comm_mask (..., n, n)` incl. the diagonal.
        `keep`, called once per round, gives a bool mask of the messages delivered in that round
        (a lost one is left out, as an agent node leaves out one that misses its timeout; an agent's
        own message is never lost); None: every message, the spec's policy."""
        if keep is None:
            for _ in range(self.config.comm_rounds):
                e = self.comm.round(e, comm_mask)
            return e
        eye = torch.eye(comm_mask.shape[-1], dtype=torch.bool, device=comm_mask.device)
        for _ in range(self.config.comm_rounds):
            e = self.comm.round(e, (comm_mask & keep()) | eye)
        return e

    def q_values(self, e: torch.Tensor) -> torch.Tensor:
        """Dueling head: `Q = V + A - mean(A)`."""
        adv = self.adv(e)
        return self.state(e) + adv - adv.mean(-1, keepdim=True)

    def forward(self, obs: torch.Tensor, hidden: torch.Tensor, comm_mask: torch.Tensor):
        """One tick for a group: `obs (..., n, C, k, k)`, `hidden (..., n, D)`, `comm_mask (..., n, n)`
        -> `(q (..., n, 5), next hidden (..., n, D))`."""
        e = self.communicate(self.encode(obs, hidden), comm_mask)
        return self.q_values(e), e

    def initial_hidden(self, num_agents: int) -> torch.Tensor:
        return torch.zeros(num_agents, self.config.hidden_dim)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
