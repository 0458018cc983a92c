"""The "savn_offline" backend: SAVN's scenes and episodes, read from its offline data.

``make_backend(config)`` returns a ``SavnOfflineBackend`` over the files
that ``savn_format`` reads; its config keys are ``DEFAULT_CONFIG``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.offline.savn_format import (
    FEATURE_SHAPE,
    FEATURES_FILE,
    GLOVE_FILE,
    SAVN_IMAGES_URL,
    SavnEpisode,
    StateObservations,
    check_data_dir,
    episode_file_path,
    load_episode_file,
    load_scene,
    observation_kind,
)
from dve_rllib.navigation.lattice import LatticeScene

# The config keys this backend reads, with their defaults (see SavnOfflineBackend).
DEFAULT_CONFIG: dict[str, Any] = {
    "data_dir": "data/thor_offline_data",
    "images_file_name": FEATURES_FILE,
    "episodes_dir": None,
    "feature_cache_size": 128,
}


class SavnOfflineBackend:
    """The "savn_offline" backend: SAVN's scenes from its offline data, loaded once and cached.

    Config keys: ``data_dir`` (SAVN's data/thor_offline_data; default
    "data/thor_offline_data" relative to the working directory, as SAVN),
    ``images_file_name`` (SAVN's name: "resnet18_featuremap.hdf5" or
    "images.hdf5"), ``episodes_dir`` (optional: SAVN's test_val_split/ folder,
    whose episodes then replace generated ones in val and test),
    ``feature_cache_size`` (states per scene kept in memory, default 128).
    """

    name = "savn_offline"

    def __init__(self, config: Mapping[str, Any]):
        self.data_dir = check_data_dir(config.get("data_dir") or DEFAULT_CONFIG["data_dir"])
        self.images_file_name = str(
            config.get("images_file_name") or DEFAULT_CONFIG["images_file_name"]
        )
        self.kind = observation_kind(self.images_file_name)
        episodes_dir = config.get("episodes_dir")
        self.episodes_dir = (
            None if episodes_dir is None else Path(episodes_dir).expanduser().absolute()
        )
        if self.episodes_dir is not None and not self.episodes_dir.is_dir():
            raise FileNotFoundError(
                f"episodes_dir {str(self.episodes_dir)!r} does not exist (SAVN's episode files "
                "are the test_val_split/ folder of the allenai/savn repository)"
            )
        self.cache_size = int(
            config.get("feature_cache_size", DEFAULT_CONFIG["feature_cache_size"])
        )
        self._scenes: dict[str, LatticeScene] = {}
        self._episodes: dict[tuple[str, str], list[SavnEpisode]] = {}

    def scene_names(self, split: str, room_type: str) -> list[str]:
        return task.scene_names(split, room_type)

    def load_scene(self, name: str) -> LatticeScene:
        scene = self._scenes.get(name)
        if scene is None:
            scene = load_scene(
                self.data_dir, name, task.room_type_of(name), self.images_file_name, self.cache_size
            )
            self._scenes[name] = scene
        return scene

    def observation_space(self):
        if self.kind == "features":
            return gym.spaces.Box(-np.inf, np.inf, FEATURE_SHAPE, np.float32)
        shape = self._frame_shape()
        return gym.spaces.Box(0, 255, shape, np.uint8)

    def _frame_shape(self) -> tuple[int, ...]:
        # The frames' size is whatever SAVN rendered (300 x 300): read it from
        # the first scene that has an images file.
        for folder in sorted(self.data_dir.iterdir()):
            path = folder / self.images_file_name
            if path.is_file():
                observations = StateObservations(path, "images", 0)
                try:
                    keys = observations.keys()
                    if keys:
                        return tuple(observations(keys[0]).shape)
                finally:
                    observations.close()
        raise FileNotFoundError(
            f"no scene folder in {str(self.data_dir)!r} has {self.images_file_name!r} "
            f"(SAVN's data with images: {SAVN_IMAGES_URL})"
        )

    def glove_path(self) -> Path | None:
        """SAVN's GloVe file next to the scenes (data/thor_glove/glove_map300d.hdf5), if there."""
        path = self.data_dir.parent / "thor_glove" / GLOVE_FILE
        return path if path.is_file() else None

    def fixed_episodes(self, split: str, room_type: str) -> list[SavnEpisode] | None:
        """SAVN's val/test episodes of a room type, if ``episodes_dir`` is set; else None."""
        if self.episodes_dir is None or split == "train":
            return None
        key = (split, room_type)
        if key not in self._episodes:
            self._episodes[key] = load_episode_file(
                episode_file_path(self.episodes_dir, room_type, split)
            )
        return self._episodes[key]

    def close(self) -> None:
        for scene in self._scenes.values():
            close = getattr(scene.observe, "close", None)
            if close is not None:
                close()
        self._scenes.clear()


def make_backend(config: Mapping[str, Any]) -> SavnOfflineBackend:
    """The backend registry's entry point (``env.make_backend("savn_offline", config)``)."""
    return SavnOfflineBackend(config)
