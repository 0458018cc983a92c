"""The "ai2thor" backend: the live AI2-THOR simulator on SAVN's lattice.

``make_backend(config)`` returns an ``AI2ThorBackend`` whose scenes are
built from an ``ai2thor.controller.Controller`` (the optional extra
``.[thor]``), or from ``controller_factory``'s; its config keys are
``DEFAULT_CONFIG`` (described in docs/navigation.md, "AI2-THOR").
``make_backend`` ignores other keys; ``AI2ThorBackend(config)`` rejects them.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import logging
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.ai2thor.build import (
    INSTALL_HINT,
    MissingBuildError,
    ai2thor_controller,
    ai2thor_installed,
    find_build,
    import_ai2thor,
    releases_dir,
)
from dve_rllib.navigation.lattice import (
    GRID_SIZE,
    HORIZONS,
    ROTATIONS,
    AgentState,
    FrameCache,
    FrameObserver,
    LatticeScene,
    largest_component,
    lattice_successors,
    move_ahead_targets,
    parse_key,
    read_scene_cache,
    write_scene_cache,
)
from dve_rllib.options import is_int, resolve_options

__all__ = [
    "DEFAULT_CONFIG",
    "PLATFORMS",
    "AI2ThorBackend",
    "MissingBuildError",
    "check_build",
    "make_backend",
    "releases_dir",
    "savn_scene_name",
    "thor_scene_name",
]

logger = logging.getLogger(__name__)

PLATFORMS = ("CloudRendering", "Linux64")
ROTATE_STEP_DEGREES = 45
DEFAULT_CONFIG: dict[str, Any] = {
    "platform": "CloudRendering",
    "x_display": None,
    "gpu_device": None,
    "local_executable_path": None,
    "commit_id": None,
    "frame_width": 300,
    "frame_height": 300,
    "field_of_view": 90.0,
    "visibility_distance": 1.5,
    "object_type_map": {"CoffeeMachine": "CoffeeMaker", "DeskLamp": "Lamp", "FloorLamp": "Lamp"},
    "frame_cache_size": 512,
    "cache_dir": None,
    "controller_factory": None,
}
# Bumped whenever the lattice rules change, so stale disk caches are not reused.
_BUILD_VERSION = 1


# --------------------------------------------------------------------- config


def _resolve_config(config: Mapping[str, Any] | None, strict: bool = True) -> dict[str, Any]:
    # Not strict: the NavigationEnv hands over its whole config (backend, split, seed, ...).
    resolved = resolve_options(config, DEFAULT_CONFIG, unknown="raise" if strict else "drop")
    if resolved["platform"] not in PLATFORMS:
        raise ValueError(f"platform {resolved['platform']!r}: allowed are {', '.join(PLATFORMS)}")
    for key in ("frame_width", "frame_height"):
        value = resolved[key]
        if not is_int(value) or value < 8:
            raise ValueError(f"{key} {value!r}: allowed are integers >= 8")
        resolved[key] = int(value)
    size = resolved["frame_cache_size"]
    if not is_int(size) or size < 0:
        raise ValueError(f"frame_cache_size {size!r}: allowed are integers >= 0")
    if not float(resolved["visibility_distance"]) > 0:
        raise ValueError(
            f"visibility_distance {resolved['visibility_distance']!r}: allowed are positive "
            "numbers (metres)"
        )
    resolved["visibility_distance"] = float(resolved["visibility_distance"])
    if not 0 < float(resolved["field_of_view"]) < 180:
        raise ValueError(
            f"field_of_view {resolved['field_of_view']!r}: allowed are 0-180 (vertical degrees)"
        )
    resolved["field_of_view"] = float(resolved["field_of_view"])
    commit = resolved["commit_id"]
    if commit is not None and (not isinstance(commit, str) or not commit or "/" in commit):
        raise ValueError(f"commit_id {commit!r}: allowed are None or a commit hash string")
    gpu = resolved["gpu_device"]
    if gpu is not None and (not isinstance(gpu, (int, np.integer)) or gpu < 0):
        raise ValueError(f"gpu_device {gpu!r}: allowed are None or an integer >= 0")
    mapping = resolved["object_type_map"]
    if not isinstance(mapping, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) and v and "|" not in v for k, v in mapping.items()
    ):
        raise ValueError(
            f"object_type_map {mapping!r}: allowed are mappings of AI2-THOR object types to "
            "class names (strings without '|')"
        )
    resolved["object_type_map"] = dict(mapping)
    factory = resolved["controller_factory"]
    if factory is not None and not callable(factory) and not _is_import_path(factory):
        raise ValueError(
            f"controller_factory {factory!r}: allowed are None, a callable or a "
            "'module:attribute' string"
        )
    return resolved


def _is_import_path(value: Any) -> bool:
    return isinstance(value, str) and value.count(":") == 1 and all(value.split(":"))


def _resolve_factory(factory: Callable[..., Any] | str) -> Callable[..., Any]:
    if callable(factory):
        return factory
    module_name, attribute = factory.split(":")
    target = getattr(importlib.import_module(module_name), attribute, None)
    if not callable(target):
        raise ValueError(f"controller_factory {factory!r}: {attribute!r} is not a callable there")
    return target


# --------------------------------------------------------------------- the build


def check_build(config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The Controller's build arguments, from what is on disk; MissingBuildError if none is.

    Returns ``{"local_executable_path": path}`` or ``{"platform": name,
    "commit_id": commit}`` (see ``build.find_build``). Never uses
    the network; ValueError for a bad config or Linux64 without an X display.
    """
    return find_build(_resolve_config(config, strict=False))


# --------------------------------------------------------------------- scenes


def savn_scene_name(name: str) -> str:
    """SAVN's name of a scene given in SAVN's or AI2-THOR's spelling; ValueError otherwise."""
    if isinstance(name, str):
        plain = name.removesuffix("_physics")
        for candidate in (name, plain, plain + "_physics"):
            try:
                task.parse_scene_name(candidate)
            except ValueError:
                continue
            return candidate
    task.parse_scene_name(name)  # raises, naming the value and what is allowed
    raise AssertionError(name)


def thor_scene_name(name: str) -> str:
    """AI2-THOR 5's name of one of SAVN's scenes: ``FloorPlan<N>_physics``."""
    savn = savn_scene_name(name)
    return savn if savn.endswith("_physics") else savn + "_physics"


def _grid_coordinate(value: float, scene: str) -> float:
    # SAVN's keys print positions with 2 decimals and next_state rounds to 2
    # decimals, so the grid must lie on whole centimetres.
    if abs(value * 100 - round(value * 100)) > 1e-3:
        raise ValueError(
            f"scene {scene!r}: reachable coordinate {value!r} is not on a 0.01 m grid, which "
            "SAVN's state keys ('x|z|rotation|horizon', 2 decimals) need"
        )
    return round(value, 2) + 0.0  # + 0.0 turns -0.0 into 0.0


def _pose_matches(metadata: Mapping[str, Any], state: AgentState) -> bool:
    agent = metadata.get("agent")
    if not agent:
        return True
    position, rotation = agent["position"], agent["rotation"]["y"]
    return (
        abs(position["x"] - state.x) < 0.01
        and abs(position["z"] - state.z) < 0.01
        and abs((rotation - state.rotation + 180) % 360 - 180) < 1
        and abs(agent["cameraHorizon"] - state.horizon) < 1
    )


# --------------------------------------------------------------------- the backend


class AI2ThorBackend:
    """SAVN's 120 iTHOR scenes in the live simulator, one Controller per backend."""

    def __init__(self, config: Mapping[str, Any] | None = None, strict: bool = True):
        self.config = _resolve_config(config, strict)
        factory = self.config["controller_factory"]
        if factory is None:
            try:
                self.build = check_build(self.config)
            except MissingBuildError as error:
                if not ai2thor_installed():
                    raise MissingBuildError(
                        f"{error}\nAlso, the ai2thor package is not installed: {INSTALL_HINT}"
                    ) from None
                raise
            import_ai2thor()  # a clear ImportError now rather than at the first scene
            self._factory: Callable[..., Any] = ai2thor_controller
        else:
            self.build = {}
            self._factory = _resolve_factory(factory)
        self._controller = None
        self._loaded: str | None = None  # the AI2-THOR scene the controller is in
        self._scenes: dict[str, LatticeScene] = {}
        self._heights: dict[str, dict[tuple[float, float], float]] = {}
        self._frames = FrameCache(self.config["frame_cache_size"])

    # ------------------------------------------------------------- protocol

    @staticmethod
    def scene_names(split: str, room_type: str | None = None) -> list[str]:
        """SAVN's scenes of a split (and room type), in SAVN's spelling."""
        rooms = task.ROOM_TYPES if room_type is None else (task.check_room_type(room_type),)
        return [name for room in rooms for name in task.scene_names(split, room)]

    def observation_space(self):
        shape = (self.config["frame_height"], self.config["frame_width"], 3)
        return gym.spaces.Box(low=0, high=255, shape=shape, dtype=np.uint8)

    def close(self) -> None:
        """Stop the simulator and forget the scenes and frames."""
        if self._controller is not None:
            self._controller.stop()
        self._controller = None
        self._loaded = None
        self._scenes.clear()
        self._heights.clear()
        self._frames.frames.clear()

    def load_scene(self, name: str) -> LatticeScene:
        """The scene of one of SAVN's names (``"FloorPlan1"`` is accepted for its ``_physics``)."""
        savn = savn_scene_name(name)
        if savn in self._scenes:
            return self._scenes[savn]
        cached = self._read_cache(savn)
        if cached is None:
            successors, visible, heights = self._build(savn)
            self._write_cache(savn, successors, visible, heights)
        else:
            successors, visible, heights = cached
        self._heights[savn] = heights
        scene = LatticeScene(
            name=savn,
            room_type=task.room_type_of(savn),
            successors=successors,
            visible_objects=visible,
            observe=FrameObserver(
                savn, successors, self._frames, functools.partial(self._render, savn)
            ),
        )
        self._scenes[savn] = scene
        return scene

    # ------------------------------------------------------------- simulator

    def controller_kwargs(self, scene: str) -> dict[str, Any]:
        """The keyword arguments of the Controller (or ``controller_factory``)."""
        config = self.config
        kwargs = {
            "scene": scene,
            "gridSize": GRID_SIZE,
            "rotateStepDegrees": ROTATE_STEP_DEGREES,
            "snapToGrid": True,
            "visibilityDistance": config["visibility_distance"],
            "fieldOfView": config["field_of_view"],
            "width": config["frame_width"],
            "height": config["frame_height"],
            "renderDepthImage": False,
            "renderInstanceSegmentation": False,
            "platform": config["platform"],
        }
        for key in ("x_display", "gpu_device", "local_executable_path", "commit_id"):
            if config[key] is not None:
                kwargs[key] = config[key]
        kwargs.update(self.build)
        if "local_executable_path" in kwargs:
            # ai2thor runs a given executable as an external build; it ignores platform.
            kwargs.pop("platform")
            kwargs.pop("commit_id", None)
        return kwargs

    def _load(self, savn: str):
        """Put the controller in a scene (starting it on first use); returns the event."""
        thor = thor_scene_name(savn)
        if self._controller is None:
            self._controller = self._factory(**self.controller_kwargs(thor))
            self._loaded = thor
            return self._controller.last_event
        if self._loaded != thor:
            event = self._controller.reset(thor)
            self._loaded = thor
            return event
        return self._controller.last_event

    def _teleport(self, state: AgentState, y: float, render: bool):
        action = {
            "action": "TeleportFull",
            "position": {"x": state.x, "y": y, "z": state.z},
            "rotation": {"x": 0.0, "y": float(state.rotation), "z": 0.0},
            "horizon": float(state.horizon),
            "standing": True,
        }
        if not render:
            action["renderImage"] = False
        return self._controller.step(**action)

    def _object_id(self, entry: Mapping[str, Any]) -> str:
        object_type = str(entry["objectType"])
        object_type = self.config["object_type_map"].get(object_type, object_type)
        rest = str(entry["objectId"]).split("|", 1)
        return f"{object_type}|{rest[1]}" if len(rest) == 2 else object_type

    def _build(self, savn: str):
        self._load(savn)
        event = self._controller.step(action="GetReachablePositions")
        if not event.metadata.get("lastActionSuccess", False):
            raise RuntimeError(
                f"GetReachablePositions failed in scene {savn!r}: "
                f"{event.metadata.get('errorMessage')!r}"
            )
        heights: dict[tuple[float, float], float] = {}
        for point in event.metadata["actionReturn"] or []:
            x, z = _grid_coordinate(point["x"], savn), _grid_coordinate(point["z"], savn)
            heights[(x, z)] = float(point["y"])
        if not heights:
            raise RuntimeError(f"GetReachablePositions returned no positions in scene {savn!r}")

        seen: dict[str, list[str]] = {}
        dropped: list[tuple[tuple[float, float], str]] = []
        points = sorted(heights)
        report_every = max(1, len(points) // 10)
        start = time.perf_counter()
        for index, point in enumerate(points):
            here: dict[str, list[str]] = {}
            problem = None
            for rotation in ROTATIONS:
                for horizon in HORIZONS:
                    state = AgentState(point[0], point[1], rotation, horizon)
                    try:
                        event = self._teleport(state, heights[point], render=False)
                    except ValueError as error:  # ai2thor raises for some failed actions
                        problem = str(error)
                    else:
                        metadata = event.metadata
                        if not metadata.get("lastActionSuccess", False):
                            problem = str(metadata.get("errorMessage") or "TeleportFull failed")
                        elif not _pose_matches(metadata, state):
                            problem = f"TeleportFull landed at {metadata['agent']}"
                    if problem is not None:
                        break
                    key = state.key()
                    for entry in metadata.get("objects", ()):
                        if entry.get("visible"):
                            here.setdefault(self._object_id(entry), []).append(key)
                if problem is not None:
                    break
            if problem is not None:
                dropped.append((point, problem))
            else:
                for object_id, keys in here.items():
                    seen.setdefault(object_id, []).extend(keys)
            if (index + 1) % report_every == 0 or index + 1 == len(points):
                logger.info(
                    "scene %s: visibility of %d/%d grid points (%d states) in %.1f s",
                    savn,
                    index + 1,
                    len(points),
                    (index + 1) * len(ROTATIONS) * len(HORIZONS),
                    time.perf_counter() - start,
                )
        if len(dropped) == len(points):
            raise RuntimeError(
                f"scene {savn!r}: TeleportFull failed at every reachable position "
                f"(e.g. at {dropped[0][0]}: {dropped[0][1]})"
            )
        if dropped:
            warnings.warn(
                f"scene {savn!r}: dropped {len(dropped)} reachable positions where TeleportFull "
                f"failed (e.g. x, z = {dropped[0][0]}: {dropped[0][1]})",
                stacklevel=3,
            )
        reachable = set(heights) - {point for point, _ in dropped}
        kept = largest_component(
            reachable,
            lambda point: [t for t in move_ahead_targets(point).values() if t in reachable],
        )
        successors = lattice_successors(kept)
        visible = {
            object_id: tuple(sorted(key for key in keys if key in successors))
            for object_id, keys in sorted(seen.items())
        }
        visible = {object_id: keys for object_id, keys in visible.items() if keys}
        return successors, visible, {point: heights[point] for point in kept}

    def _render(self, savn: str, key: str) -> np.ndarray:
        """The frame of state ``key`` of scene ``savn``, teleported to and rendered."""
        width, height = self.config["frame_width"], self.config["frame_height"]
        self._load(savn)
        state = parse_key(key)
        event = self._teleport(state, self._heights[savn][(state.x, state.z)], True)
        if not event.metadata.get("lastActionSuccess", False):
            raise RuntimeError(
                f"TeleportFull to {key!r} in scene {savn!r} failed: "
                f"{event.metadata.get('errorMessage')!r}"
            )
        frame = getattr(event, "frame", None)
        if frame is None:
            raise RuntimeError(
                f"no frame for {key!r} in scene {savn!r}: the Controller renders no "
                "images (headless=True?)"
            )
        frame = np.asarray(frame, dtype=np.uint8)
        if frame.shape != (height, width, 3):
            from PIL import Image  # only for a build that renders another size

            frame = np.asarray(
                Image.fromarray(frame[..., :3]).resize((width, height), Image.Resampling.BILINEAR)
            )
        return np.array(frame, dtype=np.uint8, copy=True)

    # ------------------------------------------------------------- disk cache

    def _cache_path(self, savn: str) -> Path | None:
        if self.config["cache_dir"] is None:
            return None
        config = self.config
        # Visibility depends on the field of view and the aspect ratio, not the resolution.
        aspect = round(config["frame_width"] / config["frame_height"], 4)
        build = (
            "controller_factory"
            if config["controller_factory"] is not None
            else json.dumps(self.build, sort_keys=True)
        )
        token = json.dumps(
            [
                _BUILD_VERSION,
                config["visibility_distance"],
                config["field_of_view"],
                aspect,
                sorted(config["object_type_map"].items()),
                build,
            ]
        )
        digest = hashlib.sha1(token.encode()).hexdigest()[:12]
        return Path(config["cache_dir"]).expanduser() / f"ai2thor-{savn}-{digest}.json"

    def _read_cache(self, savn: str):
        path = self._cache_path(savn)
        cached = None if path is None else read_scene_cache(path)
        if cached is None:
            return None
        successors, visible, extra = cached
        heights = {(x, z): y for x, y, z in extra["positions"]}
        return successors, visible, heights

    def _write_cache(self, savn: str, successors, visible, heights) -> None:
        path = self._cache_path(savn)
        if path is not None:
            positions = [[x, y, z] for (x, z), y in sorted(heights.items())]
            write_scene_cache(path, successors, visible, positions=positions)


def make_backend(config: Mapping[str, Any] | None = None) -> AI2ThorBackend:
    """The live AI2-THOR backend; its config keys are ``DEFAULT_CONFIG``.

    Other keys are ignored (the NavigationEnv passes its whole config);
    ``AI2ThorBackend(config)`` rejects them.
    """
    return AI2ThorBackend(config, strict=False)
