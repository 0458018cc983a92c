"""SAVN's published weights on the project's modules (``savn_pretrained.dat`` and the A3C one).

``nonadaptivea3c_pretrained.dat`` (SAVN's BaseModel) and ``savn_pretrained.dat``
are read with ``torch.load(weights_only=True)`` and mapped layer for layer
(the table is in docs/navigation.md); anything that does not fit is one
``SavnWeightsError`` line naming the file and every such key.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

#: SAVN's BaseModel keys -> the NavigationRLModule's.
BASEMODEL_KEYS: dict[str, str] = {
    "conv1.weight": "_encoder.conv1.weight",
    "conv1.bias": "_encoder.conv1.bias",
    "embed_glove.weight": "_encoder.embed_glove.weight",
    "embed_glove.bias": "_encoder.embed_glove.bias",
    "embed_action.weight": "_encoder.embed_action.weight",
    "embed_action.bias": "_encoder.embed_action.bias",
    "pointwise.weight": "_encoder.pointwise.weight",
    "pointwise.bias": "_encoder.pointwise.bias",
    "lstm.weight_ih": "_lstm.weight_ih_l0",
    "lstm.weight_hh": "_lstm.weight_hh_l0",
    "lstm.bias_ih": "_lstm.bias_ih_l0",
    "lstm.bias_hh": "_lstm.bias_hh_l0",
    "actor_linear.weight": "_pi.weight",
    "actor_linear.bias": "_pi.bias",
    "critic_linear.weight": "_value_head.mu.weight",
    "critic_linear.bias": "_value_head.mu.bias",
}
#: BaseModel's parameters that its forward never reads (no counterpart here).
UNUSED_BASEMODEL_KEYS = ("action_predict_linear.weight", "action_predict_linear.bias")
#: SAVN's prefix of the learned loss's parameters, and where the SAVN module keeps them.
LEARNED_LOSS_PREFIX = "ll_"
LEARNED_LOSS_ATTRIBUTE = "_learned_loss"


def _unused_by_learned_loss(key: str) -> bool:
    """SAVN's ll_* parameters that ``SAVN.learned_loss`` never reads."""
    return key.startswith(("ll_key.", "ll_linear.")) or ".ll_conv2." in key


class SavnWeightsError(ValueError):
    """SAVN's weights do not fit (one line: the file, the keys, the shapes)."""


def read_savn_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The state dict in one of SAVN's ``.dat`` files, read without running code from it."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise SavnWeightsError(
            f"{path}: no such file (SAVN's are pretrained_models/savn_pretrained.dat and "
            "nonadaptivea3c_pretrained.dat from allenai/savn's pretrained_models.tar.gz)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        with path.open("rb") as stream:
            head = stream.read(4)
        # torch.save writes a zip archive, or (torch < 1.6, SAVN's files) pickles,
        # which start with the PROTO opcode; anything else is no torch file at all.
        if head != b"PK\x03\x04" and head[:1] != b"\x80":
            raise SavnWeightsError(
                f"{path}: not a torch file (neither torch.save's zip archive nor its pickles)"
            ) from None
        # weights_only refuses any object other than tensors and plain containers.
        reason = " ".join(str(err).split())[:300]
        raise SavnWeightsError(
            f"{path}: not a plain state dict: torch.load(weights_only=True) refused it ({reason})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        reason = " ".join(str(err).split())[:300]
        raise SavnWeightsError(f"{path}: not a torch file ({reason})") from None
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise SavnWeightsError(
            f"{path}: expected a state dict (parameter name -> tensor), got {type(state).__name__}"
        )
    return dict(state)


def is_savn_state_dict(state: Mapping[str, Any]) -> bool:
    """Whether a state dict is SAVN's ``SAVN`` (it has the learned loss) or a BaseModel."""
    return any(key.startswith(LEARNED_LOSS_PREFIX) for key in state)


def map_savn_state_dict(
    state: Mapping[str, torch.Tensor],
    module_state: Mapping[str, torch.Tensor],
    source: str | os.PathLike = "state dict",
) -> dict[str, torch.Tensor]:
    """SAVN's ``state`` renamed to the module's keys; SavnWeightsError if it does not fit exactly.

    ``module_state`` is the target module's ``state_dict()``: every one of its
    keys must be filled, with the same shape, and every key of ``state``
    must land (or be one SAVN's forward never reads).
    """
    mapped: dict[str, torch.Tensor] = {}
    unexpected = []
    for key, value in state.items():
        if key in BASEMODEL_KEYS:
            target = BASEMODEL_KEYS[key]
        elif key.startswith(LEARNED_LOSS_PREFIX):
            target = f"{LEARNED_LOSS_ATTRIBUTE}.{key}"
            if target not in module_state and _unused_by_learned_loss(key):
                continue
        elif key in UNUSED_BASEMODEL_KEYS:
            continue
        else:
            target = None
        if target is None or target not in module_state:
            unexpected.append(key)
            continue
        mapped[target] = value
    missing = [key for key in module_state if key not in mapped]
    mismatched = [
        f"{key} {tuple(value.shape)} vs the module's {tuple(module_state[key].shape)}"
        for key, value in mapped.items()
        if tuple(value.shape) != tuple(module_state[key].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing (the module's keys): {', '.join(missing)}")
    if unexpected:
        problems.append(f"unexpected (the file's keys): {', '.join(unexpected)}")
    if mismatched:
        problems.append(f"shapes differ: {'; '.join(mismatched)}")
    if problems:
        kind = "SAVN" if is_savn_state_dict(state) else "BaseModel"
        hint = (
            " (BaseModel's weights fit a NavigationRLModule on SAVN's ResNet features with "
            "lstm_cell_size 512 and dve_value_head scalar; SAVN's a SAVNRLModule, the same)"
        )
        raise SavnWeightsError(
            f"{source}: SAVN's {kind} weights do not fit the module: {'; '.join(problems)}{hint}"
        )
    return mapped


def load_savn_weights(module: torch.nn.Module, path: str | os.PathLike) -> list[str]:
    """Loads SAVN's ``.dat`` file into ``module``; returns the file's keys that were dropped.

    ``module``: a NavigationRLModule for ``nonadaptivea3c_pretrained.dat``,
    a SAVNRLModule for ``savn_pretrained.dat`` (the full learner module: an
    inference-only one has no critic to take ``critic_linear``).
    """
    return load_savn_state_dict(module, read_savn_state_dict(path), path)


def load_savn_state_dict(
    module: torch.nn.Module,
    state: Mapping[str, torch.Tensor],
    source: str | os.PathLike = "state dict",
) -> list[str]:
    """:func:`load_savn_weights` on a state dict already read (``source`` names it in errors)."""
    module_state = module.state_dict()
    mapped = map_savn_state_dict(state, module_state, source)
    with torch.no_grad():
        module.load_state_dict(
            {k: v.to(dtype=module_state[k].dtype) for k, v in mapped.items()}, strict=True
        )
    landed = set(BASEMODEL_KEYS) | {
        k[len(LEARNED_LOSS_ATTRIBUTE) + 1 :] for k in mapped if k.startswith(LEARNED_LOSS_ATTRIBUTE)
    }
    return sorted(k for k in state if k not in landed)
