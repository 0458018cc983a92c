"""L_CC maths against hand-computed values (dve_rllib.losses)."""

import math

import pytest
import torch

from dve_rllib.losses import (
    confusion,
    confusion_contribution_loss,
    contribution,
    head_usage,
    log_confusion,
)


@pytest.fixture
def padded_batch():
    """3 rows x 3 steps x N_b=2; row 0 has 2 valid steps, row 1 one, row 2 none.

    Hand values: delta([.5,.5]) = 1, delta([1,0]) = 1/2, delta([.75,.25]) = 1/(2*.625) = .8
    rho(row 0) = ([.5,.5]*1 + [1,0]*.5) / 2 = [.5, .25]      -> sum rho^2 = .3125
    rho(row 1) = [.75,.25]*.8 / 1           = [.6, .2]       -> sum rho^2 = .4
    rho(row 2) = [0, 0] (no valid step)
    """
    alpha = torch.tensor(
        [
            [[0.5, 0.5], [1.0, 0.0], [0.75, 0.25]],
            [[0.75, 0.25], [0.5, 0.5], [0.5, 0.5]],
            [[0.5, 0.5], [0.5, 0.5], [1.0, 0.0]],
        ],
        dtype=torch.float64,
    )
    mask = torch.tensor([[True, True, False], [True, False, False], [False, False, False]])
    return alpha, mask


def test_confusion_hand_values(padded_batch):
    alpha, _ = padded_batch
    expected = torch.tensor(
        [[1.0, 0.5, 0.8], [0.8, 1.0, 1.0], [1.0, 1.0, 0.5]], dtype=torch.float64
    )
    torch.testing.assert_close(confusion(alpha), expected)
    torch.testing.assert_close(log_confusion(alpha), expected.log())


def test_confusion_range_for_n_heads():
    n = 4
    uniform = torch.full((1, 1, n), 1.0 / n)
    one_hot = torch.zeros(1, 1, n)
    one_hot[..., 2] = 1.0
    assert confusion(uniform).item() == pytest.approx(1.0)
    assert confusion(one_hot).item() == pytest.approx(1.0 / n)


def test_contribution_hand_values_with_padding_and_empty_row(padded_batch):
    alpha, mask = padded_batch
    expected = torch.tensor([[0.5, 0.25], [0.6, 0.2], [0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(contribution(alpha, mask), expected)


def test_contribution_ignores_values_in_padded_slots(padded_batch):
    alpha, mask = padded_batch
    changed = alpha.clone()
    changed[~mask] = torch.tensor([0.1, 0.9], dtype=torch.float64)
    torch.testing.assert_close(contribution(changed, mask), contribution(alpha, mask))


@pytest.mark.parametrize("k1, k2", [(0.1, 1.0), (1.0, 0.0), (0.0, 2.5)])
def test_cc_loss_hand_values(padded_batch, k1, k2):
    alpha, mask = padded_batch
    confusion_term = (math.log(1.0) + math.log(0.5) + math.log(0.8)) / 3
    contribution_term = (math.log(0.3125) + math.log(0.4)) / 2  # empty row excluded
    loss = confusion_contribution_loss(alpha, mask, k1=k1, k2=k2)
    assert loss.item() == pytest.approx(k1 * confusion_term + k2 * contribution_term, rel=1e-12)


def _finite_loss_and_grad(logits, mask):
    logits = logits.clone().requires_grad_(True)
    loss = confusion_contribution_loss(torch.softmax(logits, dim=-1), mask, k1=0.1, k2=1.0)
    loss.backward()
    return loss, logits.grad


@pytest.mark.parametrize(
    "logits",
    [
        torch.zeros(2, 4, 3),  # uniform attention
        torch.tensor([100.0, -100.0, -100.0]).expand(2, 4, 3),  # one-hot (saturated softmax)
    ],
    ids=["uniform", "one_hot"],
)
def test_cc_loss_finite_with_finite_gradients(logits):
    mask = torch.tensor([[True, True, False, False], [False, False, False, False]])
    loss, grad = _finite_loss_and_grad(logits, mask)
    assert torch.isfinite(loss)
    assert torch.isfinite(grad).all()
    # Padded slots and the fully padded row get no gradient.
    assert torch.count_nonzero(grad[~mask]) == 0


def test_cc_loss_exact_one_hot_leaf_is_finite():
    alpha = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], requires_grad=True)
    loss = confusion_contribution_loss(alpha, torch.ones(1, 2, dtype=torch.bool))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(alpha.grad).all()


def test_cc_loss_all_padded_is_zero_not_nan():
    logits = torch.randn(3, 5, 2, requires_grad=True)
    loss = confusion_contribution_loss(
        torch.softmax(logits, -1), torch.zeros(3, 5, dtype=torch.bool)
    )
    loss.backward()
    assert loss.item() == 0.0
    assert torch.count_nonzero(logits.grad) == 0


def test_minimising_cc_loss_lowers_mean_confusion():
    torch.manual_seed(0)
    logits = (0.1 * torch.randn(8, 16, 3)).requires_grad_(True)
    mask = torch.rand(8, 16) < 0.8
    optimizer = torch.optim.Adam([logits], lr=0.05)

    def mean_confusion():
        with torch.no_grad():
            return confusion(torch.softmax(logits, -1))[mask].mean().item()

    before = mean_confusion()
    for _ in range(200):
        optimizer.zero_grad()
        confusion_contribution_loss(torch.softmax(logits, -1), mask, k1=0.1, k2=1.0).backward()
        optimizer.step()
    after = mean_confusion()
    assert before > 0.95  # near-uniform start
    assert after < 0.6 * before


def test_head_usage_counts_valid_steps_only(padded_batch):
    alpha, mask = padded_batch
    # Valid steps: [.5,.5] (argmax 0, ties go to the first), [1,0] -> 0, [.75,.25] -> 0.
    usage = head_usage(alpha, mask)
    torch.testing.assert_close(usage, torch.tensor([1.0, 0.0], dtype=torch.float64))
    alpha2 = alpha.clone()
    alpha2[0, 1] = torch.tensor([0.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(
        head_usage(alpha2, mask), torch.tensor([2 / 3, 1 / 3], dtype=torch.float64)
    )


@pytest.mark.parametrize(
    "alpha, mask, message",
    [
        (torch.ones(2, 3), torch.ones(2, 3, dtype=torch.bool), "shape \\[B, T, N_b\\]"),
        (torch.ones(2, 3, 2), torch.ones(3, 2, dtype=torch.bool), "mask must have shape"),
        (torch.ones(2, 3, 2), torch.ones(2, 3), "bool"),
    ],
)
def test_bad_shapes_and_dtypes_are_refused(alpha, mask, message):
    with pytest.raises(ValueError, match=message):
        contribution(alpha, mask)
