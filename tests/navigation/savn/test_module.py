"""SAVNRLModule with RLlib's own env runner and learner, in this process (no Ray cluster).

Episodes are sampled by a real ``SingleAgentEnvRunner`` on the tiny
SAVN-format dataset of tests/navigation, and go through the learner's
real connector pipeline (IMPALA's: the +1 bootstrap step, one row per
episode). On those batches: the learner's replay rebuilds the env runner's
logits exactly (importance ratios 1); the inner steps change the policy after
the first window; with ``savn_inner_lr`` 0 the loss and its gradients are
DVEIMPALA's; one update moves the learned loss's parameters.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

from dve_rllib import DVEIMPALAConfig
from dve_rllib.navigation.savn.algorithm import SAVNConfig
from dve_rllib.navigation.savn.module import SAVNRLModule, check_savn_options
from dve_rllib.rllib_private import learner_connector

MODULE = "default_policy"
SCENES = ["FloorPlan201_physics", "FloorPlan301", "FloorPlan401"]
TINY_NAV_MODEL = {
    "lstm_cell_size": 16,
    "nav_embed_dim": 8,
    "nav_action_embed_dim": 4,
    "max_seq_len": 16,  # > the episodes' 12 steps + IMPALA's bootstrap step
}
WINDOW, MAX_INNER = 3, 2


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, write_tiny_savn_dataset):
    from dve_rllib import register_envs

    register_envs()
    return write_tiny_savn_dataset(tmp_path_factory.mktemp("savn"))


def configure(config, tiny, **model_config):
    return (
        config.environment(
            "navigation", env_config=tiny.config(scenes=SCENES, max_episode_steps=12)
        )
        .env_runners(num_env_runners=0, num_envs_per_env_runner=2, rollout_fragment_length=8)
        .learners(num_learners=0)
        .training(lr=1e-3)
        .rl_module(model_config={**TINY_NAV_MODEL, **model_config})
        .debugging(seed=4)
    )


def savn_config(tiny, inner_lr=0.05, value_head="scalar", **model_config):
    config = configure(SAVNConfig(), tiny, **model_config).savn(
        savn_inner_lr=inner_lr, savn_window_steps=WINDOW, savn_max_inner_steps=MAX_INNER
    )
    return config.dve(
        dve_value_head=value_head,
        dve_cc_schedule="always" if value_head == "dve" else "off",
        dve_num_heads=2,
    )


def learner_batch(config, num_episodes=6):
    """A learner, the env runner, and a train batch of complete episodes sampled with its weights."""
    warnings.filterwarnings("ignore", message="no GloVe vector")
    runner = SingleAgentEnvRunner(config=config)
    learner = config.build_learner(env=runner.env)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    episodes = runner.sample(num_episodes=num_episodes, random_actions=False)
    assert all(e.is_done for e in episodes)
    assert max(len(e) for e in episodes) > WINDOW  # some episodes adapt
    batch = learner_connector(learner)(
        rl_module=learner.module, batch={}, episodes=episodes, shared_data={},
        metrics=learner.metrics,
    )  # fmt: skip
    return learner, runner, episodes, {k: v for k, v in batch[MODULE].items()}


def test_learner_replay_rebuilds_the_env_runners_logits_and_adaptation_changes_them(tiny):
    learner, runner, episodes, batch = learner_batch(savn_config(tiny))
    module = learner.module[MODULE]
    assert isinstance(module, SAVNRLModule) and isinstance(runner.module, SAVNRLModule)
    # One row per episode, each from its first step.
    assert batch[Columns.OBS]["target"].shape[0] == len(episodes)
    assert bool((batch[Columns.STATE_IN]["t"] == 0).all())
    mask = batch[Columns.LOSS_MASK].bool()
    with torch.no_grad():
        out = module.forward_train(batch)
    logits = out[Columns.ACTION_DIST_INPUTS]
    actions = batch[Columns.ACTIONS].long()[..., None]
    logp = torch.log_softmax(logits, -1).gather(-1, actions)[..., 0]
    # The importance ratios start at 1: the behaviour log-probabilities are the replay's.
    torch.testing.assert_close(logp[mask], batch[Columns.ACTION_LOGP][mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        logits[mask], batch[Columns.ACTION_DIST_INPUTS][mask], atol=1e-5, rtol=0
    )

    # The same weights without adaptation: the same first window, other logits after it.
    module._inner_lr = 0.0
    with torch.no_grad():
        plain = module.forward_train(batch)[Columns.ACTION_DIST_INPUTS]
    first = mask.clone()
    first[:, WINDOW:] = False
    torch.testing.assert_close(plain[first], logits[first], atol=1e-6, rtol=0)
    later = mask.clone()
    later[:, :WINDOW] = False  # step WINDOW is the first that acts with adapted weights
    assert bool(later.any())
    changed = (plain - logits).abs().amax(-1)[later]
    assert bool((changed > 1e-5).all()), changed


@pytest.mark.parametrize("value_head", ["scalar", "dve"], ids=["savn", "dynamic_savn"])
def test_with_inner_lr_zero_the_loss_and_gradients_are_dveimpalas(tiny, value_head):
    # No dropout: DVEIMPALA's learner samples dropout masks, SAVN's replay runs in eval mode.
    savn = savn_config(tiny, inner_lr=0.0, value_head=value_head, nav_dropout=0.0)
    savn_learner, _, _, batch = learner_batch(savn)
    impala = configure(DVEIMPALAConfig(), tiny, nav_dropout=0.0).dve(
        dve_value_head=value_head,
        dve_cc_schedule="always" if value_head == "dve" else "off",
        dve_num_heads=2,
    )
    impala_learner = impala.build_learner(env=SingleAgentEnvRunner(config=impala).env)
    impala_module = impala_learner.module[MODULE]
    savn_module = savn_learner.module[MODULE]
    missing, unexpected = savn_module.load_state_dict(impala_module.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("_learned_loss.") for k in missing)

    losses, grads = [], []
    for learner in (savn_learner, impala_learner):
        module = learner.module[MODULE]
        module.zero_grad()
        loss = learner.compute_loss_for_module(
            module_id=MODULE,
            config=learner.config.get_config_for_module(MODULE),
            batch=batch,
            fwd_out=module.forward_train(batch),
        )
        loss.backward()
        losses.append(loss.detach())
        grads.append(
            {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
        )
    torch.testing.assert_close(losses[0], losses[1], atol=1e-6, rtol=1e-6)
    savn_grads, impala_grads = grads
    assert set(impala_grads) <= set(savn_grads)
    for name, grad in impala_grads.items():
        torch.testing.assert_close(savn_grads[name], grad, atol=1e-6, rtol=1e-5, msg=name)
    # The learned loss gets a zero gradient (a step of size 0 carries none).
    learned = [g for n, g in savn_grads.items() if n.startswith("_learned_loss.")]
    assert learned and all(float(g.abs().max()) == 0.0 for g in learned)


def test_one_update_moves_the_learned_loss_and_the_initial_weights(tiny):
    learner, _, _, batch = learner_batch(savn_config(tiny, inner_lr=0.5))
    module = learner.module[MODULE]
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    # The learner's own steps of an update (IMPALA's update() hands the batch to a thread).
    losses = learner.compute_losses(
        fwd_out={MODULE: module.forward_train(batch)}, batch={MODULE: batch}
    )
    learner.apply_gradients(learner.postprocess_gradients(learner.compute_gradients(losses)))
    after = dict(module.named_parameters())
    conv1 = [n for n in before if n.startswith("_learned_loss.") and ".ll_conv1." in n]
    assert conv1 and all(not torch.equal(before[n], after[n]) for n in conv1)
    # What SAVN's learned loss never reads gets no gradient and stays.
    unused = [n for n in before if n.startswith("_learned_loss.") and ".ll_conv1." not in n]
    assert unused and all(torch.equal(before[n], after[n]) for n in unused)
    assert not torch.equal(before["_pi.weight"], after["_pi.weight"])


def test_a_row_that_starts_mid_episode_is_refused_in_one_line(tiny):
    learner, _, _, batch = learner_batch(savn_config(tiny))
    batch[Columns.STATE_IN] = dict(batch[Columns.STATE_IN])
    batch[Columns.STATE_IN]["t"] = batch[Columns.STATE_IN]["t"] + 4
    with pytest.raises(ValueError, match="starts at episode step 4: sample with batch_mode"):
        learner.module[MODULE].forward_train(batch)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"savn_inner_lr": -1.0}, "savn_inner_lr = -1.0; must be a finite number >= 0"),
        ({"savn_inner_lr": float("nan")}, "savn_inner_lr = nan"),
        ({"savn_window_steps": 0}, "savn_window_steps = 0; must be an integer >= 1"),
        ({"savn_max_inner_steps": 1.5}, "savn_max_inner_steps = 1.5; must be an integer >= 0"),
    ],
)
def test_bad_savn_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        check_savn_options(options)


def test_config_refuses_other_batch_modes(tiny):
    config = savn_config(tiny).env_runners(batch_mode="truncate_episodes")
    with pytest.raises(ValueError, match="batch_mode = 'truncate_episodes'; SAVN needs"):
        config.validate()
