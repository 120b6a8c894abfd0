"""Imitation pre-training: a tiny net learns to imitate the planner, and a run resumes exactly."""

import dataclasses
import os

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.training.average import main as average_main
from dhc_ros.training.config import ConfigError
from dhc_ros.training.demos import (
    NO_LABEL,
    InstanceSampler,
    comm_mask,
    dagger_demo,
    expert_demo,
    remember_head_on,
)
from dhc_ros.training.imitation import (
    METRIC_FIELDS,
    ImitationConfig,
    Trainer,
    imitation_accuracy,
    load_eval_sets,
    make_demo,
    parse_args,
    tick_weights,
    train_batch,
)
from dhc_ros.training.planner import plan
from dhc_ros.training.rescue import Rescue, rescue_search, with_rescues
from sim_world.collisions import tick
from sim_world.grid import ACTION_DELTAS
from sim_world.instances import make_instance
from sim_world.sensing import bfs_distances, heuristic_channels, observe
from sim_world.world import World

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


@pytest.mark.parametrize("resolve_blocks", [0, 1, 2])
def test_dagger_labels_come_from_the_planner(tmp_path, resolve_blocks):
    torch.manual_seed(0)
    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path), **TINY))
    rng = np.random.default_rng(5)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 6)
    demo, _solved, steps = dagger_demo(trainer.net, inst, rng, max_steps=30, resolve_blocks=resolve_blocks)
    assert demo is not None and demo.length == steps
    assert demo.source == "dagger"
    # the first label is the first action of a valid plan: following it never collides
    first = demo.labels[0]
    if (first != NO_LABEL).all():
        assert not tick(inst.grid, inst.starts, first, inst.goals).collided.any()


def test_a_repeated_state_is_not_planned_again(tmp_path, monkeypatch):
    from dhc_ros.training import demos
    from dhc_ros.training.planner import plan as plan_real

    torch.manual_seed(0)
    net = Trainer(ImitationConfig(run_dir=str(tmp_path), **TINY)).net
    with torch.no_grad():  # a policy that always stays: the state never changes
        net.adv.weight.zero_()
        net.adv.bias.copy_(torch.tensor([10.0, 0, 0, 0, 0]))
    calls = []
    monkeypatch.setattr(demos, "plan", lambda *a, **k: calls.append(1) or plan_real(*a, **k))
    rng = np.random.default_rng(5)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 4)
    demo, solved, steps = dagger_demo(net, inst, rng, max_steps=10)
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


def test_a_transposed_demo_is_the_episode_on_the_transposed_instance():
    rng = np.random.default_rng(7)
    inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 4)
    demo = expert_demo(inst, rng)
    swapped = make_instance(inst.grid.T.copy(), inst.starts[:, ::-1], inst.goals[:, ::-1], "transposed")
    t = demo.transposed()
    heur = heuristic_channels(bfs_distances(swapped.grid, swapped.goals))
    pos = swapped.starts.copy()
    # what the agents see there, whom they talk to, and the moves that take them to their goals
    for k in range(demo.length):
        np.testing.assert_array_equal(t.obs[k], observe(swapped.grid, pos, heur).astype(np.uint8))
        np.testing.assert_array_equal(t.comm[k], comm_mask(pos))
        result = tick(swapped.grid, pos, t.labels[k], swapped.goals)
        assert not result.collided.any()
        pos = result.positions
    np.testing.assert_array_equal(pos, swapped.goals)
    assert (demo.labels > 0).any() and (t.labels != demo.labels).any()
    np.testing.assert_array_equal(t.returns, demo.returns)


def test_transposing_keeps_missing_labels_and_twice_is_the_identity():
    demo = held_out(1)[0]
    labels = demo.labels.copy()
    labels[0, 0] = NO_LABEL
    demo = dataclasses.replace(demo, labels=labels, chosen=demo.labels.copy())
    t = demo.transposed()
    assert t.labels[0, 0] == NO_LABEL
    np.testing.assert_array_equal(t.differed_mask(), demo.differed_mask())
    back = t.transposed()
    for field in ("obs", "labels", "chosen", "comm"):
        np.testing.assert_array_equal(getattr(back, field), getattr(demo, field))


def test_batches_are_drawn_in_both_orientations_with_augment_transpose(tmp_path):
    demo = held_out(1)[0]
    for augment, orientations in ((0, 1), (1, 2)):
        trainer = Trainer(ImitationConfig(run_dir=str(tmp_path / str(augment)), augment_transpose=augment, **TINY))
        trainer.buffer.clear()
        trainer.buffer.append(demo)
        seen = {d.labels.tobytes() for _ in range(20) for d in trainer.sample_batch()}
        assert len(seen) == orientations


def test_dagger_marks_the_agents_that_pushed_into_another():
    inst = corridor_head_on()
    demo, solved, steps = dagger_demo(HeuristicPusher(), inst, np.random.default_rng(0), max_steps=6)
    assert not solved and steps == 6
    # tick 0: both step towards each other, agent 0 wins the free cell (lower index): no agent was
    # in the loser's way. From tick 1 on they push head-on, and every later state is a blocked one.
    assert not demo.blocked[:2].any()
    assert demo.blocked[2:].all()
    assert not expert_demo(inst, np.random.default_rng(0)).blocked_mask().any()


def play_with(net, inst, forced, max_steps):
    """The greedy stand-in from the start, one agent-tick forced: (solved, ticks), via the world."""
    world, hidden = World(inst, max_steps), net.initial_hidden(inst.num_agents)
    while not world.finished:
        q, hidden = net(torch.from_numpy(world.observe()), hidden, None)
        act = q.numpy().argmax(1)
        if world.tick == forced.tick:
            act[forced.agent] = forced.action
        world.step(act)
    return world.solved, world.tick


NO_FORCE = Rescue(tick=-1, agent=0, action=0, steps=0)


def test_a_rescue_is_an_action_after_which_the_greedy_policy_solves_the_episode():
    inst = corridor_head_on()
    assert play_with(HeuristicPusher(), inst, NO_FORCE, 12) == (False, 12)
    rescues = rescue_search(HeuristicPusher(), inst, max_steps=12)
    assert rescues, "stepping into the lane lets the other agent pass"
    for r in rescues:
        assert play_with(HeuristicPusher(), inst, r, 12) == (True, r.steps)
    # agent 0 won the contested cell at tick 0, so it was first refused at tick 1
    assert all(r.tick >= 1 for r in rescues if r.agent == 0)
    early = rescue_search(HeuristicPusher(), inst, max_steps=12, before=3)
    assert early and all(r.tick < 3 for r in early)


def test_an_episode_the_greedy_policy_solves_has_no_rescue():
    grid = np.zeros((3, 7), dtype=np.uint8)
    inst = make_instance(grid, [[0, 0], [2, 6]], [[0, 6], [2, 0]], "open")
    assert play_with(HeuristicPusher(), inst, NO_FORCE, 20)[0]
    assert rescue_search(HeuristicPusher(), inst, max_steps=20) == []


def test_rescues_relabel_their_agent_ticks_and_are_weighted(tmp_path):
    inst = corridor_head_on()
    demo, solved, _ = dagger_demo(HeuristicPusher(), inst, np.random.default_rng(0), max_steps=12)
    assert not solved
    rescues = rescue_search(HeuristicPusher(), inst, max_steps=12, before=demo.length)
    out = with_rescues(demo, rescues)
    assert out.rescued_mask().sum() == len({(r.tick, r.agent) for r in rescues}) > 0
    for r in rescues:
        assert out.labels[r.tick, r.agent] == r.action
    untouched = ~out.rescued_mask()
    np.testing.assert_array_equal(out.labels[untouched], demo.labels[untouched])
    assert not demo.rescued_mask().any()  # the original is left as it was
    config = ImitationConfig(run_dir=str(tmp_path), rescued_weight=6.0, **TINY)
    np.testing.assert_array_equal(tick_weights(out, config), np.where(out.rescued, 6.0, 1.0))


def test_failed_dagger_rollouts_are_searched_for_rescues_when_asked(tmp_path):
    config = ImitationConfig(
        run_dir=str(tmp_path), rescue_share=1.0, rescue_candidates=1, dagger_epsilon=0.0, dagger_max_steps=40, **TINY
    )
    net = Trainer(config).net
    rng = np.random.default_rng(3)
    made = (make_demo(net, config, rng, 3, dagger_share=1.0) for _ in range(4))
    failed = next(demo for demo, solved, _ in made if demo is not None and not solved)  # an untrained net fails
    assert failed.rescued is not None and failed.rescued.shape == failed.labels.shape
    with pytest.raises(ConfigError, match="dagger_epsilon"):
        ImitationConfig(run_dir=str(tmp_path), rescue_share=0.5, dagger_epsilon=0.02)


def test_every_tick_of_a_failed_dagger_rollout_takes_the_failed_weight(tmp_path):
    config = ImitationConfig(run_dir=str(tmp_path), failed_weight=3.0, dagger_max_steps=30, **TINY)
    net = Trainer(config).net
    rng = np.random.default_rng(3)
    made = [make_demo(net, config, rng, 3, dagger_share=1.0) for _ in range(4)]
    failed = next(demo for demo, solved, _ in made if demo is not None and not solved)  # an untrained net fails
    assert failed.failed and failed.failed_mask().all()
    np.testing.assert_array_equal(tick_weights(failed, config), np.full(failed.labels.shape, 3.0))
    expert, _, _ = make_demo(net, config, rng, 3, dagger_share=0.0)
    assert not expert.failed and not expert.failed_mask().any()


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
    demo, _, _ = dagger_demo(script, inst, np.random.default_rng(0), max_steps=12, resolve_blocks=2, rule_memory=memory)
    after_block, after_staying = demo.labels[2], demo.labels[3]
    assert after_block.tolist() == [4, 2]  # the rule: 0 goes on right, 1 steps down into the lane
    if memory:
        assert after_staying.tolist() == [4, 2]  # still the rule's order
    else:
        assert after_staying[1] == 3 and after_staying[0] != 4  # the default order: 1 goes first


@pytest.mark.parametrize("keep_order", [False, True])
def test_a_remembered_pair_keeps_its_order_at_a_later_block_only_under_rule_3(keep_order):
    # tick 3: 0 pushed down into 1, so 0 goes first. Tick 5: they meet again round a corner, now
    # 1 pushes down: rule 2 hands 1 the way, rule 3 keeps 0 first (and remembers it longer).
    memory = remember_head_on({}, [(0, 1)], 3, 16, keep_order)
    assert memory == {(0, 1): 19}
    memory = remember_head_on(memory, [(1, 0)], 5, 16, keep_order)
    assert memory == ({(0, 1): 21} if keep_order else {(1, 0): 21})
    # once forgotten, the rule decides again; other pairs are untouched
    memory = remember_head_on({(0, 1): 8, (2, 3): 30}, [(1, 0)], 8, 16, keep_order)
    assert memory == {(1, 0): 24, (2, 3): 30}


@pytest.mark.parametrize("rule", [2, 3])
def test_rule_3_labels_a_single_block_as_rule_2_does(rule):
    inst = corridor_head_on()
    demo, _, _ = dagger_demo(
        Scripted([[4, 3], [4, 3]]), inst, np.random.default_rng(0), max_steps=12, resolve_blocks=rule, rule_memory=4
    )
    assert demo.labels[2].tolist() == [4, 2] and demo.labels[3].tolist() == [4, 2]


def detour_instance():
    # one agent at (1, 1), goal (1, 5) in an open 3 x 7 grid: four moves right
    return make_instance(np.zeros((3, 7), dtype=np.uint8), [[1, 1]], [[1, 5]], "open")


@pytest.mark.parametrize("keep", [False, True])
def test_a_detour_and_waiting_are_corrected_when_free_moves_are_kept(keep):
    # up first is a detour of 2 (up, then down again later); then it stays, each tick 1 more
    demo, _, _ = dagger_demo(Scripted([[1]]), detour_instance(), np.random.default_rng(0), keep_free_moves=keep)
    assert (demo.labels[:, 0] > 0).all()  # never told to stay
    assert demo.labels[0, 0] == 4
    assert (demo.tolerated is not None) == keep
    assert not demo.tolerated_mask().any()


def test_an_equally_short_move_is_kept_and_a_refused_push_is_corrected():
    # agent 0 at (1, 1) to (2, 3): down first and right first are equally short. Agent 1 parks on (0, 1).
    inst = make_instance(np.zeros((3, 7), dtype=np.uint8), [[1, 1], [0, 1]], [[2, 3], [0, 1]], "open")
    planned, _, _ = dagger_demo(Scripted([]), inst, np.random.default_rng(0), max_steps=8)
    other = {2: 4, 4: 2}[int(planned.labels[0, 0])]
    demo, _, _ = dagger_demo(Scripted([[other, 0]]), inst, np.random.default_rng(0), keep_free_moves=True)
    assert demo.labels[0].tolist() == [other, 0] and demo.tolerated[0].all()
    # agent 0 pushes up into agent 1, is refused and loses a tick: corrected
    demo, _, _ = dagger_demo(Scripted([[1, 0]]), inst, np.random.default_rng(0), keep_free_moves=True)
    assert demo.blocked[1, 0] and demo.labels[0].tolist() == planned.labels[0].tolist()
    assert not demo.tolerated[0].any()


def test_with_repaired_plans_an_agent_that_follows_its_labels_keeps_its_plan():
    # agent 0 crosses an open 4 x 7 grid (many equally short paths) and obeys; agent 1 should go
    # right along row 3 and stands still instead, so every tick is replanned
    inst = make_instance(np.zeros((4, 7), dtype=np.uint8), [[0, 1], [3, 0]], [[2, 5], [3, 3]], "open")
    planned = plan(inst.grid, inst.starts, inst.goals).actions[:, 0]
    script = Scripted([[int(a), 0] for a in planned])
    demo, solved, _ = dagger_demo(script, inst, np.random.default_rng(0), max_steps=8, repair_plans=True)
    assert demo.labels[:6, 0].tolist() == planned.tolist()
    assert (demo.labels[:6, 1] == 4).all()  # agent 1 is always told to get going
    assert not solved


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
    demo, _, _ = dagger_demo(script, inst, np.random.default_rng(0), max_steps=5)
    assert demo.returned[:, 0].tolist() == marked
    assert not demo.returned[:, 1].any()
    assert not demo.blocked.any()
    assert not expert_demo(inst, np.random.default_rng(0)).returned_mask().any()


@pytest.mark.parametrize(
    ("moves", "cycle_ticks", "steps"),
    [
        ([4, 3] * 20, 4, 5),  # a swing between cols 1 and 2: positions repeat with period 2 from tick 2 on
        ([4, 3] * 20, 0, 30),  # without the cut it swings to the tick limit
        ([4, 4, 0], 4, 6),  # two steps, then standing still: period 1 from tick 2 on
        ([4, 4, 4, 4], 2, 4),  # walks onto its goal: no cycle, solved
    ],
)
def test_dagger_rollout_ends_once_the_joint_positions_cycle(moves, cycle_ticks, steps):
    grid = np.zeros((3, 7), dtype=np.uint8)
    inst = make_instance(grid, [[1, 1], [0, 6]], [[1, 5], [0, 6]], "open")
    demo, solved, ran = dagger_demo(
        Scripted([[m, 0] for m in moves]), inst, np.random.default_rng(0), max_steps=30, cycle_ticks=cycle_ticks
    )
    assert ran == steps and demo.length == steps
    assert solved == (moves == [4, 4, 4, 4])
    assert (demo.labels[:, 0] != NO_LABEL).all()  # the cycle's own states keep their labels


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


def test_wait_and_step_aside_masks_follow_the_goal_and_the_label():
    rng = np.random.default_rng(5)
    on_goal = np.zeros(1, dtype=bool)
    while not on_goal.any():  # until some agent arrives before the others
        inst = InstanceSampler(sizes=(10,), size_weights=(1,)).sample(rng, 6)
        demo = expert_demo(inst, rng)
        if demo is None:
            continue
        pos = plan_positions(inst, demo)
        on_goal = (pos == inst.goals[None]).all(axis=2)
    np.testing.assert_array_equal(demo.step_aside_mask(), on_goal & (demo.labels > 0))
    demo.labels[:] = 0
    np.testing.assert_array_equal(demo.wait_mask(), ~on_goal)
    assert not demo.step_aside_mask().any()
    demo.labels[:] = 3
    np.testing.assert_array_equal(demo.step_aside_mask(), on_goal)


def test_marked_ticks_are_weighted_and_counted(tmp_path):
    torch.manual_seed(0)
    config = ImitationConfig(
        run_dir=str(tmp_path),
        wait_weight=4.0,
        returned_weight=2.0,
        step_aside_weight=3.0,
        differed_weight=5.0,
        step_per_batch=1,
        **TINY,
    )
    net = Trainer(config).net
    demo = held_out(1)[0]
    demo.labels[: demo.length - 1 : 2, 0] = 0  # agent 0 told to wait at every other tick before its goal
    demo.returned = np.zeros(demo.labels.shape, dtype=bool)
    demo.returned[::4, 0] = True
    t, i = np.argwhere(~demo.off_goal())[0]
    demo.labels[t, i] = 2  # an agent on its goal told to make way
    waits = demo.wait_mask()
    assert waits[:, 0].sum() > 0 and (waits & demo.returned).any()
    ce = per_tick_cross_entropy(net, demo)
    w = np.ones(demo.labels.shape)
    w[demo.returned] = 2.0
    w[waits] = 4.0
    w[demo.step_aside_mask()] = 3.0
    assert demo.step_aside_mask().any()
    demo.chosen = demo.labels.copy()
    demo.chosen[1, :] = (demo.labels[1, :] + 1) % 5  # tick 1: every agent chose otherwise
    w[1, :] = np.maximum(w[1, :], 5.0)
    stats = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)
    assert stats["ce"] == pytest.approx(float((ce * w).sum() / w.sum()), rel=1e-4)
    assert stats["wait_count"] == int(waits.sum())
    assert stats["step_aside_count"] == int(demo.step_aside_mask().sum())
    assert stats["differed_count"] == demo.num_agents


def test_detour_ticks_are_the_planners_moves_that_give_way_and_are_weighted(tmp_path):
    rng = np.random.default_rng(0)
    assert not expert_demo(detour_instance(), rng).detour_mask().any()  # alone: every move shortens the way
    inst = corridor_head_on()
    demo = expert_demo(inst, rng)
    detour = demo.detour_mask()
    assert detour.any()
    dist = bfs_distances(inst.grid, inst.goals)
    moves = ACTION_DELTAS[demo.labels]
    pos = plan_positions(inst, demo)
    for t, i in np.argwhere(demo.labels > 0):
        before, after = dist[i][tuple(pos[t, i])], dist[i][tuple(pos[t, i] + moves[t, i])]
        assert detour[t, i] == (after >= before)
    torch.manual_seed(0)
    config = ImitationConfig(run_dir=str(tmp_path), detour_weight=6.0, step_per_batch=1, **TINY)
    net = Trainer(config).net
    w = np.where(detour, 6.0, 1.0)
    stats = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)
    assert stats["ce"] == pytest.approx(float((per_tick_cross_entropy(net, demo) * w).sum() / w.sum()), rel=1e-4)
    assert stats["detour_count"] == int(detour.sum())
    demo.labels[:] = 0
    assert not demo.detour_mask().any()  # waiting is not a detour


def test_communication_dropout_leaves_messages_out_of_the_training_rounds(tmp_path):
    demo = held_out(1)[0]
    ce = {}
    for p in (0.0, 0.5, 1 - 1e-9):  # the last keeps no message: float32 uniforms stay below 1 - 2**-24
        torch.manual_seed(0)
        config = ImitationConfig(run_dir=str(tmp_path / str(p)), comm_dropout=p, step_per_batch=1, **TINY)
        net = Trainer(config).net
        ce[p] = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)["ce"]
    alone = dataclasses.replace(demo, comm=np.repeat(np.eye(demo.num_agents, dtype=bool)[None], demo.length, axis=0))
    assert demo.comm.sum() > alone.comm.sum()  # the agents of the demo do talk
    assert ce[1 - 1e-9] == pytest.approx(float(per_tick_cross_entropy(net, alone).mean()), rel=1e-4)
    assert ce[0.5] != pytest.approx(ce[0.0], rel=1e-6)
    with pytest.raises(ConfigError, match="comm_dropout"):
        ImitationConfig(run_dir=str(tmp_path), comm_dropout=1.0)


def test_the_push_again_term_names_the_blocked_move_and_only_where_the_label_is_another(tmp_path):
    demo, _, _ = dagger_demo(HeuristicPusher(), corridor_head_on(), np.random.default_rng(0), max_steps=6)
    again = demo.pushed_again()
    before = np.concatenate([np.full((1, 2), NO_LABEL), demo.chosen[:-1]])
    expected = demo.blocked & (demo.labels != before)
    assert expected.any()
    np.testing.assert_array_equal(again != NO_LABEL, expected)
    np.testing.assert_array_equal(again[expected], before[expected])
    assert (expert_demo(corridor_head_on(), np.random.default_rng(0)).pushed_again() == NO_LABEL).all()
    grads, stats = {}, {}
    for weight in (0.0, 2.0, 4.0):
        torch.manual_seed(0)
        config = ImitationConfig(
            run_dir=str(tmp_path / str(weight)), push_again_weight=weight, dagger_epsilon=0.0, step_per_batch=1, **TINY
        )
        net = Trainer(config).net
        stats[weight] = train_batch(net, torch.optim.SGD(net.parameters(), lr=0.0), [demo], config)
        grads[weight] = torch.cat([p.grad.flatten() for p in net.parameters()])
    h, hits = net.initial_hidden(2), 0
    with torch.no_grad():
        for t in range(demo.length):
            q, h = net(torch.from_numpy(demo.obs[t].astype(np.float32)), h, torch.from_numpy(demo.comm[t]))
            hits += int(((q.argmax(-1).numpy() == again[t]) & expected[t]).sum())
    assert stats[4.0]["push_count"] == int(expected.sum()) and stats[4.0]["push_again"] == hits
    assert stats[2.0]["ce"] == pytest.approx(stats[0.0]["ce"])  # an extra term, not a reweighting
    extra = grads[2.0] - grads[0.0]
    assert extra.abs().max() > 1e-6
    torch.testing.assert_close(grads[4.0] - grads[0.0], 2 * extra, rtol=1e-3, atol=1e-6)
    with pytest.raises(ConfigError, match="dagger_epsilon"):
        ImitationConfig(run_dir=str(tmp_path), push_again_weight=1.0, dagger_epsilon=0.1)


def test_the_blocked_memory_head_learns_the_refused_move_and_stays_out_of_the_shipped_weights(tmp_path):
    demo, _, _ = dagger_demo(HeuristicPusher(), corridor_head_on(), np.random.default_rng(0), max_steps=6)
    moved = demo.blocked_move()
    before = np.concatenate([np.zeros((1, 2), dtype=np.int64), demo.chosen[:-1]])
    np.testing.assert_array_equal(moved, np.where(demo.blocked, before, 0))
    assert (moved > 0).any() and (moved == 0).any()
    assert (expert_demo(corridor_head_on(), np.random.default_rng(0)).blocked_move() == NO_LABEL).all()
    grads, stats = {}, {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        config = ImitationConfig(
            run_dir=str(tmp_path / str(weight)),
            blocked_memory_weight=weight,
            dagger_epsilon=0.0,
            step_per_batch=1,
            **TINY,
        )
        trainer = Trainer(config)
        assert (trainer.memory is None) == (weight == 0)
        stats[weight] = train_batch(
            trainer.net, torch.optim.SGD(trainer.net.parameters(), lr=0.0), [demo], config, trainer.memory
        )
        grads[weight] = torch.cat([p.grad.flatten() for p in trainer.net.parameters()])
    assert stats[1.0]["ce"] == pytest.approx(stats[0.0]["ce"])  # an extra term, not a reweighting
    assert (grads[1.0] - grads[0.0]).abs().max() > 1e-6  # it reaches the encoder and the GRU
    assert stats[1.0]["memory_pos_count"] == int((moved > 0).sum())
    assert stats[1.0]["memory_neg_count"] == int((moved == 0).sum())
    config = ImitationConfig(
        run_dir=str(tmp_path / "learn"),
        blocked_memory_weight=1.0,
        dagger_epsilon=0.0,
        step_per_batch=1,
        **{**TINY, "lr": 1e-2},
    )
    trainer = Trainer(config)
    for _ in range(80):
        last = train_batch(trainer.net, trainer.opt, [demo], config, trainer.memory)
    assert last["memory_pos_correct"] == last["memory_pos_count"]
    assert last["memory_neg_correct"] == last["memory_neg_count"]
    trainer.save(trainer.latest_path)
    resumed = Trainer(config, resume=True)
    for k, v in trainer.memory[0].state_dict().items():
        assert torch.equal(v, resumed.memory[0].state_dict()[k]), k
    assert resumed.memory[1].state_dict()["state"][0]["step"] == trainer.memory[1].state_dict()["state"][0]["step"]
    snap = load_checkpoint(trainer.snapshot())
    assert snap.net.state_dict().keys() == trainer.net.state_dict().keys()
    with pytest.raises(ConfigError, match="dagger_epsilon"):
        ImitationConfig(run_dir=str(tmp_path), blocked_memory_weight=1.0, dagger_epsilon=0.1)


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
    from dhc_ros.training import learner

    monkeypatch.setattr(learner, "cpu_has_bfloat16", lambda: False)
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


def test_snapshots_are_kept_and_average(tmp_path):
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
    out = tmp_path / "mean.pt"
    assert average_main(["--out", str(out), *paths]) == 0
    assert load_checkpoint(out).metadata["updates"] == final


def test_agents_min_leaves_out_the_small_teams_where_the_map_has_room():
    rng = np.random.default_rng(0)
    big = InstanceSampler(sizes=(40,), size_weights=(1,), min_agents=12)
    counts = [big.sample(rng, 20).num_agents for _ in range(30)]
    assert min(counts) >= 12 and max(counts) <= 20
    small = InstanceSampler(sizes=(10,), size_weights=(1,), min_agents=12)  # room for 8 at most
    assert all(small.sample(rng, 20).num_agents == 8 for _ in range(5))
    assert ImitationConfig(agents_min=12).instance_sampler().min_agents == 12
    with pytest.raises(ValueError, match="agents_min"):
        ImitationConfig(agents_min=0)


def test_the_weight_average_follows_polyak_averaging(tmp_path):
    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path), ema_decay=0.5, **TINY))
    start = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    assert all(torch.equal(a, start[k]) for k, a in trainer.ema.state_dict().items()), "starts at the weights"
    with torch.no_grad():
        for p in trainer.net.parameters():
            p.add_(1.0)
    trainer.update_ema(1)  # halfway to the new weights
    trainer.update_ema(2)  # two steps at once: 1 - 0.5**2 of the rest of the way
    for k, e in trainer.ema.state_dict().items():
        if e.is_floating_point() and k in dict(trainer.net.named_parameters()):
            torch.testing.assert_close(e, start[k] + 0.5 + 0.75 * 0.5)
    with pytest.raises(ValueError, match="ema_decay must be in"):
        ImitationConfig(run_dir=str(tmp_path), ema_decay=1.0)


def test_snapshots_hold_the_weight_average_and_a_resume_restores_it(tmp_path):
    run = tmp_path / "run"
    config = ImitationConfig(run_dir=str(run), max_updates=6, snapshot_seconds=1e-9, ema_decay=0.9, **TINY)
    trainer = Trainer(config)
    trainer.run(eval_sets={})
    last = sorted(os.listdir(run / "snapshots"))[-1]
    snap = load_checkpoint(run / "snapshots" / last)
    assert snap.metadata["weights"] == "exponential moving average, decay 0.9"
    assert "weights" not in load_checkpoint(run / "latest.pt").metadata, "latest.pt's main weights are the trained ones"
    ema, net = trainer.ema.state_dict(), trainer.net.state_dict()
    assert all(torch.equal(v, ema[k]) for k, v in snap.net.state_dict().items())
    assert not all(torch.equal(v, net[k]) for k, v in snap.net.state_dict().items()), "not the trained weights"
    again, _ = parse_args(["--resume", str(run)])
    resumed = Trainer(again, resume=True)
    assert all(torch.equal(v, ema[k]) for k, v in resumed.ema.state_dict().items())
    assert all(torch.equal(v, net[k]) for k, v in resumed.net.state_dict().items())


def test_ray_workers_make_the_demonstrations(tmp_path):
    """With workers, planning and DAgger rollouts happen in Ray actors driven by current weights."""
    settings = {**TINY, "dagger_start": -1, "dagger_ramp_updates": 1, "dagger_frac": 0.5, "worker_ticks": 400}
    config = ImitationConfig(run_dir=str(tmp_path / "run"), max_updates=25, workers=1, **settings)
    trainer = Trainer(config)
    trainer.run(eval_sets={})
    assert trainer.counters["update"] >= 25
    assert trainer.counters["episodes"] > 0 and trainer.generated > 0
    assert trainer.dagger_results, "no DAgger rollout came back from the worker"
    assert not trainer.workers and not trainer.pending  # actors gone with the run
    import ray

    assert not ray.is_initialized()


def test_sigterm_while_waiting_for_a_worker_saves_and_returns(tmp_path):
    """A worker's batch can take minutes; SIGTERM must not wait for it (nor kill the run unsaved)."""
    import signal
    import threading

    settings = {**TINY, "worker_ticks": 10**9}  # the worker's first batch never comes
    trainer = Trainer(ImitationConfig(run_dir=str(tmp_path / "run"), workers=1, **settings))
    before = signal.getsignal(signal.SIGTERM)
    threading.Timer(8.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    trainer.run(eval_sets={})
    assert trainer.stop_requested and trainer.counters["update"] == 0
    assert os.path.isfile(tmp_path / "run" / "latest.pt")
    assert signal.getsignal(signal.SIGTERM) == before  # not ours, nor the one ray.init left


def test_validation_instances_are_generated_not_the_test_sets(tmp_path):
    config = ImitationConfig(run_dir=str(tmp_path), eval_sets="4,8", eval_instances=3)
    a, b = load_eval_sets(config), load_eval_sets(config)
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
    other, _ = parse_args(["--resume", str(tmp_path / "a"), "--eval-dir", "/some/test/sets"])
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
    for name in (
        "imitation_cpu.yaml",
        "imitation_gpu.yaml",
        "imitation_local.yaml",
        "imitation_local_scratch.yaml",
        "imitation_local_dagger.yaml",
    ):
        config, _ = parse_args(["--config", os.path.join(root, "config", name)])
        assert config.workers >= 1 and config.eval_dir == "", name


def test_an_unknown_block_rule_is_refused_by_name(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--dagger-resolve-blocks", "4"])
    assert "dagger_resolve_blocks must be 0, 1, 2 or 3, got 4" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--dagger-keep-free-moves", "2"])
    assert "dagger_keep_free_moves must be 0 or 1, got 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--dagger-repair-plans", "-1"])
    assert "dagger_repair_plans must be 0 or 1, got -1" in capsys.readouterr().err
