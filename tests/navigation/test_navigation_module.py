"""SAVN's navigation model as NavigationRLModule: NavigationEncoder -> LSTM -> policy + critic.

Fast, no Ray: shapes for features and frames, the previous-action-probabilities
state, exactness against SAVN's literal embedding, dropout modes, SAVN's
parameter count, config errors, and a forward pass on NavigationEnv's
observations (the tiny SAVN-format dataset of tests/navigation).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns

from dve_rllib.models.columns import DVEColumns
from dve_rllib.navigation.module import NavigationEncoder, NavigationRLModule

ACTIONS = gym.spaces.Discrete(6)
TARGET = gym.spaces.Box(-np.inf, np.inf, (300,), np.float32)
PREVIOUS = gym.spaces.Box(0.0, 1.0, (7,), np.float32)
FEATURES = gym.spaces.Dict(
    {
        "visual": gym.spaces.Box(-np.inf, np.inf, (512, 7, 7), np.float32),
        "target": TARGET,
        "previous_action": PREVIOUS,
    }
)
FRAMES = gym.spaces.Dict(
    {
        "visual": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
        "target": TARGET,
        "previous_action": PREVIOUS,
    }
)
SMALL = {"lstm_cell_size": 32, "cnn_channels": (4, 8, 8)}


def make_module(obs_space=FEATURES, **model_config):
    torch.manual_seed(0)
    return NavigationRLModule(
        observation_space=obs_space,
        action_space=ACTIONS,
        model_config={**SMALL, **model_config},
    )


def random_obs(obs_space, batch_size, seq_len, seed=0):
    rng = np.random.default_rng(seed)
    visual = obs_space["visual"]
    shape = (batch_size, seq_len, *visual.shape)
    if visual.dtype == np.uint8:
        frames = rng.integers(0, 256, shape, dtype=np.uint8)
    else:
        frames = rng.random(shape, dtype=np.float32)
    previous = np.zeros((batch_size, seq_len, 7), np.float32)
    previous[..., 6] = 1.0
    return {
        "visual": torch.from_numpy(frames),
        "target": torch.from_numpy(rng.standard_normal((batch_size, seq_len, 300), np.float32)),
        "previous_action": torch.from_numpy(previous),
    }


def initial_state(module, batch_size):
    return {
        k: torch.from_numpy(v).unsqueeze(0).repeat(batch_size, 1)
        for k, v in module.get_initial_state().items()
    }


def make_batch(module, batch_size, seq_len, seed=0, state=None):
    obs = random_obs(module.observation_space, batch_size, seq_len, seed)
    state = initial_state(module, batch_size) if state is None else state
    return {Columns.OBS: obs, Columns.STATE_IN: state}


def slice_batch(batch, start, stop, state):
    obs = {k: v[:, start:stop] for k, v in batch[Columns.OBS].items()}
    return {Columns.OBS: obs, Columns.STATE_IN: state}


@pytest.mark.parametrize("obs_space", [FEATURES, FRAMES], ids=["features", "frames"])
def test_train_forward_shapes(obs_space):
    module = make_module(obs_space, dve_value_head="dve", dve_num_heads=3)
    assert isinstance(module._encoder, NavigationEncoder)  # "auto" picked it
    assert (module._encoder.frames is None) == (obs_space is FEATURES)
    out = module.forward_train(make_batch(module, 3, 4))
    assert out[Columns.ACTION_DIST_INPUTS].shape == (3, 4, 6)
    assert out[Columns.EMBEDDINGS]["features"].shape == (3, 4, 64 * 7 * 7)
    assert out[Columns.EMBEDDINGS]["latent"].shape == (3, 4, 32)
    assert out[DVEColumns.ALPHA].shape == (3, 4, 3)
    assert {k: tuple(v.shape) for k, v in out[Columns.STATE_OUT].items()} == {
        "h": (3, 32),
        "c": (3, 32),
        "prev_probs": (3, 6),
    }


@pytest.mark.parametrize("value_head, num_heads", [("scalar", 1), ("dve", 4)])
def test_critic_scalar_and_dve(value_head, num_heads):
    module = make_module(dve_value_head=value_head, dve_num_heads=4)
    assert module._value_head.num_heads == num_heads
    out = module.forward_train(make_batch(module, 2, 3))
    alpha, mu = out[DVEColumns.ALPHA], out[DVEColumns.MU]
    assert alpha.shape == mu.shape == (2, 3, num_heads)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(2, 3))
    values = module.compute_values({}, embeddings=out[Columns.EMBEDDINGS])
    torch.testing.assert_close(values, (alpha * mu).sum(-1))


def test_initial_prev_probs_are_zeros_and_state_out_is_softmax_of_logits():
    module = make_module(nav_dropout=0.0)
    state = module.get_initial_state()
    assert set(state) == {"h", "c", "prev_probs"}
    np.testing.assert_array_equal(state["prev_probs"], np.zeros(6, np.float32))
    out = module.forward_exploration(make_batch(module, 2, 1))
    logits = out[Columns.ACTION_DIST_INPUTS]
    torch.testing.assert_close(
        out[Columns.STATE_OUT]["prev_probs"], torch.softmax(logits[:, -1], -1)
    )


def test_prev_probs_feed_the_next_step_and_carry_across_sequences():
    module = make_module(nav_dropout=0.0, dve_value_head="dve")
    whole = make_batch(module, 2, 5, seed=1)
    # Step by step, as an env runner samples (T = 1, STATE_OUT -> STATE_IN).
    state, stepped = whole[Columns.STATE_IN], []
    for t in range(5):
        out = module.forward_exploration(slice_batch(whole, t, t + 1, state))
        stepped.append(out[Columns.ACTION_DIST_INPUTS])
        state = out[Columns.STATE_OUT]
    out_whole = module.forward_train(whole)
    torch.testing.assert_close(torch.cat(stepped, 1), out_whole[Columns.ACTION_DIST_INPUTS])
    for key in ("h", "c", "prev_probs"):
        torch.testing.assert_close(state[key], out_whole[Columns.STATE_OUT][key])
    # The probabilities matter: the same h, c with zero prev_probs change the logits.
    first = module.forward_train(slice_batch(whole, 0, 3, whole[Columns.STATE_IN]))
    carried = first[Columns.STATE_OUT]
    zeroed = dict(carried, prev_probs=torch.zeros_like(carried["prev_probs"]))
    logits = module.forward_train(slice_batch(whole, 3, 5, carried))[Columns.ACTION_DIST_INPUTS]
    torch.testing.assert_close(logits, out_whole[Columns.ACTION_DIST_INPUTS][:, 3:])
    other = module.forward_train(slice_batch(whole, 3, 5, zeroed))[Columns.ACTION_DIST_INPUTS]
    assert not torch.allclose(other, logits)


def test_lstm_cell_steps_equal_the_module_lstm_in_values_and_gradients():
    # The encoder steps the LSTM's weights through torch.lstm_cell (faster with
    # gradients); SAVN's step through the nn.LSTM module itself must agree.
    module = make_module(nav_dropout=0.0)
    batch = make_batch(module, 3, 4, seed=3)
    params = [module._lstm.weight_ih_l0, module._lstm.bias_hh_l0, module._encoder.conv1.weight]
    latent = module.forward_train(batch)[Columns.EMBEDDINGS]["latent"]
    grads = torch.autograd.grad(latent.square().sum(), params)

    obs, state = batch[Columns.OBS], batch[Columns.STATE_IN]
    flat = {k: obs[k].reshape(12, *obs[k].shape[2:]) for k in ("visual", "target")}
    pre = module._encoder.observation_part(flat)
    pre = pre.reshape(3, 4, *pre.shape[1:])
    h, c, probs = state["h"].unsqueeze(0), state["c"].unsqueeze(0), state["prev_probs"]
    steps = []
    for t in range(4):
        x = module._encoder.action_part(pre[:, t], probs)
        y, (h, c) = module._lstm(x.unsqueeze(1), (h, c))
        probs = torch.softmax(module._pi(y[:, 0]), -1)
        steps.append(y[:, 0])
    reference = torch.stack(steps, 1)
    torch.testing.assert_close(latent, reference)
    ref_grads = torch.autograd.grad(reference.square().sum(), params)
    for got, want in zip(grads, ref_grads, strict=True):
        assert got.abs().sum() > 0
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("obs_space", [FEATURES, FRAMES], ids=["features", "frames"])
def test_split_embedding_equals_savn_concatenation(obs_space):
    encoder = NavigationEncoder(obs_space, num_actions=6, frame_channels=(4, 8, 8)).eval()
    obs = {k: v[:, 0] for k, v in random_obs(obs_space, 3, 1, seed=2).items()}
    probs = torch.softmax(torch.randn(3, 6), -1)
    # SAVN's BaseModel.embedding, literally (eval mode: dropout is the identity).
    visual = obs["visual"] if encoder.frames is None else encoder.frames(obs["visual"])
    image = torch.relu(encoder.conv1(visual))
    glove = torch.relu(encoder.embed_glove(obs["target"])).view(3, 64, 1, 1).repeat(1, 1, 7, 7)
    action = torch.relu(encoder.embed_action(probs)).view(3, 10, 1, 1).repeat(1, 1, 7, 7)
    x = torch.relu(encoder.pointwise(torch.cat((image, glove, action), dim=1)))
    torch.testing.assert_close(encoder(obs, probs), x.view(3, -1))


def test_uint8_frames_are_scaled_inside():
    module = make_module(FRAMES, nav_dropout=0.0)
    batch = make_batch(module, 2, 2)
    obs = dict(batch[Columns.OBS], visual=batch[Columns.OBS]["visual"].float() / 255.0)
    torch.testing.assert_close(
        module.forward_train(batch)[Columns.ACTION_DIST_INPUTS],
        module.forward_train(dict(batch, **{Columns.OBS: obs}))[Columns.ACTION_DIST_INPUTS],
    )


def test_padded_steps_skip_the_visual_convs_without_changing_valid_outputs():
    module = make_module(nav_dropout=0.0, dve_value_head="dve")
    batch = make_batch(module, 3, 5, seed=4)
    seq_lens = torch.tensor([5, 2, 3])
    padded = dict(batch, **{Columns.SEQ_LENS: seq_lens})
    valid = torch.arange(5).unsqueeze(0) < seq_lens.unsqueeze(1)
    calls = []
    hook = module._encoder.conv1.register_forward_hook(lambda m, i, o: calls.append(len(o)))
    full, skipped = module.forward_train(batch), module.forward_train(padded)
    hook.remove()
    assert calls == [15, 10]
    for key in (Columns.ACTION_DIST_INPUTS, DVEColumns.ALPHA, DVEColumns.MU):
        torch.testing.assert_close(skipped[key][valid], full[key][valid])
    torch.testing.assert_close(
        module.compute_values(padded)[valid], module.compute_values(batch)[valid]
    )


def test_the_recurrent_loop_steps_only_the_rows_inside_their_sequence():
    """Padded slots cost no LSTM step; valid outputs, gradients and state_out as if unpadded."""
    module = make_module(nav_dropout=0.0, dve_value_head="dve")
    seq_lens = torch.tensor([2, 5, 1, 3])
    batch = make_batch(module, 4, 5, seed=5)
    padded = dict(batch, **{Columns.SEQ_LENS: seq_lens})
    valid = torch.arange(5).unsqueeze(0) < seq_lens.unsqueeze(1)
    stepped = []  # rows of every per-step policy call (the loop's; the [B, T] call is not)
    hook = module._pi.register_forward_hook(
        lambda m, i, o: stepped.append(len(o)) if o.dim() == 2 else None
    )
    out = module.forward_train(padded)
    hook.remove()
    assert stepped == [4, 3, 2, 1, 1]  # rows with length > t, for t = 0..4
    assert int(sum(stepped)) == int(seq_lens.sum())

    def valid_loss_and_grads(b):
        module.zero_grad()
        o = module.forward_train(b)
        loss = o[Columns.ACTION_DIST_INPUTS][valid].square().sum()
        loss = loss + module.compute_values(b, embeddings=o[Columns.EMBEDDINGS])[valid].sum()
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in module.named_parameters()}

    loss_full, grads_full = valid_loss_and_grads(batch)
    loss_padded, grads_padded = valid_loss_and_grads(padded)
    torch.testing.assert_close(loss_padded, loss_full)
    for name, grad in grads_full.items():
        torch.testing.assert_close(grads_padded[name], grad, msg=name)

    # Each row's state_out is its own state after its last valid step.
    state = batch[Columns.STATE_IN]
    for row, length in enumerate(seq_lens.tolist()):
        alone = {
            Columns.OBS: {k: v[row : row + 1, :length] for k, v in batch[Columns.OBS].items()},
            Columns.STATE_IN: {k: v[row : row + 1] for k, v in state.items()},
        }
        expected = module.forward_train(alone)[Columns.STATE_OUT]
        for key, value in expected.items():
            torch.testing.assert_close(out[Columns.STATE_OUT][key][row : row + 1], value)


def test_dropout_off_when_sampling_and_for_bootstrap_values_on_in_training():
    module = make_module(nav_dropout=0.5, dve_value_head="dve")
    batch = make_batch(module, 2, 3)
    explore = [module.forward_exploration(batch)[Columns.ACTION_DIST_INPUTS] for _ in range(2)]
    torch.testing.assert_close(explore[0], explore[1])
    train = [module.forward_train(batch)[Columns.ACTION_DIST_INPUTS] for _ in range(2)]
    assert not torch.allclose(train[0], train[1])
    assert module.training
    values = [module.compute_values(batch) for _ in range(2)]
    torch.testing.assert_close(values[0], values[1])
    assert module.training  # compute_values restored the mode it found
    module.eval()
    eval_logits = module._forward(batch)[Columns.ACTION_DIST_INPUTS]
    torch.testing.assert_close(eval_logits, explore[0])


def test_gradients_reach_every_embedding():
    module = make_module(FRAMES, dve_value_head="dve")
    out = module.forward_train(make_batch(module, 2, 3))
    values = module.compute_values({}, embeddings=out[Columns.EMBEDDINGS])
    (out[Columns.ACTION_DIST_INPUTS].sum() + values.sum()).backward()
    encoder = module._encoder
    for name, param in [
        ("frames", encoder.frames.stacks[0].conv.weight),
        ("conv1", encoder.conv1.weight),
        ("embed_glove", encoder.embed_glove.weight),
        # Only through prev_probs (zeros at step 0), i.e. through the time loop.
        ("embed_action", encoder.embed_action.weight),
        ("pointwise", encoder.pointwise.weight),
    ]:
        assert param.grad is not None and torch.count_nonzero(param.grad) > 0, name


def test_parameter_count_of_savn_configuration():
    module = make_module(lstm_cell_size=512, dve_value_head="scalar")
    conv1 = 512 * 64 + 64
    glove = 300 * 64 + 64
    action = 6 * 10 + 10
    pointwise = (64 + 64 + 10) * 64 + 64
    lstm = 4 * 512 * (64 * 7 * 7 + 512) + 2 * 4 * 512  # nn.LSTM has bias_ih and bias_hh
    actor, critic = 512 * 6 + 6, 512 + 1
    expected = conv1 + glove + action + pointwise + lstm + actor + critic
    assert expected == 7_539_853
    assert sum(p.numel() for p in module.parameters()) == expected
    assert sum(p.numel() for p in module._encoder.parameters()) == 61_062
    dve = make_module(lstm_cell_size=512, dve_value_head="dve", dve_num_heads=3)
    extra = 2 * (512 * 3 + 3) - critic  # mu and alpha layers instead of one scalar layer
    assert sum(p.numel() for p in dve.parameters()) == expected + extra


@pytest.mark.parametrize(
    "obs_space, model_config, message",
    [
        (FEATURES, {"nav_dropout": 1.0}, "nav_dropout"),
        (FEATURES, {"nav_dropout": -0.1}, "nav_dropout"),
        (FEATURES, {"nav_embed_dim": 0}, "nav_embed_dim"),
        (FEATURES, {"nav_action_embed_dim": 0}, "nav_action_embed_dim"),
        (FEATURES, {"use_lstm": False}, "use_lstm"),
        (FEATURES, {"encoder": "impala_cnn"}, "encoder"),
        (FEATURES, {"encoder": "vit"}, "encoder"),
        (gym.spaces.Box(0, 1, (5,), np.float32), {"encoder": "navigation"}, "visual"),
        (FRAMES, {"cnn_channels": (4, 8, 8, 8)}, "cnn_channels"),
    ],
)
def test_bad_model_config_is_refused(obs_space, model_config, message):
    with pytest.raises(ValueError, match=message):
        make_module(obs_space, **model_config)


def test_module_on_navigation_env_observations(tmp_path, write_tiny_savn_dataset):
    from dve_rllib.navigation import env as nav_env

    tiny = write_tiny_savn_dataset(tmp_path)
    nav_env.clear_backend_cache()
    try:
        env = nav_env.NavigationEnv(tiny.config())
        module = NavigationRLModule(
            observation_space=env.observation_space,
            action_space=env.action_space,
            model_config={"lstm_cell_size": 512, "dve_value_head": "dve", "dve_num_heads": 3},
        )
        assert isinstance(module._encoder, NavigationEncoder)
        obs, _ = env.reset(seed=0)
        state = initial_state(module, 1)
        observations = [obs]
        for _ in range(3):
            # Sample as an env runner does: one step, STATE_OUT back in as STATE_IN.
            step_obs = {k: torch.from_numpy(np.asarray(v))[None, None] for k, v in obs.items()}
            out = module.forward_exploration({Columns.OBS: step_obs, Columns.STATE_IN: state})
            state = out[Columns.STATE_OUT]
            action = int(torch.argmax(out[Columns.ACTION_DIST_INPUTS][0, 0]))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
            observations.append(obs)
        seq = {
            k: torch.from_numpy(np.stack([o[k] for o in observations]))[None]
            for k in observations[0]
        }
        train_out = module.forward_train(
            {Columns.OBS: seq, Columns.STATE_IN: initial_state(module, 1)}
        )
        assert train_out[Columns.ACTION_DIST_INPUTS].shape == (1, len(observations), 6)
        assert torch.isfinite(train_out[Columns.ACTION_DIST_INPUTS]).all()
        torch.testing.assert_close(
            train_out[DVEColumns.ALPHA].sum(-1), torch.ones(1, len(observations))
        )
    finally:
        nav_env.clear_backend_cache()
