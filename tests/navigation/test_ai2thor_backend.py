"""The live AI2-THOR backend against a fake Controller that replays a recorded scene.

No Unity build and no ai2thor package are needed: ``controller_factory``
injects ``fake_ai2thor.FakeFactory``. The scene (see fake_ai2thor.py) is a
10-point grid with two blocked cells, so its lattice can be checked by hand.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dve_rllib.navigation.backends.ai2thor import backend as ab
from dve_rllib.navigation.env import NavigationEnv
from dve_rllib.navigation.lattice import (
    ACTIONS,
    HORIZONS,
    MOVEMENTS,
    ROTATIONS,
    next_state,
    parse_key,
    shortest_path_length,
    state_key,
)
from tests.navigation.fake_ai2thor import (
    BLOCKED,
    FIXTURE,
    POINTS,
    SCENE,
    FakeFactory,
    frame_of,
    load_recording,
    synthetic_recording,
)

A = {name: i for i, name in enumerate(ACTIONS)}
FRAME = {"frame_width": 32, "frame_height": 24}
REPO = Path(__file__).resolve().parents[2]


def key(point: str, rotation: int, horizon: int = 0) -> str:
    return state_key(*POINTS[point], rotation, horizon)


def fake_backend(factory=None, **config):
    factory = factory or FakeFactory()
    return ab.make_backend({"controller_factory": factory, **FRAME, **config}), factory


@pytest.fixture
def home(tmp_path, monkeypatch):
    """An empty HOME, so ~/.ai2thor/releases is under tmp_path."""
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("DISPLAY", raising=False)
    return tmp_path


def make_release(home: Path, platform: str, commit: str, metadata: bool = True) -> Path:
    folder = home / ".ai2thor" / "releases" / f"thor-{platform}-{commit}"
    folder.mkdir(parents=True)
    if metadata:
        (folder / "metadata.json").write_text(json.dumps({"server_types": ["FIFO"]}))
    return folder


# ------------------------------------------------------------------ the build check


def test_missing_build_error_says_what_is_missing_and_how_to_provide_it(home):
    with pytest.raises(ab.MissingBuildError) as caught:
        ab.make_backend({})
    message = str(caught.value)
    releases = str(home / ".ai2thor" / "releases")
    assert releases in message and "~/.ai2thor/releases" in message
    assert "thor-CloudRendering-" in message and "metadata.json" in message
    assert "local_executable_path" in message and "'CloudRendering'" in message
    assert "download_only=True" in message
    if not ab.ai2thor_installed():
        assert 'pip install -e ".[thor]"' in message


def test_release_without_metadata_or_of_another_platform_does_not_count(home):
    make_release(home, "CloudRendering", "abc123", metadata=False)
    make_release(home, "Linux64", "def456")
    with pytest.raises(ab.MissingBuildError, match="thor-CloudRendering-<commit>"):
        ab.check_build({})


def test_present_release_passes_the_check_and_its_commit_is_passed_on(home):
    make_release(home, "CloudRendering", "abc123")
    assert ab.check_build({}) == {"platform": "CloudRendering", "commit_id": "abc123"}
    assert ab.check_build({"commit_id": "abc123"})["commit_id"] == "abc123"
    # A pinned commit must be that exact release.
    with pytest.raises(ab.MissingBuildError, match="commit_id 'fff000' is pinned"):
        ab.check_build({"commit_id": "fff000"})
    # Linux64 needs its own release and an X display.
    with pytest.raises(ValueError, match="x_display"):
        ab.check_build({"platform": "Linux64"})
    with pytest.raises(ab.MissingBuildError, match="'Linux64'"):
        ab.check_build({"platform": "Linux64", "x_display": ":0"})
    make_release(home, "Linux64", "abc123")
    assert ab.check_build({"platform": "Linux64", "x_display": ":0"})["platform"] == "Linux64"


def test_local_executable_path_must_be_an_executable_file(home):
    path = home / "thor-build"
    with pytest.raises(ab.MissingBuildError, match="does not exist"):
        ab.check_build({"local_executable_path": str(path)})
    path.write_text("#!/bin/sh\n")
    path.chmod(0o644)
    with pytest.raises(ab.MissingBuildError, match="is not executable"):
        ab.check_build({"local_executable_path": str(path)})
    path.chmod(0o755)
    assert ab.check_build({"local_executable_path": str(path)}) == {
        "local_executable_path": str(path)
    }


def test_without_the_ai2thor_package_the_error_says_how_to_install_it(home, monkeypatch):
    make_release(home, "CloudRendering", "abc123")
    monkeypatch.setitem(sys.modules, "ai2thor", None)  # makes `import ai2thor` fail
    with pytest.raises(ImportError, match=r'pip install -e "\.\[thor\]"'):
        ab.make_backend({})


def test_controller_factory_skips_the_build_check_and_never_imports_ai2thor(home, monkeypatch):
    monkeypatch.setitem(sys.modules, "ai2thor", None)
    backend, factory = fake_backend()
    scene = backend.load_scene(SCENE)
    assert len(scene.successors) == 160 and len(factory.instances) == 1
    kwargs = factory.instances[0].init_kwargs
    assert kwargs["scene"] == SCENE and kwargs["platform"] == "CloudRendering"
    assert kwargs["gridSize"] == 0.25 and kwargs["rotateStepDegrees"] == 45
    assert kwargs["visibilityDistance"] == 1.5 and kwargs["snapToGrid"] is True
    assert (kwargs["width"], kwargs["height"]) == (32, 24)


def test_controller_kwargs_pass_the_build_through():
    backend, _ = fake_backend(x_display=":1", commit_id="abc")
    kwargs = backend.controller_kwargs("FloorPlan2_physics")
    assert kwargs["x_display"] == ":1" and kwargs["commit_id"] == "abc"
    backend, _ = fake_backend(local_executable_path="/opt/thor/thor")
    kwargs = backend.controller_kwargs("FloorPlan2_physics")
    assert kwargs["local_executable_path"] == "/opt/thor/thor" and "platform" not in kwargs


def test_config_errors_name_the_value():
    with pytest.raises(ValueError, match="platform 'Windows'.*CloudRendering, Linux64"):
        ab.make_backend({"platform": "Windows", "controller_factory": FakeFactory()})
    with pytest.raises(ValueError, match="frame_width 4"):
        ab.make_backend({"frame_width": 4, "controller_factory": FakeFactory()})
    with pytest.raises(ValueError, match="controller_factory 42"):
        ab.make_backend({"controller_factory": 42})
    with pytest.raises(ValueError, match=r"config keys \['data_dir'\]"):
        ab.AI2ThorBackend({"data_dir": "x", "controller_factory": FakeFactory()})


# ------------------------------------------------------------------ scenes


def test_scene_names_are_savns_and_map_to_ai2thor_5():
    assert ab.AI2ThorBackend.scene_names("train", "kitchen")[0] == "FloorPlan1_physics"
    assert ab.AI2ThorBackend.scene_names("val", "bedroom")[0] == "FloorPlan321"
    assert ab.thor_scene_name("FloorPlan1_physics") == "FloorPlan1_physics"
    assert ab.thor_scene_name("FloorPlan301") == "FloorPlan301_physics"
    assert ab.savn_scene_name("FloorPlan1") == "FloorPlan1_physics"
    assert ab.savn_scene_name("FloorPlan301_physics") == "FloorPlan301"


def test_unknown_scene_names_fail_naming_the_value():
    backend, factory = fake_backend()
    for name in ("FloorPlan999", "Kitchen1", "FloorPlan31_physics"):
        with pytest.raises(ValueError, match=f"scene '{name}'.*FloorPlan1_physics"):
            backend.load_scene(name)
    assert not factory.instances  # rejected before the simulator starts
    config = {"backend": "ai2thor", "controller_factory": factory, **FRAME}
    with pytest.raises(ValueError, match="scene 'FloorPlan999'"):
        NavigationEnv({**config, "scenes": ["FloorPlan999"]})


def test_load_scene_accepts_ai2thors_spelling_and_caches():
    backend, factory = fake_backend()
    scene = backend.load_scene("FloorPlan1")
    assert scene.name == "FloorPlan1_physics" and scene.room_type == "kitchen"
    assert backend.load_scene("FloorPlan1_physics") is scene
    assert sum(a["action"] == "GetReachablePositions" for a in factory.instances[0].actions) == 1


# ------------------------------------------------------------------ the lattice


@pytest.fixture
def scene():
    backend, _ = fake_backend()
    return backend.load_scene(SCENE)


def test_lattice_states_are_the_reachable_points_times_rotations_and_horizons(scene):
    points = {(parse_key(k).x, parse_key(k).z) for k in scene.successors}
    assert points == set(POINTS.values())  # float noise rounded away, blocked cells absent
    assert not points & set(BLOCKED.values())
    assert len(scene.successors) == len(POINTS) * len(ROTATIONS) * len(HORIZONS)


def test_moves_follow_savns_rule(scene):
    step = scene.step
    assert step(key("E", 90), "MoveAhead") == (key("E", 90), False)  # into the table
    # SAVN's diagonal: only the target is checked, so E -> B passes the table's corner.
    assert step(key("E", 45), "MoveAhead") == (key("B", 45), True)
    assert step(key("K", 90), "MoveAhead") == (key("K", 90), False)  # into the counter
    assert step(key("K", 45), "MoveAhead") == (key("H", 45), True)
    assert step(key("I", 180), "MoveAhead") == (key("I", 180), False)  # off the grid
    assert step(key("I", 0), "MoveAhead") == (key("E", 0), True)
    assert step(key("I", 0), "RotateLeft") == (key("I", 315), True)
    assert step(key("I", 0), "LookDown") == (key("I", 0, 30), True)
    assert step(key("I", 0), "LookUp") == (key("I", 0), False)
    # Every edge is exactly next_state onto a reachable point.
    reachable = set(POINTS.values())
    for state, following in scene.successors.items():
        expected = set()
        for action in MOVEMENTS:
            after = next_state(parse_key(state), action)
            if after is not None and (after.x, after.z) in reachable:
                expected.add(after.key())
        assert following == expected, state


def test_a_failed_teleport_drops_the_point_and_keeps_the_largest_component():
    # Without J and K the other 8 points stay connected (I -> E, D -> C, G, H).
    backend, factory = fake_backend(FakeFactory(failing_positions=[POINTS["J"], POINTS["K"]]))
    with pytest.warns(UserWarning, match="dropped 2 reachable positions"):
        scene = backend.load_scene(SCENE)
    points = {(parse_key(k).x, parse_key(k).z) for k in scene.successors}
    assert points == set(POINTS.values()) - {POINTS["J"], POINTS["K"]}
    # A point joined to no other (an island) is cut off with its component.
    recording = load_recording()
    recording["reachablePositions"].append({"x": 2.0, "y": 0.9, "z": 2.0})
    backend, _ = fake_backend(FakeFactory(recording))
    points = {(parse_key(k).x, parse_key(k).z) for k in backend.load_scene(SCENE).successors}
    assert (2.0, 2.0) not in points and len(points) == len(POINTS)


# ------------------------------------------------------------------ visibility and success


def test_visible_objects_replay_the_recording(scene):
    recording = load_recording()
    expected: dict[str, set[str]] = {}
    for state, ids in recording["visibility"].items():
        for object_id in ids:
            renamed = object_id.replace("CoffeeMachine|", "CoffeeMaker|")
            expected.setdefault(renamed, set()).add(state)
    assert {k: set(v) for k, v in scene.visible_objects.items()} == expected
    # The Microwave is never visible and so absent, as in SAVN; CoffeeMachine is SAVN's CoffeeMaker.
    assert scene.object_types() == {"Toaster", "Bowl", "CoffeeMaker", "Fridge"}


def test_visibility_by_hand(scene):
    toaster, fridge, bowl = (
        scene.states_seeing("Toaster"),
        scene.states_seeing("Fridge"),
        scene.states_seeing("Bowl"),
    )
    # Toaster at (0.50, 0.90, 1.75): from K it is 0.90 m away at bearing 34 degrees.
    assert key("K", 45) in toaster and key("K", 0) in toaster and key("K", 270) not in toaster
    # Fridge at floor level, 0.59 m from K at bearing 110: only when looking down.
    assert key("K", 90, 30) in fridge and key("K", 90, 0) not in fridge
    # Bowl on the table 0.25 m east of E: only when looking down.
    assert key("E", 90, 30) in bowl and key("E", 90, 0) not in bowl


def test_the_sweep_reads_metadata_without_rendering():
    backend, factory = fake_backend()
    backend.load_scene(SCENE)
    teleports = [a for a in factory.instances[0].actions if a["action"] == "TeleportFull"]
    assert len(teleports) == 160
    assert all(a["renderImage"] is False and a["standing"] is True for a in teleports)
    assert teleports[0]["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    assert teleports[0]["position"]["y"] == pytest.approx(0.9009992)


def test_object_type_map_can_be_turned_off():
    backend, _ = fake_backend(object_type_map={})
    assert "CoffeeMachine" in backend.load_scene(SCENE).object_types()


# ------------------------------------------------------------------ frames


def test_frames_are_the_controllers_at_the_state(scene):
    frame = scene.observe(key("G", 135, 30))
    assert frame.shape == (24, 32, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, frame_of(SCENE, key("G", 135, 30), 32, 24))
    assert not np.array_equal(frame, scene.observe(key("G", 180, 30)))
    with pytest.raises(ValueError, match="state key '9.00"):
        scene.observe("9.00|9.00|0|0")


def test_frames_of_another_size_are_resized():
    backend, factory = fake_backend(FakeFactory(frame_size=(64, 48)))
    frame = backend.load_scene(SCENE).observe(key("A", 90))
    assert frame.shape == (24, 32, 3) and frame.dtype == np.uint8
    assert backend.observation_space().contains(frame)


def test_cache_dir_skips_the_sweep(tmp_path):
    first, _ = fake_backend(cache_dir=str(tmp_path))
    scene = first.load_scene(SCENE)
    second, factory = fake_backend(cache_dir=str(tmp_path))
    again = second.load_scene(SCENE)
    assert dict(again.successors) == dict(scene.successors)
    assert dict(again.visible_objects) == dict(scene.visible_objects)
    assert not factory.instances  # nothing asked of the simulator yet
    np.testing.assert_array_equal(again.observe(key("C", 0)), frame_of(SCENE, key("C", 0), 32, 24))


def test_close_stops_the_controller():
    backend, factory = fake_backend()
    backend.load_scene(SCENE)
    backend.close()
    assert factory.instances[0].stopped


# ------------------------------------------------------------------ the env


def nav_config(**overrides):
    return {
        "backend": "ai2thor",
        "controller_factory": FakeFactory(),
        **FRAME,
        "scenes": [SCENE],
        "room_types": ["kitchen"],
        "targets": ["Toaster", "Bowl", "Fridge"],
        **overrides,
    }


def test_navigation_env_runs_an_episode_to_success():
    env = NavigationEnv(nav_config())
    obs, info = env.reset(options={"scene": SCENE, "target": "Toaster", "start": key("K", 270)})
    assert obs["visual"].shape == (24, 32, 3) and env.observation_space.contains(obs)
    assert info["shortest_path_length"] == 3  # RotateRight twice, then Done
    np.testing.assert_array_equal(obs["visual"], frame_of(SCENE, key("K", 270), 32, 24))
    env.step(A["RotateRight"])
    obs, reward, terminated, _, info = env.step(A["RotateRight"])
    assert info["state"] == key("K", 0) and not terminated and reward == pytest.approx(-0.01)
    obs, reward, terminated, truncated, info = env.step(A["Done"])
    assert terminated and info["success"] and reward == 5.0 and info["spl"] == 1.0
    # A blocked move leaves the state unchanged.
    env.reset(options={"scene": SCENE, "target": "Bowl", "start": key("E", 90)})
    _, _, _, _, info = env.step(A["MoveAhead"])
    assert info["state"] == key("E", 90) and not info["last_action_success"]
    assert info["shortest_path_length"] == shortest_path_length(
        env.backend.load_scene(SCENE).successors,
        key("E", 90),
        env.backend.load_scene(SCENE).states_seeing("Bowl"),
    )


def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(NavigationEnv(nav_config()), skip_render_check=True)


def test_random_episodes_in_training():
    with pytest.warns(UserWarning, match="CoffeeMaker"):
        env = NavigationEnv(nav_config(targets=None))
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=3)
    for _ in range(100):
        obs, _, terminated, truncated, info = env.step(int(rng.integers(6)))
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            obs, info = env.reset()
    assert info["target"] in {"Toaster", "Bowl", "Fridge"}  # CoffeeMaker has no GloVe vector


# ------------------------------------------------------------------ fixture and script


def test_fixture_is_the_synthetic_recording():
    assert json.loads(FIXTURE.read_text()) == json.loads(json.dumps(synthetic_recording()))


def test_live_check_script_exits_2_with_the_missing_build_message(tmp_path):
    env = {**os.environ, "HOME": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "ai2thor_live_check.py"), "--steps", "5"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert "~/.ai2thor/releases" in result.stderr and "local_executable_path" in result.stderr
