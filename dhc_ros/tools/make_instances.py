"""`dhc-make-instances`: sets of random instances drawn by the test sets' recipe, for validation.

    dhc-make-instances --agents 4 8 16 --seed 4242 --out-dir val/      # 100 per set, 40x40, density 0.3

writes `val/40x40_{n}agents_0.3density_seed4242.npz` in the layout of the shared test sets, so
`dhc-eval --instances` reads them. Choosing a checkpoint on the test sets themselves would
overfit the figures it reports; these sets come from the same distribution and a seed of your
own. Set `n` of seed `s` is drawn from `numpy.random.default_rng([s, n])`, so each set is the
same whatever other agent counts are asked for with it.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from sim_world.instances import Instance, InstanceError, random_instance, save_npz


def make_set(seed: int, size: int, agents: int, density: float, count: int) -> list[Instance]:
    """`count` instances with `agents` agents on `size` x `size` maps of obstacle `density`."""
    rng = np.random.default_rng([seed, agents])
    return [random_instance(rng, size, agents, density, name=f"s{seed}_{agents}_{i}") for i in range(count)]


def set_filename(seed: int, size: int, agents: int, density: float) -> str:
    return f"{size}x{size}_{agents}agents_{density:g}density_seed{seed}.npz"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="dhc-make-instances",
        description="Write sets of random instances drawn by the test sets' recipe (validation sets).",
    )
    p.add_argument("--agents", type=int, nargs="+", required=True, help="agent count of each set")
    p.add_argument("--seed", type=int, required=True, help="seed of the sets (pick one no test set uses)")
    p.add_argument("--count", type=int, default=100, help="instances per set (default 100)")
    p.add_argument("--size", type=int, default=40, help="map side (default 40, as the shared test sets)")
    p.add_argument("--density", type=float, default=0.3, help="obstacle probability per cell (default 0.3)")
    p.add_argument("--out-dir", default=".", help="folder for the .npz files (made if missing)")
    args = p.parse_args(argv)
    if args.count < 1:
        p.error(f"--count must be at least 1, got {args.count}")
    if not 0.0 <= args.density < 1.0:
        p.error(f"--density must be in [0, 1), got {args.density}")
    if args.size < 2:
        p.error(f"--size must be at least 2, got {args.size}")
    if os.path.exists(args.out_dir) and not os.path.isdir(args.out_dir):
        p.error(f"--out-dir {args.out_dir}: exists and is not a folder")
    try:
        os.makedirs(args.out_dir, exist_ok=True)
    except OSError as exc:
        p.error(f"--out-dir {args.out_dir}: cannot make the folder ({exc.strerror})")
    for n in args.agents:
        try:
            instances = make_set(args.seed, args.size, n, args.density, args.count)
        except InstanceError as exc:
            print(f"dhc-make-instances: --agents {n}: {exc}", file=sys.stderr)
            return 2
        path = os.path.join(args.out_dir, set_filename(args.seed, args.size, n, args.density))
        save_npz(path, instances)
        print(f"{path}: {len(instances)} instances, {n} agents")
    return 0


if __name__ == "__main__":
    sys.exit(main())
