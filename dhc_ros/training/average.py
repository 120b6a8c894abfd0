"""Average the weights of several checkpoints of one run into one checkpoint.

    dhc-average-checkpoints --out models/candidate.pt runs/RUN/snap_a.pt runs/RUN/snap_b.pt ...

Late in a low-learning-rate run the validation success still jumps from check to check (the
DAgger data follows the policy, so each snapshot is tuned to the states its predecessor
reached). The mean of the weights of snapshots along one trajectory is a flatter point than
any one of them (stochastic weight averaging), and costs nothing to try (for the shipped model
it did not help: models/dhc_default_experiments.md). It only makes sense
for snapshots of one run, so every input must have the same architecture; the output holds
the weights alone (no optimizer), with metadata naming its sources.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from dhc_ros.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dhc_ros.policy.network import DHCNet


def average_checkpoints(paths: Sequence[str]) -> tuple[DHCNet, list[dict]]:
    """The network whose every tensor is the mean over `paths`, and each input's metadata.

    Refuses (CheckpointError naming the file) an input whose architecture differs from the first."""
    if not paths:
        raise CheckpointError("no checkpoints to average")
    first = load_checkpoint(paths[0])
    sums = {k: v.detach().double().clone() for k, v in first.net.state_dict().items()}
    metas = [first.metadata]
    for path in paths[1:]:
        ck = load_checkpoint(path, expect=first.config)
        for k, v in ck.net.state_dict().items():
            sums[k] += v.detach().double()
        metas.append(ck.metadata)
    net = DHCNet(first.config)
    ref = net.state_dict()
    net.load_state_dict({k: (s / len(paths)).to(ref[k].dtype) for k, s in sums.items()})
    net.eval()
    return net, metas


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="checkpoint files of one run (project format)")
    p.add_argument("--out", required=True, help="where to write the averaged checkpoint")
    args = p.parse_args(argv)
    if os.path.abspath(args.out) in {os.path.abspath(c) for c in args.checkpoints}:
        p.error(f"--out {args.out} is one of the inputs")
    try:
        net, metas = average_checkpoints(args.checkpoints)
    except CheckpointError as exc:
        print(f"dhc-average-checkpoints: {exc}", file=sys.stderr)
        return 2
    updates = [m.get("updates") for m in metas]
    save_checkpoint(
        args.out,
        net,
        {
            "method": f"mean of the weights of {len(metas)} checkpoints",
            "averaged_from": [
                {"file": path, "updates": m.get("updates"), "run_dir": m.get("run_dir")}
                for path, m in zip(args.checkpoints, metas, strict=True)
            ],
            "updates": max((u for u in updates if isinstance(u, int)), default=None),
        },
    )
    print(f"wrote {args.out}: mean of {len(metas)} checkpoints (updates {updates})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
