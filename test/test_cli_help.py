"""Every installed command answers `--help`: the first thing a new user types.

The list comes from setup.py's console_scripts, so a new command is covered the day it is added.
Each runs as the user runs it, in a process of its own, with its entry point's `main`.
"""

from __future__ import annotations

import ast
import concurrent.futures
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def console_scripts() -> dict[str, str]:
    """name -> "module:function", read from setup.py without running it."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    entries = [ast.literal_eval(e) for e in value.elts]
                    return {n.strip(): t.strip() for n, t in (e.split("=") for e in entries)}
    raise AssertionError("setup.py: no console_scripts entry")


def run_command(name: str, target: str, *args: str) -> subprocess.CompletedProcess:
    module, function = target.split(":")
    code = f"import sys; sys.argv[0] = {name!r}; from {module} import {function}; sys.exit({function}())"
    return subprocess.run(
        [sys.executable, "-c", code, *args], check=False, capture_output=True, text=True, timeout=120, cwd=ROOT
    )


@pytest.fixture(scope="module")
def helps() -> dict[str, subprocess.CompletedProcess]:
    scripts = console_scripts()
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        futures = {name: pool.submit(run_command, name, target, "--help") for name, target in scripts.items()}
    return {name: f.result() for name, f in futures.items()}


def test_setup_lists_the_commands_the_readme_uses(helps):
    for name in ("dhc-launch", "dhc-world", "dhc-agent", "dhc-eval", "dhc-train", "dhc-imitate", "dhc-echo"):
        assert name in helps


def test_every_command_prints_its_usage_and_exits_0(helps):
    for name, proc in helps.items():
        assert proc.returncode == 0, f"{name} --help: rc {proc.returncode}\n{proc.stderr[-2000:]}"
        assert proc.stdout.startswith(f"usage: {name}"), f"{name} --help printed {proc.stdout[:200]!r}"


def test_the_nodes_list_their_ros_parameters_with_defaults(helps):
    world = helps["dhc-world"].stdout
    for line in ("-p instances:=''", "-p max_steps:=256", "-p observers:=0", "-p recorder:=false"):
        assert line in world
    agent = helps["dhc-agent"].stdout
    for line in ("-p agent_id:=-1", "-p checkpoint:=''", "-p msg_timeout:=2.0"):
        assert line in agent


def test_a_help_text_with_a_percent_sign_is_printed_literally(helps):
    # dhc-imitate's flags say "about 6% of ..."; argparse once read that as a format and crashed.
    assert "6% of" in " ".join(helps["dhc-imitate"].stdout.split())


def test_the_world_refuses_an_argument_it_does_not_know():
    proc = run_command("dhc-world", console_scripts()["dhc-world"], "--instance", "x.npz")
    assert proc.returncode == 2
    assert "unrecognized arguments: --instance" in proc.stderr
