"""DVEConfigMixin: the DVE options of any algorithm config (critic, L_CC's weights, schedule).

Goes in front of an RLlib ``AlgorithmConfig`` (``DVEPPOConfig``,
``DVEIMPALAConfig``): the ``dve_`` fields, ``.dve(...)`` and its checks, the
project's RLModule, the schedule the algorithm owns, and the DVE callbacks
(:class:`DVECallbacks`) in front of the user's.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils import force_list

from dve_rllib.algorithms.cc_schedule import CCSchedule, PlateauRule
from dve_rllib.algorithms.config_checks import check_owned_model_keys, is_finite_number
from dve_rllib.algorithms.efficiency_metrics import NavigationEfficiencyMetrics
from dve_rllib.algorithms.env_runner_watchdog import EnvRunnerWatchdog
from dve_rllib.connectors.observation_padding import PutBackObservations, SetAsideObservations
from dve_rllib.options import DVE_DEFAULTS, MU_INPUTS, SCHEDULES, VALUE_HEADS, is_int


class DVECallbacks(EnvRunnerWatchdog, NavigationEfficiencyMetrics):
    """The callbacks of every DVE algorithm, run before the user's (``config.callbacks(...)``)."""


def with_dve_callbacks(callbacks_class):
    """DVECallbacks, then the user's callback classes (RLlib's empty default dropped).

    A single class where the user has none, as RLlib's own default is.
    """
    given = [c for c in force_list(callbacks_class) if c not in (RLlibCallback, DVECallbacks)]
    return [DVECallbacks, *given] if given else DVECallbacks


class DVEConfigMixin:
    """The ``dve_`` fields, ``.dve(...)``, their checks, the RLModule and the learner pipeline."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class)
        self.callbacks_class = with_dve_callbacks(self.callbacks_class)
        self.dve_value_head = DVE_DEFAULTS["dve_value_head"]
        self.dve_num_heads = DVE_DEFAULTS["dve_num_heads"]
        self.dve_mu_input = DVE_DEFAULTS["dve_mu_input"]
        self.dve_k1 = DVE_DEFAULTS["dve_k1"]
        self.dve_k2 = DVE_DEFAULTS["dve_k2"]
        self.dve_cc_schedule = DVE_DEFAULTS["dve_cc_schedule"]
        self.dve_cc_after_env_steps = DVE_DEFAULTS["dve_cc_after_env_steps"]
        self.dve_plateau_window_env_steps = DVE_DEFAULTS["dve_plateau_window_env_steps"]
        self.dve_plateau_min_growth = DVE_DEFAULTS["dve_plateau_min_growth"]
        self.dve_plateau_patience = DVE_DEFAULTS["dve_plateau_patience"]
        self.dve_plateau_min_env_steps = DVE_DEFAULTS["dve_plateau_min_env_steps"]

    def dve(
        self,
        *,
        dve_value_head: str | None = NotProvided,
        dve_num_heads: int | None = NotProvided,
        dve_mu_input: str | None = NotProvided,
        dve_k1: float | None = NotProvided,
        dve_k2: float | None = NotProvided,
        dve_cc_schedule: str | None = NotProvided,
        dve_cc_after_env_steps: int | None = NotProvided,
        dve_plateau_window_env_steps: int | None = NotProvided,
        dve_plateau_min_growth: float | None = NotProvided,
        dve_plateau_patience: int | None = NotProvided,
        dve_plateau_min_env_steps: int | None = NotProvided,
    ):
        """Sets the DVE options (defaults in :data:`dve_rllib.options.DVE_DEFAULTS`).

        Args:
            dve_value_head: "dve" (N_b hypotheses + attention) or "scalar" (the
                CNN-LSTM baseline's critic; dve_num_heads/dve_mu_input unused).
            dve_num_heads: N_b >= 1 (the paper: 2-5 for ProcGen).
            dve_mu_input: what the hypotheses mu_i read: "lstm" (default; the
                critic keeps the baseline's input) or "cnn" (current frame only).
            dve_k1: weight of the confusion term of L_CC.
            dve_k2: weight of the contribution term of L_CC.
            dve_cc_schedule: when L_CC is on: "off", "always", "after" or
                "plateau" (see ``dve_rllib.algorithms.cc_schedule``).
            dve_cc_after_env_steps: for "after": env steps (all env runners
                together) of DVE pre-training before L_CC switches on.
            dve_plateau_window_env_steps: for "plateau": the window (env steps)
                over which the growth of the mean episode length is measured.
            dve_plateau_min_growth: for "plateau": the relative growth at or
                below which an iteration counts as flat.
            dve_plateau_patience: for "plateau": flat iterations in a row that
                switch L_CC on.
            dve_plateau_min_env_steps: for "plateau": the earliest env step of
                the switch.
        """
        if dve_value_head is not NotProvided:
            self.dve_value_head = dve_value_head
        if dve_num_heads is not NotProvided:
            self.dve_num_heads = dve_num_heads
        if dve_mu_input is not NotProvided:
            self.dve_mu_input = dve_mu_input
        if dve_k1 is not NotProvided:
            self.dve_k1 = dve_k1
        if dve_k2 is not NotProvided:
            self.dve_k2 = dve_k2
        if dve_cc_schedule is not NotProvided:
            self.dve_cc_schedule = dve_cc_schedule
        if dve_cc_after_env_steps is not NotProvided:
            self.dve_cc_after_env_steps = dve_cc_after_env_steps
        if dve_plateau_window_env_steps is not NotProvided:
            self.dve_plateau_window_env_steps = dve_plateau_window_env_steps
        if dve_plateau_min_growth is not NotProvided:
            self.dve_plateau_min_growth = dve_plateau_min_growth
        if dve_plateau_patience is not NotProvided:
            self.dve_plateau_patience = dve_plateau_patience
        if dve_plateau_min_env_steps is not NotProvided:
            self.dve_plateau_min_env_steps = dve_plateau_min_env_steps
        return self

    def callbacks(self, callbacks_class=NotProvided, **kwargs):
        """RLlib's ``callbacks()``; a ``callbacks_class`` runs after :class:`DVECallbacks`."""
        super().callbacks(callbacks_class=callbacks_class, **kwargs)
        if callbacks_class is not NotProvided:
            self.callbacks_class = with_dve_callbacks(self.callbacks_class)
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
        check_owned_model_keys(self, self.dve_model_config(), setter=".dve")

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

    def build_learner_connector(self, input_observation_space, input_action_space, device=None):
        """RLlib's learner pipeline, its observations zero-padded without copying the padding."""
        pipeline = super().build_learner_connector(
            input_observation_space, input_action_space, device
        )
        if self.add_default_connectors_to_learner_pipeline:
            pipeline.insert_before("AddTimeDimToBatchAndZeroPad", SetAsideObservations())
            pipeline.insert_after("BatchIndividualItems", PutBackObservations())
        return pipeline

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        # Deferred: RLlib's TorchRLModule stack loads only when a module is asked for.
        from dve_rllib.models.spec import ActorCriticRLModuleSpec

        # Its build picks the ProcGen or the navigation module (dve_rllib/models/spec.py).
        return ActorCriticRLModuleSpec()

    def dve_model_config(self) -> dict[str, Any]:
        """The DVE options the RLModule reads (model_config key = option name)."""
        return {
            "dve_value_head": self.dve_value_head,
            "dve_num_heads": self.dve_num_heads,
            "dve_mu_input": self.dve_mu_input,
        }

    # RLlib's hook for config settings that reach the RLModule (rllib_private.py).
    @property
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | self.dve_model_config()
