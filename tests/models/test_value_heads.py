"""The DVE head (dve_rllib.models.value_heads), plain torch."""

import pytest
import torch
from torch import nn

from dve_rllib.models.value_heads import DVEValueHead


def test_value_is_attention_weighted_sum_of_hypotheses():
    head = DVEValueHead(mu_in_dim=2, alpha_in_dim=2, num_heads=2)
    with torch.no_grad():
        head.mu.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
        head.mu.bias.zero_()
        head.alpha_logits.weight.zero_()
        head.alpha_logits.bias.copy_(torch.tensor([0.0, torch.log(torch.tensor(3.0))]))
    # alpha = softmax([0, log 3]) = [1/4, 3/4]; mu = features = [2, 6]
    value, alpha, mu = head(torch.tensor([[2.0, 6.0]]), torch.tensor([[5.0, -1.0]]))
    torch.testing.assert_close(alpha, torch.tensor([[0.25, 0.75]]))
    torch.testing.assert_close(mu, torch.tensor([[2.0, 6.0]]))
    torch.testing.assert_close(value, torch.tensor([0.25 * 2 + 0.75 * 6]))


def test_one_head_is_exactly_the_scalar_critic():
    torch.manual_seed(0)
    scalar = nn.Linear(16, 1)
    dve = DVEValueHead(mu_in_dim=16, alpha_in_dim=16, num_heads=1)
    dve.load_state_dict({"mu.weight": scalar.weight.detach(), "mu.bias": scalar.bias.detach()})
    assert dve.alpha_logits is None
    assert sum(p.numel() for p in dve.parameters()) == sum(p.numel() for p in scalar.parameters())

    x = torch.randn(5, 7, 16)
    target = torch.randn(5, 7)
    v_dve, alpha, _ = dve(x, x)
    v_scalar = scalar(x).squeeze(-1)
    assert torch.equal(v_dve, v_scalar)
    assert torch.equal(alpha, torch.ones(5, 7, 1))

    (v_dve - target).square().mean().backward()
    (v_scalar - target).square().mean().backward()
    assert torch.equal(dve.mu.weight.grad, scalar.weight.grad)
    assert torch.equal(dve.mu.bias.grad, scalar.bias.grad)


def test_gradients_reach_alpha_and_mu():
    torch.manual_seed(1)
    head = DVEValueHead(mu_in_dim=8, alpha_in_dim=4, num_heads=3)
    value, alpha, mu = head(torch.randn(6, 8), torch.randn(6, 4))
    assert alpha.shape == (6, 3) and mu.shape == (6, 3) and value.shape == (6,)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(6))
    (value - torch.randn(6)).square().mean().backward()
    for name, param in head.named_parameters():
        assert param.grad is not None and torch.count_nonzero(param.grad) > 0, name


def test_num_heads_below_one_is_refused():
    with pytest.raises(ValueError, match="num_heads"):
        DVEValueHead(4, 4, 0)
