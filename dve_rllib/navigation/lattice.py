"""SAVN's navigation lattice: agent states, their keys, the stepping rule, scenes, shortest paths.

Shared by every scene backend: a ``LatticeScene`` is a directed graph over
agent states, the objects visible from each state and a way to look from a
state. ``FrameCache``, ``FrameObserver`` and the scene cache files serve the
rendering backends.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

GRID_SIZE = 0.25
ROTATIONS = (0, 45, 90, 135, 180, 225, 270, 315)
HORIZONS = (0, 30)
ACTIONS = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown", "Done")
MOVEMENTS = ACTIONS[:-1]
DONE = ACTIONS.index("Done")

# (dx, dz) of MoveAhead per heading: 0 degrees looks along +z, 90 along +x;
# the diagonal headings move both axes by a grid step.
_AHEAD = {
    0: (0, 1),
    45: (1, 1),
    90: (1, 0),
    135: (1, -1),
    180: (0, -1),
    225: (-1, -1),
    270: (-1, 0),
    315: (-1, 1),
}


@dataclass(frozen=True)
class AgentState:
    """Position (x, z in metres), heading and camera horizon (degrees)."""

    x: float
    z: float
    rotation: int
    horizon: int

    def key(self) -> str:
        return state_key(self.x, self.z, self.rotation, self.horizon)


def state_key(x: float, z: float, rotation: int, horizon: int) -> str:
    """SAVN's key of a state: x and z to 2 decimals, rotation and horizon as integers."""
    return f"{x:0.2f}|{z:0.2f}|{round(rotation):d}|{round(horizon):d}"


def parse_key(key: str) -> AgentState:
    """The state of a SAVN key; ValueError naming the key if it is not one."""
    try:
        x, z, rotation, horizon = key.split("|")
        return AgentState(round(float(x), 2), round(float(z), 2), int(rotation), int(horizon))
    except ValueError:
        raise ValueError(
            f"state key {key!r}: expected 'x|z|rotation|horizon' such as '1.25|-0.50|90|0'"
        ) from None


def next_state(state: AgentState, action: str) -> AgentState | None:
    """SAVN's guess of the state after ``action`` (None: LookUp at 0, LookDown at 30, or Done)."""
    if action == "MoveAhead":
        dx, dz = _AHEAD[state.rotation]
        return AgentState(
            round(state.x + dx * GRID_SIZE, 2),
            round(state.z + dz * GRID_SIZE, 2),
            state.rotation,
            state.horizon,
        )
    if action == "RotateRight":
        return AgentState(state.x, state.z, (state.rotation + 45) % 360, state.horizon)
    if action == "RotateLeft":
        return AgentState(state.x, state.z, (state.rotation - 45) % 360, state.horizon)
    if action == "LookUp":
        return (
            None
            if state.horizon <= 0
            else AgentState(state.x, state.z, state.rotation, state.horizon - 30)
        )
    if action == "LookDown":
        return (
            None
            if state.horizon >= 30
            else AgentState(state.x, state.z, state.rotation, state.horizon + 30)
        )
    if action == "Done":
        return None
    raise ValueError(f"action {action!r}: allowed are {', '.join(ACTIONS)}")


@dataclass
class LatticeScene:
    """One scene in SAVN's offline data model, whatever backend produced it.

    ``successors`` maps every state key to the keys reachable by one
    movement action (SAVN's ``graph.json``); ``visible_objects`` maps an
    objectId ("Type|x|y|z", type = the part before the first "|") to the
    keys from which it is visible (SAVN's ``visible_object_map.json``);
    ``observe`` gives the visual input of a state key (features or a frame).
    """

    name: str
    room_type: str
    successors: Mapping[str, frozenset[str]]
    visible_objects: Mapping[str, tuple[str, ...]]
    observe: Callable[[str], np.ndarray]
    _visible_by_type: dict[str, frozenset[str]] = field(default_factory=dict, repr=False)

    def step(self, key: str, action: str) -> tuple[str, bool]:
        """The key after ``action`` and whether the action succeeded (SAVN's rule)."""
        guess = next_state(parse_key(key), action)
        if guess is None:
            return key, False
        target = guess.key()
        if target in self.successors.get(key, ()):
            return target, True
        return key, False

    def object_types(self) -> frozenset[str]:
        """The object types present in the scene."""
        return frozenset(object_type(object_id) for object_id in self.visible_objects)

    def states_seeing(self, target_type: str) -> frozenset[str]:
        """The keys from which an instance of ``target_type`` is visible."""
        if target_type not in self._visible_by_type:
            self._visible_by_type[target_type] = frozenset(
                key
                for object_id, keys in self.visible_objects.items()
                if object_type(object_id) == target_type
                for key in keys
            )
        return self._visible_by_type[target_type]

    def start_states(self) -> list[str]:
        """SAVN's start states: every state of the scene at horizon 0, sorted."""
        return sorted(key for key in self.successors if parse_key(key).horizon == 0)

    def shortest_path_length(self, start: str, target_type: str) -> int | None:
        """Nodes on a shortest path from ``start`` to any state seeing ``target_type``.

        SAVN counts nodes, so a start that already sees the target has
        length 1 (the Done step). None if no such state is reachable.
        """
        return shortest_path_length(self.successors, start, self.states_seeing(target_type))


Point = tuple[float, float]


def move_ahead_targets(point: Point) -> dict[int, Point]:
    """heading -> the grid point MoveAhead leads to from ``point``."""
    targets = {}
    for rotation in ROTATIONS:
        after = next_state(AgentState(point[0], point[1], rotation, 0), "MoveAhead")
        targets[rotation] = (after.x, after.z)
    return targets


def lattice_successors(
    points: Iterable[Point], can_move_ahead: Callable[[Point, Point], bool] | None = None
) -> dict[str, frozenset[str]]:
    """SAVN's graph over free grid points, by its stepping rule.

    Every point has all 8 headings and both horizons; rotations and looks
    follow ``next_state``; MoveAhead (also diagonally) leads to the next
    point when ``can_move_ahead(point, target)``, by default when the target
    is one of ``points`` (SAVN's exhaustive BFS adds an edge when the
    teleport to the guessed state works).
    """
    points = set(points)
    if can_move_ahead is None:

        def can_move_ahead(point: Point, target: Point) -> bool:
            return target in points

    successors: dict[str, frozenset[str]] = {}
    for point in sorted(points):
        for rotation in ROTATIONS:
            for horizon in HORIZONS:
                state = AgentState(point[0], point[1], rotation, horizon)
                following = set()
                for action in MOVEMENTS:
                    after = next_state(state, action)
                    if after is None:
                        continue
                    if action == "MoveAhead" and not can_move_ahead(point, (after.x, after.z)):
                        continue
                    following.add(after.key())
                successors[state.key()] = frozenset(following)
    return successors


def largest_component(
    points: Iterable[Point], neighbours: Callable[[Point], Iterable[Point]]
) -> set[Point]:
    """The largest set of points connected by ``neighbours`` (a symmetric relation).

    Ties go to the component with the smallest point: components are found
    from the smallest unseen point up, and only a larger one replaces the best.
    """
    best: set[Point] = set()
    unseen = set(points)
    while unseen:
        seed = min(unseen)
        component, stack = {seed}, [seed]
        while stack:
            for following in neighbours(stack.pop()):
                if following not in component:
                    component.add(following)
                    stack.append(following)
        unseen -= component
        if len(component) > len(best):
            best = component
    return best


def object_type(object_id: str) -> str:
    """SAVN's object type of an objectId: the part before the first '|'."""
    return object_id.split("|", 1)[0]


def shortest_path_length(
    successors: Mapping[str, Iterable[str]], start: str, goals: frozenset[str]
) -> int | None:
    """Breadth-first search; the number of nodes on a shortest path (1 if start is a goal)."""
    if start in goals:
        return 1
    seen = {start}
    frontier = deque([(start, 1)])
    while frontier:
        key, length = frontier.popleft()
        for following in successors.get(key, ()):
            if following in seen:
                continue
            if following in goals:
                return length + 1
            seen.add(following)
            frontier.append((following, length + 1))
    return None


class FrameCache:
    """Frames by (scene, key), least recently used dropped first (the rendering backends' cache)."""

    def __init__(self, size: int):
        self.size = int(size)
        self.frames: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()

    def get(self, name: str, key: str, render: Callable[[], np.ndarray]) -> np.ndarray:
        entry = (name, key)
        if entry in self.frames:
            self.frames.move_to_end(entry)
            return self.frames[entry]
        frame = render()
        frame.setflags(write=False)
        if self.size > 0:
            self.frames[entry] = frame
            while len(self.frames) > self.size:
                self.frames.popitem(last=False)
        return frame


class FrameObserver:
    """A rendered scene's ``observe``: the frame of a state key, from ``cache`` or ``render(key)``.

    A key that is not a state of the scene is a ValueError naming it.
    """

    def __init__(
        self,
        name: str,
        successors: Mapping[str, Any],
        cache: FrameCache,
        render: Callable[[str], np.ndarray],
    ):
        self.name = name
        self.successors = successors
        self.cache = cache
        self.render = render

    def __call__(self, key: str) -> np.ndarray:
        if key not in self.successors:
            raise ValueError(
                f"state key {key!r} is not a state of scene {self.name!r} "
                f"(its {len(self.successors)} states are the keys of its successors)"
            )
        return self.cache.get(self.name, key, lambda: self.render(key))


def write_scene_cache(path: Path, successors, visible, **extra: Any) -> None:
    """Writes a built lattice (and ``extra`` JSON fields) to ``path``, atomically.

    The rendering backends cache their built scenes this way: building one
    (lattice, visibility from every state) takes seconds to minutes.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        **extra,
        "successors": {k: sorted(v) for k, v in successors.items()},
        "visible_objects": {k: list(v) for k, v in visible.items()},
    }
    # Write then rename, so a concurrent reader never sees half a file.
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def read_scene_cache(path: Path) -> tuple[dict, dict, dict] | None:
    """(successors, visible_objects, the other fields) of a cache file, None if there is none."""
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    successors = {k: frozenset(v) for k, v in data.pop("successors").items()}
    visible = {k: tuple(v) for k, v in data.pop("visible_objects").items()}
    return successors, visible, data
