"""DHC inference in plain numpy, float32: an agent process that never imports torch.

`NumpyPolicy` has the per-agent API of `dhc_ros.policy.inference.DHCPolicy` (`encode`,
`comm_round`, `q_values`, `initial_hidden`, `config`, `selection`, `metadata`) and its batched
`step`, computed from the same weights (the checkpoint's `state_dict` keys, /work/shared/DHC_SPEC.md
"Network"). The test suite checks both backends agree to float32 rounding, call by call and
action for action over whole episodes.

Weights travel in a torch-free file, the "numpy policy" `.npz`, which both torch-free backends read
(this one and `onnx_net.OnnxPolicy`, through `load_npz(..., policy_class=)`):
    one array per state_dict key (float32, the checkpoint's shapes), and `__meta__`, a 0-d string
    array holding JSON {"format": FORMAT, "config": architecture fields, "metadata": the
    checkpoint's metadata, "source": {"file": name, "sha256": hex of the checkpoint file}}.
`export_npz` writes one from a torch checkpoint (it alone imports torch, lazily); `load_npz`
reads and fully checks one (keys, shapes, finite values, optionally the source checkpoint's
hash) with numpy alone, refusing pickled objects.

Nothing at this module's top level, nor anything it imports, imports torch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import zipfile
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from dhc_ros.policy.action_selection import SelectionConfig, greedy
from dhc_ros.policy.contract import MASKED_SCORE, NUM_ACTIONS, CheckpointError, NetConfig, StepOutput, group_keys
from sim_world.sensing import neighbour_mask

FORMAT = "dhc_ros.numpy_policy/1"
META_KEY = "__meta__"


def state_shapes(config: NetConfig) -> dict[str, tuple[int, ...]]:
    """The state_dict keys and shapes of `DHCNet(config)`, in its order (a test checks against DHCNet)."""
    c, ch, d = config, config.cnn_channels, config.hidden_dim
    heads = c.num_heads * c.head_dim
    shapes: dict[str, tuple[int, ...]] = {
        "obs_encoder.0.weight": (ch, c.obs_channels, 3, 3),
        "obs_encoder.0.bias": (ch,),
    }
    for b in range(c.res_blocks):
        for part in ("block1", "block2"):
            shapes[f"obs_encoder.{2 + b}.{part}.weight"] = (ch, ch, 3, 3)
            shapes[f"obs_encoder.{2 + b}.{part}.bias"] = (ch,)
    last = 2 + c.res_blocks
    shapes[f"obs_encoder.{last}.weight"] = (c.latent_channels, ch, 1, 1)
    shapes[f"obs_encoder.{last}.bias"] = (c.latent_channels,)

    def gru(prefix: str, inputs: int) -> None:
        shapes[f"{prefix}.weight_ih"] = (3 * d, inputs)
        shapes[f"{prefix}.weight_hh"] = (3 * d, d)
        shapes[f"{prefix}.bias_ih"] = (3 * d,)
        shapes[f"{prefix}.bias_hh"] = (3 * d,)

    gru("recurrent", c.latent_dim)
    for name in ("W_Q", "W_K", "W_V"):
        shapes[f"comm.self_attn.{name}.weight"] = (heads, d)
        shapes[f"comm.self_attn.{name}.bias"] = (heads,)
    shapes["comm.self_attn.W_O.weight"] = (c.head_dim, heads)
    gru("comm.update_cell", c.head_dim)
    shapes["adv.weight"] = (NUM_ACTIONS, d)
    shapes["adv.bias"] = (NUM_ACTIONS,)
    shapes["state.weight"] = (1, d)
    shapes["state.bias"] = (1,)
    return shapes


def check_state(config: NetConfig, state: dict, label: str) -> dict[str, np.ndarray]:
    """The weights as float32 arrays, or a CheckpointError naming `label` and the first missing or
    unexpected key, non-float array, wrong shape or non-finite value (the order of check_state_dict)."""
    expected = state_shapes(config)

    def first(keys: list[str], what: str) -> None:
        if keys:
            more = f" (+{len(keys) - 1} more)" if len(keys) > 1 else ""
            raise CheckpointError(f"{label}: {what} key '{keys[0]}'{more}")

    first([k for k in expected if k not in state], "missing")
    first([k for k in state if k not in expected], "unexpected")
    out = {}
    for key, shape in expected.items():
        value = state[key]
        if not isinstance(value, np.ndarray):
            raise CheckpointError(f"{label}: key '{key}' is a {type(value).__name__}, not an array")
        if not np.issubdtype(value.dtype, np.floating):
            raise CheckpointError(f"{label}: key '{key}' has dtype {value.dtype}, expected floating point")
        if value.shape != shape:
            raise CheckpointError(f"{label}: key '{key}' has shape {value.shape}, the network expects {shape}")
        if not np.isfinite(value).all():
            raise CheckpointError(f"{label}: key '{key}' holds non-finite values")
        out[key] = value.astype(np.float32)
    return out


# --------------------------------------------------------------------------- the network in numpy


def _one_blas_thread() -> None:
    """Hold this process's BLAS to one thread, as the torch backend holds torch to one: the matrices
    of one agent's tick are small, and with several agents on few cores extra threads only spin
    against each other (measured: a 16-agent step 22 ms with one thread, 225 ms with the default on
    a loaded 2-core machine)."""
    from threadpoolctl import threadpool_limits

    global _blas_limited
    if not _blas_limited:
        threadpool_limits(1, user_api="blas")
        _blas_limited = True


_blas_limited = False


def _f32(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # The tanh form never overflows (1 / (1 + exp(-x)) warns for x < -88 in float32).
    return 0.5 * np.tanh(0.5 * x) + 0.5


@dataclasses.dataclass(frozen=True)
class _Gru:
    """PyTorch's GRUCell, gates (r, z, n), with the weights transposed once."""

    w_ih: np.ndarray  # (inputs, 3D)
    b_ih: np.ndarray
    w_hh: np.ndarray  # (D, 3D)
    b_hh: np.ndarray

    @classmethod
    def of(cls, state: dict[str, np.ndarray], prefix: str, columns: np.ndarray | None = None) -> _Gru:
        w_ih = state[f"{prefix}.weight_ih"]
        if columns is not None:
            w_ih = w_ih[:, columns]
        b_ih, w_hh, b_hh = state[f"{prefix}.bias_ih"], state[f"{prefix}.weight_hh"], state[f"{prefix}.bias_hh"]
        return cls(_f32(w_ih.T), _f32(b_ih), _f32(w_hh.T), _f32(b_hh))

    def __call__(self, x: np.ndarray, h: np.ndarray) -> np.ndarray:
        gi = x @ self.w_ih + self.b_ih
        gh = h @ self.w_hh + self.b_hh
        d = h.shape[-1]
        r = _sigmoid(gi[..., :d] + gh[..., :d])
        z = _sigmoid(gi[..., d : 2 * d] + gh[..., d : 2 * d])
        n = np.tanh(gi[..., 2 * d :] + r * gh[..., 2 * d :])
        return (1 - z) * n + z * h


def _conv_weight(w: np.ndarray) -> np.ndarray:
    """(out, in, kh, kw) -> (kh * kw * in, out), the column order of `_conv3x3`'s patches."""
    return _f32(w.transpose(2, 3, 1, 0).reshape(-1, w.shape[0]))


def _conv3x3(x: np.ndarray, w: np.ndarray, b: np.ndarray, pad: bool) -> np.ndarray:
    """3x3 cross-correlation, stride 1, channels last: `x (n, H, W, C)` -> `(n, H', W', out)`, one matmul."""
    if pad:
        n, h, wd, c = x.shape
        padded = np.zeros((n, h + 2, wd + 2, c), dtype=np.float32)
        padded[:, 1:-1, 1:-1] = x
        x = padded
    patches = sliding_window_view(x, (3, 3), axis=(1, 2))  # (n, H', W', C, 3, 3), a view
    n, ho, wo = patches.shape[:3]
    cols = patches.transpose(0, 1, 2, 4, 5, 3).reshape(n * ho * wo, -1)  # (kh, kw, C) per row: one copy
    return (cols @ w + b).reshape(n, ho, wo, -1)


class FromWeights:
    """How a torch-free backend is made from checked weights, shared by NumpyPolicy and onnx_net.OnnxPolicy:
    a subclass's constructor takes `(config: NetConfig, state: checked float32 arrays, metadata)`."""

    config: NetConfig

    @classmethod
    def from_state(cls, config: Any, state: dict[str, np.ndarray], metadata: dict | None = None):
        """From a NetConfig-like dict (or object with `to_dict`) and a state_dict of numpy arrays;
        raises CheckpointError on a bad architecture, bad weights or a malformed action selection."""
        return _build(config, state, metadata, "state", cls)

    @classmethod
    def from_torch_policy(cls, policy: Any):
        """The same network as a `DHCPolicy` (for tests and benchmarks; reads its tensors, imports nothing)."""
        state = {k: v.detach().cpu().numpy() for k, v in policy.net.state_dict().items()}
        return cls.from_state(policy.config.to_dict(), state, policy.metadata)

    def initial_hidden(self, num_agents: int) -> np.ndarray:
        return np.zeros((num_agents, self.config.hidden_dim), dtype=np.float32)

    def _check_obs(self, obs: np.ndarray) -> None:
        """Refuse observations `(n, C, k, k)` of another shape than the network's, naming both."""
        c = self.config
        if obs.shape[1:] != (c.obs_channels, c.window, c.window):
            raise ValueError(f"observation must be ({c.obs_channels}, {c.window}, {c.window}), got {obs.shape[1:]}")


class NumpyPolicy(FromWeights):
    """The DHC network in float32 numpy, with the spec's neighbour rule and the checkpoint's action selection."""

    backend = "numpy"

    def __init__(self, config: NetConfig, state: dict[str, np.ndarray], metadata: dict | None = None):
        """`state` must already be checked (`check_state`); use `from_state` or `load_npz`."""
        _one_blas_thread()
        self.config = config
        self.metadata = dict(metadata or {})
        self.selection = SelectionConfig.from_metadata(self.metadata)
        c = config
        self._convs = [(_conv_weight(state["obs_encoder.0.weight"]), _f32(state["obs_encoder.0.bias"]))]
        for b in range(c.res_blocks):
            for part in ("block1", "block2"):
                key = f"obs_encoder.{2 + b}.{part}"
                self._convs.append((_conv_weight(state[f"{key}.weight"]), _f32(state[f"{key}.bias"])))
        last = f"obs_encoder.{2 + c.res_blocks}"
        self._w_latent = _f32(state[f"{last}.weight"][:, :, 0, 0].T)  # (C, L)
        self._b_latent = _f32(state[f"{last}.bias"])
        # The reference flattens (L, H, W); the encoder here ends channels last (H, W, L), so the
        # GRU's input columns are permuted once instead of the activations every call.
        side = c.window - 2
        columns = np.arange(c.latent_dim).reshape(c.latent_channels, side * side).T.reshape(-1)
        self._recurrent = _Gru.of(state, "recurrent", columns)
        attn = "comm.self_attn"
        self._w_qkv = _f32(np.concatenate([state[f"{attn}.{m}.weight"] for m in ("W_Q", "W_K", "W_V")]).T)
        self._b_qkv = _f32(np.concatenate([state[f"{attn}.{m}.bias"] for m in ("W_Q", "W_K", "W_V")]))
        self._w_o = _f32(state[f"{attn}.W_O.weight"].T)  # (heads * head_dim, head_dim)
        self._update = _Gru.of(state, "comm.update_cell")
        self._w_head = _f32(np.concatenate([state["adv.weight"], state["state.weight"]]).T)  # (D, 5 + 1)
        self._b_head = _f32(np.concatenate([state["adv.bias"], state["state.bias"]]))
        self._scale = np.float32(math.sqrt(c.head_dim))

    # ------------------------------------------------------------------ the parts, over leading batch rows

    def _encode(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """`obs (n, C, k, k)`, `hidden (n, D)` -> `e (n, D)`."""
        c = self.config
        self._check_obs(obs)
        x = np.ascontiguousarray(obs.transpose(0, 2, 3, 1), dtype=np.float32)  # channels last
        w, b = self._convs[0]
        x = np.maximum(_conv3x3(x, w, b, pad=False), 0)
        for i in range(c.res_blocks):
            (w1, b1), (w2, b2) = self._convs[1 + 2 * i], self._convs[2 + 2 * i]
            y = np.maximum(_conv3x3(x, w1, b1, pad=True), 0)
            x = np.maximum(_conv3x3(y, w2, b2, pad=True) + x, 0)
        n = x.shape[0]
        latent = np.maximum(x.reshape(-1, x.shape[-1]) @ self._w_latent + self._b_latent, 0).reshape(n, -1)
        return self._recurrent(latent, hidden)

    def _heads(self, x: np.ndarray) -> np.ndarray:
        """`(n, heads * head_dim)` -> `(heads, n, head_dim)`; head h is columns h*head_dim ..."""
        return x.reshape(x.shape[0], self.config.num_heads, self.config.head_dim).transpose(1, 0, 2)

    def _round(self, e: np.ndarray, allowed: np.ndarray, has_neighbour: np.ndarray) -> np.ndarray:
        """One round over a group: `e (n, D)`, `allowed (n, n)` incl. the diagonal."""
        qkv = e @ self._w_qkv + self._b_qkv
        q, k, v = (self._heads(part) for part in np.split(qkv, 3, axis=1))
        scores = np.where(allowed, q @ k.transpose(0, 2, 1) / self._scale, np.float32(MASKED_SCORE))
        scores = np.exp(scores - scores.max(-1, keepdims=True))
        context = (scores / scores.sum(-1, keepdims=True)) @ v  # (heads, n, head_dim)
        info = context.transpose(1, 0, 2).reshape(e.shape[0], -1) @ self._w_o
        return np.where(has_neighbour[:, None], self._update(info, e), e)

    # ------------------------------------------------------------------ batched

    def step(self, obs: np.ndarray, positions: np.ndarray, hidden: np.ndarray) -> StepOutput:
        """One tick for every agent: `obs (n, 6, k, k)`, `positions (n, 2)`, `hidden (n, D)`."""
        nbr = neighbour_mask(positions, self.config.max_neighbours, self.config.fov_radius)
        allowed = nbr | np.eye(len(nbr), dtype=bool)
        has_neighbour = nbr.any(-1)
        e = self._encode(np.asarray(obs, dtype=np.float32), _f32(hidden))
        for _ in range(self.config.comm_rounds):
            e = self._round(e, allowed, has_neighbour)
        q = self.q_values(e)
        return StepOutput(greedy(q), q, e, nbr)

    # ------------------------------------------------------------------ per agent

    def encode(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """This tick's message `e (D,)` from the agent's `obs (6, k, k)` and previous `hidden (D,)`."""
        return self._encode(np.asarray(obs, dtype=np.float32)[None], _f32(hidden)[None])[0]

    def comm_round(self, own: np.ndarray, neighbour_messages: np.ndarray) -> np.ndarray:
        """One round: the agent's message and its neighbours' `(k, D)` -> updated message.
        With no neighbour (k = 0) the message is returned unchanged."""
        d = self.config.hidden_dim
        msgs = np.asarray(neighbour_messages, dtype=np.float32).reshape(-1, d)
        if len(msgs) == 0:
            return np.asarray(own, dtype=np.float32)
        own = _f32(own).reshape(d)
        keys = np.concatenate([own[None], msgs])  # (k + 1, D): self first
        qkv = keys @ self._w_qkv + self._b_qkv
        width = qkv.shape[1] // 3
        heads, hd = self.config.num_heads, self.config.head_dim
        q = qkv[0, :width].reshape(heads, 1, hd)
        k = qkv[:, width : 2 * width].reshape(-1, heads, hd).transpose(1, 2, 0)  # (heads, hd, k + 1)
        v = qkv[:, 2 * width :].reshape(-1, heads, hd).transpose(1, 0, 2)  # (heads, k + 1, hd)
        scores = q @ k / self._scale  # (heads, 1, k + 1); every key is allowed
        scores = np.exp(scores - scores.max(-1, keepdims=True))
        context = (scores / scores.sum(-1, keepdims=True)) @ v  # (heads, 1, hd)
        info = context.reshape(1, -1) @ self._w_o
        return self._update(info, own[None])[0]

    # ------------------------------------------------------------------ many agents, each with its own neighbours

    def encode_many(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """`encode` of n agents in one call: `obs (n, 6, k, k)`, `hidden (n, D)` -> `(n, D)`."""
        return self._encode(np.asarray(obs, dtype=np.float32), _f32(hidden))

    def comm_round_many(self, owns: np.ndarray, neighbour_messages: list[np.ndarray]) -> np.ndarray:
        """`comm_round` of n agents in one call: `owns (n, D)`, agent i's neighbours' messages
        `neighbour_messages[i] (k_i, D)` -> `(n, D)`; an agent with k_i = 0 keeps its message."""
        owns = _f32(owns)
        keys, allowed = group_keys(owns, neighbour_messages)
        n, width, d = keys.shape
        heads, hd = self.config.num_heads, self.config.head_dim
        qkv = (keys.reshape(n * width, d) @ self._w_qkv + self._b_qkv).reshape(n, width, 3, heads, hd)
        q = qkv[:, :1, 0].transpose(0, 2, 1, 3)  # (n, heads, 1, hd): the agent's own query
        k = qkv[:, :, 1].transpose(0, 2, 3, 1)  # (n, heads, hd, width)
        v = qkv[:, :, 2].transpose(0, 2, 1, 3)  # (n, heads, width, hd)
        scores = np.where(allowed[:, None, None, :], q @ k / self._scale, np.float32(MASKED_SCORE))
        scores = np.exp(scores - scores.max(-1, keepdims=True))
        context = (scores / scores.sum(-1, keepdims=True)) @ v  # (n, heads, 1, hd)
        info = context.reshape(n, heads * hd) @ self._w_o
        return np.where(allowed[:, 1:].any(1, keepdims=True), self._update(info, owns), owns)

    def q_values(self, message: np.ndarray) -> np.ndarray:
        """Q `(..., 5)` from the final message(s) `e''`: the dueling head `Q = V + A - mean(A)`."""
        out = np.asarray(message, dtype=np.float32) @ self._w_head + self._b_head
        adv, value = out[..., :NUM_ACTIONS], out[..., NUM_ACTIONS:]
        return value + adv - adv.mean(-1, keepdims=True)


def _build(config: Any, state: dict, metadata: dict | None, label: str, policy_class=None):
    """The checked weights in a `policy_class(config, state, metadata)`: NumpyPolicy, or another
    backend over the same weights (onnx_net.OnnxPolicy)."""
    try:
        arch = NetConfig.from_dict(config)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{label}: config: {err}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{label}: weights must be a dict of arrays, got {type(state).__name__}")
    weights = check_state(arch, state, label)
    try:
        return (policy_class or NumpyPolicy)(arch, weights, metadata)
    except ValueError as err:  # a malformed `action_selection` in the metadata
        raise CheckpointError(f"{label}: metadata: {err}") from None


# --------------------------------------------------------------------------- the file format


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_npz(
    out_path: str | os.PathLike,
    config: Any,
    state: dict[str, np.ndarray],
    metadata: dict | None = None,
    *,
    source: dict | None = None,
) -> None:
    """Write a numpy policy file (checked first, written atomically). `source`: {"file", "sha256"}
    of the checkpoint it comes from, or None for weights with no file behind them."""
    out_path = os.fspath(out_path)
    arch = NetConfig.from_dict(config)
    weights = check_state(arch, state, out_path)
    meta = {"format": FORMAT, "config": arch.to_dict(), "metadata": dict(metadata or {}), "source": source}
    try:
        text = json.dumps(meta, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{out_path}: metadata is not plain JSON data: {err}") from None
    tmp = f"{out_path}.tmp"
    with open(tmp, "wb") as f:  # a file object: np.savez would append '.npz' to a name
        np.savez(f, **{META_KEY: np.array(text)}, **weights)
    os.replace(tmp, out_path)  # a reader never sees half a file


def read_npz(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """The JSON header and the raw arrays of a numpy policy file, never unpickling anything."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such numpy policy file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError as err:
        if "pickle" in str(err):
            raise CheckpointError(f"{path}: refused, the file holds pickled objects") from None
        raise CheckpointError(f"{path}: not a readable .npz (truncated or corrupt: {err!r})") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise CheckpointError(f"{path}: not a readable .npz (truncated or corrupt: {err!r})") from None
    header = arrays.pop(META_KEY, None)
    if header is None:
        raise CheckpointError(f"{path}: missing key '{META_KEY}' (not a numpy policy file)")
    if header.shape != () or header.dtype.kind != "U":
        raise CheckpointError(f"{path}: key '{META_KEY}' must be a JSON string")
    try:
        meta = json.loads(str(header))
    except ValueError as err:
        raise CheckpointError(f"{path}: key '{META_KEY}' is not JSON: {err}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise CheckpointError(f"{path}: format is {fmt!r}, expected {FORMAT!r}")
    for key in ("config", "metadata"):
        if not isinstance(meta.get(key), dict):
            raise CheckpointError(f"{path}: header key '{key}' missing or not a dict")
    return meta, arrays


def load_npz(path: str | os.PathLike, source: str | os.PathLike | None = None, expect: Any = None, policy_class=None):
    """Load and fully check a numpy policy file, without torch.

    `source` (optional): the checkpoint the file must have been exported from; its SHA-256 must
    equal the recorded one. `expect` (optional, NetConfig-like): refuse another architecture,
    e.g. to keep a running agent from switching to a network its neighbours cannot understand.
    `policy_class`: who computes with the weights (default NumpyPolicy; onnx_net.OnnxPolicy)."""
    path = os.fspath(path)
    meta, arrays = read_npz(path)
    if source is not None:
        recorded = (meta.get("source") or {}).get("sha256")
        actual = sha256_file(source)
        if recorded != actual:
            raise CheckpointError(
                f"{path}: exported from a checkpoint with SHA-256 {recorded}, but {os.fspath(source)} has {actual}"
            )
    policy = _build(meta["config"], arrays, meta["metadata"], path, policy_class)
    if expect is not None:
        want = NetConfig.from_dict(expect)
        if want != policy.config:
            have = policy.config.to_dict()
            diff = {f: (v, have[f]) for f, v in want.to_dict().items() if v != have[f]}
            raise CheckpointError(f"{path}: architecture differs from the running one (field: (running, file)) {diff}")
    return policy


def source_sha256(path: str | os.PathLike) -> str | None:
    """The SHA-256 of the checkpoint a numpy policy file was exported from (None: not recorded)."""
    return (read_npz(path)[0].get("source") or {}).get("sha256")
