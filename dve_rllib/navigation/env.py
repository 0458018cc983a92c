"""SAVN's object-goal navigation as a gymnasium env, over any scene backend.

``NavigationEnv(env_config)``: find an instance of a target object class and
call Done while it is visible (Wortsman et al., CVPR 2019; the task of the
DVE paper's navigation experiments). The config is checked by
``config.NavigationConfig``; the task's rules are ``task.py`` and
``lattice.py``. ``make_navigation_env`` is RLlib's env creator
("navigation"). The keys, the evaluation order and the backend protocol are
in docs/navigation.md.
"""

from __future__ import annotations

import importlib
import itertools
import json
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dve_rllib.navigation import metrics, task
from dve_rllib.navigation.backends.offline.savn_format import load_glove
from dve_rllib.navigation.config import BACKEND_MODULES, NavigationConfig
from dve_rllib.navigation.lattice import (
    ACTIONS,
    DONE,
    LatticeScene,
    object_type,
    shortest_path_length,
)

NUM_ACTIONS = len(ACTIONS)
NO_ACTION = NUM_ACTIONS  # "previous_action" index at the start of an episode

# Keys that tell envs apart but not their backends (see _shared_backend).
_STREAM_KEYS = (
    "seed",
    "vector_index",
    "num_envs_per_env_runner",
    "split",
    "scene_sampling",
    "target_sampling",
    "target_embedding",
)


def make_backend(name: str, config: Mapping[str, Any]):
    """Build backend ``name`` from its module's ``make_backend(config)``."""
    # Imported by name when first used: MiniWorld, AI2-THOR and h5py cost nothing until then.
    module_name = BACKEND_MODULES.get(name) if isinstance(name, str) else None
    if module_name is None:
        raise ValueError(f"backend {name!r}: allowed are {', '.join(BACKEND_MODULES)}")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise
        raise ImportError(
            f"backend {name!r} needs the module {module_name}, which is not available"
        ) from error
    return module.make_backend(config)


_BACKENDS: dict[tuple[str, str], Any] = {}


def _shared_backend(name: str, config: Mapping[str, Any]):
    key = (
        name,
        json.dumps(
            {k: v for k, v in config.items() if k not in _STREAM_KEYS}, sort_keys=True, default=str
        ),
    )
    backend = _BACKENDS.get(key)
    if backend is None:
        backend = _BACKENDS[key] = make_backend(name, config)
    return backend


def clear_backend_cache() -> None:
    """Close and forget the backends shared by this process's envs."""
    for backend in _BACKENDS.values():
        close = getattr(backend, "close", None)
        if close is not None:
            close()
    _BACKENDS.clear()


def partition_indices(n: int, num_parts: int) -> np.ndarray:
    """Boundaries of ``num_parts`` near-equal contiguous slices of range(n) (AllenAct's rule)."""
    return np.round(np.linspace(0, n, num_parts + 1)).astype(np.int64)


def partition_scenes(scenes: Sequence[Any], num_parts: int, part: int) -> list[Any]:
    """Slice ``part`` of ``num_parts`` of ``scenes``; the list repeats only if parts outnumber it."""
    scenes = list(scenes)
    if num_parts > len(scenes):
        scenes = scenes * math.ceil(num_parts / len(scenes))
    bounds = partition_indices(len(scenes), num_parts)
    return scenes[bounds[part] : bounds[part + 1]]


@dataclass(frozen=True)
class _Episode:
    scene: str
    room_type: str
    start: str
    target: str
    goals: frozenset[str]
    # The "target" observation when it is not the GloVe file's (SAVN's episode pickles).
    vector: np.ndarray | None = field(default=None, compare=False, repr=False)


def _runner_slot(worker_index: int, num_workers: int) -> tuple[int, int]:
    """(slot, slots) of an env runner: remote runners 1..n are slots 0..n-1.

    The local runner (worker 0) samples only when there are no remote ones;
    otherwise it shares slot 0.
    """
    slots = max(int(num_workers), 1)
    return min(max(int(worker_index) - 1, 0), slots - 1), slots


class NavigationEnv(gym.Env):
    """SAVN's object-goal navigation; the config is checked by ``NavigationConfig``."""

    metadata = {"render_modes": []}

    def __init__(self, config: Mapping[str, Any] | None = None, vector_index: int | None = None):
        config = {} if config is None else config
        self.worker_index = int(getattr(config, "worker_index", 0) or 0)
        self.num_workers = int(getattr(config, "num_workers", 0) or 0)
        checked = NavigationConfig.from_env_config(config)
        checked.check_paths()
        if checked.vector_index is not None:
            vector_index = checked.vector_index
        elif vector_index is None:
            vector_index = getattr(config, "vector_index", 0) or 0
        self.vector_index = int(vector_index)
        self.navigation_config = checked
        # The backend's keys pass through: the whole config goes to it.
        merged = self.config = dict(checked.options)

        self.split = checked.split
        self.scene_sampling = checked.scene_sampling
        self.max_episode_steps = checked.max_episode_steps
        self.target_sampling = checked.target_sampling
        self.target_embedding = checked.target_embedding
        self.num_envs_per_env_runner = checked.num_envs_per_env_runner
        self.seed_value = checked.seed
        self.backend = _shared_backend(checked.backend, merged)

        self.room_types, self.scenes_by_room = self._resolve_scenes(checked)
        self.glove_path, self.glove = self._resolve_glove(checked)
        self.targets_by_room = self._resolve_targets(checked)

        self.observation_space = gym.spaces.Dict(
            {
                "visual": self.backend.observation_space(),
                "target": gym.spaces.Box(-np.inf, np.inf, (task.GLOVE_DIM,), np.float32),
                "previous_action": gym.spaces.Box(0.0, 1.0, (NUM_ACTIONS + 1,), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)

        slot, slots = _runner_slot(self.worker_index, self.num_workers)
        self.runner_slot, self.num_runner_slots = slot, slots
        if self.split == "train" and self.scene_sampling == "partition":
            # Interleaved by room type, so that every slice mixes the room types.
            pooled = [
                (room, scene)
                for group in itertools.zip_longest(
                    *(self.scenes_by_room[r] for r in self.room_types)
                )
                for room, scene in zip(self.room_types, group, strict=True)
                if scene is not None
            ]
            self.partition = partition_scenes(pooled, slots, slot)
        else:
            self.partition = None
        self._fixed = self._resolve_fixed_episodes() if self.split != "train" else None

        self._scene: LatticeScene | None = None
        self._episode: _Episode | None = None
        self._state: str | None = None
        self._needs_reset = True
        self._reseed(self.seed_value)

    # ------------------------------------------------------------------ config

    def _resolve_scenes(
        self, config: NavigationConfig
    ) -> tuple[tuple[str, ...], dict[str, list[str]]]:
        room_types, scenes = config.room_types, config.scenes
        if scenes is None:
            by_room = {r: list(self.backend.scene_names(self.split, r)) for r in room_types}
            return room_types, by_room
        known = {
            name: room
            for split in task.SPLITS
            for room in task.ROOM_TYPES
            for name in self.backend.scene_names(split, room)
        }
        by_room: dict[str, list[str]] = {}
        for name in scenes:
            if name not in known:
                examples = ", ".join(self.backend.scene_names("train", "kitchen")[:2])
                raise ValueError(
                    f"scene {name!r}: not a scene of backend {config.backend!r} "
                    f"(e.g. {examples}; see task.scene_names)"
                )
            room = known[name]
            if room not in room_types:
                raise ValueError(
                    f"scene {name!r} is a {room} scene, not among room_types {list(room_types)}"
                )
            by_room.setdefault(room, [])
            if name not in by_room[room]:
                by_room[room].append(name)
        return tuple(r for r in room_types if r in by_room), by_room

    def _resolve_glove(self, config: NavigationConfig) -> tuple[Path, dict[str, np.ndarray]]:
        path = config.glove_path
        if path is None:
            backend_path = getattr(self.backend, "glove_path", None)
            path = backend_path() if backend_path is not None else None
        if path is None:
            path = task.default_glove_path()
        path = Path(path).expanduser()
        return path, load_glove(path)

    def _resolve_targets(self, config: NavigationConfig) -> dict[str, tuple[str, ...]]:
        requested = None if config.targets is None else list(config.targets)
        if requested is not None:
            for target in requested:
                if target not in self.glove:
                    raise ValueError(
                        f"target class {target!r} has no GloVe vector in {str(self.glove_path)!r}; "
                        "pass glove_path (e.g. SAVN's data/thor_glove/glove_map300d.hdf5)"
                    )
        targets = {}
        dropped = []
        for room in self.room_types:
            allowed = [t for t in task.TARGETS[room] if requested is None or t in requested]
            dropped += [t for t in allowed if t not in self.glove]
            targets[room] = tuple(t for t in allowed if t in self.glove)
        if dropped:
            warnings.warn(
                f"no GloVe vector for target classes {sorted(set(dropped))} in "
                f"{str(self.glove_path)!r}: they are left out (pass glove_path to include them)",
                stacklevel=3,
            )
        empty = [room for room, ts in targets.items() if not ts]
        if empty:
            raise ValueError(
                f"targets {requested!r}: room types {empty} have none of them "
                f"({', '.join(f'{r}: {list(task.TARGETS[r])}' for r in empty)})"
            )
        return targets

    def _resolve_fixed_episodes(self) -> dict[str, list[Any]] | None:
        fixed_episodes = getattr(self.backend, "fixed_episodes", None)
        if fixed_episodes is None:
            return None
        out = {}
        for room in self.room_types:
            episodes = fixed_episodes(self.split, room)
            if episodes is None:
                return None
            scenes = set(self.scenes_by_room[room])
            kept = [
                e
                for e in episodes
                if e.scene in scenes and e.goal_object_type in self.targets_by_room[room]
            ]
            if not kept:
                raise ValueError(
                    f"no {self.split} episodes of room type {room!r} for scenes "
                    f"{sorted(scenes)} and targets {list(self.targets_by_room[room])}"
                )
            out[room] = kept
        return out

    # ------------------------------------------------------------------ episodes

    def _reseed(self, seed: int) -> None:
        sequence = np.random.SeedSequence([int(seed) % 2**63, self.worker_index, self.vector_index])
        self._rng = np.random.default_rng(sequence)
        self._room_order = [self.room_types[i] for i in self._rng.permutation(len(self.room_types))]
        self._episode_count = 0
        self.seed_value = int(seed)

    def _draw(self, rng: np.random.Generator, room: str, scene_name: str) -> _Episode | None:
        scene = self.backend.load_scene(scene_name)
        allowed = self.targets_by_room[room]
        if self.target_sampling == "instances":
            # SAVN's BasicEpisode draws from one entry per objectId of the
            # scene's visible_object_map whose type is a target, in the file's order.
            targets = [
                object_type(object_id)
                for object_id in scene.visible_objects
                if object_type(object_id) in allowed
            ]
        else:
            present = scene.object_types()
            targets = [t for t in allowed if t in present]
        starts = scene.start_states()
        if not targets or not starts:
            return None
        # Start first, then target, as SAVN's _new_episode.
        start = starts[int(rng.integers(len(starts)))]
        target = targets[int(rng.integers(len(targets)))]
        return _Episode(scene_name, room, start, target, scene.states_seeing(target))

    def _train_episode(self) -> _Episode:
        if self.partition is not None:
            candidates = list(self.partition)
        else:
            room = self._room_order[self._episode_count % len(self._room_order)]
            candidates = [(room, s) for s in self.scenes_by_room[room]]
        # A scene without any allowed target present is skipped (SAVN would crash).
        while candidates:
            index = int(self._rng.integers(len(candidates)))
            room, scene = candidates[index]
            episode = self._draw(self._rng, room, scene)
            if episode is not None:
                return episode
            candidates = [c for c in candidates if c[1] != scene]
        scenes = sorted({s for _, s in self.partition or []}) or self.scenes_by_room
        raise ValueError(
            f"no scene among {scenes} contains any of the targets {self.targets_by_room}"
        )

    def _eval_index(self) -> int:
        shard = self.runner_slot * self.num_envs_per_env_runner + (
            self.vector_index % self.num_envs_per_env_runner
        )
        shards = self.num_runner_slots * self.num_envs_per_env_runner
        return shard + self._episode_count * shards

    def eval_episode(self, index: int) -> _Episode:
        """Evaluation episode ``index`` of the split's fixed sequence (see docs/navigation.md)."""
        room = self.room_types[index % len(self.room_types)]
        position = index // len(self.room_types)
        if self._fixed is not None:
            episodes = self._fixed[room]
            savn = episodes[position % len(episodes)]
            scene = self.backend.load_scene(savn.scene)
            if savn.start_key not in scene.successors:
                raise ValueError(
                    f"SAVN episode {position % len(episodes)} of {room} {self.split}: start "
                    f"{savn.start_key!r} is not a state of scene {savn.scene!r}"
                )
            goals = frozenset(
                key
                for object_id in savn.task_data
                for key in scene.visible_objects.get(object_id, ())
            )
            vector = None
            if self.target_embedding == "episode_file":
                vector = self._episode_vector(savn, room, position % len(episodes))
            return _Episode(savn.scene, room, savn.start_key, savn.goal_object_type, goals, vector)
        scenes = self.scenes_by_room[room]
        split_code = task.SPLITS.index(self.split)
        for attempt in range(len(scenes)):
            name = scenes[(position + attempt) % len(scenes)]
            rng = np.random.default_rng(
                np.random.SeedSequence([self.seed_value % 2**63, split_code, index, attempt])
            )
            episode = self._draw(rng, room, name)
            if episode is not None:
                return episode
        raise ValueError(
            f"no {room} scene among {scenes} contains any of the targets "
            f"{list(self.targets_by_room[room])}"
        )

    def _episode_vector(self, savn, room: str, number: int) -> np.ndarray:
        """The GloVe vector pickled with SAVN's episode (what its TestValEpisode feeds)."""
        vector = savn.glove_embedding
        where = f"{room}_{self.split}.pkl episode {number} ({savn.scene}, {savn.goal_object_type})"
        if vector is None:
            raise ValueError(
                f"{where}: has no glove_embedding; set target_embedding: glove_file to use "
                f"the vector of {str(self.glove_path)!r}"
            )
        vector = np.asarray(vector, dtype=np.float32).reshape(-1)
        if vector.shape != (task.GLOVE_DIM,):
            raise ValueError(
                f"{where}: glove_embedding has {vector.size} values, expected {task.GLOVE_DIM}"
            )
        return vector

    def _explicit_episode(self, options: Mapping[str, Any]) -> _Episode:
        """The episode that reset(options={"scene", "target", "start"}) asks for."""
        name = options.get("scene")
        room = next((r for r, names in self.scenes_by_room.items() if name in names), None)
        if room is None:
            raise ValueError(
                f"reset option scene {name!r}: allowed are this env's scenes "
                f"{[s for names in self.scenes_by_room.values() for s in names]}"
            )
        scene = self.backend.load_scene(name)
        target = options.get("target")
        if target not in self.targets_by_room[room] or target not in scene.object_types():
            raise ValueError(
                f"reset option target {target!r}: allowed in scene {name!r} are "
                f"{sorted(set(self.targets_by_room[room]) & scene.object_types())}"
            )
        start = options.get("start")
        if start is None:
            starts = scene.start_states()
            start = starts[int(self._rng.integers(len(starts)))]
        elif start not in scene.successors:
            raise ValueError(f"reset option start {start!r}: not a state of scene {name!r}")
        return _Episode(name, room, start, target, scene.states_seeing(target))

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._reseed(seed)
        if options and any(k in options for k in ("scene", "start", "target")):
            episode = self._explicit_episode(options)
        elif self.split == "train":
            episode = self._train_episode()
        else:
            episode = self.eval_episode(self._eval_index())
        self._episode_count += 1
        self._episode = episode
        self._scene = self.backend.load_scene(episode.scene)
        self._state = episode.start
        vector = episode.vector if episode.vector is not None else self.glove[episode.target]
        self._target_vector = np.array(vector, dtype=np.float32)
        self._shortest = shortest_path_length(self._scene.successors, episode.start, episode.goals)
        self._steps = 0
        self._total_reward = 0.0
        self._max_steps = self.max_episode_steps or task.max_episode_steps(
            self.split, episode.room_type
        )
        self._needs_reset = False
        return self._observe(NO_ACTION), self._info(success=False, action_success=True)

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("NavigationEnv.step: the episode has ended; call reset() first")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r}: allowed are 0 to {NUM_ACTIONS - 1} ({ACTIONS})")
        action = int(action)
        episode = self._episode
        if action == DONE:
            success = self._state in episode.goals
            reward = task.GOAL_SUCCESS_REWARD if success else task.STEP_PENALTY
            action_success = success
            terminated = True
        else:
            self._state, action_success = self._scene.step(self._state, ACTIONS[action])
            success = False
            reward = task.STEP_PENALTY
            terminated = False
        self._steps += 1
        self._total_reward += reward
        truncated = not terminated and self._steps >= self._max_steps
        info = self._info(success=success, action_success=action_success)
        if terminated or truncated:
            self._needs_reset = True
            info["spl"] = metrics.spl(success, self._shortest, self._steps)
            info["path_length"] = self._steps
            info["total_reward"] = self._total_reward
        return self._observe(action), float(reward), terminated, truncated, info

    def _observe(self, previous_action: int) -> dict[str, np.ndarray]:
        one_hot = np.zeros(NUM_ACTIONS + 1, dtype=np.float32)
        one_hot[previous_action] = 1.0
        return {
            "visual": self._scene.observe(self._state),
            "target": self._target_vector.copy(),
            "previous_action": one_hot,
        }

    def _info(self, success: bool, action_success: bool) -> dict[str, Any]:
        episode = self._episode
        return {
            "scene": episode.scene,
            "room_type": episode.room_type,
            "target": episode.target,
            "success": bool(success),
            "last_action_success": bool(action_success),
            "shortest_path_length": self._shortest,
            "episode_step": self._steps,
            "state": self._state,
        }

    @property
    def state_key(self) -> str | None:
        """The agent's current state key (SAVN's "x|z|rotation|horizon")."""
        return self._state


# Per process and worker index: how many sub-envs the creator has built (see vector_index).
_SUB_ENV_COUNTERS: dict[int, itertools.count] = {}


def make_navigation_env(config: Mapping[str, Any] | None = None) -> NavigationEnv:
    """RLlib's env creator ("navigation"): numbers the sub-envs of each runner in turn."""
    config = {} if config is None else config
    worker_index = int(getattr(config, "worker_index", 0) or 0)
    counter = _SUB_ENV_COUNTERS.setdefault(worker_index, itertools.count())
    return NavigationEnv(config, vector_index=next(counter))
