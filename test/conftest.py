"""Shared fixtures. ROS tests run in a domain of their own and discover only on loopback.

The variables are set when pytest imports this file, before any test module can import
rclpy, so nothing in this run can reach another run's (or a user's) graph. The domain is
claimed with a lock (dhc_msgs_py.ros_env), so parallel pytest runs get different ids.
"""

from __future__ import annotations

import os

import pytest

from dhc_msgs_py.ros_env import DOMAIN_ENV, RANGE_ENV, claim_free_domain, setup_ros_env

os.environ[RANGE_ENV] = "LOCALHOST"
os.environ[DOMAIN_ENV] = str(claim_free_domain())
setup_ros_env()  # the rest of the environment every tool sets (the Fast DDS profile)
# Two cores shared by everyone: torch's intra-op threads spin against each other and other
# processes (a batched 6-agent episode took 118 s with 2 threads under load, 4.6 s with 1).
# Set before any test imports torch; child processes inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Hundreds of single-agent forward passes: thread start-up would dominate on two shared cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def ros_domain() -> int:
    """This test run's ROS_DOMAIN_ID (exported to every child process)."""
    return int(os.environ[DOMAIN_ENV])


@pytest.fixture
def ros_context():
    """An rclpy context of this test's own, shut down afterwards (tests never share a graph state)."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.fixture
def saved_instances(tmp_path):
    """`make(n_agents, count, size, seed)` -> (path, instances): random instances written with save_npz
    and read back with load_npz, as a user's test set would be."""
    import numpy as np

    from sim_world.instances import load_npz, random_instance, save_npz

    def make(n_agents: int, count: int = 2, size: int = 20, seed: int = 0, density: float = 0.3):
        rng = np.random.default_rng(seed)
        insts = [random_instance(rng, size, n_agents, density) for _ in range(count)]
        path = tmp_path / f"set_{n_agents}a_{size}_{seed}.npz"
        save_npz(path, insts)
        return str(path), load_npz(path)

    return make
