"""`dhc-eval`: success rate and average step of a checkpoint on MAPF test sets.

    dhc-eval --checkpoint models/dhc_default.pt --instances SET.npz [SET2.npz ...]
             [--limit K] [--max-steps 256] [--workers W] [--json OUT] [--trace OUT.npz]
             [--actions IN.npz] [--runtime centralized|ros] [--plot OUT.png]
    dhc-eval --map M.map --scen S1.scen [S2.scen ...] [--agents N]   # MovingAI: one instance per scenario
    dhc-eval --lifelong --goal-seed S ...                             # lifelong MAPF: throughput

Each instance starts from a fresh (zero) hidden state. Failures count as the step limit,
as in the paper. `--lifelong`: an agent on its goal gets its next goal at once (POGEMA's
on_target='restart', goals drawn by generators seeded from --goal-seed, the same for every
instance), each episode runs to the step limit, and the table gives the throughput (goals
reached by all agents per tick), per agent and the goals each agent reached.

`--actions` replays recorded `actions_{i}` through the world instead of a policy (no checkpoint
needed), to debug a recorded run or cross-check the world.

A mistake on the command line (a missing or damaged file, a bad value) is one line on stderr,
exit code 2. `--runtime ros` runs in a ROS domain of its own unless ROS_DOMAIN_ID is set.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import sys
import time

import numpy as np

from dhc_msgs_py.params import UsageExit
from dhc_msgs_py.values import COMM_MODES
from dhc_ros.policy.action_selection import MODES
from dhc_ros.policy.loader import AUTO, BACKENDS, describe
from sim_world.instances import Instance, InstanceError, load_movingai, load_npz, open_npz
from sim_world.world import STEP_LIMIT

# One policy per worker process, loaded once by the initializer.
_worker_policy = None


def _init_worker(checkpoint: str, selection: str | None, backend: str) -> None:
    global _worker_policy
    from dhc_ros.policy.loader import load_policy

    _worker_policy = load_policy(checkpoint, backend=backend)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)  # one core per worker; parallelism comes from processes
    _worker_policy.selection = _worker_policy.selection.with_mode(selection)


def _run_one(args: tuple[Instance, int, int, int, int | None]):
    from dhc_ros.runtime.centralized import run_episode

    instance, max_steps, seed, episode, goal_seed = args
    return run_episode(_worker_policy, instance, max_steps, seed, episode, goal_seed)


def _replay_one(args: tuple[Instance, np.ndarray, int, int | None]):
    from dhc_ros.runtime.centralized import replay_episode

    instance, actions, max_steps, goal_seed = args
    return replay_episode(instance, actions, max_steps, goal_seed)


def _progress(total: int, label: str):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=label, unit="inst", file=sys.stderr, leave=False, disable=None)
    except ImportError:  # tqdm is optional: evaluation works without a bar
        return None


# Many parameters on purpose: the instance set, its limits and the policy, as the CLI gathers them.
def run_centralized(instances, max_steps, workers, label, *, policy=None, seed=0, recorded=None, goal_seed=None):  # noqa: PLR0913
    """Results in instance order, run in `workers` processes (1 = in this process).

    `policy` is (checkpoint value, action-selection override); instance k is episode k of the run,
    as the ROS world numbers it, so `seed` gives both runtimes the same draws. `goal_seed`, one
    per instance (None: one-shot), makes every episode lifelong."""
    goal_seeds = goal_seed if goal_seed is not None else [None] * len(instances)
    if recorded is not None:
        fn, jobs, init = (
            _replay_one,
            [(*job, max_steps, g) for *job, g in zip(instances, recorded, goal_seeds, strict=True)],
            None,
        )
    else:
        jobs = [(inst, max_steps, seed, k, g) for k, (inst, g) in enumerate(zip(instances, goal_seeds, strict=True))]
        fn, init = _run_one, policy
    bar = _progress(len(jobs), label)
    results = []
    try:
        if workers <= 1:
            if init is not None:
                _init_worker(*init)
            for job in jobs:
                results.append(fn(job))
                if bar:
                    bar.update()
        else:
            # spawn, not fork: a forked child of a process that already ran torch can deadlock in OpenMP.
            ctx = multiprocessing.get_context("spawn")
            kwargs = {"initializer": _init_worker, "initargs": init} if init is not None else {}
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, **kwargs) as pool:
                # Small chunks keep the bar moving; not 1, which pays a round trip per instance.
                for res in pool.map(fn, jobs, chunksize=max(1, len(jobs) // (workers * 8))):
                    results.append(res)
                    if bar:
                        bar.update()
    finally:
        if bar:
            bar.close()
    return results


def load_recorded_actions(path: str, instances: list[Instance]) -> list[np.ndarray]:
    try:
        data = open_npz(path)
    except InstanceError as exc:
        raise UsageExit(f"dhc-eval: --actions {exc}") from None
    out = []
    with data:
        for i, inst in enumerate(instances):
            key = f"actions_{i}"
            if key not in data.files:
                raise UsageExit(f"dhc-eval: --actions {path}: missing key '{key}' for instance {inst.name}")
            acts = data[key]
            if acts.ndim != 2 or acts.shape[1] != inst.num_agents:
                raise UsageExit(
                    f"dhc-eval: --actions {path}: '{key}' has shape {acts.shape}, expected (T, {inst.num_agents})"
                )
            if acts.size and (acts.min() < 0 or acts.max() > 4):
                raise UsageExit(f"dhc-eval: --actions {path}: '{key}' holds actions outside 0..4")
            out.append(acts.astype(np.int64))
    return out


def summarize_lifelong(path: str, instances: list[Instance], results, max_steps: int, extra: dict) -> dict:
    """A lifelong set: throughput (goals reached by all agents per tick) per instance and on average,
    per agent, and the goals each agent reached (mean over instances)."""
    agents = instances[0].num_agents
    arrivals = np.array([r.arrivals for r in results], dtype=np.float64)  # (instances, n)
    throughput = float(np.mean([r.throughput for r in results]))
    return {
        "set": os.path.basename(path),
        "agents": agents,
        "map_size": list(instances[0].grid.shape),
        "max_steps": max_steps,
        "lifelong": True,
        "instances": [
            {
                "index": i,
                "throughput": float(r.throughput),
                "arrivals": list(r.arrivals),
                "steps": int(r.steps),
                "escapes": r.escapes,
            }
            for i, r in enumerate(results)
        ],
        "avg_throughput": throughput,
        "throughput_per_agent": throughput / agents,
        "goals_per_agent": arrivals.mean(axis=0).tolist(),
        **extra,
    }


def format_lifelong_table(summaries: list[dict]) -> str:
    head = "| set | agents | instances | throughput | per agent | goals per agent: min / mean / max |"
    rows = [head, "|---|---:|---:|---:|---:|---|"]
    for s in summaries:
        g = s["goals_per_agent"]
        rows.append(
            f"| {s['set']} | {s['agents']} | {len(s['instances'])} | {s['avg_throughput']:.3f} | "
            f"{s['throughput_per_agent']:.4f} | {min(g):.2f} / {float(np.mean(g)):.2f} / {max(g):.2f} |"
        )
    return "\n".join(rows)


def summarize(path: str, instances: list[Instance], results, max_steps: int, extra: dict) -> dict:
    from dhc_ros.tools.paper import paper_dhc

    steps = np.array([r.steps if r.success else max_steps for r in results], dtype=np.float64)
    side = instances[0].grid.shape[0] if instances[0].grid.shape[0] == instances[0].grid.shape[1] else None
    agents = instances[0].num_agents
    return {
        "set": os.path.basename(path),
        "agents": agents,
        "map_size": list(instances[0].grid.shape),
        "max_steps": max_steps,
        "instances": [
            {"index": i, "success": bool(r.success), "steps": int(r.steps), "escapes": r.escapes}
            for i, r in enumerate(results)
        ],
        "success_rate": float(np.mean([r.success for r in results])),
        "avg_steps": float(steps.mean()),
        "lower_bound": float(np.mean([inst.lower_bound() for inst in instances])),
        "paper_dhc_avg_steps": paper_dhc(side, agents) if side else None,
        **extra,
    }


def format_table(summaries: list[dict]) -> str:
    head = "| set | agents | instances | success rate | avg step | paper DHC | lower bound |"
    rows = [head, "|---|---:|---:|---:|---:|---:|---:|"]
    for s in summaries:
        paper = f"{s['paper_dhc_avg_steps']:.2f}" if s["paper_dhc_avg_steps"] is not None else "-"
        rows.append(
            f"| {s['set']} | {s['agents']} | {len(s['instances'])} | {s['success_rate']:.3f} | "
            f"{s['avg_steps']:.2f} | {paper} | {s['lower_bound']:.2f} |"
        )
    return "\n".join(rows)


def write_trace(path: str, results, offset: int = 0) -> None:
    arrays = {}
    for i, r in enumerate(results):
        arrays[f"positions_{offset + i}"] = r.positions.astype(np.int32)
        arrays[f"actions_{offset + i}"] = r.actions.astype(np.int8)
        if r.goals is not None:
            arrays[f"goals_{offset + i}"] = r.goals.astype(np.int32)
        if r.escapes is not None:
            arrays[f"escapes_{offset + i}"] = np.asarray(r.escapes, dtype=np.int32)
    np.savez_compressed(path, **arrays)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dhc-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--checkpoint",
        default="",
        help="checkpoint (project format or bare upstream state_dict); default: the shipped model",
    )
    p.add_argument("--untrained", type=int, metavar="SEED", help="evaluate a randomly initialised network instead")
    p.add_argument(
        "--action-selection",
        choices=MODES,
        help="override the checkpoint's action selection (a bare authors' state_dict means greedy)",
    )
    p.add_argument("--seed", type=int, default=0, help="run seed of the action-selection draws (default 0)")
    p.add_argument(
        "--lifelong",
        action="store_true",
        help="lifelong MAPF: an agent on its goal gets its next one; measures throughput to the step limit",
    )
    p.add_argument(
        "--goal-seed",
        type=int,
        default=0,
        metavar="S",
        help="with --lifelong: seed of the agents' goal generators, the same for every instance (default 0)",
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default=AUTO,
        help="who computes the network: onnx (ONNX Runtime) for the shipped model and .npz files, torch for "
        ".pt (auto), or one of torch, onnx, numpy for every file; --runtime ros gives the agents the same",
    )
    p.add_argument("--instances", nargs="+", default=[], metavar="FILE.npz", help="test set(s) in the .npz layout")
    p.add_argument("--map", metavar="FILE.map", help="a MovingAI map (with --scen)")
    p.add_argument("--scen", nargs="+", default=[], metavar="FILE.scen", help="MovingAI scenario(s) of --map: one set")
    p.add_argument(
        "--agents", type=int, metavar="N", help="with --map: the first N agents of each scenario (default: all)"
    )
    p.add_argument(
        "--pogema-maps",
        metavar="MAPS.yaml",
        help="POGEMA text maps (name: rows), agents placed as POGEMA 1.4 places them (with --agents)",
    )
    p.add_argument("--map-names", nargs="+", metavar="NAME", help="with --pogema-maps: these maps (default: all)")
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="K",
        help="with --pogema-maps: place each map with the POGEMA seeds S..S+K-1, S = --goal-seed (default 1)",
    )
    p.add_argument("--limit", type=int, metavar="K", help="only the first K instances of each set (K >= 1)")
    p.add_argument("--max-steps", type=int, default=STEP_LIMIT, help=f"step limit per instance (default {STEP_LIMIT})")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel processes (default: cores)")
    p.add_argument("--json", metavar="OUT", help="write per-instance results and the summary as JSON")
    p.add_argument(
        "--trace",
        metavar="OUT.npz",
        help="write positions_{i} (T+1,n,2) and actions_{i} (T,n) per instance (--lifelong: goals_{i} (T+1,n,2))",
    )
    p.add_argument(
        "--plot", metavar="OUT.png", help="plot success rate and average step vs agents, with paper DHC and lower bound"
    )
    p.add_argument("--actions", metavar="IN.npz", help="replay recorded actions_{i} instead of running a policy")
    p.add_argument(
        "--runtime",
        choices=("centralized", "ros"),
        default="centralized",
        help="centralized: one process runs world and batched policy; ros: world and agent nodes over ROS 2",
    )
    p.add_argument(
        "--single-process", action="store_true", help="with --runtime ros: host all agent nodes in one process"
    )
    p.add_argument(
        "--comm",
        choices=COMM_MODES,
        default=COMM_MODES[0],
        help="with --runtime ros: agents' messages through the world's relay, or direct between the agents",
    )
    p.add_argument(
        "--key-file", default="", metavar="KEY", help="with --runtime ros: sign every message with this shared key"
    )
    return p


def checked_policy(args: argparse.Namespace):
    """(checkpoint value, the action selection it runs with), refusing a bad file here, before any
    worker starts; ('', None) when recorded actions replace the policy."""
    if args.actions is not None:
        return "", None
    from dhc_ros.policy.contract import CheckpointError
    from dhc_ros.policy.loader import UNTRAINED, load_policy

    checkpoint = f"{UNTRAINED}:{args.untrained}" if args.untrained is not None else args.checkpoint
    try:
        return checkpoint, load_policy(checkpoint, backend=args.backend).selection.with_mode(args.action_selection)
    except CheckpointError as exc:
        raise UsageExit(f"dhc-eval: {exc}") from None


def check_args(args: argparse.Namespace) -> None:
    """Refuse a mistake on the command line (UsageExit: one line, exit code 2) before any work."""
    checks = [
        (args.max_steps < 1, f"--max-steps must be >= 1, got {args.max_steps}"),
        (not 0 <= args.seed < 2**32, f"--seed must be in 0..2^32-1, got {args.seed}"),
        (args.limit is not None and args.limit < 1, f"--limit must be >= 1, got {args.limit}"),
        (args.workers < 1, f"--workers must be >= 1, got {args.workers}"),
        (
            sum(map(bool, (args.instances, args.map or args.scen, args.pogema_maps))) != 1,
            "give one of --instances SET.npz ..., --map FILE.map --scen FILE.scen ..., --pogema-maps MAPS.yaml",
        ),
        (bool(args.map) != bool(args.scen), "a MovingAI set needs both --map and --scen"),
        (
            args.agents is not None and not (args.map or args.pogema_maps),
            "--agents goes with --map/--scen or --pogema-maps (a .npz set says how many)",
        ),
        (bool(args.pogema_maps) and args.agents is None, "--pogema-maps needs --agents N"),
        (args.seeds < 1, f"--seeds must be >= 1, got {args.seeds}"),
        (
            (args.map_names is not None or args.seeds != 1) and not args.pogema_maps,
            "--map-names and --seeds go with --pogema-maps",
        ),
        (args.agents is not None and args.agents < 1, f"--agents must be >= 1, got {args.agents}"),
        (bool(args.actions) and len(args.instances) > 1, "--actions replays one set at a time"),
        (args.runtime == "ros" and bool(args.actions), "--actions replays through the world alone; use centralized"),
        (not 0 <= args.goal_seed < 2**32, f"--goal-seed must be in 0..2^32-1, got {args.goal_seed}"),
        (
            args.lifelong and bool(args.plot),
            "--plot draws the one-shot figures (success, average step); not --lifelong",
        ),
        (args.runtime != "ros" and args.comm != COMM_MODES[0], f"--comm {args.comm} goes with --runtime ros"),
        (bool(args.key_file) and args.runtime != "ros", "--key-file signs ROS messages; it goes with --runtime ros"),
    ]
    for bad, message in checks:
        if bad:
            raise UsageExit(f"dhc-eval: {message}")
    if args.key_file:
        from dhc_msgs_py.auth import load_key

        try:
            load_key(args.key_file)
        except ValueError as exc:
            raise UsageExit(f"dhc-eval: --key-file: {exc}") from None


def load_sets(args: argparse.Namespace) -> list[tuple[str, list[Instance], list[int]]]:
    """`(label, instances, goal seeds)` per set: each .npz, the MovingAI scenarios of --map as one
    set, or the maps of --pogema-maps, each placed with every seed of --seeds (as POGEMA places
    them), as one set. An instance's goal seed is --goal-seed, or its POGEMA seed."""
    try:
        if args.map:
            insts = [load_movingai(args.map, scen, args.agents) for scen in args.scen]
            if len({i.num_agents for i in insts}) > 1:
                counts = ", ".join(f"{s}: {i.num_agents}" for s, i in zip(args.scen, insts, strict=True))
                raise UsageExit(f"dhc-eval: the scenarios differ in agent count ({counts}); give --agents N")
            insts = insts[: args.limit] if args.limit else insts
            return [(args.map, insts, [args.goal_seed] * len(insts))]
        if args.pogema_maps:
            return [load_pogema_set(args)]
        sets = [(path, load_npz(path, args.limit)) for path in args.instances]
        return [(path, insts, [args.goal_seed] * len(insts)) for path, insts in sets]
    except InstanceError as exc:
        raise UsageExit(f"dhc-eval: {exc}") from None


def load_pogema_set(args: argparse.Namespace) -> tuple[str, list[Instance], list[int]]:
    from sim_world.pogema_maps import load_pogema_maps

    maps = load_pogema_maps(args.pogema_maps)
    names = args.map_names or list(maps)
    unknown = [n for n in names if n not in maps]
    if unknown:
        raise UsageExit(f"dhc-eval: --map-names {unknown} not in {args.pogema_maps} (it has {len(maps)} maps)")
    seeds = [args.goal_seed + k for k in range(args.seeds)]
    pairs = [(name, s) for name in names for s in seeds][: args.limit]
    insts = [maps[name].instance(args.agents, s) for name, s in pairs]
    label = f"{os.path.basename(args.pogema_maps)}, {args.agents} agents"
    return label, insts, [s for _, s in pairs]


def ros_goal_seed(goal_seeds: list[int] | None) -> int | None:
    """The one goal seed a ROS world takes for all its episodes (None: one-shot)."""
    if goal_seeds is None:
        return None
    if len(set(goal_seeds)) > 1:
        raise UsageExit("dhc-eval: --runtime ros runs one goal seed for every instance; give --seeds 1")
    return goal_seeds[0]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    sets = load_sets(args)
    checkpoint, selection = checked_policy(args)
    if args.runtime == "ros":
        from dhc_msgs_py.ros_env import setup_ros_env

        setup_ros_env(fresh_domain=True)  # a run nobody watches: a free domain of its own unless one is set

    summaries, all_results = [], []
    for path, instances, goal_seeds in sets:
        goal_seed = goal_seeds if args.lifelong else None
        recorded = load_recorded_actions(args.actions, instances) if args.actions else None
        label = os.path.basename(path)
        t0 = time.perf_counter()
        if args.runtime == "ros":
            from dhc_ros.runtime.ros import evaluate

            results = evaluate(
                checkpoint,
                instances,
                args.max_steps,
                single_process=args.single_process,
                seed=args.seed,
                action_selection=args.action_selection or "",
                backend=args.backend,
                goal_seed=ros_goal_seed(goal_seed),
                comm=args.comm,
                key_file=args.key_file,
            )
        else:
            results = run_centralized(
                instances,
                args.max_steps,
                args.workers,
                label,
                policy=(checkpoint, args.action_selection, args.backend),
                seed=args.seed,
                recorded=recorded,
                goal_seed=goal_seed,
            )
        source = args.actions or describe(checkpoint)
        extra = {"runtime": args.runtime, "policy": source, "wall_s": round(time.perf_counter() - t0, 3)}
        if args.runtime == "ros":
            extra["comm"] = args.comm
        if selection is not None:
            extra |= {"action_selection": selection.to_dict(), "seed": args.seed, "backend": args.backend}
        if args.lifelong:
            extra["goal_seed"] = goal_seeds[0] if len(set(goal_seeds)) == 1 else goal_seeds
            summaries.append(summarize_lifelong(path, instances, results, args.max_steps, extra))
        else:
            summaries.append(summarize(path, instances, results, args.max_steps, extra))
        all_results.append(results)

    print(format_lifelong_table(summaries) if args.lifelong else format_table(summaries))
    if args.plot:
        from dhc_ros.tools.eval_plot import plot_summaries

        plot_summaries(summaries, args.plot)
    if args.json:
        payload = summaries[0] if len(summaries) == 1 else {"sets": summaries}
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=1)
    if args.trace:
        if len(all_results) > 1:
            base, ext = os.path.splitext(args.trace)
            for (path, _, _), results in zip(sets, all_results, strict=True):
                write_trace(f"{base}_{os.path.splitext(os.path.basename(path))[0]}{ext}", results)
        else:
            write_trace(args.trace, all_results[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
