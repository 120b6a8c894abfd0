"""Prioritized replay of fixed-length sequences, from one learning agent's perspective.

An actor hands over whole episodes (`Episode`). The replay cuts each into windows of
`seq_len` steps (starts 0, seq_len, 2 seq_len, ...); a window is one prioritized item.
Sampling a window gives the learner what it needs to unroll the DHC network over it:

- every agent's observations at every step of the window and of the n-step bootstrap
  steps after it (the learning agent's neighbours' messages depend on them),
- the neighbour lists at those steps (who talks to whom),
- every agent's GRU hidden state at the window start, as the actor recorded it,
- the learning agent's actions, n-step returns, discounts (0 after success) and the
  step to bootstrap from.

Observations are binary, so they are stored bit-packed (61 bytes per agent and step
instead of 1944). A batch mixes episodes with different agent counts: agents are padded
to the batch's largest count, and a padded agent is nobody's neighbour.

The class works without Ray (tests use it directly); `cli.py` wraps it with `ray.remote`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dhc_ros.training.dqn.sumtree import SumTree


@dataclasses.dataclass
class Episode:
    """One finished episode as an actor records it (T steps, n agents, k neighbour places).

    `hidden[w]` is every agent's GRU state *entering* step `w * seq_len`.
    """

    obs_bits: np.ndarray  # (T+1, n, B) uint8, pack_obs of each step's observations, incl. the final one
    neighbours: np.ndarray  # (T+1, n, k) int16, neighbour ids per step, -1 for an empty place
    hidden: np.ndarray  # (ceil(T / seq_len), n, D) float16
    actions: np.ndarray  # (T,) int64, the learning agent's
    rewards: np.ndarray  # (T,) float32, the learning agent's
    learner: int  # index of the learning agent
    success: bool  # every agent on its goal at step T
    task: tuple[int, int]  # (agents, map size)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.obs_bits.shape[1])

    def check(self, seq_len: int) -> None:
        """Raise `ValueError` naming the first inconsistent array."""
        t, n = self.length, self.num_agents
        if t < 1:
            raise ValueError("episode has no steps")
        expect = {
            "obs_bits": (t + 1, n),
            "neighbours": (t + 1, n),
            "hidden": (-(-t // seq_len), n),
            "rewards": (t,),
        }
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if tuple(got[: len(shape)]) != shape:
                raise ValueError(f"episode '{name}' has shape {got}, expected {shape} + ...")
        if not 0 <= self.learner < n:
            raise ValueError(f"episode learner index {self.learner} outside 0..{n - 1}")


def pack_obs(obs: np.ndarray) -> np.ndarray:
    """`(..., C, k, k)` binary observations -> `(..., ceil(C k k / 8))` uint8."""
    flat = obs.reshape(*obs.shape[:-3], -1)
    return np.packbits(flat.astype(np.uint8, copy=False), axis=-1)


def unpack_obs(bits: np.ndarray, obs_shape: tuple[int, int, int]) -> np.ndarray:
    """Inverse of `pack_obs`: `(..., B)` uint8 -> `(..., C, k, k)` uint8."""
    count = int(np.prod(obs_shape))
    return np.unpackbits(bits, axis=-1, count=count).reshape(*bits.shape[:-1], *obs_shape)


def nstep_targets(rewards: np.ndarray, success: bool, n: int, gamma: float):
    """Per step t: n-step return, the step to bootstrap from, and its discount (0 if terminal)."""
    t_len = len(rewards)
    steps = np.arange(t_len)
    span = np.minimum(n, t_len - steps)
    padded = np.concatenate([rewards.astype(np.float64), np.zeros(n)])
    powers = gamma ** np.arange(n)
    returns = np.zeros(t_len)
    for k in range(n):
        returns += np.where(k < span, powers[k] * padded[steps + k], 0.0)
    boot = steps + span
    discount = gamma**span
    if success:
        discount = np.where(boot == t_len, 0.0, discount)  # the final state is terminal
    return returns.astype(np.float32), boot.astype(np.int64), discount.astype(np.float32)


@dataclasses.dataclass
class _Stored:
    episode: Episode
    returns: np.ndarray
    boot: np.ndarray
    discount: np.ndarray
    refs: int


class SequenceReplay:
    """Fixed-capacity prioritized replay of `seq_len` windows (oldest windows are overwritten)."""

    def __init__(  # noqa: PLR0913, PLR0917 - the replay's shapes, one per stored array
        self,
        capacity: int,
        seq_len: int,
        n_step: int,
        gamma: float,
        alpha: float = 0.6,
        beta: float = 0.4,
        priority_eta: float = 0.9,
        priority_eps: float = 1e-6,
        seed: int = 0,
    ):
        self.slots = max(1, capacity // seq_len)
        self.seq_len, self.n_step, self.gamma = seq_len, n_step, gamma
        self.alpha, self.beta, self.eta, self.eps = alpha, beta, priority_eta, priority_eps
        self.tree = SumTree(self.slots)
        self.rng = np.random.default_rng(seed)
        self.slot_episode = np.full(self.slots, -1, dtype=np.int64)
        self.slot_start = np.zeros(self.slots, dtype=np.int64)
        self.slot_len = np.zeros(self.slots, dtype=np.int64)
        self.slot_gen = np.zeros(self.slots, dtype=np.int64)  # bumped on overwrite: stale updates are dropped
        self.episodes: dict[int, _Stored] = {}
        self.next_slot = 0
        self.next_episode = 0
        self.max_priority = 1.0
        self.transitions = 0  # stored now
        self.added_transitions = 0  # ever
        self.added_episodes = 0
        self._adding = -1

    # ------------------------------------------------------------------ adding

    def add(self, episode: Episode) -> int:
        """Store an episode's windows at the current maximum priority; returns its transitions."""
        episode.check(self.seq_len)
        returns, boot, discount = nstep_targets(episode.rewards, episode.success, self.n_step, self.gamma)
        key = self.next_episode
        self.next_episode += 1
        starts = np.arange(0, episode.length, self.seq_len)
        stored = _Stored(episode, returns, boot, discount, refs=0)
        self.episodes[key] = stored
        self._adding = key  # may lose its own first windows to later ones; dropped at the end if so
        for s in starts:
            slot = self.next_slot
            self.next_slot = (self.next_slot + 1) % self.slots
            self._evict(slot)
            self.slot_episode[slot] = key
            self.slot_start[slot] = s
            self.slot_len[slot] = min(self.seq_len, episode.length - s)
            self.slot_gen[slot] += 1
            self.transitions += int(self.slot_len[slot])
            stored.refs += 1
            self.tree.update([slot], [self.max_priority])
        self._adding = -1
        if stored.refs == 0:  # more windows than slots: the episode overwrote all its own windows
            del self.episodes[key]
        self.added_transitions += episode.length
        self.added_episodes += 1
        return episode.length

    def _evict(self, slot: int) -> None:
        key = int(self.slot_episode[slot])
        if key < 0:
            return
        self.transitions -= int(self.slot_len[slot])
        self.tree.update([slot], [0.0])
        stored = self.episodes[key]
        stored.refs -= 1
        if stored.refs == 0 and key != self._adding:
            del self.episodes[key]
        self.slot_episode[slot] = -1

    # ------------------------------------------------------------------ sampling

    def __len__(self) -> int:
        return self.transitions

    def stats(self) -> dict:
        return {
            "transitions": self.transitions,
            "windows": self.tree.count,
            "episodes": len(self.episodes),
            "added_transitions": self.added_transitions,
            "added_episodes": self.added_episodes,
        }

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """A padded batch of windows (see the module docstring); `L = seq_len + n_step` unrolled steps."""
        if self.tree.total <= 0:
            raise ValueError("replay is empty: add episodes before sampling")
        slots = self.tree.sample(batch_size, self.rng)
        prios = self.tree.get(slots)
        weights = (prios / self.tree.min) ** (-self.beta)
        eps = [self.episodes[int(k)] for k in self.slot_episode[slots]]
        s_len, n_step = self.seq_len, self.n_step
        unroll = s_len + n_step
        n_max = max(e.episode.num_agents for e in eps)
        first = eps[0].episode
        nbytes, k_nbr, hid = first.obs_bits.shape[-1], first.neighbours.shape[-1], first.hidden.shape[-1]

        obs_bits = np.zeros((batch_size, unroll, n_max, nbytes), dtype=np.uint8)
        neighbours = np.full((batch_size, unroll, n_max, k_nbr), -1, dtype=np.int16)
        step_valid = np.zeros((batch_size, unroll), dtype=bool)
        agent_valid = np.zeros((batch_size, n_max), dtype=bool)
        hidden = np.zeros((batch_size, n_max, hid), dtype=np.float32)
        learner = np.zeros(batch_size, dtype=np.int64)
        actions = np.zeros((batch_size, s_len), dtype=np.int64)
        returns = np.zeros((batch_size, s_len), dtype=np.float32)
        discounts = np.zeros((batch_size, s_len), dtype=np.float32)
        boot = np.zeros((batch_size, s_len), dtype=np.int64)
        loss_mask = np.zeros((batch_size, s_len), dtype=bool)
        for b, (slot, st) in enumerate(zip(slots, eps, strict=True)):
            ep = st.episode
            s = int(self.slot_start[slot])
            m = int(self.slot_len[slot])
            last = int(st.boot[s + m - 1])  # the furthest step this window bootstraps from
            u = last - s + 1
            n = ep.num_agents
            obs_bits[b, :u, :n] = ep.obs_bits[s : last + 1]
            neighbours[b, :u, :n] = ep.neighbours[s : last + 1]
            step_valid[b, :u] = True
            agent_valid[b, :n] = True
            hidden[b, :n] = ep.hidden[s // s_len]
            learner[b] = ep.learner
            actions[b, :m] = ep.actions[s : s + m]
            returns[b, :m] = st.returns[s : s + m]
            discounts[b, :m] = st.discount[s : s + m]
            boot[b, :m] = st.boot[s : s + m] - s
            loss_mask[b, :m] = True
        return {
            "obs_bits": obs_bits,
            "neighbours": neighbours,
            "step_valid": step_valid,
            "agent_valid": agent_valid,
            "hidden": hidden,
            "learner": learner,
            "actions": actions,
            "returns": returns,
            "discounts": discounts,
            "boot": boot,
            "loss_mask": loss_mask,
            "weights": weights.astype(np.float32),
            "slots": slots,
            "generations": self.slot_gen[slots].copy(),
        }

    # ------------------------------------------------------------------ priorities

    def window_priority(self, abs_td: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """`eta * max + (1 - eta) * mean` of |TD| over each window's valid steps."""
        abs_td = np.where(mask, abs_td, 0.0)
        count = np.maximum(mask.sum(-1), 1)
        return self.eta * abs_td.max(-1) + (1 - self.eta) * abs_td.sum(-1) / count

    def update_priorities(self, slots, generations, abs_td, mask) -> int:
        """Set window priorities from the learner's `|TD| (B, seq_len)` on its valid steps `mask`.
        Windows overwritten since they were sampled are skipped; returns how many were set."""
        slots = np.asarray(slots, dtype=np.int64)
        live = self.slot_gen[slots] == np.asarray(generations)
        live &= self.slot_episode[slots] >= 0
        prio = self.window_priority(np.asarray(abs_td, dtype=np.float64), np.asarray(mask, dtype=bool))
        values = (prio[live] + self.eps) ** self.alpha
        if values.size:
            self.tree.update(slots[live], values)
            self.max_priority = max(self.max_priority, float(values.max()))
        return int(live.sum())
