"""``rllib analyze true-values | clusters | aic``: the clustering hypothesis (paper sec. 3.2, supp.).

- ``true-values``: the supplementary's "true MDP-specific value functions".
  For each of K training levels M_i, a copy of the trained module whose
  parameters are all frozen except the critic head is fine-tuned on M_i alone
  (value loss only); every such head i then values J states s_j drawn from
  the episodes of all K levels, giving the [K levels x J states] matrix
  V(s_j, M_i). Written as ``true_values.npz`` (the input of the two other
  commands), a JSON summary and a heatmap.
- ``clusters`` (paper Fig. 1): per state, the histogram of V(s_j, M_i) over
  the levels with a GMM fit (components chosen by AIC), next to the histogram
  of the trained critic's V_hat over the states most similar to s_j in CNN
  feature space: the critic's own spread over "the same" state.
- ``aic`` (supp. "Finding the optimal number of dynamic nodes"): GMMs with
  C = 1..max components fit to the K levels as K samples of a J-dimensional
  value vector; N_b = argmin_C AIC.

Why the true values come from fine-tuned heads and not from per-level expert
agents: the paper's two reasons (the values must be of one policy pi, and the
CNN must read every level's frames the same way), so only the non-shared
critic branch may change. Because every other parameter is frozen, the
critic head's inputs (CNN features, LSTM output) are fixed numbers per step:
they are computed once while playing and the fine-tuning is a regression of
the head on them, exactly what training the semi-frozen network would do.

The exact readings (targets, bootstrapping, state sampling, neighbours, what
the AIC fits) are documented in docs/analyses.md.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis import AnalysisError, prepare_out_dir, write_files

if TYPE_CHECKING:
    import torch
    from matplotlib.figure import Figure

    from dve_rllib.analysis.rollouts import Agent, EpisodeRecord

#: The arrays of a true-values file (``rllib analyze true-values``), all required.
TRUE_VALUES_ARRAYS: tuple[str, ...] = (
    "true_values",  # [K, J] float32: V(s_j, M_i), row i = fine-tuned head of level i
    "level_seeds",  # [K] int64: the level seed of each row
    "state_ids",  # [J] int64: index of each state in the pool arrays
    "critic_values",  # [J] float32: the trained critic's V_hat(s_j)
    "features",  # [J, F] float32: the states' CNN features phi(s_j)
    "state_frames",  # [J, H, W, C] uint8: the states' frames
    "pool_features",  # [P, F] float32: CNN features of every played step
    "pool_critic_values",  # [P] float32: V_hat of every played step
    "pool_level_seeds",  # [P] int64: level seed of every played step
    "pool_episode_ids",  # [P] int64: episode of every played step
)

#: GMM settings shared by the per-state fits and the AIC curve. reg_covar acts
#: on standardized samples, i.e. relative to each dimension's spread.
GMM_MAX_ITER = 500
GMM_REG_COVAR = 1e-6
#: A GMM fit with a component of fewer (effective) samples is degenerate.
MIN_COMPONENT_SAMPLES = 3
DEFAULT_N_INIT = 5
COVARIANCE_TYPES = ("diag", "spherical")

#: AnalysisError for a too-large request shows ids up to this many.
_MAX_LISTED = 10


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Runs the block with one BLAS and one OpenMP thread (torch's included), restored after.

    The analyses' numerics are small (GMMs on [levels x states], a linear
    head on one level's steps, t-SNE of a few thousand points), so threads
    buy little, while their synchronization spins when the cores are busy
    with other work. Measured on 2 shared cores, 2 threads vs 1: a 1-D GMM
    scan over C = 1..6 3.9 s vs 0.13 s, 300 Adam steps of a linear head
    3.2 s vs 0.29 s, t-SNE of 50 points 23 s vs 0.2 s (3000 points 48 vs 16 s).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


# --------------------------------------------------------------------------
# True per-level values
# --------------------------------------------------------------------------


def discounted_returns(rewards: np.ndarray, gamma: float, bootstrap: float = 0.0) -> np.ndarray:
    """G_t = sum_{k >= t} gamma^(k-t) r_k + gamma^(T-t) * bootstrap, for t in [0, T)."""
    returns = np.empty(len(rewards), dtype=np.float64)
    running = float(bootstrap)
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        returns[t] = running
    return returns


def is_truncated(record: EpisodeRecord, time_limit: int) -> bool:
    """procgen's rule (docs/procgen_env.md): ended at the time limit without solving the level."""
    return record.length >= time_limit and not record.solved


def value_targets(record: EpisodeRecord, gamma: float, time_limit: int) -> np.ndarray:
    """Discounted returns of one episode, bootstrapped where it was truncated.

    A truncated episode bootstraps from the trained critic's value of its last
    step (procgen shows no frame after the last action; the training uses the
    same convention), a terminated one from 0.
    """
    bootstrap = float(record.values[-1]) if is_truncated(record, time_limit) else 0.0
    return discounted_returns(record.rewards, gamma, bootstrap)


def fine_tune_value_head(
    module: Any,
    embeddings: dict[str, torch.Tensor],
    targets: torch.Tensor,
    *,
    steps: int,
    lr: float,
) -> tuple[Any, float, float]:
    """A copy of ``module`` with only its critic head (``_value_head``) fitted to ``targets``.

    ``embeddings`` are the head's inputs ({"features", "latent"}, [N, dim]) as
    the frozen rest of the network computes them. Full-batch Adam on the mean
    squared value error, ``steps`` steps from the trained head's weights. The
    original module is left untouched. Returns (copy, MSE before, MSE after).
    """
    import torch

    tuned = copy.deepcopy(module)
    for parameter in tuned.parameters():
        parameter.requires_grad_(False)
    head_parameters = list(tuned._value_head.parameters())
    for parameter in head_parameters:
        parameter.requires_grad_(True)
    optimizer = torch.optim.Adam(head_parameters, lr=lr)

    def loss() -> torch.Tensor:
        return torch.mean((tuned.compute_values({}, embeddings=embeddings) - targets) ** 2)

    with single_threaded():
        with torch.no_grad():
            before = float(loss())
        for _ in range(steps):
            optimizer.zero_grad()
            value_loss = loss()
            value_loss.backward()
            optimizer.step()
        with torch.no_grad():
            after = float(loss())
    for parameter in head_parameters:
        parameter.requires_grad_(False)
    return tuned, before, after


def training_level_seeds(
    env_config: dict[str, Any], count: int, rng: np.random.Generator
) -> list[int]:
    """``count`` distinct level seeds drawn at random from the agent's training levels.

    Training levels are [start_level, start_level + num_levels); num_levels = 0
    (unlimited) draws from every seed below 2^31 - 1.
    """
    num_levels = int(env_config.get("num_levels") or 0)
    start = int(env_config.get("start_level") or 0) if num_levels else 0
    available = num_levels or 2**31 - 1
    if count > available:
        raise AnalysisError(
            f"--levels {count}: too few levels: the agent trained on {num_levels} levels "
            f"(seeds {start}..{start + num_levels - 1})"
        )
    return sorted(int(start + seed) for seed in rng.choice(available, size=count, replace=False))


def single_level_env_config(env_config: dict[str, Any], level_seed: int) -> dict[str, Any]:
    """The agent's env_config restricted to one level (the MDP M_i)."""
    dropped = ("num_envs", "level_split", "test_num_levels", "rand_seed")
    return {
        **{k: v for k, v in env_config.items() if k not in dropped},
        "num_levels": 1,
        "start_level": int(level_seed),
    }


def level_time_limit(env_config: dict[str, Any]) -> int:
    """The step limit of the agent's game (to tell truncated from terminated episodes)."""
    from dve_rllib.envs import procgen_time_limit

    mode = env_config.get("distribution_mode")
    return procgen_time_limit(
        env_config["env_name"], **({"distribution_mode": mode} if mode else {})
    )


@dataclass
class _Pool:
    """Every played step of every level, step-aligned arrays, grown level by level."""

    latents: list[np.ndarray] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)
    critic_values: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    level_seeds: list[np.ndarray] = field(default_factory=list)
    episode_ids: list[np.ndarray] = field(default_factory=list)
    size: int = 0

    def add(self, record: EpisodeRecord, targets: np.ndarray, episode_id: int) -> None:
        self.latents.append(record.latents)
        self.features.append(record.features)
        self.critic_values.append(record.values)
        self.targets.append(targets.astype(np.float32))
        self.level_seeds.append(np.full(record.length, record.level_seed, dtype=np.int64))
        self.episode_ids.append(np.full(record.length, episode_id, dtype=np.int64))
        self.size += record.length

    def array(self, name: str) -> np.ndarray:
        return np.concatenate(getattr(self, name))


def _sampling_quota(remaining: int, levels_left: int) -> int:
    """States to draw from the next level: an even share of what is still missing.

    A level with fewer steps than its share passes the deficit on to the
    levels after it, so the J states spread as evenly over the levels as
    their episodes allow.
    """
    return math.ceil(remaining / levels_left)


def compute_true_values(
    agent: Agent,
    level_seeds: list[int],
    *,
    num_states: int,
    episodes_per_level: int,
    steps: int,
    lr: float,
    num_envs: int,
    seed: int,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Plays, samples states, fine-tunes one head per level; returns (npz arrays, summary)."""
    import torch
    from tqdm import tqdm

    from dve_rllib.analysis.rollouts import play_episodes

    env_config = agent.env_config
    gamma = float(agent.config["gamma"])
    time_limit = level_time_limit(env_config)
    rng = np.random.default_rng(seed)
    pool = _Pool()
    state_ids: list[np.ndarray] = []
    state_frames: list[np.ndarray] = []
    per_level: list[dict[str, Any]] = []
    episode_id = 0
    with tqdm(total=len(level_seeds) * episodes_per_level, desc="playing", unit="episode") as bar:
        for index, level_seed in enumerate(level_seeds):
            records = play_episodes(
                agent,
                single_level_env_config(env_config, level_seed),
                episodes_per_level,
                record_frames=True,
                num_envs=min(num_envs, episodes_per_level),
                seed=seed + index,
                progress=lambda done, total: bar.update(1),
            )
            played = {record.level_seed for record in records} - {level_seed}
            if played:
                raise AnalysisError(
                    f"level {level_seed}: episodes ended on level(s) {sorted(played)}; true values "
                    "need one level per episode (the agent's env_config has use_sequential_levels?)"
                )
            start = pool.size
            for record in records:
                pool.add(record, value_targets(record, gamma, time_limit), episode_id)
                episode_id += 1
            frames = np.concatenate([record.frames for record in records])
            remaining = num_states - sum(len(ids) for ids in state_ids)
            quota = min(_sampling_quota(remaining, len(level_seeds) - index), len(frames))
            chosen = np.sort(rng.choice(len(frames), size=quota, replace=False))
            state_ids.append(start + chosen)
            state_frames.append(frames[chosen])
            per_level.append(
                {
                    "level_seed": level_seed,
                    "episodes": len(records),
                    "steps": int(sum(r.length for r in records)),
                    "truncated_episodes": int(sum(is_truncated(r, time_limit) for r in records)),
                    "mean_total_reward": float(np.mean([r.total_reward for r in records])),
                    "states_sampled": int(quota),
                }
            )
    ids = np.concatenate(state_ids)
    if len(ids) < num_states:
        raise AnalysisError(
            f"--states {num_states}: too few states: the {len(level_seeds) * episodes_per_level} "
            f"episodes have {pool.size} steps in all, {len(ids)} could be drawn spread over the "
            "levels; lower --states or raise --episodes-per-level"
        )

    latents = torch.from_numpy(pool.array("latents"))
    features = torch.from_numpy(pool.array("features"))
    targets = torch.from_numpy(pool.array("targets"))
    pool_levels = pool.array("level_seeds")
    state_embeddings = {"features": features[ids], "latent": latents[ids]}
    true_values = np.empty((len(level_seeds), len(ids)), dtype=np.float32)
    for index, level_seed in enumerate(tqdm(level_seeds, desc="fine-tuning heads", unit="level")):
        on_level = torch.from_numpy(np.flatnonzero(pool_levels == level_seed))
        tuned, before, after = fine_tune_value_head(
            agent.module,
            {"features": features[on_level], "latent": latents[on_level]},
            targets[on_level],
            steps=steps,
            lr=lr,
        )
        with torch.no_grad():
            true_values[index] = tuned.compute_values({}, embeddings=state_embeddings).numpy()
        per_level[index].update(fine_tune_mse_before=before, fine_tune_mse_after=after)

    pool_critic = pool.array("critic_values").astype(np.float32)
    arrays = {
        "true_values": true_values,
        "level_seeds": np.asarray(level_seeds, dtype=np.int64),
        "state_ids": ids.astype(np.int64),
        "critic_values": pool_critic[ids],
        "features": features[ids].numpy(),
        "state_frames": np.concatenate(state_frames),
        "pool_features": features.numpy(),
        "pool_critic_values": pool_critic,
        "pool_level_seeds": pool_levels,
        "pool_episode_ids": pool.array("episode_ids"),
    }
    spread = true_values.std(axis=0)
    summary = {
        "gamma": gamma,
        "time_limit": time_limit,
        "shape": list(true_values.shape),
        "pool_steps": pool.size,
        "mean_std_over_levels": float(spread.mean()),
        "mean_abs_critic_minus_level_mean": float(
            np.abs(arrays["critic_values"] - true_values.mean(axis=0)).mean()
        ),
        "per_level": per_level,
    }
    return arrays, summary


# --------------------------------------------------------------------------
# The true-values file
# --------------------------------------------------------------------------


@dataclass
class TrueValues:
    """A loaded true-values file; see :data:`TRUE_VALUES_ARRAYS` for the arrays."""

    path: Path
    arrays: dict[str, np.ndarray]

    @property
    def true_values(self) -> np.ndarray:
        return self.arrays["true_values"]

    @property
    def num_levels(self) -> int:
        return int(self.true_values.shape[0])

    @property
    def num_states(self) -> int:
        return int(self.true_values.shape[1])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


def load_true_values(path: str | Path) -> TrueValues:
    """Reads and checks a true-values file; AnalysisError names the path and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise AnalysisError(f"{path}: no such file")
    if path.is_dir():
        raise AnalysisError(f"{path}: is a directory, not a true-values .npz file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, EOFError) as err:
        raise AnalysisError(
            f"{path}: not a true-values file (not a NumPy .npz archive: {err})"
        ) from None
    missing = [name for name in TRUE_VALUES_ARRAYS if name not in arrays]
    if missing:
        raise AnalysisError(
            f"{path}: not a true-values file: missing arrays {', '.join(missing)} "
            "(write one with `rllib analyze true-values`)"
        )
    _check_shapes(path, arrays)
    return TrueValues(path=path, arrays=arrays)


def _check_shapes(path: Path, arrays: dict[str, np.ndarray]) -> None:
    values = arrays["true_values"]
    if values.ndim != 2 or values.size == 0:
        raise AnalysisError(
            f"{path}: true_values must be a non-empty [levels, states] matrix, got shape {values.shape}"
        )
    levels, states = values.shape
    pool = len(arrays["pool_features"])
    expected = {
        "level_seeds": levels,
        "state_ids": states,
        "critic_values": states,
        "features": states,
        "state_frames": states,
        "pool_critic_values": pool,
        "pool_level_seeds": pool,
        "pool_episode_ids": pool,
    }
    wrong = [
        f"{name} has {len(arrays[name])}" for name, n in expected.items() if len(arrays[name]) != n
    ]
    if wrong:
        raise AnalysisError(
            f"{path}: inconsistent arrays: true_values is {levels} levels x {states} states and "
            f"the pool has {pool} steps, but {', '.join(wrong)}"
        )
    ids = arrays["state_ids"]
    if ids.min() < 0 or ids.max() >= pool:
        raise AnalysisError(
            f"{path}: inconsistent arrays: state_ids must index the {pool} pool steps"
        )


# --------------------------------------------------------------------------
# Gaussian mixtures and AIC
# --------------------------------------------------------------------------


@dataclass
class MixtureFit:
    """One GMM fit, in the units of the samples (not the standardized ones)."""

    components: int
    weights: np.ndarray  # [C]
    means: np.ndarray  # [C, D]
    stds: np.ndarray  # [C, D]
    log_likelihood: float  # total over the samples
    num_parameters: int
    aic: float
    bic: float

    def density(self, x: np.ndarray) -> np.ndarray:
        """The mixture's density at the points ``x`` (1-D fits only)."""
        x = np.asarray(x, dtype=np.float64)[:, None]
        means, stds = self.means[:, 0], self.stds[:, 0]
        gauss = np.exp(-0.5 * ((x - means) / stds) ** 2) / (stds * math.sqrt(2 * math.pi))
        return gauss @ self.weights

    def to_json(self) -> dict[str, Any]:
        return {
            "components": self.components,
            "weights": self.weights.tolist(),
            "means": self.means.tolist(),
            "stds": self.stds.tolist(),
            "log_likelihood": self.log_likelihood,
            "num_parameters": self.num_parameters,
            "aic": self.aic,
            "bic": self.bic,
        }


@dataclass
class MixtureSelection:
    """GMMs with 1..max components fit to the same samples, and the AIC choice.

    ``fits[C - 1]`` is None where every initialization of the C-component GMM
    was degenerate (see :func:`fit_mixtures`); such a C has no AIC.
    """

    fits: list[MixtureFit | None]
    num_samples: int
    kept_dims: np.ndarray  # the non-constant sample dimensions that were fit

    @property
    def aic(self) -> list[float | None]:
        return [None if fit is None else fit.aic for fit in self.fits]

    @property
    def aic_per_sample(self) -> list[float | None]:
        """AIC / N, the paper's curve (N = number of samples, here levels)."""
        return [None if fit is None else fit.aic / self.num_samples for fit in self.fits]

    @property
    def degenerate(self) -> list[int]:
        """The component counts C without a non-degenerate fit."""
        return [c for c, fit in enumerate(self.fits, start=1) if fit is None]

    @property
    def best(self) -> MixtureFit:
        """The fit with the smallest AIC (ties: fewer components)."""
        return min((fit for fit in self.fits if fit is not None), key=lambda fit: fit.aic)


def fit_mixtures(
    samples: np.ndarray,
    max_components: int,
    *,
    covariance_type: str = "diag",
    n_init: int = DEFAULT_N_INIT,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> MixtureSelection:
    """Fits GMMs with C = 1..max_components to ``samples`` ([N] or [N, D]) and scores them by AIC.

    Each dimension is standardized first (and a constant one dropped: its
    density is degenerate and it says nothing about clusters). A per-dimension
    affine map shifts the log-likelihood of every C by the same constant
    (-N * sum log scale), so the AIC choice is unchanged; it makes sklearn's
    reg_covar and initialization scale-free. The reported log-likelihood, AIC,
    BIC, means and stds are converted back to the samples' own units.

    Each C runs ``n_init`` EM initializations and keeps the most likely one
    that is not degenerate: a component explaining fewer than
    MIN_COMPONENT_SAMPLES samples collapses onto them and its likelihood grows
    without bound (up to reg_covar), which would let AIC pick ever more
    components (measured: a 1-sample component won AIC on 150 synthetic
    3-cluster samples). Where all initializations are degenerate, C has no
    fit (None; mclust's BIC is NA in that case). ``progress(C)`` is called
    after each C.
    """
    from sklearn.mixture import GaussianMixture

    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise AnalysisError(f"GMM samples must be [N] or [N, D], got shape {x.shape}")
    if covariance_type not in COVARIANCE_TYPES:
        raise AnalysisError(
            f"covariance type {covariance_type!r}; allowed: {list(COVARIANCE_TYPES)}"
        )
    num_samples = x.shape[0]
    if num_samples < MIN_COMPONENT_SAMPLES:
        raise AnalysisError(
            f"a GMM needs at least {MIN_COMPONENT_SAMPLES} samples, got {num_samples}"
        )
    if not 1 <= max_components <= num_samples:
        raise AnalysisError(
            f"{max_components} mixture components need 1 <= components <= samples; "
            f"there are {num_samples} samples"
        )
    kept = np.flatnonzero(np.ptp(x, axis=0) > 0)
    if kept.size == 0:
        raise AnalysisError(
            f"all {num_samples} samples are identical ({x[0].tolist()}): no mixture to fit"
        )
    x = x[:, kept]
    center, scale = x.mean(axis=0), x.std(axis=0)
    standardized = (x - center) / scale
    log_jacobian = num_samples * float(np.log(scale).sum())
    fits: list[MixtureFit | None] = []
    with single_threaded():
        for components in range(1, max_components + 1):
            random_state = np.random.RandomState(seed)
            best = None
            for _ in range(n_init):
                gmm = GaussianMixture(
                    n_components=components,
                    covariance_type=covariance_type,
                    max_iter=GMM_MAX_ITER,
                    reg_covar=GMM_REG_COVAR,
                    random_state=random_state,
                ).fit(standardized)
                if (gmm.weights_ * num_samples).min() < MIN_COMPONENT_SAMPLES:
                    continue
                log_likelihood = float(gmm.score(standardized)) * num_samples
                if best is None or log_likelihood > best[0]:
                    best = (log_likelihood, gmm)
            if best is None:
                fits.append(None)
            else:
                fits.append(
                    _mixture_fit(best[1], best[0] - log_jacobian, center, scale, num_samples)
                )
            if progress is not None:
                progress(components)
    return MixtureSelection(fits=fits, num_samples=num_samples, kept_dims=kept)


def _mixture_fit(
    gmm: Any, log_likelihood: float, center: np.ndarray, scale: np.ndarray, num_samples: int
) -> MixtureFit:
    """A fitted sklearn GaussianMixture on standardized samples, back in the samples' units."""
    components, dims = gmm.means_.shape
    diagonal = gmm.covariance_type == "diag"
    num_parameters = (
        components * dims + (components * dims if diagonal else components) + components - 1
    )
    variances = gmm.covariances_ if diagonal else gmm.covariances_[:, None]
    return MixtureFit(
        components=components,
        weights=gmm.weights_.copy(),
        means=gmm.means_ * scale + center,
        stds=np.sqrt(np.broadcast_to(variances, gmm.means_.shape)) * scale,
        log_likelihood=log_likelihood,
        num_parameters=num_parameters,
        aic=2 * num_parameters - 2 * log_likelihood,
        bic=num_parameters * math.log(num_samples) - 2 * log_likelihood,
    )


def similar_states(
    pool_features: np.ndarray,
    target: np.ndarray,
    *,
    count: int,
    exclude: np.ndarray,
    min_distance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` pool steps nearest to ``target`` in feature space: (indices, distances).

    Candidates are the steps not masked by ``exclude`` (the target's own
    episode: its neighbouring frames are near-copies of it) and farther than
    ``min_distance`` from the target (the paper's duplicate filter; 0 drops
    exact copies of the target's features). Nearest first.
    """
    distances = np.linalg.norm(pool_features - target[None, :], axis=1)
    candidates = np.flatnonzero(~exclude & (distances > min_distance))
    if len(candidates) < count:
        raise AnalysisError(
            f"--neighbours {count}: too few states: only {len(candidates)} pool steps qualify "
            f"(other episodes, feature distance > {min_distance:g}); lower --neighbours or --min-distance"
        )
    nearest = candidates[np.argsort(distances[candidates], kind="stable")[:count]]
    return nearest, distances[nearest]


# --------------------------------------------------------------------------
# Output helpers (shared with dve_rllib.analysis.decomposition)
# --------------------------------------------------------------------------


def check_out_dir(out: Path) -> None:
    """AnalysisError unless ``out`` is, or can become, a directory.

    Checked before any work and without creating anything, so that a command
    that fails later leaves no trace; ``write_outputs`` creates it.
    """
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                what = (
                    "is an existing file" if path == out else f"is inside {path}, an existing file"
                )
                raise AnalysisError(f"--out {out}: {what}; give a directory")
            return


def figure_png(figure: Figure) -> bytes:
    """PNG bytes of a matplotlib figure (no pyplot: no global state, no display needed)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return buffer.getvalue()


def json_bytes(report: dict[str, Any]) -> bytes:
    """Indented JSON; numpy scalars and arrays become plain numbers and lists."""

    def plain(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, np.generic):
            return value.item()
        raise TypeError(f"not JSON serializable: {type(value).__name__}")

    return json.dumps(report, indent=2, default=plain).encode()


def write_outputs(out: Path, files: dict[str, bytes]) -> None:
    """Writes all output files or none (``write_files``), only after all were computed."""
    for path in write_files(prepare_out_dir(out), files):
        print(f"written: {path}")


def require_positive(args: argparse.Namespace, *names: str) -> None:
    """AnalysisError naming the first of these integer options that is below 1."""
    for name in names:
        if getattr(args, name) < 1:
            raise AnalysisError(
                f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}"
            )


# --------------------------------------------------------------------------
# The commands
# --------------------------------------------------------------------------


def register_cli(subcommands: argparse._SubParsersAction) -> None:
    """Adds ``rllib analyze`` and its commands (decomposition's ``decompose`` among them)."""
    from dve_rllib.analysis import decomposition

    analyze = subcommands.add_parser(
        "analyze",
        help="the paper's analyses: true per-level values, value clusters, AIC choice of N_b, decomposition",
        description="The paper's analyses of a trained agent. Each command writes PNG and JSON "
        "files into --out DIR.",
    )
    commands = analyze.add_subparsers(dest="analysis", metavar="ANALYSIS", required=True)
    _add_true_values_parser(commands)
    _add_clusters_parser(commands)
    _add_aic_parser(commands)
    decomposition.add_analyze_command(commands)


def _add_true_values_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "true-values",
        help="true per-level value functions V(s_j, M_i) from per-level fine-tuned critic heads",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("checkpoint", help="a checkpoint_NNNNNN directory of a DVEPPO trial")
    parser.add_argument(
        "--levels", type=int, default=50, help="training levels K (paper Fig. 1: 50)"
    )
    parser.add_argument("--states", type=int, default=1000, help="states J (paper: 1000)")
    parser.add_argument(
        "--episodes-per-level", type=int, default=4, help="episodes played per level (default 4)"
    )
    parser.add_argument(
        "--steps", type=int, default=500, help="Adam steps per level's head (default 500)"
    )
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    parser.add_argument(
        "--num-envs", type=int, default=8, help="games played in parallel (default 8)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the level choice, the actions, the states"
    )
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=run_true_values)


def run_true_values(args: argparse.Namespace) -> int:
    """``rllib analyze true-values``: writes true_values.npz, true_values.json, true_values.png."""
    from dve_rllib.analysis.rollouts import load_agent

    require_positive(args, "levels", "states", "episodes_per_level", "steps", "num_envs")
    if not args.lr > 0:
        raise AnalysisError(f"--lr must be > 0, got {args.lr}")
    check_out_dir(args.out)
    agent = load_agent(args.checkpoint)
    seeds = training_level_seeds(agent.env_config, args.levels, np.random.default_rng(args.seed))
    print(
        f"true values of {agent.checkpoint}: {args.levels} levels x {args.states} states, "
        f"{args.episodes_per_level} episodes and {args.steps} fine-tuning steps per level",
        flush=True,
    )
    arrays, summary = compute_true_values(
        agent,
        seeds,
        num_states=args.states,
        episodes_per_level=args.episodes_per_level,
        steps=args.steps,
        lr=args.lr,
        num_envs=args.num_envs,
        seed=args.seed,
    )
    report = {
        "checkpoint": str(agent.checkpoint),
        "env_config": agent.env_config,
        "num_heads": agent.num_heads,
        "episodes_per_level": args.episodes_per_level,
        "fine_tune_steps": args.steps,
        "lr": args.lr,
        "seed": args.seed,
        "level_seeds": seeds,
        **summary,
    }
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_outputs(
        args.out,
        {
            "true_values.npz": buffer.getvalue(),
            "true_values.json": json_bytes(report),
            "true_values.png": figure_png(_heatmap(arrays)),
        },
    )
    return 0


def _heatmap(arrays: dict[str, np.ndarray]) -> Figure:
    """V(s_j, M_i) as an image, with the trained critic's V_hat(s_j) on the same scale below."""
    from matplotlib.figure import Figure

    values, seeds = arrays["true_values"], arrays["level_seeds"]
    critic = arrays["critic_values"]
    order = np.lexsort((critic, arrays["pool_level_seeds"][arrays["state_ids"]]))
    low, high = float(min(values.min(), critic.min())), float(max(values.max(), critic.max()))
    figure = Figure(figsize=(10, 2.5 + 0.12 * len(seeds)), layout="constrained")
    grid = figure.add_gridspec(2, 1, height_ratios=(max(4, len(seeds) // 2), 1))
    axes = figure.add_subplot(grid[0])
    image = axes.imshow(
        values[:, order],
        aspect="auto",
        interpolation="nearest",
        cmap="viridis",
        vmin=low,
        vmax=high,
    )
    axes.set_ylabel("fine-tuned head of level M_i")
    if len(seeds) <= 30:
        axes.set_yticks(range(len(seeds)), [str(s) for s in seeds], fontsize=7)
    axes.set_xticks([])
    axes.set_title(f"True per-level values: {values.shape[0]} levels x {values.shape[1]} states")
    critic_axes = figure.add_subplot(grid[1], sharex=axes)
    critic_axes.imshow(
        critic[order][None, :],
        aspect="auto",
        interpolation="nearest",
        cmap="viridis",
        vmin=low,
        vmax=high,
    )
    critic_axes.set_yticks([0], ["critic V_hat"], fontsize=8)
    critic_axes.set_xlabel("state s_j (grouped by the level it was played in, then by V_hat)")
    figure.colorbar(image, ax=[axes, critic_axes], label="value")
    return figure


def _add_clusters_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "clusters",
        help="clustering hypothesis (Fig. 1): V(s, M_i) over levels with a GMM vs the critic's V_hat on similar states",
        description="Per state s_j: the histogram of the true values V(s_j, M_i) over the levels "
        "with a GMM (components chosen by AIC over 1..--max-components) overlaid, next to the "
        "histogram of the trained critic's V_hat over the --neighbours states nearest to s_j "
        "in CNN feature space (from other episodes, farther than --min-distance).",
    )
    parser.add_argument(
        "true_values", type=Path, help="a true_values.npz of `rllib analyze true-values`"
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--state", type=int, action="append", help="state index j (repeatable)")
    which.add_argument("--states", type=int, default=4, help="N states drawn at random (default 4)")
    parser.add_argument("--neighbours", type=int, default=200, help="similar states k (paper: 200)")
    parser.add_argument(
        "--min-distance", type=float, default=0.0, help="duplicate filter on ||phi(s_j) - phi(s)||"
    )
    parser.add_argument(
        "--max-components", type=int, default=10, help="largest GMM tried (default 10)"
    )
    parser.add_argument(
        "--n-init",
        type=int,
        default=DEFAULT_N_INIT,
        help=f"EM initializations per fit (default {DEFAULT_N_INIT})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the state choice and the GMMs")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=run_clusters)


def run_clusters(args: argparse.Namespace) -> int:
    """``rllib analyze clusters``: writes clusters.png and clusters.json."""
    from tqdm import tqdm

    require_positive(args, "neighbours", "max_components", "n_init")
    if args.state is None:
        require_positive(args, "states")
    check_out_dir(args.out)
    data = load_true_values(args.true_values)
    states = _chosen_states(args, data)
    if args.max_components > data.num_levels:
        raise AnalysisError(
            f"--max-components {args.max_components}: too few levels: {data.path} has "
            f"{data.num_levels} levels, one GMM sample each"
        )
    if args.neighbours < args.max_components:
        raise AnalysisError(
            f"--neighbours {args.neighbours} must be >= --max-components {args.max_components} "
            "(the critic's values on them are fit by the same GMMs)"
        )
    episodes = data["pool_episode_ids"]
    pool_ids = [int(data["state_ids"][j]) for j in states]
    similar = [
        similar_states(
            data["pool_features"],
            data["features"][j],
            count=args.neighbours,
            exclude=episodes == episodes[pool_id],
            min_distance=args.min_distance,
        )
        for j, pool_id in zip(states, pool_ids, strict=True)
    ]
    results, fits = [], []
    for j, pool_id, (neighbours, distances) in zip(
        tqdm(states, desc="fitting GMMs", unit="state"), pool_ids, similar, strict=True
    ):
        true = data.true_values[:, j]
        critic = data["pool_critic_values"][neighbours]
        fit_options = {"n_init": args.n_init, "seed": args.seed}
        true_fits = fit_mixtures(true, args.max_components, **fit_options)
        critic_fits = fit_mixtures(critic, args.max_components, **fit_options)
        fits.append(true_fits)
        results.append(
            {
                "state": j,
                "level_seed": int(data["pool_level_seeds"][pool_id]),
                "critic_value": float(data["critic_values"][j]),
                "true_values": {
                    "samples": true,
                    "mean": float(true.mean()),
                    "std": float(true.std()),
                    **_selection_json(true_fits),
                },
                "similar_states": {
                    "pool_ids": neighbours,
                    "feature_distance_min": float(distances[0]),
                    "feature_distance_max": float(distances[-1]),
                    "critic_values": critic,
                    "mean": float(critic.mean()),
                    "std": float(critic.std()),
                    **_selection_json(critic_fits),
                },
            }
        )
    figure = _clusters_figure(data, results, fits)
    report = {
        "true_values_file": str(data.path),
        "levels": data.num_levels,
        "neighbours": args.neighbours,
        "min_distance": args.min_distance,
        "max_components": args.max_components,
        "states": results,
    }
    write_outputs(
        args.out, {"clusters.png": figure_png(figure), "clusters.json": json_bytes(report)}
    )
    return 0


def _chosen_states(args: argparse.Namespace, data: TrueValues) -> list[int]:
    if args.state is not None:
        bad = [j for j in args.state if not 0 <= j < data.num_states]
        if bad:
            raise AnalysisError(
                f"--state {bad[0]}: {data.path} has {data.num_states} states (0..{data.num_states - 1})"
            )
        return list(dict.fromkeys(args.state))
    if args.states > data.num_states:
        raise AnalysisError(
            f"--states {args.states}: too few states: {data.path} has {data.num_states}"
        )
    rng = np.random.default_rng(args.seed)
    return sorted(int(j) for j in rng.choice(data.num_states, size=args.states, replace=False))


def _selection_json(selection: MixtureSelection) -> dict[str, Any]:
    best = selection.best
    return {
        "aic_per_components": dict(
            zip(range(1, len(selection.fits) + 1), selection.aic, strict=True)
        ),
        "best_components": best.components,
        "gmm_weights": best.weights,
        "gmm_means": best.means[:, 0],
        "gmm_stds": best.stds[:, 0],
    }


def _clusters_figure(
    data: TrueValues, results: list[dict[str, Any]], true_fits: list[MixtureSelection]
) -> Figure:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12, 3 * len(results)), layout="constrained")
    grid = figure.add_gridspec(len(results), 3, width_ratios=(1, 2.2, 2.2))
    for row, (result, selection) in enumerate(zip(results, true_fits, strict=True)):
        true = result["true_values"]["samples"]
        critic = result["similar_states"]["critic_values"]
        frame_axes = figure.add_subplot(grid[row, 0])
        frame_axes.imshow(data["state_frames"][result["state"]])
        frame_axes.set_axis_off()
        frame_axes.set_title(f"state {result['state']} (level {result['level_seed']})", fontsize=9)

        true_axes = figure.add_subplot(grid[row, 1])
        true_axes.hist(true, bins="auto", density=True, color="tab:blue", alpha=0.6)
        xs = np.linspace(true.min() - 0.1 * np.ptp(true), true.max() + 0.1 * np.ptp(true), 400)
        best = selection.best
        true_axes.plot(
            xs, best.density(xs), color="black", label=f"GMM, C = {best.components} (AIC)"
        )
        true_axes.set_title(f"true values V(s_j, M_i) over {data.num_levels} levels", fontsize=9)
        true_axes.legend(fontsize=8)

        critic_axes = figure.add_subplot(grid[row, 2], sharex=true_axes)
        critic_axes.hist(critic, bins="auto", density=True, color="tab:orange", alpha=0.6)
        critic_axes.axvline(
            result["critic_value"], color="black", linestyle="--", label="V_hat(s_j)"
        )
        critic_axes.set_title(f"critic V_hat over {len(critic)} similar states", fontsize=9)
        critic_axes.legend(fontsize=8)
        if row == len(results) - 1:
            true_axes.set_xlabel("value")
            critic_axes.set_xlabel("value")
    return figure


def _add_aic_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "aic",
        help="choice of N_b: AIC/N of GMMs with 1..max components on the [levels x states] values",
        description="Fits GMMs with C = 1..--max-components components to the true-values matrix, "
        "each level one sample of its J-dimensional value vector (V(s_1, M_i), ..., V(s_J, M_i)), "
        "with per-state (diagonal) or spherical covariance, and chooses N_b = argmin_C AIC. The "
        "curve is shown as AIC/N, N = number of levels.",
    )
    parser.add_argument(
        "true_values", type=Path, help="a true_values.npz of `rllib analyze true-values`"
    )
    parser.add_argument("--max-components", type=int, default=10, help="largest C (paper: 10)")
    parser.add_argument(
        "--covariance",
        choices=COVARIANCE_TYPES,
        default="diag",
        help="GMM covariance (default diag)",
    )
    parser.add_argument(
        "--n-init",
        type=int,
        default=DEFAULT_N_INIT,
        help=f"EM initializations per C (default {DEFAULT_N_INIT})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the GMMs")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=run_aic)


def choose_num_heads(
    true_values: np.ndarray, max_components: int, **fit_options: Any
) -> MixtureSelection:
    """The AIC over C for a [levels x states] matrix; N_b = ``.best.components``.

    The rows (levels) are the samples, each a J-dimensional vector of values
    (see docs/analyses.md for why); ``fit_options`` go to :func:`fit_mixtures`.
    """
    return fit_mixtures(true_values, max_components, **fit_options)


def run_aic(args: argparse.Namespace) -> int:
    """``rllib analyze aic``: writes aic.png and aic.json."""
    from tqdm import tqdm

    require_positive(args, "max_components", "n_init")
    check_out_dir(args.out)
    data = load_true_values(args.true_values)
    if args.max_components > data.num_levels:
        raise AnalysisError(
            f"--max-components {args.max_components}: too few levels: {data.path} has "
            f"{data.num_levels} levels (the GMM samples); a GMM cannot have more components than samples"
        )
    with tqdm(total=args.max_components, desc="fitting GMMs", unit="C") as bar:
        selection = choose_num_heads(
            data.true_values,
            args.max_components,
            covariance_type=args.covariance,
            n_init=args.n_init,
            seed=args.seed,
            progress=lambda components: bar.update(1),
        )
    report = {
        "true_values_file": str(data.path),
        "levels": data.num_levels,
        "states": data.num_states,
        "states_fit": int(len(selection.kept_dims)),
        "constant_states_dropped": int(data.num_states - len(selection.kept_dims)),
        "covariance": args.covariance,
        "components": list(range(1, len(selection.fits) + 1)),
        "aic": selection.aic,
        "aic_per_level": selection.aic_per_sample,
        "degenerate_components": selection.degenerate,
        "bic": [None if fit is None else fit.bic for fit in selection.fits],
        "log_likelihood": [None if fit is None else fit.log_likelihood for fit in selection.fits],
        "num_parameters": [None if fit is None else fit.num_parameters for fit in selection.fits],
        "num_heads": selection.best.components,
        "best_weights": selection.best.weights,
    }
    print(
        f"N_b = argmin AIC = {report['num_heads']} (C = 1..{args.max_components}, {data.num_levels} levels)"
    )
    write_outputs(
        args.out, {"aic.png": figure_png(_aic_figure(selection)), "aic.json": json_bytes(report)}
    )
    return 0


def _aic_figure(selection: MixtureSelection) -> Figure:
    from matplotlib.figure import Figure

    fitted = [fit for fit in selection.fits if fit is not None]
    components = [fit.components for fit in fitted]
    curve = [fit.aic / selection.num_samples for fit in fitted]
    best = selection.best
    figure = Figure(figsize=(6, 4), layout="constrained")
    axes = figure.add_subplot()
    axes.plot(components, curve, marker="o")
    axes.plot(
        [best.components],
        [best.aic / selection.num_samples],
        marker="*",
        markersize=16,
        color="tab:red",
        linestyle="none",
        label=f"minimum: N_b = {best.components}",
    )
    axes.set_xticks(components)
    axes.set_xlabel("GMM components C")
    axes.set_ylabel("AIC / N")
    axes.set_title(f"AIC / N over C, N = {selection.num_samples} levels")
    if selection.degenerate:
        axes.text(
            0.02,
            0.02,
            f"no fit for C in {selection.degenerate}: a component of < {MIN_COMPONENT_SAMPLES} levels",
            transform=axes.transAxes,
            fontsize=8,
        )
    axes.legend()
    return figure
