"""The paper's variants (PPO, DVE, Sparse DVE), its game classes and its constants.

Data and small functions, read by the tuned-example generator, the testbed study
and ``rllib results``. Plain Python: no Ray, no torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from dve_rllib.options import DVE_DEFAULTS, SCHEDULES

# Game classes (paper sec. 6): class 1 applies L_CC from the start, class 2
# only after a DVE pre-training phase (its explored state space saturates late).
CLASS_1_GAMES = ("coinrun", "caveflyer", "climber", "jumper")
CLASS_2_GAMES = ("plunder", "dodgeball", "fruitbot", "starpilot")
PAPER_GAMES = CLASS_1_GAMES + CLASS_2_GAMES

#: 4 workers x 50M env steps each.
PAPER_TOTAL_ENV_STEPS = 200_000_000
#: Class-2 pre-training, "50M timesteps (per worker)", read as env steps over all
#: workers (README.md, "Tuned examples").
CLASS_2_PRETRAIN_ENV_STEPS = 50_000_000
#: Class 1's L_CC trigger at the paper's scale: the plateau rule over 5M-step
#: windows of the mean episode length (3 flat iterations in a row), and not
#: before 10M env steps (5% of the run) of DVE.
CLASS_1_PLATEAU: dict[str, Any] = {
    "dve_cc_schedule": "plateau",
    "dve_plateau_window_env_steps": 5_000_000,
    "dve_plateau_min_growth": 0.05,
    "dve_plateau_patience": 3,
    "dve_plateau_min_env_steps": 10_000_000,
}
#: N_b of the tuned examples (the paper: 2-5 for ProcGen; choose per game with AIC).
PAPER_NUM_HEADS = DVE_DEFAULTS["dve_num_heads"]
#: L_CC's weights (the paper's; also the configs' defaults).
PAPER_K1 = DVE_DEFAULTS["dve_k1"]
PAPER_K2 = DVE_DEFAULTS["dve_k2"]


#: Cobbe et al. (2019)'s PPO, as train-procgen runs OpenAI baselines' ppo2, in
#: DVEPPOConfig keys. The paper trains all three variants with it.
PAPER_PPO: dict[str, Any] = {
    "lr": 5.0e-4,  # constant: ppo2 turns a float learning rate into a constant schedule
    "gamma": 0.999,
    "lambda": 0.95,
    "entropy_coeff": 0.01,
    "clip_param": 0.2,
    "num_epochs": 3,
    "grad_clip": 0.5,
    "grad_clip_by": "global_norm",
    # ppo2's value loss is 0.5 * mean(max(...)) weighted by vf_coef 0.5.
    "vf_loss_coeff": 0.25,
    "use_kl_loss": False,  # ppo2 has no KL penalty; RLlib's PPO adds one by default
    "value_clipping": "ppo2",
    "advantage_normalization": "minibatch",
    "adam_epsilon": 1.0e-5,
    "reward_normalization": True,
    "reward_clip": 10.0,
}
#: SAVN's A3C (Wortsman et al. 2019; the paper's navigation baseline) where it
#: maps onto DVEIMPALAConfig keys (docs/navigation.md, "DVEIMPALA").
SAVN_A3C: dict[str, Any] = {
    "lr": 1.0e-4,
    "gamma": 0.99,
    "entropy_coeff": 0.01,
    "vf_loss_coeff": 0.5,
}
#: SAVN's asynchronous workers, one env runner each, and its steps per update.
SAVN_WORKERS, SAVN_STEPS_PER_UPDATE = 12, 50
#: SAVN's LSTM.
SAVN_LSTM_CELL_SIZE = 512
#: The paper trains for 5M episodes; at SAVN's <= 30 steps per training
#: episode that is at most 150M env steps (the stop condition below).
SAVN_TRAINING_EPISODES = 5_000_000

#: ppo2's nminibatches: each epoch splits the train batch into 8 minibatches.
PAPER_MINIBATCHES = 8
#: Envs x steps per update of each of the paper's 4 workers.
PAPER_ENVS_PER_WORKER, PAPER_ROLLOUT_STEPS = 64, 256


@dataclasses.dataclass(frozen=True)
class Variant:
    """One column of Table 1: its slug (file names, JSON), label and ``.dve()`` options."""

    slug: str
    label: str
    description: str
    uses_dve_head: bool
    uses_cc_loss: bool


VARIANTS: dict[str, Variant] = {
    v.slug: v
    for v in (
        Variant("ppo", "PPO", "IMPALA CNN-LSTM PPO baseline (scalar critic)", False, False),
        Variant("dve", "DVE", "DVE critic without L_CC", True, False),
        Variant("sparse_dve", "Sparse DVE", "DVE critic + L_CC", True, True),
    )
}
VARIANT_SLUGS = tuple(VARIANTS)
VARIANT_LABELS = tuple(v.label for v in VARIANTS.values())


def game_class(game: str) -> int | None:
    """1 or 2 for the paper's game classes, None for the other ProcGen games."""
    return 1 if game in CLASS_1_GAMES else 2 if game in CLASS_2_GAMES else None


def class_cc_schedule(game: str | None) -> dict[str, Any]:
    """The L_CC schedule of Sparse DVE for a game, as ``.dve()`` options (``dve_cc_*``).

    Class 2 waits for the DVE pre-training phase (the paper's fixed step
    count); class 1, any other game and ``None`` wait for the plateau of the
    mean episode length (why: docs/ppo2.md, "The L_CC schedule of class-1 games").
    """
    if game is not None and game_class(game) == 2:
        return {
            "dve_cc_schedule": "after",
            "dve_cc_after_env_steps": CLASS_2_PRETRAIN_ENV_STEPS,
        }
    return dict(CLASS_1_PLATEAU)


def dve_options(
    variant: str,
    *,
    game: str | None = None,
    dve_num_heads: int = PAPER_NUM_HEADS,
    schedule: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The DVE options of a variant: ``.dve(...)`` arguments, also the YAML keys.

    ``schedule`` (the ``dve_cc_*``/``dve_plateau_*`` options) replaces the
    game's class schedule for Sparse DVE, e.g. ``{"dve_cc_schedule": "after",
    "dve_cc_after_env_steps": 20_000}``.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; allowed: {list(VARIANTS)}")
    spec = VARIANTS[variant]
    if not spec.uses_dve_head:
        return {"dve_value_head": "scalar", "dve_cc_schedule": "off"}
    options: dict[str, Any] = {"dve_value_head": "dve", "dve_num_heads": dve_num_heads}
    if not spec.uses_cc_loss:
        return options | {"dve_cc_schedule": "off"}
    chosen = dict(schedule) if schedule is not None else class_cc_schedule(game)
    return options | {"dve_k1": PAPER_K1, "dve_k2": PAPER_K2} | chosen


def variant_of(config: Mapping[str, Any]) -> str | None:
    """The variant slug of a flat DVEPPO config (``params.json``), or None if it is none.

    The inverse of :func:`dve_options` on the keys that tell the variants
    apart: a scalar head is PPO; a DVE head is DVE with L_CC off and Sparse
    DVE with a schedule that switches L_CC on.
    """
    head = config.get("dve_value_head")
    schedule = config.get("dve_cc_schedule", "off")
    if head == "scalar":
        return "ppo"
    if head == "dve" and schedule == "off":
        return "dve"
    if head == "dve" and schedule in SCHEDULES and schedule != "off":
        return "sparse_dve"
    return None
