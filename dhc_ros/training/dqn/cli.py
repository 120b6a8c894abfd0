"""`dhc-train`: Ape-X DQN training of DHC on Ray, with the curriculum.

    dhc-train --config config/train_cpu_small.yaml [--batch-size 64 ...]
    dhc-train --resume runs/dhc_0_20260101-120000 [--total-learner-steps 200000]
    dhc-train --config FILE --address auto         # join a running Ray cluster

The coordinator (this process) owns the curriculum, the counters, metrics and
checkpoints. Ray actors do the work: `num_actors` rollout actors, one replay, one learner
(given a GPU when the cluster has one). Actors are handed the current weights and the
open tasks with each call and push their episodes straight into the replay; the learner
runs `learner_chunk` updates per call, and the weights of each finished call go to the
actors' next calls.

Run folder `RUN_ROOT/<name>_<seed>_<time>/`: `config.json`, `metrics.csv`,
`checkpoints/step_XXXXXXXX.pt` (project format; optimizer, target network, counters,
curriculum and RNG state inside, for `--resume`), and `model.pt` (the latest weights only,
for `dhc-eval` and shipping). Replay data is never written.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import math
import os
import platform
import sys
import time

from dhc_ros.policy.checkpoint import load_checkpoint, read_checkpoint_file, save_checkpoint
from dhc_ros.policy.contract import CheckpointError
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.config_files import ConfigError, read_config_file
from dhc_ros.training.dqn.config import (
    TrainConfig,
    add_config_flags,
    config_from_dict,
    load_config,
    overrides_from_args,
    save_config,
)
from dhc_ros.training.dqn.curriculum import Curriculum, CurriculumSettings, task_name
from dhc_ros.training.ray_setup import start_ray

METHOD = "Ape-X n-step double DQN with prioritized sequence replay and the DHC curriculum (dhc-train)"
CHECKPOINT_GLOB = "step_*.pt"


# ---------------------------------------------------------------------- Ray


def init_ray(config: TrainConfig) -> bool:
    """Start a local Ray sized for the actors, or join `config.address`; returns True when this
    call started Ray (and should shut it down)."""
    cpus = config.ray_num_cpus or (math.ceil(config.num_actors * config.actor_cpus) + 1)
    return start_ray(config.address, cpus)


def required_cpus(config: TrainConfig) -> float:
    return config.num_actors * config.actor_cpus + 1


# ---------------------------------------------------------------------- metrics file


class MetricsFile:
    """`metrics.csv`: one row per log interval. New curriculum tasks add columns; the file is
    then rewritten with the wider header (it is small)."""

    def __init__(self, path: str, keep_until_step: int | None = None):
        self.path = path
        self.rows: list[dict] = []
        self.columns: list[str] = []
        if keep_until_step is not None and os.path.isfile(path):
            with open(path, newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                self.columns = list(reader.fieldnames or [])
                self.rows = [r for r in reader if int(float(r["learner_step"])) <= keep_until_step]
        self._rewrite()

    def append(self, row: dict) -> None:
        self.rows.append(row)
        new = [k for k in row if k not in self.columns]
        if new:
            self.columns += new
            self._rewrite()
            return
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, self.columns).writerow(row)

    def _rewrite(self) -> None:
        tmp = self.path + ".tmp"
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, self.columns)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)


# ---------------------------------------------------------------------- the coordinator


def latest_checkpoint(run_dir: str) -> str | None:
    paths = sorted(glob.glob(os.path.join(run_dir, "checkpoints", CHECKPOINT_GLOB)))
    return paths[-1] if paths else None


class Trainer:
    """One training run: Ray actors, curriculum, counters, metrics and checkpoints."""

    def __init__(self, config: TrainConfig, run_dir: str | None = None, resume: bool = False):
        self.config = config
        self.resume_from = latest_checkpoint(run_dir) if resume and run_dir else None
        if resume and self.resume_from is None:
            raise CheckpointError(f"{run_dir}: no checkpoint under checkpoints/ to resume from")
        payload = read_checkpoint_file(self.resume_from) if self.resume_from else None
        if payload is not None:
            load_checkpoint(self.resume_from, expect=config.net)  # full validation before any actor starts
        self.init_weights = None
        if config.init_from and payload is None:
            ckpt = load_checkpoint(config.init_from)
            if ckpt.config != config.net:
                print(
                    f"dhc-train: --init-from {config.init_from}: using its architecture {ckpt.config}", file=sys.stderr
                )
                self.config = config = config.replace(net=ckpt.config)
            self.init_weights = ckpt.net.state_dict()
        if run_dir is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            run_dir = os.path.join(config.run_root, f"{config.name}_{config.seed}_{stamp}")
        self.run_dir = run_dir
        os.makedirs(os.path.join(run_dir, "checkpoints"), exist_ok=True)
        save_config(config, os.path.join(run_dir, "config.json"))

        settings = CurriculumSettings.from_config(config)
        self.counters = {"env_steps": 0, "episodes": 0, "learner_step": 0, "wall_seconds": 0.0, "sessions": 0}
        self.curriculum = Curriculum(settings)
        if payload is not None:
            self.counters.update(payload["counters"])
            self.curriculum = Curriculum.from_state(payload["curriculum"], settings)
        self.counters["sessions"] += 1
        self.metrics = MetricsFile(
            os.path.join(run_dir, "metrics.csv"), self.counters["learner_step"] if payload is not None else None
        )

        self.started_ray = init_ray(config)
        import ray

        from dhc_ros.training.dqn.actor import RolloutActor
        from dhc_ros.training.dqn.learner import Learner
        from dhc_ros.training.dqn.replay import SequenceReplay

        have = ray.cluster_resources().get("CPU", 0)
        if have < required_cpus(config):
            raise ConfigError(
                f"Ray has {have} CPUs, the run needs {required_cpus(config)} "
                f"(num_actors x actor_cpus + 1 for the learner); lower actor_cpus or raise ray_num_cpus"
            )
        cfg = config.to_dict()
        self.replay = ray.remote(num_cpus=0)(SequenceReplay).remote(
            config.replay_capacity,
            config.seq_len,
            config.n_step,
            config.gamma,
            config.alpha,
            config.beta,
            config.priority_eta,
            config.priority_eps,
            config.seed + 7919 * self.counters["sessions"],
        )
        gpus = 1 if config.device != "cpu" and ray.cluster_resources().get("GPU", 0) >= 1 else 0
        learner_cfg = dict(cfg, device="cuda" if gpus else ("cpu" if config.device == "auto" else config.device))
        self.learner = ray.remote(num_cpus=1, num_gpus=gpus)(Learner).remote(learner_cfg, self.replay)
        self.actors = [
            ray.remote(num_cpus=config.actor_cpus)(RolloutActor).remote(cfg, i, self.replay, self.counters["sessions"])
            for i in range(config.num_actors)
        ]
        if payload is not None:
            ray.get(
                self.learner.set_state.remote(
                    {
                        "state_dict": payload["state_dict"],
                        "target_state_dict": payload["target_state_dict"],
                        "optimizer": payload["optimizer"],
                        "learner_step": payload["counters"]["learner_step"],
                        "torch_rng": payload["rng"]["learner_torch"],
                    }
                )
            )
        elif self.init_weights is not None:
            ray.get(self.learner.load_weights.remote(self.init_weights))
        self.device = ray.get(self.learner.device_name.remote())

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> str:
        """Write `checkpoints/step_XXXXXXXX.pt` and `model.pt`; drop the oldest periodic ones."""
        import ray

        state = ray.get(self.learner.get_state.remote())
        net = DHCNet(self.config.net)
        net.load_state_dict(state["state_dict"])
        metadata = self.metadata()
        path = os.path.join(self.run_dir, "checkpoints", f"step_{self.counters['learner_step']:08d}.pt")
        save_checkpoint(
            path,
            net,
            metadata,
            target_state_dict=state["target_state_dict"],
            optimizer=state["optimizer"],
            counters=dict(self.counters),
            curriculum=self.curriculum.state_dict(),
            rng={"learner_torch": state["torch_rng"]},
            train_config=self.config.to_dict(),
        )
        save_checkpoint(os.path.join(self.run_dir, "model.pt"), net, metadata)
        old = sorted(glob.glob(os.path.join(self.run_dir, "checkpoints", CHECKPOINT_GLOB)))
        for stale in old[: -self.config.keep_checkpoints]:
            os.remove(stale)
        return path

    def metadata(self) -> dict:
        c = self.counters
        return {
            "method": METHOD,
            "learner_steps": c["learner_step"],
            "env_steps": c["env_steps"],
            "episodes": c["episodes"],
            "wall_hours": round(c["wall_seconds"] / 3600, 4),
            "hardware": f"learner {self.device}; {os.cpu_count()} CPUs, {platform.platform()}",
            "curriculum": {task_name(t): r for t, r in self.curriculum.success_rates().items() if not math.isnan(r)},
            "init_from": self.config.init_from or None,
            "run_dir": self.run_dir,
        }

    # ------------------------------------------------------------------ main loop

    def run(self) -> dict:  # noqa: PLR0915 - the coordinator's loop, read top to bottom like CleanRL's
        """Train until `total_learner_steps` (or `max_wall_hours`); returns the counters."""
        import ray

        cfg, c = self.config, self.counters
        session_start = time.perf_counter()
        wall_base = c["wall_seconds"]
        session_env = 0
        learning_env_base = None  # env steps of this session when learning started
        learn_base = c["learner_step"]
        version, weights_ref = 0, self.learner.get_weights.remote()
        pending: dict = {}
        idle = list(self.actors)
        train_ref = None
        last_ckpt = c["learner_step"]
        train_sums: dict[str, float] = {}
        train_count = 0
        last_row_t, last_row_env, last_row_learn = time.perf_counter(), c["env_steps"], c["learner_step"]
        bar = self._progress()
        stop_reason = "total_learner_steps"
        try:
            while c["learner_step"] < cfg.total_learner_steps:
                if cfg.max_wall_hours and (wall_base + time.perf_counter() - session_start) > cfg.max_wall_hours * 3600:
                    stop_reason = "max_wall_hours"
                    break
                # Actors: run unless they are too far ahead of the learner.
                allowed = math.inf
                if cfg.max_env_steps_per_update > 0 and learning_env_base is not None:
                    session_updates = c["learner_step"] - learn_base
                    allowed = learning_env_base + cfg.max_env_steps_per_update * max(session_updates, 1)
                while idle and session_env < allowed:
                    actor = idle.pop()
                    ref = actor.collect.remote([weights_ref], version, self.curriculum.tasks, 1)
                    pending[ref] = actor
                # Learner: one chunk at a time once the replay holds enough.
                if train_ref is None and session_env >= cfg.learning_starts:
                    if learning_env_base is None:
                        learning_env_base, learn_base = session_env, c["learner_step"]
                    steps = min(cfg.learner_chunk, cfg.total_learner_steps - c["learner_step"])
                    train_ref = self.learner.train.remote(steps)
                waiting = list(pending) + ([train_ref] if train_ref is not None else [])
                if not waiting:  # every actor paused by the throttle and no update due: cannot last
                    time.sleep(0.05)
                    continue
                ready, _ = ray.wait(waiting, num_returns=1, timeout=1.0)
                for ref in ready:
                    if ref is train_ref:
                        m = ray.get(ref)
                        train_ref = None
                        c["learner_step"] = m["learner_step"]
                        version, weights_ref = m["version"], self.learner.get_weights.remote()
                        for k in ("loss", "mean_q", "mean_abs_td", "grad_norm", "lr"):
                            train_sums[k] = train_sums.get(k, 0.0) + m[k] * m["steps"]
                        train_count += m["steps"]
                        if bar is not None:
                            bar.update(m["steps"])
                        if c["learner_step"] // cfg.checkpoint_interval > last_ckpt // cfg.checkpoint_interval:
                            c["wall_seconds"] = wall_base + time.perf_counter() - session_start
                            self.checkpoint()
                            last_ckpt = c["learner_step"]
                    else:
                        actor = pending.pop(ref)
                        for s in ray.get(ref):
                            c["env_steps"] += s["steps"]
                            c["episodes"] += 1
                            session_env += s["steps"]
                            self.curriculum.record(s["task"], s["success"])
                        idle.append(actor)
                now = time.perf_counter()
                if now - last_row_t >= cfg.log_interval_s and (train_count or learning_env_base is None):
                    c["wall_seconds"] = wall_base + now - session_start
                    row = self._row(train_sums, train_count, now - last_row_t, last_row_env, last_row_learn)
                    self.metrics.append(row)
                    train_sums, train_count = {}, 0
                    last_row_t, last_row_env, last_row_learn = now, c["env_steps"], c["learner_step"]
                    self._show(bar, row, session_env)
        except KeyboardInterrupt:
            stop_reason = "interrupted"
        finally:
            if train_ref is not None:
                # A dead learner (e.g. Ctrl-C reached it) leaves the last checkpoint standing.
                with contextlib.suppress(ray.exceptions.RayError):
                    c["learner_step"] = ray.get(train_ref)["learner_step"]
            for ref in list(pending):
                try:
                    for s in ray.get(ref):
                        c["env_steps"] += s["steps"]
                        c["episodes"] += 1
                        self.curriculum.record(s["task"], s["success"])
                except ray.exceptions.RayError:
                    pass
            c["wall_seconds"] = wall_base + time.perf_counter() - session_start
            if train_count:
                self.metrics.append(
                    self._row(train_sums, train_count, time.perf_counter() - last_row_t, last_row_env, last_row_learn)
                )
            if bar is not None:
                bar.close()
            if c["learner_step"] != last_ckpt or not latest_checkpoint(self.run_dir):
                try:
                    self.checkpoint()
                except ray.exceptions.RayError as exc:
                    print(
                        f"dhc-train: final checkpoint failed ({type(exc).__name__}); the last one stands",
                        file=sys.stderr,
                    )
        return dict(c, stop_reason=stop_reason)

    def _row(self, sums: dict, count: int, dt: float, env0: int, learn0: int) -> dict:
        c, cfg = self.counters, self.config
        eps = cfg.epsilons()
        row = {
            "learner_step": c["learner_step"],
            "wall_time_s": round(c["wall_seconds"], 2),
            "env_steps": c["env_steps"],
            "episodes": c["episodes"],
        }
        for k in ("loss", "mean_q", "mean_abs_td", "grad_norm", "lr"):
            row[k] = f"{sums[k] / count:.6g}" if count else ""
        row["actor_steps_per_s"] = f"{(c['env_steps'] - env0) / max(dt, 1e-9):.1f}"
        row["learner_steps_per_s"] = f"{(c['learner_step'] - learn0) / max(dt, 1e-9):.3f}"
        row["eps_min"] = f"{min(eps):.4g}"
        row["eps_max"] = f"{max(eps):.4g}"
        row["stage"] = self.curriculum.stage
        row["hardest_task"] = task_name(self.curriculum.hardest())
        for task, rate in self.curriculum.success_rates().items():
            row[f"success_{task_name(task)}"] = "" if math.isnan(rate) else f"{rate:.3f}"
        return row

    def _progress(self):
        if not self.config.progress:
            return None
        from tqdm import tqdm

        return tqdm(
            total=self.config.total_learner_steps,
            initial=self.counters["learner_step"],
            unit="upd",
            dynamic_ncols=True,
            file=sys.stderr,
        )

    def _show(self, bar, row: dict, session_env: int) -> None:
        if bar is None:
            return
        if not row["loss"] and session_env < self.config.learning_starts:
            bar.set_description(f"filling replay {session_env}/{self.config.learning_starts}")
        else:
            bar.set_description(f"stage {row['stage']} ({row['hardest_task']})")
        rates = [(t, r) for t, r in self.curriculum.success_rates().items() if not math.isnan(r)]
        shown = " ".join(f"{task_name(t)}:{r:.2f}" for t, r in rates[-3:])
        bar.set_postfix_str(
            f"success {shown} | env {row['actor_steps_per_s']}/s | learn {row['learner_steps_per_s']}/s", refresh=True
        )

    def close(self) -> None:
        """Stop this run's Ray actors (and Ray itself if this run started it)."""
        import ray

        for handle in [*self.actors, self.learner, self.replay]:
            ray.kill(handle)
        if self.started_ray:
            ray.shutdown()


# ---------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dhc-train",
        description="Train a DHC network with distributed Ape-X DQN on Ray (local or --address cluster).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", help="JSON or YAML file of training settings (flags override it)")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its latest checkpoint (its config.json, then flags)",
    )
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    add_config_flags(p)
    return p


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    overrides = overrides_from_args(args)
    if args.resume:
        if args.config:
            raise ConfigError("--resume uses the run's own config.json; give changes as flags, not --config")
        saved = read_config_file(os.path.join(args.resume, "config.json"))
        base = config_from_dict(saved, os.path.join(args.resume, "config.json"))
        if "net" in overrides:
            raise ConfigError("--resume: the network architecture of a run cannot change (drop the --net.* flags)")
        return config_from_dict(overrides, "command line", base)
    base = load_config(args.config) if args.config else TrainConfig()
    return config_from_dict(overrides, "command line", base)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = resolve_config(args)
    except ConfigError as exc:
        print(f"dhc-train: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        import json

        print(json.dumps(config.to_dict(), indent=2))
        return 0
    try:
        trainer = Trainer(config, run_dir=args.resume, resume=bool(args.resume))
    except (ConfigError, CheckpointError) as exc:
        print(f"dhc-train: {exc}", file=sys.stderr)
        return 2
    how = f"resumed at learner step {trainer.counters['learner_step']}" if args.resume else "new run"
    print(f"dhc-train: {how}, run folder {trainer.run_dir}, learner on {trainer.device}", file=sys.stderr)
    try:
        result = trainer.run()
    finally:
        trainer.close()
    print(
        f"dhc-train: stopped ({result['stop_reason']}) at learner step {result['learner_step']}, "
        f"{result['env_steps']} env steps, {result['episodes']} episodes; checkpoint in {trainer.run_dir}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
