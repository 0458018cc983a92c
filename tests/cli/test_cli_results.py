"""``rllib results``: the command on synthetic Tune trial dirs, its options and its errors, in-process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dve_rllib.analysis import results as R
from dve_rllib.cli import results as results_command
from dve_rllib.cli.main import build_parser, main
from tests.analysis.synthetic import make_params, result_rows, write_paper_runs, write_trial


@pytest.fixture
def paper_runs(tmp_path: Path) -> Path:
    return write_paper_runs(tmp_path)


def test_the_command_writes_everything_and_prints_the_table(paper_runs, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["results", str(paper_runs), "--out", str(out), "--last", "1"]) == 0
    stdout = capsys.readouterr().out
    assert "reading 12 trial directories" in stdout
    assert "loaded 12 trials: coinrun: PPO x2, DVE x2, Sparse DVE x1; plunder: PPO x2" in stdout
    assert "| Class 1 | CoinRun | 6.00 ± 1.41 |" in stdout
    for name in ("table1.md", "table1.csv", "curves_coinrun.png", "curves_bigfish.png"):
        assert f"  {out / name}\n" in stdout
        assert (out / name).stat().st_size > 0


def test_the_command_defaults_and_validates_its_options(capsys):
    args = build_parser().parse_args(["results", "a", "b", "--out", "o"])
    assert (args.paths, args.levels, args.last, args.skip_incomplete) == (
        ["a", "b"],
        "test",
        R.DEFAULT_LAST_K,  # the CLI restates the default without importing pandas
        False,
    )
    assert args.func is results_command.run
    for argv, message in (
        (["results", "a", "--out", "o", "--last", "0"], "must be an integer >= 1, got '0'"),
        (["results", "a", "--out", "o", "--last", "x"], "must be an integer, got 'x'"),
        (["results", "a", "--out", "o", "--levels", "unseen"], "invalid choice: 'unseen'"),
        (["results", "a"], "the following arguments are required: --out"),
        (["results", "--out", "o"], "the following arguments are required: PATH"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, argv
    with pytest.raises(SystemExit):
        main(["results", "--help"])
    help_text = capsys.readouterr().out
    assert "--skip-incomplete" in help_text and "--levels {train,test}" in help_text


def test_the_command_skips_incomplete_runs_only_when_asked(paper_runs, tmp_path, capsys):
    never_evaluated = write_trial(
        paper_runs / "late", "t", make_params("jumper", seed=0), result_rows([(1, 1)])
    )
    out = tmp_path / "out"
    argv = ["results", str(paper_runs), "--out", str(out), "--last", "1"]
    assert main(argv) == 2
    assert f"rllib: error: {never_evaluated.resolve()}: never reported" in capsys.readouterr().err
    assert not out.exists()
    assert main([*argv, "--skip-incomplete"]) == 0
    captured = capsys.readouterr()
    assert f"rllib: warning: skipped: {never_evaluated.resolve()}: never reported" in captured.err
    assert "loaded 12 trials" in captured.out and "Jumper" not in (out / "table1.md").read_text()


def test_the_command_refuses_when_every_run_is_skipped(tmp_path, capsys):
    write_trial(tmp_path / "exp", "t", make_params(), result_rows([(1, 1)]))
    (tmp_path / "exp" / "empty").mkdir()
    (tmp_path / "exp" / "empty" / "params.json").write_text(json.dumps(make_params(seed=1)))
    (tmp_path / "exp" / "empty" / "result.json").write_text("")  # started, never reported
    argv = ["results", str(tmp_path / "exp"), "--out", str(tmp_path / "o"), "--skip-incomplete"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"rllib: warning: skipped: {tmp_path / 'exp/empty/result.json'}: no result rows" in err
    assert f"rllib: error: {tmp_path / 'exp'}: no complete trial" in err


def test_the_command_refuses_an_output_file_and_a_missing_path(paper_runs, tmp_path, capsys):
    target = tmp_path / "table.md"
    target.write_text("x")
    assert main(["results", str(paper_runs), "--out", str(target)]) == 2
    assert f"rllib: error: {target}: output path exists" in capsys.readouterr().err
    assert target.read_text() == "x"
    assert main(["results", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == f"rllib: error: {tmp_path / 'nope'}: no such file or directory\n"
