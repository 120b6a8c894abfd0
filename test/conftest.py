"""Shared fixtures. ROS tests run in a domain of their own and discover only on loopback.

The variables are set when pytest imports this file, before any test module can import
rclpy, so nothing in this run can reach another run's (or a user's) graph. The domain is
claimed with a lock (dhc_ros.ros_env), so parallel pytest runs get different ids.
"""

from __future__ import annotations

import os

import pytest

from dhc_ros.ros_env import DOMAIN_ENV, RANGE_ENV, claim_free_domain

os.environ[RANGE_ENV] = "LOCALHOST"
os.environ[DOMAIN_ENV] = str(claim_free_domain())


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
