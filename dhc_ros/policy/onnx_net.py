"""DHC inference on ONNX Runtime: the agents' default torch-free backend.

`OnnxPolicy` has the API of `NumpyPolicy` and `DHCPolicy` (`encode`, `comm_round`, `q_values`,
their `_many` forms, the batched `step`, `initial_hidden`, `config`, `selection`, `metadata`) and
computes with the weights of a numpy policy file (`numpy_net.load_npz`, which checks them) on
three ONNX graphs built here in memory: the encoder with its GRU, one communication round over a
padded key set, and the dueling head. A round is a graph of its own because an agent trades
messages between rounds.

The graphs are written as ONNX protobuf bytes by the small writer below, not with the `onnx`
package: that package costs an agent process about 18 MiB and a second of start-up, and the
wire format of the few message types a graph needs is short. The test suite parses the bytes
with `onnx` and runs its checker on them.

Why ONNX Runtime beside numpy: its encoder runs one agent's 9x9 window 1.8 to 2.5 times faster
than numpy's im2col convolutions, and a whole tick 3.9 times faster than torch (the README's
"Measured figures"); numpy stays as the backend with no dependency beyond numpy, and the leaner
process.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from dhc_ros.policy.action_selection import SelectionConfig, greedy
from dhc_ros.policy.contract import MASKED_SCORE, NUM_ACTIONS, NetConfig, StepOutput, group_keys
from dhc_ros.policy.numpy_net import FromWeights
from sim_world.sensing import neighbour_mask

IR_VERSION = 9  # ONNX 1.15 and later
OPSET = 17  # Split without `num_outputs`, ReduceMean with `axes` as an attribute

# ONNX TensorProto.DataType and AttributeProto.AttributeType values (onnx/onnx.proto).
_FLOAT, _INT64, _BOOL = 1, 7, 9
_ATTR_FLOAT, _ATTR_INT, _ATTR_INTS = 1, 2, 7


# --------------------------------------------------------------------------- protobuf wire format


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # a negative int64 travels as its two's complement
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _int(field: int, value: int) -> bytes:
    return _varint(field << 3) + _varint(value)


def _bytes(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _str(field: int, text: str) -> bytes:
    return _bytes(field, text.encode())


def _tensor(name: str, array: np.ndarray) -> bytes:
    """TensorProto: dims 1, data_type 2, name 8, raw_data 9 (little-endian)."""
    dtype = {np.dtype(np.float32): _FLOAT, np.dtype(np.int64): _INT64}[array.dtype]
    dims = b"".join(_int(1, d) for d in array.shape)
    data = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<")).tobytes()
    return dims + _int(2, dtype) + _str(8, name) + _bytes(9, data)


def _attribute(name: str, value) -> bytes:
    """AttributeProto: name 1, f 2, i 3, ints 8, type 20."""
    if isinstance(value, float):
        return _str(1, name) + _varint(2 << 3 | 5) + struct.pack("<f", value) + _int(20, _ATTR_FLOAT)
    if isinstance(value, int):
        return _str(1, name) + _int(3, value) + _int(20, _ATTR_INT)
    return _str(1, name) + b"".join(_int(8, v) for v in value) + _int(20, _ATTR_INTS)


def _value_info(name: str, elem_type: int, shape: tuple) -> bytes:
    """ValueInfoProto { name 1, type 2: TypeProto { tensor_type 1: { elem_type 1, shape 2 } } };
    a dimension is a number (dim_value 1) or a name (dim_param 2)."""
    dims = b"".join(_bytes(1, _int(1, d) if isinstance(d, int) else _str(2, d)) for d in shape)
    return _str(1, name) + _bytes(2, _bytes(1, _int(1, elem_type) + _bytes(2, dims)))


class _Graph:
    """Builds one graph's nodes and initializers; `model()` gives the ModelProto bytes."""

    def __init__(self, name: str):
        self.name = name
        self._nodes: list[bytes] = []
        self._inits: list[bytes] = []
        self._inputs: list[bytes] = []
        self._count = 0

    def input(self, name: str, elem_type: int, shape: tuple) -> str:
        self._inputs.append(_value_info(name, elem_type, shape))
        return name

    def const(self, array, dtype=np.float32) -> str:
        self._count += 1
        name = f"c{self._count}"
        self._inits.append(_tensor(name, np.asarray(array, dtype=dtype)))
        return name

    def op(self, op_type: str, *inputs: str, outputs: int = 1, **attrs) -> str | list[str]:
        names = []
        for _ in range(outputs):
            self._count += 1
            names.append(f"t{self._count}")
        node = b"".join(_str(1, i) for i in inputs) + b"".join(_str(2, o) for o in names)
        node += _str(4, op_type) + b"".join(_bytes(5, _attribute(k, v)) for k, v in attrs.items())
        self._nodes.append(node)
        return names[0] if outputs == 1 else names

    def model(self, output: str, shape: tuple) -> bytes:
        graph = b"".join(_bytes(1, n) for n in self._nodes) + _str(2, self.name)
        graph += b"".join(_bytes(5, t) for t in self._inits) + b"".join(_bytes(11, i) for i in self._inputs)
        graph += _bytes(12, _value_info(output, _FLOAT, shape))
        opset = _bytes(8, _str(1, "") + _int(2, OPSET))
        return _int(1, IR_VERSION) + _str(2, "dhc_ros") + _bytes(7, graph) + opset


# --------------------------------------------------------------------------- the three graphs


def _linear(g: _Graph, x: str, weight: np.ndarray, bias: np.ndarray | None = None) -> str:
    """`x @ weight.T + bias` for x of any rank (Gemm takes only 2-D)."""
    y = g.op("MatMul", x, g.const(np.ascontiguousarray(weight.T)))
    return y if bias is None else g.op("Add", y, g.const(bias))


def _gru(g: _Graph, state: dict, prefix: str, x: str, h: str) -> str:
    """PyTorch's GRUCell, gates (r, z, n): h' = n + z (h - n)."""
    gi = g.op("Gemm", x, g.const(state[f"{prefix}.weight_ih"]), g.const(state[f"{prefix}.bias_ih"]), transB=1)
    gh = g.op("Gemm", h, g.const(state[f"{prefix}.weight_hh"]), g.const(state[f"{prefix}.bias_hh"]), transB=1)
    ir, iz, i_n = g.op("Split", gi, outputs=3, axis=1)
    hr, hz, h_n = g.op("Split", gh, outputs=3, axis=1)
    r = g.op("Sigmoid", g.op("Add", ir, hr))
    z = g.op("Sigmoid", g.op("Add", iz, hz))
    n = g.op("Tanh", g.op("Add", i_n, g.op("Mul", r, h_n)))
    return g.op("Add", n, g.op("Mul", z, g.op("Sub", h, n)))


def encode_graph(config: NetConfig, state: dict[str, np.ndarray]) -> bytes:
    """`obs (n, C, k, k)`, `hidden (n, D)` -> `e (n, D)`."""
    c = config
    g = _Graph("dhc_encode")
    obs = g.input("obs", _FLOAT, ("n", c.obs_channels, c.window, c.window))
    hidden = g.input("hidden", _FLOAT, ("n", c.hidden_dim))

    def conv(x: str, key: str, **attrs) -> str:
        weight, bias = state[f"{key}.weight"], state[f"{key}.bias"]
        return g.op("Conv", x, g.const(weight), g.const(bias), kernel_shape=list(weight.shape[2:]), **attrs)

    x = g.op("Relu", conv(obs, "obs_encoder.0"))
    for b in range(c.res_blocks):
        key = f"obs_encoder.{2 + b}"
        y = g.op("Relu", conv(x, f"{key}.block1", pads=[1, 1, 1, 1]))
        x = g.op("Relu", g.op("Add", conv(y, f"{key}.block2", pads=[1, 1, 1, 1]), x))
    x = g.op("Relu", conv(x, f"obs_encoder.{2 + c.res_blocks}"))
    latent = g.op("Flatten", x, axis=1)  # (L, H, W), the reference's order
    return g.model(_gru(g, state, "recurrent", latent, hidden), ("n", c.hidden_dim))


def round_graph(config: NetConfig, state: dict[str, np.ndarray]) -> bytes:
    """One round for n agents, each over its own keys: `own (n, D)`, `keys (n, w, D)` (own first,
    then neighbours, padding after), `allowed (n, w)` bool, `has (n, 1)` bool (any neighbour)
    -> `(n, D)`; an agent without a neighbour keeps its message."""
    c = config
    heads, hd, d = c.num_heads, c.head_dim, c.hidden_dim
    a = "comm.self_attn"
    g = _Graph("dhc_round")
    own = g.input("own", _FLOAT, ("n", d))
    keys = g.input("keys", _FLOAT, ("n", "w", d))
    allowed = g.input("allowed", _BOOL, ("n", "w"))
    has = g.input("has", _BOOL, ("n", 1))

    def project(x: str, name: str, shape: list[int]) -> str:
        y = _linear(g, x, state[f"{a}.{name}.weight"], state[f"{a}.{name}.bias"])
        return g.op("Reshape", y, g.const(shape, np.int64))

    q = project(own, "W_Q", [0, heads, 1, hd])
    k = project(keys, "W_K", [0, 0, heads, hd])
    v = project(keys, "W_V", [0, 0, heads, hd])
    k = g.op("Transpose", k, perm=[0, 2, 3, 1])  # (n, heads, hd, w)
    v = g.op("Transpose", v, perm=[0, 2, 1, 3])  # (n, heads, w, hd)
    scores = g.op("Div", g.op("MatMul", q, k), g.const(np.float32(math.sqrt(hd))))  # (n, heads, 1, w)
    mask = g.op("Unsqueeze", allowed, g.const([1, 2], np.int64))
    scores = g.op("Where", mask, scores, g.const(np.float32(MASKED_SCORE)))
    context = g.op("MatMul", g.op("Softmax", scores, axis=-1), v)  # (n, heads, 1, hd)
    context = g.op("Reshape", context, g.const([0, heads * hd], np.int64))  # heads concatenated
    info = _linear(g, context, state[f"{a}.W_O.weight"])
    out = g.op("Where", has, _gru(g, state, "comm.update_cell", info, own), own)
    return g.model(out, ("n", d))


def head_graph(config: NetConfig, state: dict[str, np.ndarray]) -> bytes:
    """`e (n, D)` -> Q `(n, 5)`: the dueling head `Q = V + A - mean(A)`."""
    g = _Graph("dhc_q")
    e = g.input("e", _FLOAT, ("n", config.hidden_dim))
    adv = g.op("Gemm", e, g.const(state["adv.weight"]), g.const(state["adv.bias"]), transB=1)
    value = g.op("Gemm", e, g.const(state["state.weight"]), g.const(state["state.bias"]), transB=1)
    centred = g.op("Sub", adv, g.op("ReduceMean", adv, axes=[1], keepdims=1))
    return g.model(g.op("Add", value, centred), ("n", NUM_ACTIONS))


# --------------------------------------------------------------------------- the policy


def _session(model: bytes):
    import onnxruntime as ort

    options = ort.SessionOptions()
    # One thread, never spinning: an agent's matrices are small, and many agents share few cores
    # (as the torch backend holds torch to one thread and the numpy one its BLAS).
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3  # errors only
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def _f32(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


class OnnxPolicy(FromWeights):
    """The DHC network on ONNX Runtime, with the spec's neighbour rule and the checkpoint's action selection."""

    backend = "onnx"

    def __init__(self, config: NetConfig, state: dict[str, np.ndarray], metadata: dict | None = None):
        """`state` must already be checked (`numpy_net.check_state`); use `numpy_net.load_npz(...,
        policy_class=OnnxPolicy)`, `from_state` or `from_torch_policy`."""
        self.config = config
        self.metadata = dict(metadata or {})
        self.selection = SelectionConfig.from_metadata(self.metadata)
        self._encode = _session(encode_graph(config, state))
        self._round = _session(round_graph(config, state))
        self._head = _session(head_graph(config, state))

    def step(self, obs: np.ndarray, positions: np.ndarray, hidden: np.ndarray) -> StepOutput:
        """One tick for every agent: `obs (n, 6, k, k)`, `positions (n, 2)`, `hidden (n, D)`. The
        rounds run as the agents run theirs (own message first, then the neighbours'), so a
        centralized run on this backend computes what its ROS agents compute."""
        nbr = neighbour_mask(positions, self.config.max_neighbours, self.config.fov_radius)
        e = self.encode_many(obs, hidden)
        for _ in range(self.config.comm_rounds):
            e = self.comm_round_many(e, [e[row] for row in nbr])
        q = self.q_values(e)
        return StepOutput(greedy(q), q, e, nbr)

    def encode(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """This tick's message `e (D,)` from the agent's `obs (6, k, k)` and previous `hidden (D,)`."""
        return self.encode_many(np.asarray(obs)[None], np.asarray(hidden)[None])[0]

    def encode_many(self, obs: np.ndarray, hidden: np.ndarray) -> np.ndarray:
        """`encode` of n agents in one call: `obs (n, 6, k, k)`, `hidden (n, D)` -> `(n, D)`."""
        obs = _f32(obs)
        self._check_obs(obs)
        return self._encode.run(None, {"obs": obs, "hidden": _f32(hidden)})[0]

    def comm_round(self, own: np.ndarray, neighbour_messages: np.ndarray) -> np.ndarray:
        """One round: the agent's message and its neighbours' `(k, D)` -> updated message.
        With no neighbour (k = 0) the message is returned unchanged."""
        d = self.config.hidden_dim
        msgs = np.asarray(neighbour_messages, dtype=np.float32).reshape(-1, d)
        if len(msgs) == 0:
            return np.asarray(own, dtype=np.float32)
        return self.comm_round_many(_f32(own).reshape(1, d), [msgs])[0]

    def comm_round_many(self, owns: np.ndarray, neighbour_messages: list[np.ndarray]) -> np.ndarray:
        """`comm_round` of n agents in one call: `owns (n, D)`, agent i's neighbours' messages
        `neighbour_messages[i] (k_i, D)` -> `(n, D)`; an agent with k_i = 0 keeps its message."""
        owns = _f32(owns)
        keys, allowed = group_keys(owns, neighbour_messages)
        has = allowed[:, 1:].any(1, keepdims=True)
        return self._round.run(None, {"own": owns, "keys": keys, "allowed": allowed, "has": has})[0]

    def q_values(self, message: np.ndarray) -> np.ndarray:
        """Q `(5,)` (or `(n, 5)`) from the final message(s) `e''`."""
        e = _f32(message)
        q = self._head.run(None, {"e": e.reshape(-1, self.config.hidden_dim)})[0]
        return q.reshape(*e.shape[:-1], NUM_ACTIONS)
