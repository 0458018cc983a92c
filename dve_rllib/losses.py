"""Confusion, contribution and the confusion-contribution loss L_CC (paper sec. 4.2), plain torch.

``alpha`` is the attention, ``[B, T, N_b]`` (softmax over the last axis); ``mask``,
``[B, T]`` bool, marks the valid steps of each row (one trajectory segment of a
zero-padded recurrent batch). docs/model.md gives the formulas.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "confusion",
    "log_confusion",
    "contribution",
    "confusion_contribution_loss",
    "head_usage",
]


def log_confusion(alpha: torch.Tensor) -> torch.Tensor:
    """log delta = -log(N_b) - log(sum_i alpha_i^2), shape ``alpha.shape[:-1]``.

    Finite for any softmax output (``sum_i alpha_i^2 >= 1/N_b``), one-hot included.
    """
    num_heads = alpha.shape[-1]
    return -math.log(num_heads) - torch.log(alpha.square().sum(dim=-1))


def confusion(alpha: torch.Tensor) -> torch.Tensor:
    """Confusion delta = 1 / (N_b * sum_i alpha_i^2): [B, T, N_b] -> [B, T].

    1 for uniform attention (maximal confusion), 1/N_b for one-hot attention.
    """
    num_heads = alpha.shape[-1]
    return 1.0 / (num_heads * alpha.square().sum(dim=-1))


def _valid_steps_per_row(mask: torch.Tensor) -> torch.Tensor:
    return mask.sum(dim=-1)


def contribution(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Contribution rho_i of each head over each row: [B, T, N_b], [B, T] -> [B, N_b].

    rho_i = (1 / T_b) * sum over the row's valid steps of delta * alpha_i, with
    T_b the row's number of valid steps. A row without valid steps gives 0.
    """
    _check_mask(alpha, mask)
    weights = mask.to(alpha.dtype).unsqueeze(-1)  # [B, T, 1]
    weighted = confusion(alpha).unsqueeze(-1) * alpha * weights  # [B, T, N_b]
    steps = _valid_steps_per_row(mask).to(alpha.dtype).clamp(min=1.0).unsqueeze(-1)
    return weighted.sum(dim=1) / steps


def confusion_contribution_loss(
    alpha: torch.Tensor, mask: torch.Tensor, k1: float = 0.1, k2: float = 1.0
) -> torch.Tensor:
    """L_CC = k1 * mean_valid(log delta) + k2 * mean_rows(log sum_i rho_i^2), a scalar.

    The first mean runs over the valid steps, the second over the rows with at
    least one valid step; without any valid step the loss is 0, not NaN.
    """
    _check_mask(alpha, mask)
    mask_f = mask.to(alpha.dtype)
    num_valid = mask_f.sum()
    confusion_term = (log_confusion(alpha) * mask_f).sum() / num_valid.clamp(min=1.0)

    rows_with_steps = _valid_steps_per_row(mask) > 0  # [B]
    rho_sq_sum = contribution(alpha, mask).square().sum(dim=-1)  # [B]
    # Empty rows have rho = 0; log(0) would be -inf with NaN gradients, so they
    # are replaced by 1 (log 1 = 0) before the log and dropped from the mean.
    safe = torch.where(rows_with_steps, rho_sq_sum, torch.ones_like(rho_sq_sum))
    num_rows = rows_with_steps.to(alpha.dtype).sum()
    contribution_term = (torch.log(safe) * rows_with_steps.to(alpha.dtype)).sum() / (
        num_rows.clamp(min=1.0)
    )
    return k1 * confusion_term + k2 * contribution_term


def head_usage(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Share of valid steps at which head i has the largest alpha: -> [N_b], sums to 1."""
    _check_mask(alpha, mask)
    num_heads = alpha.shape[-1]
    winners = alpha.argmax(dim=-1)[mask]
    counts = torch.bincount(winners, minlength=num_heads).to(alpha.dtype)
    return counts / counts.sum().clamp(min=1.0)


def _check_mask(alpha: torch.Tensor, mask: torch.Tensor) -> None:
    if alpha.dim() != 3:
        raise ValueError(f"alpha must have shape [B, T, N_b], got {tuple(alpha.shape)}")
    if mask.shape != alpha.shape[:2]:
        raise ValueError(
            f"mask must have shape [B, T] = {tuple(alpha.shape[:2])}, got {tuple(mask.shape)}"
        )
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor, got dtype {mask.dtype}")
