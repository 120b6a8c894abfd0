"""`dhc-export`: a torch checkpoint as a numpy policy file, for agents that run without torch.

    dhc-export CHECKPOINT OUT.npz      # either torch format; '' = the shipped model

The file records the SHA-256 of the checkpoint it came from, so a loader given both can refuse a
stale export (`numpy_net.load_npz(..., source=CHECKPOINT)`); the shipped model's export,
`models/dhc_default.npz`, is checked that way against `models/dhc_default.pt`.
"""

from __future__ import annotations

import argparse
import os
import sys

from dhc_ros.policy.contract import CheckpointError
from dhc_ros.policy.loader import default_checkpoint
from dhc_ros.policy.numpy_net import sha256_file, write_npz


def export_npz(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike) -> str:
    """Convert a torch checkpoint (either format; '' = the shipped model) to a numpy policy file.
    Returns the checkpoint's SHA-256, recorded in the file."""
    from dhc_ros.policy.checkpoint import load_checkpoint

    path = os.fspath(checkpoint_path) or default_checkpoint()
    sha = sha256_file(path)  # hashed before it is read: what was loaded is what was hashed, barring a race
    ckpt = load_checkpoint(path)
    state = {k: v.detach().cpu().numpy() for k, v in ckpt.net.state_dict().items()}
    write_npz(
        out_path, ckpt.config.to_dict(), state, ckpt.metadata, source={"file": os.path.basename(path), "sha256": sha}
    )
    return sha


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dhc-export", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", help="torch checkpoint of either format ('' = the shipped model)")
    parser.add_argument("out", help="numpy policy file to write (.npz)")
    args = parser.parse_args(argv)
    try:
        sha = export_npz(args.checkpoint, args.out)
    except (CheckpointError, OSError) as err:
        print(f"dhc-export: {err}", file=sys.stderr)
        return 2
    print(f"{args.out}: exported from {args.checkpoint or default_checkpoint()} (SHA-256 {sha})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
