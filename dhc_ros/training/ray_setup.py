"""Starting Ray the one way this project allows: on loopback, or joining a named cluster."""

from __future__ import annotations

import os


def start_ray(address: str, num_cpus: int) -> bool:
    """Start a local Ray with `num_cpus` on loopback, or join `address`; returns True when this
    call started Ray (and should shut it down)."""
    import ray

    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
    else:
        ray.init(
            # "local": always a new instance of our own; without it Ray would join a cluster named by
            # RAY_ADDRESS or left by `ray start`, so a test could land in a training run's cluster.
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            # Advertise a loopback address so every connection between Ray's processes stays on lo.
            # Not 127.0.0.1: Ray rewrites that (and "localhost") to the machine's primary address.
            _node_ip_address="127.0.0.2",
            object_store_memory=1 << 30,
            log_to_driver=True,
        )
    return True
