"""The DVE critic head (paper sec. 4.1), plain torch, no RLlib.

DVE:  V(s_t, M) = sum_i alpha_i(s_t, tau_{t-}) * mu_i(s_t),   alpha = softmax(.)

- mu: one FC layer with N_b outputs (the value hypotheses);
- alpha: one FC layer + softmax over N_b, on the LSTM output (state + trajectory).

The scalar critic of the CNN-LSTM PPO baseline is the special case N_b = 1 on
the LSTM output, so both critics share this one class.
"""

from __future__ import annotations

import torch
from torch import nn


class DVEValueHead(nn.Module):
    """N_b value hypotheses mu_i and a softmax attention alpha over them.

    With ``num_heads == 1`` there is no attention layer (softmax over one entry
    is identically 1), so the head is exactly a scalar FC critic on
    ``mu_features``: same parameters, same outputs, same gradients.
    """

    def __init__(self, mu_in_dim: int, alpha_in_dim: int, num_heads: int):
        super().__init__()
        if num_heads < 1:
            raise ValueError(f"num_heads (N_b) must be >= 1, got {num_heads}")
        self.num_heads = num_heads
        self.mu = nn.Linear(mu_in_dim, num_heads)
        self.alpha_logits = nn.Linear(alpha_in_dim, num_heads) if num_heads > 1 else None

    def forward(
        self, mu_features: torch.Tensor, alpha_features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (V [...], alpha [..., N_b], mu [..., N_b])."""
        mu = self.mu(mu_features)
        if self.alpha_logits is None:
            return mu.squeeze(-1), torch.ones_like(mu), mu
        alpha = torch.softmax(self.alpha_logits(alpha_features), dim=-1)
        return (alpha * mu).sum(dim=-1), alpha, mu
