"""The DVE learners: the base learner's loss + L_CC, switched by the schedule's state."""

import pytest
import torch

from dve_rllib.algorithms.cc_loss import DVE_CC_ACTIVE, DVE_CC_LOSS
from dve_rllib.algorithms.dve_learners import DVEIMPALATorchLearner, DVEPPOTorchLearner
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner
from dve_rllib.losses import confusion_contribution_loss
from dve_rllib.models.columns import DVEColumns
from tests.connectors.test_gae import MODULE, _batches, _config


@pytest.fixture(scope="module")
def learner_and_batch():
    # A schedule that is off at step 0: the learner starts with L_CC off.
    config = _config(use_lstm=True, value_head="dve").dve(
        dve_cc_schedule="after", dve_cc_after_env_steps=10**9
    )
    learner, (batch, _) = _batches(config)
    return learner, batch


def _losses(learner, batch):
    config = learner.config
    fwd_out = learner.module[MODULE].forward_train(batch)
    args = {"module_id": MODULE, "config": config, "batch": batch, "fwd_out": fwd_out}
    ppo2 = PPO2TorchLearner.compute_loss_for_module(learner, **args)
    dve = learner.compute_loss_for_module(**args)
    mask = batch["loss_mask"].bool()
    cc = confusion_contribution_loss(
        fwd_out[DVEColumns.ALPHA], mask, k1=config.dve_k1, k2=config.dve_k2
    )
    return ppo2, dve, cc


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


def test_both_dve_learners_add_the_term_in_the_same_way():
    for cls in (DVEPPOTorchLearner, DVEIMPALATorchLearner):
        assert "compute_loss_for_module" in vars(cls)
        assert "add_cc_loss" not in vars(cls) and "build" not in vars(cls)


def test_a_learner_starts_with_the_schedules_state_at_step_0():
    """The "always" schedule is on from the first update, also without an algorithm."""
    config = _config(use_lstm=True, value_head="dve").dve(dve_cc_schedule="always")
    learner, _ = _batches(config)
    assert learner.get_cc_state() == (True, 0)
