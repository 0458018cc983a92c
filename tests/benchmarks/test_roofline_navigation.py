"""benchmarks/roofline_navigation.py: the navigation bound next to DVEIMPALA's training.

Tiny sizes (a 16-cell LSTM, 2 envs x 4 steps, a train batch of 8): the
bounds and the env alone without Ray (fast), then the same with a short
DVEIMPALA training on the savn_offline path (slow: Ray), and a bad setting
that exits 2 before anything is measured or written.
"""

from __future__ import annotations

import json
import math

import pytest

from tests.benchmarks.scripts import load_script

TINY_MODEL = {"lstm_cell_size": 16, "max_seq_len": 4, "cnn_channels": [4], "nav_embed_dim": 8}
TINY_ARGS = ["--envs", "2", "--steps", "4", "--train-batch", "8", "--threads", "1"]
TINY_ARGS += ["--env-steps", "20", "--model-config", json.dumps(TINY_MODEL)]


def _roofline():
    return load_script("roofline_navigation")


def _columns():
    return load_script("reporting").NAVIGATION_COLUMNS


def _positive_finite(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


def _table_rows(text: str, columns) -> dict[str, list[str]]:
    """The summary table's rows by path; asserts the header has every column, in order."""
    lines = text.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("path "))
    rest = lines[header]
    for column in columns:  # each column, in this order
        assert column in rest, (column, lines[header])
        rest = rest[rest.index(column) + len(column) :]
    rows = {}
    for line in lines[header + 1 :]:
        if line.startswith("written:"):
            break
        cells = line.split()
        rows[cells[0]] = cells[1:]
    return rows


def test_bounds_and_env_without_training(tmp_path, capsys):
    out = tmp_path / "nav.json"
    argv = ["--paths", "savn_offline", "miniworld", "--no-training", "--rounds", "2"]
    assert _roofline().main([*argv, *TINY_ARGS, "--out", str(out)]) == 0
    rows = _table_rows(capsys.readouterr().out, _columns())
    assert set(rows) == {"savn_offline", "miniworld"}
    report = json.loads(out.read_text())
    for path, cells in rows.items():
        assert len(cells) == len(_columns()) - 1
        assert cells[-3:] == ["-", "-", "-"]  # no training, no fraction
        entry = report["paths"][path]
        assert len(entry["bounds"]) == 2 and entry["training"] == []
        for key in ("rollout_ms_per_step", "learner_ms_per_step", "env_ms_per_step"):
            assert _positive_finite(entry[key])
        per_step = entry["rollout_ms_per_step"] + entry["learner_ms_per_step"]
        assert entry["model_bound"] == pytest.approx(1e3 / per_step)
        assert entry["bound"] == pytest.approx(1e3 / (per_step + entry["env_ms_per_step"]))
        assert entry["bound"] < entry["min_env_model"]
        assert float(cells[5]) == pytest.approx(entry["bound"], abs=0.06)
        assert entry["setting"]["model_config_resolved"]["lstm_cell_size"] == 16
    assert report["paths"]["savn_offline"]["setting"]["visual"]["shape"] == [512, 7, 7]
    assert report["paths"]["miniworld"]["setting"]["visual"]["dtype"] == "uint8"
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.slow
def test_training_on_savn_offline_gives_a_fraction(tmp_path, capsys):
    out = tmp_path / "nav.json"
    argv = ["--paths", "savn_offline", "--rounds", "1", "--iterations", "2"]
    argv += ["--warmup", "2", "--min-time-s", "2"]
    assert _roofline().main([*argv, *TINY_ARGS, "--out", str(out)]) == 0
    rows = _table_rows(capsys.readouterr().out, _columns())
    entry = json.loads(out.read_text())["paths"]["savn_offline"]
    assert _positive_finite(entry["training_env_steps_per_s"])
    assert entry["fraction_of_bound"] == pytest.approx(
        entry["training_env_steps_per_s"] / entry["bound"]
    )
    assert rows["savn_offline"][-3] == f"{entry['training_env_steps_per_s']:.1f}"
    assert rows["savn_offline"][-2] == f"{100 * entry['fraction_of_bound']:.0f}%"
    # RLlib's own timers of the env runner and the project's learner timers came back.
    phases = entry["training_phases_median_s"]
    assert _positive_finite(phases["env_runner_sample_s"])
    assert _positive_finite(phases["learner_backward_s"])


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--train-batch", "6"], "--train-batch"),  # not whole sequences of 4
        (["--model-config", '{"lstm_cell_size": 0}'], "--model-config"),
        (["--paths", "ai2thor"], "--paths"),
    ],
)
def test_bad_navigation_setting_exits_2_and_writes_nothing(tmp_path, capsys, argv, flag):
    out = tmp_path / "nav.json"
    args = ["--paths", "savn_offline", *TINY_ARGS, *argv, "--out", str(out)]
    with pytest.raises(SystemExit) as exc:
        _roofline().main(args)
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
