"""``play_episodes`` on a fake vector env (NEXT_STEP autoreset) and a fake recurrent module."""

from __future__ import annotations

import numpy as np
import pytest

from dve_rllib.rollouts import EpisodeRecorder, play_episodes


def episode_length(lane: int, episode: int) -> int:
    return 1 + (lane + episode) % 3


class FakeVectorEnv:
    """Sub-env i's k-th episode lasts episode_length(i, k) steps; obs = the step in the episode.

    The step after an episode's last is gymnasium's NEXT_STEP autoreset: the
    action is ignored and the obs is the new episode's first.
    """

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.episode = np.zeros(num_envs, dtype=np.int64)
        self.autoreset = np.zeros(num_envs, dtype=bool)
        self.seeds = []

    def reset(self, *, seed=None):
        self.seeds.append(seed)
        return self.t[:, None].astype(np.float32), {}

    def step(self, actions):
        assert len(actions) == self.num_envs
        terminated = np.zeros(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            if self.autoreset[i]:
                self.t[i], self.autoreset[i] = 0, False
                self.episode[i] += 1
                continue
            self.t[i] += 1
            if self.t[i] == episode_length(i, int(self.episode[i])):
                terminated[i] = self.autoreset[i] = True
        infos = {"episode": self.episode.copy(), "_episode": np.ones(self.num_envs, dtype=bool)}
        rewards = np.ones(self.num_envs, dtype=np.float32)
        return self.t[:, None].astype(np.float32), rewards, terminated, terminated & False, infos


class FakeModule:
    """Recurrent state "h" counts the steps since it was reset."""

    def get_initial_state(self):
        return {"h": np.zeros(1, np.float32)}

    def forward_exploration(self, batch):
        import torch
        from ray.rllib.core.columns import Columns

        h = batch[Columns.STATE_IN]["h"]
        logits = torch.zeros((len(h), 1, 2))
        return {Columns.ACTION_DIST_INPUTS: logits, Columns.STATE_OUT: {"h": h + 1}}


class CountingRecorder(EpisodeRecorder):
    def __init__(self, num_envs):
        self.steps = [[] for _ in range(num_envs)]
        self.begun = []

    def actions(self, out, lanes):
        return np.zeros(len(lanes), dtype=np.int64)

    def begin(self, lane, episode):
        self.begun.append((lane, episode))
        self.steps[lane] = []

    def step(self, lane, row, out, obs, reward, info):
        from ray.rllib.core.columns import Columns

        self.steps[lane].append((float(obs[0]), float(out[Columns.STATE_OUT]["h"][row, 0]) - 1))

    def end(self, lane, info):
        return lane, int(info["episode"]), self.steps[lane]


@pytest.mark.parametrize("num_envs", [1, 2, 3])
def test_each_sub_env_plays_its_share_with_a_fresh_state_each_episode(num_envs):
    env, done = FakeVectorEnv(num_envs), []
    recorder = CountingRecorder(num_envs)
    records = play_episodes(
        FakeModule(), env, 7, recorder, seed=4, progress=lambda d, t: done.append((d, t))
    )
    assert len(records) == 7 and done == [(d, 7) for d in range(1, 8)]
    assert env.seeds == [4]
    shares = [7 // num_envs + (lane < 7 % num_envs) for lane in range(num_envs)]
    assert [sum(r[0] == lane for r in records) for lane in range(num_envs)] == shares
    for lane, episode, steps in records:
        # The episode's own steps only (the autoreset step is not one of them),
        # each seen with the state the episode started from.
        assert [obs for obs, _ in steps] == list(range(episode_length(lane, episode)))
        assert all(obs == h for obs, h in steps)
