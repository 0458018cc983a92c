"""`rllib example list|get|run`: the tuned examples shipped with the package."""

from __future__ import annotations

from pathlib import Path

import pytest

from dve_rllib.cli.example import example_title
from dve_rllib.tuned_examples import example_names, example_path
from tests.cli.in_process import rllib


def test_list_names_every_example_with_its_title(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = rllib(capsys, "example", "list")
    assert status == 0
    lines = out.splitlines()
    assert [line.split()[0] for line in lines] == example_names()
    short = next(line for line in lines if line.startswith("coinrun_short "))
    assert short.endswith("CoinRun (easy), Sparse DVE, ~20 iterations: the README's first command")


def test_every_example_has_a_title() -> None:
    for name in example_names():
        assert example_title(example_path(name)), name


def test_get_prints_the_yaml(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = rllib(capsys, "example", "get", "coinrun_short")
    assert status == 0
    assert out == example_path("coinrun_short").read_text()


def test_get_out_writes_but_does_not_overwrite(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    target = tmp_path / "mine.yaml"
    assert rllib(capsys, "example", "get", "plunder_dve.yaml", "--out", str(target))[0] == 0
    assert target.read_text() == example_path("plunder_dve").read_text()

    target.write_text("# my edits\n")
    status, _, err = rllib(capsys, "example", "get", "plunder_dve", "--out", str(target))
    assert status == 2
    assert f"rllib: error: --out {target}: exists; add --force to overwrite it" in err
    assert target.read_text() == "# my edits\n"

    assert rllib(capsys, "example", "get", "plunder_dve", "--out", str(target), "--force")[0] == 0
    assert target.read_text() == example_path("plunder_dve").read_text()


def test_get_out_a_directory_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, err = rllib(capsys, "example", "get", "plunder_dve", "--out", str(tmp_path))
    assert status == 2 and "is a directory" in err


@pytest.mark.parametrize("action", ["get", "run"])
def test_an_unknown_name_suggests_the_close_ones(
    capsys: pytest.CaptureFixture[str], action: str
) -> None:
    status, out, err = rllib(capsys, "example", action, "plunder_dev")
    assert status == 2 and not out
    assert "rllib: error: no tuned example named 'plunder_dev'; did you mean plunder_dve" in err
    assert "rllib example list" in err


def test_run_trains_the_packaged_file_with_the_train_options(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    # A config key the algorithm does not know stops it before Ray starts,
    # named in the packaged file: the run reads that file and the options.
    storage = tmp_path / "out"
    status, _, err = rllib(
        capsys,
        "example",
        "run",
        "coinrun_short",
        "--config",
        '{"dve_k3": 1.0}',
        "--checkpoint-freq",
        "2",
        "--storage-path",
        str(storage),
    )
    assert status == 2
    path = example_path("coinrun_short")
    assert f"{path}: experiment 'coinrun-short': unknown config key 'dve_k3'" in err
    assert "did you mean 'dve_k2' or 'dve_k1'" in err
    assert not storage.exists()


def test_help_of_run_lists_the_train_options(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = rllib(capsys, "example", "run", "--help")
    assert status == 0
    for option in ("--stop", "--config", "--storage-path", "--checkpoint-freq", "--ray-num-cpus"):
        assert option in out
