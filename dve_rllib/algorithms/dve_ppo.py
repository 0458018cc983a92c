"""DVEPPOConfig and DVEPPO: PPO with the DVE critic and the L_CC schedule.

``DVEPPOConfig`` is a ``PPOConfig`` with DVE fields only (all prefixed
``dve_``, set with ``.dve(...)``); everything else is RLlib's own
configuration. Its default RLModule is :class:`ActorCriticRLModule` (IMPALA
CNN-LSTM for frames, MLP-LSTM for vectors) and its learner is
:class:`DVEPPOTorchLearner`.

PPO as the paper's baseline runs it (Cobbe et al. 2019, OpenAI baselines'
ppo2), where RLlib's PPO differs: ``.training(value_clipping="ppo2",
advantage_normalization="minibatch", adam_epsilon=1e-5,
reward_normalization=True, reward_clip=10.0)`` (the first three are the
defaults; reward normalisation is off by default, on in the ProcGen tuned
examples). ``value_clipping="rllib"`` and ``advantage_normalization="batch"``
give exactly RLlib's PPO loss.

Three variants, as in the paper:

- PPO baseline: ``.dve(value_head="scalar")`` (N_b = 1, L_CC off): the loss is
  exactly RLlib's PPO loss.
- DVE: ``.dve(value_head="dve", num_heads=N_b)``, ``cc_schedule="off"``.
- Sparse DVE: DVE + ``cc_schedule`` in ``"always" | "after" | "plateau"``.
"""

from __future__ import annotations

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.dve_algorithm import DVEAlgorithmMixin
from dve_rllib.algorithms.dve_config import DVEConfigMixin, is_finite_number, set_provided
from dve_rllib.ppo_losses import ADVANTAGE_NORMALIZATION, VALUE_CLIPPING


class DVEPPOConfig(DVEConfigMixin, PPOConfig):
    """PPOConfig + the DVE head and the confusion-contribution loss.

    Example::

        config = (
            DVEPPOConfig()
            .environment("procgen", env_config={"env_name": "plunder"})
            .dve(num_heads=3, k1=0.1, k2=1.0, cc_schedule="after",
                 cc_after_env_steps=50_000_000)
        )
    """

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or DVEPPO)
        # ppo2's loss and optimizer details (see `training`).
        self.value_clipping = "ppo2"
        self.advantage_normalization = "minibatch"
        self.adam_epsilon = 1e-5
        self.reward_normalization = False
        self.reward_clip = 10.0
        # Speed, not semantics: the advantages equal RLlib's either way (tested).
        self.values_from_rollout = True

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
    ) -> DVEPPOConfig:
        """PPOConfig.training plus the ppo2 details where RLlib's PPO differs.

        Args:
            value_clipping: "ppo2" (default): max((V - R)^2, (V_clip - R)^2) with
                V_clip = V_old + clip(V - V_old, -clip_param, clip_param) and V_old
                the rollout's value; "rllib": RLlib's clamp((V - R)^2, 0,
                vf_clip_param); "none": (V - R)^2.
            advantage_normalization: "minibatch" (default, ppo2) or "batch" (RLlib).
            adam_epsilon: Adam's epsilon (ppo2: 1e-5; torch's default 1e-8).
            reward_normalization: baselines' VecNormalize reward scaling (running
                std of each env's discounted return, gamma of this config); the
                reported returns stay raw.
            reward_clip: normalised rewards are clipped to [-reward_clip, reward_clip].
            values_from_rollout: True (default): the env runners' module also
                computes V(s_t) while sampling and GAE uses those values (plus
                one bootstrap value per chunk), with no value pass over the
                train batch on the learner; False: RLlib's way, a value pass
                (in cache-sized chunks). Same advantages either way.
        """
        super().training(**kwargs)
        options = {
            "value_clipping": value_clipping,
            "advantage_normalization": advantage_normalization,
            "adam_epsilon": adam_epsilon,
            "reward_normalization": reward_normalization,
            "reward_clip": reward_clip,
            "values_from_rollout": values_from_rollout,
        }
        set_provided(self, options)
        return self

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()  # PPOConfig's, then DVEConfigMixin's validate_dve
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
        self.check_owned_model_keys(
            {"values_in_rollout": (".training(values_from_rollout=...)", "values_from_rollout")},
            "the training option values_from_rollout",
        )

    @property
    def _model_config_auto_includes(self) -> dict:
        return super()._model_config_auto_includes | {"values_in_rollout": self.values_from_rollout}

    @override(PPOConfig)
    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        if self.reward_normalization:
            from dve_rllib.connectors import NormalizeRewards

            # First in the pipeline: RLlib's ConnectorPipelineV2.merge_states pairs
            # the i-th stateful piece's states with the i-th piece of the pipeline,
            # which is only right when the stateful pieces come first.
            pipeline.prepend(NormalizeRewards(gamma=self.gamma, clip=self.reward_clip))
        return pipeline

    @override(PPOConfig)
    def get_default_learner_class(self):
        from dve_rllib.algorithms.learner import DVEPPOTorchLearner

        return DVEPPOTorchLearner


class DVEPPO(DVEAlgorithmMixin, PPO):
    """PPO whose learners add L_CC, switched on by the configured schedule.

    The schedule, its checkpointed state and the ``dve`` results come from
    :class:`DVEAlgorithmMixin`, shared with :class:`DVEIMPALA`.
    """

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> DVEPPOConfig:
        return DVEPPOConfig()
