"""Which checkpoint a path means (``dve_rllib.checkpoint.loading``), on synthetic directories."""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import pytest

from dve_rllib.checkpoint.loading import (
    CheckpointError,
    ctor_file_name,
    read_checkpoint,
    resolve_checkpoint,
)


def fake_checkpoint(path: Path) -> Path:
    """A directory that looks like an algorithm checkpoint to resolve_checkpoint."""
    path.mkdir(parents=True)
    (path / "rllib_checkpoint.json").write_text('{"type": "Algorithm"}')
    (path / ctor_file_name()).write_bytes(b"")
    return path


def fake_trial(path: Path, *numbers: int) -> Path:
    path.mkdir(parents=True)
    (path / "params.json").write_text("{}")
    for number in numbers:
        fake_checkpoint(path / f"checkpoint_{number:06d}")
    return path


def test_a_checkpoint_is_itself_and_a_trial_gives_its_latest_checkpoint(tmp_path):
    checkpoint = fake_checkpoint(tmp_path / "ckpt")
    assert resolve_checkpoint(checkpoint) == checkpoint
    trial = fake_trial(tmp_path / "exp" / "PPO_0", 2, 10, 9)
    (trial / "checkpoint_000011.tmp").mkdir()  # not a checkpoint_NNNNNN
    (trial / "checkpoint_000012").write_text("")  # a file, not a directory
    assert resolve_checkpoint(trial) == trial / "checkpoint_000010"
    # An experiment directory with one trial: that trial's latest.
    assert resolve_checkpoint(tmp_path / "exp") == trial / "checkpoint_000010"


def test_an_experiment_with_several_trials_lists_them(tmp_path):
    fake_trial(tmp_path / "exp" / "PPO_0", 1, 2)
    fake_trial(tmp_path / "exp" / "PPO_1", 3)
    (tmp_path / "exp" / "experiment_state.json").write_text("{}")
    message = (
        f"{tmp_path / 'exp'}: an experiment directory with 2 trials: PPO_0 (2 checkpoints), "
        "PPO_1 (1 checkpoints); pass one trial directory or one of its checkpoint_NNNNNN directories"
    )
    with pytest.raises(CheckpointError, match=re.escape(message)):
        resolve_checkpoint(tmp_path / "exp")


def test_paths_that_hold_no_checkpoint_are_refused_with_the_path(tmp_path):
    trial = fake_trial(tmp_path / "PPO_0")
    with pytest.raises(CheckpointError, match=f"{trial}: a trial directory without checkpoints"):
        resolve_checkpoint(trial)
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'nope'}: no such checkpoint"):
        resolve_checkpoint(tmp_path / "nope")
    (tmp_path / "file").write_text("")
    with pytest.raises(CheckpointError, match="a checkpoint is a directory, this is a file"):
        resolve_checkpoint(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    assert resolve_checkpoint(tmp_path / "empty") == tmp_path / "empty"  # read_checkpoint judges
    with pytest.raises(
        CheckpointError, match=f"{tmp_path / 'empty'}: not an RLlib algorithm checkpoint"
    ):
        read_checkpoint(tmp_path / "empty")


def test_a_checkpoint_of_something_else_than_an_algorithm_is_refused(tmp_path):
    learner_group = tmp_path / "learner_group"
    learner_group.mkdir()
    (learner_group / "rllib_checkpoint.json").write_text('{"type": "LearnerGroup"}')
    with open(learner_group / ctor_file_name(), "wb") as handle:
        pickle.dump({"class": dict, "ctor_args_and_kwargs": ((), {})}, handle)
    with pytest.raises(
        CheckpointError,
        match=r"not an RLlib algorithm checkpoint \(a checkpoint of dict, not of an",
    ):
        read_checkpoint(learner_group)
    broken = fake_checkpoint(tmp_path / "broken")
    with pytest.raises(CheckpointError, match="unreadable checkpoint"):
        read_checkpoint(broken)
