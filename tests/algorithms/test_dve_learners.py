"""The DVE learners: the base learner's loss + L_CC, switched by the schedule's state.

Both learners are built in-process on episodes sampled from a short CartPole
(no Ray cluster); each check compares the learner's loss, and its gradient,
with the base learner's loss and with L_CC computed on its own from the
module's attention (``tests/mutation.py`` names these tests for its faults).
"""

import copy

import pytest
import torch
from ray.rllib.algorithms.impala.torch.impala_torch_learner import IMPALATorchLearner

from dve_rllib import DVEIMPALAConfig
from dve_rllib.algorithms.cc_loss import DVE_CC_ACTIVE, DVE_CC_LOSS, DVE_CONFUSION, CCLossMixin
from dve_rllib.algorithms.dve_learners import DVEIMPALATorchLearner, DVEPPOTorchLearner
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner
from dve_rllib.losses import confusion, confusion_contribution_loss
from dve_rllib.models.columns import DVEColumns
from dve_rllib.rllib_private import learner_connector
from tests.connectors.test_gae import MODULE, _batches, _config, learner_and_episodes


@pytest.fixture(scope="module")
def learner_and_batch():
    # A schedule that is off at step 0: the learner starts with L_CC off.
    config = _config(use_lstm=True, value_head="dve").dve(
        dve_cc_schedule="after", dve_cc_after_env_steps=10**9
    )
    learner, (batch, _) = _batches(config)
    return learner, batch


@pytest.fixture(scope="module")
def impala_learner_and_batch():
    """DVEIMPALA's learner (LSTM, 2 heads, L_CC off at step 0) and a batch of its pipeline."""
    config = (
        DVEIMPALAConfig()
        .environment("short_cartpole")
        .env_runners(num_env_runners=0, num_envs_per_env_runner=3, rollout_fragment_length=20)
        .training(train_batch_size_per_learner=60)
        .rl_module(
            model_config={
                "encoder": "mlp",
                "mlp_hiddens": (8,),
                "use_lstm": True,
                "lstm_cell_size": 8,
                "max_seq_len": 20,
            }
        )
        .dve(dve_value_head="dve", dve_num_heads=2, dve_cc_schedule="off")
        .debugging(seed=0)
    )
    learner, episodes = learner_and_episodes(config)
    batch = learner_connector(learner)(
        rl_module=learner.module,
        batch={},
        episodes=copy.deepcopy(episodes),
        shared_data={},
        metrics=learner.metrics,
    )
    return learner, batch[MODULE]


def _losses(learner, batch, base_class=PPO2TorchLearner):
    """(base learner's loss, the DVE learner's loss, L_CC), from one forward pass."""
    config = learner.config.get_config_for_module(MODULE)
    fwd_out = learner.module[MODULE].forward_train(batch)
    args = {"module_id": MODULE, "config": config, "batch": batch, "fwd_out": fwd_out}
    base = base_class.compute_loss_for_module(learner, **args)
    dve = learner.compute_loss_for_module(**args)
    mask = batch["loss_mask"].bool()
    cc = confusion_contribution_loss(
        fwd_out[DVEColumns.ALPHA], mask, k1=config.dve_k1, k2=config.dve_k2
    )
    return base, dve, cc


def _gradients(learner, loss):
    """d loss / d parameter for every module parameter (zero where it does not reach)."""
    params = list(learner.module[MODULE].parameters())
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)]


def _attention_parameters(learner):
    return [
        i
        for i, (name, _) in enumerate(learner.module[MODULE].named_parameters())
        if "alpha" in name
    ]


def _check_gradient_is_base_plus_l_cc(learner, batch, base_class):
    """With L_CC off the gradient is the base loss's; on, it moves by exactly grad L_CC.

    A term that is added as a constant (detached) or not at all moves the loss
    value or nothing; only the gradient shows that the update changes.
    """
    assert learner.get_cc_state()[0] is False
    base, off, _ = _losses(learner, batch, base_class)
    for got, want in zip(_gradients(learner, off), _gradients(learner, base), strict=True):
        torch.testing.assert_close(got, want)
    learner.set_cc_state(True, 0)
    try:
        base, on, cc = _losses(learner, batch, base_class)
        grad_on, grad_base = _gradients(learner, on), _gradients(learner, base)
        grad_cc = _gradients(learner, cc)
    finally:
        learner.set_cc_state(False, None)
    for got, base_grad, cc_grad in zip(grad_on, grad_base, grad_cc, strict=True):
        torch.testing.assert_close(got, base_grad + cc_grad)
    # L_CC depends on alpha only: it reaches the attention layer, with a gradient
    # that is not negligible next to the base loss's.
    attention = _attention_parameters(learner)
    assert attention
    change = sum(float((grad_on[i] - grad_base[i]).norm()) for i in attention)
    assert change > 1e-3 * max(sum(float(grad_base[i].norm()) for i in attention), 1e-3)


def test_the_learner_adds_l_cc_only_when_the_pushed_state_says_so(learner_and_batch):
    learner, batch = learner_and_batch
    assert isinstance(learner, DVEPPOTorchLearner)
    assert learner.get_cc_state() == (False, -1)  # the schedule's state at step 0
    ppo2, dve, _ = _losses(learner, batch)
    torch.testing.assert_close(dve, ppo2)
    learner.set_cc_state(True, 123)
    try:
        ppo2, dve, cc = _losses(learner, batch)
        torch.testing.assert_close(dve, ppo2 + cc)
        logged = learner.metrics.peek((MODULE, DVE_CC_ACTIVE))
        assert logged == 1.0 and learner.get_cc_state() == (True, 123)
        assert learner.metrics.peek((MODULE, DVE_CC_LOSS)) == pytest.approx(float(cc.detach()))
    finally:
        learner.set_cc_state(False, None)


def test_l_cc_on_changes_the_gradient_by_exactly_the_gradient_of_l_cc(learner_and_batch):
    learner, batch = learner_and_batch
    _check_gradient_is_base_plus_l_cc(learner, batch, PPO2TorchLearner)


def test_the_logged_confusion_is_the_mean_over_valid_steps_of_the_attentions_delta(
    learner_and_batch,
):
    learner, batch = learner_and_batch
    _losses(learner, batch)
    with torch.no_grad():
        alpha = learner.module[MODULE].forward_train(batch)[DVEColumns.ALPHA]
    mask = batch["loss_mask"].bool()
    expected = confusion(alpha)[mask].mean()
    assert learner.metrics.peek((MODULE, DVE_CONFUSION)) == pytest.approx(float(expected))
    # Not a value any softmax gives: a freshly built head is close to, not at, uniform.
    assert 0.5 < float(expected) < 1.0 - 1e-6


def test_impala_learner_adds_l_cc_to_the_v_trace_loss_when_on(impala_learner_and_batch):
    learner, batch = impala_learner_and_batch
    assert isinstance(learner, DVEIMPALATorchLearner)
    assert learner.get_cc_state() == (False, -1)
    base, dve, cc = _losses(learner, batch, IMPALATorchLearner)
    torch.testing.assert_close(dve, base)
    learner.set_cc_state(True, 7)
    try:
        base, dve, cc = _losses(learner, batch, IMPALATorchLearner)
        assert abs(float(cc.detach())) > 1e-3  # the term moves the loss by a visible amount
        torch.testing.assert_close(dve, base + cc)
        assert learner.metrics.peek((MODULE, DVE_CC_LOSS)) == pytest.approx(float(cc.detach()))
    finally:
        learner.set_cc_state(False, None)


def test_impala_l_cc_changes_the_gradient(impala_learner_and_batch):
    learner, batch = impala_learner_and_batch
    _check_gradient_is_base_plus_l_cc(learner, batch, IMPALATorchLearner)


def test_both_dve_learners_add_the_term_in_the_same_way():
    assert "compute_loss_for_module" in vars(CCLossMixin)
    for cls in (DVEPPOTorchLearner, DVEIMPALATorchLearner):
        assert issubclass(cls, CCLossMixin)
        assert "compute_loss_for_module" not in vars(cls)
        assert "add_cc_loss" not in vars(cls) and "build" not in vars(cls)


def test_a_learner_starts_with_the_schedules_state_at_step_0():
    """The "always" schedule is on from the first update, also without an algorithm."""
    config = _config(use_lstm=True, value_head="dve").dve(dve_cc_schedule="always")
    learner, _ = _batches(config)
    assert learner.get_cc_state() == (True, 0)
