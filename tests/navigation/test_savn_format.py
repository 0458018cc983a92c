"""SAVN's offline format: the files as written, read back; stepping; the safe unpickler."""

from __future__ import annotations

import json
import os
import pickle
import pickletools

import h5py
import networkx as nx
import numpy as np
import pytest
from networkx.readwrite import json_graph

from dve_rllib.navigation.backends.offline import savn_format
from dve_rllib.navigation.lattice import state_key
from tests.navigation.savn_tiny_data import FRAME_SHAPE, FREE_CELLS, C, D


def test_files_are_in_savn_format(tiny):
    folder = tiny.data_dir / "FloorPlan1_physics"
    graph_data = json.loads((folder / "graph.json").read_text())
    assert graph_data["directed"] is True and "links" in graph_data
    graph = json_graph.node_link_graph(graph_data, edges="links")
    assert isinstance(graph, nx.DiGraph) and graph.number_of_nodes() == 80
    grid = json.loads((folder / "grid.json").read_text())
    assert {(p["x"], p["z"]) for p in grid} == set(FREE_CELLS) and all("y" in p for p in grid)
    visible = json.loads((folder / "visible_object_map.json").read_text())
    assert visible["Toaster|+00.50|+00.90|+01.25"] == ["0.50|0.25|0|0", "0.50|0.25|0|30"]
    with h5py.File(folder / "resnet18_featuremap.hdf5", "r") as f:
        assert len(f) == 80 and f["0.00|0.00|0|0"].shape == (1, 512, 7, 7)
    with h5py.File(folder / "images.hdf5", "r") as f:
        assert f["0.00|0.00|0|0"].shape == FRAME_SHAPE and f["0.00|0.00|0|0"].dtype == np.uint8
    with h5py.File(tiny.glove_path, "r") as f:
        assert f["Toaster"].shape == (300,)


def test_scene_loads_lazily_with_cache(tiny):
    scene = savn_format.load_scene(tiny.data_dir, "FloorPlan1_physics", cache_size=2)
    assert scene.room_type == "kitchen" and len(scene.successors) == 80
    assert scene.object_types() == {"Toaster", "Microwave", "Chair"}
    assert scene.observe._file is None  # nothing read before the first observation
    a = scene.observe("0.00|0.00|0|0")
    assert a.shape == (512, 7, 7) and a.dtype == np.float32
    with h5py.File(tiny.data_dir / "FloorPlan1_physics" / "resnet18_featuremap.hdf5", "r") as f:
        np.testing.assert_array_equal(a, f["0.00|0.00|0|0"][0])
    assert scene.observe("0.00|0.00|0|0") is a
    scene.observe("0.00|0.00|45|0")
    scene.observe("0.00|0.00|90|0")
    assert len(scene.observe._cache) == 2
    with pytest.raises(KeyError, match="9.00"):
        scene.observe("9.00|9.00|0|0")
    images = savn_format.load_scene(
        tiny.data_dir, "FloorPlan1_physics", images_file_name="images.hdf5"
    )
    assert images.observe("0.00|0.00|0|0").dtype == np.uint8


def test_stepping_follows_savn_rules(tiny):
    scene = savn_format.load_scene(tiny.data_dir, "FloorPlan1_physics")
    e45 = state_key(0.25, 0.0, 45, 0)
    # Diagonal move, rotations by 45 degrees.
    assert scene.step(e45, "MoveAhead") == (state_key(*C, 45, 0), True)
    assert scene.step(e45, "RotateLeft") == (state_key(0.25, 0.0, 0, 0), True)
    assert scene.step(state_key(*D, 0, 0), "RotateLeft") == (state_key(*D, 315, 0), True)
    # Look limits: horizons 0 and 30 only.
    d0 = state_key(*D, 0, 0)
    assert scene.step(d0, "LookUp") == (d0, False)
    assert scene.step(d0, "LookDown") == (state_key(*D, 0, 30), True)
    assert scene.step(state_key(*D, 0, 30), "LookDown") == (state_key(*D, 0, 30), False)
    # Blocked cell (0.25, 0.25) and the edge of the grid: the state stays.
    assert scene.step(state_key(*D, 45, 0), "MoveAhead") == (state_key(*D, 45, 0), False)
    assert scene.step(state_key(*D, 180, 0), "MoveAhead") == (state_key(*D, 180, 0), False)


def test_shortest_path_matches_hand_count_and_networkx(tiny):
    scene = savn_format.load_scene(tiny.data_dir, "FloorPlan1_physics")
    start = state_key(*D, 0, 0)
    # By hand: D0 -RR-> D45 -RR-> D90 -Ahead-> E90 -RL-> E45 -Ahead-> C45 -RL-> C0: 7 nodes.
    assert scene.shortest_path_length(start, "Toaster") == 7
    graph = json_graph.node_link_graph(
        json.loads((tiny.data_dir / "FloorPlan1_physics" / "graph.json").read_text()), edges="links"
    )
    best = min(len(nx.shortest_path(graph, start, goal)) for goal in scene.states_seeing("Toaster"))
    assert best == 7
    assert scene.shortest_path_length(state_key(*C, 0, 30), "Toaster") == 1
    # Microwave: visible only from D facing -z looking down: RR x4 (or RL x4), LookDown.
    assert scene.shortest_path_length(start, "Microwave") == 6


def test_episode_files_round_trip_with_savn_class_path(tiny):
    path = savn_format.episode_file_path(tiny.episodes_dir, "kitchen", "val")
    data = path.read_bytes()
    globals_ = {arg for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}
    assert "datasets.offline_controller_with_small_rotation ThorAgentState" in globals_
    assert "torch._utils _rebuild_tensor_v2" in globals_
    assert "datasets" not in __import__("sys").modules  # the writer's stand-in module is gone
    episodes = savn_format.load_episode_file(path)
    assert [e.scene for e in episodes] == [e["scene"] for e in tiny.val_episodes]
    first = episodes[0]
    assert isinstance(first.state, savn_format.ThorAgentState)
    assert first.start_key == tiny.val_episodes[0]["state"] and first.state.y == 0.9
    assert first.task_data == ("Toaster|+00.50|+00.90|+01.25",)
    np.testing.assert_allclose(
        first.glove_embedding, tiny.val_episodes[0]["glove_embedding"], rtol=1e-6
    )


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_foreign_classes_are_refused(tmp_path):
    path = tmp_path / "kitchen_val.pkl"
    path.write_bytes(pickle.dumps([{"scene": "FloorPlan21_physics", "state": _Evil()}], protocol=3))
    with pytest.raises(pickle.UnpicklingError, match=r"refuses to load (posix|os|nt)\.system"):
        savn_format.load_episode_file(path)
    with pytest.raises(pickle.UnpicklingError, match="kitchen_val.pkl"):
        savn_format.load_episode_file(path)
    path.write_bytes(pickle.dumps({"not": "a list"}, protocol=3))
    with pytest.raises(ValueError, match="expected a list"):
        savn_format.load_episode_file(path)
    with pytest.raises(FileNotFoundError, match="test_val_split"):
        savn_format.load_episode_file(tmp_path / "missing.pkl")


def test_file_errors_name_the_file(tiny, tmp_path):
    with pytest.raises(FileNotFoundError, match="prior-datasets.*miniworld"):
        savn_format.check_data_dir(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="FloorPlan2_physics"):
        savn_format.load_scene(tiny.data_dir, "FloorPlan2_physics")
    bad = tmp_path / "graph.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="graph.json.*not valid JSON"):
        savn_format.load_graph(bad)
    bad.write_text(
        json.dumps(
            {
                "directed": True,
                "multigraph": False,
                "graph": {},
                "nodes": [{"id": "x"}],
                "links": [],
            }
        )
    )
    with pytest.raises(ValueError, match="graph.json.*'x'"):
        savn_format.load_graph(bad)
    glove = tmp_path / "glove.json"
    glove.write_text(json.dumps({"Toaster": [0.0] * 3}))
    with pytest.raises(ValueError, match="glove.json.*'Toaster' has 3 numbers"):
        savn_format.load_glove(glove)
