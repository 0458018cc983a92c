"""The default module on Box spaces (ProcGenRLModule): shapes, LSTM state across sequence boundaries, masks, no_grad values."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns

from dve_rllib.models.columns import DVEColumns
from dve_rllib.models.spec import ActorCriticRLModuleSpec

FRAMES = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
VECTORS = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
ACTIONS = gym.spaces.Discrete(15)
SMALL_CNN = {"cnn_channels": (4, 8, 8), "cnn_out_dim": 32, "lstm_cell_size": 16}


def make_module(obs_space=FRAMES, inference_only=False, **model_config):
    torch.manual_seed(0)
    return ActorCriticRLModuleSpec(
        observation_space=obs_space,
        action_space=ACTIONS,
        inference_only=inference_only,
        model_config={**SMALL_CNN, **model_config},
    ).build()


def frames_batch(module, batch_size, seq_len, seed=0, state=None):
    rng = np.random.default_rng(seed)
    obs = torch.from_numpy(rng.integers(0, 256, (batch_size, seq_len, 64, 64, 3), dtype=np.uint8))
    if state is None:
        init = module.get_initial_state()
        state = {k: torch.from_numpy(v).unsqueeze(0).repeat(batch_size, 1) for k, v in init.items()}
    return {Columns.OBS: obs, Columns.STATE_IN: state}


@pytest.mark.parametrize("value_head, num_heads", [("scalar", 1), ("dve", 3)])
def test_train_forward_shapes(value_head, num_heads):
    module = make_module(dve_value_head=value_head, dve_num_heads=3)
    out = module.forward_train(frames_batch(module, 4, 6))
    assert out[Columns.ACTION_DIST_INPUTS].shape == (4, 6, 15)
    assert out[DVEColumns.ALPHA].shape == (4, 6, num_heads)
    assert out[DVEColumns.MU].shape == (4, 6, num_heads)
    assert out[Columns.STATE_OUT]["h"].shape == (4, 16)
    values = module.compute_values({}, embeddings=out[Columns.EMBEDDINGS])
    assert values.shape == (4, 6)
    torch.testing.assert_close(values, (out[DVEColumns.ALPHA] * out[DVEColumns.MU]).sum(-1))


def test_lstm_state_carries_across_sequence_boundaries():
    module = make_module(dve_value_head="dve")
    whole = frames_batch(module, 2, 8, seed=3)
    first = {Columns.OBS: whole[Columns.OBS][:, :5], Columns.STATE_IN: whole[Columns.STATE_IN]}
    out_first = module.forward_train(first)
    second = {
        Columns.OBS: whole[Columns.OBS][:, 5:],
        Columns.STATE_IN: out_first[Columns.STATE_OUT],
    }
    out_second = module.forward_train(second)
    out_whole = module.forward_train(whole)
    chunked = torch.cat([out_first[DVEColumns.ALPHA], out_second[DVEColumns.ALPHA]], dim=1)
    torch.testing.assert_close(chunked, out_whole[DVEColumns.ALPHA])
    torch.testing.assert_close(
        torch.cat(
            [out_first[Columns.ACTION_DIST_INPUTS], out_second[Columns.ACTION_DIST_INPUTS]], 1
        ),
        out_whole[Columns.ACTION_DIST_INPUTS],
    )
    # And the state really matters: a zero state gives different outputs.
    fresh = {Columns.OBS: second[Columns.OBS], Columns.STATE_IN: first[Columns.STATE_IN]}
    assert not torch.allclose(
        module.forward_train(fresh)[DVEColumns.ALPHA], out_second[DVEColumns.ALPHA]
    )


def test_padded_steps_skip_the_cnn_without_changing_valid_outputs():
    module = make_module(dve_value_head="dve")
    batch = frames_batch(module, 3, 6, seed=5)
    seq_lens = torch.tensor([6, 2, 4])
    padded = dict(batch, **{Columns.SEQ_LENS: seq_lens})
    valid = torch.arange(6).unsqueeze(0) < seq_lens.unsqueeze(1)
    full = module.forward_train(batch)
    skipped = module.forward_train(padded)
    for key in (Columns.ACTION_DIST_INPUTS, DVEColumns.ALPHA, DVEColumns.MU):
        torch.testing.assert_close(skipped[key][valid], full[key][valid])
    # Padded slots saw zero features, not the frames.
    assert torch.count_nonzero(skipped[Columns.EMBEDDINGS]["features"][~valid]) == 0
    torch.testing.assert_close(
        module.compute_values(padded)[valid], module.compute_values(batch)[valid]
    )


def test_compute_values_without_embeddings_builds_no_graph():
    module = make_module(dve_value_head="dve")
    batch = frames_batch(module, 2, 3)
    assert not module.compute_values(batch).requires_grad
    out = module.forward_train(batch)
    with_graph = module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
    assert with_graph.requires_grad
    torch.testing.assert_close(with_graph.detach(), module.compute_values(batch))


def test_uint8_frames_are_scaled_inside():
    module = make_module(dve_value_head="scalar")
    batch = frames_batch(module, 2, 3)
    as_float = dict(batch, **{Columns.OBS: batch[Columns.OBS].float() / 255.0})
    torch.testing.assert_close(
        module.forward_train(batch)[Columns.ACTION_DIST_INPUTS],
        module.forward_train(as_float)[Columns.ACTION_DIST_INPUTS],
    )


# The inference-only copy (both encoders): tests/models/test_inference_only.py.


def test_mu_input_cnn_reads_encoder_features():
    module = make_module(dve_value_head="dve", dve_mu_input="cnn", dve_num_heads=2)
    assert module._value_head.mu.in_features == 32  # cnn_out_dim, not the LSTM size 16
    out = module.forward_train(frames_batch(module, 2, 3))
    assert out[DVEColumns.MU].shape == (2, 3, 2)


def test_mlp_encoder_without_lstm_for_vectors():
    module = make_module(obs_space=VECTORS, use_lstm=False, dve_value_head="dve", mlp_hiddens=(8,))
    assert module.get_initial_state() == {}
    assert not module.is_stateful()
    out = module.forward_train({Columns.OBS: torch.randn(7, 5)})
    assert out[Columns.ACTION_DIST_INPUTS].shape == (7, 15)
    assert out[DVEColumns.ALPHA].shape == (7, 3)


def test_model_config_defaults_are_exposed_for_rllib_connectors():
    module = make_module()
    assert module.model_config["max_seq_len"] == 32
    assert module.model_config["cnn_channels"] == (4, 8, 8)


@pytest.mark.parametrize(
    "model_config, message",
    [
        ({"dve_value_head": "gmm"}, "dve_value_head"),
        ({"dve_num_heads": 0}, "dve_num_heads"),
        ({"dve_mu_input": "state"}, "dve_mu_input"),
        ({"encoder": "resnet"}, "encoder"),
        ({"cnn_compute_dtype": "float16"}, "cnn_compute_dtype"),
        ({"values_from_rollout": "yes"}, "values_from_rollout"),
        ({"value_pass_chunk_frames": 0}, "value_pass_chunk_frames"),
    ],
)
def test_bad_model_config_is_refused(model_config, message):
    with pytest.raises(ValueError, match=message):
        make_module(**model_config)


def test_bfloat16_cnn_is_close_to_float32():
    reference = make_module(dve_value_head="dve", cnn_compute_dtype="float32")
    mixed = make_module(dve_value_head="dve", cnn_compute_dtype="bfloat16")
    mixed.load_state_dict(reference.state_dict())
    batch = frames_batch(reference, 2, 3)
    out_ref = reference.forward_train(batch)
    out_mixed = mixed.forward_train(batch)
    assert out_mixed[Columns.EMBEDDINGS]["features"].dtype == torch.float32
    torch.testing.assert_close(
        out_mixed[Columns.ACTION_DIST_INPUTS],
        out_ref[Columns.ACTION_DIST_INPUTS],
        atol=0.05,
        rtol=0.05,
    )
    assert reference.model_config["cnn_compute_dtype"] == "float32"
    assert make_module().model_config["cnn_compute_dtype"] == "auto"


def test_a_chunked_value_pass_gives_the_values_of_one_pass():
    # float32: bfloat16 kernels may round differently for other batch sizes.
    whole = make_module(
        dve_value_head="dve", value_pass_chunk_frames=10_000, cnn_compute_dtype="float32"
    )
    chunked = make_module(
        dve_value_head="dve", value_pass_chunk_frames=6, cnn_compute_dtype="float32"
    )
    chunked.load_state_dict(whole.state_dict())
    batch = frames_batch(whole, 5, 3)
    batch[Columns.SEQ_LENS] = torch.tensor([3, 1, 2, 3, 3])
    chunks = list(chunked._row_chunks(batch))
    assert [c[Columns.OBS].shape[0] for c in chunks] == [2, 2, 1]
    torch.testing.assert_close(chunked.compute_values(batch), whole.compute_values(batch))


def test_values_from_rollout_keeps_the_critic_on_env_runners_and_returns_v():
    learner_module = make_module(dve_value_head="dve", values_from_rollout=True)
    runner_module = make_module(dve_value_head="dve", values_from_rollout=True, inference_only=True)
    runner_module.set_state(learner_module.get_state(inference_only=True))
    batch = frames_batch(runner_module, 3, 1)
    out = runner_module.forward_exploration(batch)
    torch.testing.assert_close(out[Columns.VF_PREDS], learner_module.compute_values(batch))
    assert Columns.STATE_OUT in out and not out[Columns.VF_PREDS].requires_grad
    # Without the option the env runners drop the critic and return no values.
    plain = make_module(dve_value_head="dve", inference_only=True)
    assert not hasattr(plain, "_value_head")
    assert Columns.VF_PREDS not in plain.forward_exploration(batch)


def test_module_defaults_come_from_the_options_table():
    from dve_rllib.options import MODULE_DEFAULTS

    module = make_module()
    for key, value in MODULE_DEFAULTS.items():
        assert module.model_config[key] == value
    assert module._value_head.num_heads == 1  # the scalar critic of the baseline
