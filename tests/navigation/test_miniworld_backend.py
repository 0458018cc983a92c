"""The MiniWorld backend: seeded scenes, SAVN's lattice on them, success geometry, the exporter.

Rendering runs headless through EGL (Mesa's llvmpipe on a CPU-only machine).
One process holds one MiniWorld world, so the tests share it; scenes are
kept small (bathroom and bedroom scenes load the cheapest meshes).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from dve_rllib.navigation.backends.miniworld import backend as mb
from dve_rllib.navigation.backends.miniworld import export as mx
from dve_rllib.navigation.backends.miniworld.scenes import (
    OBJECT_KINDS,
    ROOM_TYPES,
    ObjectSpec,
    RoomSpec,
    SceneSpec,
    classes_of_room_type,
    generate_scene_spec,
    parse_scene_name,
)
from dve_rllib.navigation.lattice import (
    MOVEMENTS,
    ROTATIONS,
    next_state,
    object_type,
    parse_key,
    shortest_path_length,
)

FRAME = {"frame_width": 48, "frame_height": 40}
SCENE = "miniworld_bathroom_21"
OTHER = "miniworld_bedroom_21"

# A corridor 1.5 m x 4 m with one Bowl (MiniWorld's ball, 0.3 m high) at its
# far end: with the 0.4 m agent the free points are x in {0.5, 0.75, 1.0},
# z in 0.5..2.75 (nearer to the bowl the agent's circle touches it).
CORRIDOR = SceneSpec(
    "corridor",
    "kitchen",
    (RoomSpec(0.0, 1.5, 0.0, 4.0),),
    objects=(ObjectSpec("Bowl", 0.75, 3.5, dir=0.0, color="red"),),
)
BOWL = "Bowl|+00.75|+00.00|+03.50"


@pytest.fixture(scope="module")
def backend():
    return mb.make_backend(FRAME)


@pytest.fixture(scope="module")
def scene(backend):
    return backend.load_scene(SCENE)


@pytest.fixture(scope="module")
def corridor():
    return mb.build_scene(CORRIDOR, FRAME)


def test_import_is_lazy():
    code = (
        "import sys, dve_rllib.navigation.env, dve_rllib.navigation.backends.miniworld.backend\n"
        "import dve_rllib.navigation.backends.miniworld.export\n"
        "assert 'miniworld' not in sys.modules and 'pyglet' not in sys.modules, "
        "sorted(m for m in sys.modules if m.startswith(('miniworld', 'pyglet')))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_egl_is_found_and_a_missing_library_names_the_packages():
    mb.check_egl()
    with pytest.raises(RuntimeError, match="libegl1, libegl-mesa0, libgl1-mesa-dri"):
        mb.check_egl("libEGL-not-installed.so.9")


def test_scene_names_follow_savn_split():
    for room_type in ROOM_TYPES:
        train = mb.MiniWorldBackend.scene_names("train", room_type)
        val = mb.MiniWorldBackend.scene_names("val", room_type)
        test = mb.MiniWorldBackend.scene_names("test", room_type)
        assert [parse_scene_name(n)[1] for n in train] == list(range(1, 21))
        assert [parse_scene_name(n)[1] for n in val] == [21, 23, 25, 27, 29]
        assert [parse_scene_name(n)[1] for n in test] == [22, 24, 26, 28, 30]
        assert {parse_scene_name(n)[0] for n in train + val + test} == {room_type}
    assert len(mb.MiniWorldBackend.scene_names("train")) == 80


@pytest.mark.parametrize(
    "name", ["miniworld_kitchen_31", "miniworld_kitchen_0", "kitchen_1", "FloorPlan1", 7]
)
def test_bad_scene_names_raise(backend, name):
    with pytest.raises(ValueError, match="expected 'miniworld_<room_type>_<id>'"):
        backend.load_scene(name)


def test_bad_split_room_type_and_config_raise():
    with pytest.raises(ValueError, match="split 'dev': allowed are train, val, test"):
        mb.MiniWorldBackend.scene_names("dev")
    with pytest.raises(ValueError, match="room type 'garage'"):
        mb.MiniWorldBackend.scene_names("train", "garage")
    with pytest.raises(ValueError, match="frame_width 0"):
        mb.make_backend({"frame_width": 0})
    with pytest.raises(ValueError, match="config keys \\['width'\\]"):
        mb.MiniWorldBackend({"width": 64})
    # The NavigationEnv passes its whole config: make_backend keeps only its own keys.
    backend = mb.make_backend({"backend": "miniworld", "split": "train", "frame_width": 32})
    assert backend.observation_space().shape == (64, 32, 3)


def test_every_class_has_a_savn_glove_vector():
    path = resources.files("dve_rllib.navigation") / "data" / "savn_glove300.json"
    vectors = json.loads(path.read_text())
    assert set(OBJECT_KINDS) == set(vectors)
    assert all(len(vectors[c]) == 300 for c in OBJECT_KINDS)
    assert json.loads(mb.MiniWorldBackend.glove_path().read_text()) == vectors
    for room_type in ROOM_TYPES:
        assert len(classes_of_room_type(room_type)) >= 3


def test_classes_are_savn_targets_of_their_room_type():
    task = pytest.importorskip("dve_rllib.navigation.task")
    for room_type in ROOM_TYPES:
        assert set(classes_of_room_type(room_type)) <= set(task.TARGETS[room_type])


def test_observation_space_default_and_configured():
    assert mb.make_backend().observation_space().shape == (64, 64, 3)
    space = mb.make_backend(FRAME).observation_space()
    assert space.shape == (40, 48, 3) and space.dtype == np.uint8


def test_frames_are_uint8_of_the_configured_shape(backend, scene):
    space = backend.observation_space()
    for key in sorted(scene.successors)[:5]:
        frame = scene.observe(key)
        assert frame.dtype == np.uint8 and frame.shape == (40, 48, 3)
        assert space.contains(frame)
        assert frame.std() > 0  # a rendered room, not a cleared buffer
    with pytest.raises(ValueError, match="not a state of scene"):
        scene.observe("99.00|99.00|0|0")


def test_looking_and_turning_change_the_frame(scene):
    key = sorted(scene.successors)[0]
    state = parse_key(key)
    down = next_state(state, "LookDown" if state.horizon == 0 else "LookUp").key()
    right = next_state(state, "RotateRight").key()
    assert not np.array_equal(scene.observe(key), scene.observe(down))
    assert not np.array_equal(scene.observe(key), scene.observe(right))


def test_same_id_same_layout_and_frames(backend, scene):
    again = mb.make_backend(FRAME).load_scene(SCENE)  # its own frame cache: renders anew
    assert generate_scene_spec(SCENE) == generate_scene_spec(SCENE)
    assert dict(again.successors) == dict(scene.successors)
    assert dict(again.visible_objects) == dict(scene.visible_objects)
    for key in sorted(scene.successors)[::97]:
        assert np.array_equal(again.observe(key), scene.observe(key))


def test_different_ids_differ(backend, scene):
    other = backend.load_scene(OTHER)
    assert backend.spec(SCENE) != backend.spec(OTHER)
    assert set(other.successors) != set(scene.successors)
    assert other.object_types() != scene.object_types()
    common = sorted(set(other.successors) & set(scene.successors))
    if common:
        assert not np.array_equal(other.observe(common[0]), scene.observe(common[0]))
    # Same id in another room type is another layout too.
    assert generate_scene_spec("miniworld_kitchen_21") != generate_scene_spec(SCENE)


def test_seeded_scene_lattice_follows_savn_rule(scene):
    rotations_per_cell = len(ROTATIONS) * 2
    assert len(scene.successors) % rotations_per_cell == 0
    assert 12 * rotations_per_cell <= len(scene.successors) <= 120 * rotations_per_cell
    for key, following in scene.successors.items():
        state = parse_key(key)
        assert round(state.x / 0.25, 6).is_integer() and round(state.z / 0.25, 6).is_integer()
        guesses = {next_state(state, a).key() for a in MOVEMENTS if next_state(state, a)}
        assert following <= guesses
        assert following <= set(scene.successors)
        # Rotations and looks always work; MoveAhead where the next point is free.
        assert len(following) >= 3
    # One connected piece: every start reaches every visible object.
    start = scene.start_states()[0]
    for target in scene.object_types():
        assert scene.shortest_path_length(start, target) is not None
    assert scene.object_types() <= set(classes_of_room_type(scene.room_type))


def test_seeded_visible_objects_are_within_the_distance(backend, scene):
    spec = backend.spec(SCENE)
    positions = {(o.savn_class, round(o.x, 2), round(o.z, 2)) for o in spec.objects}
    for object_key, keys in scene.visible_objects.items():
        kind, x, _, z = object_key.split("|")
        assert (kind, round(float(x), 2), round(float(z), 2)) in positions
        assert keys and set(keys) <= set(scene.successors)
        for key in keys:
            state = parse_key(key)
            assert math.hypot(state.x - float(x), state.z - float(z)) <= 1.5 + 1e-9


def test_corridor_lattice_is_hand_checkable(corridor):
    cells = {(parse_key(k).x, parse_key(k).z) for k in corridor.successors}
    expected = {(x, 0.5 + 0.25 * j) for x in (0.5, 0.75, 1.0) for j in range(10)}
    assert cells == expected
    # Diagonal moves exist where both points are free, and not into the wall.
    assert "0.75|0.75|45|0" in corridor.successors["0.50|0.50|45|0"]
    assert not any(parse_key(k).x > 1.0 for k in corridor.successors["1.00|0.50|45|0"])
    assert corridor.step("0.75|2.75|0|0", "MoveAhead") == ("0.75|2.75|0|0", False)  # bowl ahead


def test_corridor_shortest_paths(corridor):
    assert list(corridor.visible_objects) == [BOWL]
    # The bowl is 1.5 m ahead from z = 2.0 (nearer from x = 0.75 only): six
    # MoveAheads from z = 0.5, seven nodes with the start, as SAVN counts.
    assert corridor.shortest_path_length("0.75|0.50|0|0", "Bowl") == 7
    assert corridor.shortest_path_length("0.75|1.75|0|0", "Bowl") == 2
    assert corridor.shortest_path_length("0.75|2.00|0|0", "Bowl") == 1
    assert shortest_path_length(corridor.successors, "0.75|0.50|0|0", frozenset()) is None
    assert corridor.shortest_path_length("0.75|0.50|0|0", "Toaster") is None


def test_corridor_success_geometry(corridor):
    seeing = corridor.states_seeing("Bowl")
    assert "0.75|2.00|0|0" in seeing  # in view, exactly 1.5 m away
    assert "0.75|1.75|0|0" not in seeing  # in view, 1.75 m away
    assert "0.50|2.00|0|0" not in seeing  # 1.52 m away
    assert "0.75|2.50|180|0" not in seeing  # 1 m away, behind the agent
    assert "0.75|2.50|90|0" not in seeing  # beside the agent
    # 0.75 m away the 0.3 m bowl is below the view at horizon 0 and in it
    # after LookDown (camera 1.2 m up, vertical field of view 75 degrees).
    assert "0.75|2.75|0|0" not in seeing
    assert "0.75|2.75|0|30" in seeing
    assert {object_type(o) for o in corridor.visible_objects} == {"Bowl"}


def test_exporter_writes_savn_offline_format(tmp_path, backend, scene):
    h5py = pytest.importorskip("h5py")
    nx = pytest.importorskip("networkx")
    (folder,) = mx.export_savn_offline(backend, [SCENE], tmp_path, savn_names=False)
    assert folder == tmp_path / SCENE
    graph = nx.node_link_graph(json.loads((folder / "graph.json").read_text()), edges="links")
    assert graph.is_directed()
    assert set(graph.nodes) == set(scene.successors)
    for key in graph.nodes:
        parse_key(key)
        assert set(graph.successors(key)) == set(scene.successors[key])
    grid = json.loads((folder / "grid.json").read_text())
    assert {(p["x"], p["z"]) for p in grid} == {
        (parse_key(k).x, parse_key(k).z) for k in scene.successors
    }
    visible = json.loads((folder / "visible_object_map.json").read_text())
    assert {k: tuple(v) for k, v in visible.items()} == dict(scene.visible_objects)
    with h5py.File(folder / "images.hdf5", "r") as images:
        assert set(images) == set(scene.successors)
        for key in sorted(scene.successors)[::61]:
            assert np.array_equal(images[key][()], scene.observe(key))
    with h5py.File(folder / "resnet18_featuremap.hdf5", "r") as features:
        assert set(features) == set(scene.successors)
        key = sorted(scene.successors)[0]
        value = features[key][()]
        assert value.shape == (1, 512, 7, 7) and value.dtype == np.float32
        assert np.array_equal(value, mx.random_projection_features(scene.observe(key)))


def test_exported_scene_loads_with_savn_format_reader(tmp_path, backend, scene):
    savn_format = pytest.importorskip("dve_rllib.navigation.backends.offline.savn_format")
    mx.export_savn_offline(backend, [SCENE], tmp_path, features=None, savn_names=False)
    assert not (tmp_path / SCENE / "resnet18_featuremap.hdf5").exists()
    loaded = savn_format.load_scene(
        tmp_path, SCENE, room_type=scene.room_type, images_file_name="images.hdf5"
    )
    assert dict(loaded.successors) == dict(scene.successors)
    assert dict(loaded.visible_objects) == dict(scene.visible_objects)
    key = scene.start_states()[0]
    assert np.array_equal(loaded.observe(key), scene.observe(key))


def test_random_projection_features_are_deterministic():
    frame = np.random.default_rng(0).integers(0, 256, (40, 48, 3), dtype=np.uint8)
    a, b = mx.random_projection_features(frame), mx.random_projection_features(frame)
    assert a.shape == (1, 512, 7, 7) and a.dtype == np.float32 and (a >= 0).all()
    assert np.array_equal(a, b)
    assert not np.array_equal(a, mx.random_projection_features(frame[::-1].copy()))
    with pytest.raises(ValueError, match="expected \\(H, W, 3\\) uint8"):
        mx.random_projection_features(frame.astype(np.float32))


def test_disk_cache_reuses_built_scenes(tmp_path, scene):
    config = {**FRAME, "cache_dir": str(tmp_path)}
    first = mb.make_backend(config).load_scene(SCENE)
    assert len(list(tmp_path.glob(f"{SCENE}-*.json"))) == 1
    again = mb.make_backend(config)
    # Reading the cache builds nothing: no world work is needed.
    again._build = None
    cached = again.load_scene(SCENE)
    assert dict(cached.successors) == dict(first.successors) == dict(scene.successors)
    assert dict(cached.visible_objects) == dict(scene.visible_objects)
    key = scene.start_states()[0]
    assert np.array_equal(cached.observe(key), scene.observe(key))


@pytest.mark.slow
def test_same_id_same_frames_across_processes(scene):
    code = (
        "import hashlib, numpy as np\n"
        "from dve_rllib.navigation.backends.miniworld import backend as mb\n"
        f"s = mb.make_backend({FRAME!r}).load_scene({SCENE!r})\n"
        "keys = sorted(s.successors)[::50]\n"
        "h = hashlib.sha1()\n"
        "[h.update(k.encode() + s.observe(k).tobytes()) for k in keys]\n"
        "print(h.hexdigest(), len(s.successors), sorted(s.visible_objects))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    import hashlib

    keys = sorted(scene.successors)[::50]
    digest = hashlib.sha1()
    for key in keys:
        digest.update(key.encode() + scene.observe(key).tobytes())
    expected = f"{digest.hexdigest()} {len(scene.successors)} {sorted(scene.visible_objects)}"
    assert out.stdout.strip().splitlines()[-1] == expected


def test_the_offline_backend_on_the_export_steps_as_miniworld_does(tmp_path, backend, scene):
    """End to end: MiniWorld -> SAVN's files -> the savn_offline backend, same episode."""
    from dve_rllib.navigation.env import NavigationEnv, clear_backend_cache
    from dve_rllib.navigation.lattice import ACTIONS

    (folder,) = mx.export_savn_offline(backend, [SCENE], tmp_path)
    assert folder.name == "FloorPlan421"  # SAVN's name: bathroom 21, a val scene
    target = sorted(scene.object_types())[0]
    start = scene.start_states()[0]
    common = {"split": "val", "room_types": ["bathroom"], "max_episode_steps": 40}
    live = NavigationEnv({"backend": "miniworld", **FRAME, **common, "scenes": [SCENE]})
    offline = NavigationEnv(
        {
            "backend": "savn_offline",
            "data_dir": str(tmp_path),
            "images_file_name": "images.hdf5",
            **common,
            "scenes": [folder.name],
        }
    )
    try:
        obs_live, _ = live.reset(options={"scene": SCENE, "target": target, "start": start})
        obs_off, _ = offline.reset(options={"scene": folder.name, "target": target, "start": start})
        assert np.array_equal(obs_live["visual"], obs_off["visual"])
        assert np.array_equal(obs_live["target"], obs_off["target"])
        rng = np.random.default_rng(0)
        actions = [a for a in rng.integers(0, len(ACTIONS) - 1, 30)] + [ACTIONS.index("Done")]
        for action in actions:
            a = live.step(int(action))
            b = offline.step(int(action))
            assert np.array_equal(a[0]["visual"], b[0]["visual"])
            assert a[1:4] == b[1:4]  # reward, terminated, truncated
            for key in ("last_action_success", "success", "shortest_path_length"):
                assert a[4][key] == b[4][key], key
            if a[2] or a[3]:
                assert a[4]["spl"] == b[4]["spl"]
                break
    finally:
        live.close()
        offline.close()
        clear_backend_cache()


def test_gymnasiums_env_checker_passes_on_the_miniworld_backend():
    import warnings

    from gymnasium.utils.env_checker import check_env

    from dve_rllib.navigation.env import NavigationEnv, clear_backend_cache

    env = NavigationEnv({"backend": "miniworld", **FRAME, "split": "val", "scenes": [SCENE]})
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the GloVe notice; the unbounded target Box
            check_env(env, skip_render_check=True)
    finally:
        env.close()
        clear_backend_cache()
