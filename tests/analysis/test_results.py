"""Table 1 and learning curves from Tune trial dirs (``dve_rllib.analysis.results``), without Ray.

Most tests build trial dirs with the generators of ``tests/analysis/synthetic.py``,
which write params.json and result.json in the layout RLlib 2.60 + Tune write
them (checked against a real, trimmed trial in ``data/`` by
``test_the_generator_writes_the_real_format``): in particular the evaluation
block is repeated unchanged in the row after an evaluation and is NaN after
that, with non-cumulative "lifetime" counters.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pandas as pd
import pytest
from ray.tune.utils import flatten_dict

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis import results as R
from tests.analysis.synthetic import (
    PNG_SIGNATURE,
    REAL_TRIAL,
    make_params,
    result_rows,
    run_trial,
    write_paper_runs,
    write_trial,
)


@pytest.fixture
def paper_runs(tmp_path: Path) -> Path:
    return write_paper_runs(tmp_path)


def _flat_keys(row: dict[str, Any]) -> set[str]:
    row = {k: v for k, v in row.items() if k != "config"}
    return set(flatten_dict(row, delimiter="/"))


# --------------------------------------------------------------------------- format


def test_the_generator_writes_the_real_format():
    real_params = json.loads((REAL_TRIAL / "params.json").read_text())
    real = {
        r["training_iteration"]: r for r in map(json.loads, (REAL_TRIAL / "result.json").open())
    }
    # The real trial evaluated at iterations 10 and 20 (evaluation_interval 10).
    assert sorted(real) == [1, 10, 11, 12, 20]
    ours = {r["training_iteration"]: r for r in result_rows([(1.0, 2.0)] * 4, {2: (3.0, 4.0)})}
    kinds = {"training only": (1, 1), "evaluation": (10, 2), "repeat": (11, 3), "NaN": (12, 4)}
    for kind, (real_iteration, our_iteration) in kinds.items():
        missing = _flat_keys(ours[our_iteration]) - _flat_keys(real[real_iteration])
        assert not missing, f"{kind} row: keys the real rows do not have: {missing}"
    assert set(make_params()) <= set(real_params)
    assert set(make_params()["env_config"]) == set(real_params["env_config"])
    assert real_params["evaluation_config"]["env_config"]["level_split"] == "test"
    # What the loader relies on, in both: a repeat, then NaN placeholders with counters.
    for rows, (fresh, repeat, nan) in ((real, (10, 11, 12)), (ours, (2, 3, 4))):
        block = {i: rows[i]["evaluation"]["env_runners"] for i in (fresh, repeat, nan)}
        for key in ("episode_return_mean", "episode_len_mean", "weights_seq_no", "num_episodes"):
            assert block[repeat][key] == block[fresh][key], key
        assert math.isnan(block[nan]["episode_return_mean"])
        assert block[nan]["num_episodes_lifetime"] == block[fresh]["num_episodes_lifetime"]
    assert "evaluation" not in real[1] and "evaluation" not in ours[1]


def test_a_real_trial_counts_each_evaluation_once():
    trial = R.load_trial(REAL_TRIAL)
    assert (trial.game, trial.variant, trial.seed) == ("coinrun", "Sparse DVE", REAL_TRIAL.name)
    assert not [c for c in trial.rows.columns if c.startswith("config/")]
    test = R.level_reports(trial, "test")
    # iteration 11 repeats iteration 10's evaluation; 12 is NaN; 20 is the second one
    assert test["training_iteration"].tolist() == [10, 20]
    assert test["env_steps"].tolist() == [20619, 41198]
    assert test["total_reward"].tolist() == [5.0, 6.0]
    assert test["episode_length"].tolist() == [350.2, 113.1]
    assert R.level_reports(trial, "train")["training_iteration"].tolist() == [1, 10, 11, 12, 20]
    final = R.final_metrics(trial, "test", last_k=3)
    assert final.reports == 2
    assert final.total_reward == 5.5
    assert final.episode_length == pytest.approx(231.65)
    assert final.navigation_efficiency == pytest.approx(5.5 / 231.65)


# --------------------------------------------------------------------------- metrics


@pytest.fixture
def one_trial(tmp_path: Path) -> R.Trial:
    rows = result_rows(
        train=[(1, 100), (2, 100), (3, 200), (4, 200), (5, 250), (6, 300)],
        evals={2: (10, 500), 4: (20, 400), 6: (30, 200)},
    )
    return R.load_trial(write_trial(tmp_path, "trial", make_params(), rows))


def test_reports_skip_the_repeated_and_nan_evaluation_rows(one_trial):
    test = R.level_reports(one_trial, "test")
    assert test["training_iteration"].tolist() == [2, 4, 6]
    assert test["env_steps"].tolist() == [2000, 4000, 6000]
    assert test["total_reward"].tolist() == [10, 20, 30]
    train = R.level_reports(one_trial, "train")
    assert train["total_reward"].tolist() == [1, 2, 3, 4, 5, 6]


@pytest.mark.parametrize(
    ("levels", "last_k", "reward", "length", "reports"),
    [
        ("test", 1, 30.0, 200.0, 1),
        ("test", 3, 20.0, (500 + 400 + 200) / 3, 3),  # counting the repeats would give 23.33
        ("test", 5, 20.0, (500 + 400 + 200) / 3, 3),  # fewer reports than K: all of them
        ("train", 3, 5.0, 250.0, 3),
    ],
)
def test_final_metrics_average_the_last_k_reports_of_the_chosen_levels(
    one_trial, levels, last_k, reward, length, reports
):
    final = R.final_metrics(one_trial, levels, last_k)
    assert final.total_reward == pytest.approx(reward)
    assert final.episode_length == pytest.approx(length)
    # the ratio of the two means, not the mean of the ratios
    assert final.navigation_efficiency == pytest.approx(reward / length)
    assert final.reports == reports


def test_final_metrics_reject_bad_arguments(one_trial):
    with pytest.raises(ValueError, match="last_k"):
        R.final_metrics(one_trial, "test", 0)
    with pytest.raises(ValueError, match="levels"):
        R.final_metrics(one_trial, "unseen", 3)


def test_a_restored_trial_keeps_the_later_rows_and_dveppo_env_steps(tmp_path):
    first = result_rows([(1, 10), (2, 10), (3, 10)])
    second = result_rows([(1, 10), (20, 10), (30, 10), (40, 10)])
    for row in second:  # RLlib does not restore its lifetime counter (ray #53877)
        row["num_env_steps_sampled_lifetime"] = 123.0
    trial = R.load_trial(write_trial(tmp_path, "t", make_params(), first + second[1:]))
    train = R.level_reports(trial, "train")
    assert train["training_iteration"].tolist() == [1, 2, 3, 4]
    assert train["total_reward"].tolist() == [1, 20, 30, 40]
    assert train["env_steps"].tolist() == [1000, 2000, 3000, 4000]


@pytest.mark.parametrize(
    ("head", "schedule", "variant"),
    [
        ("scalar", "off", "PPO"),
        ("dve", "off", "DVE"),
        ("dve", "always", "Sparse DVE"),
        ("dve", "after", "Sparse DVE"),
        ("dve", "plateau", "Sparse DVE"),
    ],
)
def test_variant_game_and_seed_come_from_the_config(tmp_path, head, schedule, variant):
    params = make_params("jumper", head, schedule, seed=7)
    trial = R.load_trial(write_trial(tmp_path, "t", params, result_rows([(1, 1)], params=params)))
    assert (trial.game, trial.variant, trial.seed) == ("jumper", variant, "7")


# --------------------------------------------------------------------------- table


def test_table1_means_stds_and_class_order(paper_runs):
    table = R.table1(R.find_trials([paper_runs]), "test", last_k=1)
    assert table.index.tolist() == ["coinrun", "plunder", "bigfish"]
    assert table["class"].tolist()[:2] == [1, 2] and pd.isna(table.loc["bigfish", "class"])
    expected = {
        # (game, column): value; nav efficiency = return / length x 100 per run
        ("coinrun", "total_reward_ppo_mean"): 6.0,
        ("coinrun", "total_reward_ppo_std"): math.sqrt(2),
        ("coinrun", "navigation_efficiency_x1e-2_ppo_mean"): (2.5 + 7.0) / 2,
        ("coinrun", "navigation_efficiency_x1e-2_ppo_std"): 2.25 * math.sqrt(2),
        ("coinrun", "total_reward_dve_std"): 0.0,
        ("coinrun", "navigation_efficiency_x1e-2_dve_mean"): 6.0,
        ("coinrun", "navigation_efficiency_x1e-2_dve_std"): 2 * math.sqrt(2),
        ("coinrun", "total_reward_sparse_dve_mean"): 9.0,
        ("coinrun", "navigation_efficiency_x1e-2_sparse_dve_mean"): 18.0,
        ("plunder", "total_reward_ppo_mean"): 11.0,
        ("plunder", "navigation_efficiency_x1e-2_ppo_std"): math.sqrt(2) * 0.1,
        ("plunder", "total_reward_dve_std"): 2 * math.sqrt(2),
        ("plunder", "navigation_efficiency_x1e-2_dve_mean"): 3.6,
        ("plunder", "navigation_efficiency_x1e-2_sparse_dve_mean"): 6.0,
        ("bigfish", "total_reward_ppo_mean"): 3.0,
    }
    for (game, column), value in expected.items():
        assert table.loc[game, column] == pytest.approx(value), (game, column)
    assert table.loc["coinrun", "total_reward_sparse_dve_n"] == 1
    assert math.isnan(table.loc["coinrun", "total_reward_sparse_dve_std"])  # one run: no std
    assert table.loc["plunder", "total_reward_ppo_n"] == 2  # unseeded runs: one seed per dir
    assert table.loc["bigfish", "total_reward_dve_n"] == 0
    assert math.isnan(table.loc["bigfish", "total_reward_dve_mean"])


def test_table1_markdown_bolds_the_best_variant(paper_runs):
    text = R.table1_markdown(R.table1(R.find_trials([paper_runs]), "test", last_k=1))
    lines = text.splitlines()
    assert (
        "| Class 1 | CoinRun | 6.00 ± 1.41 | 8.00 ± 0.00 | **9.00** "
        "| 4.75 ± 3.18 | 6.00 ± 2.83 | **18.00** |"
    ) in lines
    assert (  # a tie: both bold
        "| Class 2 | Plunder | 11.00 ± 1.41 | **18.00 ± 2.83** | **18.00 ± 0.00** "
        "| 1.10 ± 0.14 | 3.60 ± 0.57 | **6.00 ± 0.00** |"
    ) in lines
    assert "| Other | BigFish | 3.00 | — | — | 3.00 | — | — |" in lines  # nothing to compare
    assert (
        "Runs per cell (PPO/DVE/Sparse DVE): CoinRun 2/2/1; Plunder 2/2/2; BigFish 1/0/0." in text
    )
    assert "A cell with n = 1 shows no ±." in text
    assert "unseen test levels" in text and "last 1 evaluation reports" in text


def test_table1_levels_and_last_k_change_the_numbers(paper_runs):
    trials = R.find_trials([paper_runs])
    train = R.table1(trials, "train", last_k=2)
    assert train.loc["coinrun", "total_reward_ppo_mean"] == 100.0  # the training levels
    assert train.loc["coinrun", "navigation_efficiency_x1e-2_ppo_mean"] == 100.0 / 1.0 * 100
    both = R.table1(trials, "test", last_k=2)  # the iteration-2 evaluation (-50, 7) too
    assert both.loc["coinrun", "total_reward_sparse_dve_mean"] == pytest.approx((9 - 50) / 2)
    assert both.loc["coinrun", "navigation_efficiency_x1e-2_sparse_dve_mean"] == pytest.approx(
        (9 - 50) / 2 / ((50 + 7) / 2) * 100
    )
    assert set(train["levels"]) == {"train"} and set(both["last_k"]) == {2}


def test_write_table_writes_markdown_and_numeric_csv(paper_runs, tmp_path):
    table = R.table1(R.find_trials([paper_runs]), "test", last_k=1)
    out = tmp_path / "new" / "out"
    written = R.write_table(table, out)
    assert written == [out / "table1.md", out / "table1.csv"]
    assert (out / "table1.md").read_text() == R.table1_markdown(table)
    csv = pd.read_csv(out / "table1.csv", index_col="game")
    columns = [
        f"{metric}_{variant}_{stat}"
        for metric in ("total_reward", "navigation_efficiency_x1e-2")
        for variant in ("ppo", "dve", "sparse_dve")
        for stat in ("mean", "std", "n")
    ]
    assert csv.columns.tolist() == ["environment", "class", *columns, "levels", "last_k"]
    assert csv.loc["plunder", "navigation_efficiency_x1e-2_dve_mean"] == pytest.approx(3.6)
    assert csv.loc["coinrun", "total_reward_ppo_std"] == pytest.approx(math.sqrt(2))
    assert csv["total_reward_sparse_dve_n"].tolist() == [1, 2, 0]
    assert csv["class"].tolist()[:2] == [1, 2] and math.isnan(csv.loc["bigfish", "class"])
    umask = os.umask(0)
    os.umask(umask)
    assert (out / "table1.csv").stat().st_mode & 0o777 == 0o666 & ~umask


def test_table1_warns_about_runs_that_are_not_comparable(tmp_path):
    base = make_params("climber", "dve", "always", seed=0)
    run_trial(tmp_path, "a", base, (1.0, 10.0), iterations=4)
    run_trial(tmp_path, "b", {**base, "seed": 1, "dve_k1": 0.5}, (1.0, 10.0), iterations=4)
    run_trial(tmp_path, "c", {**base, "seed": 2}, (1.0, 10.0), iterations=2)  # shorter
    no_test = {**base, "seed": 3, "evaluation_config": {}}  # evaluates on the training levels
    run_trial(tmp_path, "d", no_test, (1.0, 10.0), iterations=4)
    with pytest.warns(R.ResultsWarning) as record:
        R.table1(R.find_trials([tmp_path]), "test", last_k=2)
    messages = "\n".join(str(w.message) for w in record)
    assert "climber Sparse DVE: pooling runs with different dve_k1" in messages
    assert "runs of unequal length (2,000 to 4,000 env steps" in messages
    assert f"{tmp_path / 'c'}: only 1 test-level report(s), fewer than last_k = 2" in messages
    assert f"{tmp_path / 'd'}: its evaluation did not play the unseen test levels" in messages


def test_two_runs_with_the_same_seed_are_refused(tmp_path):
    params = make_params(seed=3)
    run_trial(tmp_path / "exp1", "t", params, (1.0, 1.0))
    run_trial(tmp_path / "exp2", "t", params, (1.0, 1.0))
    with pytest.raises(AnalysisError, match=r"exp2/t: same game.*seed \(3\).*exp1/t"):
        R.table1(R.find_trials([tmp_path]), "test", 1)


# --------------------------------------------------------------------------- curves


def test_learning_curve_interpolates_each_run_onto_the_common_grid(tmp_path):
    params = make_params()
    a = R.load_trial(
        write_trial(tmp_path, "a", params, result_rows([(0, 1)] * 3, {1: (0, 100), 3: (4, 300)}))
    )
    b = R.load_trial(
        write_trial(tmp_path, "b", params, result_rows([(0, 1)] * 3, {2: (2, 200), 3: (6, 100)}))
    )
    curve = R.learning_curve([a, b], "test")
    assert curve["env_steps"].tolist() == [1000, 2000, 3000]
    assert curve["n"].tolist() == [1, 2, 2]  # b starts at 2000: no extrapolation
    assert curve["total_reward_mean"].tolist() == [0, 2, 5]  # a at 2000: interpolated to 2
    assert curve["total_reward_min"].tolist() == [0, 2, 4]
    assert curve["total_reward_max"].tolist() == [0, 2, 6]
    assert curve["episode_length_mean"].tolist() == [100, 200, 200]
    assert curve["episode_length_max"].tolist() == [100, 200, 300]


def test_plot_learning_curves_writes_one_png_per_game(paper_runs, tmp_path):
    out = tmp_path / "curves"
    written = R.plot_learning_curves(R.find_trials([paper_runs]), out, "test")
    names = ["curves_coinrun.png", "curves_plunder.png", "curves_bigfish.png"]
    assert written == [out / name for name in names]
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # no temp file left
    for path in written:
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        image = matplotlib.image.imread(path)
        assert image.shape[:2] == (400, 1100)  # two panels, 11 x 4 in at 100 dpi
        assert np.std(image[..., :3]) > 0.05  # lines and text, not a blank canvas
        # the variant colours: PPO blue in every game, Sparse DVE green only with a run
        assert _has_color(image, (0x1F, 0x77, 0xB4))
    assert _has_color(matplotlib.image.imread(written[0]), (0x2C, 0xA0, 0x2C))
    assert not _has_color(matplotlib.image.imread(written[2]), (0x2C, 0xA0, 0x2C))


def _has_color(image: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    target = np.array(rgb) / 255
    return bool((np.abs(image[..., :3] - target).max(axis=-1) < 0.02).sum() > 50)


# --------------------------------------------------------------------------- errors


def test_bad_paths_are_refused_with_the_path(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(AnalysisError, match=f"{missing}: no such file or directory"):
        R.find_trials([missing])
    a_file = tmp_path / "result.json"
    a_file.write_text("{}")
    with pytest.raises(AnalysisError, match=f"{a_file}: not a directory"):
        R.find_trials([a_file])


def test_an_empty_run_directory_is_refused(tmp_path):
    experiment = tmp_path / "exp"
    (experiment / "half_trial").mkdir(parents=True)
    (experiment / "half_trial" / "params.json").write_text("{}")  # no result.json
    (experiment / "experiment_state-2026.json").write_text("{}")
    with pytest.raises(AnalysisError, match=f"{experiment}: empty run directory"):
        R.find_trials([experiment])


def test_discovery_finds_each_trial_once_and_not_inside_trials(tmp_path):
    params = make_params()
    t1 = run_trial(tmp_path / "exp1", "t1", params, (1, 1))
    t2 = run_trial(tmp_path / "exp2", "t2", {**params, "seed": 1}, (1, 1))
    inner = run_trial(t2 / "checkpoint_000000", "inner", params, (1, 1))
    # a storage dir, an experiment dir and a trial dir, overlapping
    found = R.trial_dirs([tmp_path, tmp_path / "exp1", t2])
    assert found == [t1.resolve(), t2.resolve()]
    assert inner.resolve() not in found


def test_a_trial_that_is_not_dveppo_is_refused(tmp_path):
    params = {k: v for k, v in make_params().items() if not k.startswith("dve_")}
    trial = write_trial(tmp_path, "PPO_procgen_00000", params, result_rows([(1, 1)]))
    with pytest.raises(
        AnalysisError,
        match=rf"{trial}: not a DVEPPO run: params.json has no 'dve_value_head' "
        r"\(found \d+ keys, env='procgen', dve_\* keys: none\)",
    ):
        R.load_trial(trial)


def test_an_unknown_variant_is_refused(tmp_path):
    params = make_params(head="dve", schedule="sometimes")
    trial = write_trial(tmp_path, "t", params, result_rows([(1, 1)]))
    with pytest.raises(AnalysisError, match=f"{trial}: unknown DVEPPO variant.*'sometimes'"):
        R.load_trial(trial)


def test_malformed_files_are_refused_with_the_path(tmp_path):
    trial = write_trial(tmp_path, "t", make_params(), result_rows([(1, 1), (2, 2), (3, 3)]))
    lines = (trial / "result.json").read_text().splitlines(keepends=True)
    (trial / "result.json").write_text(lines[0] + lines[1][:40] + "\n" + lines[2])
    with pytest.raises(AnalysisError, match=f"{trial / 'result.json'}: line 2: malformed JSON"):
        R.load_trial(trial)
    (trial / "result.json").write_text("[1, 2]\n")
    with pytest.raises(AnalysisError, match="line 1: malformed result row"):
        R.load_trial(trial)
    (trial / "params.json").write_text("{not json")
    with pytest.raises(AnalysisError, match=f"{trial / 'params.json'}: unreadable or malformed"):
        R.load_trial(trial)


def test_an_unfinished_last_line_is_ignored_with_a_warning(tmp_path):
    trial = write_trial(tmp_path, "t", make_params(), result_rows([(1, 1), (2, 2), (3, 3)]))
    text = (trial / "result.json").read_text()
    (trial / "result.json").write_text(text[: len(text) - 30])  # being written
    with pytest.warns(R.ResultsWarning, match="unfinished last line 3"):
        loaded = R.load_trial(trial)
    assert loaded.rows["training_iteration"].tolist() == [1, 2]


def test_a_metric_never_reported_names_the_trial_and_the_key(tmp_path):
    trial = R.load_trial(write_trial(tmp_path, "t", make_params(), result_rows([(1, 1)] * 3)))
    with pytest.raises(
        R.IncompleteTrialError,
        match=f"{tmp_path / 't'}: never reported evaluation/env_runners/episode_return_mean, "
        "the metric of the unseen test levels .*; evaluation never ran",
    ):
        R.final_metrics(trial, "test", 3)
    assert R.final_metrics(trial, "train", 3).total_reward == 1.0


def test_an_output_path_that_is_a_file_is_refused(paper_runs, tmp_path):
    table = R.table1(R.find_trials([paper_runs]), "test", 1)
    target = tmp_path / "out"
    target.write_text("not a dir")
    with pytest.raises(AnalysisError, match=f"{target}: output path exists and is not a directory"):
        R.write_table(table, target)
    with pytest.raises(AnalysisError, match=f"{target}: output path exists"):
        R.plot_learning_curves(R.find_trials([paper_runs]), target)
    assert target.read_text() == "not a dir"


def test_a_failed_write_leaves_the_existing_table(paper_runs, tmp_path, monkeypatch):
    table = R.table1(R.find_trials([paper_runs]), "test", 1)
    out = tmp_path / "out"
    out.mkdir()
    (out / "table1.md").write_text("the good old table\n")
    (out / "table1.csv").write_text("old,csv\n")

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(os, "replace", fail)
        with pytest.raises(AnalysisError, match=f"{out}: cannot write the outputs.*No space"):
            R.write_table(table, out)
    assert (out / "table1.md").read_text() == "the good old table\n"
    assert (out / "table1.csv").read_text() == "old,csv\n"
    assert sorted(p.name for p in out.iterdir()) == ["table1.csv", "table1.md"]  # no temp files
    with pytest.raises(KeyError):  # a table that cannot be rendered: nothing is written
        R.write_table(table.drop(columns="levels"), out)
    assert (out / "table1.md").read_text() == "the good old table\n"
