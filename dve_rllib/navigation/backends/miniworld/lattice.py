"""SAVN's lattice and object visibility of a MiniWorld scene, read from its world.

``build_lattice(spec, config)``: the free grid points, the moves between
them and the states each object is visible from (rules in
docs/navigation.md, "MiniWorld").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from dve_rllib.navigation.backends.miniworld.scenes import SceneSpec
from dve_rllib.navigation.backends.miniworld.world import world as process_world
from dve_rllib.navigation.lattice import (
    GRID_SIZE,
    largest_component,
    lattice_successors,
    move_ahead_targets,
    parse_key,
)

__all__ = ["build_lattice", "object_id"]


def object_id(savn_class: str, x: float, y: float, z: float) -> str:
    """SAVN's objectId form, e.g. ``"Bowl|+01.25|+00.00|-00.50"``."""
    return f"{savn_class}|{x:+06.2f}|{y:+06.2f}|{z:+06.2f}"


def _grid_points(spec: SceneSpec) -> list[tuple[float, float]]:
    xs = sorted({round(v, 2) for r in spec.rooms for v in (r.min_x, r.max_x)})
    zs = sorted({round(v, 2) for r in spec.rooms for v in (r.min_z, r.max_z)})
    nx = round((xs[-1] - xs[0]) / GRID_SIZE)
    nz = round((zs[-1] - zs[0]) / GRID_SIZE)
    return [
        (round(xs[0] + i * GRID_SIZE, 2), round(zs[0] + j * GRID_SIZE, 2))
        for i in range(nx + 1)
        for j in range(nz + 1)
    ]


def _lattice_graph(world, spec: SceneSpec, radius: float) -> dict[str, frozenset[str]]:
    """The successors of every state over the largest connected set of free grid points."""
    free = {p for p in _grid_points(spec) if world.is_free(p[0], p[1], radius)}

    def clear_move(a: tuple[float, float], b: tuple[float, float]) -> bool:
        return b in free and all(
            world.is_free(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), radius)
            for t in (1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6)
        )

    # heading -> target of every MoveAhead that is clear (symmetric: r there, r + 180 back).
    moves = {
        point: {r: t for r, t in move_ahead_targets(point).items() if clear_move(point, t)}
        for point in free
    }
    best = largest_component(free, lambda point: moves[point].values())
    return lattice_successors(best, lambda point, target: target in moves[point].values())


def _visible_objects(
    world, successors: Iterable[str], distance: float
) -> dict[str, tuple[str, ...]]:
    ids = {
        id(ent): object_id(obj.savn_class, *ent.pos)
        for obj, ent in zip(world.spec.objects, world.spec_objects, strict=True)
    }
    seen: dict[str, list[str]] = {}
    for key in sorted(successors):
        state = parse_key(key)
        near = [
            ent
            for ent in world.spec_objects
            if math.hypot(ent.pos[0] - state.x, ent.pos[2] - state.z) <= distance + 1e-9
        ]
        if not near:
            continue
        world.set_state(state)
        visible = world.get_visible_ents()
        for ent in near:
            if ent in visible:
                seen.setdefault(ids[id(ent)], []).append(key)
    return {object_key: tuple(keys) for object_key, keys in sorted(seen.items())}


def build_lattice(
    spec: SceneSpec, config: Mapping[str, Any]
) -> tuple[dict[str, frozenset[str]], dict[str, tuple[str, ...]]]:
    """The successors of every state and the states that see each object, of ``spec``.

    ``config`` is the backend's resolved config (frame size, camera, agent
    radius, visibility distance).
    """
    world = process_world(config)
    world.load(spec, config["camera_height"], config["field_of_view"])
    successors = _lattice_graph(world, spec, config["agent_radius"])
    visible = _visible_objects(world, successors, config["visible_distance"])
    return successors, visible
