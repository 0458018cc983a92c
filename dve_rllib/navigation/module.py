"""The navigation RLModule: SAVN's model (Wortsman et al. 2019), run step by step.

:class:`NavigationEncoder` is SAVN's observation embedding (with the policy's
previous action probabilities); :class:`NavigationRLModule` runs it, the LSTM
and the policy head one step at a time, the probabilities fed back through
the recurrent state ``prev_probs``. Design and costs: docs/navigation.md
("The model"), docs/model.md ("The model").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from torch import nn

from dve_rllib.models.actor_critic import ActorCriticRLModule
from dve_rllib.models.encoders import FrameFeatureMap
from dve_rllib.models.precision import COMPUTE_DTYPES


class NavigationEncoder(nn.Module):
    """SAVN's observation embedding (Wortsman et al. 2019, ``models/basemodel.py``).

    Observations: a Dict with ``"visual"`` and ``"target"`` (NavigationEnv's;
    its ``"previous_action"`` is not read, see below):

    - ``"visual"`` float (C, h, w), SAVN's ResNet-18 features (512, 7, 7):
      1x1 conv C -> ``embed_dim`` + ReLU + dropout;
    - ``"visual"`` uint8 frames (H, W, 3) (MiniWorld, AI2-THOR): the IMPALA
      CNN's conv sequences (``frame_channels``) + ReLU, average-pooled to 7x7,
      then the same 1x1 conv;
    - ``"target"`` (GloVe, 300): linear -> ``embed_dim`` + ReLU;
    - the previous action probabilities (``num_actions``) -> linear ->
      ``action_embed_dim`` + ReLU.

    The two embeddings are tiled over the grid and concatenated with the
    visual map (64 + 64 + 10 = 138 channels), then 1x1 conv -> ``embed_dim``
    + ReLU + dropout, flattened: ``out_dim`` = 64 * 7 * 7 = 3136, the LSTM input.

    The action probabilities are the policy's own distribution at the previous
    step (SAVN's ``last_action_probs``, zeros at an episode's start), which the
    RLModule carries in its recurrent state; so the embedding is split in two
    for the RLModule's time loop: :meth:`observation_part` (everything that
    depends on the observation only: run once, batched, on the valid steps)
    and :meth:`action_part` (per step, given the probabilities).
    ``forward(obs, action_probs)`` is the two together.

    The split is exact: a tiled (spatially constant) input to a 1x1 conv adds
    a per-channel constant, so ``pointwise(cat(x, tile(g), tile(a)))`` equals
    ``conv(x; W_x) + W_g g + W_a a + b``. ``self.pointwise`` keeps SAVN's
    138-channel weight, read in slices.
    """

    def __init__(
        self,
        observation_space,
        num_actions: int,
        embed_dim: int = 64,
        action_embed_dim: int = 10,
        dropout: float = 0.25,
        frame_channels: Sequence[int] = (16, 32, 32),
        frame_compute_dtype: str = "auto",
        frame_grid: tuple[int, int] = (7, 7),
    ):
        super().__init__()
        spaces = getattr(observation_space, "spaces", None)
        if spaces is None or "visual" not in spaces or "target" not in spaces:
            raise ValueError(
                "NavigationEncoder needs a Dict observation space with keys 'visual' and "
                f"'target' (NavigationEnv's), got {observation_space}"
            )
        visual, target = spaces["visual"], spaces["target"]
        visual_shape = tuple(visual.shape)
        if len(tuple(target.shape)) != 1:
            raise ValueError(f"'target' must be a vector (GloVe), got shape {target.shape}")
        if len(visual_shape) != 3:
            raise ValueError(
                "'visual' must be features (C, h, w) or uint8 frames (H, W, C), "
                f"got shape {visual_shape}"
            )
        if num_actions < 1 or embed_dim < 1 or action_embed_dim < 1:
            raise ValueError(
                f"num_actions {num_actions}, embed_dim {embed_dim} and action_embed_dim "
                f"{action_embed_dim} must be >= 1"
            )
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout {dropout}: must be in [0, 1)")

        if np.dtype(visual.dtype) == np.uint8:
            self.frames = FrameFeatureMap(
                visual_shape, frame_channels, frame_grid, frame_compute_dtype
            )
            map_channels, self.grid = self.frames.out_channels, tuple(frame_grid)
        else:
            self.frames = None
            map_channels, self.grid = visual_shape[0], visual_shape[1:]
        self.num_actions = int(num_actions)
        self.embed_dim = int(embed_dim)
        self.conv1 = nn.Conv2d(map_channels, embed_dim, kernel_size=1)
        self.embed_glove = nn.Linear(int(target.shape[0]), embed_dim)
        self.embed_action = nn.Linear(num_actions, action_embed_dim)
        self.pointwise = nn.Conv2d(2 * embed_dim + action_embed_dim, embed_dim, kernel_size=1)
        self.dropout = nn.Dropout(p=dropout)
        self.out_dim = embed_dim * self.grid[0] * self.grid[1]

    def observation_part(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """[N, embed_dim, *grid]: the pointwise conv's pre-activation, without the action term."""
        visual = obs["visual"]
        if self.frames is not None:
            visual = self.frames(visual)
        x = self.dropout(torch.relu(self.conv1(visual.to(torch.float32))))
        glove = torch.relu(self.embed_glove(obs["target"].to(torch.float32)))
        weight = self.pointwise.weight.flatten(1)  # [embed_dim, 138]
        e = self.embed_dim
        pre = nn.functional.conv2d(x, self.pointwise.weight[:, :e], self.pointwise.bias)
        return pre + (glove @ weight[:, e : 2 * e].T)[:, :, None, None]

    def action_part(self, pre: torch.Tensor, action_probs: torch.Tensor) -> torch.Tensor:
        """[N, out_dim]: adds the tiled action embedding, ReLU, dropout, flatten."""
        action = torch.relu(self.embed_action(action_probs.to(torch.float32)))
        weight = self.pointwise.weight.flatten(1)
        x = torch.relu(pre + (action @ weight[:, 2 * self.embed_dim :].T)[:, :, None, None])
        return torch.flatten(self.dropout(x), start_dim=1)

    def forward(self, obs: dict[str, torch.Tensor], action_probs: torch.Tensor) -> torch.Tensor:
        return self.action_part(self.observation_part(obs), action_probs)


class NavigationRLModule(ActorCriticRLModule):
    """SAVN's model: :class:`NavigationEncoder` -> LSTM -> heads, one step at a time.

    State: ``{"h", "c", "prev_probs"}``, ``prev_probs`` zeros at an episode's
    start (SAVN's ``last_action_probs``) and softmax(logits) in STATE_OUT.
    The protected API for subclasses (SAVN's module): :meth:`_encode` (the
    step loop, with the module's parameters or, under
    ``torch.func.functional_call``, any others), :meth:`_logits`,
    :attr:`_cell_size`.
    """

    MODEL_CONFIG = {
        # The frame CNN's conv sequences (the ProcGen model's, without its linear layer).
        "cnn_channels": (16, 32, 32),
        "cnn_compute_dtype": "auto",
        "nav_embed_dim": 64,
        "nav_action_embed_dim": 10,
        "nav_dropout": 0.25,
    }
    MODEL_CONFIG_CHOICES = {"cnn_compute_dtype": COMPUTE_DTYPES}

    @classmethod
    @override(ActorCriticRLModule)
    def _check_model_config(cls, cfg: dict[str, Any]) -> None:
        for key in ("nav_embed_dim", "nav_action_embed_dim"):
            if int(cfg[key]) < 1:
                raise ValueError(f"model_config[{key!r}] = {cfg[key]}; must be >= 1")
        if not 0.0 <= float(cfg["nav_dropout"]) < 1.0:
            raise ValueError(
                f"model_config['nav_dropout'] = {cfg['nav_dropout']}; must be in [0, 1)"
            )
        if cfg["encoder"] not in ("auto", "navigation"):
            raise ValueError(
                f"model_config['encoder'] = {cfg['encoder']!r}: NavigationRLModule is the "
                "'navigation' encoder (SAVN's model); use 'auto' or 'navigation'"
            )
        if not cfg["use_lstm"]:
            raise ValueError(
                "model_config['use_lstm'] = False: the navigation encoder (SAVN's model) "
                "needs use_lstm=True (its previous action probabilities travel in the "
                "LSTM state)"
            )

    @override(ActorCriticRLModule)
    def _build_network(self, cfg: dict[str, Any]) -> tuple[int, int]:
        self._encoder = NavigationEncoder(
            self.observation_space,
            num_actions=int(self.action_space.n),
            embed_dim=int(cfg["nav_embed_dim"]),
            action_embed_dim=int(cfg["nav_action_embed_dim"]),
            dropout=float(cfg["nav_dropout"]),
            frame_channels=cfg["cnn_channels"],
            frame_compute_dtype=cfg["cnn_compute_dtype"],
        )
        cell_size = int(cfg["lstm_cell_size"])
        self._lstm = nn.LSTM(self._encoder.out_dim, cell_size, batch_first=True)
        return self._encoder.out_dim, cell_size

    @property
    def _cell_size(self) -> int:
        """The LSTM's cells: the width of the latent ``h`` (SAVN's 512)."""
        return self._latent_dim

    @override(ActorCriticRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        state = super().get_initial_state()
        # SAVN's last_action_probs at an episode's start: no action yet.
        state["prev_probs"] = np.zeros((int(self.action_space.n),), dtype=np.float32)
        return state

    @override(ActorCriticRLModule)
    def _encode(self, batch: dict[str, Any]):
        """SAVN's step: obs + previous action probabilities -> LSTM, the probabilities fed back.

        Observations: a dict of [B, T, ...] tensors. The observation terms of
        the embedding (the 1x1 convs, the frame CNN: the costly part) run once
        over the valid steps; the action term, the LSTM and the policy head
        run step by step, because step t reads softmax(logits) of step t - 1.
        """
        obs = batch[Columns.OBS]
        leaves = {key: obs[key] for key in ("visual", "target")}
        batch_size, seq_len = leaves["target"].shape[:2]
        flat = {k: v.reshape(batch_size * seq_len, *v.shape[2:]) for k, v in leaves.items()}
        valid = self._valid_steps(batch, batch_size, seq_len, leaves["target"].device)
        if valid is None:
            flat_pre = self._encoder.observation_part(flat)
        else:
            flat_valid = valid.reshape(-1)
            valid_pre = self._encoder.observation_part({k: v[flat_valid] for k, v in flat.items()})
            flat_pre = valid_pre.new_zeros(batch_size * seq_len, *valid_pre.shape[1:])
            flat_pre[flat_valid] = valid_pre
        pre = flat_pre.reshape(batch_size, seq_len, *flat_pre.shape[1:])

        state_in = batch[Columns.STATE_IN]
        h, c, probs = state_in["h"], state_in["c"], state_in["prev_probs"]
        # Rows by length, longest first, so the rows still inside their
        # sequence at step t are the first active[t]: the recurrent loop runs
        # on valid steps only (most slots of a learner batch are padding).
        if valid is None:
            order, active = None, [batch_size] * seq_len
        else:
            order = torch.argsort(valid.sum(1), descending=True, stable=True)
            pre, h, c, probs = pre[order], h[order], c[order], probs[order]
            active = valid.sum(0).tolist()
        lstm = self._lstm
        weights = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        features, latents = [], []
        steps = sum(1 for n in active if n > 0)  # the longest row's length
        for t in range(steps):
            n = int(active[t])
            step_features = self._encoder.action_part(pre[:n, t], probs[:n])
            # The LSTM's own weights through the plain cell, not nn.LSTM on a
            # 1-step sequence: same numbers, faster (docs/navigation.md).
            h_n, c_n = torch.lstm_cell(step_features, (h[:n], c[:n]), *weights)
            probs_n = torch.softmax(self._logits(h_n), dim=-1)
            # Rows past their end keep the state of their last valid step.
            h, c, probs = (
                _rows_replaced(x, x_n) for x, x_n in ((h, h_n), (c, c_n), (probs, probs_n))
            )
            features.append(_zero_rows_to(step_features, batch_size))
            latents.append(_zero_rows_to(h_n, batch_size))
        # [B, T, ...], zeros after the longest row's end.
        features, latents = (
            nn.functional.pad(torch.stack(x, 1), (0, 0, 0, seq_len - steps))
            for x in (features, latents)
        )
        state_out = {"h": h, "c": c, "prev_probs": probs}
        if order is not None:
            inverse = torch.argsort(order)
            features, latents = features[inverse], latents[inverse]
            state_out = {k: v[inverse] for k, v in state_out.items()}
        return features, latents, state_out


def _rows_replaced(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """``x`` with its first len(first) rows replaced by ``first`` (out of place, for autograd)."""
    return first if len(first) == len(x) else torch.cat([first, x[len(first) :]])


def _zero_rows_to(x: torch.Tensor, num_rows: int) -> torch.Tensor:
    """``x`` [n, ...] padded with zero rows to [num_rows, ...]."""
    if len(x) == num_rows:
        return x
    return torch.cat([x, x.new_zeros(num_rows - len(x), *x.shape[1:])])
