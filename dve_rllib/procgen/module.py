"""The ProcGen RLModule: IMPALA CNN (frames) or MLP (vectors) -> optional LSTM -> the heads.

:class:`ProcGenRLModule` is the paper's CNN-LSTM on
:class:`~dve_rllib.models.actor_critic.ActorCriticRLModule`; the testbed uses
it with the MLP. On a zero-padded [B, T] batch the encoder runs on the valid
steps only. Its model_config keys are in docs/model.md ("The model").
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from torch import nn

from dve_rllib.models.actor_critic import ActorCriticRLModule
from dve_rllib.models.encoders import ImpalaCNN, MLPEncoder
from dve_rllib.models.precision import COMPUTE_DTYPES
from dve_rllib.models.spec import NAVIGATION_KEYS


class ProcGenRLModule(ActorCriticRLModule):
    """IMPALA CNN for [H, W, C] frames or an MLP for vectors, then nn.LSTM (``use_lstm``)."""

    MODEL_CONFIG = {
        "cnn_channels": (16, 32, 32),
        "cnn_out_dim": 256,
        "cnn_compute_dtype": "auto",
        "mlp_hiddens": (64, 64),
    }
    MODEL_CONFIG_CHOICES = {"cnn_compute_dtype": COMPUTE_DTYPES}

    @classmethod
    @override(ActorCriticRLModule)
    def _check_model_config(cls, cfg: dict[str, Any]) -> None:
        if int(cfg["cnn_out_dim"]) < 1:
            raise ValueError(f"model_config['cnn_out_dim'] = {cfg['cnn_out_dim']}; must be >= 1")

    @override(ActorCriticRLModule)
    def _build_network(self, cfg: dict[str, Any]) -> tuple[int, int]:
        self._encoder = self._build_encoder(cfg)
        features_dim = self._encoder.out_dim
        if not self._use_lstm:
            return features_dim, features_dim
        cell_size = int(cfg["lstm_cell_size"])
        self._lstm = nn.LSTM(features_dim, cell_size, batch_first=True)
        return features_dim, cell_size

    def _build_encoder(self, cfg: dict[str, Any]) -> nn.Module:
        encoder = cfg["encoder"]
        if isinstance(self.observation_space, gym.spaces.Dict):
            raise ValueError(
                f"model_config['encoder'] = {encoder!r} needs a Box observation space, "
                f"got a Dict; for NavigationEnv's (keys {list(NAVIGATION_KEYS)}) use 'auto' "
                "or 'navigation'"
            )
        if encoder == "navigation":
            raise ValueError(
                "model_config['encoder'] = 'navigation' is NavigationRLModule's; "
                "ProcGenRLModule builds 'auto', 'impala_cnn' or 'mlp'"
            )
        obs_shape = tuple(self.observation_space.shape)
        if encoder == "auto":
            encoder = "impala_cnn" if len(obs_shape) == 3 else "mlp"
        if encoder == "impala_cnn":
            return ImpalaCNN(
                obs_shape, cfg["cnn_channels"], int(cfg["cnn_out_dim"]), cfg["cnn_compute_dtype"]
            )
        if len(obs_shape) != 1:
            raise ValueError(f"the MLP encoder needs vector observations, got {obs_shape}")
        return MLPEncoder(obs_shape[0], cfg["mlp_hiddens"])

    @override(ActorCriticRLModule)
    def _encode(self, batch: dict[str, Any]):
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
