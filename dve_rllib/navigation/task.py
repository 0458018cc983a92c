"""SAVN's navigation task as data: scenes, splits, targets, rewards, episode lengths.

All taken from allenai/savn's code (its sources are listed in
docs/navigation.md, "SAVN's rules, from SAVN's code").
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

ROOM_TYPES = ("kitchen", "living_room", "bedroom", "bathroom")
# The hundred of each room type's scene numbers (kitchens are 1-30).
ROOM_BASES = {"kitchen": 0, "living_room": 200, "bedroom": 300, "bathroom": 400}
SCENES_PER_ROOM = 30

SPLITS = ("train", "val", "test")
SPLIT_OFFSETS: dict[str, tuple[int, ...]] = {
    "train": tuple(range(1, 21)),
    "val": tuple(range(21, 31, 2)),
    "test": tuple(range(22, 31, 2)),
}

TARGETS: dict[str, tuple[str, ...]] = {
    "kitchen": ("Toaster", "Microwave", "Fridge", "CoffeeMaker", "GarbageCan", "Box", "Bowl"),
    "living_room": ("Pillow", "Laptop", "Television", "GarbageCan", "Box", "Bowl"),
    "bedroom": ("HousePlant", "Lamp", "Book", "AlarmClock"),
    "bathroom": ("Sink", "ToiletPaper", "SoapBottle", "LightSwitch"),
}
# SAVN's FULL_OBJECT_CLASS_LIST without repetitions, in its order.
ALL_TARGETS: tuple[str, ...] = tuple(dict.fromkeys(t for r in ROOM_TYPES for t in TARGETS[r]))

GOAL_SUCCESS_REWARD = 5.0
STEP_PENALTY = -0.01
TRAIN_MAX_EPISODE_STEPS = 30
EVAL_MAX_EPISODE_STEPS = 100
EVAL_MAX_EPISODE_STEPS_LIVING_ROOM = 200

# SAVN's GloVe vectors (300-d) of its targets, shipped with the package. SAVN's
# own glove_map300d.hdf5 also has CoffeeMaker and LightSwitch, which this file
# lacks (neither is the target of any episode in SAVN's val/test files).
DEFAULT_GLOVE_FILE = "savn_glove300.json"
GLOVE_DIM = 300

_SCENE_NAME = re.compile(r"^FloorPlan(\d+)(_physics)?$")


def default_glove_path() -> Path:
    """The GloVe file shipped with the package (``data/savn_glove300.json``)."""
    return Path(str(resources.files("dve_rllib.navigation") / "data" / DEFAULT_GLOVE_FILE))


def check_room_type(room_type: str) -> str:
    if room_type not in ROOM_TYPES:
        raise ValueError(f"room type {room_type!r}: allowed are {', '.join(ROOM_TYPES)}")
    return room_type


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: allowed are {', '.join(SPLITS)}")
    return split


def scene_name(room_type: str, offset: int) -> str:
    """SAVN's name of the scene ``offset`` (1-30) of a room type, e.g. FloorPlan201_physics."""
    check_room_type(room_type)
    if not 1 <= offset <= SCENES_PER_ROOM:
        raise ValueError(f"scene offset {offset!r}: allowed are 1 to {SCENES_PER_ROOM}")
    number = ROOM_BASES[room_type] + offset
    # SAVN's data keeps the "_physics" suffix for kitchens and living rooms only.
    suffix = "_physics" if room_type in ("kitchen", "living_room") else ""
    return f"FloorPlan{number}{suffix}"


def scene_names(split: str, room_type: str) -> list[str]:
    """The scenes of a split and room type, in SAVN's order (by number)."""
    check_split(split)
    return [scene_name(room_type, offset) for offset in SPLIT_OFFSETS[split]]


def parse_scene_name(name: str) -> tuple[str, int]:
    """(room type, offset 1-30) of one of SAVN's scene names; ValueError naming it otherwise."""
    match = _SCENE_NAME.match(name) if isinstance(name, str) else None
    if match is not None:
        number = int(match.group(1))
        for room_type, base in ROOM_BASES.items():
            offset = number - base
            if 1 <= offset <= SCENES_PER_ROOM and scene_name(room_type, offset) == name:
                return room_type, offset
    raise ValueError(
        f"scene {name!r}: not one of SAVN's scenes; allowed are FloorPlan1_physics to "
        "FloorPlan30_physics (kitchen), FloorPlan201_physics to FloorPlan230_physics "
        "(living room), FloorPlan301 to FloorPlan330 (bedroom), FloorPlan401 to "
        "FloorPlan430 (bathroom)"
    )


def room_type_of(name: str) -> str:
    """The room type of one of SAVN's scene names."""
    return parse_scene_name(name)[0]


def split_of(name: str) -> str:
    """The split (train, val or test) that one of SAVN's scenes belongs to."""
    offset = parse_scene_name(name)[1]
    return next(split for split in SPLITS if offset in SPLIT_OFFSETS[split])


def check_target(target: str) -> str:
    if target not in ALL_TARGETS:
        raise ValueError(f"target class {target!r}: allowed are {', '.join(ALL_TARGETS)}")
    return target


def max_episode_steps(split: str, room_type: str) -> int:
    """SAVN's episode length limit: 30 in training, 100 in evaluation (200 for living rooms)."""
    check_split(split)
    check_room_type(room_type)
    if split == "train":
        return TRAIN_MAX_EPISODE_STEPS
    if room_type == "living_room":
        return EVAL_MAX_EPISODE_STEPS_LIVING_ROOM
    return EVAL_MAX_EPISODE_STEPS
