"""Helpers of the tests of dve_rllib.experiments: experiments written as mappings."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from dve_rllib import experiments
from dve_rllib.experiments import ExperimentError, ExperimentSpec

SOURCE = "x.yaml"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def parse(body: dict, name: str = "exp") -> ExperimentSpec:
    """Parses one experiment given as its mapping (`experiments.parse`)."""
    (spec,) = experiments.parse({name: body}, source=SOURCE)
    return spec


def minimal(**extra: object) -> dict:
    return {"env": "CartPole-v1", "run": "PPO", **extra}


def error_of(fn, *args, **kwargs) -> str:
    with pytest.raises(ExperimentError) as info:
        fn(*args, **kwargs)
    return str(info.value)
