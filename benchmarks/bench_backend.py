"""Torch, ONNX Runtime or plain numpy for the agents' inference: per-agent call times and the memory
of an agent process.

For the shipped model (models/dhc_default.pt) and a random paper-size network, the three backends
in the same run on the same inputs, one thread each:
- per-agent `encode`, one `comm_round` with 2 neighbours, `q_values`, and a whole tick (encode,
  the rounds with 2 neighbours, Q); median of `--calls` calls, the backends taking turns so that
  load from other processes falls on all alike; the outputs are checked to agree first. Two ways:
  warm, a backend's calls in blocks of `--block` (the first of each block not counted), as on a
  robot where one agent has the core to itself; and cold, call by call, each call after the other
  backends' have pushed its weights out of the caches, as when many agent processes share a core;
- in a fresh subprocess per backend and network: RSS, PSS and private memory (/proc/self/smaps_rollup)
  of a process that loads the policy (torch: the checkpoint; onnx and numpy: its exported .npz) and
  runs one tick, whether torch was imported, and the wall time of the whole process.
Prints the command line, the machine and markdown tables.

    .venv/bin/python benchmarks/bench_backend.py [--calls 300]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time

import numpy as np

THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One agent process: load the policy, run one tick for one agent with 2 neighbours, report memory.
AGENT_PROCESS = textwrap.dedent(
    """
    import sys, time
    start = time.perf_counter()
    backend, path = sys.argv[1], sys.argv[2]
    import numpy as np
    if backend == "torch":
        import torch
        torch.set_num_threads(1)
        from dhc_ros.policy.loader import load_policy
        policy = load_policy(path)
    elif backend in ("onnx", "numpy"):
        from dhc_ros.policy.loader import load_policy
        policy = load_policy(path, backend=backend)
    else:  # the floor: the interpreter, numpy and the world's sensing, no policy
        import sim_world.sensing
        policy = None
    loaded = time.perf_counter() - start
    if policy is not None:
        c = policy.config
        obs = np.zeros((c.obs_channels, c.window, c.window), np.float32)
        e = policy.encode(obs, policy.initial_hidden(1)[0])
        for _ in range(c.comm_rounds):
            e = policy.comm_round(e, np.stack([e, e]))
        policy.q_values(e)
    fields = {}
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            parts = line.split()
            if len(parts) == 3 and parts[2] == "kB":
                fields[parts[0].rstrip(":")] = int(parts[1])
    private = fields["Private_Clean"] + fields["Private_Dirty"]
    print(fields["Rss"], fields["Pss"], private, int("torch" in sys.modules), loaded)
    """
)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def interleaved(fns: dict, calls: int, block: int = 1) -> dict[str, float]:
    """Median ms per call of each function, the functions taking turns with `block` calls each;
    with block > 1 the first call of each turn warms the caches and is not counted."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():  # warm up
        fn()
    skip = 1 if block > 1 else 0
    for _ in range(-(-calls // (block - skip))):
        for name, fn in fns.items():
            for i in range(block):
                t = time.perf_counter()
                fn()
                if i >= skip:
                    times[name].append(time.perf_counter() - t)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


def make_inputs(policy, seed: int = 0):
    """A real observation of an agent and real messages: agent 0 and its two neighbours."""
    from sim_world.instances import random_instance
    from sim_world.world import World

    c = policy.config
    world = World(random_instance(seed, 12, 16, 0.2))
    obs = world.observe(c.fov_radius)
    hidden = policy.step(obs, world.positions, policy.initial_hidden(world.num_agents)).hidden
    return obs[0], hidden[0], hidden[1:3]


def time_calls(torch_policy, others: list, calls: int, block: int) -> list[tuple[str, list[float]]]:
    """(call, [ms of torch, ms of each of `others`]) rows."""
    obs, hidden, nbrs = make_inputs(torch_policy)
    rounds = torch_policy.config.comm_rounds
    policies = [torch_policy, *others]
    for pol in policies:  # agree before timing
        assert np.abs(pol.encode(obs, hidden) - torch_policy.encode(obs, hidden)).max() < 1e-5

    def tick(pol):
        def run():
            e = pol.encode(obs, hidden)
            for _ in range(rounds):
                e = pol.comm_round(e, nbrs)
            return pol.q_values(e)

        return run

    e = torch_policy.encode(obs, hidden)
    for pol in others:
        np.testing.assert_allclose(tick(pol)(), tick(torch_policy)(), atol=1e-5, rtol=0)
    rows = []
    for label, make in (
        ("encode", lambda p: lambda: p.encode(obs, hidden)),
        ("comm round, 2 neighbours", lambda p: lambda: p.comm_round(e, nbrs)),
        ("Q head", lambda p: lambda: p.q_values(e)),
        (f"whole tick (encode + {rounds} rounds + Q)", tick),
    ):
        med = interleaved({i: make(p) for i, p in enumerate(policies)}, calls, block)
        rows.append((label, [med[i] for i in range(len(policies))]))
    return rows


def agent_process(backend: str, path: str) -> tuple[int, int, int, bool, float, float]:
    env = {**os.environ, **THREAD_ENV, "PYTHONPATH": ROOT}
    t = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", AGENT_PROCESS, backend, path],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    wall = time.perf_counter() - t
    rss, pss, private, torch_loaded, loaded = done.stdout.split()
    return int(rss), int(pss), int(private), bool(int(torch_loaded)), float(loaded), wall


def main() -> int:
    if any(os.environ.get(k) != v for k, v in THREAD_ENV.items()):
        # One BLAS thread for numpy too: OpenBLAS reads its variables when numpy is first imported.
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **THREAD_ENV})
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=300, help="timed calls per backend and measurement")
    parser.add_argument("--block", type=int, default=25, help="calls per turn of the warm measurement")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from dhc_ros.policy.inference import DHCPolicy
    from dhc_ros.policy.loader import default_checkpoint, load_policy
    from dhc_ros.policy.numpy_net import NumpyPolicy, write_npz
    from dhc_ros.policy.onnx_net import OnnxPolicy
    from dhc_ros.tools.export import export_npz

    print(f"command: {' '.join([os.path.relpath(sys.executable, ROOT), *sys.argv])}")
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start; "
        f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}, "
        f"onnxruntime {__import__('onnxruntime').__version__}, "
        f"torch threads {torch.get_num_threads()}, {' '.join(f'{k}={v}' for k, v in THREAD_ENV.items())}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        shipped_npz = os.path.join(tmp, "shipped.npz")
        export_npz(default_checkpoint(), shipped_npz)
        paper = DHCPolicy.untrained(seed=0)
        paper_npz = os.path.join(tmp, "paper.npz")
        state = {k: v.numpy() for k, v in paper.net.state_dict().items()}
        write_npz(paper_npz, paper.config.to_dict(), state, paper.metadata)
        nets = [
            ("shipped", load_policy(default_checkpoint()), shipped_npz, default_checkpoint()),
            ("paper-size", paper, paper_npz, "untrained:0"),
        ]
        print(f"\n## per-agent calls, median of {args.calls} (ms, one thread)\n")
        print("| network | call | caches | torch | onnx | numpy | torch / onnx | torch / numpy |")
        print("|---|---|---|---:|---:|---:|---:|---:|")
        for name, ref, _, _ in nets:
            c = ref.config
            label = f"{name} (cnn {c.cnn_channels}, hidden {c.hidden_dim})"
            fast = [OnnxPolicy.from_torch_policy(ref), NumpyPolicy.from_torch_policy(ref)]
            for caches, block in ((f"warm (blocks of {args.block})", args.block), ("cold (call by call)", 1)):
                for call, (t_ms, o_ms, n_ms) in time_calls(ref, fast, args.calls, block):
                    times = f"{t_ms:.3f} | {o_ms:.3f} | {n_ms:.3f} | {t_ms / o_ms:.2f} | {t_ms / n_ms:.2f}"
                    print(f"| {label} | {call} | {caches} | {times} |")
        print("\n## one agent process: load the policy, run one tick (fresh subprocess each)\n")
        print("| network | backend | RSS MiB | PSS MiB | private MiB | torch imported | load s | process wall s |")
        print("|---|---|---:|---:|---:|---|---:|---:|")
        rss, pss, private, torch_loaded, loaded, wall = agent_process("none", "")
        print(
            f"| - | none (python + numpy + sim_world.sensing) | {rss / 1024:.1f} | {pss / 1024:.1f} | "
            f"{private / 1024:.1f} | {torch_loaded} | {loaded:.2f} | {wall:.2f} |"
        )
        for name, _, npz, spec in nets:
            for backend, path in (("torch", spec), ("onnx", npz), ("numpy", npz)):
                rss, pss, private, torch_loaded, loaded, wall = agent_process(backend, path)
                print(
                    f"| {name} | {backend} | {rss / 1024:.1f} | {pss / 1024:.1f} | {private / 1024:.1f} | "
                    f"{torch_loaded} | {loaded:.2f} | {wall:.2f} |"
                )
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
