"""NavigationConfig: the one check of a navigation env_config, in the env and in the driver."""

from __future__ import annotations

import pytest

from dve_rllib.experiments.env_configs import check_env_config
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.navigation import task
from dve_rllib.navigation.config import DEFAULT_CONFIG, NavigationConfig, backend_keys
from dve_rllib.navigation.env import NavigationEnv


def test_the_defaults_resolve():
    config = NavigationConfig.from_env_config(None)
    assert config.backend == DEFAULT_CONFIG["backend"] == "miniworld"
    assert config.room_types == task.ROOM_TYPES
    assert config.scenes is None and config.targets is None
    assert dict(config.options) == dict(DEFAULT_CONFIG)


def test_names_become_tuples_and_room_types_lose_repeats():
    config = NavigationConfig.from_env_config(
        {"room_types": ["kitchen", "kitchen", "bedroom"], "scenes": "miniworld_kitchen_1"}
    )
    assert config.room_types == ("kitchen", "bedroom")
    assert config.scenes == ("miniworld_kitchen_1",)
    assert NavigationConfig.from_env_config({"targets": "Toaster"}).targets == ("Toaster",)


def test_a_backends_own_keys_are_allowed_and_other_keys_refused():
    assert "frame_width" in backend_keys("miniworld")
    assert "images_file_name" in backend_keys("savn_offline")
    NavigationConfig.from_env_config({"backend": "miniworld", "frame_width": 32})
    with pytest.raises(ValueError, match=r"\['frame_widht'\].*did you mean 'frame_width'"):
        NavigationConfig.from_env_config({"backend": "miniworld", "frame_widht": 32})
    with pytest.raises(ValueError, match=r"\['frame_width'\] \(backend 'savn_offline'\)"):
        NavigationConfig.from_env_config({"backend": "savn_offline", "frame_width": 32})


@pytest.mark.parametrize(
    ("env_config", "message"),
    [
        ({"backend": "savn_ofline"}, "backend 'savn_ofline' (did you mean 'savn_offline'?)"),
        ({"split": "dev"}, "split 'dev': allowed are"),
        ({"room_types": []}, "room_types: expected at least one of"),
        ({"room_types": ["garage"]}, "room type 'garage': allowed are"),
        ({"targets": ["Unicorn"]}, "target class 'Unicorn': allowed are"),
        ({"max_episode_steps": True}, "max_episode_steps True: expected a positive int or null"),
        ({"num_envs_per_env_runner": 0}, "num_envs_per_env_runner 0: expected >= 1"),
        ({"glove_path": 5}, "glove_path is a number 5; must be a path"),
        ({"scenes": 5}, "scenes 5: expected a name or a list of names"),
        ({"seed": 1, "sed": 2}, "did you mean 'seed'?"),
    ],
)
def test_env_and_driver_give_the_same_one_line_error(env_config, message):
    with pytest.raises(ValueError) as raised:
        NavigationEnv(env_config)
    assert message in str(raised.value)
    with pytest.raises(ExperimentError) as caught:
        check_env_config("navigation", {"env_config": env_config}, "nav.yaml")
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_missing_paths_are_the_same_error_in_env_and_driver(tmp_path):
    missing = str(tmp_path / "none.json")
    with pytest.raises(FileNotFoundError, match="glove_path .*none.json': no such file"):
        NavigationEnv({"glove_path": missing})
    with pytest.raises(ExperimentError, match="glove_path .*none.json': no such file"):
        check_env_config("navigation", {"env_config": {"glove_path": missing}}, "nav.yaml")
    config = NavigationConfig.from_env_config(
        {"backend": "savn_offline", "data_dir": str(tmp_path), "episodes_dir": f"{tmp_path}/none"}
    )
    with pytest.raises(FileNotFoundError, match="episodes_dir .*none': no such directory"):
        config.check_paths()
