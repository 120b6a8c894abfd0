"""`dhc-imitate`: imitation pre-training of the DHC network from planner demonstrations.

    dhc-imitate --config config/imitation_cpu.yaml --run-dir runs/imitation_x [--init-from models/dhc_default.pt]
    dhc-imitate --resume runs/imitation_x [--max-hours H]

Flags are the fields of `ImitationConfig`; a config file gives fields first, flags override it.
A resume reads the run's config.json, and flags given with it override it too (budgets and
schedules may change on a resume).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch

from dhc_msgs_py.params import argparse_help
from dhc_ros.training.config_files import ConfigError, check_scalar, read_config_file
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.trainer import Trainer

FIELDS = {f.name: f for f in dataclasses.fields(ImitationConfig)}


def _checked(values: dict, source: str, p: argparse.ArgumentParser) -> dict:
    """`values` when every key is a field of the right type, else the parser's error naming it."""
    for key, value in values.items():
        if key not in FIELDS:
            p.error(f"{source}: unknown field '{key}' (dhc-imitate --help lists the fields)")
        try:
            check_scalar(key, type(FIELDS[key].default), value, source)
        except ConfigError as exc:
            p.error(str(exc))
    return values


def parse_args(argv: list[str] | None = None) -> tuple[ImitationConfig, bool]:
    p = argparse.ArgumentParser(description="Imitation pre-training of DHC from planner demonstrations.")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from latest.pt")
    p.add_argument("--config", metavar="FILE", help="YAML or JSON file of config fields (flags override it)")
    for f in FIELDS.values():
        text = argparse_help(f"{f.metadata['help']} (default {f.default!r})")
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None, help=text)
    args = p.parse_args(argv)
    given = {k: getattr(args, k) for k in FIELDS if getattr(args, k) is not None}
    if args.config:
        try:
            values = read_config_file(args.config)
        except ConfigError as exc:
            p.error(str(exc))
        given = {**_checked(values, args.config, p), **given}
    if args.resume:
        path = os.path.join(args.resume, "config.json")
        if not os.path.isfile(path):
            p.error(f"--resume {args.resume}: no config.json there")
        with open(path) as f:
            # a run folder of a trainer version with other fields is refused by name
            base = _checked(json.load(f), path, p)
        given = {**base, **given, "run_dir": args.resume}
    try:
        return ImitationConfig(**given), bool(args.resume)
    except ConfigError as exc:
        p.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    torch.set_num_threads(1)
    config, resume = parse_args(argv)
    trainer = Trainer(config, resume=resume)
    print(f"imitation run {config.run_dir}: {'resumed at update ' + str(trainer.update) if resume else 'new'}")
    trainer.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
