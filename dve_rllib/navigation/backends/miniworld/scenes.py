"""Seeded MiniWorld scene layouts for SAVN's object-goal navigation (no OpenGL here).

A scene name ``"miniworld_<room_type>_<id>"`` seeds its ``SceneSpec``:
rooms, textures and objects, each a MiniWorld mesh playing one of SAVN's
classes (``OBJECT_KINDS``; the table is in docs/navigation.md).
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass

import numpy as np

from dve_rllib.navigation.lattice import GRID_SIZE

ROOM_TYPES = ("kitchen", "living_room", "bedroom", "bathroom")
SCENE_IDS = tuple(range(1, 31))
# SAVN's split of its 30 FloorPlans per room type: 1-20 train, the odd
# 21-29 validation, the even 22-30 test.
SPLITS = {
    "train": tuple(range(1, 21)),
    "val": tuple(range(21, 30, 2)),
    "test": tuple(range(22, 31, 2)),
}
SCENE_PREFIX = "miniworld"
_NAME = re.compile(r"^miniworld_(kitchen|living_room|bedroom|bathroom)_(\d+)$")

# MiniWorld's texture families (``Texture.get`` loads "<name>_1.png").
WALL_TEXTURES = (
    "brick_wall", "cinder_blocks", "concrete", "drywall", "stucco",
    "wood_planks", "marble", "white", "cardboard", "wood",
)  # fmt: skip
FLOOR_TEXTURES = (
    "floor_tiles_bw", "wood", "wood_planks", "marble", "concrete_tiles",
    "asphalt", "cardboard", "concrete",
)  # fmt: skip
CEILING_TEXTURES = ("ceiling_tiles", "ceiling_tile_noborder", "concrete_tiles", "white", "drywall")
COLORS = ("blue", "green", "grey", "purple", "red", "yellow")


@dataclass(frozen=True)
class ObjectKind:
    """One MiniWorld object playing one SAVN class.

    ``entity`` is "mesh" (``MeshEnt(mesh, height)``; ``mesh`` may contain
    "{color}", filled per instance) or "box" (MiniWorld's coloured ``Box``
    cube of side ``height``).
    """

    savn_class: str
    entity: str
    mesh: str | None
    height: float
    room_types: tuple[str, ...]


# The mesh -> class mapping (tabled in docs/navigation.md).
OBJECT_KINDS: dict[str, ObjectKind] = {
    kind.savn_class: kind
    for kind in (
        ObjectKind("Box", "box", None, 0.4, ("kitchen", "living_room")),
        ObjectKind("Bowl", "mesh", "ball_{color}", 0.3, ("kitchen", "living_room")),
        ObjectKind("GarbageCan", "mesh", "barrel", 0.6, ("kitchen", "living_room")),
        ObjectKind("Microwave", "mesh", "medkit", 0.35, ("kitchen",)),
        ObjectKind("Fridge", "mesh", "doom_door", 1.2, ("kitchen",)),
        ObjectKind("Toaster", "mesh", "building", 0.3, ("kitchen",)),
        ObjectKind("Television", "mesh", "office_desk", 0.75, ("living_room",)),
        ObjectKind("Laptop", "mesh", "keycard", 0.3, ("living_room",)),
        ObjectKind("Pillow", "mesh", "duckie", 0.35, ("living_room",)),
        ObjectKind("HousePlant", "mesh", "tree", 0.8, ("bedroom",)),
        ObjectKind("Lamp", "mesh", "cone", 0.5, ("bedroom",)),
        ObjectKind("AlarmClock", "mesh", "key_{color}", 0.35, ("bedroom",)),
        ObjectKind("Book", "mesh", "barrier", 0.2, ("bedroom",)),
        ObjectKind("Sink", "mesh", "office_chair", 0.8, ("bathroom",)),
        ObjectKind("SoapBottle", "mesh", "potion", 0.3, ("bathroom",)),
        ObjectKind("ToiletPaper", "mesh", "tree_pine", 0.5, ("bathroom",)),
    )
}


def classes_of_room_type(room_type: str) -> tuple[str, ...]:
    """The SAVN classes a room type's scenes hold (SAVN's targets of that room type)."""
    check_room_type(room_type)
    return tuple(name for name, kind in OBJECT_KINDS.items() if room_type in kind.room_types)


@dataclass(frozen=True)
class RoomSpec:
    """A rectangular room (metres, on the 0.25 m lattice) and its texture names."""

    min_x: float
    max_x: float
    min_z: float
    max_z: float
    wall_tex: str = "concrete"
    floor_tex: str = "floor_tiles_bw"
    ceil_tex: str = "concrete_tiles"


@dataclass(frozen=True)
class DoorSpec:
    """An opening between rooms ``a`` and ``b`` along their shared wall.

    The wall is x = const when the rooms are side by side in x; the opening
    then spans ``lo``..``hi`` in z (and in x otherwise).
    """

    a: int
    b: int
    lo: float
    hi: float


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its SAVN class, floor position, heading (radians) and colour."""

    savn_class: str
    x: float
    z: float
    dir: float = 0.0
    color: str = "red"


@dataclass(frozen=True)
class SceneSpec:
    """Everything a scene holds; ``build_scene`` turns it into a ``LatticeScene``."""

    name: str
    room_type: str
    rooms: tuple[RoomSpec, ...]
    doors: tuple[DoorSpec, ...] = ()
    objects: tuple[ObjectSpec, ...] = ()


def check_room_type(room_type: str) -> str:
    if room_type not in ROOM_TYPES:
        raise ValueError(f"room type {room_type!r}: allowed are {', '.join(ROOM_TYPES)}")
    return room_type


def scene_name(room_type: str, scene_id: int) -> str:
    """``"miniworld_<room_type>_<id>"``; ValueError for an unknown room type or id."""
    check_room_type(room_type)
    if scene_id not in SCENE_IDS:
        raise ValueError(f"scene id {scene_id!r}: allowed are integers 1-30")
    return f"{SCENE_PREFIX}_{room_type}_{scene_id}"


def parse_scene_name(name: str) -> tuple[str, int]:
    """(room type, id) of a scene name; ValueError naming the value and the allowed form."""
    match = _NAME.match(name) if isinstance(name, str) else None
    if match is None or int(match.group(2)) not in SCENE_IDS:
        raise ValueError(
            f"scene name {name!r}: expected 'miniworld_<room_type>_<id>' with room_type one of "
            f"{', '.join(ROOM_TYPES)} and id 1-30, e.g. 'miniworld_kitchen_7'"
        )
    return match.group(1), int(match.group(2))


def scene_names(split: str, room_type: str | None = None) -> list[str]:
    """SAVN's split of the MiniWorld scenes, for one room type or all four."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: allowed are {', '.join(SPLITS)}")
    types = ROOM_TYPES if room_type is None else (check_room_type(room_type),)
    return [scene_name(kind, scene_id) for kind in types for scene_id in SPLITS[split]]


def _seed(name: str, attempt: int) -> int:
    # crc32, not hash(): Python salts str hashes per process.
    return zlib.crc32(f"{name}#{attempt}".encode())


def _lattice(rng: np.random.Generator, low_cells: int, high_cells: int) -> float:
    return GRID_SIZE * int(rng.integers(low_cells, high_cells + 1))


def generate_scene_spec(name: str, attempt: int = 0) -> SceneSpec:
    """The seeded layout of a scene name (``attempt`` re-rolls a layout the builder rejects)."""
    room_type, _ = parse_scene_name(name)
    rng = np.random.default_rng(_seed(name, attempt))
    textures = dict(
        wall_tex=str(rng.choice(WALL_TEXTURES)),
        floor_tex=str(rng.choice(FLOOR_TEXTURES)),
        ceil_tex=str(rng.choice(CEILING_TEXTURES)),
    )
    # Room sizes keep the lattice small (about 15-70 free cells with the
    # default 0.4 m agent) so that building a scene takes seconds.
    width, depth = _lattice(rng, 11, 14), _lattice(rng, 11, 14)
    rooms = [RoomSpec(0.0, width, 0.0, depth, **textures)]
    doors: list[DoorSpec] = []
    if rng.random() < 0.5:
        # A second room east of the first, sharing the wall x = width and
        # joined by a 1 m opening (a 0.4 m agent passes through its middle).
        width2, depth2 = _lattice(rng, 8, 10), _lattice(rng, 8, int(depth / GRID_SIZE))
        second = dict(textures, wall_tex=str(rng.choice(WALL_TEXTURES)))
        rooms.append(RoomSpec(width, width + width2, 0.0, depth2, **second))
        lo = _lattice(rng, 1, int(depth2 / GRID_SIZE) - 5)
        doors.append(DoorSpec(0, 1, lo, lo + 1.0))
    classes = list(classes_of_room_type(room_type))
    count = int(rng.integers(3, 6))
    chosen = [str(c) for c in rng.choice(classes, size=min(count, len(classes)), replace=False)]
    # Room types with few classes get a second instance of one of them.
    while len(chosen) < 3:
        chosen.append(str(rng.choice(classes)))
    door_points = [
        (rooms[d.a].max_x, (d.lo + d.hi) / 2) for d in doors
    ]  # doors join room 0's east wall to room 1's west wall
    objects: list[ObjectSpec] = []
    for savn_class in chosen:
        room = rooms[int(rng.integers(len(rooms)))]
        radius = object_radius_hint(savn_class)
        for _ in range(100):
            x, z = _object_position(rng, room, radius)
            clear_of_objects = all(
                np.hypot(x - o.x, z - o.z) > radius + object_radius_hint(o.savn_class) + 0.1
                for o in objects
            )
            # Keep doorways passable: an object there would cut a room off.
            clear_of_doors = all(np.hypot(x - dx, z - dz) > radius + 0.9 for dx, dz in door_points)
            if clear_of_objects and clear_of_doors:
                objects.append(
                    ObjectSpec(
                        savn_class,
                        x,
                        z,
                        dir=round(float(rng.uniform(-np.pi, np.pi)), 3),
                        color=str(rng.choice(COLORS)),
                    )
                )
                break
    return SceneSpec(name, room_type, tuple(rooms), tuple(doors), tuple(objects))


def _object_position(
    rng: np.random.Generator, room: RoomSpec, radius: float
) -> tuple[float, float]:
    """A position on a 0.05 m grid inside ``room``, clear of its walls by ``radius``.

    Most objects stand against a wall, as furniture does: objects in the
    middle of a 3 m room leave a 0.4 m agent little connected floor.
    """
    low_x, high_x = room.min_x + radius + 0.05, room.max_x - radius - 0.05
    low_z, high_z = room.min_z + radius + 0.05, room.max_z - radius - 0.05
    x, z = float(rng.uniform(low_x, high_x)), float(rng.uniform(low_z, high_z))
    if rng.random() < 0.8:
        wall = int(rng.integers(4))
        if wall == 0:
            x = low_x
        elif wall == 1:
            x = high_x
        elif wall == 2:
            z = low_z
        else:
            z = high_z

    def snap(value: float, low: float, high: float) -> float:
        # To the 0.05 m grid, staying inside the clear band [low, high].
        lowest, highest = math.ceil(low / 0.05 - 1e-9), math.floor(high / 0.05 + 1e-9)
        return round(min(max(round(value / 0.05), lowest), highest) * 0.05, 2)

    return snap(x, low_x, high_x), snap(z, low_z, high_z)


# Bounding radii (metres) of the kinds at their heights, measured from the
# shipped meshes' extents as MeshEnt computes them; used only to space the
# objects apart when generating (the builder uses MiniWorld's own radii).
_RADIUS_HINTS = {
    "Box": 0.29, "Bowl": 0.22, "GarbageCan": 0.3, "Microwave": 0.22, "Fridge": 0.61,
    "Toaster": 0.2, "Television": 0.44, "Laptop": 0.12, "Pillow": 0.24,
    "HousePlant": 0.53, "Lamp": 0.23, "AlarmClock": 0.43, "Book": 0.36, "Sink": 0.34,
    "SoapBottle": 0.11, "ToiletPaper": 0.2,
}  # fmt: skip


def object_radius_hint(savn_class: str) -> float:
    return _RADIUS_HINTS[savn_class]
