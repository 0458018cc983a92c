"""The actor-critic RLModule: IMPALA CNN (or MLP) -> LSTM -> policy head + critic head.

The critic is a :class:`~dve_rllib.models.value_heads.DVEValueHead`; the
CNN-LSTM PPO baseline is its N_b = 1 case (``value_head="scalar"``).

model_config keys (defaults in :data:`DEFAULT_MODEL_CONFIG`, the paper's):

- ``encoder``: ``"auto"`` (IMPALA CNN for [H, W, C] observations, MLP for
  vectors), ``"impala_cnn"`` or ``"mlp"``.
- ``cnn_channels`` (16, 32, 32), ``cnn_out_dim`` 256, ``mlp_hiddens`` (64, 64).
- ``cnn_compute_dtype``: ``"float32"`` (default) or ``"bfloat16"`` (autocast
  for the CNN only; opt-in, for hardware with native bfloat16).
- ``use_lstm`` True, ``lstm_cell_size`` 256, ``max_seq_len`` 32.
- ``value_head``: ``"scalar"`` or ``"dve"``; ``num_value_heads`` N_b (dve only);
  ``mu_input``: ``"lstm"`` (default) or ``"cnn"``: what the value hypotheses
  mu_i read. The attention alpha always reads the LSTM output (it must see
  the trajectory to infer the scene).

Why ``mu_input="lstm"`` by default: the paper feeds "the output from the LSTM
to both actor and critic" and describes DVE as a change of the critic's last
layer only, so keeping the critic's input makes N_b = 1 exactly the baseline
critic and PPO-vs-DVE comparisons isolate the head. ``"cnn"`` is the literal
reading of mu_i(s_t) as a function of the current frame alone.

Three measured costs shape the forward pass (README, "The model"): ``compute_values``
without embeddings (RLlib's GAE connector calls it on the whole batch) runs
under ``torch.no_grad``; the CNN runs only on the valid steps of a zero-padded
[B, T] batch (``Columns.SEQ_LENS``), not on the padding; and frames travel as
uint8 and are scaled inside the CNN.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, ValueFunctionAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from torch import nn

from dve_rllib.models.columns import DVEColumns
from dve_rllib.models.encoders import COMPUTE_DTYPES, ImpalaCNN, MLPEncoder
from dve_rllib.models.value_heads import DVEValueHead

DEFAULT_MODEL_CONFIG: dict[str, Any] = {
    "encoder": "auto",
    "cnn_channels": (16, 32, 32),
    "cnn_out_dim": 256,
    "cnn_compute_dtype": "float32",
    "mlp_hiddens": (64, 64),
    "use_lstm": True,
    "lstm_cell_size": 256,
    "max_seq_len": 32,
    "value_head": "scalar",
    "num_value_heads": 3,
    "mu_input": "lstm",
}

_CHOICES = {
    "encoder": ("auto", "impala_cnn", "mlp"),
    "value_head": ("scalar", "dve"),
    "mu_input": ("lstm", "cnn"),
    "cnn_compute_dtype": COMPUTE_DTYPES,
}


def resolve_model_config(model_config: dict[str, Any] | None) -> dict[str, Any]:
    """Defaults merged with ``model_config``; raises ValueError on a bad value.

    Keys that RLlib's own DefaultModelConfig adds (e.g. ``vf_share_layers``)
    are kept and ignored, so the module works under any RLlib algorithm config.
    """
    if dataclasses.is_dataclass(model_config):
        model_config = dataclasses.asdict(model_config)
    cfg = {**DEFAULT_MODEL_CONFIG, **(model_config or {})}
    for key, allowed in _CHOICES.items():
        if cfg[key] not in allowed:
            raise ValueError(f"model_config[{key!r}] = {cfg[key]!r}; allowed: {list(allowed)}")
    if int(cfg["num_value_heads"]) < 1:
        raise ValueError(
            f"model_config['num_value_heads'] (N_b) = {cfg['num_value_heads']}; must be >= 1"
        )
    for key in ("lstm_cell_size", "max_seq_len", "cnn_out_dim"):
        if int(cfg[key]) < 1:
            raise ValueError(f"model_config[{key!r}] = {cfg[key]}; must be >= 1")
    return cfg


class ActorCriticRLModule(TorchRLModule, ValueFunctionAPI, InferenceOnlyAPI):
    """Shared encoder (+ LSTM) with a categorical policy head and a (DVE) critic."""

    @override(TorchRLModule)
    def setup(self):
        cfg = resolve_model_config(self.model_config)
        # RLlib's connectors read e.g. model_config["max_seq_len"]: expose the
        # resolved defaults there, not only the keys the user set.
        self.model_config = cfg
        obs_shape = tuple(self.observation_space.shape)
        encoder = cfg["encoder"]
        if encoder == "auto":
            encoder = "impala_cnn" if len(obs_shape) == 3 else "mlp"
        if encoder == "impala_cnn":
            self._encoder = ImpalaCNN(
                obs_shape, cfg["cnn_channels"], int(cfg["cnn_out_dim"]), cfg["cnn_compute_dtype"]
            )
        else:
            if len(obs_shape) != 1:
                raise ValueError(f"the MLP encoder needs vector observations, got {obs_shape}")
            self._encoder = MLPEncoder(obs_shape[0], cfg["mlp_hiddens"])
        features_dim = self._encoder.out_dim

        self._use_lstm = bool(cfg["use_lstm"])
        self._cell_size = int(cfg["lstm_cell_size"])
        if self._use_lstm:
            self._lstm = nn.LSTM(features_dim, self._cell_size, batch_first=True)
            latent_dim = self._cell_size
        else:
            latent_dim = features_dim

        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(
                f"ActorCriticRLModule needs a Discrete action space, got {self.action_space}"
            )
        self._pi = nn.Linear(latent_dim, int(self.action_space.n))

        # Attribute name listed in get_non_inference_attributes(): env runners
        # build this module with inference_only=True and drop the critic.
        if not self.inference_only:
            if cfg["value_head"] == "scalar":
                num_heads, self._mu_input = 1, "lstm"
            else:
                num_heads, self._mu_input = int(cfg["num_value_heads"]), cfg["mu_input"]
            mu_dim = features_dim if self._mu_input == "cnn" else latent_dim
            self._value_head = DVEValueHead(mu_dim, latent_dim, num_heads)

    # --- RLModule API ---------------------------------------------------------------

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        if not self._use_lstm:
            return {}
        zeros = np.zeros((self._cell_size,), dtype=np.float32)
        return {"h": zeros, "c": zeros.copy()}

    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        return ["_value_head"]

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        features, latent, state_out = self._encode(batch)
        out = {Columns.ACTION_DIST_INPUTS: self._pi(latent)}
        if state_out is not None:
            out[Columns.STATE_OUT] = state_out
        return out

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        features, latent, state_out = self._encode(batch)
        embeddings = {"features": features, "latent": latent}
        _, alpha, mu = self._head(embeddings)
        out = {
            Columns.ACTION_DIST_INPUTS: self._pi(latent),
            Columns.EMBEDDINGS: embeddings,
            DVEColumns.ALPHA: alpha,
            DVEColumns.MU: mu,
        }
        if state_out is not None:
            out[Columns.STATE_OUT] = state_out
        return out

    @override(ValueFunctionAPI)
    def compute_values(
        self, batch: dict[str, Any], embeddings: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """V = sum_i alpha_i mu_i, [B] or [B, T].

        With ``embeddings`` (from ``_forward_train``) only the head runs, with
        gradients. Without them the whole network runs under ``no_grad``: the
        only such caller is RLlib's advantage connector, which needs numbers,
        not a graph (measured: a graph here doubled learner time, +2 GB).
        """
        if embeddings is None:
            with torch.no_grad():
                features, latent, _ = self._encode(batch)
                return self._head({"features": features, "latent": latent})[0]
        return self._head(embeddings)[0]

    # --- internals ---------------------------------------------------------------

    def _head(self, embeddings: dict[str, torch.Tensor]):
        mu_features = embeddings["features"] if self._mu_input == "cnn" else embeddings["latent"]
        return self._value_head(mu_features, embeddings["latent"])

    def _encode(self, batch: dict[str, Any]):
        """Returns (encoder features, latent = LSTM output or features, state_out)."""
        obs = batch[Columns.OBS]
        if not self._use_lstm:
            features = self._encoder(obs)
            return features, features, None

        batch_size, seq_len = obs.shape[:2]
        flat_obs = obs.reshape(batch_size * seq_len, *obs.shape[2:])
        valid = self._valid_steps(batch, batch_size, seq_len, obs.device)
        if valid is None:
            flat_features = self._encoder(flat_obs)
        else:
            # Zero-padded slots never reach the loss and come after the valid
            # steps, so they cannot influence the LSTM at valid steps: skip
            # them in the (dominant) CNN cost.
            flat_valid = valid.reshape(-1)
            valid_features = self._encoder(flat_obs[flat_valid])
            flat_features = valid_features.new_zeros(batch_size * seq_len, valid_features.shape[-1])
            flat_features[flat_valid] = valid_features
        features = flat_features.reshape(batch_size, seq_len, -1)

        state_in = batch[Columns.STATE_IN]
        h0 = state_in["h"].unsqueeze(0)
        c0 = state_in["c"].unsqueeze(0)
        latent, (h, c) = self._lstm(features, (h0, c0))
        return features, latent, {"h": h.squeeze(0), "c": c.squeeze(0)}

    @staticmethod
    def _valid_steps(batch, batch_size: int, seq_len: int, device) -> torch.Tensor | None:
        seq_lens = batch.get(Columns.SEQ_LENS)
        if seq_lens is None:
            return None
        seq_lens = torch.as_tensor(seq_lens, device=device)
        if seq_lens.shape != (batch_size,) or bool((seq_lens >= seq_len).all()):
            return None
        return torch.arange(seq_len, device=device).unsqueeze(0) < seq_lens.unsqueeze(1)
