"""The testbed study: how well do the scalar, DVE and Sparse DVE critics predict V(h, M)?

:func:`run_study` trains agents (``DVEPPOConfig``, an MLP-LSTM) on
``MultiSceneTestbed`` and measures each, at checkpoints, exactly under its own
policy (:func:`evaluate_agent`: ``METRICS``, from the testbed's dynamic
programming over histories); :func:`summary_table` tabulates them. The
metrics and the study's settings: docs/testbed.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
import torch
from ray.rllib.core import (
    COMPONENT_LEARNER,
    COMPONENT_LEARNER_GROUP,
    COMPONENT_RL_MODULE,
    DEFAULT_MODULE_ID,
)
from ray.rllib.core.columns import Columns
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

from dve_rllib import DVEPPOConfig
from dve_rllib.analysis.outputs import markdown_table
from dve_rllib.losses import confusion
from dve_rllib.models.actor_critic import ActorCriticRLModule
from dve_rllib.models.columns import DVEColumns
from dve_rllib.testbed.env import (
    ExactValues,
    MultiSceneTestbed,
    exact_values,
    resolve_testbed_config,
)
from dve_rllib.variants import VARIANT_SLUGS, dve_options

# PPO settings of the study, passed to DVEPPOConfig.training(); override any of
# them through run_study(training=...). The critic is trained as the paper's PPO
# trains it (docs/testbed.md); lr and epochs train it within seconds per agent.
DEFAULT_TRAINING: Mapping[str, Any] = {
    "train_batch_size_per_learner": 512,
    "minibatch_size": 128,
    "num_epochs": 4,
    "lr": 1e-3,
    "gamma": 0.99,
    "lambda_": 0.95,
    "entropy_coeff": 0.01,
    "value_clipping": "ppo2",
    "advantage_normalization": "minibatch",
    "use_kl_loss": False,
    "reward_normalization": False,
}

# Per variant the row's metric columns, in the order of summary_table.
METRICS = (
    "expected_return",
    "epsilon",
    "epsilon_obs_only",
    "pg_variance",
    "pg_variance_exact",
    "pg_variance_none",
    "pg_variance_ratio",
    "confusion",
)


def study_dve_options(variant: str, num_heads: int) -> dict[str, Any]:
    """The ``.dve(...)`` options of a variant (``dve_rllib.variants``) in the study.

    N_b = ``num_heads`` (the study uses the number of scenes), and Sparse DVE
    applies L_CC from the start (``dve_cc_schedule="always"``): the testbed has
    no pre-training phase.
    """
    return dve_options(variant, dve_num_heads=num_heads, schedule={"dve_cc_schedule": "always"})


def study_config(
    variant: str,
    seed: int,
    env_config: Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
) -> DVEPPOConfig:
    """The DVEPPOConfig of one training: MLP(32)-LSTM(32), N_b = number of scenes.

    ``max_seq_len`` = horizon + 1 keeps every episode in one sequence, so the
    LSTM sees the cue at every step it is trained on.
    """
    spec = resolve_testbed_config(env_config)
    return (
        DVEPPOConfig()
        .environment("dve_testbed", env_config=dict(env_config or {}))
        .env_runners(num_env_runners=0, num_envs_per_env_runner=8)
        .learners(num_learners=0)
        .training(**{**DEFAULT_TRAINING, **(training or {})})
        .rl_module(
            model_config={
                "encoder": "mlp",
                "mlp_hiddens": (32,),
                "lstm_cell_size": 32,
                "max_seq_len": spec.horizon + 1,
            }
        )
        .debugging(seed=seed)
        .dve(**study_dve_options(variant, spec.num_scenes))
    )


def _batch(module: ActorCriticRLModule, histories: np.ndarray) -> dict[str, Any]:
    """A module input batch for histories [B, T, obs_dim], each from the episode's start."""
    zeros = torch.zeros(len(histories), module.model_config["lstm_cell_size"])
    return {
        Columns.OBS: torch.as_tensor(histories, dtype=torch.float32),
        Columns.STATE_IN: {"h": zeros, "c": zeros.clone()},
    }


def module_policy_fn(module: ActorCriticRLModule) -> Callable[[np.ndarray], np.ndarray]:
    """``policy_fn`` for ``exact_values``: the module's action probabilities after each history."""

    def policy_fn(histories: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            logits = module.forward_inference(_batch(module, histories))[Columns.ACTION_DIST_INPUTS]
            return torch.softmax(logits[:, -1].double(), dim=-1).numpy()

    return policy_fn


def critic_outputs(
    module: ActorCriticRLModule, exact: ExactValues
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The critic's V_hat(h) and confusion delta(h) at every decision node, per depth [S, A**t]."""
    v_hat, delta = [], []
    with torch.no_grad():
        for hist in exact.histories:
            flat = hist.reshape(-1, *hist.shape[2:])
            batch = _batch(module, flat)
            out = module.forward_train(batch)
            values = module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
            v_hat.append(values[:, -1].double().numpy().reshape(hist.shape[:2]))
            delta.append(
                confusion(out[DVEColumns.ALPHA][:, -1]).double().numpy().reshape(hist.shape[:2])
            )
    return v_hat, delta


def on_policy_mean(exact: ExactValues, per_node: Sequence[np.ndarray]) -> float:
    """E_{(h, M) ~ on-policy}[x(h, M)] for a per-node quantity (lists per depth, [S, A**t])."""
    return float(sum((w * x).sum() for w, x in zip(exact.visitation, per_node, strict=True)))


def value_prediction_error(exact: ExactValues, predictions: Sequence[np.ndarray]) -> float:
    """Theorem 1's epsilon = E_{(h, M) ~ on-policy}[(V(h, M) - V_hat(h, M))^2], exactly."""
    return on_policy_mean(
        exact, [np.square(v - p) for v, p in zip(exact.values, predictions, strict=True)]
    )


def observation_only_error(exact: ExactValues) -> float:
    """The smallest epsilon of any critic of the current observation o_t: E[Var(V(h, M) | o_t)].

    Such a critic's best prediction is E[V | o_t] under the on-policy
    distribution; nodes are grouped by their last observation.
    """
    total = 0.0
    for hist, values, weights in zip(exact.histories, exact.values, exact.visitation, strict=True):
        last = hist[:, :, -1, :].reshape(-1, hist.shape[-1])
        _, group = np.unique(last, axis=0, return_inverse=True)
        w, v = weights.reshape(-1), values.reshape(-1)
        mass = np.bincount(group, weights=w)
        mean = np.bincount(group, weights=w * v) / np.where(mass > 0, mass, 1.0)
        total += float((w * np.square(v - mean[group])).sum())
    return total


LogProbFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def module_log_prob_fn(module: ActorCriticRLModule) -> LogProbFn:
    """log pi(a_t | h_t) [K, T] of the module for observations [K, T, D] and actions [K, T]."""

    def log_prob(observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        logits = module.forward_train(_batch(module, observations))[Columns.ACTION_DIST_INPUTS]
        return torch.log_softmax(logits, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)

    return log_prob


def pg_gradient_variance(
    exact: ExactValues,
    log_prob_fn: LogProbFn,
    params: Sequence[torch.Tensor],
    baselines: Mapping[str, Sequence[np.ndarray]],
    *,
    num_minibatches: int,
    episodes_per_minibatch: int,
    rng: np.random.Generator,
) -> dict[str, float]:
    """Total variance of the minibatch policy-gradient estimate, per baseline.

    For each of ``num_minibatches`` independent minibatches of on-policy
    episodes (drawn from ``exact``'s tree, i.e. from the policy that
    ``exact`` was computed for, which must be the one ``log_prob_fn``
    evaluates), the gradient of mean_{k, t}[log pi(a_t | h_t) (G_t - b(h_t))]
    w.r.t. ``params``; returns, per baseline name, the trace of the covariance
    of that gradient over the minibatches (unbiased, ddof = 1). A baseline is a
    per-node list like ``exact.values``. Parameters the policy does not
    depend on (the critic head) get no gradient and are left out.
    """
    if num_minibatches < 2:
        raise ValueError(f"num_minibatches = {num_minibatches}; need >= 2 for a variance")
    grads: dict[str, list[np.ndarray]] = {name: [] for name in baselines}
    for _ in range(num_minibatches):
        episodes = exact.sample_episodes(episodes_per_minibatch, rng)
        returns = episodes.returns(exact.gamma)
        log_prob = log_prob_fn(
            torch.as_tensor(episodes.observations), torch.as_tensor(episodes.actions)
        )
        for name, baseline in baselines.items():
            weights = (returns - episodes.node_values(list(baseline))) / returns.size
            per_param = torch.autograd.grad(
                log_prob,
                list(params),
                grad_outputs=torch.as_tensor(weights, dtype=log_prob.dtype),
                retain_graph=True,
                allow_unused=True,
            )
            grads[name].append(
                torch.cat([g.reshape(-1) for g in per_param if g is not None]).double().numpy()
            )
    return {name: float(np.var(np.stack(g), axis=0, ddof=1).sum()) for name, g in grads.items()}


def evaluate_agent(
    module: ActorCriticRLModule,
    env_config: Mapping[str, Any] | None,
    gamma: float,
    *,
    num_minibatches: int = 256,
    episodes_per_minibatch: int = 16,
    seed: int = 0,
    value_scale: float = 1.0,
) -> dict[str, float]:
    """All metrics of the module docstring for one trained module, under its own policy.

    ``value_scale`` converts the critic's values into the env's reward units:
    with reward normalisation the critic predicts returns of rewards divided
    by sqrt(var + 1e-8) of the normaliser's statistics, so that is the scale.

    Runs torch on one thread: the measurement is thousands of tiny ops
    (docs/analyses.md, Threads).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        exact = exact_values(env_config, module_policy_fn(module), gamma)
        v_hat, delta = critic_outputs(module, exact)
        v_hat = [v * value_scale for v in v_hat]
        variances = pg_gradient_variance(
            exact,
            module_log_prob_fn(module),
            list(module.parameters()),
            {
                "critic": v_hat,
                "exact": exact.values,
                "none": [np.zeros_like(v) for v in exact.values],
            },
            num_minibatches=num_minibatches,
            episodes_per_minibatch=episodes_per_minibatch,
            rng=np.random.default_rng(seed),
        )
    finally:
        torch.set_num_threads(threads)
    return {
        "expected_return": exact.expected_return(),
        "epsilon": value_prediction_error(exact, v_hat),
        "epsilon_obs_only": observation_only_error(exact),
        "pg_variance": variances["critic"],
        "pg_variance_exact": variances["exact"],
        "pg_variance_none": variances["none"],
        "pg_variance_ratio": variances["critic"] / variances["exact"],
        "confusion": on_policy_mean(exact, delta),
    }


def train_and_measure(
    variant: str,
    seed: int,
    train_iterations: int,
    *,
    eval_every: int | None = None,
    env_config: Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
    num_minibatches: int = 256,
    episodes_per_minibatch: int = 16,
) -> Iterator[dict[str, Any]]:
    """Trains one agent (Ray must be initialized) and yields a row of metrics at each checkpoint.

    Checkpoints: every ``eval_every`` iterations and after the last one
    (only the last one if None). The module measured is a copy of the
    learner's, loaded from the algorithm's state, because the env runner's
    copy is inference-only (it has no critic); measuring takes no env steps
    and draws no random numbers from torch, so it does not change the training.
    """
    from dve_rllib import register_envs

    if train_iterations < 1:
        raise ValueError(f"train_iterations = {train_iterations}; must be >= 1")
    if eval_every is not None and eval_every < 1:
        raise ValueError(f"eval_every = {eval_every}; must be >= 1 or None")
    register_envs()
    config = study_config(variant, seed, env_config, training)
    # Built before the algorithm seeds torch, so that its random init does not
    # shift the random numbers that training draws.
    module = config.get_rl_module_spec(env=MultiSceneTestbed(env_config)).build()
    module.eval()
    path = (COMPONENT_LEARNER_GROUP, COMPONENT_LEARNER, COMPONENT_RL_MODULE, DEFAULT_MODULE_ID)
    algo = config.build_algo()
    try:
        train_time = 0.0
        for iteration in range(1, train_iterations + 1):
            start = time.perf_counter()
            result = algo.train()
            train_time += time.perf_counter() - start
            if iteration < train_iterations and (eval_every is None or iteration % eval_every):
                continue
            start = time.perf_counter()
            state = algo.get_state(components="/".join(path))
            for key in path:
                state = state[key]
            module.set_state(state)
            value_scale = _value_scale(algo) if config.reward_normalization else 1.0
            metrics = evaluate_agent(
                module,
                env_config,
                float(config.gamma),
                num_minibatches=num_minibatches,
                episodes_per_minibatch=episodes_per_minibatch,
                seed=seed,
                value_scale=value_scale,
            )
            yield {
                "variant": variant,
                "seed": seed,
                "iteration": iteration,
                "env_steps": int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME]),
                "train_time_s": train_time,
                "eval_time_s": time.perf_counter() - start,
                "value_scale": value_scale,
                **metrics,
            }
    finally:
        algo.stop()


def _value_scale(algo: Any) -> float:
    """The reward normaliser's scale on the (local) env runner that trained."""
    from dve_rllib.connectors.reward_normalization import env_runner_stats, reward_scale

    return reward_scale(env_runner_stats(algo.env_runner_group.local_env_runner))


def run_study(
    variants: Iterable[str] = VARIANT_SLUGS,
    seeds: Iterable[int] = (0, 1, 2),
    train_iterations: int = 60,
    *,
    eval_every: int | None = None,
    env_config: Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
    num_minibatches: int = 256,
    episodes_per_minibatch: int = 16,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> pd.DataFrame:
    """Trains every (variant, seed) and measures it; one row per agent and checkpoint.

    Columns: variant, seed, iteration, env_steps, train_time_s (training
    time up to the checkpoint), eval_time_s and the ``METRICS``. Checkpoints
    as in :func:`train_and_measure`. ``progress`` is called with each row as
    soon as it is done. Uses the connected Ray cluster if ``ray.init`` was
    called, else a local head on 127.0.0.1 for the duration of the study.
    """
    import ray

    from dve_rllib.local_ray.head import start_local_head

    variants, seeds = list(variants), list(seeds)
    for variant in variants:
        study_dve_options(variant, 2)  # fail on an unknown variant before anything starts
    resolve_testbed_config(env_config)

    head = None
    if not ray.is_initialized():
        head = start_local_head(num_cpus=2)
        ray.init(address=head.address, log_to_driver=False)
    rows = []
    try:
        for variant in variants:
            for seed in seeds:
                for row in train_and_measure(
                    variant,
                    seed,
                    train_iterations,
                    eval_every=eval_every,
                    env_config=env_config,
                    training=training,
                    num_minibatches=num_minibatches,
                    episodes_per_minibatch=episodes_per_minibatch,
                ):
                    rows.append(row)
                    if progress is not None:
                        progress(row)
    finally:
        if head is not None:
            ray.shutdown()
            head.stop()
    return pd.DataFrame(rows)


def summary_table(df: pd.DataFrame) -> str:
    """Markdown table: per variant and checkpoint, mean ± std over seeds of each metric.

    Rows in the order of appearance of the variants, then by iteration. The
    std is the sample std (ddof = 1); with a single seed only the mean is shown.
    """
    order = {variant: i for i, variant in enumerate(dict.fromkeys(df["variant"]))}
    ranked = df.assign(_order=df["variant"].map(order)).sort_values(["_order", "iteration"])
    rows = []
    for (variant, iteration), group in ranked.groupby(["variant", "iteration"], sort=False):
        cells = [str(variant), str(iteration), str(len(group))]
        for metric in METRICS:
            values = group[metric].to_numpy(dtype=float)
            cell = f"{values.mean():.3g}"
            if len(values) > 1:
                cell += f" ± {values.std(ddof=1):.2g}"
            cells.append(cell)
        rows.append(cells)
    return markdown_table(["variant", "iteration", "seeds", *METRICS], rows)
