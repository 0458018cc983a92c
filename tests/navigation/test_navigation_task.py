"""SAVN's task facts and the metrics, against hand-computed values."""

from __future__ import annotations

import pytest

from dve_rllib.navigation import metrics, task


def test_splits_and_scene_names_follow_savn():
    assert task.scene_names("train", "kitchen") == [f"FloorPlan{i}_physics" for i in range(1, 21)]
    assert task.scene_names("val", "living_room") == [
        f"FloorPlan{n}_physics" for n in (221, 223, 225, 227, 229)
    ]
    assert task.scene_names("test", "bedroom") == [
        f"FloorPlan{n}" for n in (322, 324, 326, 328, 330)
    ]
    assert task.scene_names("train", "bathroom")[:2] == ["FloorPlan401", "FloorPlan402"]
    assert task.scene_name("living_room", 5) == "FloorPlan205_physics"
    every = {
        s for split in task.SPLITS for r in task.ROOM_TYPES for s in task.scene_names(split, r)
    }
    assert len(every) == 120
    assert task.room_type_of("FloorPlan230_physics") == "living_room"
    assert task.split_of("FloorPlan329") == "val" and task.split_of("FloorPlan30_physics") == "test"
    # SAVN's data has no "_physics" for bedrooms and bathrooms (and needs it elsewhere).
    for bad in ("FloorPlan301_physics", "FloorPlan1", "FloorPlan31_physics", "Kitchen1"):
        with pytest.raises(ValueError, match=bad):
            task.parse_scene_name(bad)
    with pytest.raises(ValueError, match="'dev'"):
        task.scene_names("dev", "kitchen")


def test_targets_rewards_and_lengths():
    assert task.TARGETS["kitchen"][3] == "CoffeeMaker"
    assert set(task.TARGETS["bathroom"]) == {"Sink", "ToiletPaper", "SoapBottle", "LightSwitch"}
    assert len(task.ALL_TARGETS) == 18  # GarbageCan, Box and Bowl are shared
    assert (task.GOAL_SUCCESS_REWARD, task.STEP_PENALTY) == (5.0, -0.01)
    assert task.max_episode_steps("train", "living_room") == 30
    assert task.max_episode_steps("val", "kitchen") == 100
    assert task.max_episode_steps("test", "living_room") == 200
    with pytest.raises(ValueError, match="'Spaceship'"):
        task.check_target("Spaceship")


def test_shipped_glove_file_holds_the_16_evaluated_classes():
    from dve_rllib.navigation.backends.offline.savn_format import load_glove

    glove = load_glove(task.default_glove_path())
    assert set(glove) == set(task.ALL_TARGETS) - {"CoffeeMaker", "LightSwitch"}
    assert all(v.shape == (300,) and v.dtype.name == "float32" for v in glove.values())


def test_spl_by_hand():
    # L = 7 nodes, P = 7 actions (Done included): optimal.
    assert metrics.spl(True, 7, 7) == 1.0
    assert metrics.spl(True, 7, 10) == pytest.approx(0.7)
    assert metrics.spl(False, 7, 7) == 0.0
    assert metrics.spl(True, 1, 1) == 1.0  # sees the target at the start, calls Done
    assert metrics.spl(True, None, 3) == 0.0


def test_aggregate_by_hand():
    episodes = [
        metrics.episode_metrics(
            success=True,
            shortest_path_length=2,
            path_length=4,
            total_reward=4.98,
            room_type="kitchen",
        ),
        metrics.episode_metrics(
            success=False,
            shortest_path_length=6,
            path_length=30,
            total_reward=-0.3,
            room_type="kitchen",
        ),
        metrics.episode_metrics(
            success=True,
            shortest_path_length=5,
            path_length=5,
            total_reward=4.96,
            room_type="bedroom",
        ),
        metrics.episode_metrics(
            success=False,
            shortest_path_length=None,
            path_length=1,
            total_reward=-0.01,
            room_type="bedroom",
        ),
    ]
    out = metrics.aggregate(episodes)
    assert out["episodes"] == 4
    assert out["success"] == pytest.approx(0.5)
    assert out["spl"] == pytest.approx((0.5 + 0 + 1 + 0) / 4)
    assert out["episode_length"] == pytest.approx(40 / 4)
    assert out["total_reward"] == pytest.approx((4.98 - 0.3 + 4.96 - 0.01) / 4)
    assert out["kitchen/spl"] == pytest.approx(0.25) and out["kitchen/episodes"] == 2
    assert out["bedroom/success"] == pytest.approx(0.5)
    # SAVN's buckets are L >= 1 and L >= 5; an unreachable target (None) is in both.
    assert out["GreaterThan/1/episodes"] == 4
    assert out["GreaterThan/5/episodes"] == 3
    assert out["GreaterThan/5/success"] == pytest.approx(1 / 3)
    assert out["GreaterThan/5/spl"] == pytest.approx(1 / 3)
    assert metrics.aggregate([])["episodes"] == 0


def test_imports_stay_light():
    from tests.fresh_interpreter import modules_loaded_by, top_level

    loaded = modules_loaded_by("import dve_rllib.procgen.env, dve_rllib.navigation")
    assert top_level(loaded, ("ray", "h5py", "networkx", "miniworld", "torch")) == []


def test_a_frame_observer_renders_a_state_once_and_refuses_other_keys():
    import numpy as np

    from dve_rllib.navigation.lattice import FrameCache, FrameObserver

    rendered = []

    def render(key: str) -> np.ndarray:
        rendered.append(key)
        return np.zeros((2, 2, 3), np.uint8)

    observe = FrameObserver("room", {"0.00|0.00|0|0": frozenset()}, FrameCache(4), render)
    first = observe("0.00|0.00|0|0")
    assert observe("0.00|0.00|0|0") is first and rendered == ["0.00|0.00|0|0"]
    assert not first.flags.writeable
    with pytest.raises(ValueError) as raised:
        observe("1.00|0.00|0|0")
    assert "'1.00|0.00|0|0' is not a state of scene 'room'" in str(raised.value)
