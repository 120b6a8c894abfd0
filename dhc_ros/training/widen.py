"""Widen the conv encoder of a checkpoint without changing what it computes (Net2Net).

    dhc-widen-checkpoint --cnn-channels 128 --out runs/wide_init.pt models/dhc_default.pt

A wider network trained from scratch would throw away hours of CPU training; widened this way it
starts with exactly the Q-values of the narrow one and can then be trained further with
`dhc-imitate --cnn-channels 128 --init-from runs/wide_init.pt`. Each new channel copies an old one
(its incoming weights and bias); the layer that reads the copies gets the old weight split between
them. Copies of one channel have identical activations, so any split that sums to the old weight
gives the same output. A random split, drawn per weight, is what lets the copies drift apart under
training: with an even split, copies would get identical gradients and stay copies forever.
Only `cnn_channels` changes; the GRU, the communication and the head are copied unchanged.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import torch

from dhc_ros.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dhc_ros.policy.network import DHCNet

# Split fractions are drawn from [SPLIT_LOW, SPLIT_HIGH] before normalising: far enough from even
# to break the symmetry, far enough from 0 that no copy starts without a share of the weight.
SPLIT_LOW, SPLIT_HIGH = 0.5, 1.5


def channel_sources(old: int, new: int) -> torch.Tensor:
    """For each new channel, the old channel it copies: the old ones first, then copies in turn."""
    return torch.arange(new) % old


def _split(weight: torch.Tensor, sources: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """`weight (out, old_in, ...)` -> `(out, new_in, ...)`, each old input's weight shared at
    random among the new inputs that copy it (the shares sum to the old weight, per element)."""
    picked = weight[:, sources]
    share = torch.empty(picked.shape, dtype=torch.float64).uniform_(SPLIT_LOW, SPLIT_HIGH, generator=gen)
    total = torch.zeros(weight.shape, dtype=torch.float64).index_add_(1, sources, share)
    return (picked.double() * share / total[:, sources]).to(weight.dtype)


def widen_network(net: DHCNet, cnn_channels: int, seed: int = 0) -> DHCNet:
    """A network whose encoder has `cnn_channels` channels and whose output equals `net`'s."""
    old_c = net.config.cnn_channels
    if cnn_channels < old_c:
        raise ValueError(
            f"cnn_channels {cnn_channels} is narrower than the checkpoint's {old_c}: only widening keeps the function"
        )
    wide = DHCNet(dataclasses.replace(net.config, cnn_channels=cnn_channels))
    src = channel_sources(old_c, cnn_channels)
    gen = torch.Generator().manual_seed(seed)
    old = net.state_dict()
    state = dict(old)
    convs = ["obs_encoder.0"]
    for i in range(net.config.res_blocks):
        convs += [f"obs_encoder.{2 + i}.block1", f"obs_encoder.{2 + i}.block2"]
    last = f"obs_encoder.{2 + net.config.res_blocks}"
    for name in convs:  # every layer that writes the encoder's channels copies its outputs
        weight = old[f"{name}.weight"][src]
        if name != "obs_encoder.0":  # and every one after the first also reads copies
            weight = _split(weight, src, gen)
        state[f"{name}.weight"] = weight.clone()
        state[f"{name}.bias"] = old[f"{name}.bias"][src].clone()
    state[f"{last}.weight"] = _split(old[f"{last}.weight"], src, gen)
    wide.load_state_dict(state)
    wide.eval()
    return wide


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="checkpoint to widen (project format)")
    p.add_argument("--cnn-channels", type=int, required=True, help="channels of the widened conv encoder")
    p.add_argument("--out", required=True, help="where to write the widened checkpoint")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weight split")
    args = p.parse_args(argv)
    if os.path.abspath(args.out) == os.path.abspath(args.checkpoint):
        p.error(f"--out {args.out} is the input")
    try:
        ckpt = load_checkpoint(args.checkpoint)
        wide = widen_network(ckpt.net, args.cnn_channels, args.seed)
    except (CheckpointError, ValueError) as exc:
        print(f"dhc-widen-checkpoint: {exc}", file=sys.stderr)
        return 2
    meta = dict(ckpt.metadata)  # the counters go on, so a run started from it numbers on
    meta.update(
        method=f"{meta.get('method', 'trained')}; conv encoder widened {ckpt.config.cnn_channels} -> "
        f"{args.cnn_channels} channels, same Q-values (dhc-widen-checkpoint)",
        widened_from={"file": args.checkpoint, "cnn_channels": ckpt.config.cnn_channels, "seed": args.seed},
    )
    meta.pop("saved", None)
    save_checkpoint(args.out, wide, meta)
    print(f"wrote {args.out}: {ckpt.config.cnn_channels} -> {args.cnn_channels} conv channels")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
