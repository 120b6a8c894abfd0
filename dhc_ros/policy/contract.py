"""What every part of the policy agrees on, without torch: the architecture a checkpoint declares,
the output of one step, and the error a refused checkpoint raises.

Apart from `network.py` because the torch-free agent (`numpy_net`, `loader`, the agent core and
node) needs these and must never import torch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np

NUM_ACTIONS = 5
MASKED_SCORE = -1e9  # the reference's mask value: exp() of it is exactly 0 in float32


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """Architecture of a DHC network. Defaults are the paper's and the reference checkpoints'."""

    obs_channels: int = dataclasses.field(default=6, metadata={"help": "observation channels"})
    fov_radius: int = dataclasses.field(default=4, metadata={"help": "field-of-view radius r (window 2r+1)"})
    cnn_channels: int = dataclasses.field(default=128, metadata={"help": "channels of the conv encoder"})
    res_blocks: int = dataclasses.field(default=3, metadata={"help": "residual blocks in the encoder"})
    latent_channels: int = dataclasses.field(default=16, metadata={"help": "channels of the 1x1 conv before flatten"})
    hidden_dim: int = dataclasses.field(default=256, metadata={"help": "GRU hidden size = message size"})
    num_heads: int = dataclasses.field(default=2, metadata={"help": "attention heads"})
    head_dim: int = dataclasses.field(default=64, metadata={"help": "size of each head and of the attention output"})
    comm_rounds: int = dataclasses.field(default=2, metadata={"help": "communication rounds per tick"})
    max_neighbours: int = dataclasses.field(default=2, metadata={"help": "nearest agents considered as neighbours"})
    offmap_obstacle: int = dataclasses.field(
        default=0, metadata={"help": "value of off-map cells in the obstacle channel (reference: 0)"}
    )

    @property
    def window(self) -> int:
        return 2 * self.fov_radius + 1

    @property
    def latent_dim(self) -> int:
        side = self.window - 2  # the first conv has no padding
        return self.latent_channels * side * side

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def fingerprint(self) -> int:
        """31-bit hash of the whole architecture: agents announce it when they join, and the world
        refuses one whose network differs from the others' (its messages would mean nothing to them)."""
        text = json.dumps(self.to_dict(), sort_keys=True).encode()
        return int.from_bytes(hashlib.sha256(text).digest()[:4], "little") & 0x7FFFFFFF

    @classmethod
    def from_dict(cls, values) -> NetConfig:
        """From a checkpoint's (or a numpy policy file's) config dict; refuses unknown or non-integer fields by name."""
        if isinstance(values, NetConfig):
            return values
        check_fields(cls, values, "architecture")
        for name, value in values.items():
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"architecture field {name!r} must be an integer, got {value!r}")
        return cls(**values)


def check_fields(cls, data, what: str) -> None:
    """Refuse `data` unless it is a dict whose keys are fields of the dataclass `cls`, naming the
    unknown ones (a checkpoint's config or metadata section)."""
    if not isinstance(data, dict):
        raise ValueError(f"{what} must be a dict, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} field(s) {unknown}; known: {sorted(known)}")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


@dataclasses.dataclass
class StepOutput:
    actions: np.ndarray  # (n,) int64
    q_values: np.ndarray  # (n, 5) float32
    hidden: np.ndarray  # (n, D) float32, e'' = next tick's GRU state
    neighbours: np.ndarray  # (n, n) bool, [i, j] j talked to i


def group_keys(owns: np.ndarray, neighbour_messages: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The key sets of n agents' communication rounds as one padded batch, for `comm_round_many`:
    `owns (n, D)` and one `(k_i, D)` array of neighbour messages each -> `keys (n, 1 + max k, D)`
    (the agent's own message first, then its neighbours', zero rows after) and `allowed` of the
    same `(n, 1 + max k)`, True on the real keys. A masked key scores MASKED_SCORE, whose exp()
    is exactly 0: the padding changes nothing."""
    n, d = owns.shape
    counts = [len(m) for m in neighbour_messages]
    width = 1 + max(counts, default=0)
    keys = np.zeros((n, width, d), dtype=np.float32)
    keys[:, 0] = owns
    allowed = np.zeros((n, width), dtype=bool)
    allowed[:, 0] = True
    for i, (k, msgs) in enumerate(zip(counts, neighbour_messages, strict=True)):
        if k:
            keys[i, 1 : 1 + k] = np.asarray(msgs, dtype=np.float32).reshape(k, d)
            allowed[i, 1 : 1 + k] = True
    return keys, allowed
