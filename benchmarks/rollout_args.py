"""The command line the benchmarks that replay a checkpoint on an instance set share."""

from __future__ import annotations

import argparse


def checkpoint_parser(doc: str, limit: int) -> argparse.ArgumentParser:
    """`--checkpoint`, `--instances` and `--limit`, with the first paragraph of `doc` as description."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n", maxsplit=1)[0])
    parser.add_argument("--checkpoint", required=True, help="project checkpoint whose greedy policy drives")
    parser.add_argument("--instances", required=True, help=".npz instance set (dhc-make-instances or the test sets)")
    parser.add_argument(
        "--limit", type=int, default=limit, help=f"instances from the start of the set (default {limit})"
    )
    return parser
