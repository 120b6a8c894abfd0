"""`TrainConfig`: every setting of `dhc-train`, with help text and range checks.

Defaults are the paper's recipe (see DHC_SPEC.md, Training); `config/train_*.yaml`
hold settings sized for smaller machines. A config comes from the dataclass defaults,
then a JSON/YAML file, then command-line flags generated from the fields (`--batch-size`,
`--net.cnn-channels`), and is saved as `config.json` in the run folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import typing
from typing import Any

from dhc_msgs_py.params import argparse_help
from dhc_ros.policy.network import NetConfig
from dhc_ros.training.config_files import ConfigError, check_scalar, read_config_file
from sim_world.world import STEP_LIMIT


def _f(default, help: str, lo=None, hi=None, choices=None, **kw):
    """A dataclass field with its help text and allowed range."""
    meta = {"help": help, "min": lo, "max": hi, "choices": choices}
    if isinstance(default, (list, tuple, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta, **kw)
    return dataclasses.field(default=default, metadata=meta, **kw)


@dataclasses.dataclass
class TrainConfig:
    """Settings of one training run."""

    # --- run
    name: str = _f("dhc", "run name; the run folder is RUN_ROOT/<name>_<seed>_<time>")
    seed: int = _f(0, "seed of the map generator, actors, learner and torch", lo=0)
    run_root: str = _f("runs", "folder that receives the run folders")
    address: str = _f("", "Ray cluster address to join (e.g. 'auto' or 'host:6379'); empty starts a local Ray")
    ray_num_cpus: int = _f(0, "logical CPUs of the local Ray; 0 = one per actor plus one for the learner", lo=0)
    init_from: str = _f("", "project checkpoint to start the weights from (e.g. an imitation model); its net wins")
    progress: bool = _f(True, "show a progress line (curriculum stage, success, steps/s) on stderr")

    # --- network
    net: NetConfig = dataclasses.field(
        default_factory=NetConfig, metadata={"help": "network architecture (dhc_ros.policy.network.NetConfig)"}
    )

    # --- learner
    total_learner_steps: int = _f(500_000, "stop after this many learner updates (paper 500k, reference 600k)", lo=1)
    max_wall_hours: float = _f(0.0, "also stop after this many hours of wall time; 0 = no limit", lo=0.0)
    batch_size: int = _f(192, "sequences per learner update", lo=1, hi=8192)
    seq_len: int = _f(16, "steps per stored sequence, unrolled from its stored GRU state (paper 20, ref 16)", 1, 512)
    n_step: int = _f(2, "steps of the n-step return", lo=1, hi=64)
    gamma: float = _f(0.99, "discount", lo=0.0, hi=1.0)
    lr: float = _f(1e-4, "Adam learning rate", lo=1e-8, hi=1.0)
    lr_milestones: tuple = _f((100_000, 300_000), "learner steps at which the learning rate is multiplied by lr_decay")
    lr_decay: float = _f(0.5, "learning-rate factor at each milestone", lo=0.0, hi=1.0)
    target_update_interval: int = _f(2000, "learner steps between target-network copies", lo=1)
    grad_clip: float = _f(40.0, "gradient-norm clip; 0 = none", lo=0.0)
    huber_delta: float = _f(1.0, "Huber (smooth L1) threshold of the TD loss", lo=1e-6)
    double_dqn: bool = _f(True, "double DQN target (online argmax, target value); false = plain max over target")
    device: str = _f("auto", "learner device: auto (cuda when available), cpu or cuda", choices=("auto", "cpu", "cuda"))
    learner_threads: int = _f(1, "torch threads of the learner on CPU", lo=1, hi=256)
    bf16_autocast: bool = _f(
        False,
        "run the learner's convolutional encoder (nearly all of an update's time) under bfloat16 autocast; "
        "the GRU, messages, Q-values, TD targets and Adam stay float32. Worth it on CPUs with bfloat16 units "
        "(AMX, AVX512-BF16; the learner warns on a CPU without them) and on GPUs; actors are unchanged",
    )
    learner_chunk: int = _f(50, "learner updates per call; actors get new weights after each call", lo=1)

    # --- replay
    replay_capacity: int = _f(100_000, "replay size in learning-agent transitions (stored in seq_len windows)", lo=1)
    alpha: float = _f(0.6, "priority exponent", lo=0.0, hi=1.0)
    beta: float = _f(0.4, "importance-weight exponent", lo=0.0, hi=1.0)
    priority_eta: float = _f(0.9, "window priority = eta * max|TD| + (1 - eta) * mean|TD|", lo=0.0, hi=1.0)
    priority_eps: float = _f(1e-6, "added to |TD| so no window gets priority 0", lo=0.0)
    learning_starts: int = _f(50_000, "transitions in the replay before the first update (also after a resume)", 1)
    max_env_steps_per_update: float = _f(
        0.0, "pause actors when env steps per learner update exceed this (after learning starts); 0 = never", lo=0.0
    )

    # --- actors
    num_actors: int = _f(16, "Ray actors running episodes (paper 16, reference 20)", lo=1, hi=4096)
    eps_base: float = _f(0.4, "actor i explores with eps_base ** (1 + eps_alpha * i / (N - 1))", lo=0.0, hi=1.0)
    eps_alpha: float = _f(7.0, "exponent spread of the actor epsilons", lo=0.0)
    learning_agent: str = _f(
        "random", "which agent explores and is learned from: random per episode, or first", choices=("random", "first")
    )
    max_episode_steps: int = _f(STEP_LIMIT, "episode step limit during training", lo=1)
    actor_threads: int = _f(1, "torch threads per actor", lo=1, hi=64)
    actor_cpus: float = _f(1.0, "Ray CPUs reserved per actor", lo=0.0)

    # --- curriculum
    start_agents: int = _f(1, "agents of the first curriculum task", lo=1)
    start_size: int = _f(10, "map size of the first curriculum task", lo=2)
    agents_step: int = _f(1, "agents added by the growth rule", lo=1)
    size_step: int = _f(5, "map size added by the growth rule", lo=1)
    max_agents: int = _f(12, "no task gets more agents than this (paper 12)", lo=1)
    max_size: int = _f(40, "no task gets a larger map than this (paper 40)", lo=2)
    success_threshold: float = _f(0.9, "a task opens its successors when its success rate exceeds this", 0.0, 1.0)
    success_window: int = _f(100, "episodes of a task in its moving success window (full before growth)", lo=1)
    density_low: float = _f(0.0, "obstacle density: triangular distribution, lower end", lo=0.0, hi=0.95)
    density_mode: float = _f(0.33, "obstacle density: triangular distribution, mode", lo=0.0, hi=0.95)
    density_high: float = _f(0.5, "obstacle density: triangular distribution, upper end", lo=0.0, hi=0.95)

    # --- output
    checkpoint_interval: int = _f(10_000, "learner steps between checkpoints (one is also written at the end)", 1)
    keep_checkpoints: int = _f(3, "periodic checkpoints kept in the run folder (older ones are deleted)", lo=1)
    log_interval_s: float = _f(30.0, "seconds between rows of metrics.csv", lo=0.0)

    def __post_init__(self):
        if isinstance(self.net, dict):
            self.net = _net_from_dict(self.net, "net")
        if isinstance(self.lr_milestones, list):
            self.lr_milestones = tuple(self.lr_milestones)

    # ------------------------------------------------------------------ checks

    def validate(self, source: str = "config") -> TrainConfig:
        """Raise `ConfigError` naming `source` and the field for the first bad value; return self."""
        hints = typing.get_type_hints(TrainConfig)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "net":
                _check_net(value, source)
                continue
            check_scalar(f.name, hints[f.name], value, source)
            lo, hi, choices = f.metadata["min"], f.metadata["max"], f.metadata["choices"]
            if lo is not None and value < lo:
                raise ConfigError(f"{source}: '{f.name}' = {value!r} is below its minimum {lo} ({f.metadata['help']})")
            if hi is not None and value > hi:
                raise ConfigError(f"{source}: '{f.name}' = {value!r} is above its maximum {hi} ({f.metadata['help']})")
            if choices is not None and value not in choices:
                raise ConfigError(f"{source}: '{f.name}' = {value!r} is not one of {list(choices)}")
        ms = self.lr_milestones
        if not isinstance(ms, tuple) or not all(isinstance(m, int) and not isinstance(m, bool) and m > 0 for m in ms):
            raise ConfigError(f"{source}: 'lr_milestones' must be a list of positive integers, got {ms!r}")
        if list(ms) != sorted(ms):
            raise ConfigError(f"{source}: 'lr_milestones' must be increasing, got {list(ms)}")
        if not self.density_low <= self.density_mode <= self.density_high:
            raise ConfigError(
                f"{source}: densities must satisfy density_low <= density_mode <= density_high, got "
                f"{self.density_low}, {self.density_mode}, {self.density_high}"
            )
        if self.start_agents > self.max_agents or self.start_size > self.max_size:
            raise ConfigError(
                f"{source}: the first task ({self.start_agents} agents, {self.start_size}x{self.start_size}) "
                f"exceeds the caps (max_agents {self.max_agents}, max_size {self.max_size})"
            )
        if self.learning_starts > self.replay_capacity:
            raise ConfigError(
                f"{source}: learning_starts ({self.learning_starts}) exceeds replay_capacity ({self.replay_capacity})"
            )
        if self.start_agents * 2 > self.start_size**2:
            raise ConfigError(
                f"{source}: {self.start_agents} agents do not fit a {self.start_size}x{self.start_size} map"
            )
        return self

    # ------------------------------------------------------------------ derived

    def actor_epsilon(self, index: int) -> float:
        """Ape-X exploration rate of actor `index` of `num_actors`."""
        if self.num_actors == 1:
            return self.eps_base
        return self.eps_base ** (1 + self.eps_alpha * index / (self.num_actors - 1))

    def epsilons(self) -> list[float]:
        return [self.actor_epsilon(i) for i in range(self.num_actors)]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["lr_milestones"] = list(self.lr_milestones)
        return d

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------- the nested net config

_NET_POSITIVE = ("obs_channels", "fov_radius", "cnn_channels", "latent_channels", "hidden_dim", "num_heads", "head_dim")


def _check_net(net: NetConfig, source: str) -> None:
    if not isinstance(net, NetConfig):
        raise ConfigError(f"{source}: 'net' must be a mapping of NetConfig fields, got {type(net).__name__}")
    for name, value in net.to_dict().items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: 'net.{name}' must be an integer, got {value!r}")
        if name in _NET_POSITIVE and value < 1:
            raise ConfigError(f"{source}: 'net.{name}' must be >= 1, got {value}")
        if name in ("res_blocks", "comm_rounds", "max_neighbours") and value < 0:
            raise ConfigError(f"{source}: 'net.{name}' must be >= 0, got {value}")
    if net.obs_channels != 6:
        raise ConfigError(f"{source}: 'net.obs_channels' must be 6 (the DHC observation), got {net.obs_channels}")
    if net.offmap_obstacle not in (0, 1):
        raise ConfigError(f"{source}: 'net.offmap_obstacle' must be 0 or 1, got {net.offmap_obstacle}")


def _net_from_dict(values: Any, source: str) -> NetConfig:
    if not isinstance(values, dict):
        raise ConfigError(f"{source}: 'net' must be a mapping of NetConfig fields, got {values!r}")
    try:
        return NetConfig.from_dict(values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: 'net': {exc}") from None


# ---------------------------------------------------------------------- files

_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_NET_FIELDS = {f.name: f for f in dataclasses.fields(NetConfig)}


def config_from_dict(values: dict[str, Any], source: str = "config", base: TrainConfig | None = None) -> TrainConfig:
    """`base` (default: the defaults) with the fields in `values` replaced; validated."""
    base = base or TrainConfig()
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {unknown}; see `dhc-train --help`")
    changes = dict(values)
    if "net" in changes:
        net_values = changes["net"]
        if not isinstance(net_values, dict):
            raise ConfigError(f"{source}: 'net' must be a mapping of NetConfig fields, got {net_values!r}")
        bad = sorted(set(net_values) - set(_NET_FIELDS))
        if bad:
            raise ConfigError(f"{source}: unknown net field(s) {bad}; known: {sorted(_NET_FIELDS)}")
        changes["net"] = dataclasses.replace(base.net, **net_values)
    if "lr_milestones" in changes and isinstance(changes["lr_milestones"], list):
        changes["lr_milestones"] = tuple(changes["lr_milestones"])
    return dataclasses.replace(base, **changes).validate(source)


def load_config(path: str | os.PathLike, base: TrainConfig | None = None) -> TrainConfig:
    """Config from a JSON/YAML file over `base` (default: the defaults)."""
    return config_from_dict(read_config_file(path), os.fspath(path), base)


def save_config(config: TrainConfig, path: str | os.PathLike) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(config.to_dict(), f, indent=2, sort_keys=False)
        f.write("\n")


# ---------------------------------------------------------------------- flags


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _str2bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per field (`--batch-size`, `--net.cnn-channels`); unset flags stay absent."""
    hints = typing.get_type_hints(TrainConfig)
    group = parser.add_argument_group("training settings (override the config file)")
    for name, f in _FIELDS.items():
        if name == "net":
            continue
        kind = hints[name]
        meta = f.metadata
        rng = ""
        if meta["min"] is not None or meta["max"] is not None:
            rng = f" [{'' if meta['min'] is None else meta['min']}..{'' if meta['max'] is None else meta['max']}]"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        helptext = argparse_help(f"{meta['help']}{rng} (default {default!r})")
        kwargs: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS, "help": helptext}
        if kind is bool:
            kwargs.update(type=_str2bool, metavar="BOOL")
        elif name == "lr_milestones":
            kwargs.update(type=int, nargs="*", metavar="STEP")
        elif meta["choices"]:
            kwargs.update(type=kind, choices=meta["choices"])
        else:
            kwargs.update(type=kind, metavar=kind.__name__.upper())
        group.add_argument(_flag(name), **kwargs)
    net_group = parser.add_argument_group("network architecture (NetConfig)")
    for name, f in _NET_FIELDS.items():
        net_group.add_argument(
            "--net." + name.replace("_", "-"),
            dest="net." + name,
            type=int,
            metavar="INT",
            default=argparse.SUPPRESS,
            help=f"{f.metadata.get('help', name)} (default {f.default})",
        )


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields set on the command line, `net.*` flags gathered into `net`."""
    values: dict[str, Any] = {}
    net: dict[str, Any] = {}
    for key, value in vars(args).items():
        if key.startswith("net."):
            net[key[4:]] = value
        elif key in _FIELDS:
            values[key] = tuple(value) if key == "lr_milestones" else value
    if net:
        values["net"] = net
    return values
