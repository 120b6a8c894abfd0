"""What a run folder keeps of a run: the resumable `latest.pt`, and weights-only checkpoints
(`best.pt`, `snapshots/u<update>.pt`) in the project format, with metadata that says how they
were made."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from dhc_ros.policy.checkpoint import load_checkpoint, read_checkpoint_file, save_checkpoint
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.evaluation import eval_score

TRAINER = "dhc_ros.training.imitation"
METHOD = "imitation (behaviour cloning + DAgger) of a prioritized space-time A* planner"


@dataclasses.dataclass
class Progress:
    """The counters of a run, its best evaluation and its data RNG: what a resume continues."""

    counters: dict = dataclasses.field(
        default_factory=lambda: {"update": 0, "samples": 0, "episodes": 0, "wall_s": 0.0, "best_score": -1.0}
    )
    best_figures: dict[int, tuple[float, float]] = dataclasses.field(default_factory=dict)
    np_rng: np.random.Generator = dataclasses.field(default_factory=np.random.default_rng)


def metadata(config: ImitationConfig, progress: Progress) -> dict:
    c = progress.counters
    return {
        "method": METHOD,
        "trainer": TRAINER,
        "updates": c["update"],
        "samples": c["samples"],
        "episodes": c["episodes"],
        "wall_hours": round(c["wall_s"] / 3600, 3),
        "run_dir": config.run_dir,
        "eval": {str(k): list(v) for k, v in progress.best_figures.items()},
        "eval_on": c.get("eval_key", ""),
    }


def save_resumable(path: str, net: DHCNet, opt: torch.optim.Optimizer, config: ImitationConfig, progress: Progress):
    """Weights, Adam, counters and both RNG states: `--resume` goes on exactly from here."""
    save_checkpoint(
        path,
        net,
        metadata(config, progress),
        optimizer=opt.state_dict(),
        counters=dict(progress.counters),
        best_figures={str(k): list(v) for k, v in progress.best_figures.items()},
        np_rng=progress.np_rng.bit_generator.state,
        torch_rng=torch.get_rng_state(),
    )


def restore_resumable(path: str, net: DHCNet, opt: torch.optim.Optimizer, progress: Progress) -> None:
    """The state `save_resumable` wrote into `net`, `opt`, `progress` and torch's RNG."""
    raw = read_checkpoint_file(path)
    ckpt = load_checkpoint(path, expect=net.config)
    net.load_state_dict(ckpt.net.state_dict())
    net.train()
    opt.load_state_dict(raw["optimizer"])
    progress.counters.update(raw["counters"])
    progress.best_figures = {int(k): tuple(v) for k, v in raw.get("best_figures", {}).items()}
    progress.np_rng.bit_generator.state = raw["np_rng"]
    torch.set_rng_state(raw["torch_rng"])


def init_from_weights(path: str, net: DHCNet, seed: int, progress: Progress) -> None:
    """Weights of a shipped checkpoint (which carries no optimizer state); counters from its
    metadata, so the schedules go on from its update; a data RNG of its own for that update."""
    ckpt = load_checkpoint(path, expect=net.config)
    net.load_state_dict(ckpt.net.state_dict())
    net.train()
    meta = ckpt.metadata
    progress.counters.update(
        update=int(meta.get("updates", 0)),
        samples=int(meta.get("samples", 0)),
        episodes=int(meta.get("episodes", 0)),
        wall_s=float(meta.get("wall_hours", 0.0)) * 3600,
    )
    progress.best_figures = {int(k): tuple(v) for k, v in (meta.get("eval") or {}).items()}
    progress.counters["best_score"] = eval_score(progress.best_figures) if progress.best_figures else -1.0
    progress.np_rng = np.random.default_rng([seed, progress.counters["update"]])
