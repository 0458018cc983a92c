"""ppo2's value clipping, advantage normalisation and the clipped surrogate, by hand."""

import math

import pytest
import torch

from dve_rllib.ppo_losses import clipped_surrogate, normalize_advantages, value_loss

V = torch.tensor([1.0, 2.0, 0.0])
V_OLD = torch.tensor([0.5, 2.5, 0.0])
R = torch.tensor([3.0, 2.0, -1.0])


def test_plain_squared_error():
    torch.testing.assert_close(
        value_loss(V, R, mode="none", clip=0.2), torch.tensor([4.0, 0.0, 1.0])
    )


def test_rllib_clamps_the_squared_error():
    loss = value_loss(V, R, mode="rllib", clip=2.5)
    torch.testing.assert_close(loss, torch.tensor([2.5, 0.0, 1.0]))


def test_ppo2_takes_the_worse_of_the_plain_and_the_clipped_value():
    # V_clip = V_old + clip(V - V_old, -0.2, 0.2) = [0.7, 2.3, 0.0]
    # (V_clip - R)^2 = [5.29, 0.09, 1.0]; max with (V - R)^2 = [4, 0, 1]
    loss = value_loss(V, R, mode="ppo2", clip=0.2, old_values=V_OLD)
    torch.testing.assert_close(loss, torch.tensor([5.29, 0.09, 1.0]))


def test_ppo2_gradient_stops_where_the_clipped_value_is_worse():
    values = V.clone().requires_grad_(True)
    value_loss(values, R, mode="ppo2", clip=0.2, old_values=V_OLD).sum().backward()
    # Samples 0 and 1: the clipped term wins and does not depend on V.
    # Sample 2: V = V_old, inside the range: 2 (V - R) = 2.
    torch.testing.assert_close(values.grad, torch.tensor([0.0, 0.0, 2.0]))


def test_rllib_clamp_gives_no_gradient_beyond_its_bound():
    values = V.clone().requires_grad_(True)
    value_loss(values, R, mode="rllib", clip=2.5).sum().backward()
    # Sample 0 has error 4 > 2.5: cut. Sample 2: 2 (V - R) = 2.
    torch.testing.assert_close(values.grad, torch.tensor([0.0, 0.0, 2.0]))


def test_ppo2_on_the_dve_critic_v_is_the_attention_weighted_hypotheses():
    mu = torch.tensor([[1.0, 3.0]], requires_grad=True)
    alpha = torch.tensor([[0.5, 0.5]])
    values = (alpha * mu).sum(-1)  # V = 2.0
    target = torch.tensor([2.5])
    # Inside the clip range: V_old = 2.1, V - V_old = -0.1; loss (2 - 2.5)^2 = 0.25,
    # dL/dmu_i = 2 (V - R) alpha_i = -0.5.
    loss = value_loss(values, target, mode="ppo2", clip=0.2, old_values=torch.tensor([2.1]))
    loss.sum().backward()
    torch.testing.assert_close(loss, torch.tensor([0.25]))
    torch.testing.assert_close(mu.grad, torch.tensor([[-0.5, -0.5]]))
    # Clipped: V_old = 1.5, V_clip = 1.7, (1.7 - 2.5)^2 = 0.64 > 0.25: no gradient.
    mu.grad = None
    values = (alpha * mu).sum(-1)
    loss = value_loss(values, target, mode="ppo2", clip=0.2, old_values=torch.tensor([1.5]))
    loss.sum().backward()
    torch.testing.assert_close(loss, torch.tensor([0.64]))
    torch.testing.assert_close(mu.grad, torch.zeros(1, 2))


def test_value_loss_errors_name_the_problem():
    with pytest.raises(ValueError, match="needs the rollout's value predictions"):
        value_loss(V, R, mode="ppo2", clip=0.2)
    with pytest.raises(
        ValueError, match=r"value_clipping = 'huber'; allowed: \['ppo2', 'rllib', 'none'\]"
    ):
        value_loss(V, R, mode="huber", clip=0.2)


def test_advantages_are_standardised_over_the_valid_steps_only():
    advantages = torch.tensor([[1.0, 2.0], [3.0, 100.0]])
    mask = torch.tensor([[True, True], [True, False]])
    out = normalize_advantages(advantages, mask)
    z = 1.0 / math.sqrt(2.0 / 3.0)  # population std of [1, 2, 3] is sqrt(2/3)
    torch.testing.assert_close(out[mask], torch.tensor([-z, 0.0, z]))
    assert torch.isfinite(out).all()


def test_advantage_normalisation_edge_cases():
    torch.testing.assert_close(normalize_advantages(torch.tensor([5.0])), torch.tensor([0.0]))
    empty = torch.tensor([1.0, 2.0])
    torch.testing.assert_close(normalize_advantages(empty, torch.tensor([False, False])), empty)


def test_clipped_surrogate():
    advantages = torch.tensor([1.0, 1.0, -1.0, -1.0])
    ratio = torch.tensor([1.5, 0.5, 1.5, 0.5])
    # A > 0: min(r, clip(r)) A -> [1.2, 0.5]; A < 0: min(-r, -clip(r)) -> [-1.5, -0.8]
    torch.testing.assert_close(
        clipped_surrogate(advantages, ratio, 0.2), torch.tensor([1.2, 0.5, -1.5, -0.8])
    )
