"""dhc-swap-checkpoint against real agent processes: a good file is accepted, a bad one refused by name."""

import os
import signal
import subprocess
import sys
import time

import torch

from dhc_ros.policy.checkpoint import load_checkpoint, save_checkpoint
from dhc_ros.policy.loader import default_checkpoint
from dhc_ros.policy.network import DHCNet


def swap(path, agents="0-1", timeout=30):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "dhc_ros.tools.swap_checkpoint",
            str(path),
            "--agents",
            agents,
            "--timeout",
            str(timeout),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_swap_accepts_good_and_refuses_bad(tmp_path):
    # The agents run the shipped model (every command's default); a swap must keep its architecture.
    shipped = load_checkpoint(default_checkpoint()).config
    good = tmp_path / "good.pt"
    save_checkpoint(good, DHCNet(shipped))
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, DHCNet(shipped))
    payload = torch.load(bad, weights_only=True)
    del payload["state_dict"]["state.bias"]
    torch.save(payload, bad)
    agents = subprocess.Popen(
        [sys.executable, "-m", "dhc_ros.agent.node", "--ids", "0-1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        accepted = swap(good)
        assert accepted.returncode == 0, accepted.stdout + accepted.stderr
        assert accepted.stdout.count("accepted") == 2
        refused = swap(bad)
        assert refused.returncode == 1
        assert refused.stdout.count("refused") == 2 and "state.bias" in refused.stdout
        absent = swap(good, agents="7", timeout=2)
        assert absent.returncode == 1 and "no answer" in absent.stdout
    finally:
        os.killpg(agents.pid, signal.SIGTERM)
        deadline = time.monotonic() + 20
        while agents.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        if agents.poll() is None:
            os.killpg(agents.pid, signal.SIGKILL)
        agents.wait()
