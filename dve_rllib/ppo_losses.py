"""ppo2's value clipping, advantage normalisation and clipped surrogate (plain torch).

Where OpenAI baselines' ppo2 and RLlib's PPO differ: docs/ppo2.md. Every function
is elementwise over any batch shape; masks are bool tensors of the same shape
marking the valid (unpadded) steps.
"""

from __future__ import annotations

import torch

# The choices are defined with the other options; re-exported for the loss's readers.
from dve_rllib.options import ADVANTAGE_NORMALIZATION, VALUE_CLIPPING

__all__ = [
    "ADVANTAGE_NORMALIZATION",
    "VALUE_CLIPPING",
    "clipped_surrogate",
    "normalize_advantages",
    "value_loss",
]


def value_loss(
    values: torch.Tensor,
    targets: torch.Tensor,
    *,
    mode: str,
    clip: float,
    old_values: torch.Tensor | None = None,
) -> torch.Tensor:
    """The per-step value loss (not yet averaged or weighted).

    Args:
        values: V(s_t) of the current critic (for DVE: sum_i alpha_i mu_i).
        targets: the value targets R_t (GAE lambda-returns).
        mode: "ppo2": max((V - R)^2, (V_old + clip(V - V_old, -clip, clip) - R)^2),
            with ``clip`` PPO's clip_param; "rllib": clamp((V - R)^2, 0, clip),
            with ``clip`` RLlib's vf_clip_param; "none": (V - R)^2.
        clip: the clip range of the mode (unused for "none").
        old_values: V_old, the rollout's value predictions (required for "ppo2").
    """
    squared_error = (values - targets).square()
    if mode == "none":
        return squared_error
    if mode == "rllib":
        return squared_error.clamp(0.0, clip)
    if mode == "ppo2":
        if old_values is None:
            raise ValueError("value_clipping 'ppo2' needs the rollout's value predictions V_old")
        clipped = old_values + (values - old_values).clamp(-clip, clip)
        return torch.maximum(squared_error, (clipped - targets).square())
    raise ValueError(f"value_clipping = {mode!r}; allowed: {list(VALUE_CLIPPING)}")


def normalize_advantages(
    advantages: torch.Tensor, mask: torch.Tensor | None = None, eps: float = 1e-8
) -> torch.Tensor:
    """(A - mean) / (std + eps) over the valid steps, as ppo2 does per minibatch.

    The std is the population std (numpy's default, which ppo2 uses). Padded
    steps keep a finite value (the same affine map) and are masked out by the
    loss anyway; with fewer than two valid steps the advantages are only centred.
    """
    if mask is None:
        mask = torch.ones_like(advantages, dtype=torch.bool)
    valid = advantages[mask]
    if valid.numel() == 0:
        return advantages
    mean = valid.mean()
    std = valid.std(correction=0) if valid.numel() > 1 else valid.new_zeros(())
    return (advantages - mean) / (std + eps)


def clipped_surrogate(
    advantages: torch.Tensor, logp_ratio: torch.Tensor, clip_param: float
) -> torch.Tensor:
    """PPO's clipped surrogate objective per step: min(A r, A clip(r, 1 - eps, 1 + eps))."""
    return torch.minimum(
        advantages * logp_ratio,
        advantages * logp_ratio.clamp(1.0 - clip_param, 1.0 + clip_param),
    )
