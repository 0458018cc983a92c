"""The learner pipeline's observations set aside from RLlib's zero padding and put back.

On sampled navigation episodes (the tiny SAVN-format dataset: dict
observations, short episodes, so most rows are padded), DVEIMPALA's learner
pipeline with the two pieces gives the same batch, array for array, as
RLlib's own pipeline without them.
"""

import copy

import numpy as np
import tree
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

import dve_rllib
from dve_rllib import DVEIMPALAConfig
from dve_rllib.connectors.observation_padding import PutBackObservations, SetAsideObservations
from dve_rllib.rllib_private import learner_connector

MODULE = "default_policy"
PIECES = ("SetAsideObservations", "PutBackObservations")


def _config(env_config: dict, max_seq_len: int) -> DVEIMPALAConfig:
    return (
        DVEIMPALAConfig()
        .environment("navigation", env_config=env_config)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=2, rollout_fragment_length=12)
        .training(train_batch_size_per_learner=24)
        .rl_module(model_config={"lstm_cell_size": 16, "max_seq_len": max_seq_len})
        .dve(dve_value_head="dve", dve_num_heads=2)
        .debugging(seed=0)
    )


def _numpy(batch):
    return tree.map_structure(
        lambda x: np.asarray(x.detach() if hasattr(x, "detach") else x), batch
    )


def test_set_aside_observations_give_rllibs_padded_batch(tmp_path, write_tiny_savn_dataset):
    from dve_rllib.navigation import env as nav_env

    dve_rllib.register()
    nav_env.clear_backend_cache()
    tiny = write_tiny_savn_dataset(tmp_path)
    try:
        config = _config(tiny.config(), max_seq_len=6)
        runner = SingleAgentEnvRunner(config=config)
        learner = config.build_learner(env=runner.env)
        episodes = []
        for _ in range(3):
            episodes += runner.sample(num_timesteps=24, random_actions=True)
        ours = learner_connector(learner)
        names = [type(piece).__name__ for piece in ours.connectors]
        # Right where RLlib pads and where it has batched.
        assert names[names.index("AddTimeDimToBatchAndZeroPad") - 1] == PIECES[0]
        assert names[names.index("BatchIndividualItems") + 1] == PIECES[1]
        rllib = copy.deepcopy(ours)
        for name in PIECES:
            rllib.remove(name)

        def run(pipeline):
            return pipeline(
                rl_module=learner.module,
                batch={},
                episodes=copy.deepcopy(episodes),
                shared_data={},
                metrics=None,
            )

        got, want = _numpy(run(ours)), _numpy(run(rllib))
        seq_lens = want[MODULE][Columns.SEQ_LENS]
        assert (seq_lens < 6).sum() >= 3  # padded rows: the case the pieces are for
        assert set(got[MODULE]) == set(want[MODULE])
        obs_got, obs_want = got[MODULE][Columns.OBS], want[MODULE][Columns.OBS]
        assert set(obs_got) == set(obs_want) == {"visual", "target", "previous_action"}
        for key in obs_want:
            assert obs_got[key].dtype == obs_want[key].dtype, key
            np.testing.assert_array_equal(obs_got[key], obs_want[key], err_msg=key)
        tree.map_structure(np.testing.assert_array_equal, got, want)
    finally:
        nav_env.clear_backend_cache()


def test_without_a_stash_the_batch_passes_untouched():
    batch = {Columns.OBS: {("eps",): [np.zeros(3)]}}
    assert (
        SetAsideObservations()(rl_module=None, batch=batch, episodes=[], shared_data=None) is batch
    )
    assert PutBackObservations()(rl_module=None, batch=batch, episodes=[], shared_data={}) is batch
