"""Synthetic inputs of the analyses, shared by tests/analysis and tests/cli.

- Tune trial dirs (``make_params``, ``result_rows``, ``write_trial``,
  ``run_trial``, ``write_paper_runs``): params.json and result.json in the
  layout RLlib 2.60 + Tune write them (checked against a real, trimmed trial
  in ``data/`` by ``test_results.test_the_generator_writes_the_real_format``):
  in particular the evaluation block is repeated unchanged in the row after
  an evaluation and is NaN after that, with non-cumulative "lifetime" counters.
- True-values files (``three_cluster_levels``, ``synthetic_true_values``).
- Played episodes (``episode_record``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

REAL_TRIAL = (
    Path(__file__).parent
    / "data"
    / "coinrun-short"
    / "DVEPPO_procgen_7ff75_00000_0_2026-12-14_18-52-24"
)
STEPS_PER_ITERATION = 1000
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert len(data) > 2000, path  # a rendered figure, not an empty canvas


# --------------------------------------------------------------------------- Tune trial dirs


def make_params(
    game: str = "coinrun",
    head: str = "dve",
    schedule: str = "always",
    seed: int | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """A DVEPPO params.json, nested as Tune writes it (a subset of the ~300 keys)."""
    env_config = {
        "env_name": game,
        "distribution_mode": "easy",
        "num_levels": 500,
        "start_level": 0,
        "level_split": "train",
    }
    params = {
        "env": "procgen",
        "env_config": env_config,
        "evaluation_config": {"env_config": {**env_config, "level_split": "test"}},
        "evaluation_interval": 2,
        "dve_value_head": head,
        "dve_num_heads": 3,
        "dve_cc_schedule": schedule,
        "dve_k1": 0.1,
        "dve_k2": 1.0,
        "seed": seed,
    }
    params.update(extra)
    return params


def _episode_block(
    reward: float,
    length: float,
    episodes: int,
    episodes_lifetime: float,
    steps: int,
    steps_lifetime: float,
    weights_seq_no: float,
) -> dict[str, Any]:
    """An env_runners block as RLlib 2.60 writes it (every episode with this reward and length)."""
    return {
        "episode_return_mean": reward,
        "episode_return_min": reward,
        "episode_return_max": reward,
        "episode_len_mean": length,
        "episode_len_min": length,
        "episode_len_max": length,
        "agent_episode_return_mean": {"default_agent": reward},
        "module_episode_return_mean": {"default_policy": reward},
        "num_episodes": episodes,
        "num_episodes_lifetime": episodes_lifetime,
        "num_env_steps_sampled": steps,
        "num_env_steps_sampled_lifetime": steps_lifetime,
        "weights_seq_no": weights_seq_no,
    }


def _eval_block(iteration: int, reward: float, length: float) -> dict[str, Any]:
    # num_episodes_lifetime is not cumulative over evaluations (as in RLlib 2.60).
    return _episode_block(
        reward, length, 10, 10.0, int(10 * length), float(10 * length), float(iteration)
    )


def _nan_block(last: dict[str, Any]) -> dict[str, Any]:
    """The placeholder RLlib reports between evaluations: NaN, except the lifetime counters."""
    return {
        key: value
        if key.endswith("_lifetime")
        else {k: math.nan for k in value}
        if isinstance(value, dict)
        else math.nan
        for key, value in last.items()
    }


def result_rows(
    train: list[tuple[float, float]],
    evals: dict[int, tuple[float, float]] | None = None,
    params: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Result rows: iteration i (1-based) reports train[i-1] = (return, length) and evals[i]."""
    evals = evals or {}
    params = params or make_params()
    rows, episodes, last_eval, stale = [], 0, None, False
    for iteration, (reward, length) in enumerate(train, 1):
        episodes += 2
        steps = iteration * STEPS_PER_ITERATION
        row: dict[str, Any] = {
            "env_runners": _episode_block(
                reward,
                length,
                2,
                float(episodes),
                STEPS_PER_ITERATION,
                float(steps),
                float(iteration - 1),
            ),
            "num_env_steps_sampled_lifetime": float(steps),
            "dve": {"cc_active": 1.0, "cc_switch_env_step": 0, "env_steps": steps},
            "done": iteration == len(train),
            "training_iteration": iteration,
            "trial_id": "abcde_00000",
            "timestamp": 1797274354 + iteration,
            "time_total_s": 10.0 * iteration,
            "config": params,
        }
        if iteration in evals:
            last_eval, stale = _eval_block(iteration, *evals[iteration]), True
            row["evaluation"] = {
                "env_runners": last_eval,
                "num_healthy_workers": 0,
                "actor_manager_num_outstanding_async_reqs": 0,
                "num_remote_worker_restarts": 0,
                "num_env_runners_dropped_lifetime": 0,
            }
        elif last_eval is not None:
            # The row after an evaluation repeats it; later rows hold NaN.
            row["evaluation"] = {"env_runners": last_eval if stale else _nan_block(last_eval)}
            stale = False
        rows.append(row)
    return rows


def write_trial(
    parent: Path,
    name: str,
    params: dict[str, Any],
    rows: list[dict[str, Any]],
) -> Path:
    """A Tune trial dir: params.json and result.json (one JSON object per line, NaN literal)."""
    trial = parent / name
    trial.mkdir(parents=True)
    (trial / "params.json").write_text(json.dumps(params, indent=2))
    (trial / "result.json").write_text("".join(json.dumps(row) + "\n" for row in rows))
    return trial


def run_trial(
    parent: Path,
    name: str,
    params: dict[str, Any],
    final_test: tuple[float, float],
    iterations: int = 4,
) -> Path:
    """A trial whose last evaluation (at its last iteration) reports final_test = (return, length).

    The earlier evaluation (iteration 2) and the training levels report other
    numbers, so a table that reads the wrong report or level set shows it.
    """
    rows = result_rows(
        train=[(100.0, 1.0)] * iterations,
        evals={2: (-50.0, 7.0), iterations: final_test},
        params=params,
    )
    return write_trial(parent, name, params, rows)


def write_paper_runs(tmp_path: Path) -> Path:
    """An experiment storage dir: coinrun and plunder (3 variants), bigfish (PPO only)."""
    storage = tmp_path / "storage"
    cells = {
        # (game, head, schedule): [(seed, final (return, length)), ...]
        ("coinrun", "scalar", "off"): [(0, (5.0, 200.0)), (1, (7.0, 100.0))],
        ("coinrun", "dve", "off"): [(0, (8.0, 100.0)), (1, (8.0, 200.0))],
        ("coinrun", "dve", "always"): [(0, (9.0, 50.0))],
        ("plunder", "scalar", "off"): [(None, (10.0, 1000.0)), (None, (12.0, 1000.0))],
        ("plunder", "dve", "off"): [(0, (20.0, 500.0)), (1, (16.0, 500.0))],
        ("plunder", "dve", "after"): [(0, (18.0, 300.0)), (1, (18.0, 300.0))],
        ("bigfish", "scalar", "off"): [(0, (3.0, 100.0))],
    }
    for (game, head, schedule), runs in cells.items():
        experiment = storage / f"{game}-{head}-{schedule}"
        for index, (seed, final) in enumerate(runs):
            params = make_params(game, head, schedule, seed)
            run_trial(experiment, f"DVEPPO_procgen_{index:05d}", params, final)
        (experiment / "experiment_state-2026-12-14.json").write_text("{}")
    return storage


# --------------------------------------------------------------------------- true values


def three_cluster_levels(seed: int, levels: int = 120, states: int = 30) -> np.ndarray:
    """[levels x states] values: each level follows one of 3 value functions, plus noise."""
    rng = np.random.default_rng(seed)
    value_functions = rng.normal(0.0, 3.0, (3, states))
    return value_functions[np.arange(levels) % 3] + rng.normal(0.0, 0.5, (levels, states))


def three_mode_samples(seed: int, count: int = 600) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(mean, 1.0, count // 3) for mean in (-4.0, 0.0, 4.0)])


def synthetic_true_values(
    path: Path, levels: int = 12, states: int = 30, pool: int = 300, **replace
) -> Path:
    """A valid true-values file: 3 value functions over the levels, a pool of 30 episodes."""
    rng = np.random.default_rng(0)
    state_ids = np.sort(rng.choice(pool, states, replace=False))
    pool_features = rng.normal(size=(pool, 8)).astype(np.float32)
    pool_critic = rng.normal(size=pool).astype(np.float32)
    arrays = {
        "true_values": three_cluster_levels(0, levels, states).astype(np.float32),
        "level_seeds": np.arange(levels, dtype=np.int64),
        "state_ids": state_ids,
        "critic_values": pool_critic[state_ids],
        "features": pool_features[state_ids],
        "state_frames": rng.integers(0, 256, (states, 64, 64, 3), dtype=np.uint8),
        "pool_features": pool_features,
        "pool_critic_values": pool_critic,
        "pool_level_seeds": np.arange(pool, dtype=np.int64) % levels,
        "pool_episode_ids": np.arange(pool, dtype=np.int64) // 10,
    }
    arrays.update(replace)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)
    return path


# --------------------------------------------------------------------------- episodes


def episode_record(rewards, values, solved):
    """An EpisodeRecord of level 7 with these rewards and critic values (features: zeros)."""
    from dve_rllib.procgen.evaluate import EpisodeRecord

    length = len(rewards)
    zeros = np.zeros((length, 2), np.float32)
    return EpisodeRecord(
        level_seed=7,
        rewards=np.asarray(rewards, np.float32),
        alpha=zeros,
        mu=zeros,
        values=np.asarray(values, np.float32),
        latents=zeros,
        features=zeros,
        solved=solved,
    )
