"""Fixtures of the navigation tests: the tiny SAVN-format dataset (see savn_tiny_data.py)."""

from __future__ import annotations

import pytest

from tests.navigation.savn_tiny_data import FakeEnvContext, TinyData, write_tiny_dataset


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> TinyData:
    return write_tiny_dataset(tmp_path_factory.mktemp("savn"))


@pytest.fixture(autouse=True)
def _fresh_backends():
    # Envs of one process share backends; tests must not see each other's.
    from dve_rllib.navigation import env

    env.clear_backend_cache()
    env._SUB_ENV_COUNTERS.clear()
    yield
    env.clear_backend_cache()


@pytest.fixture
def context():
    """Builds RLlib-like EnvContexts: context(config, worker_index=..., num_workers=...)."""
    return FakeEnvContext
