"""benchmarks/navigation_study.py's pure parts: round bookkeeping, aggregation, the verdict."""

from __future__ import annotations

import json
import math

import pytest

from tests.benchmarks.scripts import load_script

study = load_script("navigation_study")


def run(method, seed, evals):
    state = study.new_run_state(method, seed)
    for steps, success, spl, wall in evals:
        state["evals"].append(
            {
                "env_steps": steps,
                "success": success,
                "spl": spl,
                "total_reward": success,
                "wall_s": wall,
            }
        )
    state["env_steps"] = evals[-1][0] if evals else 0
    return state


def test_the_run_with_fewest_chunks_goes_next_and_a_new_round_opens_when_all_are_level():
    states = [run("a3c", 0, []), run("a3c", 1, []), run("dve_a3c", 0, [])]
    assert study.next_run(states) == (0, True)
    states[0] = run("a3c", 0, [(100, 0.1, 0.1, 5.0)])
    assert study.next_run(states) == (1, False)  # mid-round (also after a kill)
    states[1] = run("a3c", 1, [(100, 0.1, 0.1, 5.0)])
    states[2] = run("dve_a3c", 0, [(100, 0.1, 0.1, 5.0)])
    assert study.next_run(states) == (0, True)
    with pytest.raises(ValueError):
        study.next_run([])


def test_the_budget_counts_finished_chunks_and_expects_the_longest_recent_round():
    states = [
        run("a3c", 0, [(100, 0, 0, 10.0), (200, 0, 0, 30.0)]),
        run("a3c", 1, [(100, 0, 0, 20.0)]),  # round 2 not finished
    ]
    assert study.used_seconds(states) == 60.0
    assert study.round_seconds(states) == [30.0]  # 10 + 20; round 2 incomplete
    assert study.round_fits(states, budget_s=90.0)  # 60 used + 30 expected
    assert not study.round_fits(states, budget_s=89.0)
    fresh = [run("a3c", 0, [])]
    assert study.round_fits(fresh, budget_s=1.0)  # the first round always starts
    assert not study.round_fits(fresh, budget_s=0.0)


def test_aggregate_takes_the_rounds_every_seed_finished_with_mean_band_and_sample_std():
    states = [
        run("a3c", 0, [(100, 0.1, 0.05, 1), (200, 0.3, 0.1, 1)]),
        run("a3c", 1, [(110, 0.2, 0.05, 1), (210, 0.5, 0.2, 1)]),
        run("a3c", 2, [(120, 0.3, 0.05, 1)]),  # killed in round 2
        run("dve_a3c", 0, [(100, 0.4, 0.2, 1), (200, 0.6, 0.3, 1)]),
    ]
    curves = study.aggregate(states, ["a3c", "dve_a3c"])
    [first] = curves["a3c"]
    assert first["round"] == 1 and first["seeds"] == 3
    assert first["env_steps"] == pytest.approx(110.0)
    # success 0.1, 0.2, 0.3: mean 0.2, sample std 0.1, band 0.1 .. 0.3
    assert first["success"]["mean"] == pytest.approx(0.2)
    assert first["success"]["std"] == pytest.approx(0.1)
    assert (first["success"]["min"], first["success"]["max"]) == (0.1, 0.3)
    assert len(curves["dve_a3c"]) == 2 and math.isnan(curves["dve_a3c"][0]["spl"]["std"])
    round_, rows = study.final_rows(curves)
    assert round_ == 1 and [r["method"] for r in rows] == ["a3c", "dve_a3c"]
    table = study.table_markdown(rows, {"a3c": "A3C", "dve_a3c": "Dynamic A3C"}, round_)
    assert "| A3C | 3 | 110 | 20.0 ± 10.0 | 5.0 ± 0.0 | 0.200 ± 0.100 |" in table
    assert "| Dynamic A3C | 1 | 100 | 40.0 | 20.0 | 0.400 |" in table
    assert study.final_rows({"a3c": [], "dve_a3c": []}) == (0, [])


def point(mean, low, high, std):
    return {"mean": mean, "min": low, "max": high, "std": std}


def test_the_verdict_names_a_winner_only_where_the_seed_ranges_separate():
    labels = {"a3c": "A3C", "dve_a3c": "Dynamic A3C"}
    a = {
        "method": "a3c",
        "env_steps": 5000,
        "seeds": 3,
        "success": point(0.2, 0.1, 0.3, 0.1),
        "spl": point(0.10, 0.05, 0.15, 0.05),
    }
    b = {
        "method": "dve_a3c",
        "env_steps": 5000,
        "seeds": 2,
        "success": point(0.6, 0.5, 0.7, 0.1),
        "spl": point(0.12, 0.08, 0.16, 0.04),
    }
    text = study.verdict([a, b], labels, "2 scenes")
    assert text.startswith(
        "After 5,000 (A3C) and 5,000 (Dynamic A3C) env steps per run, means over seeds (2 scenes): "
    )
    assert "val success 60.0% for Dynamic A3C against 20.0% for A3C: Dynamic A3C ahead" in text
    assert "val SPL 12.0% for Dynamic A3C against 10.0% for A3C: no measurable difference" in text
    assert "2 seed(s) per method make this a coarse comparison" in text  # the fewer of the two
    same = {**b, "success": point(0.25, 0.2, 0.3, 0.05), "spl": a["spl"]}
    assert study.verdict([a, same], labels, "2 scenes").startswith("Null result. ")
    assert "Not enough finished rounds" in study.verdict([a], labels, "x")


def test_a_resumed_study_refuses_other_settings(tmp_path):
    plan = {"methods": ["a3c"], "seeds": [0], "chunk": 10}
    study.check_plan(tmp_path, plan)  # nothing saved yet
    study.write_json(tmp_path / "study.json", {"plan": plan})
    study.check_plan(tmp_path, plan)
    with pytest.raises(SystemExit, match="saved with other settings \\(chunk\\)"):
        study.check_plan(tmp_path, {**plan, "chunk": 20})
    assert json.loads((tmp_path / "study.json").read_text()) == {"plan": plan}
    assert not list(tmp_path.glob("*.tmp"))
    saved = run("a3c", 0, [(100, 0.5, 0.25, 3.0)])
    (tmp_path / "runs" / "a3c-s0").mkdir(parents=True)
    study.write_json(tmp_path / "runs" / "a3c-s0" / "state.json", saved)
    states = study.load_states(tmp_path, ["a3c"], [0, 1])
    assert states == [saved, study.new_run_state("a3c", 1)]


def test_an_iteration_without_a_sample_counts_zero_env_steps():
    assert study.sampled_env_steps({"env_runners": {"num_env_steps_sampled": 120.0}}) == 120
    assert study.sampled_env_steps({"env_runners": {"num_env_steps_sampled": math.nan}}) == 0
    assert study.sampled_env_steps({"env_runners": {}}) == 0
    assert study.sampled_env_steps({}) == 0
