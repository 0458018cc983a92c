"""VecNormalize's reward scaling on RLlib episodes: exact per step, across chunks and merges."""

import math

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from dve_rllib.connectors import NormalizeRewards, UseNormalizedRewards
from dve_rllib.connectors.reward_normalization import RECORD_KEY
from dve_rllib.running_stats import RunningMeanStd

GAMMA, CLIP = 0.9, 10.0


def _new_episode() -> SingleAgentEpisode:
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=0)
    return episode


def _step(episode: SingleAgentEpisode, reward: float, terminated: bool = False) -> None:
    episode.add_env_step(observation=0, action=0, reward=reward, terminated=terminated)


def _vec_normalize_reference(calls):
    """baselines' VecNormalize: per call, the returns of the envs that stepped update one RMS.

    ``calls`` lists, per env-runner step, ``{env: (reward, new_episode)}``.
    """
    stats, returns, out = RunningMeanStd(), {}, []
    for call in calls:
        for env, (_, new_episode) in call.items():
            if new_episode:
                returns[env] = 0.0
        for env, (reward, _) in call.items():
            returns[env] = GAMMA * returns[env] + reward
        stats.update(np.array([returns[env] for env in call]))
        scale = 1.0 / math.sqrt(stats.var + 1e-8)
        out.append({env: float(np.clip(r * scale, -CLIP, CLIP)) for env, (r, _) in call.items()})
    return out


def test_recorded_rewards_follow_vec_normalize_step_by_step_across_episodes_and_chunks():
    piece = NormalizeRewards(gamma=GAMMA, clip=CLIP)
    env0, env1 = _new_episode(), _new_episode()
    piece(rl_module=None, batch={}, episodes=[env0, env1])  # after reset: nothing to scale
    calls, finished = [], {}
    script = [  # (reward of env 0 or None while it resets, reward of env 1)
        (1.0, 0.5),
        (0.0, 0.5),
        (2.0, 0.5),  # env 0's episode ends here
        (None, 0.5),  # env 0 resets (NEXT_STEP autoreset): no env step
        (3.0, 0.5),
        (3.0, 0.5),
    ]
    for k, (r0, r1) in enumerate(script):
        call = {}
        if r0 is None:
            finished["env0"] = env0
            env0 = _new_episode()
        else:
            _step(env0, r0, terminated=(k == 2))
            call[0] = (r0, len(env0) == 1)
        _step(env1, r1)
        call[1] = (r1, k == 0)
        calls.append(call)
        piece(rl_module=None, batch={}, episodes=[env0, env1])
        if k == 3:  # a rollout ends: the ongoing episode of env 1 is cut into a new chunk
            finished["env1_chunk1"] = env1
            env1 = env1.cut()

    expected = _vec_normalize_reference(calls)
    env0_expected = [e[0] for e in expected if 0 in e]
    env1_expected = [e[1] for e in expected]
    assert finished["env0"].custom_data[RECORD_KEY]["rewards"] == pytest.approx(env0_expected[:3])
    assert env0.custom_data[RECORD_KEY]["rewards"] == pytest.approx(env0_expected[3:])
    first, second = finished["env1_chunk1"].custom_data[RECORD_KEY], env1.custom_data[RECORD_KEY]
    assert first["rewards"] == pytest.approx(env1_expected[:4])
    assert second["t_started"] == 4 and second["rewards"] == pytest.approx(env1_expected[4:])
    # The running discounted return carries over the cut: 0.5 * sum of 0.9^k over 6 steps.
    assert second["return"] == pytest.approx(0.5 * sum(GAMMA**k for k in range(6)))
    # The episodes' own rewards stay raw.
    assert finished["env0"].get_rewards() == [1.0, 0.0, 2.0]


def test_large_rewards_are_clipped():
    piece = NormalizeRewards(gamma=GAMMA, clip=0.5)
    episode = _new_episode()
    for reward in (100.0, -100.0, 100.0):
        _step(episode, reward)
        piece(rl_module=None, batch={}, episodes=[episode])
    assert max(abs(r) for r in episode.custom_data[RECORD_KEY]["rewards"]) == 0.5


def test_merged_statistics_are_those_of_all_env_runners_samples():
    local, runner_a, runner_b = (NormalizeRewards(gamma=GAMMA) for _ in range(3))
    seen = []
    for runner, rewards in ((runner_a, [1.0, 2.0, 3.0]), (runner_b, [-4.0, 0.5])):
        episode, ret = _new_episode(), 0.0
        for reward in rewards:
            _step(episode, reward)
            runner(rl_module=None, batch={}, episodes=[episode])
            ret = GAMMA * ret + reward
            seen.append(ret)
    merged = local.merge_states([runner_a.get_state(), runner_b.get_state()])
    expected = RunningMeanStd()
    expected.update(np.array(seen))
    assert merged["stats"] == pytest.approx(expected.to_state())
    # Broadcast: every runner then scales with the merged statistics, and its own
    # updates start anew (they are not merged twice).
    for piece in (local, runner_a, runner_b):
        piece.set_state(merged)
        assert piece.stats.to_state() == pytest.approx(expected.to_state())
        assert piece.get_state()["delta"]["count"] == 0
    again = local.merge_states([runner_a.get_state(), runner_b.get_state()])
    assert again["stats"] == pytest.approx(expected.to_state())


def test_state_survives_a_round_trip_into_a_fresh_piece():
    piece = NormalizeRewards(gamma=GAMMA)
    episode = _new_episode()
    for reward in (1.0, 5.0):
        _step(episode, reward)
        piece(rl_module=None, batch={}, episodes=[episode])
    fresh = NormalizeRewards(gamma=GAMMA)
    fresh.set_state(piece.get_state())
    assert fresh.stats == piece.stats


@pytest.mark.parametrize("numpy_episode", [False, True])
def test_the_learner_trains_on_the_recorded_rewards(numpy_episode):
    piece = NormalizeRewards(gamma=GAMMA)
    episode = _new_episode()
    for reward in (1.0, 2.0, 3.0):
        _step(episode, reward)
        piece(rl_module=None, batch={}, episodes=[episode])
    recorded = episode.custom_data[RECORD_KEY]["rewards"]
    if numpy_episode:
        episode = episode.to_numpy()
        episode.rewards.data.setflags(write=False)  # as episodes out of Ray's object store
    UseNormalizedRewards()(rl_module=None, batch={}, episodes=[episode])
    assert list(episode.get_rewards()) == pytest.approx(recorded)


def test_an_episode_without_recorded_rewards_is_an_error_naming_it():
    episode = _new_episode()
    _step(episode, 1.0)
    with pytest.raises(RuntimeError, match=f"episode {episode.id_} .*reward_normalization"):
        UseNormalizedRewards()(rl_module=None, batch={}, episodes=[episode])
