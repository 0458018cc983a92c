"""The public API of dve_rllib.experiments: load, parse, check, prepare, run.

All but the last test start nothing; the last (slow) trains one tiny DVEPPO
iteration on the session's cluster and resumes the finished experiment.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import yaml

from dve_rllib import experiments
from tests.experiments.specs import error_of, minimal
from tests.fresh_interpreter import modules_loaded_by, top_level
from tests.integration.small import tiny_experiment_spec

TWO = textwrap.dedent(
    """\
    first:
      env: CartPole-v1
      run: PPO
      stop: {training_iteration: 100}
      checkpoint_config: {checkpoint_frequency: 50}
      config: {num_env_runners: 0, env_config: {a: 1}}
    second:
      env: CartPole-v1
      run: PPO
      config: {num_env_runners: 0}
    """
)


@pytest.fixture
def two(tmp_path: Path) -> Path:
    path = tmp_path / "two.yaml"
    path.write_text(TWO)
    return path


def test_importing_the_package_imports_neither_ray_nor_the_cli() -> None:
    loaded = modules_loaded_by("import dve_rllib.experiments")
    assert top_level(loaded, ("ray",)) == []
    assert not [m for m in loaded if m.startswith("dve_rllib.cli")]


def test_load_applies_the_overrides_to_every_experiment(two: Path) -> None:
    specs = experiments.load(
        two,
        stop={"training_iteration": 2},
        config={"env_config": {"b": 2}},
        storage_path="out",
        num_samples=3,
        checkpoint_freq=5,
        checkpoint_at_end=True,
    )
    assert [s.name for s in specs] == ["first", "second"]
    first, second = specs
    assert first.where == f"{two}: experiment 'first'"
    assert first.stop == second.stop == {"training_iteration": 2}  # replaced
    assert first.config == {"num_env_runners": 0, "env_config": {"a": 1, "b": 2}}  # merged
    assert first.checkpoint == {"checkpoint_frequency": 5, "checkpoint_at_end": True}
    assert (first.num_samples, first.storage_path) == (3, "out")


def test_load_without_overrides_keeps_the_files_values(two: Path) -> None:
    first, _ = experiments.load(two)
    assert first.stop == {"training_iteration": 100}
    assert first.checkpoint == {"checkpoint_frequency": 50}


def test_parse_names_its_source_in_messages() -> None:
    [spec] = experiments.parse({"exp": minimal()})
    assert spec.where == "<dict>: experiment 'exp'"
    message = error_of(experiments.parse, {"exp": minimal(stopp={})}, source="mine")
    assert message.startswith("mine: experiment 'exp': unknown key 'stopp'")


def test_errors_are_value_errors_with_the_clis_message(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="nope.yaml: no such file"):
        experiments.load(tmp_path / "nope.yaml")
    message = error_of(experiments.load, tmp_path / "nope.yaml", stop={"training_iteration": "2"})
    assert message == f"{tmp_path / 'nope.yaml'}: no such file"


def test_check_prepares_a_file_or_specs(two: Path, tmp_path: Path) -> None:
    prepared = experiments.check(two, storage_path=str(tmp_path / "out"))
    assert [p.spec.name for p in prepared] == ["first", "second"]
    assert all(p.algo_cls.__name__ == "PPO" for p in prepared)
    assert prepared[0].storage_path == str(tmp_path / "out")
    [again] = experiments.check(prepared[1].spec, stop={"training_iteration": 1})
    assert again.spec.stop == {"training_iteration": 1}
    assert not (tmp_path / "out").exists()


def test_check_reports_the_first_problem(two: Path) -> None:
    message = error_of(experiments.check, two, config={"lrr": 0.1})
    assert message.startswith(f"{two}: experiment 'first': unknown config key 'lrr' for PPO")


def test_run_of_a_file_with_several_experiments_needs_a_name(two: Path) -> None:
    message = error_of(experiments.run, two)
    assert message.startswith(f"{two}: 2 experiments ('first', 'second'); experiments.run runs one")
    assert "no experiment 'third'; it has 'first', 'second'" in error_of(
        experiments.run, two, name="third"
    )


def test_run_resume_refuses_overrides_the_saved_state_holds(two: Path) -> None:
    message = error_of(experiments.run, two, name="first", resume=True, stop={"x": 1})
    assert "resume=True continues the saved experiment" in message
    assert "so stop cannot change them" in message


def test_run_resume_without_saved_state_says_where_it_looked(two: Path, tmp_path: Path) -> None:
    message = error_of(
        experiments.run, two, name="first", resume=True, storage_path=str(tmp_path / "none")
    )
    assert message.startswith(f"--resume: nothing to resume at {tmp_path / 'none' / 'first'}")


def test_run_refuses_unknown_keyword_arguments(two: Path) -> None:
    with pytest.raises(TypeError, match="unexpected keyword argument 'stop_criteria'"):
        experiments.run(two, name="first", stop_criteria={})


# The tiny experiment of the integration tests: 1 CPU of the session's 2.
TINY = tiny_experiment_spec("tiny-api")


@pytest.mark.slow
def test_run_trains_a_tiny_experiment_and_returns_the_result_grid(
    ray_session, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ray.tune import ResultGrid

    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    storage = tmp_path / "results"
    results = experiments.run(path, storage_path=str(storage), checkpoint_at_end=True, verbose=0)
    assert isinstance(results, ResultGrid)
    assert len(results) == 1 and not results.errors
    [result] = results
    assert result.metrics["training_iteration"] == 1
    assert result.checkpoint is not None
    assert result.path.startswith(str(storage / "tiny-api"))
    out = capsys.readouterr().out
    assert "== tiny-api: 1 trial(s), 0 failed; results in " in out  # the summary

    # The experiment is finished: resuming it trains no more and gives the same trial.
    resumed = experiments.run(path, storage_path=str(storage), resume=True, summary=False)
    assert [r.metrics["training_iteration"] for r in resumed] == [1]
    assert f"resuming {storage / 'tiny-api'}" in capsys.readouterr().out
