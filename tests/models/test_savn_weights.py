"""SAVN's pretrained weights on the project's modules (``dve_rllib.models.savn_weights``).

The state dicts are built here from SAVN's own layer definitions (allenai/savn
``models/basemodel.py``, ``models/savn.py``, ``models/tcn.py``: the same
attribute names, types and shapes at SAVN's defaults: 512 ResNet channels,
GloVe 300, 6 actions, LSTM 512, ``num_steps`` 6), filled with random values
and written with ``torch.save`` as SAVN's ``main.py`` does (also in torch
1.0's legacy format, which SAVN's published files have).
"""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ray.rllib.core.columns import Columns
from torch import nn

from dve_rllib.models.rl_module import ActorCriticRLModule
from dve_rllib.models.savn_weights import (
    BASEMODEL_KEYS,
    SavnWeightsError,
    load_savn_weights,
    map_savn_state_dict,
    read_savn_state_dict,
)

OBS = gym.spaces.Dict(
    {
        "visual": gym.spaces.Box(-np.inf, np.inf, (512, 7, 7), np.float32),
        "target": gym.spaces.Box(-np.inf, np.inf, (300,), np.float32),
        "previous_action": gym.spaces.Box(0.0, 1.0, (7,), np.float32),
    }
)
ACTIONS = gym.spaces.Discrete(6)


class SavnBaseModel(nn.Module):
    """SAVN's BaseModel's layers (models/basemodel.py), names and shapes, no forward."""

    def __init__(self, action_space=6, glove_dim=300, hidden_state_sz=512):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_state_sz, 64, 1)  # resnet_embedding_sz = hidden_state_sz
        self.maxp1 = nn.MaxPool2d(2, 2)
        self.embed_glove = nn.Linear(glove_dim, 64)
        self.embed_action = nn.Linear(action_space, 10)
        self.pointwise = nn.Conv2d(138, 64, 1, 1)
        self.lstm = nn.LSTMCell(7 * 7 * 64, hidden_state_sz)
        self.critic_linear = nn.Linear(hidden_state_sz, 1)
        self.actor_linear = nn.Linear(hidden_state_sz, action_space)
        self.action_predict_linear = nn.Linear(2 * 7 * 7 * 64, action_space)
        self.dropout = nn.Dropout(p=0.25)


class SavnTemporalBlock(nn.Module):
    def __init__(self, n_inputs, n_outputs, kernel_size, dilation, padding):
        super().__init__()
        self.ll_conv1 = nn.Conv1d(
            n_inputs, n_outputs, kernel_size, stride=1, padding=padding, dilation=dilation
        )
        self.ll_conv2 = nn.Conv1d(
            n_outputs, n_outputs, kernel_size, stride=1, padding=padding, dilation=dilation
        )


class SavnTemporalConvNet(nn.Module):
    """models/tcn.py's TemporalConvNet(num_steps, [10, 1], kernel_size=2)."""

    def __init__(self, num_inputs, num_channels, kernel_size=2):
        super().__init__()
        for i, out_channels in enumerate(num_channels):
            dilation = 2**i
            in_channels = num_inputs if i == 0 else num_channels[i - 1]
            block = SavnTemporalBlock(
                in_channels, out_channels, kernel_size, dilation, (kernel_size - 1) * dilation
            )
            setattr(self, f"ll_temporal_block{i}", block)


class SavnModel(SavnBaseModel):
    """SAVN's SAVN (models/savn.py): BaseModel + ll_key, ll_linear, ll_tc."""

    def __init__(self, num_steps=6):
        super().__init__()
        feature_size = 512 + 6
        self.ll_key = nn.Linear(feature_size, feature_size)
        self.ll_linear = nn.Linear(feature_size, feature_size)
        self.ll_tc = SavnTemporalConvNet(num_steps, [10, 1], kernel_size=2)


def randomized(model: nn.Module, seed: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {
        key: 0.05 * torch.randn(value.shape, generator=generator)
        for key, value in model.state_dict().items()
    }


def savn_file(tmp_path, state, name="nonadaptivea3c_pretrained.dat", legacy=True):
    path = tmp_path / name
    torch.save(state, path, _use_new_zipfile_serialization=not legacy)
    return path


def a3c_module(**model_config):
    torch.manual_seed(0)
    return ActorCriticRLModule(
        observation_space=OBS,
        action_space=ACTIONS,
        model_config={"lstm_cell_size": 512, "dve_value_head": "scalar", **model_config},
    )


def test_basemodel_keys_are_savns():
    assert set(SavnBaseModel().state_dict()) == set(BASEMODEL_KEYS) | {
        "action_predict_linear.weight",
        "action_predict_linear.bias",
    }
    assert set(BASEMODEL_KEYS.values()) == set(a3c_module().state_dict())


@pytest.mark.parametrize("legacy", [True, False])
def test_every_basemodel_tensor_lands_where_it_should(tmp_path, legacy):
    state = randomized(SavnBaseModel(), seed=1)
    module = a3c_module()
    dropped = load_savn_weights(module, savn_file(tmp_path, state, legacy=legacy))
    assert dropped == ["action_predict_linear.bias", "action_predict_linear.weight"]
    params = dict(module.named_parameters())
    for savn_key, key in BASEMODEL_KEYS.items():
        torch.testing.assert_close(params[key].detach(), state[savn_key], rtol=0, atol=0)
    # By name, for the renames a table could get wrong.
    torch.testing.assert_close(module._lstm.weight_hh_l0.detach(), state["lstm.weight_hh"])
    torch.testing.assert_close(module._value_head.mu.bias.detach(), state["critic_linear.bias"])
    torch.testing.assert_close(module._pi.weight.detach(), state["actor_linear.weight"])


def basemodel_step(p, visual, glove, action_probs, hidden):
    """SAVN's BaseModel.embedding + a3clstm with params (models/basemodel.py), by hand."""
    glove_embedding = F.relu(F.linear(glove, p["embed_glove.weight"], p["embed_glove.bias"]))
    glove_reshaped = glove_embedding.view(1, 64, 1, 1).repeat(1, 1, 7, 7)
    action_embedding = F.relu(
        F.linear(action_probs, p["embed_action.weight"], p["embed_action.bias"])
    )
    action_reshaped = action_embedding.view(1, 10, 1, 1).repeat(1, 1, 7, 7)
    image_embedding = F.relu(F.conv2d(visual, p["conv1.weight"], p["conv1.bias"]))
    x = torch.cat((image_embedding, glove_reshaped, action_reshaped), dim=1)
    x = F.relu(F.conv2d(x, p["pointwise.weight"], p["pointwise.bias"]))
    embedding = x.view(x.size(0), -1)
    hx, cx = hidden
    gates = (
        embedding @ p["lstm.weight_ih"].T
        + p["lstm.bias_ih"]
        + hx @ p["lstm.weight_hh"].T
        + p["lstm.bias_hh"]
    )
    i, f, g, o = gates.chunk(4, dim=1)
    cx = torch.sigmoid(f) * cx + torch.sigmoid(i) * torch.tanh(g)
    hx = torch.sigmoid(o) * torch.tanh(cx)
    actor = F.linear(hx, p["actor_linear.weight"], p["actor_linear.bias"])
    critic = F.linear(hx, p["critic_linear.weight"], p["critic_linear.bias"])
    return actor, critic, (hx, cx)


def test_the_loaded_module_computes_basemodels_forward(tmp_path):
    # Larger values than randomized(): the test must see the LSTM and the tiling at work.
    generator = torch.Generator().manual_seed(2)
    state = {
        k: 0.1 * torch.randn(v.shape, generator=generator)
        for k, v in SavnBaseModel().state_dict().items()
    }
    module = a3c_module()
    load_savn_weights(module, savn_file(tmp_path, state))
    module.eval()  # SAVN's evaluation: no dropout
    steps = 3
    visual = torch.rand(1, steps, 512, 7, 7, generator=generator)
    glove = torch.randn(1, steps, 300, generator=generator)
    batch = {
        Columns.OBS: {
            "visual": visual,
            "target": glove,
            "previous_action": torch.zeros(1, steps, 7),
        },
        Columns.STATE_IN: {
            k: torch.from_numpy(v)[None] for k, v in module.get_initial_state().items()
        },
    }
    with torch.no_grad():
        out = module.forward_inference(batch)
        values = module.compute_values(batch)
    # SAVN: zero hidden state and last_action_probs at the start, then softmax(logit).
    hidden = (torch.zeros(1, 512), torch.zeros(1, 512))
    probs = torch.zeros(1, 6)
    for t in range(steps):
        actor, critic, hidden = basemodel_step(
            state, visual[:, t], glove[:, t], probs, hidden
        )
        probs = F.softmax(actor, dim=1)
        torch.testing.assert_close(out[Columns.ACTION_DIST_INPUTS][:, t], actor)
        torch.testing.assert_close(values[:, t], critic[:, 0])
    torch.testing.assert_close(out[Columns.STATE_OUT]["h"], hidden[0])
    torch.testing.assert_close(out[Columns.STATE_OUT]["c"], hidden[1])
    torch.testing.assert_close(out[Columns.STATE_OUT]["prev_probs"], probs)
    assert float(probs.std()) > 1e-3  # the actions' embedding was not a constant


def test_a_mismatch_is_one_line_naming_the_file_and_every_key(tmp_path):
    state = randomized(SavnBaseModel(), seed=3)
    del state["embed_glove.bias"]
    state["extra.weight"] = torch.zeros(3)
    path = savn_file(tmp_path, state)
    module = a3c_module(dve_value_head="dve", dve_num_heads=3)  # SAVN's critic is scalar
    with pytest.raises(SavnWeightsError) as caught:
        load_savn_weights(module, path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{path}: SAVN's BaseModel weights")
    assert "missing (the module's keys): _encoder.embed_glove.bias, " in message
    assert "_value_head.alpha_logits.weight, _value_head.alpha_logits.bias" in message
    assert "unexpected (the file's keys): extra.weight" in message
    assert "_value_head.mu.weight (1, 512) vs the module's (3, 512)" in message
    # Nothing was loaded.
    torch.testing.assert_close(module._pi.weight, a3c_module(dve_value_head="dve")._pi.weight)


def test_a_savn_file_does_not_fit_the_non_adaptive_module():
    state = randomized(SavnModel(), seed=4)
    with pytest.raises(SavnWeightsError, match="unexpected .*ll_tc.ll_temporal_block0.ll_conv1"):
        map_savn_state_dict(state, a3c_module().state_dict(), "savn_pretrained.dat")


class Payload:
    def __reduce__(self):
        return (print, ("the file's code ran",))


def test_the_file_runs_no_code(tmp_path, capsys):
    path = tmp_path / "evil.dat"
    with path.open("wb") as stream:
        pickle.dump({"conv1.weight": Payload()}, stream)
    with pytest.raises(SavnWeightsError, match="evil.dat: not a plain state dict"):
        read_savn_state_dict(path)
    assert "the file's code ran" not in capsys.readouterr().out
    with pytest.raises(SavnWeightsError, match="nope.dat: no such file"):
        read_savn_state_dict(tmp_path / "nope.dat")
    torch.save([torch.zeros(1)], tmp_path / "list.dat")
    with pytest.raises(SavnWeightsError, match="list.dat: expected a state dict"):
        read_savn_state_dict(tmp_path / "list.dat")
