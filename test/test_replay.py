"""Sequence replay: episode windows, n-step targets, padding, priorities; the learner's unroll
of a sampled window reproduces the Q-values the agents computed while acting."""

import numpy as np
import pytest
import torch

from dhc_ros.policy.inference import DHCPolicy
from dhc_ros.policy.network import DHCNet, NetConfig
from dhc_ros.training import device
from dhc_ros.training.device import cpu_has_bfloat16, warn_if_bf16_emulated
from dhc_ros.training.dqn.actor import RolloutActor, neighbour_ids
from dhc_ros.training.dqn.config import TrainConfig
from dhc_ros.training.dqn.learner import Learner, comm_masks, td_targets
from dhc_ros.training.dqn.replay import Episode, SequenceReplay, nstep_targets, pack_obs, unpack_obs
from sim_world.instances import random_instance
from sim_world.world import World

TINY = {"cnn_channels": 8, "res_blocks": 1, "latent_channels": 4, "hidden_dim": 32, "head_dim": 16}


def fake_episode(length: int, agents: int, seq_len: int, success: bool, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 2, (length + 1, agents, 6, 9, 9))
    nbrs = np.full((length + 1, agents, 2), -1, dtype=np.int16)
    if agents > 1:
        nbrs[:, :, 0] = (np.arange(agents) + 1) % agents
    return Episode(
        obs_bits=pack_obs(obs),
        neighbours=nbrs,
        hidden=rng.standard_normal((-(-length // seq_len), agents, 32)).astype(np.float16),
        actions=rng.integers(0, 5, length),
        rewards=np.where(np.arange(length) == length - 1, 3.0 if success else -0.075, -0.075).astype(np.float32),
        learner=int(rng.integers(agents)),
        success=success,
        task=(agents, 10),
    )


def test_pack_roundtrip():
    obs = np.random.default_rng(0).integers(0, 2, (3, 4, 6, 9, 9)).astype(np.float32)
    bits = pack_obs(obs)
    assert bits.shape == (3, 4, 61)
    np.testing.assert_array_equal(unpack_obs(bits, (6, 9, 9)), obs)


def test_nstep_targets_by_hand():
    r = np.array([1.0, 2.0, 4.0, 8.0], dtype=np.float32)
    g = 0.5
    ret, boot, disc = nstep_targets(r, success=True, n=2, gamma=g)
    np.testing.assert_allclose(ret, [1 + 0.5 * 2, 2 + 0.5 * 4, 4 + 0.5 * 8, 8])
    np.testing.assert_array_equal(boot, [2, 3, 4, 4])
    np.testing.assert_allclose(disc, [0.25, 0.25, 0.0, 0.0])  # bootstrapping from the final state: none
    _, _, disc_fail = nstep_targets(r, success=False, n=2, gamma=g)
    np.testing.assert_allclose(disc_fail, [0.25, 0.25, 0.25, 0.5])  # a timeout is not terminal


def test_sample_shapes_padding_and_masked_agents():
    rep = SequenceReplay(capacity=400, seq_len=8, n_step=2, gamma=0.99, seed=0)
    rep.add(fake_episode(20, 1, 8, True, seed=1))  # windows of 8, 8, 4 steps
    rep.add(fake_episode(13, 3, 8, False, seed=2))  # windows of 8, 5
    assert rep.stats()["windows"] == 5 and len(rep) == 33
    batch = rep.sample(64)
    b = 64
    assert batch["obs_bits"].shape == (b, 10, 3, 61)
    assert batch["neighbours"].shape == (b, 10, 3, 2)
    assert batch["hidden"].shape == (b, 3, 32)
    for key in ("actions", "returns", "discounts", "boot", "loss_mask"):
        assert batch[key].shape == (b, 8), key
    single = ~batch["agent_valid"][:, 1]
    assert single.any() and (~single).any()
    # A padded agent has no observations, no neighbours, and is nobody's neighbour.
    assert (batch["obs_bits"][single][:, :, 1:] == 0).all()
    assert (batch["neighbours"][single] == -1).all()
    masks = comm_masks(torch.from_numpy(batch["neighbours"]), torch.from_numpy(batch["agent_valid"])).numpy()
    pad = ~batch["agent_valid"]
    assert not masks[np.broadcast_to(pad[:, None, None, :], masks.shape)].any()
    # The loss covers exactly each window's steps, and bootstrap steps lie within the valid unroll.
    lengths = batch["loss_mask"].sum(1)
    assert set(lengths.tolist()) <= {8, 4, 5}
    for i in range(b):
        valid_steps = batch["step_valid"][i].sum()
        assert (batch["boot"][i][batch["loss_mask"][i]] < valid_steps).all()
        # Inner windows unroll n = 2 bootstrap steps past their end; an episode's last window one (the final state).
        assert valid_steps == lengths[i] + (2 if lengths[i] == 8 else 1)


def test_window_contents_match_the_episode():
    ep = fake_episode(20, 2, 8, True, seed=3)
    rep = SequenceReplay(capacity=400, seq_len=8, n_step=2, gamma=0.9, seed=0)
    rep.add(ep)
    ret, boot, disc = nstep_targets(ep.rewards, True, 2, 0.9)
    batch = rep.sample(30)
    for i, slot in enumerate(batch["slots"]):
        s = int(rep.slot_start[slot])
        m = int(batch["loss_mask"][i].sum())
        u = int(batch["step_valid"][i].sum())
        np.testing.assert_array_equal(batch["obs_bits"][i, :u], ep.obs_bits[s : s + u])
        np.testing.assert_array_equal(batch["actions"][i, :m], ep.actions[s : s + m])
        np.testing.assert_allclose(batch["returns"][i, :m], ret[s : s + m])
        np.testing.assert_allclose(batch["discounts"][i, :m], disc[s : s + m])
        np.testing.assert_array_equal(batch["boot"][i, :m] + s, boot[s : s + m])
        np.testing.assert_array_equal(batch["hidden"][i], ep.hidden[s // 8].astype(np.float32))


def test_priority_updates_weights_and_stale_updates():
    rep = SequenceReplay(capacity=80, seq_len=8, n_step=2, gamma=0.99, alpha=0.5, beta=1.0, priority_eps=0.0)
    for k in range(4):
        rep.add(fake_episode(16, 1, 8, False, seed=k))  # 8 windows
    batch = rep.sample(8)
    slots, gens = batch["slots"], batch["generations"]
    td = np.zeros((8, 8))
    td[:, 0] = np.arange(1, 9)
    mask = np.ones((8, 8), dtype=bool)
    rep.update_priorities(slots, gens, td, mask)
    eta = rep.eta
    expected = (eta * np.arange(1, 9) + (1 - eta) * np.arange(1, 9) / 8) ** 0.5
    last = {int(s): e for s, e in zip(slots, expected, strict=True)}  # repeated slots: last update wins
    for s, e in last.items():
        assert rep.tree.get([s])[0] == pytest.approx(e)
    # Importance weights are (p / p_min) ** -beta: the smallest priority gets weight 1.
    w = rep.sample(256)
    p = rep.tree.get(w["slots"])
    np.testing.assert_allclose(w["weights"], (p / rep.tree.min) ** -1.0, rtol=1e-6)
    assert w["weights"].max() <= 1.0 + 1e-6
    # Overwrite everything: updates for the old windows are ignored.
    for k in range(5):
        rep.add(fake_episode(16, 1, 8, False, seed=10 + k))
    before = rep.tree.priorities()
    assert rep.update_priorities(slots, gens, td, mask) == 0
    np.testing.assert_array_equal(rep.tree.priorities(), before)
    assert rep.stats()["windows"] == 10 and len(rep.episodes) == 5  # oldest episodes dropped


def test_episode_longer_than_the_replay_keeps_only_its_last_windows():
    rep = SequenceReplay(capacity=16, seq_len=8, n_step=2, gamma=0.99)  # 2 slots
    rep.add(fake_episode(40, 1, 8, False))  # 5 windows
    assert rep.stats()["windows"] == 2 and len(rep) == 16
    assert sorted(rep.slot_start.tolist()) == [24, 32]
    rep.sample(4)


def test_bad_episode_is_refused():
    ep = fake_episode(10, 2, 8, True)
    ep.hidden = ep.hidden[:1, :1]
    rep = SequenceReplay(capacity=100, seq_len=8, n_step=2, gamma=0.99)
    with pytest.raises(ValueError, match="'hidden'"):
        rep.add(ep)
    with pytest.raises(ValueError, match="empty"):
        rep.sample(2)


def test_neighbour_ids_roundtrip():
    mask = np.array([[0, 1, 1, 0], [0, 0, 0, 0], [1, 0, 0, 1], [0, 0, 1, 0]], dtype=bool)
    ids = neighbour_ids(mask, 2)
    back = comm_masks(torch.from_numpy(ids[None, None]), torch.ones(1, 4, dtype=torch.bool))[0, 0].numpy()
    np.testing.assert_array_equal(back, mask | np.eye(4, dtype=bool))


def test_learner_unroll_reproduces_the_actors_q_values():
    """Windows from a recorded multi-agent episode, unrolled by the learner from the stored
    hidden states, give the learning agent the Q-values it had while acting."""
    cfg = TrainConfig(seq_len=5, n_step=2, eps_base=0.0, num_actors=1, max_episode_steps=23, net=TINY, seed=3)
    torch.manual_seed(0)
    actor = RolloutActor(cfg, 0)
    inst_a = random_instance(np.random.default_rng(5), 8, 6, 0.1)
    inst_b = random_instance(np.random.default_rng(6), 8, 2, 0.1)
    ep_a, _ = actor.run_episode((6, 8), inst_a)
    ep_b, _ = actor.run_episode((2, 8), inst_b)
    assert ep_a.length > 5 and ep_b.length > 5
    rep = SequenceReplay(capacity=1000, seq_len=5, n_step=2, gamma=0.99)
    rep.add(ep_a)
    rep.add(ep_b)

    def acting_q(inst, ep):
        policy = DHCPolicy(actor.net)
        world = World(inst, 23)
        hidden = policy.initial_hidden(world.num_agents)
        qs = []
        while True:
            out = policy.step(world.observe(), world.positions, hidden)
            qs.append(out.q_values[ep.learner])
            if world.finished:
                return np.array(qs)
            hidden = out.hidden
            world.step(out.actions)

    q_ref = {6: acting_q(inst_a, ep_a), 2: acting_q(inst_b, ep_b)}
    learner = Learner(cfg)
    learner.net.load_state_dict(actor.net.state_dict())
    batch = rep.sample(40)
    assert batch["agent_valid"].sum(1).min() == 2 and batch["agent_valid"].shape[1] == 6
    with torch.no_grad():
        q = learner.unroll(learner.net, learner.to_tensors(batch)).numpy()
    for i, slot in enumerate(batch["slots"]):
        s = int(rep.slot_start[slot])
        u = int(batch["step_valid"][i].sum())
        ref = q_ref[int(batch["agent_valid"][i].sum())][s : s + u]
        # Hidden states are stored as float16, so windows after the first agree to ~1e-3.
        tol = 1e-5 if s == 0 else 2e-2
        np.testing.assert_allclose(q[i, :u], ref, atol=tol)


def test_comm_skip_is_exact():
    """A batch without any neighbour gives the same Q-values with and without communication."""
    net = DHCNet(NetConfig(**TINY))
    cfg = TrainConfig(net=TINY, seq_len=4)
    learner = Learner(cfg)
    learner.net.load_state_dict(net.state_dict())
    rep = SequenceReplay(capacity=100, seq_len=4, n_step=2, gamma=0.99)
    ep = fake_episode(9, 1, 4, False)
    ep.hidden = ep.hidden[..., :32]
    rep.add(ep)
    t = learner.to_tensors(rep.sample(4))
    with torch.no_grad():
        fast = learner.unroll(learner.net, t)
        t["comm"][..., 0, 0] = True  # unchanged masks, but compute the full path by hand
        h = t["hidden"]
        full = []
        latent = torch.zeros(*t["step_valid"].shape, 1, net.config.latent_dim)
        valid = t["step_valid"][:, :, None] & t["agent_valid"][:, None, :]
        latent[valid] = learner.net.obs_encoder(t["obs"])
        for k in range(t["step_valid"].shape[1]):
            e = learner.net.recurrent(latent[:, k, 0], h[:, 0])[:, None]
            h = learner.net.communicate(e, t["comm"][:, k])
            full.append(learner.net.q_values(h[:, 0]))
    torch.testing.assert_close(fast, torch.stack(full, 1))


def test_td_targets_double_and_plain_by_hand():
    # One window, 2 loss steps, 3 unrolled steps, 2 actions.
    q_online = torch.tensor([[[0.0, 0.0], [5.0, 1.0], [0.0, 9.0]]])
    q_target = torch.tensor([[[0.0, 0.0], [2.0, 7.0], [4.0, 3.0]]])
    boot = torch.tensor([[1, 2]])
    returns = torch.tensor([[1.0, -1.0]])
    discounts = torch.tensor([[0.5, 0.0]])
    double = td_targets(q_online, q_target, boot, returns, discounts, double=True)
    plain = td_targets(q_online, q_target, boot, returns, discounts, double=False)
    torch.testing.assert_close(double, torch.tensor([[1.0 + 0.5 * 2.0, -1.0]]))  # online argmax 0 -> target 2
    torch.testing.assert_close(plain, torch.tensor([[1.0 + 0.5 * 7.0, -1.0]]))  # target max 7


def test_learning_rate_halves_at_milestones():
    learner = Learner(TrainConfig(net=TINY, lr=1e-3, lr_milestones=(10, 30), lr_decay=0.5))
    assert [learner.lr_at(s) for s in (0, 9, 10, 29, 30, 10**6)] == [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4]


def test_bf16_encoder_gives_the_float32_q_values_and_gradient_and_float32_weights():
    rep = SequenceReplay(capacity=1000, seq_len=4, n_step=2, gamma=0.99)
    for seed in range(4):
        ep = fake_episode(11, 3, 4, seed % 2 == 0, seed=seed)
        rep.add(ep)
    batch = rep.sample(8)
    qs, grads = {}, {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        learner = Learner(TrainConfig(net=TINY, seq_len=4, bf16_autocast=bf16))
        t = learner.to_tensors(batch)
        q = learner.unroll(learner.net, t)
        assert q.dtype == torch.float32
        q.square().sum().backward()
        qs[bf16] = q.detach()
        grads[bf16] = torch.cat([p.grad.flatten() for p in learner.net.parameters()])
        learner.update(batch)
        assert all(p.dtype == torch.float32 for p in learner.net.parameters())
    torch.testing.assert_close(qs[True], qs[False], atol=0.02, rtol=0.02)
    assert not torch.equal(qs[True], qs[False])  # the encoder did run in bfloat16
    cosine = float(grads[False] @ grads[True] / grads[False].norm() / grads[True].norm())
    assert cosine > 0.99, cosine


def test_bfloat16_units_are_read_from_the_cpu_flags(tmp_path):
    amx = tmp_path / "amx"
    amx.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f amx_bf16 amx_tile\n")
    epyc = tmp_path / "epyc"
    epyc.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f\n")
    assert cpu_has_bfloat16(str(amx)) is True
    assert cpu_has_bfloat16(str(epyc)) is False
    assert cpu_has_bfloat16(str(tmp_path / "missing")) is None


def test_bf16_on_a_cpu_that_would_emulate_it_is_warned_about(monkeypatch, capsys):
    monkeypatch.setattr(device, "cpu_has_bfloat16", lambda: False)
    assert warn_if_bf16_emulated(torch.device("cpu"), True)
    assert "no bfloat16 units" in capsys.readouterr().err
    assert not warn_if_bf16_emulated(torch.device("cpu"), False)
    assert not warn_if_bf16_emulated(torch.device("cuda"), True)
    monkeypatch.setattr(device, "cpu_has_bfloat16", lambda: True)
    assert not warn_if_bf16_emulated(torch.device("cpu"), True)
    monkeypatch.setattr(device, "cpu_has_bfloat16", lambda: None)
    assert not warn_if_bf16_emulated(torch.device("cpu"), True)
    assert capsys.readouterr().err == ""
