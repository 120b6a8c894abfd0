"""The project installs as a ROS 2 Python package and runs from the install alone.

A wheel is built from the checkout's files (copied first, so the checkout gets no build/
folder), installed into a fresh venv with `--no-deps`; the venv reaches the already
installed dependencies (torch, the ROS wheels) through a `.pth` line placed after its own
site-packages, so nothing is downloaded. `dhc-eval` and `dhc-launch` then run from a folder
outside the checkout on the shipped model, which must come from the venv's
`share/dhc_ros/models`, with `dhc_ros` imported from the venv, never from the checkout.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def requirement_sections() -> dict[str, list[str]]:
    """requirements.txt's `# --- runtime` and `# --- test` parts, one requirement a line."""
    sections: dict[str, list[str]] = {}
    current = None
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        if line.startswith("# --- "):
            current = line[len("# --- ") :].split(":")[0].strip()
            sections[current] = []
        elif line.strip() and not line.startswith("#") and current:
            sections[current].append(line.strip())
    return sections


def setup_lists() -> dict[str, list[str]]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    found = {}
    for node in tree.body:
        target = node.targets[0] if isinstance(node, ast.Assign) else None
        if isinstance(target, ast.Name) and target.id in ("RUNTIME", "TEST"):
            found[target.id] = ast.literal_eval(node.value)
    return found


def test_install_requires_is_the_runtime_part_of_requirements():
    sections, lists = requirement_sections(), setup_lists()
    assert lists["RUNTIME"] == sections["runtime"]
    assert set(lists["TEST"]) <= set(sections["test"])
    assert not any(r.startswith("pytest") for r in lists["RUNTIME"])


def test_package_xml_declares_run_and_test_dependencies():
    root = ET.parse(ROOT / "package.xml").getroot()
    deps = {tag: {e.text for e in root.iter(tag)} for tag in ("exec_depend", "test_depend", "buildtool_depend")}
    for key in ("rclpy", "rcl_interfaces", "std_msgs", "nav_msgs", "geometry_msgs", "visualization_msgs"):
        assert key in deps["exec_depend"]
    for key in ("python3-numpy", "python3-torch", "python3-yaml", "python3-mcap-pip"):
        assert key in deps["exec_depend"]
    assert "python3-pytest" not in deps["exec_depend"], "a test tool is no run dependency"
    assert "python3-pytest" in deps["test_depend"]
    assert root.find("export/build_type").text == "ament_python"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with the project's wheel (and only it) installed: its prefix."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=False,
    )
    if listed.returncode != 0:
        pytest.skip(f"cannot list the checkout's files with git: {listed.stderr.decode()[-300:]}")
    for name in filter(None, listed.stdout.decode().split("\0")):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    wheels = tmp / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", wheels, src],
        capture_output=True,
        text=True,
        check=False,
    )
    found = sorted(wheels.glob("dhc_ros-*.whl"))
    if build.returncode != 0 or not found:
        pytest.skip(f"cannot build a wheel offline here (pip wheel exit {build.returncode}): {build.stderr[-500:]}")
    prefix = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(prefix)
    py = prefix / "bin" / "python"
    # pip of this environment installs into the new one (--python): no pip to bootstrap there.
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", found[0]],
        check=True,
    )
    site = subprocess.run(
        [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # After its own site-packages: the dependencies come from here, the project only from the wheel.
    (Path(site) / "zz_dhc_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return prefix


def _run(prefix: Path, cwd: Path, *cmd, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{prefix / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


def test_the_wheel_ships_the_model_and_the_parameter_files(installed):
    share = installed / "share" / "dhc_ros"
    for name in (
        "package.xml",
        "config/world.yaml",
        "config/agent.yaml",
        "models/dhc_default.pt",
        "models/dhc_default.npz",
    ):
        assert (share / name).is_file(), name
    assert (installed / "share/ament_index/resource_index/packages/dhc_ros").is_file()


def test_the_installed_package_imports_from_the_venv_and_finds_its_model(installed, tmp_path):
    probe = (
        "import json, dhc_ros, sim_world, dhc_msgs_py\n"
        "from dhc_ros.policy.loader import default_checkpoint\n"
        "print(json.dumps([dhc_ros.__file__, sim_world.__file__, dhc_msgs_py.__file__, default_checkpoint()]))\n"
    )
    proc = _run(installed, tmp_path, installed / "bin" / "python", "-c", probe)
    assert proc.returncode == 0, proc.stderr
    paths = json.loads(proc.stdout)
    for path in paths:
        assert Path(path).resolve().is_relative_to(installed.resolve()), f"{path} is not from the installed wheel"
    assert paths[-1].endswith("share/dhc_ros/models/dhc_default.pt")


def test_installed_dhc_eval_runs_the_shipped_model_outside_the_checkout(installed, tmp_path):
    data = installed / "share" / "dhc_ros" / "data" / "quickstart_40x40_8agents.npz"
    out = tmp_path / "eval.json"
    proc = _run(
        installed,
        tmp_path,
        installed / "bin" / "dhc-eval",
        "--instances",
        data,
        "--limit",
        "1",
        "--workers",
        "1",
        "--max-steps",
        "20",
        "--json",
        out,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads(out.read_text())
    assert Path(result["policy"]).resolve().is_relative_to(installed.resolve()), result["policy"]
    assert len(result["instances"]) == 1


def test_installed_dhc_launch_runs_a_tiny_instance_outside_the_checkout(installed, tmp_path):
    logs = tmp_path / "logs"
    cmd = [installed / "bin" / "dhc-launch", "--random-seed", "1", "--agents", "3", "--size", "10"]
    cmd += ["--max-steps", "20", "--single-process", "--log-dir", logs, "--timeout", "150"]
    proc = _run(installed, tmp_path, *cmd)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 episode(s) ran" in proc.stdout
    model = str(installed / "share" / "dhc_ros" / "models" / "dhc_default.pt")
    assert f"network: {model}" in proc.stdout, proc.stdout
    # The agents (child processes) load the installed model too.
    assert model in (logs / "agents.log").read_text()
