"""MiniWorld scenes written in SAVN's offline format, for the "savn_offline" backend.

``export_savn_offline(config, scenes, out_dir)`` (``rllib navigation
export-miniworld``) renders every state once and writes SAVN's scene
folders; ``random_projection_features`` stands in for ResNet-18.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.miniworld.backend import MiniWorldBackend, make_backend
from dve_rllib.navigation.backends.miniworld.scenes import parse_scene_name, scene_names
from dve_rllib.navigation.backends.offline import savn_format

__all__ = ["expand_scene_names", "export_savn_offline", "random_projection_features"]

FEATURE_MAP_SHAPE = (1, *savn_format.FEATURE_SHAPE)


def expand_scene_names(items: Iterable[str]) -> list[str]:
    """Scene names, each given as a name or as ``split:<split>[:<room_type>]`` (all of a split).

    ValueError naming the item for a name that is no MiniWorld scene, or an
    unknown split or room type.
    """
    names: list[str] = []
    for item in items:
        if item.startswith("split:"):
            parts = item.split(":")
            if len(parts) > 3:
                raise ValueError(f"{item!r}: expected split:<split>[:<room_type>]")
            names.extend(scene_names(parts[1], parts[2] if len(parts) > 2 else None))
        else:
            parse_scene_name(item)
            names.append(item)
    return names


def random_projection_features(frame: np.ndarray, seed: int = 0) -> np.ndarray:
    """A deterministic (1, 512, 7, 7) float32 stand-in for SAVN's ResNet-18 feature map.

    NOT ResNet-18 (its ImageNet weights cannot be downloaded here): the
    frame is box-filtered to 28 x 28, cut into 7 x 7 patches of 4 x 4 x 3
    values, and each patch is projected to 512 channels by a fixed Gaussian
    matrix (seeded by ``seed``) and rectified, so like ResNet's map it is
    non-negative, spatial and a function of the frame alone.
    """
    from PIL import Image  # PIL and h5py: imported where used, only when exporting

    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(
            f"frame of shape {frame.shape} dtype {frame.dtype}: expected (H, W, 3) uint8"
        )
    small = np.asarray(
        Image.fromarray(frame).resize((28, 28), Image.Resampling.BOX), dtype=np.float32
    )
    patches = (small / 255.0 - 0.5).reshape(7, 4, 7, 4, 3).transpose(0, 2, 1, 3, 4).reshape(49, 48)
    weights = np.random.default_rng(seed).standard_normal((48, 512)).astype(np.float32)
    features = np.maximum(patches @ (weights / np.sqrt(48.0)), 0.0)
    return features.T.reshape(1, 512, 7, 7).astype(np.float32)


def _savn_name(name: str) -> str:
    """SAVN's scene name of a MiniWorld scene: the same room type and scene number."""
    room_type, scene_id = parse_scene_name(name)
    return task.scene_name(room_type, scene_id)


def export_savn_offline(
    backend_or_config: MiniWorldBackend | Mapping[str, Any] | None,
    scene_names: Iterable[str],
    out_dir: str | os.PathLike,
    features: str | Callable[[np.ndarray], np.ndarray] | None = "random_projection",
    features_file: str = savn_format.FEATURES_FILE,
    savn_names: bool = True,
) -> list[Path]:
    """Write scenes in SAVN's offline format under ``out_dir/<scene>/``; returns the folders.

    With ``savn_names`` (default) each scene's folder has SAVN's name for its
    room type and id (``miniworld_kitchen_7`` -> ``FloorPlan7_physics``,
    ``miniworld_bedroom_22`` -> ``FloorPlan322``), so that the
    ``savn_offline`` backend reads the export with SAVN's splits, exactly as
    it reads SAVN's own data; ``savn_names=False`` keeps the MiniWorld names.

    Per scene: ``graph.json`` (networkx ``node_link_data`` of the DiGraph,
    edges under "links"), ``grid.json`` ([{x, y, z}] of the free points,
    y = 0: MiniWorld's agent stands at floor level),
    ``visible_object_map.json`` ({objectId: [state keys]}), ``images.hdf5``
    (one uint8 (H, W, 3) dataset per state key) and, unless
    ``features`` is None, ``features_file`` with one (1, 512, 7, 7) float32
    dataset per key: "random_projection" uses ``random_projection_features``
    (not ResNet-18: the name is SAVN's so its readers find the file); a
    callable maps a frame to such an array.
    """
    import h5py

    if isinstance(backend_or_config, MiniWorldBackend):
        backend = backend_or_config
    else:
        backend = make_backend(backend_or_config)
    if features == "random_projection":
        feature_fn = random_projection_features
    elif features is None or callable(features):
        feature_fn = features
    else:
        raise ValueError(
            f"features {features!r}: allowed are 'random_projection', None or a callable"
        )
    written = []
    for name in scene_names:
        scene = backend.load_scene(name)
        folder = Path(out_dir) / (_savn_name(name) if savn_names else name)
        folder.mkdir(parents=True, exist_ok=True)
        keys = sorted(scene.successors)
        # Sorted, so that an export's files do not depend on the build's set order.
        successors = {key: sorted(scene.successors[key]) for key in keys}
        savn_format.write_graph(folder / savn_format.GRAPH_FILE, successors)
        # y = 0: MiniWorld's agent stands at floor level.
        savn_format.write_grid(folder / savn_format.GRID_FILE, keys, y=0.0)
        savn_format.write_visible_object_map(
            folder / savn_format.VISIBLE_OBJECT_MAP_FILE, scene.visible_objects
        )
        # Both files in one pass: each frame is rendered once.
        with h5py.File(folder / savn_format.IMAGES_FILE, "w") as images:
            feature_file = h5py.File(folder / features_file, "w") if feature_fn else None
            try:
                for key in keys:
                    frame = scene.observe(key)
                    images.create_dataset(key, data=frame)
                    if feature_file is not None:
                        value = np.asarray(feature_fn(frame), dtype=np.float32)
                        if value.shape != FEATURE_MAP_SHAPE:
                            raise ValueError(
                                f"features of {key!r} have shape {value.shape}: "
                                "expected (1, 512, 7, 7)"
                            )
                        feature_file.create_dataset(key, data=value)
            finally:
                if feature_file is not None:
                    feature_file.close()
        written.append(folder)
    return written
