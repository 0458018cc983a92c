"""NavigationEnv on the tiny SAVN-format dataset: semantics, sampling, streams, config errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dve_rllib.navigation import env as nav_env
from dve_rllib.navigation import task
from dve_rllib.navigation.env import NavigationEnv, make_navigation_env, partition_scenes
from dve_rllib.navigation.lattice import ACTIONS, state_key
from tests.navigation.savn_tiny_data import GOALS, TRAIN_SCENES, D

A = {name: i for i, name in enumerate(ACTIONS)}
START = state_key(*D, 0, 0)
# The hand-counted shortest path of test_savn_format: 6 moves, then Done.
OPTIMAL = [
    "RotateRight",
    "RotateRight",
    "MoveAhead",
    "RotateLeft",
    "MoveAhead",
    "RotateLeft",
    "Done",
]


def kitchen_env(tiny, **overrides):
    env = NavigationEnv(tiny.config(**overrides))
    obs, info = env.reset(
        options={"scene": "FloorPlan1_physics", "target": "Toaster", "start": START}
    )
    return env, obs, info


def test_spaces_and_first_observation(tiny):
    env, obs, info = kitchen_env(tiny)
    assert env.action_space.n == 6
    assert env.observation_space["visual"].shape == (512, 7, 7)
    assert obs["visual"].dtype == np.float32 and obs["target"].shape == (300,)
    np.testing.assert_array_equal(obs["previous_action"], np.eye(7, dtype=np.float32)[6])
    assert env.observation_space.contains(obs)
    assert info["scene"] == "FloorPlan1_physics" and info["room_type"] == "kitchen"
    assert info["target"] == "Toaster" and info["shortest_path_length"] == 7
    # The target embedding is the GloVe file's (SAVN's glove_map300d.hdf5 next to data_dir).
    assert env.glove_path == tiny.glove_path
    np.testing.assert_allclose(obs["target"], env.glove["Toaster"])


def test_optimal_path_succeeds_with_spl_one(tiny):
    env, obs, _ = kitchen_env(tiny)
    total = 0.0
    for name in OPTIMAL:
        obs, reward, terminated, truncated, info = env.step(A[name])
        total += reward
        assert obs["previous_action"][A[name]] == 1.0
    assert terminated and not truncated and info["success"]
    assert reward == 5.0 and total == pytest.approx(5.0 - 6 * 0.01)
    assert info["path_length"] == 7 and info["spl"] == 1.0
    assert info["total_reward"] == pytest.approx(total)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_detour_blocked_move_and_spl(tiny):
    env, obs, _ = kitchen_env(tiny)
    env.step(A["RotateRight"])  # D45, facing the blocked cell
    before = env.state_key
    obs2, reward, terminated, _, info = env.step(A["MoveAhead"])
    assert env.state_key == before and not info["last_action_success"] and not terminated
    assert reward == -0.01
    for name in OPTIMAL[1:]:
        _, reward, terminated, _, info = env.step(A[name])
    assert info["success"] and info["path_length"] == 8
    assert info["spl"] == pytest.approx(7 / 8)


def test_done_without_target_ends_episode_unsuccessfully(tiny):
    env, _, _ = kitchen_env(tiny)
    _, reward, terminated, truncated, info = env.step(A["Done"])
    assert terminated and not truncated
    assert not info["success"] and reward == -0.01 and info["spl"] == 0.0
    assert info["path_length"] == 1


def test_truncation_at_max_episode_steps(tiny):
    env, _, _ = kitchen_env(tiny, max_episode_steps=3)
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(A["RotateLeft"])
    assert truncated and not terminated and info["path_length"] == 3 and not info["success"]
    # SAVN's default limits: 30 steps in training, 200 in living rooms in evaluation.
    val = NavigationEnv(tiny.config(split="val", scenes=["FloorPlan21_physics"]))
    val.reset()
    assert val._max_steps == 100
    train = NavigationEnv(tiny.config())
    train.reset()
    assert train._max_steps == 30


def test_images_backend_gives_uint8_frames(tiny):
    env = NavigationEnv(tiny.config(scenes=["FloorPlan1_physics"], images_file_name="images.hdf5"))
    obs, _ = env.reset(seed=0)
    assert env.observation_space["visual"].shape == (8, 8, 3)
    assert obs["visual"].dtype == np.uint8 and env.observation_space.contains(obs)


def test_random_episodes_start_at_horizon_0_with_present_targets(tiny):
    env = NavigationEnv(tiny.config())
    for _ in range(12):
        _, info = env.reset()
        assert info["state"].endswith("|0")
        scene = env.backend.load_scene(info["scene"])
        assert (
            info["target"] in scene.object_types()
            and info["target"] in task.TARGETS[info["room_type"]]
        )
        assert info["target"] in {GOALS[info["scene"]], "Microwave"}


def test_check_env_passes(tiny):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium warns about the unbounded feature Box
        check_env(NavigationEnv(tiny.config()), skip_render_check=True)
        check_env(
            NavigationEnv(tiny.config(split="val", scenes=["FloorPlan21_physics"])),
            skip_render_check=True,
        )


def test_savn_mode_cycles_room_types(tiny, context):
    env = NavigationEnv(context(tiny.config(), worker_index=1, num_workers=2))
    rooms = [env.reset()[1]["room_type"] for _ in range(8)]
    assert sorted(rooms[:4]) == sorted(task.ROOM_TYPES) and rooms[4:] == rooms[:4]
    other = NavigationEnv(context(tiny.config(), worker_index=2, num_workers=2))
    orders = {tuple(other.reset()[1]["room_type"] for _ in range(4)), tuple(rooms[:4])}
    # Each runner has its own seeded order (these two seeds happen to differ).
    assert len(orders) == 2


def test_partition_mode_gives_disjoint_scene_sets(tiny, context):
    config = tiny.config(scene_sampling="partition")
    envs = [NavigationEnv(context(config, worker_index=w, num_workers=2)) for w in (1, 2)]
    sets = [{scene for _, scene in e.partition} for e in envs]
    assert sets[0].isdisjoint(sets[1]) and sets[0] | sets[1] == set(TRAIN_SCENES)
    for e, scenes in zip(envs, sets, strict=True):
        assert {e.reset()[1]["scene"] for _ in range(10)} <= scenes
    # All 80 training scenes over 3 runners: disjoint, covering, each mixing room types.
    full = {**tiny.config(scene_sampling="partition"), "scenes": None}
    slices = [
        NavigationEnv(context(full, worker_index=w, num_workers=3)).partition for w in (1, 2, 3)
    ]
    flat = [scene for part in slices for _, scene in part]
    assert len(flat) == len(set(flat)) == 80
    assert all({room for room, _ in part} == set(task.ROOM_TYPES) for part in slices)
    # More runners than scenes: the scenes repeat, every runner gets some.
    parts = [partition_scenes(["a", "b", "c"], 4, i) for i in range(4)]
    assert all(parts) and sorted(s for p in parts for s in p) == ["a", "a", "b", "b", "c", "c"]


def episodes_of(env, n):
    return [tuple(env.reset()[1][k] for k in ("scene", "state", "target")) for _ in range(n)]


def test_sub_envs_of_one_runner_get_distinct_streams(tiny, context):
    ctx = context(tiny.config(), worker_index=1, num_workers=1)
    first, second = make_navigation_env(ctx), make_navigation_env(ctx)
    assert (first.vector_index, second.vector_index) == (0, 1)
    assert episodes_of(first, 8) != episodes_of(second, 8)
    # The same (seed, worker, sub-env) replays the same stream.
    again = NavigationEnv(ctx, vector_index=0)
    assert episodes_of(again, 8) == episodes_of(NavigationEnv(ctx, vector_index=0), 8)
    # An explicit vector_index key wins over the creator's counter.
    explicit = make_navigation_env(context({**tiny.config(), "vector_index": 5}, worker_index=1))
    assert explicit.vector_index == 5


def test_evaluation_episodes_are_ordered_and_shared_out(tiny, context):
    config = tiny.config(split="val", scenes=["FloorPlan21_physics"], num_envs_per_env_runner=2)
    reference = NavigationEnv(config)
    expected = [reference.eval_episode(i) for i in range(8)]
    got = {}
    for worker in (1, 2):
        for vector in (0, 1):
            env = NavigationEnv(
                context(config, worker_index=worker, num_workers=2), vector_index=vector
            )
            shard = (worker - 1) * 2 + vector
            for k in range(2):
                info = env.reset()[1]
                got[shard + 4 * k] = (info["scene"], info["state"], info["target"])
    assert got == {i: (e.scene, e.start, e.target) for i, e in enumerate(expected)}
    # reset(seed=...) starts the env's share again.
    env = NavigationEnv(config)
    first = env.reset(seed=1)[1]["state"]
    env.reset()
    assert env.reset(seed=1)[1]["state"] == first


def test_savn_episode_files_drive_evaluation(tiny):
    config = tiny.config(
        split="val", scenes=["FloorPlan21_physics"], episodes_dir=str(tiny.episodes_dir)
    )
    env = NavigationEnv(config)
    infos = [env.reset()[1] for _ in range(3)]
    wanted = [e for e in tiny.val_episodes if e["scene"] == "FloorPlan21_physics"]
    assert [(i["state"], i["target"]) for i in infos[:2]] == [
        (e["state"], e["goal_object_type"]) for e in wanted
    ]
    assert infos[2]["state"] == infos[0]["state"]  # the file's episodes cycle
    assert infos[0]["shortest_path_length"] == 7
    # The Microwave is visible only looking down from D facing -z:
    # F270 -> E270 -> D270 -> D225 -> D180 -> D180 at horizon 30, 6 nodes.
    assert infos[1]["shortest_path_length"] == 6
    env.reset(seed=0)  # back to the first episode of the env's share
    env.reset()
    for name in ["MoveAhead", "MoveAhead", "RotateLeft", "RotateLeft", "LookDown", "Done"]:
        _, reward, terminated, _, info = env.step(A[name])
    assert terminated and info["success"] and info["spl"] == 1.0 and reward == 5.0


def test_bad_configs_name_the_value(tiny, tmp_path):
    with pytest.raises(ValueError, match="'nope'.*savn_offline"):
        NavigationEnv(tiny.config(backend="nope"))
    with pytest.raises(ValueError, match="'nope'"):
        nav_env.make_backend("nope", {})
    with pytest.raises(FileNotFoundError, match="nowhere.*(download|Download).*miniworld"):
        NavigationEnv(tiny.config(data_dir=str(tmp_path / "nowhere")))
    with pytest.raises(ValueError, match="'FloorPlan999'"):
        NavigationEnv(tiny.config(scenes=["FloorPlan999"]))
    with pytest.raises(ValueError, match="'Spaceship'"):
        NavigationEnv(tiny.config(targets=["Spaceship"]))
    with pytest.raises(ValueError, match="'attic'"):
        NavigationEnv(tiny.config(room_types=["attic"]))
    with pytest.raises(ValueError, match="'sometimes'"):
        NavigationEnv(tiny.config(scene_sampling="sometimes"))
    with pytest.raises(ValueError, match="'dev'"):
        NavigationEnv(tiny.config(split="dev"))
    with pytest.raises(FileNotFoundError, match="FloorPlan3_physics"):
        NavigationEnv(tiny.config(scenes=["FloorPlan3_physics"])).reset()
    with pytest.raises(ValueError, match="'CoffeeMaker'.*glove_path"):
        NavigationEnv(
            tiny.config(targets=["CoffeeMaker"], glove_path=str(task.default_glove_path()))
        )


def test_targets_without_glove_vectors_are_left_out_with_a_warning(tiny):
    with pytest.warns(UserWarning, match="CoffeeMaker.*LightSwitch"):
        env = NavigationEnv(tiny.config(glove_path=str(task.default_glove_path())))
    assert "CoffeeMaker" not in env.targets_by_room["kitchen"]
    only = NavigationEnv(
        tiny.config(targets=["Toaster"], room_types=["kitchen"], scenes=["FloorPlan1_physics"])
    )
    assert {only.reset()[1]["target"] for _ in range(5)} == {"Toaster"}
