"""SAVN's inner step and learned loss in plain torch (dve_rllib.navigation.savn.adaptation); no Ray.

Hand-computed values for two inner steps, the learned loss against a literal
causal convolution written out here, SAVN's parameter names, and a
finite-difference check of the meta-gradient through two inner steps.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.func import functional_call

from dve_rllib.navigation.savn.adaptation import (
    EpisodeAdaptations,
    LearnedLoss,
    TemporalConvNet,
    inner_step,
    interaction_loss,
    sgd_step,
)


def test_two_inner_steps_by_hand():
    # y = w x + b on x = 3 with w = 2, b = 1; the inner loss is y^2, lr 0.01.
    # Step 1: y = 7, dL/dw = 2 y x = 42, dL/db = 2 y = 14 -> w = 1.58, b = 0.86.
    # Step 2: y = 1.58 * 3 + 0.86 = 5.6, dL/dw = 33.6, dL/db = 11.2 -> w = 1.244, b = 0.748.
    linear = nn.Linear(1, 1).double()
    with torch.no_grad():
        linear.weight.fill_(2.0)
        linear.bias.fill_(1.0)
    x = torch.tensor([[3.0]], dtype=torch.float64)
    params = dict(linear.named_parameters())
    steps = []
    for _ in range(2):
        loss = functional_call(linear, params, (x,)).pow(2).sum()
        params = inner_step(loss, params, 0.01, create_graph=True)
        steps.append({name: float(p.detach()) for name, p in params.items()})
    assert steps[0] == pytest.approx({"weight": 1.58, "bias": 0.86}, abs=1e-12)
    assert steps[1] == pytest.approx({"weight": 1.244, "bias": 0.748}, abs=1e-12)
    # No module weight was written.
    assert float(linear.weight) == 2.0 and float(linear.bias) == 1.0
    # With create_graph the adapted weight is a function of the initial one:
    # w2 = w1 - lr * 2 x (w1 x + b1), so dw2/dw0 = (1 - 2 lr x^2) dw1/dw0 - 2 lr x db1/dw0 and
    # dw1/dw0 = 1 - 2 lr x^2 = 0.82, db1/dw0 = -2 lr x = -0.06: dw2/dw0 = 0.82^2 + 0.06 * 0.06.
    (grad,) = torch.autograd.grad(params["weight"].sum(), linear.weight)
    assert float(grad) == pytest.approx(0.82**2 + 0.06 * 0.06, abs=1e-12)


def test_inner_step_without_graph_gives_the_same_numbers_and_no_graph():
    linear = nn.Linear(2, 1)
    params = dict(linear.named_parameters())
    x = torch.tensor([[1.0, -2.0]])
    loss = functional_call(linear, params, (x,)).pow(2).sum()
    with_graph = inner_step(loss, params, 0.1, create_graph=True)
    loss = functional_call(linear, params, (x,)).pow(2).sum()
    without = inner_step(loss, params, 0.1, create_graph=False)
    for name in params:
        torch.testing.assert_close(with_graph[name].detach(), without[name].detach())
    assert with_graph["weight"].grad_fn is not None


def test_sgd_step_keeps_parameters_without_gradient_and_checks_counts():
    a, b = torch.ones(2), torch.zeros(3)
    out = sgd_step({"a": a, "b": b}, [torch.full((2,), 4.0), None], 0.5)
    torch.testing.assert_close(out["a"], torch.full((2,), -1.0))
    assert out["b"] is b
    with pytest.raises(ValueError, match="2 parameters but 1 gradients"):
        sgd_step({"a": a, "b": b}, [None], 0.5)


def causal_conv(x, weight, bias, dilation):
    """out[o, i] = bias[o] + sum_{c, k} weight[o, c, k] x[c, i - (K - 1 - k) dilation], zeros before 0."""
    channels_out, channels_in, kernel = weight.shape
    length = x.shape[1]
    out = torch.zeros(channels_out, length, dtype=x.dtype)
    for o in range(channels_out):
        for i in range(length):
            total = bias[o].clone()
            for c in range(channels_in):
                for k in range(kernel):
                    j = i - (kernel - 1 - k) * dilation
                    if j >= 0:
                        total = total + weight[o, c, k] * x[c, j]
            out[o, i] = total
    return out


def test_learned_loss_is_the_norm_of_savns_causal_tcn_over_the_window():
    torch.manual_seed(0)
    loss_net = LearnedLoss(num_steps=3, feature_size=5).double()
    window = torch.randn(3, 5, dtype=torch.float64)  # steps are the TCN's channels
    block0 = loss_net.ll_tc.ll_temporal_block0.ll_conv1
    block1 = loss_net.ll_tc.ll_temporal_block1.ll_conv1
    hidden = nn.functional.leaky_relu(causal_conv(window, block0.weight, block0.bias, 1))
    out = nn.functional.leaky_relu(causal_conv(hidden, block1.weight, block1.bias, 2))
    expected = out[0].pow(2).sum().sqrt()
    torch.testing.assert_close(loss_net(window), expected)
    # A batch of windows gives each window's loss.
    batch = torch.stack([window, 2 * window])
    torch.testing.assert_close(loss_net(batch)[0], expected)
    # interaction_loss reads the rows [h_t, probs_t].
    torch.testing.assert_close(interaction_loss(loss_net, window[:, :3], window[:, 3:]), expected)


def test_learned_loss_has_savns_parameter_names_and_shapes():
    loss_net = LearnedLoss(num_steps=6, feature_size=518)
    shapes = {name: tuple(p.shape) for name, p in loss_net.named_parameters()}
    assert shapes == {
        "ll_key.weight": (518, 518),
        "ll_key.bias": (518,),
        "ll_linear.weight": (518, 518),
        "ll_linear.bias": (518,),
        "ll_tc.ll_temporal_block0.ll_conv1.weight": (10, 6, 2),
        "ll_tc.ll_temporal_block0.ll_conv1.bias": (10,),
        "ll_tc.ll_temporal_block0.ll_conv2.weight": (10, 10, 2),
        "ll_tc.ll_temporal_block0.ll_conv2.bias": (10,),
        "ll_tc.ll_temporal_block1.ll_conv1.weight": (1, 10, 2),
        "ll_tc.ll_temporal_block1.ll_conv1.bias": (1,),
        "ll_tc.ll_temporal_block1.ll_conv2.weight": (1, 1, 2),
        "ll_tc.ll_temporal_block1.ll_conv2.bias": (1,),
    }
    assert isinstance(loss_net.ll_tc, TemporalConvNet)


def test_learned_loss_refuses_a_window_of_another_shape():
    loss_net = LearnedLoss(num_steps=6, feature_size=8)
    with pytest.raises(
        ValueError, match=r"a window must be \[6, 8\] \(steps, features\), got \(5, 8\)"
    ):
        loss_net(torch.zeros(5, 8))
    with pytest.raises(ValueError, match="num_steps 0"):
        LearnedLoss(num_steps=0, feature_size=8)


class _TinyPolicy(nn.Module):
    """x -> h = tanh(W x) -> logits = U h: the window rows are [h, softmax(logits)]."""

    def __init__(self):
        super().__init__()
        self.hidden = nn.Linear(3, 4)
        self.pi = nn.Linear(4, 2)

    def forward(self, x):
        h = torch.tanh(self.hidden(x))
        return h, self.pi(h)


def _meta_objective(policy, loss_net, theta0, phi, windows, x_outer, lr):
    """Two inner steps on the learned loss, then an outer loss with the adapted parameters."""
    params = dict(theta0)
    for x in windows:
        h, logits = functional_call(policy, params, (x,))
        inner = functional_call(loss_net, phi, (torch.cat([h, torch.softmax(logits, -1)], -1),))
        params = inner_step(inner, params, lr, create_graph=True)
    _, logits = functional_call(policy, params, (x_outer,))
    return torch.log_softmax(logits, -1)[:, 0].sum()


def test_meta_gradient_matches_finite_differences():
    torch.manual_seed(1)
    policy = _TinyPolicy().double()
    loss_net = LearnedLoss(num_steps=2, feature_size=6).double()
    windows = [torch.randn(2, 3, dtype=torch.float64) for _ in range(2)]
    x_outer = torch.randn(3, 3, dtype=torch.float64)
    lr = 0.5  # large, so that the inner steps' second-order terms matter
    theta0 = {n: p.detach().clone().requires_grad_() for n, p in policy.named_parameters()}
    # The learned loss's parameters that its forward reads (ll_key, ll_linear, ll_conv2 are not).
    used = [n for n, _ in loss_net.named_parameters() if ".ll_conv1." in n]
    phi = {n: p.detach().clone().requires_grad_() for n, p in loss_net.named_parameters()}

    objective = _meta_objective(policy, loss_net, theta0, phi, windows, x_outer, lr)
    leaves = {**{f"theta.{n}": p for n, p in theta0.items()}, **{f"phi.{n}": phi[n] for n in used}}
    grads = dict(zip(leaves, torch.autograd.grad(objective, list(leaves.values())), strict=True))
    assert any(float(g.abs().max()) > 1e-4 for n, g in grads.items() if n.startswith("phi."))

    eps = 1e-6
    for name, leaf in leaves.items():
        numeric = torch.zeros_like(leaf)
        flat = numeric.view(-1)
        for i in range(leaf.numel()):
            values = []
            for shift in (eps, -2 * eps):
                with torch.no_grad():
                    leaf.view(-1)[i] += shift
                # The inner steps differentiate, so the objective runs with autograd on.
                objective = _meta_objective(policy, loss_net, theta0, phi, windows, x_outer, lr)
                values.append(float(objective.detach()))
            with torch.no_grad():
                leaf.view(-1)[i] += eps
            flat[i] = (values[0] - values[1]) / (2 * eps)
        torch.testing.assert_close(grads[name], numeric, rtol=1e-5, atol=1e-7, msg=name)


def test_episode_adaptations_copy_the_weights_and_check_the_step():
    weight = nn.Parameter(torch.ones(2))
    adaptations = EpisodeAdaptations()
    first = adaptations.start(0, {"w": weight})
    assert first.params["w"] is not weight and torch.equal(first.params["w"], weight)
    first.next_t = 1
    assert adaptations.at(0, 1) is first
    with pytest.raises(RuntimeError, match="row 0 is at episode step 3, but this module last"):
        adaptations.at(0, 3)
    with pytest.raises(RuntimeError, match="row 1 is at episode step 2.*at step None"):
        adaptations.at(1, 2)

    first.window.append((torch.zeros(1), torch.zeros(1)))
    first.adapted({"w": first.params["w"] * 2})
    assert first.num_inner_steps == 1 and first.window == [] and first.state is None
    assert torch.equal(first.params["w"], 2 * weight) and first.params["w"].is_leaf

    adaptations.start(1, {"w": weight})
    adaptations.keep_rows(1)
    assert len(adaptations) == 1
