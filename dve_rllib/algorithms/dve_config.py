"""The DVE options of any algorithm config: the critic, L_CC's weights and its schedule.

:class:`DVEConfigMixin` goes in front of an RLlib ``AlgorithmConfig``
subclass (``DVEPPOConfig(DVEConfigMixin, PPOConfig)``,
``DVEIMPALAConfig(DVEConfigMixin, IMPALAConfig)``): it adds the ``dve_``
fields, their ``.dve(...)`` setter and checks, the project's RLModule as the
default module, and the schedule object that the algorithm owns. Everything
else stays RLlib's own configuration.
"""

from __future__ import annotations

import math
from typing import Any

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

from dve_rllib.algorithms.cc_schedule import SCHEDULES, CCSchedule, PlateauRule
from dve_rllib.checks import is_int, is_number

VALUE_HEADS = ("scalar", "dve")
MU_INPUTS = ("lstm", "cnn")
# model_config keys that config options own (auto-included from those options):
# model_config key -> (the setter to use, the flat config key).
_DVE_MODEL_KEYS = {
    "value_head": (".dve(value_head=...)", "dve_value_head"),
    "num_value_heads": (".dve(num_heads=...)", "dve_num_heads"),
    "mu_input": (".dve(mu_input=...)", "dve_mu_input"),
}


class DVEConfigMixin:
    """The ``dve_`` fields, ``.dve(...)``, their validation and the default RLModule."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class)
        self.dve_value_head = "dve"
        self.dve_num_heads = 3
        self.dve_mu_input = "lstm"
        self.dve_k1 = 0.1
        self.dve_k2 = 1.0
        self.dve_cc_schedule = "off"
        self.dve_cc_after_env_steps = 0
        defaults = PlateauRule()
        self.dve_plateau_window_env_steps = defaults.window_env_steps
        self.dve_plateau_min_growth = defaults.min_growth
        self.dve_plateau_patience = defaults.patience
        self.dve_plateau_min_env_steps = defaults.min_env_steps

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
    ):
        """Sets the DVE options.

        Args:
            value_head: "dve" (N_b hypotheses + attention) or "scalar" (the
                CNN-LSTM baseline's critic; num_heads/mu_input unused).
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
        set_provided(self, options, prefix="dve_")
        return self

    def validate(self) -> None:
        super().validate()
        self.validate_dve()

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
            if not is_finite_number(value) or value < 0:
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
        self.check_owned_model_keys(_DVE_MODEL_KEYS, "the DVE options")

    def check_owned_model_keys(self, owned: dict[str, tuple[str, str]], owner: str) -> None:
        """Raises ValueError if the user's model_config sets a key that ``owner`` sets."""
        user_model_config = self._model_config if isinstance(self._model_config, dict) else {}
        for key, (setter, config_key) in owned.items():
            if key in user_model_config:
                raise ValueError(
                    f"model_config[{key!r}] is set by {owner}; use "
                    f"{setter} or the config key {config_key!r} instead"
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

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from dve_rllib.models.rl_module import ActorCriticRLModule

        return RLModuleSpec(module_class=ActorCriticRLModule)

    @property
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | {
            "value_head": self.dve_value_head,
            "num_value_heads": self.dve_num_heads,
            "mu_input": self.dve_mu_input,
        }


def set_provided(config: Any, options: dict[str, Any], prefix: str = "") -> None:
    """Sets ``prefix + name`` for each option that is not RLlib's ``NotProvided``."""
    for name, value in options.items():
        if value is not NotProvided:
            setattr(config, prefix + name, value)


def is_finite_number(value: Any) -> bool:
    return is_number(value) and math.isfinite(value)
