"""Shared fixtures: a local 2-CPU Ray cluster that listens on 127.0.0.1 only.

The session starts its own head (``dve_rllib.ray_local``, as
cluster/start_local.sh does) and stops it at the end; tests connect by
address. ``tests/test_ray_cluster.py`` checks that every Ray port is on
loopback.
"""

from __future__ import annotations

import os

import pytest

from dve_rllib.ray_local import loopback_environment, start_local_head

# Before any Ray process starts, in this process and the ones it spawns.
loopback_environment()
os.environ.setdefault("RAY_DEDUP_LOGS", "0")


@pytest.fixture(scope="session")
def ray_cluster():
    """A Ray head with 2 CPUs on 127.0.0.1, started for this session (a LocalHead)."""
    head = start_local_head(num_cpus=2)
    try:
        yield head
    finally:
        head.stop()


@pytest.fixture
def ray_session(ray_cluster):
    """A driver connected to the session's cluster for the duration of one test."""
    import ray

    ray.init(address=ray_cluster.address, log_to_driver=False)
    try:
        yield ray_cluster
    finally:
        ray.shutdown()
