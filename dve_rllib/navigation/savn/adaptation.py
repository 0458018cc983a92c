"""SAVN's test-time adaptation in plain torch: the learned loss, the inner step, the episode state.

:class:`LearnedLoss` is SAVN's learned interaction loss (allenai/savn
``models/savn.py``, ``models/tcn.py``, with SAVN's parameter names),
:func:`inner_step` one SGD step of explicit parameters on it, and
:class:`EpisodeAdaptations` an env runner's episodes' adaptations (the
parameters in force, the inner steps taken, the open window), one per row.
SAVN's layout and what differs: docs/navigation.md ("SAVN and Dynamic SAVN").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import torch
from torch import nn
from torch.nn import functional as F

ParamDict = dict[str, torch.Tensor]


class _TemporalBlock(nn.Module):
    """SAVN's block: a dilated causal conv (``ll_conv1``), chomped, leaky ReLU.

    ``ll_conv2`` mirrors SAVN's unused second conv (its checkpoints carry it).
    """

    def __init__(self, n_inputs: int, n_outputs: int, kernel_size: int, dilation: int):
        super().__init__()
        self.padding = (kernel_size - 1) * dilation
        self.ll_conv1 = nn.Conv1d(
            n_inputs, n_outputs, kernel_size, padding=self.padding, dilation=dilation
        )
        self.ll_conv2 = nn.Conv1d(
            n_outputs, n_outputs, kernel_size, padding=self.padding, dilation=dilation
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.ll_conv1(x)
        # Chomp: drop the right padding, so that output i reads inputs <= i.
        x = x[:, :, : x.shape[-1] - self.padding]
        return F.leaky_relu(x)


class TemporalConvNet(nn.Module):
    """SAVN's ``TemporalConvNet(num_inputs, num_channels, kernel_size)``: block i has dilation 2**i."""

    def __init__(self, num_inputs: int, num_channels: Sequence[int], kernel_size: int = 2):
        super().__init__()
        self.num_levels = len(num_channels)
        for i, out_channels in enumerate(num_channels):
            in_channels = num_inputs if i == 0 else num_channels[i - 1]
            # SAVN's attribute names (ll_temporal_block0, ...), so its state dict loads.
            setattr(
                self,
                f"ll_temporal_block{i}",
                _TemporalBlock(in_channels, out_channels, kernel_size, dilation=2**i),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i in range(self.num_levels):
            x = getattr(self, f"ll_temporal_block{i}")(x)
        return x


class LearnedLoss(nn.Module):
    """SAVN's learned interaction loss: ||TCN(window)||_2, with SAVN's parameter names.

    Args:
        num_steps: the window's length (SAVN's ``num_steps``, 6): the TCN's
            input channels.
        feature_size: the width of a window row, LSTM cells + actions (518).
    """

    def __init__(self, num_steps: int, feature_size: int):
        super().__init__()
        if num_steps < 1 or feature_size < 1:
            raise ValueError(
                f"LearnedLoss: num_steps {num_steps} and feature_size {feature_size} must be >= 1"
            )
        self.num_steps = int(num_steps)
        self.feature_size = int(feature_size)
        # Unused by SAVN's loss; kept so SAVN's checkpoints load key for key.
        self.ll_key = nn.Linear(feature_size, feature_size)
        self.ll_linear = nn.Linear(feature_size, feature_size)
        self.ll_tc = TemporalConvNet(num_steps, [10, 1], kernel_size=2)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """``windows`` [num_steps, features] or [N, num_steps, features] -> loss [] or [N]."""
        single = windows.dim() == 2
        x = windows.unsqueeze(0) if single else windows
        if tuple(x.shape[1:]) != (self.num_steps, self.feature_size):
            raise ValueError(
                f"LearnedLoss: a window must be [{self.num_steps}, {self.feature_size}] "
                f"(steps, features), got {tuple(windows.shape)}"
            )
        out = self.ll_tc(x).squeeze(1)  # [N, features]: the last block has one channel
        loss = out.pow(2).sum(-1).sqrt()
        return loss[0] if single else loss


def interaction_loss(
    learned_loss: LearnedLoss, hidden: torch.Tensor, action_probs: torch.Tensor
) -> torch.Tensor:
    """The learned loss of one window: rows ``[h_t, probs_t]`` of its steps ([W, H] and [W, A])."""
    return learned_loss(torch.cat([hidden, action_probs], dim=-1))


def sgd_step(
    params: Mapping[str, torch.Tensor], grads: Sequence[torch.Tensor | None], lr: float
) -> ParamDict:
    """``{name: p - lr * g}`` in ``params``' order; a parameter without gradient (None) stays."""
    grads = list(grads)
    if len(grads) != len(params):
        raise ValueError(f"sgd_step: {len(params)} parameters but {len(grads)} gradients")
    return {
        name: p if g is None else p - lr * g
        for (name, p), g in zip(params.items(), grads, strict=True)
    }


def inner_step(
    loss: torch.Tensor, params: Mapping[str, torch.Tensor], lr: float, *, create_graph: bool
) -> ParamDict:
    """One SGD step of ``params`` on ``loss`` (SAVN's inner step), without touching any module.

    ``loss`` must have been computed from ``params`` (e.g. by
    ``torch.func.functional_call(module, params, ...)``). With
    ``create_graph=True`` the new parameters are differentiable functions of
    the old ones and of whatever ``loss`` read (the learned loss's weights):
    the meta-gradient flows through the step. Parameters ``loss`` does not
    reach keep their tensor (SAVN's ``allow_unused``).
    """
    grads = torch.autograd.grad(
        loss, list(params.values()), create_graph=create_graph, allow_unused=True
    )
    return sgd_step(params, grads, lr)


@dataclasses.dataclass
class EpisodeAdaptation:
    """One episode's adaptation on an env runner: the parameters in force and the open window."""

    params: ParamDict
    next_t: int = 0
    num_inner_steps: int = 0
    #: The open window's (latent h_t, logits_t) per step, with their autograd graph.
    window: list[tuple[torch.Tensor, torch.Tensor]] = dataclasses.field(default_factory=list)
    #: The last state_out with its graph, inside a window: the inner gradient
    #: flows back through h, c and prev_probs across the window's steps, as in
    #: SAVN (the state_in RLlib feeds back is the same values without graph).
    state: dict[str, torch.Tensor] | None = None

    def adapted(self, params: Mapping[str, torch.Tensor]) -> None:
        """After an inner step: ``params`` (detached) in force, a new window."""
        self.params = {n: p.detach().requires_grad_() for n, p in params.items()}
        self.num_inner_steps += 1
        self.window, self.state = [], None


class EpisodeAdaptations:
    """Per row of an env runner's batch (one vector-env slot each): its episode's adaptation.

    Rows are the slots in their order, so the rows kept are bounded by
    ``num_envs_per_env_runner``.
    """

    def __init__(self):
        self._rows: dict[int, EpisodeAdaptation] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def start(self, row: int, params: Mapping[str, torch.Tensor]) -> EpisodeAdaptation:
        """A new episode in ``row``, with a copy of ``params`` (SAVN's ``get_params``)."""
        copied = {n: p.detach().clone().requires_grad_() for n, p in params.items()}
        self._rows[row] = EpisodeAdaptation(params=copied)
        return self._rows[row]

    def at(self, row: int, t: int) -> EpisodeAdaptation:
        """``row``'s adaptation, which must have last acted at episode step ``t - 1``."""
        adaptation = self._rows.get(row)
        if adaptation is None or adaptation.next_t != t:
            raise RuntimeError(
                f"SAVNRLModule: row {row} is at episode step {t}, but this module last acted "
                f"there at step {None if adaptation is None else adaptation.next_t - 1}: the "
                "env runner's rows must stay its vector-env slots, one episode each"
            )
        return adaptation

    def keep_rows(self, num_rows: int) -> None:
        """Forgets the rows from ``num_rows`` on: they belong to no vector-env slot any more."""
        for row in [r for r in self._rows if r >= num_rows]:
            del self._rows[row]
