"""SAVNConfig and SAVN: the self-adaptive navigation agent (Wortsman et al. 2019) on DVEIMPALA.

DVEIMPALA with ``SAVNRLModule``, whose policy takes SGD steps on a learned
loss inside every episode (``.savn(...)``: SAVN's ``inner_lr``,
``num_steps`` and ``gradient_limit``); the learner differentiates through
them. SAVNConfig samples complete episodes. How it differs from SAVN's A3C
is in docs/navigation.md.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.algorithm_config import NotProvided
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.config_checks import check_owned_model_keys
from dve_rllib.algorithms.dve_impala import DVEIMPALA, DVEIMPALAConfig
from dve_rllib.navigation.savn.module import SAVNRLModule, check_savn_options
from dve_rllib.options import SAVN_DEFAULTS


class SAVNConfig(DVEIMPALAConfig):
    """DVEIMPALAConfig with SAVN's module and its adaptation options (``.savn(...)``)."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or SAVN)
        self.savn_inner_lr = SAVN_DEFAULTS["savn_inner_lr"]
        self.savn_window_steps = SAVN_DEFAULTS["savn_window_steps"]
        self.savn_max_inner_steps = SAVN_DEFAULTS["savn_max_inner_steps"]
        # The learner replays each episode from its start (see the module).
        self.batch_mode = "complete_episodes"

    def savn(
        self,
        *,
        savn_inner_lr: float | None = NotProvided,
        savn_window_steps: int | None = NotProvided,
        savn_max_inner_steps: int | None = NotProvided,
    ):
        """Sets SAVN's adaptation (defaults in :data:`dve_rllib.options.SAVN_DEFAULTS`).

        Args:
            savn_inner_lr: the inner SGD step's learning rate (SAVN's
                ``inner_lr``, 1e-4); 0 gives DVEIMPALA's agent.
            savn_window_steps: steps per window of the learned loss (SAVN's
                ``num_steps``, 6); the learned loss's input channels.
            savn_max_inner_steps: inner steps per episode at most (SAVN's
                ``gradient_limit``, 4); 0 gives DVEIMPALA's agent.
        """
        if savn_inner_lr is not NotProvided:
            self.savn_inner_lr = savn_inner_lr
        if savn_window_steps is not NotProvided:
            self.savn_window_steps = savn_window_steps
        if savn_max_inner_steps is not NotProvided:
            self.savn_max_inner_steps = savn_max_inner_steps
        return self

    @override(DVEIMPALAConfig)
    def validate(self) -> None:
        super().validate()
        check_savn_options(self.savn_model_config())
        if self.batch_mode != "complete_episodes":
            raise ValueError(
                f"batch_mode = {self.batch_mode!r}; SAVN needs 'complete_episodes' (its "
                "learner replays every episode from its start)"
            )
        check_owned_model_keys(self, self.savn_model_config(), setter=".savn")

    @override(DVEIMPALAConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        return RLModuleSpec(module_class=SAVNRLModule)

    def savn_model_config(self) -> dict[str, Any]:
        """The SAVN options the RLModule reads (model_config key = option name)."""
        return {key: getattr(self, key) for key in SAVN_DEFAULTS}

    @property
    def _model_config_auto_includes(self) -> dict[str, Any]:
        return super()._model_config_auto_includes | self.savn_model_config()


class SAVN(DVEIMPALA):
    """DVEIMPALA whose module adapts inside each episode (SAVN), with the meta-gradient."""

    @classmethod
    @override(DVEIMPALA)
    def get_default_config(cls) -> SAVNConfig:
        return SAVNConfig()
