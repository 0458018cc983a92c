"""Where SAVN's episode code decides details the task description leaves open.

allenai/savn ``episodes/basic_episode.py`` (training): the target is
``random.choice`` over one entry per objectId of the scene's
``visible_object_map.json`` whose type is a target, so a class with k
instances is k times as likely (``target_sampling: instances``, the default;
``classes`` is uniform over classes). ``episodes/test_val_episode.py``
(val/test): the "target" input is the pickle's own ``glove_embedding``
(``target_embedding: episode_file``, the default; ``glove_file`` uses the
GloVe file's vector).
"""

from __future__ import annotations

import numpy as np
import pytest

from dve_rllib.experiments.env_configs import check_env_config
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.navigation import task
from dve_rllib.navigation.backends.offline import savn_format
from dve_rllib.navigation.env import NavigationEnv
from dve_rllib.navigation.lattice import HORIZONS, state_key
from tests.navigation.savn_tiny_data import FREE_CELLS, C, D

SCENE = "FloorPlan2_physics"
DRAWS = 2000


@pytest.fixture(scope="module")
def three_to_one(tmp_path_factory):
    """A kitchen with 3 Toasters and 1 Microwave (SAVN-format data_dir)."""
    data_dir = tmp_path_factory.mktemp("three_to_one") / "thor_offline_data"
    successors = savn_format.successors_on_grid(FREE_CELLS)
    seen_at_c = [state_key(*C, 0, h) for h in HORIZONS]
    visible = {
        "Toaster|+00.50|+00.90|+01.25": seen_at_c,
        "Microwave|-00.20|+00.10|-01.00": [state_key(*D, 180, 30)],
        "Toaster|+00.40|+00.90|+01.25": seen_at_c,
        "Chair|+00.10|+00.00|+00.30": [state_key(*D, 0, 0)],  # not a target class
        "Toaster|+00.30|+00.90|+01.25": seen_at_c,
    }
    zeros = np.zeros(savn_format.FEATURE_SHAPE, np.float32)
    savn_format.write_scene(data_dir, SCENE, successors, visible, {k: zeros for k in successors})
    return data_dir


def toaster_share(data_dir, glove_path, **options) -> float:
    env = NavigationEnv(
        {
            "backend": "savn_offline",
            "data_dir": str(data_dir),
            "glove_path": str(glove_path),
            "room_types": ["kitchen"],
            "scenes": [SCENE],
            "targets": ["Toaster", "Microwave"],
            "seed": 11,
            **options,
        }
    )
    targets = [env.reset()[1]["target"] for _ in range(DRAWS)]
    assert set(targets) == {"Toaster", "Microwave"}
    return targets.count("Toaster") / DRAWS


def test_training_targets_are_drawn_per_instance_by_default(three_to_one, tiny):
    # 3:1 -> 0.75 (binomial sd 0.0097 at 2000 draws; 0.5 would be 25 sd away).
    assert toaster_share(three_to_one, tiny.glove_path) == pytest.approx(0.75, abs=0.03)
    assert toaster_share(
        three_to_one, tiny.glove_path, target_sampling="instances"
    ) == pytest.approx(0.75, abs=0.03)


def test_classes_option_draws_uniformly_over_classes(three_to_one, tiny):
    share = toaster_share(three_to_one, tiny.glove_path, target_sampling="classes")
    assert share == pytest.approx(0.5, abs=0.03)


def write_val_episodes(episodes_dir, embedding):
    savn_format.write_episode_file(
        savn_format.episode_file_path(episodes_dir, "kitchen", "val"),
        [
            {
                "scene": "FloorPlan21_physics",
                "goal_object_type": "Toaster",
                "task_data": ["Toaster|+00.50|+00.90|+01.25"],
                "state": state_key(*D, 0, 0),
                "glove_embedding": embedding,
            }
        ],
    )


def val_env(tiny, episodes_dir, **options):
    return NavigationEnv(
        tiny.config(
            split="val",
            scenes=["FloorPlan21_physics"],
            episodes_dir=str(episodes_dir),
            **options,
        )
    )


def test_val_episodes_feed_the_pickles_embedding(tiny, tmp_path):
    # SAVN's pickles carry their own vector; make it differ from the GloVe file's.
    pickled = np.random.default_rng(5).standard_normal(task.GLOVE_DIM).astype(np.float32)
    write_val_episodes(tmp_path, pickled)
    obs, info = val_env(tiny, tmp_path).reset()
    assert info["target"] == "Toaster"
    np.testing.assert_array_equal(obs["target"], pickled)

    glove_env = val_env(tiny, tmp_path, target_embedding="glove_file")
    obs = glove_env.reset()[0]
    np.testing.assert_array_equal(obs["target"], glove_env.glove["Toaster"])
    assert not np.allclose(obs["target"], pickled)


def test_an_episode_without_embedding_names_the_file_and_the_option(tiny, tmp_path):
    write_val_episodes(tmp_path, None)
    with pytest.raises(
        ValueError, match="kitchen_val.pkl episode 0 .*target_embedding: glove_file"
    ):
        val_env(tiny, tmp_path).reset()
    env = val_env(tiny, tmp_path, target_embedding="glove_file")
    np.testing.assert_array_equal(env.reset()[0]["target"], env.glove["Toaster"])


@pytest.mark.parametrize(
    ("key", "value", "allowed"),
    [
        ("target_sampling", "uniform", "instances, classes"),
        ("target_embedding", "pickle", "episode_file, glove_file"),
    ],
)
def test_bad_choices_are_one_line_errors_in_env_and_driver(tiny, key, value, allowed):
    with pytest.raises(ValueError, match=f"{key} '{value}': allowed are {allowed}"):
        NavigationEnv(tiny.config(**{key: value}))
    with pytest.raises(ExperimentError) as caught:
        check_env_config("navigation", {"env_config": {key: value}}, "nav.yaml")
    message = str(caught.value)
    assert "\n" not in message and "nav.yaml" in message
    assert f"{key} '{value}': allowed are {allowed}" in message
