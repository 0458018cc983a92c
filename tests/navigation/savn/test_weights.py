"""SAVN's pretrained weights on the project's modules (``dve_rllib.navigation.savn.weights``).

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

from dve_rllib.navigation.module import NavigationRLModule
from dve_rllib.navigation.savn.weights import (
    BASEMODEL_KEYS,
    SavnWeightsError,
    load_savn_weights,
    map_savn_state_dict,
    read_savn_state_dict,
)
from tests.navigation.savn.savn_reference import SavnBaseModel, SavnModel, randomized

OBS = gym.spaces.Dict(
    {
        "visual": gym.spaces.Box(-np.inf, np.inf, (512, 7, 7), np.float32),
        "target": gym.spaces.Box(-np.inf, np.inf, (300,), np.float32),
        "previous_action": gym.spaces.Box(0.0, 1.0, (7,), np.float32),
    }
)
ACTIONS = gym.spaces.Discrete(6)


def savn_file(tmp_path, state, name="nonadaptivea3c_pretrained.dat", legacy=True):
    path = tmp_path / name
    torch.save(state, path, _use_new_zipfile_serialization=not legacy)
    return path


def a3c_module(**model_config):
    torch.manual_seed(0)
    return NavigationRLModule(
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
        actor, critic, hidden = basemodel_step(state, visual[:, t], glove[:, t], probs, hidden)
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


def savn_module_state(keep_unused=True):
    """The state-dict keys and shapes of the SAVN module (H2's SAVNRLModule, not imported).

    The agreed layout: the A3C module's keys, plus SAVN's learned loss under
    ``_learned_loss.<SAVN's ll_* key>`` with SAVN's shapes; ``keep_unused``
    False: a learned loss that holds only what SAVN's ``learned_loss`` reads.
    """
    state = dict(a3c_module().state_dict())
    for key, value in SavnModel().state_dict().items():
        if key.startswith("ll_") and (keep_unused or ".ll_conv1." in key):
            state[f"_learned_loss.{key}"] = torch.zeros_like(value)
    return state


def test_a_savn_file_maps_its_learned_loss_under_the_modules_learned_loss():
    state = randomized(SavnModel(), seed=5)
    ll_keys = [k for k in state if k.startswith("ll_")]
    # SAVN's names: ll_key, ll_linear and the two temporal blocks' two convs.
    assert len(ll_keys) == 12 and "ll_tc.ll_temporal_block1.ll_conv1.weight" in ll_keys
    mapped = map_savn_state_dict(state, savn_module_state(), "savn_pretrained.dat")
    assert set(mapped) == set(savn_module_state())
    for key in ll_keys:
        torch.testing.assert_close(mapped[f"_learned_loss.{key}"], state[key], rtol=0, atol=0)
    for savn_key, key in BASEMODEL_KEYS.items():
        torch.testing.assert_close(mapped[key], state[savn_key], rtol=0, atol=0)
    # TCN(6, [10, 1], kernel 2): 6 window steps in, 10 channels, then 1.
    assert mapped["_learned_loss.ll_tc.ll_temporal_block0.ll_conv1.weight"].shape == (10, 6, 2)
    assert mapped["_learned_loss.ll_tc.ll_temporal_block1.ll_conv1.weight"].shape == (1, 10, 2)


def test_a_learned_loss_without_savns_unused_layers_drops_them():
    state = randomized(SavnModel(), seed=6)
    mapped = map_savn_state_dict(state, savn_module_state(keep_unused=False))
    landed = {k.removeprefix("_learned_loss.") for k in mapped if k.startswith("_learned_loss.")}
    assert landed == {k for k in state if k.startswith("ll_tc.") and ".ll_conv1." in k}


def test_a_savn_file_for_another_window_names_the_learned_loss_shapes():
    state = randomized(SavnModel(num_steps=5), seed=7)  # SAVN's TCN takes num_steps channels
    with pytest.raises(SavnWeightsError) as caught:
        map_savn_state_dict(state, savn_module_state(), "savn_pretrained.dat")
    message = str(caught.value)
    assert "\n" not in message
    assert (
        "_learned_loss.ll_tc.ll_temporal_block0.ll_conv1.weight (10, 5, 2) vs the module's (10, 6, 2)"
        in message
    )
