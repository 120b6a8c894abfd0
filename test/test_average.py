"""dhc-average-checkpoints: the mean of the weights, its metadata, and its refusals."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from core_helpers import SMALL_CONFIG

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.policy.network import DHCNet
from dhc_ros.training.average import main


def saved(tmp_path, name, seed, updates, config=SMALL_CONFIG):
    torch.manual_seed(seed)
    path = tmp_path / name
    save_checkpoint(path, DHCNet(config), {"updates": updates, "run_dir": "runs/x"}, optimizer={"step": 3})
    return str(path)


def test_the_output_is_the_mean_of_every_tensor(tmp_path, capsys):
    paths = [saved(tmp_path, f"{i}.pt", seed=i, updates=100 * i) for i in (1, 2, 3)]
    out = str(tmp_path / "mean.pt")
    assert main(["--out", out, *paths]) == 0
    assert "mean of 3 checkpoints" in capsys.readouterr().out
    mean = load_checkpoint(out)
    inputs = [load_checkpoint(p).net.state_dict() for p in paths]
    for key, value in mean.net.state_dict().items():
        expected = sum(s[key].double() for s in inputs) / 3
        torch.testing.assert_close(value.double(), expected, rtol=0, atol=1e-6, msg=key)
    assert mean.config == SMALL_CONFIG
    assert mean.metadata["updates"] == 300
    assert [s["updates"] for s in mean.metadata["averaged_from"]] == [100, 200, 300]
    assert "optimizer" not in torch.load(out, weights_only=True), "the output carries weights only"


def test_another_architecture_is_refused_by_name(tmp_path, capsys):
    other = dataclasses.replace(SMALL_CONFIG, hidden_dim=24)
    a = saved(tmp_path, "a.pt", seed=1, updates=1)
    b = saved(tmp_path, "b.pt", seed=2, updates=2, config=other)
    out = tmp_path / "mean.pt"
    assert main(["--out", str(out), a, b]) == 2
    err = capsys.readouterr().err
    assert "b.pt" in err and "architecture differs" in err and "hidden_dim" in err
    assert not out.exists()


def test_writing_over_an_input_is_refused(tmp_path):
    a = saved(tmp_path, "a.pt", seed=1, updates=1)
    with pytest.raises(SystemExit):
        main(["--out", a, a])
