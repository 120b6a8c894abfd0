"""Lossy rescues: a failed greedy episode played again with messages lost at random, its own moves
as labels where that solves it."""

import dataclasses
import pathlib

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import load_checkpoint
from dhc_ros.policy.inference import greedy
from dhc_ros.policy.network import DHCNet, NetConfig
from dhc_ros.training.config import ConfigError
from dhc_ros.training.demos import InstanceSampler, comm_mask, dagger_demo
from dhc_ros.training.imitation import ImitationConfig, Trainer, tick_weights
from dhc_ros.training.lossy_rescue import lossy_rescue, lossy_rollout
from sim_world.collisions import tick
from sim_world.instances import load_npz
from sim_world.sensing import bfs_distances, heuristic_channels, observe

torch.set_num_threads(1)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "dhc_default.pt"
TEST_16 = ROOT.parent / "shared" / "data" / "dhc_testsets" / "40x40_16agents_0.3density.npz"
TINY_NET = NetConfig(cnn_channels=8, hidden_dim=32, head_dim=16, res_blocks=1)


def small_instance(seed=4, agents=4):
    """A random 10x10 instance of exactly `agents` agents (at most 8 fit)."""
    sampler = InstanceSampler(sizes=(10,), size_weights=(1,), min_agents=agents)
    return sampler.sample(np.random.default_rng(seed), agents)


def test_without_loss_it_is_the_greedy_rollout():
    torch.manual_seed(0)
    net = DHCNet(TINY_NET).eval()
    inst = small_instance()
    demo, solved = lossy_rollout(net, inst, np.random.default_rng(0), 0.0, 30)
    greedy_demo, greedy_solved, steps = dagger_demo(net, inst, np.random.default_rng(0), max_steps=30)
    assert (solved, demo.length) == (greedy_solved, steps)
    np.testing.assert_array_equal(demo.labels, greedy_demo.chosen)
    np.testing.assert_array_equal(demo.chosen, demo.labels)
    np.testing.assert_array_equal(demo.obs, greedy_demo.obs)
    assert not demo.differed_mask().any() and demo.lossy_mask().all() and not greedy_demo.lossy_mask().any()


def test_with_every_message_lost_each_agent_acts_on_its_own_message():
    torch.manual_seed(1)
    net = DHCNet(TINY_NET).eval()
    inst = small_instance(seed=9, agents=8)
    demo, _ = lossy_rollout(net, inst, np.random.default_rng(0), 1.0, 12)
    heur = heuristic_channels(bfs_distances(inst.grid, inst.goals))
    positions, hidden = inst.starts.copy(), net.initial_hidden(inst.num_agents)
    alone = torch.eye(inst.num_agents, dtype=torch.bool)
    talked = False
    with torch.no_grad():
        for t in range(demo.length):
            obs = torch.from_numpy(observe(inst.grid, positions, heur))
            full = torch.from_numpy(comm_mask(positions))
            talked |= bool((full & ~alone).any())
            np.testing.assert_array_equal(demo.comm[t], full.numpy())  # trained with every message
            assert demo.chosen[t].tolist() == greedy(net(obs, hidden, full)[0].numpy()).tolist()
            q, hidden = net(obs, hidden, alone)
            assert demo.labels[t].tolist() == greedy(q.numpy()).tolist()
            positions = tick(inst.grid, positions, demo.labels[t], inst.goals).positions
    assert talked, "the instance must have neighbours for the test to mean anything"
    assert demo.differed_mask().any(), "and a tick where the lost messages changed a move"


@pytest.mark.skipif(not TEST_16.exists(), reason="the shared test sets are not here")
def test_a_greedy_failure_of_the_shipped_model_is_rescued_and_its_labels_solve_it():
    net = load_checkpoint(SHIPPED).net.eval()
    inst = load_npz(str(TEST_16))[19]  # the shipped model fails it greedily; a tenth of messages lost frees it
    _, solved = lossy_rollout(net, inst, np.random.default_rng(0), 0.0, 256)
    assert not solved
    demo = lossy_rescue(net, inst, np.random.default_rng(0), 0.1, tries=3, max_steps=256)
    assert demo is not None and demo.source == "lossy"
    positions = inst.starts.copy()
    for t in range(demo.length):
        positions = tick(inst.grid, positions, demo.labels[t], inst.goals).positions
    assert (positions == inst.goals).all()
    assert demo.differed_mask().any(), "somewhere it did what the full-message policy would not"
    # a policy that never finds a way out: every message lost from a random net
    torch.manual_seed(0)
    assert lossy_rescue(DHCNet(TINY_NET).eval(), inst, np.random.default_rng(0), 0.5, tries=2, max_steps=20) is None


def test_the_trainer_keeps_lossy_rescues_beside_their_failed_rollout_and_weighs_them(tmp_path):
    config = ImitationConfig(
        run_dir=str(tmp_path),
        cnn_channels=8,
        hidden_dim=32,
        head_dim=16,
        res_blocks=1,
        dagger_epsilon=0.0,
        lossy_rescue_share=1.0,
        lossy_weight=2.0,
        differed_weight=4.0,
    )
    trainer = Trainer(config)
    inst = small_instance()
    failed, _, _ = dagger_demo(trainer.net, inst, np.random.default_rng(0), max_steps=10)
    failed = dataclasses.replace(failed, failed=True)
    rescue, _ = lossy_rollout(trainer.net, inst, np.random.default_rng(0), 0.5, 10)
    rescue.chosen[0, 0] = (rescue.labels[0, 0] + 1) % 5  # one tick where the full-message policy differed
    trainer._add(failed, False, rescue)
    trainer._add(failed, False, None)
    assert [d.source for d in trainer.buffer] == ["lossy", "dagger", "dagger"]
    assert list(trainer.lossy_results) == [True, False]
    w = tick_weights(rescue, config)
    assert w[0, 0] == 4.0 and (np.delete(w.ravel(), 0) == 2.0).all()
    with pytest.raises(ConfigError, match="dagger_epsilon"):
        ImitationConfig(run_dir=str(tmp_path), lossy_rescue_share=1.0, dagger_epsilon=0.02)
    with pytest.raises(ConfigError, match="lossy_rescue_drop"):
        ImitationConfig(run_dir=str(tmp_path), lossy_rescue_drop=0.0)
