"""dhc-widen-checkpoint: the widened network computes what the narrow one did, and can learn apart."""

from __future__ import annotations

import dataclasses

import torch
from core_helpers import SMALL_CONFIG

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.widen import main, widen_network

CONFIG = dataclasses.replace(SMALL_CONFIG, res_blocks=2)  # two blocks: the split also feeds a block's input


def rollout(net: DHCNet, ticks: int = 6, agents: int = 5, seed: int = 0) -> torch.Tensor:
    """Q-values of a few ticks with communication and the hidden state carried, as at test time."""
    gen = torch.Generator().manual_seed(seed)
    hidden = net.initial_hidden(agents)
    mask = torch.rand(agents, agents, generator=gen) < 0.5
    mask |= torch.eye(agents, dtype=torch.bool)
    qs = []
    with torch.no_grad():
        for _ in range(ticks):
            obs = (torch.rand(agents, 6, 9, 9, generator=gen) < 0.3).float()
            q, hidden = net(obs, hidden, mask)
            qs.append(q)
    return torch.stack(qs)


def test_the_widened_network_gives_the_same_q_values():
    torch.manual_seed(3)
    narrow = DHCNet(CONFIG)
    wide = widen_network(narrow, 19)  # not a multiple of 8: some channels get one copy, some two
    assert wide.config == dataclasses.replace(CONFIG, cnn_channels=19)
    assert wide.obs_encoder[0].weight.shape[0] == 19
    torch.testing.assert_close(rollout(wide), rollout(narrow), rtol=0, atol=1e-5)


def test_copies_of_a_channel_drift_apart_under_training():
    torch.manual_seed(4)
    wide = widen_network(DHCNet(CONFIG), 16)
    wide.train()
    opt = torch.optim.SGD(wide.parameters(), lr=0.1)
    obs = (torch.rand(7, 6, 9, 9) < 0.3).float()

    def first_conv_channels():
        return wide.obs_encoder[0](obs)

    before = first_conv_channels().detach()
    torch.testing.assert_close(before[:, 8:], before[:, :8], rtol=0, atol=0)  # copies at the start
    q, _ = wide(obs, wide.initial_hidden(7), torch.eye(7, dtype=torch.bool))
    q[:, 1].sum().backward()
    opt.step()
    after = first_conv_channels().detach()
    assert (after[:, 8:] - after[:, :8]).abs().max() > 1e-4, "an even split would keep the copies equal"


def test_cli_keeps_the_counters_and_names_the_source(tmp_path, capsys):
    torch.manual_seed(5)
    src = tmp_path / "narrow.pt"
    save_checkpoint(src, DHCNet(CONFIG), {"updates": 700, "samples": 9, "method": "imitation"})
    out = tmp_path / "wide.pt"
    assert main(["--cnn-channels", "16", "--out", str(out), str(src)]) == 0
    assert "8 -> 16 conv channels" in capsys.readouterr().out
    wide = load_checkpoint(out)
    assert wide.config.cnn_channels == 16
    assert wide.metadata["updates"] == 700 and wide.metadata["samples"] == 9
    assert wide.metadata["widened_from"] == {"file": str(src), "cnn_channels": 8, "seed": 0}
    assert "widened 8 -> 16" in wide.metadata["method"]
    torch.testing.assert_close(rollout(wide.net), rollout(load_checkpoint(src).net), rtol=0, atol=1e-5)


def test_narrowing_is_refused_by_name(tmp_path, capsys):
    src = tmp_path / "narrow.pt"
    save_checkpoint(src, DHCNet(CONFIG), {})
    out = tmp_path / "thin.pt"
    assert main(["--cnn-channels", "4", "--out", str(out), str(src)]) == 2
    err = capsys.readouterr().err
    assert "cnn_channels 4" in err and "8" in err
    assert not out.exists()
