"""The actor-critic RLModule base: a policy head and a (DVE) critic on a subclass's network.

:class:`ActorCriticRLModule` holds what every domain's module shares: the
categorical policy head, the critic (:class:`~dve_rllib.models.value_heads.DVEValueHead`,
the scalar critic being its N_b = 1 case), the forward passes, the no_grad
value pass in row chunks and the inference-only list. A subclass builds the
network (``_build_network``) and runs it (``_encode``); the default module
of the DVE configs is picked per env by :mod:`dve_rllib.models.spec`.
The model_config keys are in docs/model.md ("The model").
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, ValueFunctionAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override
from torch import nn

from dve_rllib.models.columns import DVEColumns
from dve_rllib.models.value_heads import DVEValueHead
from dve_rllib.options import MODULE_DEFAULTS, MU_INPUTS, VALUE_HEADS, resolve_options

#: The model_config keys every module reads, with their defaults (the paper's).
SHARED_MODEL_CONFIG: dict[str, Any] = {
    "encoder": "auto",
    "use_lstm": True,
    "lstm_cell_size": 256,
    "max_seq_len": 32,
    # The option keys' module defaults (one table with the configs' defaults).
    **MODULE_DEFAULTS,
    "value_pass_chunk_frames": 512,
}

#: ``encoder``'s values: "auto" picks the network from the observation space.
ENCODERS = ("auto", "impala_cnn", "mlp", "navigation")

_SHARED_CHOICES = {
    "encoder": ENCODERS,
    "dve_value_head": VALUE_HEADS,
    "dve_mu_input": MU_INPUTS,
}


def resolve_model_config(
    model_config: dict[str, Any] | None,
    defaults: dict[str, Any] = SHARED_MODEL_CONFIG,
    choices: dict[str, tuple] | None = None,
) -> dict[str, Any]:
    """``defaults`` merged with ``model_config``; raises ValueError on a bad shared key.

    Keys that RLlib's own DefaultModelConfig adds (e.g. ``vf_share_layers``)
    are kept and ignored, so the module works under any RLlib algorithm config.
    ``choices`` adds a subclass's {key: allowed values}.
    """
    if dataclasses.is_dataclass(model_config):
        model_config = dataclasses.asdict(model_config)
    # RLlib's DefaultModelConfig keys are kept.
    cfg = resolve_options(model_config, defaults, unknown="keep")
    for key, allowed in {**_SHARED_CHOICES, **(choices or {})}.items():
        if cfg[key] not in allowed:
            raise ValueError(f"model_config[{key!r}] = {cfg[key]!r}; allowed: {list(allowed)}")
    if int(cfg["dve_num_heads"]) < 1:
        raise ValueError(
            f"model_config['dve_num_heads'] (N_b) = {cfg['dve_num_heads']}; must be >= 1"
        )
    if not isinstance(cfg["values_from_rollout"], bool):
        raise ValueError(
            f"model_config['values_from_rollout'] = {cfg['values_from_rollout']!r}; "
            "must be true or false"
        )
    for key in ("lstm_cell_size", "max_seq_len", "value_pass_chunk_frames"):
        if int(cfg[key]) < 1:
            raise ValueError(f"model_config[{key!r}] = {cfg[key]}; must be >= 1")
    return cfg


class ActorCriticRLModule(TorchRLModule, ValueFunctionAPI, InferenceOnlyAPI):
    """A network (a subclass's) with a categorical policy head and a (DVE) critic.

    The protected API for subclasses:

    - :attr:`MODEL_CONFIG` / :meth:`_check_model_config`: the subclass's keys
      with defaults, and its checks of the resolved model_config;
    - :meth:`_build_network` (abstract): builds the layers, returns
      ``(features_dim, latent_dim)``; :meth:`_encode` (abstract): a batch ->
      ``(features, latent, state_out)``;
    - :meth:`_logits` (the policy head), :meth:`_critic` (the critic on
      ``_encode``'s outputs), :attr:`_latent_dim`, :meth:`_valid_steps`.

    Learner checkpoints key the weights by attribute: a subclass keeps its
    network in ``_encoder`` (and ``_lstm``); the heads are ``_pi`` and
    ``_value_head``.
    """

    #: The subclass's model_config keys with their defaults, besides the shared ones.
    MODEL_CONFIG: ClassVar[dict[str, Any]] = {}
    #: The subclass's {key: allowed values}.
    MODEL_CONFIG_CHOICES: ClassVar[dict[str, tuple]] = {}

    @override(TorchRLModule)
    def setup(self):
        cfg = self.resolve_model_config(self.model_config)
        # RLlib's connectors read e.g. model_config["max_seq_len"]: expose the
        # resolved defaults there, not only the keys the user set.
        self.model_config = cfg
        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(
                f"{type(self).__name__} needs a Discrete action space, got {self.action_space}"
            )
        self._use_lstm = bool(cfg["use_lstm"])
        features_dim, self._latent_dim = self._build_network(cfg)
        self._pi = nn.Linear(self._latent_dim, int(self.action_space.n))

        # Attribute name listed in get_non_inference_attributes(): env runners
        # build this module with inference_only=True and drop the critic,
        # unless they compute the values for the advantage connector.
        self._values_from_rollout = bool(cfg["values_from_rollout"])
        self._value_pass_chunk_frames = int(cfg["value_pass_chunk_frames"])
        if not self.inference_only or self._values_from_rollout:
            if cfg["dve_value_head"] == "scalar":
                num_heads, self._mu_input = 1, "lstm"
            else:
                num_heads, self._mu_input = int(cfg["dve_num_heads"]), cfg["dve_mu_input"]
            mu_dim = features_dim if self._mu_input == "cnn" else self._latent_dim
            self._value_head = DVEValueHead(mu_dim, self._latent_dim, num_heads)

    @classmethod
    def resolve_model_config(cls, model_config: dict[str, Any] | None) -> dict[str, Any]:
        """The shared and this class's keys with defaults filled in; ValueError on a bad one."""
        cfg = resolve_model_config(
            model_config, {**SHARED_MODEL_CONFIG, **cls.MODEL_CONFIG}, cls.MODEL_CONFIG_CHOICES
        )
        cls._check_model_config(cfg)
        return cfg

    @classmethod
    def _check_model_config(cls, cfg: dict[str, Any]) -> None:
        """Raises ValueError on a bad value of this class's keys (``cfg`` is resolved)."""

    def _build_network(self, cfg: dict[str, Any]) -> tuple[int, int]:
        """Builds the network before the heads; returns (features_dim, latent_dim)."""
        raise NotImplementedError(
            "ActorCriticRLModule is the base: build a subclass (ProcGenRLModule, "
            "NavigationRLModule), or let dve_rllib.models.spec.ActorCriticRLModuleSpec pick one"
        )

    def _encode(self, batch: dict[str, Any]):
        """(features, latent, state_out or None) of a batch: the critic's and the policy's inputs."""
        raise NotImplementedError

    def _logits(self, latent: torch.Tensor) -> torch.Tensor:
        """The policy head: action logits of the latent."""
        return self._pi(latent)

    def _critic(self, embeddings: dict[str, torch.Tensor]):
        """(V, alpha, mu) of ``{"features": ..., "latent": ...}`` (``_encode``'s outputs)."""
        mu_features = embeddings["features"] if self._mu_input == "cnn" else embeddings["latent"]
        return self._value_head(mu_features, embeddings["latent"])

    # --- RLModule API ---------------------------------------------------------------

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        if not self._use_lstm:
            return {}
        zeros = np.zeros((self._latent_dim,), dtype=np.float32)
        return {"h": zeros, "c": zeros.copy()}

    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        # With values_from_rollout the env runners need the critic's weights too.
        return [] if self._values_from_rollout else ["_value_head"]

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        features, latent, state_out = self._encode(batch)
        out = {Columns.ACTION_DIST_INPUTS: self._logits(latent)}
        if state_out is not None:
            out[Columns.STATE_OUT] = state_out
        return out

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        """``_forward`` (no_grad), plus V(s_t) as ``Columns.VF_PREDS`` with values_from_rollout.

        The env runner stores every output column in the episode's
        ``extra_model_outputs``; :class:`~dve_rllib.connectors.GAEFromRolloutValues`
        reads them back.
        """
        with torch.no_grad():
            if not self._values_from_rollout:
                return self._forward(batch, **kwargs)
            features, latent, state_out = self._encode(batch)
            values, _, _ = self._critic({"features": features, "latent": latent})
            out = {Columns.ACTION_DIST_INPUTS: self._logits(latent), Columns.VF_PREDS: values}
            if state_out is not None:
                out[Columns.STATE_OUT] = state_out
            return out

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        features, latent, state_out = self._encode(batch)
        embeddings = {"features": features, "latent": latent}
        _, alpha, mu = self._critic(embeddings)
        out = {
            Columns.ACTION_DIST_INPUTS: self._logits(latent),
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
        gradients. Without them the whole network runs in eval mode under
        ``no_grad`` (the advantage connectors need numbers, not a graph), a
        recurrent [B, T] batch in row chunks of about ``value_pass_chunk_frames``
        frames (each row is an independent sequence with its own state_in, so
        chunks give the same values).
        """
        if embeddings is not None:
            return self._critic(embeddings)[0]
        # Eval mode: no dropout noise in the value targets.
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                return torch.cat([self._values_of(chunk) for chunk in self._row_chunks(batch)])
        finally:
            if was_training:
                self.train()

    def _values_of(self, batch: dict[str, Any]) -> torch.Tensor:
        features, latent, _ = self._encode(batch)
        return self._critic({"features": features, "latent": latent})[0]

    def _row_chunks(self, batch: dict[str, Any]):
        """The batch split along its rows (sequences) into pieces of ~value_pass_chunk_frames."""
        if not self._use_lstm:
            yield batch
            return
        leaves = list(_tensor_leaves(batch[Columns.OBS]))
        num_rows, seq_len = leaves[0].shape[:2]
        rows = max(1, self._value_pass_chunk_frames // max(1, seq_len))
        if rows >= num_rows:
            yield batch
            return
        keys = [k for k in (Columns.OBS, Columns.STATE_IN, Columns.SEQ_LENS) if k in batch]
        for start in range(0, num_rows, rows):
            piece = slice(start, start + rows)
            yield {key: _slice_rows(batch[key], piece) for key in keys}

    @staticmethod
    def _valid_steps(batch, batch_size: int, seq_len: int, device) -> torch.Tensor | None:
        """[B, T] bool, True at the steps inside each row's sequence; None if all are."""
        seq_lens = batch.get(Columns.SEQ_LENS)
        if seq_lens is None:
            return None
        seq_lens = torch.as_tensor(seq_lens, device=device)
        if seq_lens.shape != (batch_size,) or bool((seq_lens >= seq_len).all()):
            return None
        return torch.arange(seq_len, device=device).unsqueeze(0) < seq_lens.unsqueeze(1)


def _tensor_leaves(tree):
    if isinstance(tree, dict):
        for value in tree.values():
            yield from _tensor_leaves(value)
    else:
        yield tree


def _slice_rows(tree, rows: slice):
    if isinstance(tree, dict):
        return {key: _slice_rows(value, rows) for key, value in tree.items()}
    return tree[rows]
