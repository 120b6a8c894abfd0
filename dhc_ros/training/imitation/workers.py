"""Making demonstrations: one at a time (`make_demo`), or by Ray actors beside the optimizer."""

from __future__ import annotations

import numpy as np
import torch

from dhc_ros.policy.network import DHCNet
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.demos import NO_LABEL, Demo, dagger_demo, expert_demo


def make_demo(
    net: DHCNet, config: ImitationConfig, rng: np.random.Generator, max_agents: int, dagger_share: float
) -> tuple[Demo | None, bool | None]:
    """One new demonstration on a fresh random instance: a DAgger rollout of `net` with probability
    `dagger_share`, else the planner's plan. Returns (demo or None when it holds no label, solved
    for a DAgger rollout else None)."""
    inst = config.instance_sampler().sample(rng, max_agents)
    solved = None
    if rng.random() < dagger_share:
        was_training = net.training
        net.eval()
        demo, solved, _ = dagger_demo(net, inst, rng, config.dagger_settings())
        net.train(was_training)
    else:
        demo = expert_demo(inst, rng, config.planner_config())
    if demo is None or not (demo.labels != NO_LABEL).any():
        return None, solved
    return demo, solved


class DemoWorker:
    """Makes demonstrations in its own process (run as a Ray actor), so planning and DAgger
    rollouts use another core instead of stalling the optimizer between its steps."""

    def __init__(self, config: ImitationConfig, seed: list[int]):
        torch.set_num_threads(1)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.net = DHCNet(config.net_config())
        self.net.eval()

    def generate(
        self, weights: dict | None, max_agents: int, dagger_share: float, agent_ticks: int
    ) -> list[tuple[Demo | None, bool | None]]:
        """`make_demo`'s results worth at least `agent_ticks`, DAgger ones driven by `weights`."""
        if weights is not None:
            self.net.load_state_dict({k: torch.tensor(v) for k, v in weights.items()})  # Ray's arrays are read-only
        out, made = [], 0
        while made < agent_ticks:
            demo, solved = make_demo(self.net, self.config, self.rng, max_agents, dagger_share)
            if demo is not None or solved is not None:
                out.append((demo, solved))
            if demo is not None:
                made += demo.length * demo.num_agents
        return out


class WorkerPool:
    """`config.workers` Ray actors, each always busy with one `generate` call; the weights of the
    network at the time of a call drive its DAgger rollouts."""

    def __init__(self, config: ImitationConfig, seed: list[int]):
        import ray

        from dhc_ros.training.ray_setup import start_ray

        self.config = config
        self.started_ray = start_ray(config.address, config.workers)
        actor = ray.remote(num_cpus=1)(DemoWorker)
        self.workers = [actor.remote(config, [*seed, i + 1]) for i in range(config.workers)]
        self.pending: dict = {}  # Ray future -> worker

    def submit_all(self, net: DHCNet, max_agents: int, dagger_share: float) -> None:
        for w in self.workers:
            self.submit(w, net, max_agents, dagger_share)

    def submit(self, worker, net: DHCNet, max_agents: int, dagger_share: float) -> None:
        weights = None
        if dagger_share > 0:
            weights = {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}
        ref = worker.generate.remote(weights, max_agents, dagger_share, self.config.worker_ticks)
        self.pending[ref] = worker

    def ready(self, block: bool, stop_requested: list[bool]) -> list[tuple[object, list]]:
        """(worker, its results) of every finished call, waiting for one when `block` (until a
        stop is requested: a worker's call can take minutes)."""
        import ray

        done, _ = ray.wait(list(self.pending), num_returns=1, timeout=0)
        while block and not done and not stop_requested:
            done, _ = ray.wait(list(self.pending), num_returns=1, timeout=1.0)
        return [(self.pending.pop(ref), ray.get(ref)) for ref in done]

    def stop(self) -> None:
        import ray

        for w in self.workers:
            ray.kill(w)
        self.workers, self.pending = [], {}
        if self.started_ray:
            ray.shutdown()
            self.started_ray = False
