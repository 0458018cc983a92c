"""The "miniworld" backend: seeded MiniWorld scenes on SAVN's lattice, rendered headless.

``make_backend(config)`` returns a ``MiniWorldBackend``; its config keys are
``DEFAULT_CONFIG`` (described in docs/navigation.md, "MiniWorld").
``make_backend`` ignores other keys (the env passes its whole config);
``MiniWorldBackend(config)`` rejects them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dve_rllib.navigation.backends.miniworld.lattice import build_lattice
from dve_rllib.navigation.backends.miniworld.scenes import (
    ROOM_TYPES,
    DoorSpec,
    ObjectSpec,
    RoomSpec,
    SceneSpec,
    classes_of_room_type,
    generate_scene_spec,
    parse_scene_name,
    scene_names,
)
from dve_rllib.navigation.backends.miniworld.world import EGL_PACKAGES, check_egl, world
from dve_rllib.navigation.lattice import (
    HORIZONS,
    ROTATIONS,
    FrameCache,
    FrameObserver,
    LatticeScene,
    parse_key,
    read_scene_cache,
    write_scene_cache,
)
from dve_rllib.navigation.task import default_glove_path
from dve_rllib.options import is_int, resolve_options

__all__ = [
    "DEFAULT_CONFIG",
    "EGL_PACKAGES",
    "MiniWorldBackend",
    "build_scene",
    "check_egl",
    "make_backend",
]

DEFAULT_CONFIG: dict[str, Any] = {
    "frame_width": 64,
    "frame_height": 64,
    "camera_height": 1.2,
    "field_of_view": 75.0,
    "agent_radius": 0.4,
    "visible_distance": 1.5,
    "frame_cache_size": 4096,
    "cache_dir": None,
}
# Bumped whenever the layout or lattice rules change, so stale disk caches are not reused.
_BUILD_VERSION = 1
# Free-point layouts with fewer cells than this are re-rolled (next attempt seed).
_MIN_CELLS = 12
_MIN_CLASSES = 2
_MAX_ATTEMPTS = 20


def _resolve_config(config: Mapping[str, Any] | None, strict: bool = True) -> dict[str, Any]:
    # Not strict: the NavigationEnv hands over its whole config (backend, split, seed, ...).
    resolved = resolve_options(config, DEFAULT_CONFIG, unknown="raise" if strict else "drop")
    for key in ("frame_width", "frame_height"):
        value = resolved[key]
        if not is_int(value) or value < 8:
            raise ValueError(f"{key} {value!r}: allowed are integers >= 8")
        resolved[key] = int(value)
    for key in ("camera_height", "agent_radius", "visible_distance"):
        if not float(resolved[key]) > 0:
            raise ValueError(f"{key} {resolved[key]!r}: allowed are positive numbers (metres)")
        resolved[key] = float(resolved[key])
    if not 10 <= float(resolved["field_of_view"]) <= 150:
        raise ValueError(
            f"field_of_view {resolved['field_of_view']!r}: allowed are 10-150 (vertical degrees)"
        )
    resolved["field_of_view"] = float(resolved["field_of_view"])
    return resolved


def build_scene(
    spec: SceneSpec, config: Mapping[str, Any] | None = None, _cache=None
) -> LatticeScene:
    """The ``LatticeScene`` of a spec (any spec, e.g. a hand-made room in a test)."""
    config = _resolve_config(config)
    successors, visible = build_lattice(spec, config)
    return _scene(
        spec, config, successors, visible, _cache or FrameCache(config["frame_cache_size"])
    )


def _scene(spec, config, successors, visible, cache: FrameCache) -> LatticeScene:
    def render(key: str) -> np.ndarray:
        renderer = world(config)
        renderer.load(spec, config["camera_height"], config["field_of_view"])
        renderer.set_state(parse_key(key))
        return renderer.frame()

    return LatticeScene(
        name=spec.name,
        room_type=spec.room_type,
        successors=successors,
        visible_objects=visible,
        observe=FrameObserver(spec.name, successors, cache, render),
    )


class MiniWorldBackend:
    """Seeded MiniWorld scenes in SAVN's split, built once per process (and cached)."""

    def __init__(self, config: Mapping[str, Any] | None = None, strict: bool = True):
        self.config = _resolve_config(config, strict)
        self._scenes: dict[str, LatticeScene] = {}
        self._specs: dict[str, SceneSpec] = {}
        self._frames = FrameCache(self.config["frame_cache_size"])

    @staticmethod
    def scene_names(split: str, room_type: str | None = None) -> list[str]:
        """SAVN's split: ids 1-20 train, odd 21-29 val, even 22-30 test, per room type."""
        return scene_names(split, room_type)

    @staticmethod
    def room_types() -> tuple[str, ...]:
        return ROOM_TYPES

    @staticmethod
    def object_classes(room_type: str) -> tuple[str, ...]:
        """The SAVN classes placed in scenes of ``room_type``."""
        return classes_of_room_type(room_type)

    def observation_space(self):
        shape = (self.config["frame_height"], self.config["frame_width"], 3)
        return gym.spaces.Box(low=0, high=255, shape=shape, dtype=np.uint8)

    @staticmethod
    def glove_path() -> Path:
        """The GloVe vectors of SAVN's 16 classes shipped with the package."""
        return default_glove_path()

    def close(self) -> None:
        """Forget the built scenes and frames (the process's MiniWorld world stays)."""
        self._scenes.clear()
        self._specs.clear()
        self._frames.frames.clear()

    def spec(self, name: str) -> SceneSpec:
        """The layout of a scene (after the re-rolls ``load_scene`` made)."""
        if name not in self._specs:
            self.load_scene(name)
        return self._specs[name]

    def load_scene(self, name: str) -> LatticeScene:
        """The scene of a name like ``"miniworld_kitchen_7"``; ValueError for another name."""
        if name in self._scenes:
            return self._scenes[name]
        parse_scene_name(name)
        cached = self._read_cache(name)
        if cached is not None:
            spec, successors, visible = cached
        else:
            spec, successors, visible = self._build(name)
            self._write_cache(name, spec, successors, visible)
        self._specs[name] = spec
        scene = _scene(spec, self.config, successors, visible, self._frames)
        self._scenes[name] = scene
        return scene

    def _build(self, name: str):
        # A layout whose free area is tiny or that shows fewer than two
        # classes is re-rolled with the next attempt seed (deterministically).
        for attempt in range(_MAX_ATTEMPTS):
            spec = generate_scene_spec(name, attempt)
            successors, visible = build_lattice(spec, self.config)
            cells = len(successors) // (len(ROTATIONS) * len(HORIZONS))
            classes = {object_id.split("|", 1)[0] for object_id in visible}
            if cells >= _MIN_CELLS and len(classes) >= _MIN_CLASSES:
                return spec, successors, visible
        raise RuntimeError(f"scene {name!r}: no usable layout in {_MAX_ATTEMPTS} attempts")

    def _cache_path(self, name: str) -> Path | None:
        if self.config["cache_dir"] is None:
            return None
        keys = ("camera_height", "field_of_view", "agent_radius", "visible_distance")
        # Visibility is rendered at a fixed resolution but with the frame's aspect ratio.
        aspect = round(self.config["frame_width"] / self.config["frame_height"], 4)
        token = json.dumps([_BUILD_VERSION, aspect, [self.config[k] for k in keys]])
        digest = hashlib.sha1(token.encode()).hexdigest()[:12]
        return Path(self.config["cache_dir"]) / f"{name}-{digest}.json"

    def _read_cache(self, name: str):
        path = self._cache_path(name)
        cached = None if path is None else read_scene_cache(path)
        if cached is None:
            return None
        successors, visible, extra = cached
        raw = extra["spec"]
        spec = SceneSpec(
            raw["name"],
            raw["room_type"],
            tuple(RoomSpec(**r) for r in raw["rooms"]),
            tuple(DoorSpec(**d) for d in raw["doors"]),
            tuple(ObjectSpec(**o) for o in raw["objects"]),
        )
        return spec, successors, visible

    def _write_cache(self, name, spec, successors, visible) -> None:
        path = self._cache_path(name)
        if path is not None:
            write_scene_cache(path, successors, visible, spec=asdict(spec))


def make_backend(config: Mapping[str, Any] | None = None) -> MiniWorldBackend:
    """The MiniWorld backend; its config keys are ``DEFAULT_CONFIG``.

    Other keys are ignored (the NavigationEnv passes its whole config);
    ``MiniWorldBackend(config)`` rejects them.
    """
    return MiniWorldBackend(config, strict=False)
