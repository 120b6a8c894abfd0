"""The torch-free backends, ONNX Runtime (dhc_ros.policy.onnx_net) and numpy (numpy_net), equal the
torch one: call by call to float32 rounding, action for action over whole per-agent episodes; the
ONNX graphs they build are valid ONNX; the weights file round-trips and refuses broken files by
name; and an agent process running either never imports torch."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from core_helpers import SMALL_CONFIG

from dhc_ros.policy.contract import CheckpointError
from dhc_ros.policy.inference import DHCPolicy, greedy
from dhc_ros.policy.loader import default_checkpoint, load_policy
from dhc_ros.policy.network import DHCNet, NetConfig
from dhc_ros.policy.numpy_net import (
    FORMAT,
    META_KEY,
    NumpyPolicy,
    load_npz,
    source_sha256,
    state_shapes,
)
from dhc_ros.policy.onnx_net import OnnxPolicy, encode_graph, head_graph, round_graph
from dhc_ros.tools.export import export_npz
from sim_world.instances import random_instance
from sim_world.sensing import select_neighbours, sensed_agents
from sim_world.world import World

ATOL = 1e-5
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


TORCH_FREE = {"onnx": OnnxPolicy, "numpy": NumpyPolicy}


@pytest.fixture(scope="module")
def refs():
    """The torch policies: the shipped model and a random paper-size net."""
    return {"shipped": load_policy("", backend="torch"), "paper": DHCPolicy.untrained(seed=3)}


@pytest.fixture(scope="module", params=sorted(TORCH_FREE))
def pairs(request, refs):
    """{name: (torch policy, a torch-free policy over the same weights)}, once per torch-free backend."""
    return {name: (ref, TORCH_FREE[request.param].from_torch_policy(ref)) for name, ref in refs.items()}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("numpy_policy") / "shipped.npz"
    sha = export_npz(default_checkpoint(), path)
    return str(path), sha


# --------------------------------------------------------------------------- the architecture contract


def test_netconfig_from_a_file_refuses_unknown_and_non_integer_fields():
    for config in (NetConfig(), SMALL_CONFIG):
        assert NetConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown architecture field"):
        NetConfig.from_dict({"cnn_chanels": 64})
    with pytest.raises(ValueError, match="must be an integer"):
        NetConfig.from_dict({"hidden_dim": 256.0})


@pytest.mark.parametrize(
    "config", [NetConfig(), SMALL_CONFIG, NetConfig(cnn_channels=64)], ids=["paper", "small", "c64"]
)
def test_state_shapes_are_dhcnets(config):
    expected = {k: tuple(v.shape) for k, v in DHCNet(config).state_dict().items()}
    shapes = state_shapes(config)
    assert list(shapes) == list(expected)  # same keys, same order (the first missing key is the same one)
    assert shapes == expected


# --------------------------------------------------------------------------- call by call


def random_inputs(rng: np.random.Generator, config) -> tuple[np.ndarray, np.ndarray]:
    obs = (rng.random((config.obs_channels, config.window, config.window)) < 0.3).astype(np.float32)
    hidden = np.tanh(rng.standard_normal(config.hidden_dim)).astype(np.float32)
    return obs, hidden


@pytest.mark.parametrize("name", ["shipped", "paper"])
def test_every_call_equals_torch(pairs, name):
    ref, fast = pairs[name]
    assert fast.config.to_dict() == ref.config.to_dict()
    assert fast.metadata == ref.metadata and fast.selection == ref.selection
    np.testing.assert_array_equal(fast.initial_hidden(3), ref.initial_hidden(3))
    rng = np.random.default_rng(7)
    for _ in range(5):
        obs, hidden = random_inputs(rng, ref.config)
        msgs = []
        for h in (hidden, np.zeros_like(hidden), np.tanh(rng.standard_normal(hidden.shape)).astype(np.float32)):
            e = fast.encode(obs, h)
            assert e.dtype == np.float32 and e.shape == (ref.config.hidden_dim,)
            np.testing.assert_allclose(e, ref.encode(obs, h), atol=ATOL, rtol=0)
            msgs.append(ref.encode(obs, h))
        own, nbrs = msgs[0], np.stack(msgs[1:])
        for k in (0, 1, 2):
            out = fast.comm_round(own, nbrs[:k])
            assert out.dtype == np.float32
            np.testing.assert_allclose(out, ref.comm_round(own, nbrs[:k]), atol=ATOL, rtol=0)
        # k = 0 is the message itself, bit for bit; the order of neighbours does not matter.
        np.testing.assert_array_equal(fast.comm_round(own, np.zeros((0, ref.config.hidden_dim))), own)
        np.testing.assert_allclose(fast.comm_round(own, nbrs), fast.comm_round(own, nbrs[::-1]), atol=1e-6, rtol=0)
        # Float64 messages (decoded from a trace) are accepted as the torch backend accepts them.
        np.testing.assert_allclose(fast.comm_round(own.astype(np.float64), nbrs), fast.comm_round(own, nbrs), atol=1e-6)
        q = fast.q_values(own)
        assert q.shape == (5,) and q.dtype == np.float32
        np.testing.assert_allclose(q, ref.q_values(own), atol=ATOL, rtol=0)


@pytest.mark.parametrize("name", ["shipped", "paper"])
def test_batched_step_equals_torch(pairs, name):
    ref, fast = pairs[name]
    world = World(random_instance(11, 16, 40, 0.2))
    hidden = ref.initial_hidden(world.num_agents)
    for _ in range(3):
        a = ref.step(world.observe(ref.config.fov_radius), world.positions, hidden)
        b = fast.step(world.observe(ref.config.fov_radius), world.positions, hidden)
        np.testing.assert_array_equal(b.neighbours, a.neighbours)
        np.testing.assert_allclose(b.q_values, a.q_values, atol=ATOL, rtol=0)
        np.testing.assert_allclose(b.hidden, a.hidden, atol=ATOL, rtol=0)
        assert b.actions.dtype == np.int64 and b.q_values.dtype == np.float32
        np.testing.assert_array_equal(b.actions, a.actions)
        hidden = a.hidden
        world.step(a.actions)


@pytest.mark.parametrize("name", ["shipped", "paper"])
def test_many_agent_calls_equal_the_per_agent_ones(pairs, name):
    """What one-process hosting batches: n agents' encodes, rounds (each with its own 0..3 neighbours,
    padded to the widest) and Q heads in one call each, on both backends, equal the per-agent calls."""
    ref, fast = pairs[name]
    rng = np.random.default_rng(5)
    inputs = [random_inputs(rng, ref.config) for _ in range(7)]
    obs, hidden = np.stack([o for o, _ in inputs]), np.stack([h for _, h in inputs])
    owns = ref.encode_many(obs, hidden)
    counts = [0, 1, 3, 2, 0, 1, 3]
    neighbours = [owns[rng.choice(len(owns), k, replace=False)] for k in counts]
    for policy in (ref, fast):
        e = policy.encode_many(obs, hidden)
        assert e.shape == (7, ref.config.hidden_dim) and e.dtype == np.float32
        np.testing.assert_allclose(e, np.stack([policy.encode(o, h) for o, h in inputs]), atol=ATOL, rtol=0)
        rounds = policy.comm_round_many(owns, neighbours)
        assert rounds.shape == owns.shape and rounds.dtype == np.float32
        one = np.stack([policy.comm_round(own, m) for own, m in zip(owns, neighbours, strict=True)])
        np.testing.assert_allclose(rounds, one, atol=ATOL, rtol=0)
        for i, k in enumerate(counts):  # without neighbours the message stays, bit for bit; with, it moves
            assert np.array_equal(rounds[i], owns[i]) == (k == 0)
        np.testing.assert_allclose(policy.q_values(rounds), np.stack([policy.q_values(r) for r in rounds]), atol=ATOL)
        # a group where nobody has a neighbour
        np.testing.assert_array_equal(policy.comm_round_many(owns[:2], [owns[:0], owns[:0]]), owns[:2])


@pytest.mark.parametrize("config", [NetConfig(cnn_channels=64), SMALL_CONFIG], ids=["shipped-size", "small"])
def test_the_onnx_graphs_are_valid_onnx(config):
    """onnx_net writes its graphs' protobuf itself: the onnx package must read them back as a valid
    model (its checker with shape inference), every weight once as an initializer of its shape."""
    onnx = pytest.importorskip("onnx")
    state = {k: v.numpy() for k, v in DHCNet(config).state_dict().items()}
    weights = {k: v.shape for k, v in state.items()}
    seen = {}
    graphs = ((encode_graph, ["obs", "hidden"]), (round_graph, ["own", "keys", "allowed", "has"]), (head_graph, ["e"]))
    for build, inputs in graphs:
        model = onnx.load_from_string(build(config, state))
        onnx.checker.check_model(model, full_check=True)
        assert [i.name for i in model.graph.input] == inputs
        assert model.opset_import[0].version == 17 and model.ir_version == 9
        for init in model.graph.initializer:
            seen[tuple(init.dims)] = seen.get(tuple(init.dims), 0) + 1
    # every weight array of the state appears (the attention's W_Q/W_K/W_V are transposed for MatMul)
    for key, shape in weights.items():
        assert seen.get(tuple(shape), 0) + seen.get(tuple(shape[::-1]), 0) > 0, key


# --------------------------------------------------------------------------- whole episodes, per agent


def per_agent_tick(policy, world: World, hidden: list[np.ndarray]):
    """One tick the way agent nodes run it (as in test_policy): own observation, sensed neighbours,
    the neighbours' messages of each round."""
    obs = world.observe(policy.config.fov_radius)
    c = policy.config
    neighbours = [
        select_neighbours(sensed_agents(world.positions, i), c.max_neighbours, c.fov_radius)
        for i in range(world.num_agents)
    ]
    messages = [policy.encode(obs[i], hidden[i]) for i in range(world.num_agents)]
    empty = np.zeros((0, c.hidden_dim), dtype=np.float32)
    for _ in range(c.comm_rounds):
        sent = messages
        messages = [
            policy.comm_round(sent[i], np.stack([sent[j] for j in nbrs]) if nbrs else empty)
            for i, nbrs in enumerate(neighbours)
        ]
    return np.stack([policy.q_values(m) for m in messages]), messages


def top2_gap(q: np.ndarray) -> float:
    top = np.sort(q, axis=-1)
    return float((top[..., -1] - top[..., -2]).min())


@pytest.mark.parametrize("case", [("shipped", 8, 0), ("shipped", 12, 1), ("shipped", 16, 2), ("paper", 8, 3)], ids=str)
def test_episodes_act_identically(pairs, capsys, record_property, case):
    name, agents, seed = case
    ref, fast = pairs[name]
    world = World(random_instance(seed, 12, agents, 0.2), max_steps=40)
    hidden_ref = list(ref.initial_hidden(agents))
    hidden_fast = list(fast.initial_hidden(agents))
    gap, dq, ticks = np.inf, 0.0, 0
    while not world.finished:
        q_ref, hidden_ref = per_agent_tick(ref, world, hidden_ref)
        q_fast, hidden_fast = per_agent_tick(fast, world, hidden_fast)
        actions = greedy(q_ref)
        np.testing.assert_array_equal(greedy(q_fast), actions, err_msg=f"tick {world.tick}")
        gap, dq = min(gap, top2_gap(q_ref)), max(dq, float(np.abs(q_fast - q_ref).max()))
        world.step(actions)
        ticks += 1
    assert dq < ATOL, f"Q-values drifted apart over the episode: {dq}"
    record_property("smallest_top2_gap", gap)
    record_property("max_abs_dq", dq)
    with capsys.disabled():
        print(
            f"\n[{fast.backend} backend] {name} {agents} agents seed {seed}: {ticks} ticks identical, "
            f"max |dQ| {dq:.2e}, smallest top-2 gap {gap:.2e}"
        )


def test_agent_core_runs_a_torch_free_backend(pairs):
    # The agent core, unchanged, over the in-memory bus of test_ros_core_sim with a torch-free policy,
    # equals the centralized runner with the torch one (crowded: capped neighbours, collisions, escapes).
    from test_ros_core_sim import MemoryBus

    from dhc_ros.agent.core import AgentCore
    from dhc_ros.policy.action_selection import SelectionConfig
    from dhc_ros.runtime.centralized import run_episode
    from sim_world.node.world_core import WorldConfig, WorldCore

    selection = SelectionConfig(mode="escape", probability=0.5)  # greedy is the episodes test above
    ref = DHCPolicy(pairs["shipped"][0].net, pairs["shipped"][0].metadata)
    ref.selection = selection
    fast = type(pairs["shipped"][1]).from_torch_policy(ref)
    fast.selection = selection
    rng = np.random.default_rng(5)
    instances = [random_instance(rng, 9, 10, 0.2, f"t{i}") for i in range(2)]
    world = WorldCore(instances, WorldConfig(random_seed=0, max_steps=40, seed=11))
    MemoryBus(world, [AgentCore(i, fast) for i in range(10)]).run()
    for k, (inst, res) in enumerate(zip(instances, world.results, strict=True)):
        expected = run_episode(ref, inst, 40, seed=11, episode=k)
        np.testing.assert_array_equal(np.array(res["actions"]), expected.actions)
        assert res["escapes"] == expected.escapes
    assert sum(sum(r["escapes"]) for r in world.results) > 0, "the escape rule fired"


# --------------------------------------------------------------------------- the file: round trip and refusals


def test_export_load_round_trip(exported):
    path, sha = exported
    with open(default_checkpoint(), "rb") as f:
        assert sha == hashlib.sha256(f.read()).hexdigest()
    assert source_sha256(path) == sha
    ref = load_policy("", backend="torch")
    loaded = load_npz(path, source=default_checkpoint(), expect=ref.config.to_dict())
    direct = NumpyPolicy.from_torch_policy(ref)
    on_onnx = load_npz(path, source=default_checkpoint(), policy_class=OnnxPolicy)
    assert isinstance(on_onnx, OnnxPolicy) and on_onnx.metadata == ref.metadata
    assert loaded.config.to_dict() == ref.config.to_dict()
    assert loaded.metadata == ref.metadata and loaded.selection == ref.selection
    rng = np.random.default_rng(0)
    obs, hidden = random_inputs(rng, ref.config)
    e = loaded.encode(obs, hidden)
    np.testing.assert_array_equal(e, direct.encode(obs, hidden))  # the same float32 weights, bit for bit
    np.testing.assert_array_equal(on_onnx.encode(obs, hidden), OnnxPolicy.from_torch_policy(ref).encode(obs, hidden))
    np.testing.assert_allclose(loaded.q_values(e), ref.q_values(ref.encode(obs, hidden)), atol=ATOL, rtol=0)
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z[META_KEY]))
    assert header["format"] == FORMAT
    assert header["source"] == {"file": os.path.basename(default_checkpoint()), "sha256": sha}


def rewrite(src: str, dst, drop=(), replace: dict | None = None) -> str:
    """A copy of the numpy policy file `src` with keys dropped or replaced, written as np.savez writes."""
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for key in drop:
        del arrays[key]
    arrays.update(replace or {})
    with open(dst, "wb") as f:
        np.savez(f, **arrays)
    return str(dst)


def test_refuses_a_truncated_file(exported, tmp_path):
    path, _ = exported
    with open(path, "rb") as f:
        data = f.read()
    for cut in (len(data) // 2, len(data) - 10, 100):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: not a readable \.npz"):
            load_npz(bad)
    with pytest.raises(CheckpointError, match="no such numpy policy file"):
        load_npz(tmp_path / "absent.npz")


def test_refuses_a_missing_key(exported, tmp_path):
    bad = rewrite(exported[0], tmp_path / "missing.npz", drop=["comm.self_attn.W_O.weight"])
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: missing key 'comm.self_attn.W_O.weight'"):
        load_npz(bad)
    bad = rewrite(exported[0], tmp_path / "nometa.npz", drop=[META_KEY])
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: missing key '{META_KEY}'"):
        load_npz(bad)
    bad = rewrite(exported[0], tmp_path / "extra.npz", replace={"adv.scale": np.ones(5, np.float32)})
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: unexpected key 'adv.scale'"):
        load_npz(bad)


def test_refuses_a_wrong_shape_or_bad_values(exported, tmp_path):
    bad = rewrite(exported[0], tmp_path / "shape.npz", replace={"adv.weight": np.zeros((4, 256), np.float32)})
    with pytest.raises(
        CheckpointError, match=rf"{re.escape(str(bad))}: key 'adv.weight' has shape \(4, 256\), the network expects"
    ):
        load_npz(bad)
    weights = np.zeros((1, 256), np.float32)
    weights[0, 3] = np.nan
    bad = rewrite(exported[0], tmp_path / "nan.npz", replace={"state.weight": weights})
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: key 'state.weight' holds non-finite values"):
        load_npz(bad)
    bad = rewrite(exported[0], tmp_path / "int.npz", replace={"state.bias": np.zeros(1, np.int32)})
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: key 'state.bias' has dtype int32"):
        load_npz(bad)
    bad = rewrite(exported[0], tmp_path / "pickle.npz", replace={"state.bias": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(bad))}: refused, the file holds pickled objects"):
        load_npz(bad)


def test_refuses_a_source_hash_mismatch_and_another_architecture(exported, tmp_path):
    path, sha = exported
    other = tmp_path / "other.pt"
    with open(default_checkpoint(), "rb") as f:
        other.write_bytes(f.read() + b"\0")
    with pytest.raises(
        CheckpointError,
        match=rf"{re.escape(path)}: exported from a checkpoint with SHA-256 {sha}, but {re.escape(str(other))}",
    ):
        load_npz(path, source=other)
    with pytest.raises(CheckpointError, match=r"architecture differs .*'cnn_channels': \(128, 64\)"):
        load_npz(path, expect=NetConfig())


def test_from_state_refuses_bad_input():
    ref = DHCPolicy.untrained(seed=0, config=SMALL_CONFIG)
    state = {k: v.numpy() for k, v in ref.net.state_dict().items()}
    with pytest.raises(CheckpointError, match="state: config: unknown architecture field"):
        NumpyPolicy.from_state({**SMALL_CONFIG.to_dict(), "extra": 1}, state)
    with pytest.raises(CheckpointError, match=r"state: missing key 'recurrent\.weight_ih'"):
        NumpyPolicy.from_state(SMALL_CONFIG.to_dict(), {k: v for k, v in state.items() if k != "recurrent.weight_ih"})
    with pytest.raises(CheckpointError, match="state: metadata: action selection mode"):
        NumpyPolicy.from_state(SMALL_CONFIG.to_dict(), state, {"action_selection": {"mode": "boltzmann"}})
    # Float64 weights are accepted and computed in float32, as load_state_dict casts them.
    fast = NumpyPolicy.from_state(SMALL_CONFIG, {k: v.astype(np.float64) for k, v in state.items()})
    obs, hidden = random_inputs(np.random.default_rng(1), SMALL_CONFIG)
    np.testing.assert_allclose(fast.encode(obs, hidden), ref.encode(obs, hidden), atol=ATOL, rtol=0)


# --------------------------------------------------------------------------- an agent process without torch

AGENT_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from dhc_ros.policy.loader import load_policy
    from sim_world.instances import random_instance
    from sim_world.sensing import select_neighbours, sensed_agents
    from sim_world.world import World

    policy = load_policy(sys.argv[1], backend=sys.argv[2])
    assert policy.backend == sys.argv[2]
    c = policy.config
    world = World(random_instance(5, 10, 6, 0.2))
    obs = world.observe(c.fov_radius)
    hidden = policy.initial_hidden(world.num_agents)
    nbrs = [select_neighbours(sensed_agents(world.positions, i), c.max_neighbours, c.fov_radius)
            for i in range(world.num_agents)]
    msgs = [policy.encode(obs[i], hidden[i]) for i in range(world.num_agents)]
    for _ in range(c.comm_rounds):
        msgs = [policy.comm_round(msgs[i], np.stack([msgs[j] for j in n]).reshape(-1, c.hidden_dim))
                for i, n in enumerate(nbrs)]
    q = [policy.q_values(m).tolist() for m in msgs]
    print(json.dumps({"torch": "torch" in sys.modules, "onnx": "onnx" in sys.modules, "q": q}))
    """
)


@pytest.mark.parametrize("backend", sorted(TORCH_FREE))
def test_agent_process_never_imports_torch(exported, backend):
    path, _ = exported
    env = {**os.environ, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", AGENT_SCRIPT, path, backend],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["torch"] is False, f"the {backend} backend pulled torch into the agent process"
    assert result["onnx"] is False, "the onnx package (graph checks only) was imported by an agent"
    ref = load_policy("", backend="torch")
    world = World(random_instance(5, 10, 6, 0.2))
    out = ref.step(world.observe(ref.config.fov_radius), world.positions, ref.initial_hidden(world.num_agents))
    np.testing.assert_allclose(np.array(result["q"], dtype=np.float32), out.q_values, atol=ATOL, rtol=0)


def test_a_real_agent_node_on_the_shipped_model_runs_without_torch():
    """`dhc-agent` as users start it: the default checkpoint, backend auto -> onnx over the shipped
    model's export, no torch mapped."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dhc_ros.agent.node", "--ros-args", "-p", "agent_id:=0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        start_new_session=True,
    )
    try:
        lines = []
        for line in proc.stdout:  # the node logs one line once it is up, its policy loaded
            lines.append(line)
            if "agent 0 up" in line:
                break
        assert lines and "agent 0 up" in lines[-1], "".join(lines)
        assert "onnx backend" in lines[-1], lines[-1]
        with open(f"/proc/{proc.pid}/maps") as f:
            mapped = f.read()
        assert "libtorch" not in mapped and "torch/_C" not in mapped, "torch is loaded in the agent process"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
