"""A tiny dataset in SAVN's exact offline format (written once per session by conftest.py).

Every scene has the same 3 x 2 grid with one blocked cell (x right, z up):

    z=0.25   A (0.00, 0.25)   #  (0.25, 0.25)   C (0.50, 0.25)
    z=0.00   D (0.00, 0.00)   E  (0.25, 0.00)   F (0.50, 0.00)

so the graph (SAVN's stepping rule: 8 headings, horizons 0 and 30, diagonal
moves) has 5 cells x 16 = 80 states. The goal object of each scene is
visible from C facing +z (rotation 0) at both horizons; a second kitchen
object from D facing -z looking down (horizon 30 only).

Layout of the session folder, as SAVN's data.tar.gz and repository:

    data/thor_offline_data/<scene>/{graph,grid,visible_object_map}.json,
                                   resnet18_featuremap.hdf5 (images.hdf5 in FloorPlan1_physics)
    data/thor_glove/glove_map300d.hdf5   (all 18 target classes)
    test_val_split/kitchen_val.pkl       (SAVN's episode pickles)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.offline import savn_format
from dve_rllib.navigation.lattice import HORIZONS, ROTATIONS, state_key

FREE_CELLS = [(0.0, 0.25), (0.5, 0.25), (0.0, 0.0), (0.25, 0.0), (0.5, 0.0)]
BLOCKED = (0.25, 0.25)
C = (0.5, 0.25)
D = (0.0, 0.0)

# One goal type per scene (a target of the scene's room type), plus in the
# kitchens a second target (Microwave) and a non-target object (Chair).
GOALS = {
    "FloorPlan1_physics": "Toaster",
    "FloorPlan201_physics": "Laptop",
    "FloorPlan301": "Lamp",
    "FloorPlan401": "Sink",
    "FloorPlan21_physics": "Toaster",
    "FloorPlan22_physics": "Toaster",
}
TRAIN_SCENES = ["FloorPlan1_physics", "FloorPlan201_physics", "FloorPlan301", "FloorPlan401"]
FRAME_SHAPE = (8, 8, 3)


@dataclass(frozen=True)
class TinyData:
    root: Path
    data_dir: Path
    glove_path: Path
    episodes_dir: Path
    val_episodes: list[dict]

    def config(self, **overrides):
        base = {
            "backend": "savn_offline",
            "data_dir": str(self.data_dir),
            "split": "train",
            "scenes": TRAIN_SCENES,
            "seed": 3,
        }
        base.update(overrides)
        return base


def visible_objects(scene: str) -> dict[str, list[str]]:
    goal = GOALS[scene]
    objects = {f"{goal}|+00.50|+00.90|+01.25": [state_key(*C, 0, h) for h in HORIZONS]}
    if task.room_type_of(scene) == "kitchen":
        objects["Microwave|-00.20|+00.10|-01.00"] = [state_key(*D, 180, 30)]
        objects["Chair|+00.10|+00.00|+00.30"] = [state_key(*D, 0, 0)]
    return objects


def write_tiny_dataset(root: Path) -> TinyData:
    rng = np.random.default_rng(0)
    data_dir = root / "data" / "thor_offline_data"
    successors = savn_format.successors_on_grid(FREE_CELLS)
    assert len(successors) == len(FREE_CELLS) * len(ROTATIONS) * len(HORIZONS)
    for scene in GOALS:
        features = {
            key: rng.random(savn_format.FEATURE_SHAPE, dtype=np.float32) for key in successors
        }
        savn_format.write_scene(data_dir, scene, successors, visible_objects(scene), features)
    frames = {key: rng.integers(0, 256, FRAME_SHAPE, dtype=np.uint8) for key in successors}
    savn_format.write_scene(
        data_dir,
        "FloorPlan1_physics",
        successors,
        visible_objects("FloorPlan1_physics"),
        frames,
        images_file_name=savn_format.IMAGES_FILE,
    )
    glove = {name: rng.standard_normal(task.GLOVE_DIM) for name in task.ALL_TARGETS}
    glove_path = savn_format.write_glove(
        root / "data" / "thor_glove" / savn_format.GLOVE_FILE, glove
    )
    episodes_dir = root / "test_val_split"
    val_episodes = [
        {
            "scene": "FloorPlan21_physics",
            "goal_object_type": "Toaster",
            "task_data": ["Toaster|+00.50|+00.90|+01.25"],
            "state": state_key(*D, 0, 0),
            "glove_embedding": glove["Toaster"],
        },
        {
            "scene": "FloorPlan21_physics",
            "goal_object_type": "Microwave",
            "task_data": ["Microwave|-00.20|+00.10|-01.00"],
            "state": state_key(0.5, 0.0, 270, 0),
            "glove_embedding": glove["Microwave"],
        },
        {
            # Another val scene, not in the tiny data: filtered out by scenes=[...].
            "scene": "FloorPlan23_physics",
            "goal_object_type": "Fridge",
            "task_data": ["Fridge|+00.00|+00.00|+00.00"],
            "state": state_key(0.0, 0.25, 90, 0),
            "glove_embedding": glove["Fridge"],
        },
    ]
    savn_format.write_episode_file(
        savn_format.episode_file_path(episodes_dir, "kitchen", "val"), val_episodes
    )
    return TinyData(root, data_dir, glove_path, episodes_dir, val_episodes)


class FakeEnvContext(dict):
    """RLlib's EnvContext without Ray: a dict with worker_index, num_workers, vector_index."""

    def __init__(self, config, worker_index=0, num_workers=0, vector_index=0):
        super().__init__(config)
        self.worker_index = worker_index
        self.num_workers = num_workers
        self.vector_index = vector_index
        self.remote = False
