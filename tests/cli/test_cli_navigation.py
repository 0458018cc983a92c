"""``rllib evaluate --split`` and ``rllib analyze navigation-select``: the refusals, in-process,
on hand-made checkpoints (an algorithm class and a config, no weights: refused before loading).
A real navigation checkpoint: tests/integration/test_navigation_training.py."""

from __future__ import annotations

import pickle

import pytest

from dve_rllib.checkpoint.manifest import write_manifest
from dve_rllib.cli import evaluate as evaluate_command
from tests.cli.in_process import rllib


def fake_checkpoint(path, env, algorithm="DVEPPO", **config):
    """A directory that read_checkpoint and check_checkpoint_files accept."""
    from dve_rllib.algorithms import DVEIMPALA, DVEPPO

    cls = {"DVEPPO": DVEPPO, "DVEIMPALA": DVEIMPALA}[algorithm]
    path.mkdir(parents=True)
    (path / "rllib_checkpoint.json").write_text('{"type": "Algorithm"}')
    ctor = {
        "class": cls,
        "ctor_args_and_kwargs": ((), {"config": {"env": env, "dve_value_head": "dve", **config}}),
    }
    with (path / "class_and_ctor_args.pkl").open("wb") as stream:
        pickle.dump(ctor, stream)
    write_manifest(path)  # signed with the session's key, as the project's saves are
    return path


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rllib: error: ")
    return lines[0]


def test_split_on_a_procgen_checkpoint_exits_2_pointing_to_levels(tmp_path, capsys):
    checkpoint = fake_checkpoint(tmp_path / "checkpoint_000001", "procgen")
    status, out, err = rllib(capsys, "evaluate", str(checkpoint), "--split", "val")
    assert status == 2 and "evaluating" not in out
    line = one_error_line(err)
    assert f"{checkpoint}: split 'val' only applies to checkpoints of the 'navigation' env" in line
    assert "of env 'procgen'; its level sets are chosen with levels (train or test)" in line


@pytest.mark.parametrize(
    "flags, named",
    [(["--levels", "test"], "levels"), (["--per-level"], "per_level"), (["--gif", "x.gif"], "gif")],
)
def test_procgen_options_on_a_navigation_checkpoint_exit_2(tmp_path, capsys, flags, named):
    checkpoint = fake_checkpoint(tmp_path / "checkpoint_000001", "navigation", "DVEIMPALA")
    status, out, err = rllib(capsys, "evaluate", str(checkpoint), *flags)
    assert status == 2 and "evaluating" not in out
    line = one_error_line(err)
    assert f"{checkpoint}: a navigation checkpoint is evaluated on a split" in line
    assert f"{named} only apply to ProcGen (DVEPPO) checkpoints" in line


def test_a_bad_split_is_a_usage_error(tmp_path, capsys):
    status, _, err = rllib(capsys, "evaluate", str(tmp_path), "--split", "train")
    assert status == 2
    assert "argument --split: invalid choice: 'train'" in err


def test_the_cli_splits_are_the_evaluations():
    from dve_rllib.navigation.evaluate import EVAL_SPLITS

    assert evaluate_command.SPLITS == EVAL_SPLITS


def select(capsys, tmp_path, *paths):
    return rllib(
        capsys, "analyze", "navigation-select", *map(str, paths), "--out", str(tmp_path / "o")
    )


def test_select_a_missing_trial_directory_exits_2_naming_it(tmp_path, capsys):
    status, _, err = select(capsys, tmp_path, tmp_path / "nope")
    assert status == 2
    assert one_error_line(err) == f"rllib: error: {tmp_path / 'nope'}: no such trial directory"
    assert not (tmp_path / "o").exists()


def test_select_a_trial_without_checkpoints_exits_2_naming_it(tmp_path, capsys):
    trial = tmp_path / "DVEIMPALA_navigation_00000"
    trial.mkdir()
    (trial / "params.json").write_text("{}")
    status, _, err = select(capsys, tmp_path, trial)
    assert status == 2
    line = one_error_line(err)
    assert line.startswith(f"rllib: error: {trial}: a trial directory without checkpoints")
    # An experiment directory whose trial has none: the trial is named.
    status, _, err = select(capsys, tmp_path, tmp_path)
    assert status == 2 and f"{trial}: a trial directory without checkpoints" in one_error_line(err)


def test_select_refuses_a_checkpoint_of_another_env_before_playing(tmp_path, capsys):
    trial = tmp_path / "trial"
    fake_checkpoint(trial / "checkpoint_000000", "navigation", "DVEIMPALA")
    procgen = fake_checkpoint(trial / "checkpoint_000001", "procgen")
    status, out, err = select(capsys, tmp_path, trial)
    assert status == 2 and "on val" not in out
    line = one_error_line(err)
    assert f"{procgen}: a checkpoint of env 'procgen', not of 'navigation'" in line


def test_select_refuses_a_checkpoint_directory_and_a_label_count_mismatch(tmp_path, capsys):
    trial = tmp_path / "trial"
    checkpoint = fake_checkpoint(trial / "checkpoint_000000", "navigation", "DVEIMPALA")
    status, _, err = select(capsys, tmp_path, checkpoint)
    assert status == 2
    assert f"{checkpoint}: a checkpoint, not a trial directory" in one_error_line(err)
    status, _, err = rllib(capsys, "analyze", "navigation-select", str(trial), "--label", "a",
                           "--label", "b", "--out", str(tmp_path / "o"))  # fmt: skip
    assert status == 2
    assert "labels: 2 given for 1 trials (trial)" in one_error_line(err)
