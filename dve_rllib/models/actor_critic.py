"""The actor-critic RLModule: IMPALA CNN (or MLP, or SAVN's) -> LSTM -> policy head + critic head.

The critic is a :class:`~dve_rllib.models.value_heads.DVEValueHead`; the
CNN-LSTM PPO baseline is its N_b = 1 case (``dve_value_head="scalar"``).

model_config keys (defaults in :data:`DEFAULT_MODEL_CONFIG`, the paper's):

- ``encoder``: ``"auto"`` (IMPALA CNN for [H, W, C] observations, MLP for
  vectors, ``"navigation"`` for a Dict with keys visual, target and
  previous_action, i.e. NavigationEnv's), ``"impala_cnn"``, ``"mlp"`` or
  ``"navigation"``.
- ``cnn_channels`` (16, 32, 32), ``cnn_out_dim`` 256, ``mlp_hiddens`` (64, 64).
  With the navigation encoder on frames, ``cnn_channels`` are its IMPALA
  conv sequences (``cnn_out_dim`` is unused: there is no linear layer).
- ``cnn_compute_dtype``: ``"auto"`` (default: bfloat16 autocast for the CNN
  where the CPU or GPU has native bfloat16, float32 elsewhere; decided once
  per process and device, logged; :mod:`dve_rllib.models.precision`),
  ``"float32"`` or ``"bfloat16"``.
- ``values_from_rollout`` (False): the env runners' module keeps the critic and
  ``forward_exploration`` also returns ``Columns.VF_PREDS`` = V(s_t), so that
  PPO's advantage connector reuses the rollout's values instead of a second
  pass over the batch (PPO2Config and DVEPPOConfig set it from their option of
  the same name).
- ``value_pass_chunk_frames`` (512): ``compute_values`` without embeddings
  (a value pass over a [B, T] batch) runs over row chunks of about this many
  frames: one forward over a whole train batch is slower than the same frames
  in cache-sized pieces.
- Navigation encoder (SAVN's model, :class:`~dve_rllib.models.encoders.NavigationEncoder`):
  ``nav_embed_dim`` 64 (the 1x1 convs' and the GloVe embedding's width),
  ``nav_action_embed_dim`` 10 (the previous-action-probabilities embedding),
  ``nav_dropout`` 0.25 (after the first 1x1 conv and after the pointwise
  conv, as SAVN). SAVN's LSTM has 512 cells: set ``lstm_cell_size`` 512.
- ``use_lstm`` True, ``lstm_cell_size`` 256, ``max_seq_len`` 32.
- ``dve_value_head``: ``"scalar"`` (default here) or ``"dve"``; ``dve_num_heads``
  N_b (dve only); ``dve_mu_input``: ``"lstm"`` (default) or ``"cnn"``: what the
  value hypotheses mu_i read. The attention alpha always reads the LSTM output
  (it must see the trajectory to infer the scene). The DVE configs set these
  from their options of the same names (``.dve(...)``).
- The keys' names before 0.1.0 (``value_head``, ``num_value_heads``,
  ``mu_input``, ``values_in_rollout``: :data:`dve_rllib.options.OLD_MODEL_CONFIG_KEYS`),
  e.g. in a checkpoint saved before, are still read.

Why ``dve_mu_input="lstm"`` by default: the paper feeds "the output from the LSTM
to both actor and critic" and describes DVE as a change of the critic's last
layer only, so keeping the critic's input makes N_b = 1 exactly the baseline
critic and PPO-vs-DVE comparisons isolate the head. ``"cnn"`` is the literal
reading of mu_i(s_t) as a function of the current frame alone.

Three measured costs shape the forward pass (docs/model.md, "The model"): ``compute_values``
without embeddings (RLlib's GAE connector calls it on the whole batch) runs
under ``torch.no_grad``; the CNN runs only on the valid steps of a zero-padded
[B, T] batch (``Columns.SEQ_LENS``), not on the padding; and frames travel as
uint8 and are scaled inside the CNN.

The navigation encoder (SAVN's) embeds the policy's own action probabilities
of the previous step, so the module carries them in its recurrent state:
``{"h", "c", "prev_probs"}``, ``prev_probs`` zeros in ``get_initial_state``
(RLlib uses that state for every new episode, as SAVN resets its
``last_action_probs`` to zeros) and softmax(logits) in STATE_OUT. NavigationEnv's
``previous_action`` one-hot (of the action taken) is therefore not read. The
step t input depends on the logits at t - 1, so the LSTM runs step by step
(observation terms still batched over the valid steps); gradients flow
through prev_probs within a sequence, as through h and c (SAVN too
backpropagates through them within its rollout).

Dropout: RLlib's TorchRLModule puts the module in eval mode for
``forward_exploration`` / ``forward_inference`` (env runners sample without
dropout) and in train mode for ``forward_train``; ``compute_values`` without
embeddings (the GAE connector's bootstrap values) also runs in eval mode
here, so value targets carry no dropout noise. Unlike SAVN's A3C, which
samples with dropout on, the sampled policy is thus the dropout-free one;
``nav_dropout=0`` removes the mismatch with PPO's train-mode ratio.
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
from dve_rllib.models.encoders import ImpalaCNN, MLPEncoder, NavigationEncoder
from dve_rllib.models.precision import COMPUTE_DTYPES
from dve_rllib.models.value_heads import DVEValueHead
from dve_rllib.options import MODULE_DEFAULTS, MU_INPUTS, VALUE_HEADS

DEFAULT_MODEL_CONFIG: dict[str, Any] = {
    "encoder": "auto",
    "cnn_channels": (16, 32, 32),
    "cnn_out_dim": 256,
    "cnn_compute_dtype": "auto",
    "mlp_hiddens": (64, 64),
    "use_lstm": True,
    "lstm_cell_size": 256,
    "max_seq_len": 32,
    # The option keys' module defaults (one table with the configs' defaults).
    **MODULE_DEFAULTS,
    "nav_embed_dim": 64,
    "nav_action_embed_dim": 10,
    "nav_dropout": 0.25,
    "value_pass_chunk_frames": 512,
}

#: The keys of NavigationEnv's observation that ``encoder="auto"`` looks for.
NAVIGATION_KEYS = ("visual", "target", "previous_action")

_CHOICES = {
    "encoder": ("auto", "impala_cnn", "mlp", "navigation"),
    "dve_value_head": VALUE_HEADS,
    "dve_mu_input": MU_INPUTS,
    "cnn_compute_dtype": COMPUTE_DTYPES,
}


def resolve_model_config(model_config: dict[str, Any] | None) -> dict[str, Any]:
    """Defaults merged with ``model_config``; raises ValueError on a bad value.

    Keys that RLlib's own DefaultModelConfig adds (e.g. ``vf_share_layers``)
    are kept and ignored, so the module works under any RLlib algorithm config.
    """
    if dataclasses.is_dataclass(model_config):
        model_config = dataclasses.asdict(model_config)
    from dve_rllib.options import resolve_options

    # RLlib's DefaultModelConfig keys are kept.
    cfg = resolve_options(model_config, DEFAULT_MODEL_CONFIG, unknown="keep")
    for key, allowed in _CHOICES.items():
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
    for key in (
        "lstm_cell_size",
        "max_seq_len",
        "cnn_out_dim",
        "nav_embed_dim",
        "value_pass_chunk_frames",
    ):
        if int(cfg[key]) < 1:
            raise ValueError(f"model_config[{key!r}] = {cfg[key]}; must be >= 1")
    if int(cfg["nav_action_embed_dim"]) < 1:
        raise ValueError(
            f"model_config['nav_action_embed_dim'] = {cfg['nav_action_embed_dim']}; must be >= 1"
        )
    if not 0.0 <= float(cfg["nav_dropout"]) < 1.0:
        raise ValueError(f"model_config['nav_dropout'] = {cfg['nav_dropout']}; must be in [0, 1)")
    return cfg


def _is_navigation_space(space) -> bool:
    return isinstance(space, gym.spaces.Dict) and all(k in space.spaces for k in NAVIGATION_KEYS)


class ActorCriticRLModule(TorchRLModule, ValueFunctionAPI, InferenceOnlyAPI):
    """Shared encoder (+ LSTM) with a categorical policy head and a (DVE) critic."""

    @override(TorchRLModule)
    def setup(self):
        cfg = resolve_model_config(self.model_config)
        # RLlib's connectors read e.g. model_config["max_seq_len"]: expose the
        # resolved defaults there, not only the keys the user set.
        self.model_config = cfg
        if not isinstance(self.action_space, gym.spaces.Discrete):
            raise ValueError(
                f"ActorCriticRLModule needs a Discrete action space, got {self.action_space}"
            )
        encoder = cfg["encoder"]
        if encoder == "auto" and _is_navigation_space(self.observation_space):
            encoder = "navigation"
        self._navigation = encoder == "navigation"
        self._encoder = self._build_encoder(encoder, cfg)
        features_dim = self._encoder.out_dim

        self._use_lstm = bool(cfg["use_lstm"])
        self._cell_size = int(cfg["lstm_cell_size"])
        if self._use_lstm:
            self._lstm = nn.LSTM(features_dim, self._cell_size, batch_first=True)
            latent_dim = self._cell_size
        else:
            latent_dim = features_dim

        self._pi = nn.Linear(latent_dim, int(self.action_space.n))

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
            mu_dim = features_dim if self._mu_input == "cnn" else latent_dim
            self._value_head = DVEValueHead(mu_dim, latent_dim, num_heads)

    def _build_encoder(self, encoder: str, cfg: dict[str, Any]) -> nn.Module:
        if encoder == "navigation":
            if not cfg["use_lstm"]:
                raise ValueError(
                    "model_config['use_lstm'] = False: the navigation encoder (SAVN's model) "
                    "needs use_lstm=True (its previous action probabilities travel in the "
                    "LSTM state)"
                )
            return NavigationEncoder(
                self.observation_space,
                num_actions=int(self.action_space.n),
                embed_dim=int(cfg["nav_embed_dim"]),
                action_embed_dim=int(cfg["nav_action_embed_dim"]),
                dropout=float(cfg["nav_dropout"]),
                frame_channels=cfg["cnn_channels"],
                frame_compute_dtype=cfg["cnn_compute_dtype"],
            )
        if isinstance(self.observation_space, gym.spaces.Dict):
            raise ValueError(
                f"model_config['encoder'] = {cfg['encoder']!r} needs a Box observation space, "
                f"got a Dict; for NavigationEnv's (keys {list(NAVIGATION_KEYS)}) use 'auto' "
                "or 'navigation'"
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

    # --- RLModule API ---------------------------------------------------------------

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        if not self._use_lstm:
            return {}
        zeros = np.zeros((self._cell_size,), dtype=np.float32)
        state = {"h": zeros, "c": zeros.copy()}
        if self._navigation:
            # SAVN's last_action_probs at an episode's start: no action yet.
            state["prev_probs"] = np.zeros((int(self.action_space.n),), dtype=np.float32)
        return state

    @override(InferenceOnlyAPI)
    def get_non_inference_attributes(self) -> list[str]:
        # With values_from_rollout the env runners need the critic's weights too.
        return [] if self._values_from_rollout else ["_value_head"]

    @override(TorchRLModule)
    def _forward(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        features, latent, state_out = self._encode(batch)
        out = {Columns.ACTION_DIST_INPUTS: self._pi(latent)}
        if state_out is not None:
            out[Columns.STATE_OUT] = state_out
        return out

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        """``_forward`` (no_grad), plus V(s_t) as ``Columns.VF_PREDS`` with values_from_rollout.

        The env runner stores every output column in the episode's
        ``extra_model_outputs``; :class:`~dve_rllib.connectors.GAEFromRolloutValues`
        reads them back. The head costs a few hundred multiply-adds per frame
        next to the CNN's millions.
        """
        with torch.no_grad():
            if not self._values_from_rollout:
                return self._forward(batch, **kwargs)
            features, latent, state_out = self._encode(batch)
            values, _, _ = self._head({"features": features, "latent": latent})
            out = {Columns.ACTION_DIST_INPUTS: self._pi(latent), Columns.VF_PREDS: values}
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
        callers are the advantage connectors (a value pass over the batch, or
        the bootstrap values of the chunks' last observations), which need
        numbers, not a graph (measured: a graph here doubled learner time,
        +2 GB). A recurrent [B, T] batch runs in row chunks of about
        ``value_pass_chunk_frames`` frames (each row is an independent
        sequence with its own state_in, so chunks give the same values).
        """
        if embeddings is not None:
            return self._head(embeddings)[0]
        # Eval mode: no dropout noise in the value targets (a no-op for
        # modules without dropout, i.e. all but the navigation encoder's).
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
        return self._head({"features": features, "latent": latent})[0]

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

    # --- internals ---------------------------------------------------------------

    def _head(self, embeddings: dict[str, torch.Tensor]):
        mu_features = embeddings["features"] if self._mu_input == "cnn" else embeddings["latent"]
        return self._value_head(mu_features, embeddings["latent"])

    def _encode(self, batch: dict[str, Any]):
        """Returns (encoder features, latent = LSTM output or features, state_out)."""
        if self._navigation:
            return self._encode_navigation(batch)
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

    def _encode_navigation(self, batch: dict[str, Any]):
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
        # on valid steps only. RLlib zero-pads every episode chunk to
        # max_seq_len, and navigation episodes are short, so most slots of a
        # learner batch are padding (measured on the savn_offline path: see
        # benchmarks/README.md, "Navigation against its bound").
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
            # 1-step sequence: with gradients, nn.LSTM's oneDNN path costs 4x
            # the cell's forward + backward here (measured: 91 vs 22 ms per
            # step at batch 4, 3136 -> 512, 2 threads); same numbers.
            h_n, c_n = torch.lstm_cell(step_features, (h[:n], c[:n]), *weights)
            probs_n = torch.softmax(self._pi(h_n), dim=-1)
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

    @staticmethod
    def _valid_steps(batch, batch_size: int, seq_len: int, device) -> torch.Tensor | None:
        seq_lens = batch.get(Columns.SEQ_LENS)
        if seq_lens is None:
            return None
        seq_lens = torch.as_tensor(seq_lens, device=device)
        if seq_lens.shape != (batch_size,) or bool((seq_lens >= seq_len).all()):
            return None
        return torch.arange(seq_len, device=device).unsqueeze(0) < seq_lens.unsqueeze(1)


def _rows_replaced(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """``x`` with its first len(first) rows replaced by ``first`` (out of place, for autograd)."""
    return first if len(first) == len(x) else torch.cat([first, x[len(first) :]])


def _zero_rows_to(x: torch.Tensor, num_rows: int) -> torch.Tensor:
    """``x`` [n, ...] padded with zero rows to [num_rows, ...]."""
    if len(x) == num_rows:
        return x
    return torch.cat([x, x.new_zeros(num_rows - len(x), *x.shape[1:])])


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
