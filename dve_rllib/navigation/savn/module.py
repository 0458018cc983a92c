"""SAVN's self-adaptive navigation agent as an RLModule: the navigation model + the learned loss.

:class:`SAVNRLModule` is :class:`~dve_rllib.navigation.module.NavigationRLModule`
with SAVN's learned interaction loss
(:class:`~dve_rllib.navigation.savn.adaptation.LearnedLoss`): inside every
episode, after each window of ``savn_window_steps`` steps and at most
``savn_max_inner_steps`` times, it takes one SGD step (``savn_inner_lr``) of
the policy's parameters on the window's learned loss, on the env runners
(per row, :class:`~dve_rllib.navigation.savn.adaptation.EpisodeAdaptations`)
and again, differentiably, in the learner's replay of each whole episode.
How and why: docs/navigation.md ("SAVN and Dynamic SAVN").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from torch import nn
from torch.func import functional_call

from dve_rllib.models.columns import DVEColumns
from dve_rllib.navigation.module import NavigationRLModule
from dve_rllib.navigation.savn.adaptation import (
    EpisodeAdaptation,
    EpisodeAdaptations,
    LearnedLoss,
    inner_step,
    interaction_loss,
)
from dve_rllib.options import SAVN_DEFAULTS

#: The parameters SAVN's inner step leaves alone (name prefixes): the learned loss
#: (SAVN's ``"ll"`` names) and the critic, which the learned loss does not reach.
NOT_ADAPTED = ("_learned_loss.", "_value_head.")


def check_savn_options(options: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """The SAVN options (defaults filled in) or a one-line ValueError naming the bad one."""
    values = {key: options.get(key, default) for key, default in SAVN_DEFAULTS.items()}
    lr = values["savn_inner_lr"]
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr < 0:
        raise ValueError(f"{where}savn_inner_lr = {lr!r}; must be a finite number >= 0")
    for key, low in (("savn_window_steps", 1), ("savn_max_inner_steps", 0)):
        value = values[key]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{where}{key} = {value!r}; must be an integer >= {low}")
    return values


class _Segment(nn.Module):
    """Runs the RLModule's policy over a segment, for ``functional_call`` with other parameters.

    ``functional_call(module, ...)`` calls ``module(...)``, and an RLModule's
    ``forward`` is RLlib's ``forward_train``; this wrapper's forward is the
    plain segment pass instead. Built per call (cheap), never registered in
    the RLModule (that would nest the module in itself).
    """

    def __init__(self, module: nn.Module, segment: Callable[[dict[str, Any]], tuple]):
        super().__init__()
        self.m = module  # the parameters' owner: functional_call swaps "m.<name>"
        self.segment = segment

    def forward(self, batch: dict[str, Any]):
        return self.segment(batch)


class SAVNRLModule(NavigationRLModule):
    """The SAVN model (navigation encoder, LSTM, heads) + SAVN's learned loss and inner steps."""

    @override(NavigationRLModule)
    def setup(self):
        super().setup()
        if self.model_config["values_from_rollout"]:
            raise ValueError(
                "model_config['values_from_rollout'] = True: SAVNRLModule's env runners "
                "compute no values (IMPALA's learner computes them)"
            )
        options = check_savn_options(self.model_config, "model_config: ")
        self._inner_lr = float(options["savn_inner_lr"])
        self._window_steps = int(options["savn_window_steps"])
        self._max_inner_steps = int(options["savn_max_inner_steps"])
        num_actions = int(self.action_space.n)
        self._learned_loss = LearnedLoss(self._window_steps, self._cell_size + num_actions)
        # Env runner side: row (vector-env slot) -> its episode's adaptation.
        self._adaptations = EpisodeAdaptations()

    @override(NavigationRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        state = super().get_initial_state()
        # The episode's step counter: 0 marks a new episode, and its value says
        # when the next window closes.
        state["t"] = np.zeros((1,), dtype=np.float32)
        return state

    # --- the policy over one segment, with any parameters --------------------------

    def _adapted_parameters(self) -> dict[str, nn.Parameter]:
        """The parameters the inner step changes: the encoder's, the LSTM's, the policy head's."""
        return {n: p for n, p in self.named_parameters() if not n.startswith(NOT_ADAPTED)}

    def _segment(self, batch: dict[str, Any]):
        """(features, latent, logits, state_out) of a [B, T] segment with the module's parameters."""
        features, latent, state_out = self._encode(batch)
        state_out["t"] = batch[Columns.STATE_IN]["t"] + latent.shape[1]
        return features, latent, self._logits(latent), state_out

    def run_segment(self, params: Mapping[str, torch.Tensor], batch: dict[str, Any]):
        """:meth:`_segment` with ``params`` (adapted-parameter name -> tensor) in place of the module's."""
        prefixed = {"m." + name: value for name, value in params.items()}
        return functional_call(_Segment(self, self._segment), prefixed, (batch,))

    def inner_step(
        self,
        params: Mapping[str, torch.Tensor],
        latent: torch.Tensor,
        logits: torch.Tensor,
        *,
        create_graph: bool,
    ) -> dict[str, torch.Tensor]:
        """SAVN's inner step on one window's outputs ([W, H] latents, [W, A] logits)."""
        loss = interaction_loss(self._learned_loss, latent, torch.softmax(logits, dim=-1))
        return inner_step(loss, params, self._inner_lr, create_graph=create_graph)

    # --- env runners ---------------------------------------------------------------

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        return self._act(batch)

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        # SAVN adapts at test time too (its savn_val runner), without the meta-gradient.
        return self._act(batch)

    def _act(self, batch: dict[str, Any]) -> dict[str, Any]:
        """One step of every row, each with its episode's parameters (inner step when a window closes)."""
        state_in = batch[Columns.STATE_IN]
        steps = state_in["t"].reshape(-1).tolist()
        logits, state_outs = [], []
        for row, t in enumerate(int(t) for t in steps):
            adaptation = self._adaptation_of(row, t)
            if len(adaptation.window) == self._window_steps:
                # The window closed and the episode goes on: adapt (SAVN: after
                # run_episode's num_steps, if not done and under gradient_limit;
                # windows fill only while inner steps are left).
                with torch.enable_grad():
                    latent = torch.stack([h for h, _ in adaptation.window])
                    step_logits = torch.stack([lg for _, lg in adaptation.window])
                    new = self.inner_step(
                        adaptation.params, latent, step_logits, create_graph=False
                    )
                adaptation.adapted(new)
            # Only steps inside a window that may close need a graph (with
            # savn_inner_lr 0 an inner step changes nothing: none is taken).
            needs_graph = t < self._window_steps * self._max_inner_steps and self._inner_lr > 0
            row_state = adaptation.state
            if row_state is None:
                row_state = {k: v[row : row + 1] for k, v in state_in.items()}
            row_batch = {
                Columns.OBS: {k: v[row : row + 1] for k, v in batch[Columns.OBS].items()},
                Columns.STATE_IN: row_state,
            }
            with torch.enable_grad() if needs_graph else torch.no_grad():
                _, latent, row_logits, state_out = self.run_segment(adaptation.params, row_batch)
            if needs_graph:
                adaptation.window.append((latent[0, -1], row_logits[0, -1]))
                adaptation.state = state_out
            adaptation.next_t = t + 1
            logits.append(row_logits.detach())
            state_outs.append({k: v.detach() for k, v in state_out.items()})
        self._adaptations.keep_rows(len(steps))
        return {
            Columns.ACTION_DIST_INPUTS: torch.cat(logits),
            Columns.STATE_OUT: {k: torch.cat([s[k] for s in state_outs]) for k in state_outs[0]},
        }

    def _adaptation_of(self, row: int, t: int) -> EpisodeAdaptation:
        if t == 0:
            # A new episode starts with a copy of the current weights (SAVN's get_params).
            return self._adaptations.start(row, self._adapted_parameters())
        return self._adaptations.at(row, t)

    # --- learner ---------------------------------------------------------------------

    @override(NavigationRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        """Each row (one whole episode) replayed with the parameters in force at each step."""
        obs = batch[Columns.OBS]
        state_in = batch[Columns.STATE_IN]
        num_rows, seq_len = obs["target"].shape[:2]
        starts = state_in["t"].reshape(-1)
        if bool((starts != 0).any()):
            raise ValueError(
                "SAVN's learner replays each episode from its start, but a train-batch row "
                f"starts at episode step {int(starts.max())}: sample with batch_mode "
                "'complete_episodes' (SAVNConfig's default) and set model_config max_seq_len "
                "above the longest episode (the env's step limit + 1)"
            )
        lengths = batch.get(Columns.SEQ_LENS)
        lengths = [seq_len] * num_rows if lengths is None else [int(n) for n in lengths]
        mask = batch.get(Columns.LOSS_MASK)
        # Steps the env runner acted on (IMPALA's appended bootstrap step has mask False).
        acted = lengths if mask is None else [int(n) for n in mask.sum(dim=1)]

        # Under no_grad (an evaluation of the train forward) the inner steps
        # still need autograd, but no graph for a meta-gradient.
        meta_gradient = torch.is_grad_enabled()
        was_training = self.training
        self.eval()  # no dropout: the replay must rebuild the runner's windows exactly
        try:
            with torch.enable_grad():
                rows = [
                    self._replay(
                        {k: v[row : row + 1, : lengths[row]] for k, v in obs.items()},
                        {k: v[row : row + 1] for k, v in state_in.items()},
                        acted[row],
                        meta_gradient,
                    )
                    for row in range(num_rows)
                ]
        finally:
            if was_training:
                self.train()
        if not meta_gradient:
            rows = [tuple(x.detach() for x in r) for r in rows]
        features, latent, logits = (
            torch.cat([_pad_time(r[i], seq_len) for r in rows]) for i in range(3)
        )
        embeddings = {"features": features, "latent": latent}
        _, alpha, mu = self._critic(embeddings)
        return {
            Columns.ACTION_DIST_INPUTS: logits,
            Columns.EMBEDDINGS: embeddings,
            DVEColumns.ALPHA: alpha,
            DVEColumns.MU: mu,
        }

    def _replay(
        self,
        obs: dict[str, torch.Tensor],
        state: dict[str, torch.Tensor],
        acted: int,
        meta_gradient: bool = True,
    ):
        """One episode ([1, L] obs from its start): its segments, with differentiable inner steps."""
        length = obs["target"].shape[1]
        # The module's own parameters: the meta-gradient reaches them through every step.
        params = self._adapted_parameters()
        pieces: list[tuple[torch.Tensor, ...]] = []
        start, num_inner = 0, 0
        while start < length:
            # With savn_inner_lr 0 the steps are still taken (and change nothing),
            # so that the meta-gradient's path is the one tested against DVEIMPALA.
            adapting = num_inner < self._max_inner_steps
            end = min((num_inner + 1) * self._window_steps, length) if adapting else length
            segment = {
                Columns.OBS: {k: v[:, start:end] for k, v in obs.items()},
                Columns.STATE_IN: state,
            }
            features, latent, logits, state = self.run_segment(params, segment)
            pieces.append((features, latent, logits))
            if adapting and end == (num_inner + 1) * self._window_steps and end < acted:
                params = self.inner_step(params, latent[0], logits[0], create_graph=meta_gradient)
                num_inner += 1
            elif adapting:
                num_inner = self._max_inner_steps  # the episode ended inside the window
            start = end
        return tuple(torch.cat([p[i] for p in pieces], dim=1) for i in range(3))


def _pad_time(x: torch.Tensor, length: int) -> torch.Tensor:
    """[1, L, ...] zero-padded to [1, length, ...]."""
    if x.shape[1] == length:
        return x
    pad = x.new_zeros(x.shape[0], length - x.shape[1], *x.shape[2:])
    return torch.cat([x, pad], dim=1)
