"""The navigation env under real RLlib env runners on the loopback cluster.

A3C-style scene ownership is decided inside each env runner from its own
EnvContext (worker_index, num_workers); these tests read what the runners
actually played from the episodes' infos.
"""

from __future__ import annotations

import pytest

from dve_rllib import DVEIMPALAConfig

pytestmark = pytest.mark.slow

TINY_NAV_MODEL = {
    "lstm_cell_size": 16,
    "nav_embed_dim": 8,
    "nav_action_embed_dim": 4,
    "max_seq_len": 8,
}
# The tiny dataset's scenes with ResNet features (FloorPlan1_physics holds frames only).
SCENES = ["FloorPlan201_physics", "FloorPlan301", "FloorPlan401"]


def navigation_config(env_config: dict) -> DVEIMPALAConfig:
    return (
        DVEIMPALAConfig()
        .environment("navigation", env_config=env_config)
        .env_runners(num_env_runners=2, num_envs_per_env_runner=2, rollout_fragment_length=8)
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=32)
        .rl_module(model_config=TINY_NAV_MODEL)
        .dve(dve_value_head="dve", dve_num_heads=2, dve_cc_schedule="always")
        .debugging(seed=11)
    )


def scenes_played(algo, episodes: int) -> dict[int, set[str]]:
    """worker_index -> the scenes of ``episodes`` episodes sampled by that env runner."""

    def play(runner):
        played = runner.sample(num_episodes=episodes, random_actions=True)
        return runner.worker_index, sorted(
            {info["scene"] for e in played for info in e.get_infos()}
        )

    return {
        index: set(scenes)
        for index, scenes in algo.env_runner_group.foreach_env_runner(play, local_env_runner=False)
    }


def test_partition_mode_gives_two_runners_disjoint_scenes(ray_session, tiny):
    config = navigation_config(tiny.config(scenes=SCENES, scene_sampling="partition"))
    algo = config.build_algo()
    try:
        played = scenes_played(algo, episodes=12)
    finally:
        algo.stop()
    assert sorted(played) == [1, 2]
    assert played[1] and played[2]
    assert not played[1] & played[2], played
    assert played[1] | played[2] == set(SCENES)


def test_savn_mode_lets_every_runner_see_every_room_type(ray_session, tiny):
    config = navigation_config(tiny.config(scenes=SCENES, scene_sampling="savn"))
    algo = config.build_algo()
    try:
        played = scenes_played(algo, episodes=12)
        result = algo.train()
    finally:
        algo.stop()
    for scenes in played.values():
        assert scenes == set(SCENES), played  # one scene per room type here
    assert result["dve"]["cc_active"] == 1.0
