"""--resume after a kill during Tune's state write: the last good state file is put back.

Tune rewrites experiment_state-*.json in place; a kill in the middle leaves
it empty or cut short, and Tune's restore then fails on it.
`TuneStateBackup.keep` (run by the trial watch during the run) keeps a whole
copy, `TuneStateBackup.recover` (run by --resume before Tune reads anything)
puts it back. The files here are the ones a real run writes
(tests/integration/test_resume.py kills real runs); no Ray is started.
"""

from __future__ import annotations

import json
import pickle

import pytest

from dve_rllib.experiments import tune_state
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.experiments.tune_state import TuneStateBackup

STATE = "experiment_state-2026-12-18_08-00-00.json"
SEARCHER = "basic-variant-state-2026-12-18_08-00-00.json"


def experiment(tmp_path, iteration: int = 2):
    path = tmp_path / "exp"
    path.mkdir(exist_ok=True)
    (path / tune_state.TUNER_FILE).write_bytes(pickle.dumps({"tuner": "state"}))
    state = {"trial_data": [["trial", {"checkpoint": f"checkpoint_{iteration:06d}"}]]}
    (path / STATE).write_text(json.dumps(state))
    # Tune's search state is a pickle despite its name.
    (path / SEARCHER).write_bytes(pickle.dumps({"counter": 1}))
    return path


@pytest.mark.parametrize("cut", [0, 1, 17], ids=["empty", "one-byte", "cut-short"])
def test_a_state_file_left_broken_by_a_kill_is_restored_from_the_last_good_copy(
    tmp_path, capsys, cut
):
    path = experiment(tmp_path)
    backup = TuneStateBackup(str(path))
    backup.keep()
    good = (path / STATE).read_text()
    # The run goes on: a newer whole state replaces the copy; then a kill cuts the next write.
    newer = json.dumps({"trial_data": [["trial", {"checkpoint": "checkpoint_000003"}]]})
    (path / STATE).write_text(newer)
    backup.keep()
    assert (path / tune_state.STATE_BACKUP_DIR / STATE).read_text() == newer != good
    (path / STATE).write_text(newer[:cut])
    backup.keep()  # a broken file never replaces the copy
    assert (path / tune_state.STATE_BACKUP_DIR / STATE).read_text() == newer

    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert (path / STATE).read_text() == newer
    assert pickle.loads((path / SEARCHER).read_bytes()) == {"counter": 1}  # whole: untouched
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"rllib: warning: --resume: {path / STATE} was empty or cut short")
    assert f"from {path / tune_state.STATE_BACKUP_DIR / STATE}" in line
    assert not list(path.glob("**/*.partial"))


def test_a_search_state_cut_short_is_restored_from_its_copy(tmp_path):
    path = experiment(tmp_path)
    TuneStateBackup(str(path)).keep()
    whole = (path / SEARCHER).read_bytes()
    (path / SEARCHER).write_bytes(whole[:-3])
    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert (path / SEARCHER).read_bytes() == whole


def test_a_broken_state_without_a_copy_is_an_error_naming_the_file(tmp_path):
    path = experiment(tmp_path)
    (path / STATE).write_text("")
    with pytest.raises(ExperimentError) as caught:
        TuneStateBackup(str(path)).recover("tiny.yaml")
    message = str(caught.value)
    assert message.startswith(f"tiny.yaml: --resume: {path / STATE} is empty or cut short")
    assert "nothing can be recovered" in message and str(path) in message
    assert "\n" not in message


def test_an_older_whole_state_is_used_when_the_newest_is_broken_without_a_copy(tmp_path, capsys):
    path = experiment(tmp_path)
    newest = "experiment_state-2026-12-18_09-00-00.json"
    (path / newest).write_text('{"trial_data": [')
    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert not (path / newest).exists() and (path / f"{newest}.broken").exists()
    assert TuneStateBackup(str(path)).state_files() == [SEARCHER, STATE]
    assert f"Tune resumes from {STATE}" in capsys.readouterr().err


def test_a_tuner_file_cut_short_is_an_error(tmp_path):
    path = experiment(tmp_path)
    data = (path / tune_state.TUNER_FILE).read_bytes()
    (path / tune_state.TUNER_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(ExperimentError, match="tuner.pkl is empty or cut short"):
        TuneStateBackup(str(path)).recover("tiny.yaml")


def test_a_tuner_file_without_any_trial_state_is_an_error(tmp_path):
    path = experiment(tmp_path)
    (path / STATE).unlink()
    with pytest.raises(ExperimentError, match="but no experiment_state-.*nothing can be"):
        TuneStateBackup(str(path)).recover("tiny.yaml")


def test_whole_state_files_are_left_alone(tmp_path, capsys):
    path = experiment(tmp_path)
    before = {p.name: p.read_bytes() for p in path.iterdir()}
    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before
    assert capsys.readouterr().err == ""


def test_a_tuner_file_cut_short_by_a_resumed_runs_sync_is_restored_from_its_copy(tmp_path, capsys):
    # A resumed run's syncer copies tuner.pkl back in place at every save.
    path = experiment(tmp_path)
    TuneStateBackup(str(path)).keep()
    whole = (path / tune_state.TUNER_FILE).read_bytes()
    assert (path / tune_state.STATE_BACKUP_DIR / tune_state.TUNER_FILE).read_bytes() == whole
    (path / tune_state.TUNER_FILE).write_bytes(whole[:7])
    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert (path / tune_state.TUNER_FILE).read_bytes() == whole
    [line] = capsys.readouterr().err.strip().splitlines()
    assert f"{path / tune_state.TUNER_FILE} was empty or cut short" in line
    assert "restored the last good copy" in line


def test_a_newest_search_state_broken_without_a_copy_gives_way_to_an_older_one(tmp_path, capsys):
    path = experiment(tmp_path)
    newest = "basic-variant-state-2026-12-18_09-00-00.json"
    (path / newest).write_bytes(pickle.dumps({"counter": 1})[:4])
    TuneStateBackup(str(path)).recover("tiny.yaml")
    assert (path / f"{newest}.broken").exists()
    assert TuneStateBackup(str(path)).state_files() == [SEARCHER, STATE]
    assert f"Tune resumes from {SEARCHER}" in capsys.readouterr().err
