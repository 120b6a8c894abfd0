"""dhc-eval end to end, as a user runs it: real files, a subprocess, JSON and traces read back."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dhc_ros.policy.checkpoint import save_checkpoint
from dhc_ros.policy.network import DHCNet, NetConfig
from sim_world.instances import load_npz

REPO = Path(__file__).resolve().parents[1]
TESTSETS = Path(os.environ.get("DHC_TESTSETS", REPO.parent / "shared" / "data" / "dhc_testsets"))
SETS = [TESTSETS / f"40x40_{n}agents_0.3density.npz" for n in (4, 8, 16, 32, 64)]
needs_sets = pytest.mark.skipif(not SETS[0].exists(), reason=f"shared test sets not found at {TESTSETS}")


def dhc_eval(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "dhc_ros.tools.eval", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"dhc-eval failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@needs_sets
def test_every_shared_set_lists_200_instances(tmp_path):
    out = tmp_path / "all.json"
    # A small network in the project format (its config travels inside) and a 1-step limit keep
    # this quick while still running every instance of every set.
    small = tmp_path / "small.pt"
    save_checkpoint(small, DHCNet(NetConfig(cnn_channels=8, res_blocks=1, hidden_dim=32, head_dim=8)))
    proc = dhc_eval("--checkpoint", small, "--instances", *SETS, "--max-steps", 1, "--workers", 2, "--json", out)
    data = json.loads(out.read_text())
    assert [s["agents"] for s in data["sets"]] == [4, 8, 16, 32, 64]
    for s in data["sets"]:
        assert len(s["instances"]) == 200
        assert [r["index"] for r in s["instances"]] == list(range(200))
        assert s["avg_steps"] == 1.0 and s["success_rate"] == 0.0
    assert [round(s["lower_bound"], 2) for s in data["sets"]] == [49.51, 54.38, 60.22, 64.22, 67.19]
    assert "52.33" in proc.stdout and "| 64 | 200 |" in proc.stdout


@needs_sets
def test_upstream_state_dict_evaluates_and_trace_replays(tmp_path):
    torch.manual_seed(3)
    upstream = tmp_path / "upstream.pth"
    torch.save(DHCNet().state_dict(), upstream)  # how the authors' code saves its checkpoints
    trace, replayed = tmp_path / "trace.npz", tmp_path / "replayed.npz"
    summary = tmp_path / "summary.json"
    common = ("--instances", SETS[0], "--limit", 3, "--max-steps", 20, "--workers", 1)
    dhc_eval("--checkpoint", upstream, *common, "--json", summary, "--trace", trace)
    data = json.loads(summary.read_text())
    assert len(data["instances"]) == 3 and data["policy"] == str(upstream)
    with np.load(trace) as t:
        insts = load_npz(SETS[0], 3)
        for i, inst in enumerate(insts):
            pos, act = t[f"positions_{i}"], t[f"actions_{i}"]
            assert pos.shape == (data["instances"][i]["steps"] + 1, 4, 2)
            assert act.shape == (data["instances"][i]["steps"], 4)
            assert (pos[0] == inst.starts).all()
    dhc_eval("--actions", trace, *common, "--trace", replayed)
    with np.load(trace) as a, np.load(replayed) as b:
        assert (a["escapes_0"] == 0).all()  # an authors' state_dict acts greedily, as in the paper
        assert not any(k.startswith("escapes_") for k in b.files)  # a replay chooses nothing
        for key in (k for k in a.files if not k.startswith("escapes_")):
            assert (a[key] == b[key]).all(), key


def test_wrong_shaped_state_dict_is_refused_by_name(tmp_path):
    state = DHCNet().state_dict()
    state["adv.weight"] = torch.zeros(4, 256)
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    inst = tmp_path / "one.npz"
    from sim_world.instances import random_instance, save_npz

    save_npz(inst, [random_instance(0, 10, 2, 0.2)])
    proc = dhc_eval("--checkpoint", bad, "--instances", inst, check=False)
    assert proc.returncode != 0
    assert "adv.weight" in proc.stderr and "(4, 256)" in proc.stderr and "(5, 256)" in proc.stderr


def test_recorded_actions_with_wrong_shape_are_refused(tmp_path):
    from sim_world.instances import random_instance, save_npz

    inst = tmp_path / "one.npz"
    save_npz(inst, [random_instance(0, 10, 3, 0.2)])
    rec = tmp_path / "rec.npz"
    np.savez(rec, actions_0=np.zeros((5, 2), dtype=np.int8))
    proc = dhc_eval("--actions", rec, "--instances", inst, check=False)
    assert proc.returncode != 0 and "actions_0" in proc.stderr and "(T, 3)" in proc.stderr
