"""Playing episodes with a trained RLModule outside RLlib's env runners.

:func:`load_agent` reads a DVE checkpoint's learner module (critic included)
and its config; :func:`play_episodes` steps a module on a vector env, or on a
list of envs, for a number of episodes, and an :class:`EpisodeRecorder` of
the domain decides how actions are chosen and what is kept of each step and
episode.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.checkpoint.loading import CheckpointError, read_checkpoint

Progress = Callable[[int, int], None]


@dataclass
class Agent:
    """A trained module (with its critic) and the training config it came from."""

    module: Any  # dve_rllib.models.actor_critic.ActorCriticRLModule
    config: dict[str, Any]
    checkpoint: Path

    @property
    def env_config(self) -> dict[str, Any]:
        return dict(self.config.get("env_config") or {})

    @property
    def num_heads(self) -> int:
        """N_b, the critic's value heads (1 for the scalar critic)."""
        from dve_rllib.models.actor_critic import resolve_model_config

        config = resolve_model_config(self.module.model_config)
        return 1 if config["dve_value_head"] == "scalar" else int(config["dve_num_heads"])


def load_agent(checkpoint: str | os.PathLike) -> Agent:
    """Loads the learner's module and the config of a DVE algorithm's checkpoint.

    Raises CheckpointError naming the path for a missing path, a directory
    that is not an RLlib algorithm checkpoint, and a checkpoint of another
    kind (another algorithm or module).
    """
    # Ray and torch (through the module) are heavy: imported when an agent is loaded.
    from ray.rllib.core.rl_module.rl_module import RLModule

    from dve_rllib.models.actor_critic import ActorCriticRLModule

    info = read_checkpoint(checkpoint)
    if not info.is_dveppo:
        raise CheckpointError(
            f"{info.path}: checkpoint of the wrong kind: a {info.algorithm} checkpoint, not DVEPPO"
        )
    if not info.module_dir.is_dir():
        raise CheckpointError(
            f"{info.path}: not a single-agent DVEPPO checkpoint: no module at "
            f"{info.module_dir.relative_to(info.path)}"
        )
    module = RLModule.from_checkpoint(info.module_dir)
    if not isinstance(module, ActorCriticRLModule):
        raise CheckpointError(
            f"{info.path}: checkpoint of the wrong kind: its module is {type(module).__name__}, "
            "not dve_rllib's ActorCriticRLModule"
        )
    module.eval()
    return Agent(module=module, config=info.config, checkpoint=info.path)


class EpisodeRecorder:
    """A domain's part of :func:`play_episodes`: the forward pass, the actions, what is kept.

    ``lane`` is the index of a sub-env, ``row`` its row in the batch of the
    step. Subclasses override :meth:`actions` and :meth:`end`, and the other
    hooks where they keep more.
    """

    def forward(self, module: Any, batch: dict[str, Any]) -> dict[str, Any]:
        """The module's outputs for a batch of one step per row ([B, 1, ...])."""
        return module.forward_exploration(batch)

    def actions(self, out: dict[str, Any], lanes: Sequence[int]) -> Sequence[int] | np.ndarray:
        """The action of each row of the batch (``lanes[row]`` is its sub-env)."""
        raise NotImplementedError

    def begin(self, lane: int, episode: int) -> None:
        """``lane`` starts its ``episode``-th episode (counted from 0 per lane)."""

    def step(
        self, lane: int, row: int, out: dict[str, Any], obs: Any, reward: float, info: dict
    ) -> None:
        """One step of ``lane``'s open episode: ``obs`` was seen, ``reward`` received."""

    def end(self, lane: int, info: dict[str, Any]) -> Any:
        """``lane``'s open episode ended with this step's ``info``; returns its record."""
        raise NotImplementedError


def play_episodes(
    module: Any,
    env: Any,
    num_episodes: int,
    recorder: EpisodeRecorder,
    *,
    seed: int | None = None,
    progress: Progress | None = None,
) -> list[Any]:
    """Plays ``num_episodes`` full episodes; returns the recorder's records in the order they end.

    ``env`` is a gymnasium vector env with NEXT_STEP autoreset (all sub-envs
    step together; the autoreset step belongs to no episode), or a sequence
    of envs (each is reset here when its episode ends, and stops when it has
    played its share). Sub-env v plays a fixed share of the episodes, the
    first ``num_episodes % V`` one more (not "the first N to finish", which
    would favour short episodes). The module's recurrent state starts from
    ``get_initial_state()`` with every episode. ``seed`` goes to the first
    reset of each env; ``progress(done, total)`` is called after each episode.
    """
    # torch and RLlib are heavy: imported when episodes are played.
    import torch
    from ray.rllib.core.columns import Columns

    lanes = _EnvList(env) if isinstance(env, Sequence) else _VectorEnv(env)
    n = lanes.num_envs
    quotas = [num_episodes // n + (1 if v < num_episodes % n else 0) for v in range(n)]
    initial = {k: torch.from_numpy(np.asarray(v)) for k, v in module.get_initial_state().items()}
    played = [0] * n
    states = [{k: t.clone() for k, t in initial.items()} for _ in range(n)]
    obs = lanes.reset(seed, quotas)
    for v in range(n):
        if quotas[v]:
            recorder.begin(v, 0)
    records: list[Any] = []
    while len(records) < num_episodes:
        rows = lanes.rows(played, quotas)
        batch = {
            Columns.OBS: _stacked([obs[v] for v in rows]),
            Columns.STATE_IN: {k: torch.stack([states[v][k] for v in rows]) for k in initial},
        }
        with torch.no_grad():
            out = recorder.forward(module, batch)
            actions = recorder.actions(out, rows)
        steps = lanes.step(rows, actions)
        state_out = out.get(Columns.STATE_OUT, {})
        for row, v in enumerate(rows):
            next_obs, reward, terminated, truncated, info = steps[row]
            if lanes.in_episode(v) and played[v] < quotas[v]:
                recorder.step(v, row, out, obs[v], reward, info)
                if terminated or truncated:
                    records.append(recorder.end(v, info))
                    played[v] += 1
                    if progress is not None:
                        progress(len(records), num_episodes)
            states[v] = {k: state_out[k][row] for k in state_out}
            obs[v] = next_obs
        for v in lanes.started(steps, rows, played, quotas, obs):
            states[v] = {k: t.clone() for k, t in initial.items()}
            if played[v] < quotas[v]:
                recorder.begin(v, played[v])
    return records


def _stacked(observations: list[Any]) -> Any:
    """One step's observations of the batch's rows as tensors [B, 1, ...] (a dict: per key)."""
    import torch

    if isinstance(observations[0], dict):
        return {
            key: torch.from_numpy(np.stack([o[key] for o in observations]))[:, None]
            for key in observations[0]
        }
    return torch.from_numpy(np.stack(observations))[:, None]


class _VectorEnv:
    """A vector env: every sub-env steps; one that ended autoresets on its next step."""

    def __init__(self, env: Any):
        self.env = env
        self.num_envs = int(env.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)  # this step is an autoreset step
        self._done = np.zeros(self.num_envs, dtype=bool)

    def reset(self, seed: int | None, quotas: list[int]) -> list[Any]:
        observations, _ = self.env.reset(seed=seed)
        return _split(observations, self.num_envs)

    def rows(self, played: list[int], quotas: list[int]) -> list[int]:
        return list(range(self.num_envs))

    def step(self, rows: list[int], actions: Any) -> list[tuple]:
        observations, rewards, terminated, truncated, infos = self.env.step(np.asarray(actions))
        self._done = terminated | truncated
        return [
            (o, rewards[i], terminated[i], truncated[i], _row(infos, i))
            for i, o in enumerate(_split(observations, self.num_envs))
        ]

    def in_episode(self, lane: int) -> bool:
        return not self._autoreset[lane]

    def started(self, steps, rows, played, quotas, obs) -> list[int]:
        """The sub-envs whose autoreset step this was: they show a new episode's first frame."""
        started = [int(v) for v in np.flatnonzero(self._autoreset)]
        self._autoreset = self._done
        return started


class _EnvList:
    """Single envs: each steps while it has episodes to play and is reset here."""

    def __init__(self, envs: Sequence[Any]):
        self.envs = list(envs)
        self.num_envs = len(self.envs)

    def reset(self, seed: int | None, quotas: list[int]) -> list[Any]:
        return [
            env.reset(seed=seed)[0] if q else None for env, q in zip(self.envs, quotas, strict=True)
        ]

    def rows(self, played: list[int], quotas: list[int]) -> list[int]:
        return [v for v in range(self.num_envs) if played[v] < quotas[v]]

    def step(self, rows: list[int], actions: Any) -> list[tuple]:
        return [self.envs[v].step(int(action)) for v, action in zip(rows, actions, strict=True)]

    def in_episode(self, lane: int) -> bool:
        return True

    def started(self, steps, rows, played, quotas, obs) -> list[int]:
        """The envs whose episode ended and that have more to play: reset, without a seed."""
        started = []
        for (_, _, terminated, truncated, _), v in zip(steps, rows, strict=True):
            if (terminated or truncated) and played[v] < quotas[v]:
                obs[v], _ = self.envs[v].reset()
                started.append(v)
        return started


def _split(observations: Any, num_envs: int) -> list[Any]:
    """A vector env's batched observation as one observation per sub-env."""
    return [_row(observations, i) for i in range(num_envs)]


def _row(batched: Any, index: int) -> Any:
    """Sub-env ``index``'s part of a vector env's batched value (dicts: per key)."""
    if isinstance(batched, dict):
        return {key: _row(value, index) for key, value in batched.items()}
    return batched[index]
