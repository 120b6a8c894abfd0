"""dhc-train end to end on a real local Ray: a short run learns, a resumed run continues exactly.

The Ray instance (2 CPUs, loopback only) is shared by the tests of this module. The learning
test runs the shipped `config/train_smoke.yaml` (1 agent on 10x10, a tiny net, 2 actors,
600 updates, about a minute on one core).
"""

import csv
import json
import os
import pathlib

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import load_checkpoint, read_checkpoint_file, save_checkpoint
from dhc_ros.policy.network import DHCNet
from dhc_ros.training import plot
from dhc_ros.training.config_files import ConfigError
from dhc_ros.training.dqn import cli
from dhc_ros.training.dqn.actor import evaluate
from dhc_ros.training.dqn.cli import Trainer, latest_checkpoint
from dhc_ros.training.dqn.config import load_config
from dhc_ros.training.dqn.curriculum import Curriculum, CurriculumSettings
from sim_world.instances import random_instance

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(ROOT, "config", "train_smoke.yaml")


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    from dhc_ros.training.ray_setup import start_ray

    assert start_ray("", num_cpus=2)
    yield ray
    ray.shutdown()


def read_rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------- without Ray


def test_config_errors_name_the_field(tmp_path, capsys):
    assert cli.main(["--batch-size", "0", "--print-config"]) == 2
    assert "'batch_size' = 0 is below its minimum 1" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("batch_size: 8\nbatchsize: 9\n")
    assert cli.main(["--config", str(bad), "--print-config"]) == 2
    assert "unknown field(s) ['batchsize']" in capsys.readouterr().err
    bad.write_text("net: {cnn_chanels: 3}\n")
    with pytest.raises(ConfigError, match=r"unknown net field\(s\) \['cnn_chanels'\]"):
        load_config(bad)
    with pytest.raises(ConfigError, match="density_low <= density_mode"):
        load_config(SMOKE).replace(density_mode=0.6).validate()


def test_shipped_train_configs_parse():
    for name in ("train_cpu.yaml", "train_gpu.yaml", "train_paper.yaml", "train_smoke.yaml"):
        load_config(os.path.join(ROOT, "config", name)).validate()
    assert load_config(os.path.join(ROOT, "config", "train_gpu.yaml")).bf16_autocast is True


def test_file_then_flags(capsys):
    assert cli.main(["--config", SMOKE, "--batch-size", "12", "--net.hidden-dim", "48", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["batch_size"] == 12 and cfg["net"]["hidden_dim"] == 48
    assert cfg["net"]["cnn_channels"] == 16 and cfg["lr"] == 0.003 and cfg["seq_len"] == 8


def test_epsilons_and_curriculum_growth():
    cfg = load_config(SMOKE).replace(num_actors=4, eps_alpha=7.0)
    np.testing.assert_allclose(cfg.epsilons(), [0.4 ** (1 + 7 * i / 3) for i in range(4)])
    cur = Curriculum(CurriculumSettings(start=(1, 10), max_agents=3, max_size=15, window=10, threshold=0.9))
    for _ in range(10):
        opened = cur.record((1, 10), True)
    assert opened == [(2, 10), (1, 15)]
    for _ in range(10):
        cur.record((1, 15), True)
    assert cur.tasks == [(1, 10), (2, 10), (1, 15), (2, 15)]  # (1, 20) is past the size cap
    cur.record((2, 10), False)
    back = Curriculum.from_state(cur.state_dict())
    assert back.state_dict() == cur.state_dict()


# ---------------------------------------------------------------------- with Ray


def test_local_ray_advertises_a_loopback_address(ray_local):
    assert all(node["NodeManagerAddress"].startswith("127.") for node in ray_local.nodes())


def test_short_run_beats_its_untrained_start(tmp_path, ray_local):
    torch.set_num_threads(1)  # this process evaluates; 2 shared cores
    # 1,000 updates, not the smoke config's 600: actor/learner timing varies from run to run, and at
    # 600 one CI-like run reached only 0.03 -> 0.17 on the 10 % random evaluation (others 0.40-0.50).
    cfg = load_config(SMOKE).replace(run_root=str(tmp_path), seed=0, total_learner_steps=1000)
    torch.manual_seed(0)
    start = DHCNet(cfg.net)
    init = tmp_path / "untrained.pt"
    save_checkpoint(init, start, {"source": "untrained, seed 0"})
    evals = [random_instance(np.random.default_rng(1000 + i), 10, 1, 0.2) for i in range(30)]
    # Success of the greedy policy, and with every move random at 10 % (seeded): after a few
    # hundred updates a greedy policy still gets stuck in loops now and then, which the
    # 10 % breaks, so that figure shows the learning more steadily.
    before, before_eps = evaluate(start, evals, 50), evaluate(start, evals, 50, epsilon=0.1, seed=1)

    trainer = Trainer(cfg.replace(init_from=str(init)))
    try:
        result = trainer.run()
    finally:
        trainer.close()
    assert result["learner_step"] == cfg.total_learner_steps

    model = load_checkpoint(os.path.join(trainer.run_dir, "model.pt"))
    after, after_eps = evaluate(model.net, evals, 50), evaluate(model.net, evals, 50, epsilon=0.1, seed=1)
    rows = read_rows(trainer.run_dir)
    trained = [float(r["success_1a_10"]) for r in rows if r["success_1a_10"]]
    print(
        f"success on 30 fixed maps: greedy {before:.2f} -> {after:.2f}, 10 % random {before_eps:.2f} -> "
        f"{after_eps:.2f}; training episodes {trained[0]:.2f} -> {trained[-1]:.2f}"
    )
    assert after_eps >= before_eps + 0.2
    assert after >= before
    assert trained[-1] >= trained[0] + 0.25

    # The run folder: config, metrics with the promised columns, checkpoints in the project format.
    saved_config = json.loads(pathlib.Path(trainer.run_dir, "config.json").read_text())
    assert saved_config["init_from"] == str(init)
    for col in ("learner_step", "loss", "mean_q", "actor_steps_per_s", "learner_steps_per_s", "eps_min", "eps_max"):
        assert col in rows[0]
    assert float(rows[-1]["learner_steps_per_s"]) > 0
    # Env steps are counted when an actor hands over a finished episode, so a short logging
    # window can see none; over the run the actors must have delivered some.
    assert max(float(r["actor_steps_per_s"]) for r in rows) > 0
    assert model.metadata["learner_steps"] == cfg.total_learner_steps
    assert "1a_10" in model.metadata["curriculum"] and model.config == cfg.net
    assert not [f for f in os.listdir(trainer.run_dir) if "replay" in f]

    pngs = plot.plot_run(trainer.run_dir)
    assert sorted(os.path.basename(p) for p in pngs) == ["loss.png", "mean_q.png", "success.png", "throughput.png"]
    assert all(pathlib.Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_resume_restores_counters_exactly(tmp_path, ray_local):
    cfg = load_config(SMOKE).replace(
        run_root=str(tmp_path),
        seed=4,
        total_learner_steps=40,
        checkpoint_interval=20,
        learning_starts=200,
        learner_chunk=10,
        log_interval_s=0.0,
        start_size=3,  # 1 agent on 3x3 succeeds often even untrained: the curriculum grows at once,
        size_step=1,  # so there is curriculum state to restore
        max_size=6,
        max_agents=1,
        success_window=3,
        success_threshold=0.0,
    )
    first = Trainer(cfg)
    try:
        first.run()
    finally:
        first.close()
    run_dir = first.run_dir
    ckpt_path = latest_checkpoint(run_dir)
    assert ckpt_path.endswith("step_00000040.pt")
    saved = read_checkpoint_file(ckpt_path)
    assert saved["counters"]["learner_step"] == 40
    assert len(saved["curriculum"]["tasks"]) >= 2
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["step_00000020.pt", "step_00000040.pt"]

    second = Trainer(cfg.replace(total_learner_steps=70), run_dir=run_dir, resume=True)
    try:
        import ray

        counters = ray.get(second.learner.counters.remote())
        assert counters == {"learner_step": 40, "optimizer_step": 40}
        for key in ("env_steps", "episodes", "learner_step", "wall_seconds"):
            assert second.counters[key] == saved["counters"][key], key
        assert second.counters["sessions"] == 2
        assert second.curriculum.state_dict() == saved["curriculum"]
        state = ray.get(second.learner.get_state.remote())
        for key, value in saved["optimizer"]["state"][0].items():
            torch.testing.assert_close(state["optimizer"]["state"][0][key], value)
        for key, value in saved["target_state_dict"].items():
            torch.testing.assert_close(state["target_state_dict"][key], value)
        result = second.run()
    finally:
        second.close()
    assert result["learner_step"] == 70 and result["env_steps"] > saved["counters"]["env_steps"]
    final = read_checkpoint_file(latest_checkpoint(run_dir))
    assert final["counters"]["learner_step"] == 70
    assert max(int(s["step"]) for s in final["optimizer"]["state"].values()) == 70
    steps = [int(r["learner_step"]) for r in read_rows(run_dir)]
    assert steps == sorted(steps) and steps[-1] == 70
    # Resuming refuses a checkpoint of another architecture before anything starts.
    with pytest.raises(Exception, match="architecture differs"):
        Trainer(cfg.replace(net=cfg.net.__class__(cnn_channels=8)), run_dir=run_dir, resume=True)
