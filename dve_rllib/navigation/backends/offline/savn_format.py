"""SAVN's offline scene data and episode files, read and written.

One folder per scene under ``data_dir`` (``graph.json``,
``visible_object_map.json``, ``grid.json``, the HDF5 features or images),
the GloVe file, and the pickled val/test episodes (through ``savn_codec``);
the format is in docs/navigation.md.
"""

from __future__ import annotations

import json
import os
import pickle
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.navigation import task
from dve_rllib.navigation.backends.offline import savn_codec
from dve_rllib.navigation.backends.offline.savn_codec import PickledTensor, ThorAgentState
from dve_rllib.navigation.lattice import (
    LatticeScene,
    lattice_successors,
    parse_key,
)

# h5py and networkx are imported where used: importing this module costs neither.
GRAPH_FILE = "graph.json"
GRID_FILE = "grid.json"
VISIBLE_OBJECT_MAP_FILE = "visible_object_map.json"
FEATURES_FILE = "resnet18_featuremap.hdf5"
IMAGES_FILE = "images.hdf5"
GLOVE_FILE = "glove_map300d.hdf5"
FEATURE_SHAPE = (512, 7, 7)

# Where SAVN's README says to get the data (data.tar.gz: thor_offline_data
# with ResNet features, thor_glove; the second archive has images.hdf5 too).
SAVN_DATA_URL = "https://prior-datasets.s3.us-east-2.amazonaws.com/savn/data.tar.gz"
SAVN_IMAGES_URL = (
    "https://prior-datasets.s3.us-east-2.amazonaws.com/savn/offline_data_with_images.tar.gz"
)

EPISODE_KEYS = ("scene", "goal_object_type", "task_data", "state", "glove_embedding")
# SAVN's file names use the room type as in datasets/data.py.
EPISODE_SPLITS = ("val", "test", "test_val")


# --------------------------------------------------------------------------- files


def _missing_data_message(path: Path) -> str:
    return (
        f"SAVN offline data directory {str(path)!r} does not exist. Download SAVN's "
        f"offline data ({SAVN_DATA_URL}, or {SAVN_IMAGES_URL} for RGB frames; see the "
        "allenai/savn README), untar it and set data_dir to its data/thor_offline_data, "
        "or use backend='miniworld'"
    )


def check_data_dir(data_dir: str | os.PathLike) -> Path:
    """The data directory as an absolute path; FileNotFoundError saying how to get it if absent."""
    path = Path(data_dir).expanduser().absolute()
    if not path.is_dir():
        raise FileNotFoundError(_missing_data_message(path))
    return path


def scene_dir(data_dir: str | os.PathLike, name: str) -> Path:
    """``<data_dir>/<name>``; FileNotFoundError naming both if the scene's folder is absent."""
    root = check_data_dir(data_dir)
    path = root / name
    if not path.is_dir():
        raise FileNotFoundError(
            f"scene {name!r}: no folder {str(path)!r} in the SAVN data directory "
            f"{str(root)!r} (it should hold {GRAPH_FILE}, {VISIBLE_OBJECT_MAP_FILE} and "
            f"{FEATURES_FILE} or {IMAGES_FILE})"
        )
    return path


def _read_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{str(path)!r}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{str(path)!r}: not valid JSON ({error})") from None


def _check_key(key: Any, path: Path, what: str) -> str:
    if not isinstance(key, str):
        raise ValueError(f"{str(path)!r}: {what} {key!r} is not a state key string")
    try:
        parse_key(key)
    except ValueError as error:
        raise ValueError(f"{str(path)!r}: {what}: {error}") from None
    return key


def load_graph(path: str | os.PathLike) -> dict[str, frozenset[str]]:
    """SAVN's ``graph.json`` as {state key: keys one movement away}.

    SAVN reads it with ``node_link_graph(...).to_directed()``, so an undirected
    file counts both ways here too. Both edge-list names are accepted: SAVN's
    "links" and the "edges" of files written by networkx >= 3.6 defaults.
    """
    from networkx.readwrite import json_graph

    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict) or "nodes" not in data:
        raise ValueError(f"{str(path)!r}: expected networkx node_link_data with 'nodes'")
    edges = "links" if "links" in data else "edges" if "edges" in data else None
    if edges is None:
        raise ValueError(f"{str(path)!r}: expected node_link_data with a 'links' edge list")
    try:
        graph = json_graph.node_link_graph(data, edges=edges).to_directed()
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{str(path)!r}: not networkx node_link_data ({error!r})") from None
    for node in graph.nodes:
        _check_key(node, path, "node")
    return {node: frozenset(graph.successors(node)) for node in graph.nodes}


def load_grid(path: str | os.PathLike) -> list[dict[str, float]]:
    """SAVN's ``grid.json``: the reachable positions, [{"x", "y", "z"}]."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, list) or not all(
        isinstance(p, dict) and {"x", "y", "z"} <= set(p) for p in data
    ):
        raise ValueError(f"{str(path)!r}: expected a list of {{'x', 'y', 'z'}} positions")
    return data


def load_visible_object_map(path: str | os.PathLike) -> dict[str, tuple[str, ...]]:
    """SAVN's ``visible_object_map.json``: {objectId: state keys it is visible from}."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r}: expected {{objectId: [state keys]}}")
    out = {}
    for object_id, keys in data.items():
        if not isinstance(keys, list):
            raise ValueError(f"{str(path)!r}: object {object_id!r}: expected a list of state keys")
        out[object_id] = tuple(_check_key(key, path, f"object {object_id!r}") for key in keys)
    return out


class StateObservations:
    """The visual input of each state, read lazily from an HDF5 file with a small LRU cache.

    ``kind`` "features": datasets of shape (1, 512, 7, 7) (or (512, 7, 7)),
    returned as float32 (512, 7, 7); "images": RGB frames (H, W, 3) uint8.
    The file opens on the first read, so a scene costs no file handle until
    it is used (and the object can be built before a fork).
    """

    def __init__(self, path: str | os.PathLike, kind: str = "features", cache_size: int = 128):
        if kind not in ("features", "images"):
            raise ValueError(f"observation kind {kind!r}: allowed are features, images")
        self.path = Path(path)
        self.kind = kind
        self.cache_size = max(0, int(cache_size))
        self._file = None
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()

    def _open(self):
        if self._file is None:
            import h5py

            if not self.path.is_file():
                raise FileNotFoundError(f"{str(self.path)!r}: file not found")
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as error:
                raise ValueError(
                    f"{str(self.path)!r}: not a readable HDF5 file ({error})"
                ) from None
        return self._file

    def keys(self) -> list[str]:
        return list(self._open().keys())

    def __call__(self, key: str) -> np.ndarray:
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            return cached
        file = self._open()
        if key not in file:
            raise KeyError(f"{str(self.path)!r}: no dataset for state {key!r}")
        value = self._convert(key, file[key][()])
        if self.cache_size:
            self._cache[key] = value
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return value

    def _convert(self, key: str, value: np.ndarray) -> np.ndarray:
        if self.kind == "features":
            if value.shape == (1, *FEATURE_SHAPE):
                value = value[0]
            if value.shape != FEATURE_SHAPE:
                raise ValueError(
                    f"{str(self.path)!r}: state {key!r} has features of shape {value.shape}, "
                    f"expected (1, {', '.join(map(str, FEATURE_SHAPE))})"
                )
            return np.ascontiguousarray(value, dtype=np.float32)
        if value.ndim != 3 or value.shape[-1] != 3:
            raise ValueError(
                f"{str(self.path)!r}: state {key!r} has a frame of shape {value.shape}, "
                "expected (H, W, 3)"
            )
        return np.ascontiguousarray(value, dtype=np.uint8)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._cache.clear()


def observation_kind(images_file_name: str) -> str:
    """ "images" for SAVN's RGB frames (``images.hdf5``), "features" for anything else."""
    return "images" if Path(images_file_name).name == IMAGES_FILE else "features"


def load_scene(
    data_dir: str | os.PathLike,
    name: str,
    room_type: str | None = None,
    images_file_name: str = FEATURES_FILE,
    cache_size: int = 128,
) -> LatticeScene:
    """One scene of SAVN's offline data as a :class:`LatticeScene` (features read lazily)."""
    folder = scene_dir(data_dir, name)
    if room_type is None:
        room_type = task.room_type_of(name)
    successors = load_graph(folder / GRAPH_FILE)
    visible = load_visible_object_map(folder / VISIBLE_OBJECT_MAP_FILE)
    observations_path = folder / images_file_name
    if not observations_path.is_file():
        raise FileNotFoundError(
            f"scene {name!r}: {str(observations_path)!r} not found (images_file_name "
            f"{images_file_name!r}; SAVN's data has {FEATURES_FILE}, its data with images "
            f"also {IMAGES_FILE})"
        )
    observe = StateObservations(observations_path, observation_kind(images_file_name), cache_size)
    return LatticeScene(name, room_type, successors, visible, observe)


def load_glove(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """GloVe target vectors {object type: float32 [300]} from SAVN's HDF5 file or a JSON file."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(
            f"GloVe file {str(path)!r} not found (SAVN's is data/thor_glove/{GLOVE_FILE}; "
            "a JSON file {type: [300 floats]} also works)"
        )
    if path.suffix.lower() == ".json":
        data = _read_json(path)
        if not isinstance(data, dict):
            raise ValueError(f"{str(path)!r}: expected {{object type: [300 floats]}}")
        items = data.items()
    else:
        import h5py

        try:
            with h5py.File(path, "r") as file:
                items = [(name, file[name][()]) for name in file.keys()]
        except OSError as error:
            raise ValueError(f"{str(path)!r}: not a readable HDF5 file ({error})") from None
    vectors = {}
    for name, value in items:
        try:
            vector = np.asarray(value, dtype=np.float32).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{str(path)!r}: {name!r} is not a vector of numbers") from None
        if vector.shape != (task.GLOVE_DIM,):
            raise ValueError(
                f"{str(path)!r}: {name!r} has {vector.size} numbers, expected {task.GLOVE_DIM}"
            )
        vectors[str(name)] = vector
    return vectors


# --------------------------------------------------------------------------- episodes


@dataclass(frozen=True)
class SavnEpisode:
    """One of SAVN's evaluation episodes (an entry of ``test_val_split/<room>_<split>.pkl``)."""

    scene: str
    goal_object_type: str
    task_data: tuple[str, ...]
    state: ThorAgentState
    embedding: Any = field(default=None, repr=False, compare=False)

    @property
    def start_key(self) -> str:
        return self.state.key()

    @property
    def glove_embedding(self) -> np.ndarray | None:
        """The pickled GloVe vector (float32 [300]), decoded when read."""
        if isinstance(self.embedding, PickledTensor):
            return self.embedding.numpy()
        return None if self.embedding is None else np.asarray(self.embedding, dtype=np.float32)


def episode_file_path(episodes_dir: str | os.PathLike, room_type: str, split: str) -> Path:
    """``<episodes_dir>/<room_type>_<split>.pkl`` (SAVN's test_val_split/ naming)."""
    task.check_room_type(room_type)
    if split not in EPISODE_SPLITS:
        raise ValueError(f"episode split {split!r}: allowed are {', '.join(EPISODE_SPLITS)}")
    return Path(episodes_dir).expanduser() / f"{room_type}_{split}.pkl"


def load_episode_file(path: str | os.PathLike) -> list[SavnEpisode]:
    """SAVN's pickled evaluation episodes, loaded with ``savn_codec.SafeUnpickler``."""
    path = Path(path).expanduser()
    try:
        with open(path, "rb") as f:
            data = savn_codec.load(f, path)
    except FileNotFoundError:
        raise FileNotFoundError(
            f"episode file {str(path)!r} not found (SAVN's are in the test_val_split/ folder "
            "of the allenai/savn repository)"
        ) from None
    except pickle.UnpicklingError:
        raise
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as error:
        raise ValueError(f"{str(path)!r}: not a SAVN episode file ({error!r})") from None
    if not isinstance(data, list):
        raise ValueError(
            f"{str(path)!r}: expected a list of episode dicts, got {type(data).__name__}"
        )
    episodes = []
    for index, entry in enumerate(data):
        if not isinstance(entry, dict) or not set(EPISODE_KEYS) - {"glove_embedding"} <= set(entry):
            raise ValueError(
                f"{str(path)!r}: episode {index} is not a dict with keys {', '.join(EPISODE_KEYS)}"
            )
        state = entry["state"]
        if not isinstance(state, ThorAgentState):
            raise ValueError(f"{str(path)!r}: episode {index}: 'state' is not a ThorAgentState")
        task_data = entry["task_data"]
        if not isinstance(task_data, list | tuple) or not all(
            isinstance(t, str) for t in task_data
        ):
            raise ValueError(
                f"{str(path)!r}: episode {index}: 'task_data' is not a list of objectIds"
            )
        episodes.append(
            SavnEpisode(
                scene=str(entry["scene"]),
                goal_object_type=str(entry["goal_object_type"]),
                task_data=tuple(task_data),
                state=state,
                embedding=entry.get("glove_embedding"),
            )
        )
    return episodes


# --------------------------------------------------------------------------- writers


def write_episode_file(
    path: str | os.PathLike, episodes: Iterable[SavnEpisode | Mapping[str, Any]], y: float = 0.9
) -> Path:
    """Write episodes in SAVN's pickle format (pickle protocol 3, as SAVN's files).

    An episode is a :class:`SavnEpisode` or a dict with SAVN's keys; its state
    may be a ThorAgentState, an AgentState or a key (y is then ``y``); its
    embedding, if any, is stored as a torch tensor, as in SAVN's files (torch
    itself is not needed).
    """
    entries = []
    for episode in episodes:
        if isinstance(episode, SavnEpisode):
            fields = {
                "scene": episode.scene,
                "goal_object_type": episode.goal_object_type,
                "task_data": list(episode.task_data),
                "state": episode.state,
                "glove_embedding": episode.glove_embedding,
            }
        else:
            fields = dict(episode)
        embedding = fields.get("glove_embedding")
        tensor = None if embedding is None else savn_codec.pickled_tensor(embedding)
        entries.append(
            {
                "scene": str(fields["scene"]),
                "glove_embedding": tensor,
                "goal_object_type": str(fields["goal_object_type"]),
                "task_data": list(fields["task_data"]),
                "state": savn_codec.savn_state(fields["state"], y),
            }
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        savn_codec.dump(entries, f)
    return path


def successors_on_grid(free_cells: Iterable[tuple[float, float]]) -> dict[str, frozenset[str]]:
    """SAVN's graph over the free (x, z) cells of a 0.25 m grid (``lattice.lattice_successors``)."""
    return lattice_successors({(round(x, 2), round(z, 2)) for x, z in free_cells})


def write_graph(path: str | os.PathLike, successors: Mapping[str, Iterable[str]]) -> Path:
    """Write ``graph.json`` as SAVN does: node_link_data of a DiGraph, edges under "links"."""
    import networkx as nx
    from networkx.readwrite import json_graph

    graph = nx.DiGraph()
    graph.add_nodes_from(successors)
    graph.add_edges_from((key, following) for key, keys in successors.items() for following in keys)
    path = Path(path)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(json_graph.node_link_data(graph, edges="links"), f)
    return path


def write_grid(path: str | os.PathLike, state_keys: Iterable[str], y: float) -> Path:
    """Write ``grid.json``: every (x, z) position of the states, sorted, at height ``y``."""
    positions = sorted({(parse_key(k).x, parse_key(k).z) for k in state_keys})
    path = Path(path)
    with open(path, "w", encoding="utf-8") as f:
        json.dump([{"x": x, "y": y, "z": z} for x, z in positions], f)
    return path


def write_visible_object_map(
    path: str | os.PathLike, visible_objects: Mapping[str, Iterable[str]]
) -> Path:
    """Write ``visible_object_map.json``: {objectId: [state keys it is visible from]}."""
    path = Path(path)
    with open(path, "w", encoding="utf-8") as f:
        json.dump({obj: list(keys) for obj, keys in visible_objects.items()}, f)
    return path


def write_scene(
    data_dir: str | os.PathLike,
    name: str,
    successors: Mapping[str, Iterable[str]],
    visible_objects: Mapping[str, Iterable[str]],
    observations: Mapping[str, np.ndarray],
    images_file_name: str = FEATURES_FILE,
    y: float = 0.9,
) -> Path:
    """Write one scene folder in SAVN's format; returns ``<data_dir>/<name>``.

    ``observations`` maps every state key to its features (512, 7, 7), stored
    as SAVN's (1, 512, 7, 7) float32, or (``images_file_name`` "images.hdf5")
    to its RGB frame (H, W, 3) uint8. grid.json gets every position of the
    graph at height ``y``.
    """
    import h5py

    folder = Path(data_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    write_graph(folder / GRAPH_FILE, successors)
    write_grid(folder / GRID_FILE, successors, y)
    write_visible_object_map(folder / VISIBLE_OBJECT_MAP_FILE, visible_objects)
    kind = observation_kind(images_file_name)
    with h5py.File(folder / images_file_name, "w") as file:
        for key in successors:
            value = np.asarray(observations[key])
            if kind == "features":
                value = value.astype(np.float32).reshape(1, *FEATURE_SHAPE)
            else:
                value = value.astype(np.uint8)
            file.create_dataset(key, data=value)
    return folder


def write_glove(path: str | os.PathLike, vectors: Mapping[str, Iterable[float]]) -> Path:
    """Write GloVe vectors as SAVN's HDF5 file (one dataset per type) or, for .json, as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".json":
        with open(path, "w", encoding="utf-8") as f:
            json.dump({k: [float(v) for v in vec] for k, vec in vectors.items()}, f)
        return path
    import h5py

    with h5py.File(path, "w") as file:
        for name, vector in vectors.items():
            file.create_dataset(name, data=np.asarray(vector, dtype=np.float32))
    return path
