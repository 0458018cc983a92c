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

import math
from typing import Any

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.algorithms.ppo import PPO, PPOConfig
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_LEN_MEAN,
    EPISODE_RETURN_MEAN,
    EVALUATION_RESULTS,
    NUM_ENV_STEPS_SAMPLED,
)

from dve_rllib.algorithms.cc_schedule import SCHEDULES, CCSchedule, PlateauRule
from dve_rllib.checks import is_int, is_number
from dve_rllib.metrics import NAV_EFFICIENCY_DISPLAY_SCALE, navigation_efficiency
from dve_rllib.ppo_losses import ADVANTAGE_NORMALIZATION, VALUE_CLIPPING

VALUE_HEADS = ("scalar", "dve")
MU_INPUTS = ("lstm", "cnn")
# model_config keys that DVEPPOConfig owns (auto-included from the dve_ fields).
_DVE_MODEL_KEYS = {
    "value_head": "value_head",
    "num_value_heads": "num_heads",
    "mu_input": "mu_input",
}
CC_STATE_KEY = "dve_cc_schedule"
RESULTS_KEY = "dve"


class DVEPPOConfig(PPOConfig):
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
        self.dve_value_head = "dve"
        self.dve_num_heads = 3
        self.dve_mu_input = "lstm"
        self.dve_k1 = 0.1
        self.dve_k2 = 1.0
        self.dve_cc_schedule = "off"
        self.dve_cc_after_env_steps = 0
        # ppo2's loss and optimizer details (see `training`).
        self.value_clipping = "ppo2"
        self.advantage_normalization = "minibatch"
        self.adam_epsilon = 1e-5
        self.reward_normalization = False
        self.reward_clip = 10.0
        defaults = PlateauRule()
        self.dve_plateau_window_env_steps = defaults.window_env_steps
        self.dve_plateau_min_growth = defaults.min_growth
        self.dve_plateau_patience = defaults.patience
        self.dve_plateau_min_env_steps = defaults.min_env_steps

    @override(PPOConfig)
    def training(
        self,
        *,
        value_clipping: str | None = NotProvided,
        advantage_normalization: str | None = NotProvided,
        adam_epsilon: float | None = NotProvided,
        reward_normalization: bool | None = NotProvided,
        reward_clip: float | None = NotProvided,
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
        """
        super().training(**kwargs)
        options = {
            "value_clipping": value_clipping,
            "advantage_normalization": advantage_normalization,
            "adam_epsilon": adam_epsilon,
            "reward_normalization": reward_normalization,
            "reward_clip": reward_clip,
        }
        _set_provided(self, options)
        return self

    def dve(
        self,
        *,
        value_head: str | None = NotProvided,
        num_heads: int | None = NotProvided,
        mu_input: str | None = NotProvided,
        k1: float | None = NotProvided,
        k2: float | None = NotProvided,
        cc_schedule: str | None = NotProvided,
        cc_after_env_steps: int | None = NotProvided,
        plateau_window_env_steps: int | None = NotProvided,
        plateau_min_growth: float | None = NotProvided,
        plateau_patience: int | None = NotProvided,
        plateau_min_env_steps: int | None = NotProvided,
    ) -> DVEPPOConfig:
        """Sets the DVE options.

        Args:
            value_head: "dve" (N_b hypotheses + attention) or "scalar" (the
                CNN-LSTM PPO baseline's critic; num_heads/mu_input unused).
            num_heads: N_b >= 1 (the paper: 2-5 for ProcGen).
            mu_input: what the hypotheses mu_i read: "lstm" (default; the
                critic keeps the baseline's input) or "cnn" (current frame only).
            k1, k2: weights of the confusion and contribution terms of L_CC.
            cc_schedule: "off", "always", "after" or "plateau" (see
                ``dve_rllib.algorithms.cc_schedule``).
            cc_after_env_steps: for "after": env steps (all env runners
                together) of DVE pre-training before L_CC switches on.
            plateau_*: the plateau rule's window (env steps), relative growth
                threshold, patience (iterations) and earliest env step.
        """
        options = dict(locals())
        options.pop("self")
        _set_provided(self, options, prefix="dve_")
        return self

    @override(PPOConfig)
    def validate(self) -> None:
        super().validate()
        self.validate_ppo2()
        self.validate_dve()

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
            if not _is_finite_number(value) or value <= 0:
                raise ValueError(f"{name} = {value!r}; must be a finite number > 0")
        if not isinstance(self.reward_normalization, bool):
            raise ValueError(
                f"reward_normalization = {self.reward_normalization!r}; must be true or false"
            )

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

    def validate_dve(self) -> None:
        """Raises ValueError naming the first bad DVE option."""
        if self.dve_value_head not in VALUE_HEADS:
            raise ValueError(
                f"dve_value_head = {self.dve_value_head!r}; allowed: {list(VALUE_HEADS)}"
            )
        if not is_int(self.dve_num_heads) or self.dve_num_heads < 1:
            raise ValueError(
                f"dve_num_heads (N_b) = {self.dve_num_heads!r}; must be an integer >= 1"
            )
        if self.dve_mu_input not in MU_INPUTS:
            raise ValueError(f"dve_mu_input = {self.dve_mu_input!r}; allowed: {list(MU_INPUTS)}")
        for name in ("dve_k1", "dve_k2"):
            value = getattr(self, name)
            if not _is_finite_number(value) or value < 0:
                raise ValueError(f"{name} = {value!r}; must be a finite number >= 0")
        if self.dve_cc_schedule not in SCHEDULES:
            raise ValueError(
                f"dve_cc_schedule = {self.dve_cc_schedule!r}; allowed: {list(SCHEDULES)}"
            )
        if not is_int(self.dve_cc_after_env_steps) or self.dve_cc_after_env_steps < 0:
            raise ValueError(
                f"dve_cc_after_env_steps = {self.dve_cc_after_env_steps!r}; must be an integer >= 0"
            )
        if self.dve_value_head == "scalar" and self.dve_cc_schedule != "off":
            raise ValueError(
                f"dve_cc_schedule = {self.dve_cc_schedule!r} needs dve_value_head='dve': "
                "L_CC acts on the attention over several value heads"
            )
        try:
            self._plateau_rule().check()
        except ValueError as err:
            raise ValueError(f"dve_plateau_*: {err}") from None
        user_model_config = self._model_config if isinstance(self._model_config, dict) else {}
        for key, option in _DVE_MODEL_KEYS.items():
            if key in user_model_config:
                raise ValueError(
                    f"model_config[{key!r}] is set by DVEPPOConfig; use "
                    f".dve({option}=...) or the config key 'dve_{option}' instead"
                )

    def make_cc_schedule(self) -> CCSchedule:
        return CCSchedule(
            kind=self.dve_cc_schedule,
            after_env_steps=int(self.dve_cc_after_env_steps),
            plateau=self._plateau_rule(),
        )

    def _plateau_rule(self) -> PlateauRule:
        return PlateauRule(
            window_env_steps=self.dve_plateau_window_env_steps,
            min_growth=self.dve_plateau_min_growth,
            patience=self.dve_plateau_patience,
            min_env_steps=self.dve_plateau_min_env_steps,
        )

    @override(PPOConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from dve_rllib.models.rl_module import ActorCriticRLModule

        return RLModuleSpec(module_class=ActorCriticRLModule)

    @override(PPOConfig)
    def get_default_learner_class(self):
        from dve_rllib.algorithms.learner import DVEPPOTorchLearner

        return DVEPPOTorchLearner

    @property
    @override(PPOConfig)
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | {
            "value_head": self.dve_value_head,
            "num_value_heads": self.dve_num_heads,
            "mu_input": self.dve_mu_input,
        }


class DVEPPO(PPO):
    """PPO whose learners add L_CC, switched on by the configured schedule.

    The schedule lives here, not in the learners: it needs the env runners'
    episode lengths, it is saved with the algorithm's state (also under Tune),
    and it is pushed to every learner, so that all data-parallel learners use
    the same switch.
    """

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> DVEPPOConfig:
        return DVEPPOConfig()

    @override(PPO)
    def setup(self, config) -> None:
        super().setup(config)
        self._cc_schedule = self.config.make_cc_schedule()
        self._push_cc_state()

    @override(PPO)
    def step(self) -> dict:
        result = super().step()
        env_runner_results = result.get(ENV_RUNNER_RESULTS, {})
        was_active = self._cc_schedule.active
        self._cc_schedule.observe(
            int(env_runner_results.get(NUM_ENV_STEPS_SAMPLED, 0)),
            env_runner_results.get(EPISODE_LEN_MEAN),
        )
        if self._cc_schedule.active != was_active:
            self._push_cc_state()
        result[RESULTS_KEY] = {
            "cc_active": float(self._cc_schedule.active),
            "cc_switch_env_step": _or_minus_one(self._cc_schedule.switch_env_step),
            "env_steps": self._cc_schedule.env_steps,
            **_navigation_efficiencies(result),
        }
        return result

    @override(PPO)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        state[CC_STATE_KEY] = self._cc_schedule.get_state()
        return state

    @override(PPO)
    def set_state(self, state: dict) -> None:
        super().set_state(state)
        if CC_STATE_KEY in state:
            self._cc_schedule.set_state(state[CC_STATE_KEY])
            self._push_cc_state()

    def _push_cc_state(self) -> None:
        active, step = self._cc_schedule.active, self._cc_schedule.switch_env_step
        self.learner_group.foreach_learner(lambda learner: learner.set_cc_state(active, step))


def _navigation_efficiencies(result: dict) -> dict[str, float]:
    """Table 1's navigation efficiency (x 1e-2) of the training and the evaluation episodes."""
    out = {}
    groups = {
        "train": result.get(ENV_RUNNER_RESULTS, {}),
        "evaluation": result.get(EVALUATION_RESULTS, {}).get(ENV_RUNNER_RESULTS, {}),
    }
    for name, metrics in groups.items():
        if EPISODE_RETURN_MEAN in metrics and EPISODE_LEN_MEAN in metrics:
            efficiency = navigation_efficiency(
                metrics[EPISODE_RETURN_MEAN], metrics[EPISODE_LEN_MEAN]
            )
            out[f"{name}_navigation_efficiency_x1e-2"] = efficiency * NAV_EFFICIENCY_DISPLAY_SCALE
    return out


def _set_provided(config: Any, options: dict[str, Any], prefix: str = "") -> None:
    """Sets ``prefix + name`` for each option that is not RLlib's ``NotProvided``."""
    for name, value in options.items():
        if value is not NotProvided:
            setattr(config, prefix + name, value)


def _is_finite_number(value: Any) -> bool:
    return is_number(value) and math.isfinite(value)


def _or_minus_one(value: int | None) -> int:
    return -1 if value is None else value
