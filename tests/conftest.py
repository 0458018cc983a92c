"""Shared fixtures: a local 2-CPU Ray cluster that listens on 127.0.0.1 only.

The session starts its own head (``dve_rllib.local_ray.head``, as
cluster/start_local.sh does) and stops it at the end; tests connect by
address. ``tests/integration/test_ray_cluster.py`` checks that every Ray
port is on loopback and that a driver without the session's token is
refused.

Token authentication is on, with a token of this session in a private file
(RAY_AUTH_TOKEN_PATH, inherited by every driver and `rllib` subprocess the
tests start), so the suite neither needs nor touches ~/.ray/auth_token.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

from dve_rllib.local_ray.head import loopback_environment, start_local_head, token_authentication

# One OpenMP/BLAS thread in this process and the ones it spawns (Ray's workers
# already get one): the tests' models are tiny, and on the 2 cores that the
# driver shares with its env runners and learners, an intra-op thread pool spins
# waiting for descheduled threads (measured: the true-values CLI test took 146 s
# with 2 threads, 39 s with 1). Set before torch is imported; a given value wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")
if "torch" in sys.modules:  # imported by a plugin before this file: its pool is set already
    sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

# Before any Ray process starts, in this process and the ones it spawns.
loopback_environment()
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
_TOKEN_DIR = tempfile.mkdtemp(prefix="dve_ray_auth_")
atexit.register(shutil.rmtree, _TOKEN_DIR, True)
token_authentication(token_path=Path(_TOKEN_DIR) / "auth_token")
# The key that signs checkpoints (dve_manifest.json), private to the session like
# the token: the trials (Ray workers) and the `rllib` subprocesses inherit it.
os.environ.setdefault("DVE_CHECKPOINT_KEY_PATH", str(Path(_TOKEN_DIR) / "checkpoint_key"))


@pytest.fixture(scope="session")
def ray_cluster():
    """A Ray head with 2 CPUs on 127.0.0.1, started for this session (a LocalHead).

    The project's envs and algorithms are registered with Tune first, as
    the CLI and the benchmarks do.
    """
    import dve_rllib

    dve_rllib.register()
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


@pytest.fixture(scope="session")
def tiny_checkpoint(ray_cluster, tmp_path_factory):
    """A real DVEPPO checkpoint (Sparse DVE, 3 heads, small CNN-LSTM, 2 iterations on coinrun).

    Trained once per session on the session's cluster; the analysis and
    evaluation tests load it like a user's checkpoint.
    """
    import ray

    from tests.integration.small import COINRUN_LEVELS, tiny_dveppo_config

    # 20 levels: the analysis tests name the agent's training levels (seeds 0..19).
    config = tiny_dveppo_config(
        seed=3,
        env_config={**COINRUN_LEVELS, "num_levels": 20},
        dve_value_head="dve",
        dve_num_heads=3,
        dve_cc_schedule="always",
    ).env_runners(num_envs_per_env_runner=4)
    ray.init(address=ray_cluster.address, log_to_driver=False)
    try:
        algo = config.build_algo()
        try:
            for _ in range(2):
                algo.train()
            path = algo.save_to_path(
                str(tmp_path_factory.mktemp("tiny_checkpoint") / "checkpoint_000001")
            )
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    return path


@pytest.fixture(scope="session")
def write_tiny_savn_dataset():
    """``write_tiny_dataset`` of tests/navigation/savn_tiny_data.py, for tests outside that folder.

    That folder is no package (its tests import ``savn_tiny_data`` by name), so the
    file is loaded by path once, under the same module name those tests use.
    """
    module = sys.modules.get("savn_tiny_data")
    if module is None:
        path = Path(__file__).parent / "navigation" / "savn_tiny_data.py"
        spec = importlib.util.spec_from_file_location("savn_tiny_data", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["savn_tiny_data"] = module
        spec.loader.exec_module(module)
    return module.write_tiny_dataset
