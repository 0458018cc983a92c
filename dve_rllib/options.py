"""The options' choices and defaults, in one table (plain Python, no Ray, no torch).

The configs (:class:`~dve_rllib.algorithms.ppo2.PPO2Config`, the DVE configs),
the RLModule (:func:`~dve_rllib.models.rl_module.resolve_model_config`), the
L_CC schedule and the variants table all read their choices and defaults from
here. Each option has one name: the setter argument, the config attribute and
the YAML key (``.dve(dve_num_heads=3)``, ``config.dve_num_heads``,
``dve_num_heads: 3``); where the RLModule reads an option, its model_config
key is that name too. docs/options.md lists them with their paper symbols.
"""

from __future__ import annotations

from typing import Any

#: ``dve_value_head``: the DVE critic (N_b hypotheses + attention) or the baseline's scalar one.
VALUE_HEADS = ("scalar", "dve")
#: ``dve_mu_input``: what the value hypotheses mu_i read, the LSTM output or the CNN features.
MU_INPUTS = ("lstm", "cnn")
#: ``dve_cc_schedule``: when L_CC switches on (``dve_rllib.algorithms.cc_schedule``).
SCHEDULES = ("off", "always", "after", "plateau")
#: ``value_clipping``: ppo2's clipping of the value change, RLlib's clamp of the squared
#: error, or the plain squared error (``dve_rllib.ppo_losses``).
VALUE_CLIPPING = ("ppo2", "rllib", "none")
#: ``advantage_normalization``: per minibatch (ppo2) or per train batch (RLlib).
ADVANTAGE_NORMALIZATION = ("minibatch", "batch")

#: The DVE options (``.dve(...)``) and their defaults: the paper's DVE critic
#: (N_b 3, sec. 6) with L_CC off; k1, k2 are the paper's weights.
DVE_DEFAULTS: dict[str, Any] = {
    "dve_value_head": "dve",
    "dve_num_heads": 3,
    "dve_mu_input": "lstm",
    "dve_k1": 0.1,
    "dve_k2": 1.0,
    "dve_cc_schedule": "off",
    "dve_cc_after_env_steps": 0,
    "dve_plateau_window_env_steps": 5_000_000,
    "dve_plateau_min_growth": 0.05,
    "dve_plateau_patience": 3,
    "dve_plateau_min_env_steps": 0,
}

#: The ppo2 options (``PPO2Config.training(...)``): OpenAI baselines' ppo2, the
#: paper's baseline, where RLlib's PPO differs; reward normalisation is opt-in.
PPO2_DEFAULTS: dict[str, Any] = {
    "value_clipping": "ppo2",
    "advantage_normalization": "minibatch",
    "adam_epsilon": 1e-5,
    "reward_normalization": False,
    "reward_clip": 10.0,
    # Speed, not semantics: the advantages equal RLlib's either way (tested).
    "values_from_rollout": True,
}

#: The SAVN options (``SAVNConfig.savn(...)``) and their defaults, SAVN's own
#: (allenai/savn: ``inner_lr``, ``num_steps`` for SAVN, ``gradient_limit``): one SGD step
#: of the policy on the learned loss after every window of 6 steps, at most 4 per
#: episode, learning rate 1e-4. The RLModule reads them under the same keys.
SAVN_DEFAULTS: dict[str, Any] = {
    "savn_inner_lr": 1e-4,
    "savn_window_steps": 6,
    "savn_max_inner_steps": 4,
}

#: The RLModule's defaults for the option keys it reads, when no config sets them
#: (a bare module, or RLlib's own PPOConfig with this module): the scalar critic of
#: the CNN-LSTM baseline, and no values computed while sampling, since only
#: PPO2's GAE piece reads them. The configs always set all four.
MODULE_DEFAULTS: dict[str, Any] = {
    "dve_value_head": "scalar",
    "dve_num_heads": DVE_DEFAULTS["dve_num_heads"],
    "dve_mu_input": DVE_DEFAULTS["dve_mu_input"],
    "values_from_rollout": False,
}

#: model_config keys renamed in 0.1.0 (old -> new); checkpoints saved before carry
#: the old ones, which the RLModule still reads.
OLD_MODEL_CONFIG_KEYS: dict[str, str] = {
    "value_head": "dve_value_head",
    "num_value_heads": "dve_num_heads",
    "mu_input": "dve_mu_input",
    "values_in_rollout": "values_from_rollout",
}

#: ``.dve(...)`` arguments renamed in 0.1.0 (old -> new); the old ones still work,
#: with a DeprecationWarning.
OLD_DVE_ARGUMENTS: dict[str, str] = {
    "value_head": "dve_value_head",
    "num_heads": "dve_num_heads",
    "mu_input": "dve_mu_input",
    "k1": "dve_k1",
    "k2": "dve_k2",
    "cc_schedule": "dve_cc_schedule",
    "cc_after_env_steps": "dve_cc_after_env_steps",
    "plateau_window_env_steps": "dve_plateau_window_env_steps",
    "plateau_min_growth": "dve_plateau_min_growth",
    "plateau_patience": "dve_plateau_patience",
    "plateau_min_env_steps": "dve_plateau_min_env_steps",
}
