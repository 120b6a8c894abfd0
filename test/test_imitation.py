"""Imitation pre-training: a tiny net learns to imitate the planner, and a run resumes exactly."""

import json
import os
import time

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.training.config_files import ConfigError
from dhc_ros.training.imitation.cli import parse_args
from dhc_ros.training.imitation.config import ImitationConfig
from dhc_ros.training.imitation.demos import (
    NO_LABEL,
    DaggerSettings,
    InstanceSampler,
    dagger_demo,
    expert_demo,
    remember_head_on,
)
from dhc_ros.training.imitation.evaluation import imitation_accuracy, validation_sets
from dhc_ros.training.imitation.losses import train_batch
from dhc_ros.training.imitation.trainer import METRIC_FIELDS, Trainer
from sim_world.collisions import tick
from sim_world.grid import ACTION_DELTAS
from sim_world.instances import make_instance

torch.set_num_threads(1)  # 2 cores shared with other work

TINY = {
    "cnn_channels": 8,
    "hidden_dim": 32,
    "head_dim": 16,
    "res_blocks": 1,
    "batch_agents": 8,
    "chunk": 8,
    "sizes": "10",
    "size_weights": "1",
    "agents_start": 3,
    "agents_end": 3,
    "warmup_samples": 1500,
    "buffer_samples": 20000,
    "lr": 3e-3,
    "eval_seconds": 0.0,
    "log_seconds": 1e9,
    "checkpoint_seconds": 1e9,
    "dagger_start": 10**9,
}


def held_out(count=12, seed=123):
    rng = np.random.default_rng(seed)
    sampler = InstanceSampler(sizes=(10,), size_weights=(1,))
    demos = []
    while len(demos) < count:
        d = expert_demo(sampler.sample(rng, 3), rng)
        if d is not None:
            demos.append(d)
    return demos


def test_expert_demo_matches_its_plan():
    demo = held_out(1)[0]
    assert demo.obs.shape == (demo.length, demo.num_agents, 6, 9, 9)
    assert demo.comm.shape == (demo.length, demo.num_agents, demo.num_agents)
    assert demo.comm[:, np.arange(demo.num_agents), np.arange(demo.num_agents)].all()
    assert (demo.labels != NO_LABEL).all()
    assert np.isfinite(demo.returns).all()


@pytest.mark.parametrize("resolve_blocks", [0, 2])
def test_dagger_labels_come_from_the_planner(tmp_path, resolve_blocks):
    torch.manual_seed(0)
    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path), **TINY))
    rng = np.random.default_rng(5)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 6)
    demo, _solved, steps = dagger_demo(
        trainer.net, inst, rng, DaggerSettings(max_steps=30, head_on_rule=resolve_blocks == 2)
    )
    assert demo is not None and demo.length == steps
    assert demo.source == "dagger"
    # the first label is the first action of a valid plan: following it never collides
    first = demo.labels[0]
    if (first != NO_LABEL).all():
        assert not tick(inst.grid, inst.starts, first, inst.goals).collided.any()


def test_a_repeated_state_is_not_planned_again(tmp_path, monkeypatch):
    from dhc_ros.training.imitation import demos
    from dhc_ros.training.imitation.planner import plan as plan_real

    torch.manual_seed(0)
    net = Trainer(ImitationConfig(run_dir=str(tmp_path), **TINY)).net
    with torch.no_grad():  # a policy that always stays: the state never changes
        net.adv.weight.zero_()
        net.adv.bias.copy_(torch.tensor([10.0, 0, 0, 0, 0]))
    calls = []
    monkeypatch.setattr(demos, "plan", lambda *a, **k: calls.append(1) or plan_real(*a, **k))
    rng = np.random.default_rng(5)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 4)
    demo, solved, steps = dagger_demo(net, inst, rng, DaggerSettings(max_steps=10))
    assert steps == 10 and not solved
    assert len(calls) == 1, "one plan for ten ticks in the same state"
    assert (demo.labels == demo.labels[0]).all(), "and the same labels every tick"
    # it stayed every tick, so it differed exactly where the planner said move
    assert (demo.chosen == 0).all()
    np.testing.assert_array_equal(demo.differed_mask(), demo.labels > 0)
    assert demo.differed_mask().any()
    assert not expert_demo(inst, rng).differed_mask().any()


class HeuristicPusher:
    """Stand-in policy for `dagger_demo`: always takes the first move its heuristic channels allow at
    its own cell, so two agents meeting in a corridor push into each other for ever."""

    def initial_hidden(self, n):
        return torch.zeros(n, 1)

    def __call__(self, obs, hidden, comm):
        q = torch.zeros(obs.shape[0], 5)
        q[:, 1:] = obs[:, 2:6, 4, 4]
        return q, hidden


def corridor_head_on():
    grid = np.ones((3, 7), dtype=np.uint8)
    grid[1, :] = 0
    grid[2, 2:5] = 0  # a longer lane beside it: the planner's way out, one the pushers never take
    return make_instance(grid, [[1, 2], [1, 4]], [[1, 5], [1, 1]], "corridor")


def test_dagger_marks_the_agents_that_pushed_into_another():
    inst = corridor_head_on()
    demo, solved, steps = dagger_demo(HeuristicPusher(), inst, np.random.default_rng(0), DaggerSettings(max_steps=6))
    assert not solved and steps == 6
    # tick 0: both step towards each other, agent 0 wins the free cell (lower index): no agent was
    # in the loser's way. From tick 1 on they push head-on, and every later state is a blocked one.
    assert not demo.blocked[:2].any()
    assert demo.blocked[2:].all()
    assert not expert_demo(inst, np.random.default_rng(0)).blocked_mask().any()


class Scripted:
    """Stand-in policy for `dagger_demo` that plays `actions[t]` at tick t, then stays."""

    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def initial_hidden(self, n):
        return torch.zeros(n, 1)

    def __call__(self, obs, hidden, comm):
        q = torch.zeros(obs.shape[0], 5)
        act = self.actions[self.t] if self.t < len(self.actions) else [0] * obs.shape[0]
        q[torch.arange(obs.shape[0]), torch.tensor(act)] = 1.0
        self.t += 1
        return q, hidden


@pytest.mark.parametrize("memory", [0, 4])
def test_the_head_on_order_is_kept_after_the_block_with_rule_memory(memory):
    # tick 0 both step in (agent 0 wins the cell), tick 1 they push head-on: agent 0 pushed right,
    # so it goes first. Tick 2 both stay: no longer blocked, the plan is redone. The default order
    # (longest distance first: agent 1, 3 cells to go) would now let agent 1 go first.
    inst = corridor_head_on()
    script = Scripted([[4, 3], [4, 3]])
    settings = DaggerSettings(max_steps=12, head_on_rule=True, rule_memory=memory)
    demo, _, _ = dagger_demo(script, inst, np.random.default_rng(0), settings)
    after_block, after_staying = demo.labels[2], demo.labels[3]
    assert after_block.tolist() == [4, 2]  # the rule: 0 goes on right, 1 steps down into the lane
    if memory:
        assert after_staying.tolist() == [4, 2]  # still the rule's order
    else:
        assert after_staying[1] == 3 and after_staying[0] != 4  # the default order: 1 goes first


def test_a_remembered_pair_takes_the_order_of_its_latest_block():
    # tick 3: 0 pushed down into 1, so 0 goes first. Tick 5: they meet again round a corner, now
    # 1 pushes down: the rule hands 1 the way, and the memory follows.
    memory = remember_head_on({}, [(0, 1)], 3, 16)
    assert memory == {(0, 1): 19}
    memory = remember_head_on(memory, [(1, 0)], 5, 16)
    assert memory == {(1, 0): 21}
    # once forgotten, the rule decides again; other pairs are untouched
    memory = remember_head_on({(0, 1): 8, (2, 3): 30}, [(1, 0)], 8, 16)
    assert memory == {(1, 0): 24, (2, 3): 30}


@pytest.mark.parametrize(
    ("moves", "marked"),
    [
        # swings right, left, right, left: cols 1, 2, 1, 2, 1, back from tick 2 on
        ([4, 3, 4, 3], [False, False, True, True, True]),
        # right, stays a tick (as after a push), left, right: cols 1, 2, 2, 1, 2
        ([4, 0, 3, 4], [False, False, False, True, True]),
        # right, right, left: cols 1, 2, 3, 2 and then it stays; a step back is marked, staying is not
        ([4, 4, 3, 0], [False, False, False, True, False]),
    ],
)
def test_dagger_marks_an_agent_that_moved_back_onto_a_recent_cell(moves, marked):
    # agent 1 stays on its goal all along and is never marked
    grid = np.zeros((3, 7), dtype=np.uint8)
    inst = make_instance(grid, [[1, 1], [0, 6]], [[1, 5], [0, 6]], "open")
    script = Scripted([[m, 0] for m in moves])
    demo, _, _ = dagger_demo(script, inst, np.random.default_rng(0), DaggerSettings(max_steps=5))
    assert demo.returned[:, 0].tolist() == marked
    assert not demo.returned[:, 1].any()
    assert not demo.blocked.any()
    assert not expert_demo(inst, np.random.default_rng(0)).returned_mask().any()


def per_tick_cross_entropy(net, demo):
    h = net.initial_hidden(demo.num_agents)
    out = []
    with torch.no_grad():
        for t in range(demo.length):
            q, h = net(torch.from_numpy(demo.obs[t].astype(np.float32)), h, torch.from_numpy(demo.comm[t]))
            out.append(torch.nn.functional.cross_entropy(q, torch.from_numpy(demo.labels[t]), reduction="none"))
    return torch.stack(out).numpy()


@pytest.mark.parametrize("weight", [0.0, 1.0, 5.0])
def test_blocked_ticks_are_weighted_in_the_loss(tmp_path, weight):
    torch.manual_seed(0)
    config = ImitationConfig(run_dir=str(tmp_path), blocked_weight=weight, step_per_batch=1, **TINY)
    net = Trainer(config).net
    demo = held_out(1)[0]
    demo.blocked = np.zeros(demo.labels.shape, dtype=bool)
    demo.blocked[::3, 0] = True
    ce = per_tick_cross_entropy(net, demo)
    w = np.where(demo.blocked, weight, 1.0)
    stats = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)
    assert stats["ce"] == pytest.approx(float((ce * w).sum() / w.sum()), rel=1e-4)
    assert stats["blocked_count"] == int(demo.blocked.sum())


def test_returned_ticks_are_weighted_and_a_tick_that_is_both_takes_the_larger_weight(tmp_path):
    torch.manual_seed(0)
    config = ImitationConfig(run_dir=str(tmp_path), blocked_weight=3.0, returned_weight=6.0, step_per_batch=1, **TINY)
    net = Trainer(config).net
    demo = held_out(1)[0]
    demo.blocked = np.zeros(demo.labels.shape, dtype=bool)
    demo.returned = np.zeros(demo.labels.shape, dtype=bool)
    demo.blocked[::2, 0] = True
    demo.returned[::3, 0] = True  # ticks 0, 6, ... are both
    ce = per_tick_cross_entropy(net, demo)
    w = np.ones(demo.labels.shape)
    w[demo.blocked] = 3.0
    w[demo.returned] = 6.0
    stats = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)
    assert stats["ce"] == pytest.approx(float((ce * w).sum() / w.sum()), rel=1e-4)
    assert stats["returned_count"] == int(demo.returned.sum())


def plan_positions(inst, demo):
    """`(T, n, 2)` positions before each tick of a planner's demo: a plan is collision-free, so they
    are the starts plus the labelled moves."""
    moves = ACTION_DELTAS[demo.labels]
    return inst.starts[None] + np.concatenate([np.zeros_like(moves[:1]), np.cumsum(moves, axis=0)[:-1]])


def test_bf16_autocast_gives_the_float32_loss_and_gradient_and_float32_weights(tmp_path):
    demos = held_out(count=4)
    stats, grads = {}, {}
    for mode in (0, 1):
        torch.manual_seed(0)
        config = ImitationConfig(run_dir=str(tmp_path / str(mode)), bf16_autocast=mode, step_per_batch=1, **TINY)
        trainer = Trainer(config)
        stats[mode] = train_batch(trainer.net, torch.optim.SGD(trainer.net.parameters(), lr=0.0), demos, config)
        grads[mode] = torch.cat([p.grad.flatten() for p in trainer.net.parameters()])
        assert all(p.dtype == torch.float32 for p in trainer.net.parameters())
        assert all(p.grad.dtype == torch.float32 for p in trainer.net.parameters())
    assert stats[1]["ce"] == pytest.approx(stats[0]["ce"], rel=0.02)
    assert stats[1]["samples"] == stats[0]["samples"] > 0
    cosine = float(grads[0] @ grads[1] / grads[0].norm() / grads[1].norm())
    assert cosine > 0.99, cosine
    assert not torch.equal(grads[0], grads[1])  # it did run in bfloat16
    with pytest.raises(ConfigError, match="bf16_autocast"):
        ImitationConfig(run_dir=str(tmp_path), bf16_autocast=2)


def test_the_trainer_warns_when_bf16_would_be_emulated(tmp_path, monkeypatch, capsys):
    from dhc_ros.training import device

    monkeypatch.setattr(device, "cpu_has_bfloat16", lambda: False)
    Trainer(ImitationConfig(run_dir=str(tmp_path / "bf16"), bf16_autocast=1, **TINY))
    assert "no bfloat16 units" in capsys.readouterr().err
    Trainer(ImitationConfig(run_dir=str(tmp_path / "fp32"), **TINY))
    assert "bfloat16" not in capsys.readouterr().err


def test_a_resumed_run_gets_the_new_metric_columns(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    old = [f for f in METRIC_FIELDS if f != "blocked_accuracy"]
    (run / "metrics.csv").write_text(",".join(old) + "\n" + ",".join("7" if f == "update" else "" for f in old) + "\n")
    trainer = Trainer(ImitationConfig(run_dir=str(run), **TINY))
    trainer.write_row({"update": 8, "blocked_accuracy": 0.5})
    lines = (run / "metrics.csv").read_text().splitlines()
    assert lines[0].split(",") == METRIC_FIELDS
    rows = [dict(zip(METRIC_FIELDS, line.split(","), strict=True)) for line in lines[1:]]
    assert [r["update"] for r in rows] == ["7", "8"]
    assert rows[1]["blocked_accuracy"] == "0.5"


def test_tiny_net_learns_to_imitate(tmp_path):
    torch.manual_seed(0)
    config = ImitationConfig(run_dir=str(tmp_path / "run"), max_updates=150, **TINY)
    trainer = Trainer(config)
    demos = held_out()
    before = imitation_accuracy(trainer.net, demos)
    trainer.run(eval_sets={})
    after = imitation_accuracy(trainer.net, demos)
    assert after > before + 0.2, (before, after)
    assert after > 0.5, after


def test_resume_restores_counters_and_state(tmp_path):
    run = tmp_path / "run"
    config = ImitationConfig(run_dir=str(run), max_updates=20, **TINY)
    first = Trainer(config)
    first.run(eval_sets={})
    saved = dict(first.counters)
    again, resumed = parse_args(["--resume", str(run), "--max-updates", "40"])
    assert resumed and again.max_updates == 40 and again.cnn_channels == 8
    second = Trainer(again, resume=True)
    assert second.counters == saved
    for (k, a), b in zip(first.net.state_dict().items(), second.net.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    assert second.opt.state_dict()["state"][0]["step"] == first.opt.state_dict()["state"][0]["step"]
    assert second.np_rng.bit_generator.state == first.np_rng.bit_generator.state
    second.run(eval_sets={})
    assert second.counters["update"] >= 40
    assert second.counters["samples"] > saved["samples"]


def test_init_from_a_shipped_checkpoint(tmp_path):
    first = Trainer(ImitationConfig(run_dir=str(tmp_path / "a"), max_updates=10, **TINY))
    first.run(eval_sets={})
    shipped = tmp_path / "shipped.pt"
    save_checkpoint(shipped, first.net, first._metadata())  # weights and metadata only
    config = ImitationConfig(run_dir=str(tmp_path / "b"), init_from=str(shipped), **TINY)
    second = Trainer(config, resume=True)
    assert second.counters["update"] == first.counters["update"]
    assert second.counters["samples"] == first.counters["samples"]
    for a, b in zip(first.net.state_dict().values(), second.net.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_snapshots_are_kept(tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(ImitationConfig(run_dir=str(run), max_updates=4, snapshot_seconds=1e-9, **TINY))
    trainer.run(eval_sets={})
    names = sorted(os.listdir(run / "snapshots"))
    updates = [int(n[1:-3]) for n in names]
    assert len(updates) >= 2 and updates == sorted(set(updates)), "a file per batch here, none overwritten"
    final = trainer.counters["update"]
    assert updates[-1] == final
    paths = [str(run / "snapshots" / n) for n in names]
    assert load_checkpoint(paths[-1]).metadata["updates"] == final


def test_ray_workers_make_the_demonstrations(tmp_path):
    """With workers, planning and DAgger rollouts happen in Ray actors driven by current weights."""
    settings = {**TINY, "dagger_start": -1, "dagger_ramp_updates": 1, "dagger_frac": 0.5, "worker_ticks": 400}
    config = ImitationConfig(run_dir=str(tmp_path / "run"), max_updates=25, workers=1, **settings)
    trainer = Trainer(config)
    trainer.run(eval_sets={})
    assert trainer.counters["update"] >= 25
    assert trainer.counters["episodes"] > 0 and trainer.generated > 0
    assert trainer.dagger_results, "no DAgger rollout came back from the worker"
    assert trainer.pool is None  # actors gone with the run
    import ray

    assert not ray.is_initialized()


def test_sigterm_while_waiting_for_a_worker_saves_and_returns(tmp_path):
    """A worker's batch can take minutes; SIGTERM must not wait for it (nor kill the run unsaved)."""
    import signal
    import threading

    settings = {**TINY, "worker_ticks": 10**9}  # the worker's first batch never comes
    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path / "run"), workers=1, **settings))
    before = signal.getsignal(signal.SIGTERM)

    def terminate_once_waiting():
        # after the run installed its handler (Ray can take many seconds to start on a loaded machine)
        deadline = time.time() + 120
        while trainer.pool is None and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=terminate_once_waiting, daemon=True).start()
    trainer.run(eval_sets={})
    assert trainer.stop_requested and trainer.counters["update"] == 0
    assert os.path.isfile(tmp_path / "run" / "latest.pt")
    assert signal.getsignal(signal.SIGTERM) == before  # not ours, nor the one ray.init left


def test_validation_instances_are_generated_not_the_test_sets(tmp_path):
    config = ImitationConfig(run_dir=str(tmp_path), eval_sets="4,8", eval_instances=3)
    a, b = validation_sets(config), validation_sets(config)
    assert sorted(a) == [4, 8] and all(len(v) == 3 for v in a.values())
    assert all(inst.num_agents == n and inst.grid.shape == (40, 40) for n, v in a.items() for inst in v)
    assert all((x.starts == y.starts).all() and (x.grid == y.grid).all() for x, y in zip(a[8], b[8], strict=True))


def test_a_best_score_is_not_compared_across_evaluation_sets(tmp_path):
    first = Trainer(ImitationConfig(run_dir=str(tmp_path / "a"), max_updates=5, **TINY))
    first.run(eval_sets={})
    first.counters["best_score"], first.best_figures = 0.5, {4: (0.5, 100.0)}
    first.save(first.latest_path)
    again, _ = parse_args(["--resume", str(tmp_path / "a")])
    assert Trainer(again, resume=True).counters["best_score"] == 0.5
    other, _ = parse_args(["--resume", str(tmp_path / "a"), "--eval-seed", "7"])
    trainer = Trainer(other, resume=True)
    assert trainer.counters["best_score"] == -1.0 and trainer.best_figures == {}


def test_plot_training_draws_an_imitation_run(tmp_path):
    from dhc_ros.training import plot

    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path / "run"), **TINY))
    rows = [
        {"update": 10, "samples": 1000, "wall_s": 10.0, "ce": 1.2, "td": 0.5, "accuracy": 0.4},
        {"update": 20, "samples": 2500, "wall_s": 20.0, "ce": 0.9, "td": 0.4, "accuracy": 0.6, "dagger_success": 0.2,
         "eval_detail": "4:0.50/120.0 8:0.10/240.5"},
        {"update": 30, "samples": 4000, "wall_s": 30.0, "ce": 0.7, "td": 0.3, "accuracy": 0.7,
         "eval_detail": "4:0.75/90.0 8:0.20/230.0 16:0.05/250.0"},
    ]  # fmt: skip
    for row in rows:
        trainer.write_row(row)
    cols = plot.read_metrics(trainer.metrics_path)
    assert cols["val_success_4"][1:] == [0.5, 0.75] and np.isnan(cols["val_success_4"][0])
    assert np.isnan(cols["val_steps_16"][1]) and cols["val_steps_16"][2] == 250.0
    paths = plot.plot_run(trainer.config.run_dir)
    assert [os.path.basename(p) for p in paths] == ["loss.png", "accuracy.png", "validation.png", "throughput.png"]
    assert all(os.path.getsize(p) > 1000 for p in paths)


def test_config_file_then_flags(tmp_path, capsys):
    path = tmp_path / "imitation.yaml"
    path.write_text("lr: 2.0e-4\nworkers: 1\nsizes: '10,20'\n")
    config, resume = parse_args(["--config", str(path), "--run-dir", str(tmp_path / "r"), "--workers", "0"])
    assert not resume and config.lr == 2e-4 and config.sizes == "10,20" and config.workers == 0
    path.write_text("learning_rate: 0.1\n")
    with pytest.raises(SystemExit):
        parse_args(["--config", str(path)])
    assert "unknown field 'learning_rate'" in capsys.readouterr().err
    path.write_text("workers: many\n")
    with pytest.raises(SystemExit):
        parse_args(["--config", str(path)])
    assert "'workers' must be an integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--config", str(tmp_path / "missing.yaml")])
    assert "no such config file" in capsys.readouterr().err


def test_shipped_imitation_configs_parse():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for name in ("imitation_cpu.yaml", "imitation_gpu.yaml"):
        config, _ = parse_args(["--config", os.path.join(root, "config", name)])
        assert config.workers >= 1, name


def test_an_unknown_block_rule_is_refused_by_name(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--dagger-resolve-blocks", "1"])
    assert "dagger_resolve_blocks must be 0 or 2, got 1" in capsys.readouterr().err


def test_a_run_folder_with_a_removed_field_is_refused_by_name(tmp_path, capsys):
    run = tmp_path / "old"
    Trainer(ImitationConfig(run_dir=str(run), **TINY))
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "ema_decay": 0.0}))
    with pytest.raises(SystemExit):
        parse_args(["--resume", str(run)])
    assert "unknown field 'ema_decay'" in capsys.readouterr().err
