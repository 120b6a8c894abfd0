"""Rollout actors: episodes from the curriculum, recorded for the replay.

Each episode draws a map of one open task (obstacle density from the triangular
distribution), picks one learning agent, and runs every agent with the current network
and the spec's communication. Only the learning agent explores (epsilon-greedy with the
actor's Ape-X epsilon); the others act greedily. The actor records what the learner needs
to replay the episode from that agent's perspective: all agents' observations and
neighbour lists per step, their GRU states at window starts, and the learning agent's
actions and rewards (`sim_world.collisions`, the spec's rewards).

`RolloutActor` is plain Python; `cli.py` runs several as Ray actors.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from dhc_ros.policy.network import DHCNet
from dhc_ros.training.dqn.config import TrainConfig
from dhc_ros.training.dqn.replay import Episode, pack_obs
from sim_world.instances import Instance, InstanceError, random_instance
from sim_world.sensing import neighbour_mask
from sim_world.world import World


def sample_density(rng: np.random.Generator, config: TrainConfig) -> float:
    lo, mode, hi = config.density_low, config.density_mode, config.density_high
    return float(lo) if hi <= lo else float(rng.triangular(lo, mode, hi))


def sample_instance(rng: np.random.Generator, task: tuple[int, int], config: TrainConfig) -> Instance:
    """A random training map of `task = (agents, size)`; a density with no room is redrawn."""
    agents, size = task
    for _ in range(50):
        density = sample_density(rng, config)
        try:
            return random_instance(rng, size, agents, density, max_tries=5)
        except InstanceError:
            continue
    return random_instance(rng, size, agents, 0.0)


def neighbour_ids(mask: np.ndarray, k: int) -> np.ndarray:
    """`(n, n)` neighbour mask -> `(n, k)` int16 neighbour ids, -1 for empty places."""
    n = mask.shape[0]
    if k == 0:
        return np.zeros((n, 0), dtype=np.int16)
    order = np.argsort(~mask, axis=1, kind="stable")[:, :k]
    ids = np.where(np.take_along_axis(mask, order, 1), order, -1)
    if ids.shape[1] < k:  # fewer agents than places
        ids = np.pad(ids, ((0, 0), (0, k - ids.shape[1])), constant_values=-1)
    return ids.astype(np.int16)


class RolloutActor:
    """Runs episodes with its own copy of the network and sends them to the replay."""

    def __init__(self, config: dict | TrainConfig, index: int, replay=None, seed_offset: int = 0):
        self.config = config if isinstance(config, TrainConfig) else TrainConfig(**config)
        torch.set_num_threads(self.config.actor_threads)
        self.index = index
        self.epsilon = self.config.actor_epsilon(index)
        self.replay = replay
        # seed_offset differs per (re)start so a resumed run does not replay the same maps.
        self.rng = np.random.default_rng([self.config.seed, index, seed_offset])
        torch.manual_seed(self.config.seed * 1000 + index + seed_offset)
        self.net = DHCNet(self.config.net)
        self.net.eval()
        self.version = -1

    def set_weights(self, weights: dict, version: int) -> None:
        """Load `weights` (name -> numpy array or tensor) unless `version` is already loaded."""
        if version == self.version:
            return
        self.net.load_state_dict({k: torch.tensor(v) for k, v in weights.items()})  # copies: Ray's arrays are read-only
        self.version = version

    # ------------------------------------------------------------------ one episode

    @torch.inference_mode()
    def run_episode(self, task: tuple[int, int], instance: Instance | None = None) -> tuple[Episode, dict]:
        """Play one episode of `task`; returns it and a summary for the curriculum and metrics."""
        cfg = self.config
        net_cfg = self.net.config
        start = time.perf_counter()
        instance = instance or sample_instance(self.rng, task, cfg)
        world = World(instance, cfg.max_episode_steps)
        n = world.num_agents
        learner = int(self.rng.integers(n)) if cfg.learning_agent == "random" else 0
        hidden = torch.zeros(n, net_cfg.hidden_dim)
        eye = np.eye(n, dtype=bool)
        obs_bits, neighbours, hiddens, actions, rewards = [], [], [], [], []
        while True:
            obs = world.observe(net_cfg.fov_radius)
            nbr = neighbour_mask(world.positions, net_cfg.max_neighbours, net_cfg.fov_radius)
            obs_bits.append(pack_obs(obs))
            neighbours.append(neighbour_ids(nbr, net_cfg.max_neighbours))
            if world.finished:
                break
            if world.tick % cfg.seq_len == 0:
                hiddens.append(hidden.numpy().astype(np.float16))
            q, hidden = self.net(torch.from_numpy(obs), hidden, torch.from_numpy(nbr | eye))
            act = q.argmax(-1).numpy()
            if self.rng.random() < self.epsilon:
                act[learner] = self.rng.integers(q.shape[-1])
            result = world.step(act)
            actions.append(int(act[learner]))
            rewards.append(float(result.rewards[learner]))
        episode = Episode(
            obs_bits=np.stack(obs_bits),
            neighbours=np.stack(neighbours),
            hidden=np.stack(hiddens),
            actions=np.asarray(actions, dtype=np.int64),
            rewards=np.asarray(rewards, dtype=np.float32),
            learner=learner,
            success=world.solved,
            task=(int(task[0]), int(task[1])),
        )
        summary = {
            "task": episode.task,
            "success": bool(episode.success),
            "steps": episode.length,
            "return": float(episode.rewards.sum()),
            "seconds": time.perf_counter() - start,
            "actor": self.index,
            "epsilon": self.epsilon,
        }
        return episode, summary

    # ------------------------------------------------------------------ driver API

    def collect(self, weights_box: list, version: int, tasks: list, num_episodes: int = 1) -> list[dict]:
        """Run `num_episodes` episodes of tasks drawn uniformly from `tasks` and add them to the
        replay. `weights_box` is `[weights]` or `[ObjectRef]` (a list, so Ray does not fetch the
        weights unless this actor needs the new version). Returns the episodes' summaries."""
        if version != self.version:
            weights = weights_box[0]
            if not isinstance(weights, dict):
                import ray

                weights = ray.get(weights)
            self.set_weights(weights, version)
        summaries, pending = [], []
        for _ in range(num_episodes):
            task = tuple(tasks[int(self.rng.integers(len(tasks)))])
            episode, summary = self.run_episode(task)
            if self.replay is None:
                summary["episode"] = episode
            elif hasattr(self.replay, "add") and hasattr(self.replay.add, "remote"):
                pending.append(self.replay.add.remote(episode))
            else:
                self.replay.add(episode)
            summaries.append(summary)
        if pending:
            import ray

            ray.get(pending)  # the driver counts these transitions as stored once it has the summaries
        return summaries


def evaluate(net: DHCNet, instances: list[Instance], max_steps: int, epsilon: float = 0.0, seed: int = 0) -> float:
    """Success rate on fixed instances: greedy (`epsilon = 0`) or every agent epsilon-greedy
    with a seeded generator (which breaks the loops an undertrained greedy policy gets stuck in)."""
    rng = np.random.default_rng(seed)
    cfg = net.config
    net.eval()
    solved = []
    with torch.inference_mode():
        for inst in instances:
            world = World(inst, max_steps)
            n = world.num_agents
            hidden = torch.zeros(n, cfg.hidden_dim)
            eye = np.eye(n, dtype=bool)
            while not world.finished:
                nbr = neighbour_mask(world.positions, cfg.max_neighbours, cfg.fov_radius)
                q, hidden = net(torch.from_numpy(world.observe(cfg.fov_radius)), hidden, torch.from_numpy(nbr | eye))
                act = q.argmax(-1).numpy()
                explore = rng.random(n) < epsilon
                act[explore] = rng.integers(0, q.shape[-1], int(explore.sum()))
                world.step(act)
            solved.append(world.solved)
    return float(np.mean(solved))
