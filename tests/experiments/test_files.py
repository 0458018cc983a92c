"""Experiment files: YAML and JSON, parsing into ExperimentSpecs, overrides.

Nothing here starts Ray. Parsing imports ray.tune (checkpoint_config is
checked by `tune.CheckpointConfig`).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dve_rllib.experiments import files, schema
from tests.experiments.specs import SOURCE, error_of, minimal, parse, write

# --------------------------------------------------------------------------
# YAML and JSON
# --------------------------------------------------------------------------


def test_load_yaml_reads_an_experiment_file(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        cartpole:
          env: CartPole-v1
          run: PPO
          stop: {training_iteration: 2}
          config:
            lr: 1e-4
            gamma: 9.9E-1
            train_batch_size_per_learner: 256
            explore: true
        """,
    )
    config = files.load_yaml(path)["cartpole"]["config"]
    # PyYAML alone reads 1e-4 as the string '1e-4' (YAML 1.1 wants a dot).
    assert config == {
        "lr": 1e-4,
        "gamma": 0.99,
        "train_batch_size_per_learner": 256,
        "explore": True,
    }


def test_load_yaml_missing_file(tmp_path: Path) -> None:
    message = error_of(files.load_yaml, tmp_path / "nope.yaml")
    assert "nope.yaml" in message and "no such file" in message


def test_load_yaml_directory(tmp_path: Path) -> None:
    assert "is a directory" in error_of(files.load_yaml, tmp_path)


def test_load_yaml_malformed(tmp_path: Path) -> None:
    path = write(tmp_path, "exp:\n  env: [CartPole-v1\n  run: PPO\n")
    message = error_of(files.load_yaml, path)
    assert "x.yaml: malformed YAML" in message and "line" in message


def test_load_yaml_rejects_duplicate_keys(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        exp:
          env: CartPole-v1
          config: {lr: 0.1}
          config: {gamma: 0.9}
        """,
    )
    message = error_of(files.load_yaml, path)
    assert "found duplicate key 'config' at line 5" in message and "x.yaml: " in message
    assert "\n" not in message  # one line, not PyYAML's several


def test_load_yaml_allows_overriding_merged_keys(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        base: &base {lr: 0.1, gamma: 0.9}
        exp:
          <<: *base
          lr: 0.2
        """,
    )
    assert files.load_yaml(path)["exp"] == {"lr": 0.2, "gamma": 0.9}


def test_parse_json_option() -> None:
    assert files.parse_json_option('{"a": {"b": 1}}', "--config") == {"a": {"b": 1}}


def test_parse_json_option_bad_json() -> None:
    message = error_of(files.parse_json_option, "{training_iteration: 1}", "--stop")
    assert message.startswith("--stop: invalid JSON") and "column 2" in message


def test_parse_json_option_not_an_object() -> None:
    message = error_of(files.parse_json_option, "[1, 2]", "--config")
    assert "--config: expected a JSON object, got a list" in message


# --------------------------------------------------------------------------
# Experiments
# --------------------------------------------------------------------------


def test_parse_full_experiment() -> None:
    spec = parse(
        {
            "env": "CartPole-v1",
            "run": "PPO",
            "stop": {"training_iteration": 3, "env_runners/episode_return_mean": 150.0},
            "config": {"lr": {"grid_search": [0.1, 0.01]}, "env_config": {"a": 1}},
            "checkpoint_config": {"checkpoint_frequency": 2, "num_to_keep": 3},
            "checkpoint_at_end": True,
            "num_samples": 4,
            "storage_path": "results",
            "max_failures": -1,
            "scheduler": {"type": "async_hyperband", "max_t": 10},
            "metric": "env_runners/episode_len_mean",
            "mode": "min",
        },
        name="cartpole",
    )
    assert spec.where == "x.yaml: experiment 'cartpole'"
    assert spec.stop == {"training_iteration": 3, "env_runners/episode_return_mean": 150.0}
    assert spec.checkpoint == {
        "checkpoint_frequency": 2,
        "num_to_keep": 3,
        "checkpoint_at_end": True,
    }
    assert spec.scheduler == ("async_hyperband", {"max_t": 10})
    assert (spec.num_samples, spec.max_failures, spec.storage_path) == (4, -1, "results")
    assert (spec.metric, spec.mode) == ("env_runners/episode_len_mean", "min")


def test_parse_defaults() -> None:
    spec = parse(minimal())
    assert (spec.stop, spec.config, spec.checkpoint) == ({}, {}, {})
    assert (spec.num_samples, spec.max_failures, spec.scheduler) == (1, 0, None)
    assert (spec.metric, spec.mode, spec.storage_path) == (None, None, None)


def test_parse_several_experiments_in_order() -> None:
    specs = files.parse_experiments({"b": minimal(), "a": minimal(run="APPO")}, SOURCE)
    assert [(s.name, s.run) for s in specs] == [("b", "PPO"), ("a", "APPO")]


def test_env_may_sit_in_config() -> None:
    spec = parse({"run": "PPO", "config": {"env": "CartPole-v1", "lr": 0.1}})
    assert spec.env == "CartPole-v1" and spec.config == {"lr": 0.1}


def test_legacy_checkpoint_keys() -> None:
    spec = parse(minimal(checkpoint_freq=5, keep_checkpoints_num=2, checkpoint_at_end=False))
    assert spec.checkpoint == {
        "checkpoint_frequency": 5,
        "num_to_keep": 2,
        "checkpoint_at_end": False,
    }


def test_scheduler_by_name() -> None:
    assert parse(minimal(scheduler="fifo")).scheduler == ("fifo", {})


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (None, "got an empty file"),
        ([{"env": "CartPole-v1"}], "got a list"),
        ("PPO", "got a string"),
        (minimal(), "looks like a single experiment"),
        ({1: minimal()}, "experiment names must be strings"),
        ({"exp": ["env", "run"]}, "experiment 'exp': must be a mapping"),
    ],
)
def test_top_level_errors(data: object, expected: str) -> None:
    message = error_of(files.parse_experiments, data, SOURCE)
    assert message.startswith("x.yaml: ") and expected in message


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (minimal(stopp={}), "unknown key 'stopp'; did you mean 'stop'?"),
        (minimal(local_dir="/tmp"), "unknown key 'local_dir' (renamed to 'storage_path')"),
        ({"run": "PPO"}, "has no 'env'"),
        ({"env": "CartPole-v1"}, "has no 'run'"),
        (minimal(run=3), "'run' is a number 3"),
        (minimal(env=""), "'env' is a string ''"),
        (minimal(config={"env": "Pendulum-v1"}), "but 'config.env' is 'Pendulum-v1'"),
        (minimal(config=[1]), "'config' must be a mapping"),
        (minimal(stop=[1]), "stop: must be a mapping of result keys to numbers, got a list"),
        (minimal(stop={"training_iteration": "10"}), "'training_iteration' is a string '10'"),
        (minimal(stop={"training_iteration": True}), "is a boolean True"),
        (minimal(stop={"env_runners": {"x": 1}}), "write nested result keys with '/'"),
        (minimal(num_samples=0), "'num_samples' is a number 0; must be an integer >= 1"),
        (minimal(num_samples=1.5), "'num_samples' is a number 1.5"),
        (minimal(max_failures=-2), "'max_failures' is a number -2"),
        (minimal(metric=1), "'metric' is a number 1"),
        (minimal(mode="maximum"), "'mode' is 'maximum'; must be 'max' or 'min'"),
        (
            minimal(checkpoint_config={"frequency": 1}),
            "unknown checkpoint_config key 'frequency'; did you mean 'checkpoint_frequency'?",
        ),
        (
            minimal(checkpoint_config={"checkpoint_at_end": "yes please"}),
            "'checkpoint_config.checkpoint_at_end' is a string 'yes please'; must be true or false",
        ),
        (minimal(checkpoint_config=5), "'checkpoint_config' must be a mapping"),
        (minimal(keep_checkpoints_num=0), "'keep_checkpoints_num' is a number 0"),
        (
            minimal(checkpoint_freq=1, checkpoint_config={"checkpoint_frequency": 2}),
            "both 'checkpoint_freq' and 'checkpoint_config.checkpoint_frequency' are set",
        ),
        (minimal(scheduler=["asha"]), "'scheduler' is a list"),
        (
            minimal(scheduler={"type": "asha", "metric": "x"}),
            "set 'metric' at the experiment level",
        ),
    ],
)
def test_experiment_errors(body: dict, expected: str) -> None:
    message = error_of(parse, body)
    assert message.startswith("x.yaml: experiment 'exp': ")
    assert expected in message


# --------------------------------------------------------------------------
# Overrides
# --------------------------------------------------------------------------


def test_deep_merge_keeps_nested_keys() -> None:
    base = {"lr": 0.1, "env_config": {"env_name": "plunder", "num_levels": 500}}
    merged = files.deep_merge(base, {"env_config": {"num_levels": 5}, "gamma": 0.9})
    assert merged == {
        "lr": 0.1,
        "gamma": 0.9,
        "env_config": {"env_name": "plunder", "num_levels": 5},
    }
    assert base["env_config"]["num_levels"] == 500  # the base is not modified


def test_deep_merge_replaces_search_spaces_whole() -> None:
    base = {"lr": {"grid_search": [0.1, 0.2]}, "gamma": {"uniform": [0.9, 0.99]}}
    merged = files.deep_merge(base, {"lr": {"uniform": [0.1, 0.2]}, "gamma": 0.95})
    assert merged == {"lr": {"uniform": [0.1, 0.2]}, "gamma": 0.95}


def test_deep_merge_replaces_non_mappings() -> None:
    assert files.deep_merge({"a": {"b": 1}}, {"a": [1]}) == {"a": [1]}


def test_apply_overrides() -> None:
    spec = parse(minimal(stop={"training_iteration": 100}, config={"env_config": {"a": 1}}))
    new = files.apply_overrides(
        spec,
        stop={"time_total_s": 60},
        config={"env_config": {"b": 2}, "env": "Pendulum-v1"},
        storage_path="out",
    )
    assert new.stop == {"time_total_s": 60}  # replaced, not merged
    assert new.config == {"env_config": {"a": 1, "b": 2}}
    assert (new.env, new.storage_path) == ("Pendulum-v1", "out")
    assert spec.stop == {"training_iteration": 100}


def test_apply_overrides_without_overrides_is_identity() -> None:
    spec = parse(minimal(config={"lr": 0.1}))
    assert files.apply_overrides(spec) == spec


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"stop": {"training_iteration": "2"}}, "--stop: 'training_iteration' is a string"),
        ({"config": {"env": 3}}, "--config: 'env' is a number 3"),
        (
            {"config": {"lr": {"grid_search": []}}},
            "config (with --config).lr: {grid_search: []} is not a valid search space",
        ),
    ],
)
def test_apply_overrides_errors(kwargs: dict, expected: str) -> None:
    assert expected in error_of(files.apply_overrides, parse(minimal()), **kwargs)


def test_apply_overrides_experiment_keys_replace_the_files() -> None:
    spec = parse(
        minimal(checkpoint_config={"checkpoint_frequency": 50, "num_to_keep": 5}, num_samples=2)
    )
    new = files.apply_overrides(
        spec,
        experiment_keys={
            "checkpoint_freq": 5,
            "checkpoint_at_end": False,
            "keep_checkpoints_num": 2,
            "num_samples": 3,
        },
    )
    assert new.checkpoint == {
        "checkpoint_frequency": 5,
        "num_to_keep": 2,
        "checkpoint_at_end": False,
    }
    assert new.num_samples == 3
    assert spec.checkpoint == {"checkpoint_frequency": 50, "num_to_keep": 5}
    assert files.apply_overrides(spec, experiment_keys={}) == spec


@pytest.mark.parametrize(
    ("keys", "expected"),
    [
        (
            {"keep_checkpoints_num": 0},
            "command line: 'keep_checkpoints_num' is a number 0; Received invalid num_to_keep",
        ),
        ({"checkpoint_freq": -1}, "'checkpoint_freq' is a number -1; checkpoint_frequency must"),
        ({"checkpoint_at_end": "yes"}, "'checkpoint_at_end' is a string 'yes'; must be true or"),
        ({"num_samples": 0}, "command line: 'num_samples' is a number 0; must be an integer >= 1"),
    ],
)
def test_apply_overrides_experiment_keys_are_checked_like_the_files(
    keys: dict, expected: str
) -> None:
    assert expected in error_of(files.apply_overrides, parse(minimal()), experiment_keys=keys)


def test_checkpoint_fields_are_tunes() -> None:
    import dataclasses

    from ray import tune

    public = [f.name for f in dataclasses.fields(tune.CheckpointConfig) if f.name[0] != "_"]
    assert list(schema.checkpoint_fields()) == public
    assert schema.checkpoint_fields()["checkpoint_at_end"] == (bool, type(None))
    # A choice Tune checks itself, its message wrapped with the key and value:
    message = error_of(parse, minimal(checkpoint_config={"checkpoint_score_order": "up"}))
    assert "'checkpoint_config.checkpoint_score_order' is a string 'up'; " in message
    assert 'checkpoint_score_order must be either "max" or "min"' in message


def test_resolve_storage_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert files.resolve_storage_path("results") == str(tmp_path / "results")
    assert files.resolve_storage_path(None) == os.path.expanduser("~/ray_results")
    assert files.resolve_storage_path("s3://bucket/runs") == "s3://bucket/runs"
    (tmp_path / "file").write_text("")
    assert "exists and is not a directory" in error_of(files.resolve_storage_path, "file")
    assert not (tmp_path / "results").exists()  # resolving creates nothing
