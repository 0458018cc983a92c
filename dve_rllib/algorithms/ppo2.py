"""PPO2Config: RLlib's PPO as the paper's baseline runs it (OpenAI baselines' ppo2).

Where RLlib's PPO differs from ppo2, an option of ``.training(...)``
(defaults in :data:`dve_rllib.options.PPO2_DEFAULTS`; the differences:
docs/ppo2.md). Nothing here is DVE: ``DVEPPOConfig`` adds that.

Example::

    config = PPO2Config().environment("CartPole-v1").training(reward_normalization=True)
    algo = config.build_algo()  # RLlib's PPO algorithm, ppo2's loss
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.config_checks import check_owned_model_keys, is_finite_number
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner
from dve_rllib.connectors import NormalizeRewards
from dve_rllib.options import ADVANTAGE_NORMALIZATION, PPO2_DEFAULTS, VALUE_CLIPPING


class PPO2Config(PPOConfig):
    """PPOConfig + ppo2's value clipping, advantage normalisation, Adam epsilon, rewards."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or PPO)
        self.value_clipping = PPO2_DEFAULTS["value_clipping"]
        self.advantage_normalization = PPO2_DEFAULTS["advantage_normalization"]
        self.adam_epsilon = PPO2_DEFAULTS["adam_epsilon"]
        self.reward_normalization = PPO2_DEFAULTS["reward_normalization"]
        self.reward_clip = PPO2_DEFAULTS["reward_clip"]
        self.values_from_rollout = PPO2_DEFAULTS["values_from_rollout"]

    @override(PPOConfig)
    def training(
        self,
        *,
        value_clipping: str | None = NotProvided,
        advantage_normalization: str | None = NotProvided,
        adam_epsilon: float | None = NotProvided,
        reward_normalization: bool | None = NotProvided,
        reward_clip: float | None = NotProvided,
        values_from_rollout: bool | None = NotProvided,
        **kwargs,
    ) -> PPO2Config:
        """PPOConfig.training plus the ppo2 details where RLlib's PPO differs.

        Args:
            value_clipping: "ppo2" (default): max((V - R)^2, (V_clip - R)^2) with
                V_clip = V_old + clip(V - V_old, -clip_param, clip_param) and V_old
                the rollout's value; "rllib": RLlib's clamp((V - R)^2, 0,
                vf_clip_param); "none": (V - R)^2.
            advantage_normalization: "minibatch" (default, ppo2) or "batch" (RLlib).
            adam_epsilon: Adam's epsilon (ppo2: 1e-5; torch's default 1e-8).
            reward_normalization: baselines' VecNormalize reward scaling (gamma
                of this config); the reported returns stay raw.
            reward_clip: normalised rewards are clipped to [-reward_clip, reward_clip].
            values_from_rollout: True (default): GAE on the values the env
                runners' module computed while sampling, no value pass on the
                learner; False: RLlib's value pass. Same advantages either way.
                True needs an RLModule that reads
                model_config["values_from_rollout"], as the project's does.
        """
        super().training(**kwargs)
        if value_clipping is not NotProvided:
            self.value_clipping = value_clipping
        if advantage_normalization is not NotProvided:
            self.advantage_normalization = advantage_normalization
        if adam_epsilon is not NotProvided:
            self.adam_epsilon = adam_epsilon
        if reward_normalization is not NotProvided:
            self.reward_normalization = reward_normalization
        if reward_clip is not NotProvided:
            self.reward_clip = reward_clip
        if values_from_rollout is not NotProvided:
            self.values_from_rollout = values_from_rollout
        return self

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()
        self.validate_ppo2()

    def validate_ppo2(self) -> None:
        """Raises ValueError naming the first bad ppo2 option."""
        if self.value_clipping not in VALUE_CLIPPING:
            raise ValueError(
                f"value_clipping = {self.value_clipping!r}; allowed: {list(VALUE_CLIPPING)}"
            )
        if self.advantage_normalization not in ADVANTAGE_NORMALIZATION:
            raise ValueError(
                f"advantage_normalization = {self.advantage_normalization!r}; allowed: "
                f"{list(ADVANTAGE_NORMALIZATION)}"
            )
        for name in ("adam_epsilon", "reward_clip"):
            value = getattr(self, name)
            if not is_finite_number(value) or value <= 0:
                raise ValueError(f"{name} = {value!r}; must be a finite number > 0")
        for name in ("reward_normalization", "values_from_rollout"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} = {getattr(self, name)!r}; must be true or false")
        check_owned_model_keys(self, self.ppo2_model_config(), setter=".training")

    def ppo2_model_config(self) -> dict[str, Any]:
        """The ppo2 option the RLModule reads (model_config key = option name)."""
        return {"values_from_rollout": self.values_from_rollout}

    # RLlib's hook for config settings that reach the RLModule (rllib_private.py).
    @property
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | self.ppo2_model_config()

    @override(PPOConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        if self.reward_normalization:
            # First in the pipeline: RLlib's ConnectorPipelineV2.merge_states pairs
            # the i-th stateful piece's states with the i-th piece of the pipeline,
            # which is only right when the stateful pieces come first.
            pipeline.prepend(NormalizeRewards(gamma=self.gamma, clip=self.reward_clip))
        return pipeline

    @override(PPOConfig)
    def get_default_learner_class(self):
        return PPO2TorchLearner

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        # Deferred: RLlib's TorchRLModule stack loads only when a module is asked for.
        from dve_rllib.models.spec import ActorCriticRLModuleSpec

        # Its build picks the ProcGen or the navigation module (dve_rllib/models/spec.py).
        return ActorCriticRLModuleSpec()
