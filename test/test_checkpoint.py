"""Checkpoints: both formats round-trip, the paper's key table, and every refusal."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import random

import pytest
import torch
from core_helpers import SMALL_CONFIG

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.policy.contract import CheckpointError
from dhc_ros.policy.loader import load_policy
from dhc_ros.policy.network import DHCNet, NetConfig, count_parameters

C, D = 128, 256
PAPER_SHAPES = {
    "obs_encoder.0.weight": (C, 6, 3, 3),
    "obs_encoder.0.bias": (C,),
    **{
        f"obs_encoder.{i}.{block}.{p}": (C, C, 3, 3) if p == "weight" else (C,)
        for i in (2, 3, 4)
        for block in ("block1", "block2")
        for p in ("weight", "bias")
    },
    "obs_encoder.5.weight": (16, C, 1, 1),
    "obs_encoder.5.bias": (16,),
    "recurrent.weight_ih": (3 * D, 784),
    "recurrent.weight_hh": (3 * D, D),
    "recurrent.bias_ih": (3 * D,),
    "recurrent.bias_hh": (3 * D,),
    **{
        f"comm.self_attn.{m}.{p}": (128, D) if p == "weight" else (128,)
        for m in ("W_Q", "W_K", "W_V")
        for p in ("weight", "bias")
    },
    "comm.self_attn.W_O.weight": (64, 128),
    "comm.update_cell.weight_ih": (3 * D, 64),
    "comm.update_cell.weight_hh": (3 * D, D),
    "comm.update_cell.bias_ih": (3 * D,),
    "comm.update_cell.bias_hh": (3 * D,),
    "adv.weight": (5, D),
    "adv.bias": (5,),
    "state.weight": (1, D),
    "state.bias": (1,),
}


@pytest.fixture(scope="module")
def paper_net():
    torch.manual_seed(0)
    return DHCNet().eval()


@pytest.fixture
def small_net():
    torch.manual_seed(1)
    return DHCNet(SMALL_CONFIG).eval()


def q_of(net, seed=5, n=6):
    g = torch.Generator().manual_seed(seed)
    obs = (torch.rand(n, 6, 9, 9, generator=g) < 0.3).float()
    hidden = torch.randn(n, net.config.hidden_dim, generator=g)
    mask = torch.eye(n, dtype=torch.bool) | (torch.rand(n, n, generator=g) < 0.4)
    with torch.no_grad():
        return net(obs, hidden, mask)


def test_paper_architecture_keys_and_parameter_count(paper_net):
    shapes = {k: tuple(v.shape) for k, v in paper_net.state_dict().items()}
    assert shapes == PAPER_SHAPES
    assert list(shapes) == list(PAPER_SHAPES), "key order follows the module order of the reference"
    assert count_parameters(paper_net) == 2_050_582
    assert sum(torch.Size(s).numel() for s in PAPER_SHAPES.values()) == 2_050_582


def test_bare_upstream_state_dict_round_trip(tmp_path, paper_net):
    path = tmp_path / "upstream.pth"
    torch.save(paper_net.state_dict(), path)
    ckpt = load_checkpoint(path)
    assert ckpt.upstream
    assert ckpt.config == NetConfig()
    assert ckpt.path == str(path)
    assert not ckpt.net.training
    for a, b in zip(q_of(paper_net), q_of(ckpt.net), strict=True):
        assert torch.equal(a, b)
    policy = load_policy(str(path))
    assert policy.config == NetConfig()


def test_project_format_round_trip(tmp_path, small_net):
    path = tmp_path / "project.pt"
    save_checkpoint(path, small_net, {"trained": "unit test", "steps": 12}, optimizer={"lr": torch.tensor(1e-4)})
    assert sorted(os.listdir(tmp_path)) == ["project.pt"], "no temporary file is left behind"
    ckpt = load_checkpoint(path)
    assert not ckpt.upstream
    assert ckpt.config == SMALL_CONFIG
    assert ckpt.metadata["trained"] == "unit test" and ckpt.metadata["steps"] == 12
    assert "saved" in ckpt.metadata
    for a, b in zip(q_of(small_net), q_of(ckpt.net), strict=True):
        assert torch.equal(a, b)
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "dhc_ros.checkpoint/1"
    assert raw["config"] == dataclasses.asdict(SMALL_CONFIG)
    assert set(raw["config"]) >= {"cnn_channels", "hidden_dim", "num_heads", "comm_rounds", "fov_radius"}
    assert {"max_neighbours", "offmap_obstacle"} <= set(raw["config"])


def test_expect_refuses_another_architecture(tmp_path, small_net):
    path = tmp_path / "small.pt"
    save_checkpoint(path, small_net)
    assert load_checkpoint(path, expect=SMALL_CONFIG).config == SMALL_CONFIG
    with pytest.raises(CheckpointError, match=r"architecture differs .*'hidden_dim': \(256, 16\)"):
        load_checkpoint(path, expect=NetConfig())


def broken_state(kind: str, state: dict) -> tuple[dict, str]:
    state = dict(state)
    if kind == "missing":
        del state["adv.bias"]
        return state, r"missing key 'adv\.bias'$"
    if kind == "missing_many":
        del state["adv.bias"], state["state.weight"]
        return state, r"missing key 'adv\.bias' \(\+1 more\)"
    if kind == "unexpected":
        state["extra.weight"] = torch.zeros(3)
        return state, r"unexpected key 'extra\.weight'"
    if kind == "shape":
        state["adv.weight"] = torch.zeros(4, state["adv.weight"].shape[1])
        width = state["adv.weight"].shape[1]
        return state, rf"key 'adv\.weight' has shape \(4, {width}\), the network expects \(5, {width}\)"
    if kind == "nan":
        state["comm.update_cell.bias_hh"] = state["comm.update_cell.bias_hh"].clone()
        state["comm.update_cell.bias_hh"][3] = float("nan")
        return state, r"key 'comm\.update_cell\.bias_hh' holds non-finite values"
    if kind == "inf":
        state["obs_encoder.0.weight"] = torch.full_like(state["obs_encoder.0.weight"], float("inf"))
        return state, r"key 'obs_encoder\.0\.weight' holds non-finite values"
    if kind == "not_tensor":
        state["state.bias"] = [0.0]
        return state, r"key 'state\.bias' is a list, not a tensor"
    raise AssertionError(kind)


KINDS = ["missing", "missing_many", "unexpected", "shape", "nan", "inf", "not_tensor"]


@pytest.mark.parametrize("kind", KINDS)
def test_broken_upstream_state_dict_is_refused_by_name(tmp_path, paper_net, kind):
    state, pattern = broken_state(kind, paper_net.state_dict())
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"bad\.pth: " + pattern):
        load_checkpoint(path)


@pytest.mark.parametrize("kind", KINDS)
def test_broken_project_checkpoint_is_refused_by_name(tmp_path, small_net, kind):
    path = tmp_path / "bad.pt"
    save_checkpoint(path, small_net)
    payload = torch.load(path, weights_only=True)
    payload["state_dict"], pattern = broken_state(kind, payload["state_dict"])
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"bad\.pt: " + pattern):
        load_checkpoint(path)


def test_other_architecture_as_bare_state_dict_is_refused(tmp_path):
    # A bare state_dict means the paper's architecture; a narrower one fails on the first shape.
    path = tmp_path / "narrow.pth"
    torch.save(DHCNet(NetConfig(cnn_channels=32)).state_dict(), path)
    with pytest.raises(
        CheckpointError,
        match=r"narrow\.pth: key 'obs_encoder\.0\.weight' has shape \(32, 6, 3, 3\), "
        r"the network expects \(128, 6, 3, 3\)",
    ):
        load_checkpoint(path)


def test_broken_project_envelope(tmp_path, small_net):
    path = tmp_path / "env.pt"
    save_checkpoint(path, small_net)
    good = torch.load(path, weights_only=True)
    cases = [
        ({**good, "format": "other/2"}, r"key 'format' is 'other/2', expected 'dhc_ros\.checkpoint/1'"),
        ({k: v for k, v in good.items() if k != "format"}, r"key 'format' is None"),
        ({k: v for k, v in good.items() if k != "state_dict"}, r"key 'state_dict' missing or not a dict"),
        ({**good, "config": [1, 2]}, r"key 'config' missing or not a dict"),
        (
            {**good, "config": {**good["config"], "layers": 9}},
            r"key 'config': unknown architecture field\(s\) \['layers'\]",
        ),
    ]
    for payload, pattern in cases:
        torch.save(payload, path)
        with pytest.raises(CheckpointError, match=pattern):
            load_checkpoint(path)


def test_unreadable_files(tmp_path, small_net):
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "absent.pt")
    path = tmp_path / "full.pt"
    save_checkpoint(path, small_net)
    data = path.read_bytes()
    for cut in (len(data) // 2, 100, 0):
        (tmp_path / "cut.pt").write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=r"cut\.pt: not a readable torch file \(truncated or corrupt"):
            load_checkpoint(tmp_path / "cut.pt")
    # Damage anywhere gives a CheckpointError (or, for bytes inside tensor data, a loadable file):
    # never a raw torch, zip or unicode error.
    rng = random.Random(0)
    for trial in range(60):
        damaged = bytearray(data[: rng.randrange(len(data))] if trial % 2 else data)
        for _ in range(0 if trial % 2 else 4):
            damaged[rng.randrange(len(damaged))] = rng.randrange(256)
        (tmp_path / "cut.pt").write_bytes(bytes(damaged))
        with contextlib.suppress(CheckpointError):
            load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "text.pt").write_text("hello, I am not a checkpoint\n")
    with pytest.raises(
        CheckpointError, match=r"text\.pt: not a torch checkpoint \(neither a zip archive nor a pickle\)"
    ):
        load_checkpoint(tmp_path / "text.pt")


@pytest.mark.parametrize(
    ("obj", "type_name"), [([torch.zeros(2)], "list"), (torch.zeros(3), "Tensor"), (7, "int"), ("weights", "str")]
)
def test_non_dict_is_refused(tmp_path, obj, type_name):
    path = tmp_path / "odd.pt"
    torch.save(obj, path)
    with pytest.raises(CheckpointError, match=rf"odd\.pt: expected a dict .*got {type_name}"):
        load_checkpoint(path)


class Payload:
    """A class the weights-only loader has never heard of."""

    def __init__(self):
        self.weights = torch.zeros(2)


class RunsCommand:
    """Unpickling this would run a shell command that creates `marker`."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_foreign_class_is_refused(tmp_path):
    path = tmp_path / "obj.pt"
    torch.save({"net": Payload()}, path)
    with pytest.raises(CheckpointError, match=r"obj\.pt: refused, the file needs code to load .*Payload"):
        load_checkpoint(path)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
@pytest.mark.parametrize("how", ["torch.save", "pickle protocol 2", "pickle protocol 4"])
def test_pickle_calling_os_system_runs_nothing(tmp_path, how):
    marker = tmp_path / "it_ran"
    path = tmp_path / "evil.pt"
    if how == "torch.save":
        torch.save({"adv.weight": RunsCommand(marker)}, path)
    else:
        path.write_bytes(pickle.dumps(RunsCommand(marker), protocol=int(how[-1])))
    with pytest.raises(CheckpointError, match=r"evil\.pt: refused, the file needs code to load") as info:
        load_checkpoint(path)
    assert not marker.exists(), "the pickled command ran"
    message = str(info.value)
    assert "weights_only` set to `False`" not in message, "never advise loading without weights_only"
    if how != "pickle protocol 4":
        assert "system" in message, message
