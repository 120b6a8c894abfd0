"""An independent oracle for the DHC network's arithmetic.

The batched path (`DHCPolicy.step`) and the per-agent path (`encode` / `comm_round` /
`q_values`) share the attention, GRU and Q-head code, so their agreement proves consistency,
not correctness. Here the forward pass is written again from DHC_SPEC.md (../shared/)
("Network") in plain float64 numpy, reading the weights by the checkpoint's key names, and
both torch paths are compared with it:

- on random weights, scaled so that attention is far from uniform and ReLUs both fire and
  not (asserted), for the paper's architecture (2,050,582 parameters, asserted) and the
  shipped model's;
- on the shipped model's weights, against golden Q-values stored below.

Each comparison also checks that the oracle with a known mutation (attention scores divided by
64 instead of sqrt(64) = 8, or the dueling head without `- mean(A)`) lies far outside the
tolerance, so the tolerances demonstrably catch those mistakes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import load_checkpoint
from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.network import DHCNet, NetConfig, count_parameters
from sim_world.sensing import heuristic_maps, neighbour_mask, observe

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "dhc_default.pt"
PAPER_PARAMETERS = 2_050_582
MASKED = -1e9

torch.set_num_threads(1)

# --------------------------------------------------------------------------- the oracle (numpy only)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _conv2d(x: np.ndarray, w: np.ndarray, b: np.ndarray, pad: int) -> np.ndarray:
    """torch.nn.Conv2d (stride 1, cross-correlation): `x (N, C, H, W)`, `w (O, C, k, k)` -> `(N, O, H', W')`."""
    k = w.shape[-1]
    if pad:
        x = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    win = np.lib.stride_tricks.sliding_window_view(x, (k, k), axis=(2, 3))  # (N, C, H', W', k, k)
    out = np.tensordot(win, w, axes=([1, 4, 5], [1, 2, 3]))  # (N, H', W', O)
    return out.transpose(0, 3, 1, 2) + b[None, :, None, None]


def _gru_cell(x: np.ndarray, h: np.ndarray, p: dict, name: str) -> np.ndarray:
    """torch.nn.GRUCell: gates r, z, n in that order along the 3*D rows."""
    gi = x @ p[f"{name}.weight_ih"].T + p[f"{name}.bias_ih"]
    gh = h @ p[f"{name}.weight_hh"].T + p[f"{name}.bias_hh"]
    d = h.shape[-1]
    r = _sigmoid(gi[:, :d] + gh[:, :d])
    z = _sigmoid(gi[:, d : 2 * d] + gh[:, d : 2 * d])
    n = np.tanh(gi[:, 2 * d :] + r * gh[:, 2 * d :])
    return (1.0 - z) * n + z * h


def _linear(x: np.ndarray, p: dict, name: str) -> np.ndarray:
    y = x @ p[f"{name}.weight"].T
    return y + p[f"{name}.bias"] if f"{name}.bias" in p else y


@dataclasses.dataclass
class Tick:
    """The inputs of one tick for n agents: `obs (n, 6, k, k)`, `hidden (n, D)` (the previous e''),
    `nbr (n, n)` bool, `[i, j]` True when j is a neighbour of i (diagonal False)."""

    obs: np.ndarray
    hidden: np.ndarray
    nbr: np.ndarray


def oracle(params: dict, cfg: NetConfig, tick: Tick, score_div: float | None = None, centre_adv: bool = True) -> dict:
    """One tick. Returns q, e, e'' and what the preconditions look at. `score_div` (default
    sqrt(head_dim)) and `centre_adv` exist to build the mutants."""
    p = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
    x = np.asarray(tick.obs, dtype=np.float64)
    relu_active = []

    def relu(a: np.ndarray) -> np.ndarray:
        relu_active.append(float((a > 0).mean()))
        return np.maximum(a, 0.0)

    x = relu(_conv2d(x, p["obs_encoder.0.weight"], p["obs_encoder.0.bias"], 0))
    for i in range(cfg.res_blocks):
        blk = f"obs_encoder.{2 + i}"
        y = relu(_conv2d(x, p[f"{blk}.block1.weight"], p[f"{blk}.block1.bias"], 1))
        x = relu(_conv2d(y, p[f"{blk}.block2.weight"], p[f"{blk}.block2.bias"], 1) + x)
    last = f"obs_encoder.{2 + cfg.res_blocks}"
    x = relu(_conv2d(x, p[f"{last}.weight"], p[f"{last}.bias"], 0))
    latent = x.reshape(len(x), -1)  # (C, H, W) order, as nn.Flatten
    e = _gru_cell(latent, np.asarray(tick.hidden, dtype=np.float64), p, "recurrent")

    n, heads, hd = len(e), cfg.num_heads, cfg.head_dim
    nbr = np.asarray(tick.nbr, dtype=bool)
    allowed = nbr | np.eye(n, dtype=bool)
    has_nbr = nbr.any(1)
    div = np.sqrt(hd) if score_div is None else score_div
    attn = []
    msg = e
    for _ in range(cfg.comm_rounds):
        q = _linear(msg, p, "comm.self_attn.W_Q")
        k = _linear(msg, p, "comm.self_attn.W_K")
        v = _linear(msg, p, "comm.self_attn.W_V")
        context = np.zeros((n, heads * hd))
        round_w = []
        for h in range(heads):
            cols = slice(h * hd, (h + 1) * hd)
            scores = q[:, cols] @ k[:, cols].T / div  # [i, j] = q_i . k_j / sqrt(hd)
            scores = np.where(allowed, scores, MASKED)
            w = np.exp(scores - scores.max(1, keepdims=True))
            w /= w.sum(1, keepdims=True)
            context[:, cols] = w @ v[:, cols]
            round_w.append(w)
        attn.append(np.stack(round_w))  # (heads, n, n)
        info = _linear(context, p, "comm.self_attn.W_O")
        updated = _gru_cell(info, msg, p, "comm.update_cell")
        msg = np.where(has_nbr[:, None], updated, msg)
    adv = _linear(msg, p, "adv")
    value = _linear(msg, p, "state")
    qv = value + adv - (adv.mean(1, keepdims=True) if centre_adv else 0.0)
    return {"q": qv, "e": e, "e2": msg, "attn": attn, "relu_active": relu_active, "allowed": allowed}


def params_of(net: DHCNet) -> dict:
    return {k: v.detach().cpu().numpy() for k, v in net.state_dict().items()}


# --------------------------------------------------------------------------- fixtures of the comparisons

# Six agents whose neighbour relation (spec rule: 2 nearest, then the window test) has agents with
# 2, 1 and 0 neighbours and is asymmetric (4 listens to 2, 2 does not listen to 4; 3 to 4, not 4 to 3...).
POSITIONS = np.array([(2, 2), (2, 3), (2, 5), (7, 2), (6, 6), (14, 14)])
NEIGHBOURS = np.array(
    [
        [0, 1, 1, 0, 0, 0],
        [1, 0, 1, 0, 0, 0],
        [1, 1, 0, 0, 0, 0],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 1, 1, 0, 0],
        [0, 0, 0, 0, 0, 0],
    ],
    dtype=bool,
)

# Gains (x 1/sqrt(fan_in)) of the random weights: large enough that ReLUs are about half active
# and attention is clearly not uniform, small enough that the GRUs are not saturated throughout.
GAINS = {"obs_encoder": 1.6, "W_Q": 3.0, "W_K": 3.0, "recurrent": 1.5}


def reinit(net: DHCNet, seed: int) -> DHCNet:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, prm in net.named_parameters():
            if prm.ndim == 1:
                std = 0.1
            else:
                gain = next((g for key, g in GAINS.items() if key in name), 1.0)
                std = gain / np.sqrt(prm[0].numel())
            prm.copy_(torch.randn(prm.shape, generator=gen) * std)
    return net.eval()


def per_agent(policy: DHCPolicy, obs: np.ndarray, hidden: np.ndarray, nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ROS agent nodes' path: each agent encodes, exchanges messages `comm_rounds` times, then acts."""
    n = len(obs)
    msgs = np.stack([policy.encode(obs[i], hidden[i]) for i in range(n)])
    for _ in range(policy.config.comm_rounds):
        msgs = np.stack([policy.comm_round(msgs[i], msgs[np.flatnonzero(nbr[i])]) for i in range(n)])
    return np.stack([policy.q_values(m) for m in msgs]), msgs


def mutants_are_caught(params: dict, cfg: NetConfig, tick: Tick, reference_q: np.ndarray, tol: float) -> None:
    """The tolerance must reject the two mistakes the policy tests once let through."""
    for mutation in ({"score_div": 64.0}, {"centre_adv": False}):
        q = oracle(params, cfg, tick, **mutation)["q"]
        gap = np.abs(q - reference_q).max()
        assert gap > 100 * tol, f"mutant {mutation} differs by only {gap:.2e}: the tolerance {tol} would not catch it"


# --------------------------------------------------------------------------- random weights


def shipped_config() -> NetConfig:
    return load_checkpoint(SHIPPED).config


def test_paper_architecture_has_the_spec_parameter_count():
    net = DHCNet(NetConfig())
    assert count_parameters(net) == PAPER_PARAMETERS
    assert sum(v.numel() for v in net.state_dict().values()) == PAPER_PARAMETERS  # no buffers hidden in it


@pytest.mark.parametrize("arch", ["paper", "shipped"])
def test_random_weights_match_the_oracle(arch):
    cfg = NetConfig() if arch == "paper" else shipped_config()
    net = reinit(DHCNet(cfg), seed=7)
    params = params_of(net)
    rng = np.random.default_rng(11)
    n = len(POSITIONS)
    obs = (rng.random((n, cfg.obs_channels, cfg.window, cfg.window)) < 0.3).astype(np.float32)
    hidden = rng.uniform(-0.9, 0.9, (n, cfg.hidden_dim)).astype(np.float32)
    nbr = neighbour_mask(POSITIONS, cfg.max_neighbours, cfg.fov_radius)
    np.testing.assert_array_equal(nbr, NEIGHBOURS)
    assert sorted(set(nbr.sum(1))) == [0, 1, 2]
    assert (nbr != nbr.T).any()

    ref = oracle(params, cfg, Tick(obs, hidden, nbr))

    # Preconditions: weights that exercise the arithmetic (not a uniform attention, not dead or
    # always-on ReLUs, messages that really change where an agent has neighbours).
    active = np.array(ref["relu_active"])
    assert ((active > 0.1) & (active < 0.9)).all(), active
    talkers = nbr.any(1)
    for weights in ref["attn"]:  # (heads, n, n)
        w = weights[:, talkers]
        entropy = -(w * np.log(np.where(w > 0, w, 1.0))).sum(-1)
        uniform = np.log(ref["allowed"][talkers].sum(1))
        assert (entropy < uniform - 1e-3).all(), (entropy, uniform)
        assert (entropy / uniform).mean() < 0.75, (entropy, uniform)
    assert (np.abs(ref["e2"] - ref["e"]).max(1)[talkers] > 0.3).all()
    np.testing.assert_array_equal(ref["e2"][~talkers], ref["e"][~talkers])
    assert np.abs(ref["q"]).max() > 0.5

    policy = DHCPolicy(net)
    batched = policy.step(obs, POSITIONS, hidden)
    np.testing.assert_array_equal(batched.neighbours, NEIGHBOURS)
    np.testing.assert_allclose(batched.q_values, ref["q"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(batched.hidden, ref["e2"], rtol=1e-5, atol=2e-5)
    q_one, e_one = per_agent(policy, obs, hidden, nbr)
    np.testing.assert_allclose(q_one, ref["q"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(e_one, ref["e2"], rtol=1e-5, atol=2e-5)

    # DHCNet.forward directly, with the comm mask = neighbours | identity.
    with torch.no_grad():
        comm = torch.from_numpy(nbr | np.eye(n, dtype=bool))
        q_fw, e_fw = net(torch.from_numpy(obs), torch.from_numpy(hidden), comm)
    np.testing.assert_allclose(q_fw.numpy(), ref["q"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(e_fw.numpy(), ref["e2"], rtol=1e-5, atol=2e-5)

    mutants_are_caught(params, cfg, Tick(obs, hidden, nbr), batched.q_values, 1e-5)


# --------------------------------------------------------------------------- golden values of the shipped model

# A hand-made 16x16 map ('#' obstacle), the six agents of POSITIONS and their goals. Ticks 1 and 2
# are the positions the world (sim_world.world.World.step) reached with the greedy actions of the
# golden Q-values; they are literals here so that the test depends on the observation layout and
# the network only, not on collision resolution.
GOLDEN_MAP = """
................
..#.......##....
#......#....#...
.....#..##..#...
.###.#.........#
.......#..#.....
..#.........##..
...#.##..#......
.........#...#..
.#..#..........#
.#..#...###.....
....#.........#.
..........#...#.
.##..#..#.......
.....#..........
...#.......#....
"""
GOLDEN_GOALS = np.array([(12, 3), (0, 15), (9, 9), (1, 5), (15, 0), (5, 12)])
GOLDEN_POSITIONS = [
    POSITIONS,
    np.array([(2, 3), (1, 3), (2, 6), (8, 2), (6, 5), (13, 14)]),
    np.array([(2, 4), (0, 3), (3, 6), (8, 3), (6, 4), (13, 13)]),
]
# Per-channel totals of the six agents' observations at each tick: a change here is the
# observation layout's (sim_world.sensing), not the network's.
GOLDEN_OBS_SUMS = [[14, 68, 97, 115, 87, 123], [12, 71, 96, 115, 100, 119], [12, 74, 104, 130, 101, 118]]
# Q-values (ticks, agents, actions) of models/dhc_default.pt (config cnn_channels 64, hidden 256),
# computed once by `oracle` above in float64 from the file's state_dict, tick 0 from a zero hidden
# state and each later tick from the oracle's e'' of the tick before, printed to 8 decimals.
# DHCNet agreed to 1e-6 when they were made.
GOLDEN_Q = np.array(
    [
        [
            [-4.08618348, -6.14420000, -2.04321698, -3.50377154, 0.85795396],
            [-4.45649250, 1.10186973, -4.79393168, -5.93371202, -2.83271832],
            [-3.97523848, -4.49354361, -3.90413971, -4.64829591, 0.58921994],
            [-2.62731430, -4.37612151, 0.00437020, -0.08691732, -3.93804944],
            [-4.13699664, -2.71796386, -5.41567786, 0.76291211, -4.02910446],
            [-7.19600666, 0.43380412, -6.62378234, -4.41684332, -5.90048383],
        ],
        [
            [-3.93372290, -5.50535095, 0.06533139, -4.91535178, 1.19729745],
            [-3.75366678, 1.07950485, -4.72550005, -5.97027036, -1.00014606],
            [-3.76276312, -4.15053134, 0.53899433, -5.21068069, -5.51789306],
            [-3.11598517, -3.36891487, -2.43952240, -2.58138491, 1.48338297],
            [-3.46593507, -1.91500506, -3.81713293, 0.40615804, -3.05674454],
            [-6.24094113, -6.99277065, -6.94239197, 0.15544146, -2.72407099],
        ],
        [
            [-4.05679671, -6.28890364, 1.05981434, -5.53888355, -6.09881006],
            [-3.54563490, -5.73852375, -4.40397248, -5.66251297, 0.96876134],
            [-4.59838280, -5.97339295, -3.09812058, -7.06087264, 0.22367099],
            [-0.93448740, -5.15736754, -2.23663858, -2.26102964, 1.54903088],
            [-3.96204218, -4.07313707, 0.34288553, -5.94791015, -4.56637189],
            [-7.49094300, 0.57476248, -6.35798366, -4.82447601, -6.99435487],
        ],
    ]
)


def golden_ticks():
    """(obs, neighbours) of each golden tick, from the map through sim_world.sensing."""
    grid = np.array([[c == "#" for c in row] for row in GOLDEN_MAP.split()], dtype=np.uint8)
    heuristic = heuristic_maps(grid, GOLDEN_GOALS)
    return [(observe(grid, pos, heuristic), neighbour_mask(pos)) for pos in GOLDEN_POSITIONS]


def test_shipped_model_reproduces_the_golden_q_values():
    ckpt = load_checkpoint(SHIPPED)
    cfg, params = ckpt.config, params_of(ckpt.net)
    policy = DHCPolicy(ckpt.net)
    n = len(POSITIONS)
    h_oracle = np.zeros((n, cfg.hidden_dim))
    h_batched = policy.initial_hidden(n)
    h_agents = policy.initial_hidden(n)
    for t, (obs, nbr) in enumerate(golden_ticks()):
        assert obs.sum(axis=(0, 2, 3)).astype(int).tolist() == GOLDEN_OBS_SUMS[t], f"tick {t}: observations changed"
        assert sorted(set(nbr.sum(1))) == [0, 1, 2]
        assert (nbr != nbr.T).any()
        golden = GOLDEN_Q[t]

        ref = oracle(params, cfg, Tick(obs, h_oracle, nbr))
        np.testing.assert_allclose(ref["q"], golden, rtol=0, atol=1e-7, err_msg=f"tick {t}: oracle")
        if t == 0:
            mutants_are_caught(params, cfg, Tick(obs, h_oracle, nbr), golden, 1e-4)

        batched = policy.step(obs, GOLDEN_POSITIONS[t], h_batched)
        np.testing.assert_allclose(batched.q_values, golden, rtol=0, atol=1e-4, err_msg=f"tick {t}: DHCPolicy.step")
        np.testing.assert_array_equal(batched.actions, golden.argmax(1))
        q_one, e_one = per_agent(policy, obs, h_agents, nbr)
        np.testing.assert_allclose(q_one, golden, rtol=0, atol=1e-4, err_msg=f"tick {t}: per-agent path")
        np.testing.assert_allclose(batched.hidden, ref["e2"], rtol=0, atol=2e-5, err_msg=f"tick {t}: e''")

        h_oracle, h_batched, h_agents = ref["e2"], batched.hidden, e_one
