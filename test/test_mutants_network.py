"""Tests that kill mutants of `dhc_ros.policy.network` the rest of the suite let survive (found by
`benchmarks/mutation_score.py`): the lossy communication path (`keep`), which only the ROS fault tests
reached before."""

from __future__ import annotations

import torch

from dhc_ros.policy.network import DHCNet, NetConfig

CONFIG = NetConfig(cnn_channels=16, res_blocks=1, hidden_dim=32, head_dim=8)


def _net_and_messages(n: int = 5):
    torch.manual_seed(0)
    net = DHCNet(CONFIG).eval()
    e = torch.randn(n, CONFIG.hidden_dim)
    mask = torch.rand(n, n) < 0.6
    mask |= torch.eye(n, dtype=torch.bool)
    return net, e, mask


def _per_agent_rounds(net: DHCNet, e: torch.Tensor, allowed: list[torch.Tensor]) -> torch.Tensor:
    """Each round, agent i updates from the messages allowed[r][i, j] (j != i), one agent at a time."""
    for a in allowed:
        e = torch.stack(
            [net.comm.round_one(e[i], e[[j for j in range(len(e)) if j != i and a[i, j]]]) for i in range(len(e))]
        )
    return e


def test_lost_messages_are_left_out_and_the_own_message_never_is():
    """With `keep`, round r listens only to the neighbours whose message was delivered in round r."""
    net, e, mask = _net_and_messages()
    n = len(e)
    g = torch.Generator().manual_seed(1)
    delivered = [torch.rand(n, n, generator=g) < 0.5 for _ in range(CONFIG.comm_rounds)]
    for d in delivered:
        d.fill_diagonal_(False)  # the own message "lost" too: it must count all the same
    rounds = iter(delivered)
    with torch.no_grad():
        got = net.communicate(e, mask, keep=lambda: next(rounds))
        want = _per_agent_rounds(net, e, [mask & d for d in delivered])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_keep_delivering_everything_is_the_lossless_policy():
    """`keep` that delivers every message gives exactly the spec's communication."""
    net, e, mask = _net_and_messages()
    calls = []

    def keep_all():
        calls.append(1)
        return torch.ones(len(e), len(e), dtype=torch.bool)

    with torch.no_grad():
        got = net.communicate(e, mask, keep=keep_all)
        want = net.communicate(e, mask)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert len(calls) == CONFIG.comm_rounds  # asked once per round
