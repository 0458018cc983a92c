"""Search spaces in a config: their checks, stand-in values and Tune objects."""

from __future__ import annotations

import pytest

from dve_rllib.experiments import search_spaces
from tests.experiments.specs import error_of


def test_is_search_space() -> None:
    assert search_spaces.is_search_space({"grid_search": [1]})
    assert search_spaces.is_search_space({"loguniform": [1e-5, 1e-3]})
    assert not search_spaces.is_search_space({"grid_search": [1], "x": 2})
    assert not search_spaces.is_search_space({"num_levels": 5})
    assert not search_spaces.is_search_space([{"grid_search": [1]}])


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({"lr": {"grid_search": []}}, "cfg.lr: {grid_search: []} is not a valid search space"),
        ({"lr": {"choice": 0.1}}, "choice takes a non-empty list of values"),
        ({"lr": {"uniform": [0.2, 0.1]}}, "uniform takes [low, high] numbers with low < high"),
        ({"lr": {"uniform": [0.1]}}, "{uniform: [0.1]} is not a valid search space"),
        ({"lr": {"loguniform": [0, 1]}}, "loguniform takes [low, high] numbers with 0 < low"),
        ({"n": {"randint": [1.5, 4]}}, "randint takes [low, high] integers"),
        ({"a": {"b": [{"uniform": ["x", 1]}]}}, "cfg.a.b[0]: {uniform: ['x', 1]}"),
        ({"lr": {"grid_search": [1], "foo": 2}}, "'grid_search' must be the only key"),
    ],
)
def test_search_space_errors(config: dict, expected: str) -> None:
    assert expected in error_of(search_spaces.check_search_spaces, config, "cfg")


def test_search_candidates_and_representative() -> None:
    config = {
        "lr": {"grid_search": [0.1, 0.01]},
        "gamma": {"uniform": [0.9, 0.99]},
        "n": {"randint": [2, 5]},
        "env_config": {"game": {"choice": ["coinrun", "plunder"]}, "levels": 5},
        "hiddens": [[{"loguniform": [1e-4, 1e-2]}]],
    }
    assert search_spaces.search_candidates(config["n"]) == [2, 4]  # randint's high end is exclusive
    assert search_spaces.representative(config) == {
        "lr": 0.1,
        "gamma": 0.9,
        "n": 2,
        "env_config": {"game": "coinrun", "levels": 5},
        "hiddens": [[1e-4]],
    }


def test_config_variants_cover_every_candidate_once() -> None:
    config = {"lr": {"grid_search": [1, 2, 3]}, "env_config": {"g": {"choice": ["a", "b"]}}}
    variants = list(search_spaces.config_variants(config))
    assert [(path, value) for path, value, _ in variants] == [
        (None, None),
        ("lr", 2),
        ("lr", 3),
        ("env_config.g", "b"),
    ]
    assert variants[3][2] == {"lr": 1, "env_config": {"g": "b"}}
    assert config["lr"] == {"grid_search": [1, 2, 3]}  # the input is not modified


def test_to_tune_search_space() -> None:
    from ray.tune.search.sample import Categorical, Float, Integer

    space = search_spaces.to_tune_search_space(
        {
            "lr": {"grid_search": [0.1, 0.01]},
            "gamma": {"uniform": [0.9, 0.99]},
            "eps": {"loguniform": [1e-5, 1e-3]},
            "n": {"randint": [1, 4]},
            "env_config": {"game": {"choice": ["coinrun", "plunder"]}, "levels": 5},
        }
    )
    assert space["lr"] == {"grid_search": [0.1, 0.01]}
    assert isinstance(space["gamma"], Float) and (space["gamma"].lower, space["gamma"].upper) == (
        0.9,
        0.99,
    )
    assert isinstance(space["eps"], Float) and space["eps"].sampler.__class__.__name__ == (
        "_LogUniform"
    )
    assert isinstance(space["n"], Integer) and (space["n"].lower, space["n"].upper) == (1, 4)
    assert isinstance(space["env_config"]["game"], Categorical)
    assert space["env_config"]["levels"] == 5


def test_searched_keys() -> None:
    space = search_spaces.to_tune_search_space(
        {
            "lr": {"grid_search": [0.1, 0.01]},
            "_model_config": {"fcnet_hiddens": {"choice": [[16], [32]]}},
            "env_config": {"levels": 5},
            "policies": {0: "not a string key"},
        }
    )
    assert search_spaces.searched_keys(space) == ["lr", "_model_config/fcnet_hiddens"]
