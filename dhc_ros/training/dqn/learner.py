"""The learner: n-step double DQN over replayed sequences with the DHC network.

For a batch of windows it unrolls the network over every agent of each window (the
learning agent's messages depend on its neighbours' states, and theirs on their
neighbours'), starting from the stored GRU states, with the stored neighbour lists.
The convolutional encoder, which does not depend on the recurrent state, runs once for
all valid (step, agent) pairs of the batch; the GRU, communication and dueling head then
step through time. The TD target of step t is
    y_t = R_t^(n) + gamma^n * Q_target(s_{t+n}, argmax_a Q_online(s_{t+n}, a))
(double DQN; `double_dqn: false` uses max_a Q_target), 0 beyond a success. The loss is the
Huber TD error weighted by the importance weights, averaged over the windows' valid
steps; new window priorities go back to the replay.

With `bf16_autocast` the encoder's pass over the batch runs in bfloat16 (its convolutions are
nearly all of an update's time); the recurrent part, the head and the TD target stay float32.

The learning rate follows a step function of the learner step (halved at each
milestone), so a resumed run has exactly the same schedule. `Learner` is plain Python;
`cli.py` runs it as a Ray actor (on a GPU when the cluster has one).
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from torch.nn import functional as F

from dhc_ros.policy.network import DHCNet
from dhc_ros.training.device import pick_device, warn_if_bf16_emulated
from dhc_ros.training.dqn.config import TrainConfig
from dhc_ros.training.dqn.replay import unpack_obs


def comm_masks(neighbours: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """`(B, L, N, k)` neighbour ids (-1 empty) -> `(B, L, N, N)` bool masks incl. the diagonal
    for valid agents. Padded agents appear in no row but their own."""
    b, l_len, n, _ = neighbours.shape
    ids = neighbours.long()
    ids = torch.where(ids < 0, torch.full_like(ids, n), ids)  # empty places go to a spare column
    mask = torch.zeros(b, l_len, n, n + 1, dtype=torch.bool, device=neighbours.device)
    mask.scatter_(-1, ids, True)
    mask = mask[..., :n]
    eye = torch.eye(n, dtype=torch.bool, device=neighbours.device)
    return mask | (eye & agent_valid[:, None, :, None])


def td_targets(  # noqa: PLR0913, PLR0917 - the tensors of the n-step target, each named as in the formula
    q_online: torch.Tensor,
    q_target: torch.Tensor,
    boot: torch.Tensor,
    returns: torch.Tensor,
    discounts: torch.Tensor,
    double: bool,
) -> torch.Tensor:
    """n-step targets `(B, S)` from unrolled `q_online`, `q_target (B, L, A)`, bootstrap steps
    `boot (B, S)`, returns and discounts `(B, S)`. Double DQN evaluates the online argmax
    with the target network; plain DQN takes the target network's max."""
    index = boot[..., None].expand(-1, -1, q_target.shape[-1])
    q_boot = q_target.gather(1, index)  # (B, S, A) at each step's bootstrap state
    if double:
        best = q_online.gather(1, index).argmax(-1, keepdim=True)
        v_boot = q_boot.gather(-1, best).squeeze(-1)
    else:
        v_boot = q_boot.max(-1).values
    return returns + discounts * v_boot


class Learner:
    """Online and target networks, Adam, and the update step."""

    def __init__(self, config: dict | TrainConfig, replay=None):
        self.config = cfg = config if isinstance(config, TrainConfig) else TrainConfig(**config)
        self.device = pick_device(cfg.device)
        warn_if_bf16_emulated(self.device, cfg.bf16_autocast)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.learner_threads)
        torch.manual_seed(cfg.seed)
        self.net = DHCNet(cfg.net).to(self.device)
        self.target = copy.deepcopy(self.net)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.replay = replay
        self.step = 0
        self.weights_version = 0
        self._pending_sample = None
        self._pending_updates: list = []

    # ------------------------------------------------------------------ weights and state

    def lr_at(self, step: int) -> float:
        drops = sum(1 for m in self.config.lr_milestones if step >= m)
        return self.config.lr * self.config.lr_decay**drops

    def get_weights(self) -> dict[str, np.ndarray]:
        """The online network's weights as numpy arrays (cheap for Ray to pass on)."""
        return {k: v.detach().cpu().numpy() for k, v in self.net.state_dict().items()}

    def load_weights(self, state_dict: dict) -> None:
        """Start online and target networks from `state_dict` (e.g. an imitation model)."""
        self.net.load_state_dict(state_dict)
        self.target.load_state_dict(self.net.state_dict())

    def get_state(self) -> dict:
        """Everything a resume needs, as CPU tensors and plain data."""
        opt = self.optimizer.state_dict()
        opt = {
            "state": {k: {n: _cpu(v) for n, v in s.items()} for k, s in opt["state"].items()},
            "param_groups": opt["param_groups"],
        }
        return {
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "target_state_dict": {k: v.detach().cpu() for k, v in self.target.state_dict().items()},
            "optimizer": opt,
            "learner_step": self.step,
            "torch_rng": torch.get_rng_state(),
        }

    def set_state(self, state: dict) -> None:
        self.net.load_state_dict(state["state_dict"])
        self.target.load_state_dict(state["target_state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])  # moves state to the parameters' device
        self.step = int(state["learner_step"])
        torch.set_rng_state(state["torch_rng"])

    def counters(self) -> dict:
        """Learner step and Adam's step count (the resume test compares them)."""
        steps = [int(s["step"]) for s in self.optimizer.state.values() if "step" in s]
        return {"learner_step": self.step, "optimizer_step": max(steps) if steps else 0}

    def device_name(self) -> str:
        if self.device.type == "cuda":
            return f"cuda ({torch.cuda.get_device_name(self.device)})"
        n = torch.get_num_threads()
        return f"cpu ({n} torch thread{'s' if n != 1 else ''})"

    # ------------------------------------------------------------------ the update

    def unroll(self, net: DHCNet, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The learning agent's Q-values at every unrolled step: `(B, L, 5)`."""
        b, l_len = batch["step_valid"].shape
        n = batch["agent_valid"].shape[1]
        valid = batch["step_valid"][:, :, None] & batch["agent_valid"][:, None, :]
        latent = torch.zeros(b, l_len, n, net.config.latent_dim, device=self.device)
        # Only the encoder in bfloat16: under the spec's rewards one step more costs 0.075, and
        # bfloat16's spacing at |Q| = 4 is 0.03, so the recurrent part and the head keep float32.
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.config.bf16_autocast):
            codes = net.obs_encoder(batch["obs"])
        latent[valid] = codes.float()
        comm = batch["comm"]
        h = batch["hidden"]
        rows = torch.arange(b, device=self.device)
        qs = []
        d = net.config.hidden_dim
        # Agents without a neighbour keep their message, so a batch with no neighbour at all
        # (single-agent tasks, early in the curriculum) skips the communication rounds exactly.
        talks = bool((comm.sum(-1) > 1).any())
        for t in range(l_len):
            e = net.recurrent(latent[:, t].reshape(b * n, -1), h.reshape(b * n, d)).view(b, n, d)
            h = net.communicate(e, comm[:, t]) if talks else e
            qs.append(net.q_values(h[rows, batch["learner"]]))
        return torch.stack(qs, 1)

    def to_tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        dev = self.device
        # torch.tensor copies: arrays that come through Ray are read-only.
        t = {k: torch.tensor(v, device=dev) for k, v in batch.items() if k != "obs_bits"}
        valid = batch["step_valid"][:, :, None] & batch["agent_valid"][:, None, :]
        obs = unpack_obs(batch["obs_bits"][valid], self._obs_shape())
        t["obs"] = torch.from_numpy(obs).to(dev).float()
        t["comm"] = comm_masks(t["neighbours"], t["agent_valid"])
        return t

    def _obs_shape(self) -> tuple[int, int, int]:
        w = self.net.config.window
        return (self.net.config.obs_channels, w, w)

    def update(self, batch: dict[str, np.ndarray]) -> dict:
        """One gradient step on a sampled batch; returns metrics and the |TD| for priorities."""
        cfg = self.config
        t = self.to_tensors(batch)
        s_len = t["actions"].shape[1]
        self.net.train()
        q_online = self.unroll(self.net, t)
        q_taken = q_online[:, :s_len].gather(-1, t["actions"][..., None]).squeeze(-1)
        with torch.no_grad():
            q_target = self.unroll(self.target, t)
            y = td_targets(q_online.detach(), q_target, t["boot"], t["returns"], t["discounts"], cfg.double_dqn)
        mask = t["loss_mask"].float()
        huber = F.huber_loss(q_taken, y, reduction="none", delta=cfg.huber_delta)
        loss = (huber * t["weights"][:, None] * mask).sum() / mask.sum().clamp(min=1)
        lr = self.lr_at(self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip) if cfg.grad_clip > 0 else None
        self.optimizer.step()
        self.step += 1
        if self.step % cfg.target_update_interval == 0:
            self.target.load_state_dict(self.net.state_dict())
        abs_td = (y - q_taken).detach().abs()
        valid_q = q_online.detach()[:, :s_len].max(-1).values[t["loss_mask"]]
        return {
            "loss": float(loss.detach()),
            "mean_q": float(valid_q.mean()),
            "mean_abs_td": float(abs_td[t["loss_mask"]].mean()),
            "grad_norm": float(grad_norm) if grad_norm is not None else float("nan"),
            "lr": lr,
            "abs_td": abs_td.cpu().numpy(),
        }

    # ------------------------------------------------------------------ with a replay

    def train(self, num_steps: int) -> dict:
        """`num_steps` updates with batches from the replay (a Ray handle or a local replay);
        returns averaged metrics. With Ray the next batch is requested before the current
        update runs, so sampling overlaps the update."""
        remote = hasattr(self.replay.sample, "remote")
        start = time.perf_counter()
        sums: dict[str, float] = {}
        wait = 0.0
        for _ in range(num_steps):
            if remote:
                import ray

                if self._pending_sample is None:
                    self._pending_sample = self.replay.sample.remote(self.config.batch_size)
                t0 = time.perf_counter()
                batch = ray.get(self._pending_sample)
                wait += time.perf_counter() - t0
                self._pending_sample = self.replay.sample.remote(self.config.batch_size)
            else:
                batch = self.replay.sample(self.config.batch_size)
            out = self.update(batch)
            args = (batch["slots"], batch["generations"], out.pop("abs_td"), batch["loss_mask"])
            if remote:
                self._pending_updates.append(self.replay.update_priorities.remote(*args))
            else:
                self.replay.update_priorities(*args)
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + v
        if remote and self._pending_updates:
            import ray

            ray.get(self._pending_updates)  # surfaces replay errors; keeps the queue short
            self._pending_updates = []
        seconds = time.perf_counter() - start
        self.weights_version += 1
        metrics = {k: v / max(num_steps, 1) for k, v in sums.items()}
        metrics.update(
            learner_step=self.step, steps=num_steps, seconds=seconds, sample_wait_s=wait, version=self.weights_version
        )
        return metrics


def _cpu(v):
    return v.detach().cpu() if isinstance(v, torch.Tensor) else v
