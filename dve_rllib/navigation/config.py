"""The config of a NavigationEnv: its keys, their defaults, and the one check of an env_config.

``NavigationConfig.from_env_config(env_config)`` checks every key that needs
neither a file nor a built backend (a backend's own keys by name; their
values are the backend's to check), and ``check_paths`` the paths that must
exist. ``NavigationEnv`` and the driver's check (``experiments.env_configs``)
both call them.
"""

from __future__ import annotations

import difflib
import importlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.offline.savn_format import check_data_dir
from dve_rllib.options import describe, is_int, suggestion

SCENE_SAMPLING = ("savn", "partition")
# SAVN's choices first: they are the defaults.
TARGET_SAMPLING = ("instances", "classes")
TARGET_EMBEDDINGS = ("episode_file", "glove_file")

# Backend name -> the module whose make_backend(config) builds it and whose
# DEFAULT_CONFIG names its keys.
BACKEND_MODULES: Mapping[str, str] = MappingProxyType(
    {
        "savn_offline": "dve_rllib.navigation.backends.offline.backend",
        "miniworld": "dve_rllib.navigation.backends.miniworld.backend",
        "ai2thor": "dve_rllib.navigation.backends.ai2thor.backend",
    }
)

DEFAULT_CONFIG: Mapping[str, Any] = MappingProxyType(
    {
        # MiniWorld runs on any machine with the package installed; SAVN's data
        # and AI2-THOR's Unity build have to be fetched first.
        "backend": "miniworld",
        "data_dir": "data/thor_offline_data",
        "split": "train",
        "room_types": task.ROOM_TYPES,
        "scenes": None,
        "targets": None,
        "glove_path": None,
        "max_episode_steps": None,
        "scene_sampling": "savn",
        "target_sampling": "instances",
        "target_embedding": "episode_file",
        "seed": 0,
        "vector_index": None,
        "num_envs_per_env_runner": 1,
    }
)

# Path keys: (key, what it must be on disk). data_dir is the savn_offline backend's.
_PATH_KEYS = (("data_dir", "dir"), ("glove_path", "file"), ("episodes_dir", "dir"))


def check_choice(key: str, value: Any, allowed: Sequence[str]) -> str:
    """``value`` if it is one of ``allowed``; ValueError naming the key otherwise."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{key} {value!r}: allowed are {', '.join(allowed)}")
    return value


def backend_keys(backend: str) -> tuple[str, ...]:
    """The env_config keys that backend ``backend`` reads (its module's ``DEFAULT_CONFIG``)."""
    return tuple(importlib.import_module(BACKEND_MODULES[backend]).DEFAULT_CONFIG)


def _names(value: Any, key: str, check) -> tuple[str, ...] | None:
    """None, one name or a list of names as a tuple, each passed through ``check``."""
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, Sequence):
        raise ValueError(f"{key} {value!r}: expected a name or a list of names")
    return tuple(check(name) for name in value)


@dataclass(frozen=True)
class NavigationConfig:
    """A checked navigation env_config (see ``NavigationEnv`` for what each key does).

    ``options`` is the whole config with the defaults filled in, the
    backend's keys included: what the backend is built from.
    """

    backend: str
    split: str
    room_types: tuple[str, ...]
    scenes: tuple[str, ...] | None
    targets: tuple[str, ...] | None
    glove_path: str | os.PathLike | None
    max_episode_steps: int | None
    scene_sampling: str
    target_sampling: str
    target_embedding: str
    seed: int
    vector_index: int | None
    num_envs_per_env_runner: int
    options: Mapping[str, Any] = field(repr=False)

    @classmethod
    def from_env_config(cls, env_config: Mapping[str, Any] | None) -> NavigationConfig:
        """The checked config; ValueError naming the key, the value and what is allowed."""
        merged = {**DEFAULT_CONFIG, **(env_config or {})}
        backend = merged["backend"]
        if not isinstance(backend, str) or backend not in BACKEND_MODULES:
            close = difflib.get_close_matches(str(backend), BACKEND_MODULES, n=2, cutoff=0.5)
            hint = f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""
            raise ValueError(f"backend {backend!r}{hint}: allowed are {', '.join(BACKEND_MODULES)}")
        allowed = [*DEFAULT_CONFIG, *(k for k in backend_keys(backend) if k not in DEFAULT_CONFIG)]
        unknown = sorted((k for k in merged if k not in allowed), key=str)
        if unknown:
            raise ValueError(
                f"navigation env_config keys {unknown} (backend {backend!r}): allowed are "
                f"{', '.join(allowed)}{suggestion(unknown[0], allowed)}"
            )
        split = task.check_split(merged["split"])
        scene_sampling = check_choice("scene_sampling", merged["scene_sampling"], SCENE_SAMPLING)
        target_sampling = check_choice(
            "target_sampling", merged["target_sampling"], TARGET_SAMPLING
        )
        target_embedding = check_choice(
            "target_embedding", merged["target_embedding"], TARGET_EMBEDDINGS
        )
        max_steps = merged["max_episode_steps"]
        if max_steps is not None and (not is_int(max_steps) or max_steps < 1):
            raise ValueError(f"max_episode_steps {max_steps!r}: expected a positive int or null")
        room_types = _names(merged["room_types"], "room_types", task.check_room_type)
        room_types = tuple(dict.fromkeys(room_types or ()))
        if not room_types:
            raise ValueError("room_types: expected at least one of " + ", ".join(task.ROOM_TYPES))
        targets = _names(merged["targets"], "targets", task.check_target)
        scenes = _names(merged["scenes"], "scenes", str)
        for key, _ in _PATH_KEYS:
            value = merged.get(key)
            if value is not None and not isinstance(value, str | os.PathLike):
                raise ValueError(f"{key} is {describe(value)} {value!r}; must be a path")
        num_envs = int(merged["num_envs_per_env_runner"])
        if num_envs < 1:
            raise ValueError(
                f"num_envs_per_env_runner {merged['num_envs_per_env_runner']!r}: expected >= 1"
            )
        return cls(
            backend=backend,
            split=split,
            room_types=room_types,
            scenes=scenes,
            targets=targets,
            glove_path=merged["glove_path"],
            max_episode_steps=None if max_steps is None else int(max_steps),
            scene_sampling=scene_sampling,
            target_sampling=target_sampling,
            target_embedding=target_embedding,
            seed=int(merged["seed"]),
            vector_index=merged["vector_index"],
            num_envs_per_env_runner=num_envs,
            options=MappingProxyType(merged),
        )

    def check_paths(self) -> None:
        """FileNotFoundError for a path that is not there: savn_offline's data_dir,
        ``glove_path`` (a file) and ``episodes_dir`` (a directory)."""
        if self.backend == "savn_offline":
            check_data_dir(self.options["data_dir"] or DEFAULT_CONFIG["data_dir"])
        for key, must_be in _PATH_KEYS[1:]:
            value = self.options.get(key)
            if value is None:
                continue
            path = Path(value).expanduser()
            if not (path.is_file() if must_be == "file" else path.is_dir()):
                kind = "file" if must_be == "file" else "directory"
                raise FileNotFoundError(f"{key} {str(path)!r}: no such {kind}")
