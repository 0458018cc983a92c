"""SAVN's evaluation of navigation agents: a split's episodes, and ``full_eval``'s model selection.

:func:`evaluate_navigation` (``rllib evaluate CHECKPOINT --split val|test``)
plays the first N episodes of the split's fixed, ordered evaluation sequence
(``NavigationEnv``: episode i is of room type i mod R) with the checkpoint's
RLModule in this process and reports SAVN's metrics
(``dve_rllib.navigation.metrics.aggregate``): success, SPL, total
reward and episode length overall, per room type and in the buckets
``GreaterThan/1`` and ``GreaterThan/5``.

The default N is 250 episodes per room type (1,000 for SAVN's four):
SAVN's ``main_eval`` runs one process per room type with 250 episodes each,
so the default reproduces its evaluation size, and N a multiple of R keeps
the room types equally weighted in the overall means.

The episodes depend only on the env settings, the split, ``seed`` and N:
not on the checkpoint, not on ``num_envs`` (env v of V plays episodes v,
v + V, ...) and not on the seed the agent was trained with (the env's
``seed`` key is replaced by ``seed``), so every checkpoint, and every agent,
is scored on the same episodes. Actions are sampled (SAVN's evaluation
samples too, with its model in eval mode: no dropout) from a generator per
episode, seeded by (seed, episode index), so a report does not depend on
``num_envs`` either; ``explore=False`` takes the most likely action.

:func:`select_and_test` (``rllib analyze navigation-select``) is SAVN's
``full_eval``: every checkpoint of a trial on val, the best by val success
(ties: val SPL, then the earliest checkpoint, as SAVN's strict ``>`` keeps
the first), that one on test; one row per trial in a Markdown table of the
paper's navigation table (SPL, Success, Total Reward; SPL and success in %), its four
rows (A3C, Dynamic A3C, SAVN, Dynamic SAVN: :func:`paper_method`) with the paper's
numbers beside the runs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import (
    check_out_dir,
    check_out_file,
    json_bytes,
    markdown_table,
    write_file,
    write_files,
)
from dve_rllib.checkpoint.loading import (
    TRIAL_FILES,
    CheckpointInfo,
    ctor_file_name,
    read_checkpoint,
    resolve_checkpoint,
    trial_checkpoints,
)
from dve_rllib.navigation import metrics
from dve_rllib.variants import variant_of

#: The env name NavigationEnv is registered under (``dve_rllib.register_envs``).
NAVIGATION_ENV = "navigation"
#: The evaluation splits (the train split draws random episodes, not a fixed sequence).
EVAL_SPLITS = ("val", "test")
DEFAULT_SPLIT = "val"  # SAVN's --test_or_val default: test is for the selected model
#: SAVN's main_eval: 250 episodes per room type.
DEFAULT_EPISODES_PER_ROOM_TYPE = 250
DEFAULT_NUM_ENVS = 4
SELECT_JSON = "navigation_select.json"
SELECT_MARKDOWN = "navigation_select.md"
#: The paper's navigation table (AI2-THOR, SAVN's test split): SPL %, success %, total
#: reward, its four rows in its order. "Dynamic": the DVE critic with L_CC.
PAPER_TABLE = {
    "A3C": (14.3, 31.8, 1.413),
    "Dynamic A3C": (15.4, 36.5, 1.638),
    "SAVN": (15.19, 37.1, 1.652),
    "Dynamic SAVN": (14.81, 38.7, 1.824),
}
#: The base algorithm's name in the table: DVEIMPALA is this project's A3C stand-in,
#: SAVN (``dve_rllib.navigation.savn.algorithm``) the self-adaptive agent on the same learner.
_BASE_NAMES = {"DVEIMPALA": "A3C", "DVEPPO": "PPO", "SAVN": "SAVN"}
# Env keys that place an env among RLlib's runners; the player sets its own.
_RUNNER_KEYS = ("vector_index", "num_envs_per_env_runner")

Progress = Callable[[int, int], None]


# ---------------------------------------------------------------- checkpoints


def is_navigation_checkpoint(info: CheckpointInfo) -> bool:
    """Whether the checkpoint's algorithm trained on NavigationEnv (by name or by class)."""
    env = info.config.get("env")
    if isinstance(env, str):
        return env == NAVIGATION_ENV or env.rsplit(".", 1)[-1] == "NavigationEnv"
    from dve_rllib.navigation.env import NavigationEnv

    return isinstance(env, type) and issubclass(env, NavigationEnv)


def agent_label(info: CheckpointInfo) -> str:
    """The table's row label: A3C (scalar critic), Dynamic A3C (DVE / Sparse DVE critic).

    The variant is read from the config (``variants.variant_of``); the base
    name from the algorithm (DVEIMPALA: A3C, DVEPPO: PPO).
    """
    base = _BASE_NAMES.get(info.algorithm, info.algorithm)
    variant = variant_of(info.config)
    if variant == "ppo":
        return base
    if variant == "dve":
        return f"Dynamic {base} (DVE)"
    if variant == "sparse_dve":
        return f"Dynamic {base} (Sparse DVE)"
    return f"{base} ({info.config.get('dve_value_head')!s} critic)"


def paper_method(algorithm: str, config: Mapping[str, Any]) -> str | None:
    """The paper's row a run belongs to, from its algorithm and ``dve_value_head``; else None.

    DVEIMPALA with the scalar critic is A3C and with the DVE critic Dynamic
    A3C; SAVN likewise SAVN and Dynamic SAVN. Other algorithms (DVEPPO) have
    no row in the paper's navigation table.
    """
    base = _BASE_NAMES.get(algorithm)
    head = config.get("dve_value_head")
    if head not in ("scalar", "dve"):
        return None
    method = base if head == "scalar" else f"Dynamic {base}"
    return method if method in PAPER_TABLE else None


def _navigation_info(checkpoint: str | os.PathLike | CheckpointInfo) -> CheckpointInfo:
    info = (
        checkpoint
        if isinstance(checkpoint, CheckpointInfo)
        else read_checkpoint(resolve_checkpoint(checkpoint))
    )
    if not is_navigation_checkpoint(info):
        raise AnalysisError(
            f"{info.path}: a checkpoint of env {info.config.get('env')!r}, not of "
            f"{NAVIGATION_ENV!r}: only navigation checkpoints are evaluated on a split"
        )
    if not info.is_dveppo:
        raise AnalysisError(
            f"{info.path}: a {info.algorithm} checkpoint; the navigation evaluation plays "
            "dve_rllib's ActorCriticRLModule (DVEPPO, DVEIMPALA or SAVN checkpoints)"
        )
    return info


def check_split(split: str) -> str:
    if split not in EVAL_SPLITS:
        raise AnalysisError(f"split {split!r}: allowed are {', '.join(EVAL_SPLITS)}")
    return split


# ---------------------------------------------------------------- env config


def navigation_env_config(
    config: Mapping[str, Any],
    split: str,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The env_config that evaluates a checkpoint's agent on ``split``.

    The training env_config, then the checkpoint's ``evaluation_config``
    env_config if that is for the same split (so ``rllib evaluate --split
    val`` plays what the evaluation runners played during training), then
    ``overrides``; ``split`` and ``seed`` are set last. Explicit ``scenes``
    that are not of ``split`` are dropped later (:func:`_split_scenes`).
    """
    check_split(split)
    env_config = dict(config.get("env_config") or {})
    evaluation = dict((config.get("evaluation_config") or {}).get("env_config") or {})
    if evaluation.get("split") == split:
        env_config.update(evaluation)
    env_config.update(overrides or {})
    for key in _RUNNER_KEYS:
        env_config.pop(key, None)
    env_config["split"] = split
    env_config["seed"] = int(seed)
    return env_config


def _split_scenes(env_config: dict[str, Any]) -> dict[str, Any]:
    """Keeps the explicit scenes of the split; with none left, the split's own scenes.

    A training config's explicit ``scenes`` are training scenes: evaluating
    on them would not be an evaluation on val or test.
    """
    from dve_rllib.navigation.env import NavigationEnv

    scenes = env_config.get("scenes")
    if scenes is None:
        return env_config
    if isinstance(scenes, str):
        scenes = [scenes]
    probe = NavigationEnv({**env_config, "scenes": None})  # builds no scene: names only
    of_split = {name for names in probe.scenes_by_room.values() for name in names}
    kept = [name for name in scenes if name in of_split]
    return {**env_config, "scenes": kept or None}


def _make_envs(env_config: dict[str, Any], num_envs: int):
    from dve_rllib.navigation.env import NavigationEnv

    try:
        return [
            NavigationEnv({**env_config, "vector_index": v, "num_envs_per_env_runner": num_envs})
            for v in range(num_envs)
        ]
    except (ValueError, ImportError, RuntimeError) as err:
        raise AnalysisError(f"env_config {env_config}: {err}") from None


# ---------------------------------------------------------------- playing


def play_navigation_episodes(
    module: Any,
    envs: Sequence[Any],
    num_episodes: int,
    *,
    explore: bool = True,
    seed: int = 0,
    progress: Progress | None = None,
) -> list[dict[str, Any]]:
    """Plays the first ``num_episodes`` episodes of the envs' evaluation sequence.

    ``envs`` are V NavigationEnvs of one split with vector_index v and
    num_envs_per_env_runner V (env v plays episodes v, v + V, ...); env v
    plays its share of the first ``num_episodes``. The module (an
    ActorCriticRLModule, in eval mode: no dropout) steps all unfinished envs
    in one batch with its recurrent state, which restarts from
    ``get_initial_state()`` with every episode. Returns one record per
    episode (``metrics.episode_metrics`` plus index, scene and target), in
    sequence order.
    """
    import torch
    from ray.rllib.core.columns import Columns

    require_positive(num_episodes=num_episodes)
    num_envs = len(envs)
    quotas = [num_episodes // num_envs + (v < num_episodes % num_envs) for v in range(num_envs)]
    initial = {k: torch.from_numpy(np.asarray(v)) for k, v in module.get_initial_state().items()}
    played = [0] * num_envs
    obs: list[Any] = [None] * num_envs
    states: list[dict[str, torch.Tensor]] = [{}] * num_envs
    generators: list[torch.Generator | None] = [None] * num_envs
    records: list[dict[str, Any]] = []

    def start(v: int) -> None:
        index = v + played[v] * num_envs
        # Reseeding each env with ``seed`` restarts its share of the sequence.
        obs[v], _ = envs[v].reset(seed=seed) if played[v] == 0 else envs[v].reset()
        states[v] = {k: t.clone() for k, t in initial.items()}
        sequence = np.random.SeedSequence([int(seed), index])
        generators[v] = torch.Generator().manual_seed(int(sequence.generate_state(1)[0]))

    for v in range(num_envs):
        if quotas[v]:
            start(v)
    module.eval()
    while len(records) < num_episodes:
        active = [v for v in range(num_envs) if played[v] < quotas[v]]
        batch = {
            Columns.OBS: {
                key: torch.from_numpy(np.stack([obs[v][key] for v in active]))[:, None]
                for key in obs[active[0]]
            },
            Columns.STATE_IN: {
                key: torch.stack([states[v][key] for v in active]) for key in initial
            },
        }
        with torch.no_grad():
            out = module.forward_exploration(batch)
        logits = out[Columns.ACTION_DIST_INPUTS][:, 0]
        state_out = out.get(Columns.STATE_OUT, {})
        for row, v in enumerate(active):
            if explore:
                probs = torch.softmax(logits[row], -1)
                action = int(torch.multinomial(probs, 1, generator=generators[v])[0])
            else:
                action = int(logits[row].argmax())
            obs[v], _, terminated, truncated, info = envs[v].step(action)
            states[v] = {key: state_out[key][row] for key in state_out}
            if not (terminated or truncated):
                continue
            record = metrics.record_of_final_info(info)
            index = v + played[v] * num_envs
            records.append(
                {"index": index, "scene": info["scene"], "target": info["target"], **record}
            )
            played[v] += 1
            if progress is not None:
                progress(len(records), num_episodes)
            if played[v] < quotas[v]:
                start(v)
    return sorted(records, key=lambda r: r["index"])


# ---------------------------------------------------------------- evaluation


def evaluate_navigation(
    checkpoint: str | os.PathLike | CheckpointInfo,
    split: str = DEFAULT_SPLIT,
    *,
    episodes: int | None = None,
    explore: bool = True,
    num_envs: int | None = None,
    seed: int = 0,
    env_config: Mapping[str, Any] | None = None,
    out: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """SAVN's metrics of a navigation checkpoint (or a trial's latest) on ``split``.

    ``episodes``: the first N of the split's evaluation sequence (default
    250 per room type, SAVN's); ``num_envs`` envs played in one batch
    (default 4; the report does not depend on it); ``seed`` chooses the
    episodes (the same for every checkpoint) and the sampled actions;
    ``env_config`` overrides keys of the checkpoint's env_config (see
    :func:`navigation_env_config`). The report: the keys of
    ``metrics.aggregate`` (``success``, ``spl``, ``total_reward``,
    ``episode_length``, ``<room_type>/...``, ``GreaterThan/<i>/...``), with
    checkpoint, algorithm, variant, label, split, episodes, explore, seed,
    env_config and ``per_episode``; also written to ``out`` as JSON. Returns
    it and the written paths. AnalysisError (naming the path or argument)
    before anything is played.
    """
    check_split(split)
    if episodes is not None:
        require_positive(episodes=episodes)
    if num_envs is not None:
        require_positive(num_envs=num_envs)
    check_out_file(out)
    info = _navigation_info(checkpoint)
    report = _evaluate(
        info,
        split,
        episodes=episodes,
        explore=explore,
        num_envs=DEFAULT_NUM_ENVS if num_envs is None else num_envs,
        seed=seed,
        overrides=env_config,
        progress=progress,
    )
    written = [write_file(out, json_bytes(report))] if out is not None else []
    return report, written


def _evaluate(
    info: CheckpointInfo,
    split: str,
    *,
    episodes: int | None,
    explore: bool,
    num_envs: int,
    seed: int,
    overrides: Mapping[str, Any] | None,
    progress: Progress | None,
    agent: Any = None,
) -> dict[str, Any]:
    from dve_rllib.procgen.evaluate import load_agent

    env_config = _split_scenes(
        navigation_env_config(info.config, split, seed=seed, overrides=overrides)
    )
    probe = _make_envs(env_config, 1)[0]
    room_types = list(probe.room_types)
    if episodes is None:
        episodes = DEFAULT_EPISODES_PER_ROOM_TYPE * len(room_types)
    num_envs = min(num_envs, episodes)
    envs = _make_envs(env_config, num_envs)
    agent = agent or load_agent(info.path)
    records = play_navigation_episodes(
        agent.module, envs, episodes, explore=explore, seed=seed, progress=progress
    )
    return navigation_report(
        records,
        checkpoint=info.path,
        algorithm=info.algorithm,
        variant=variant_of(info.config),
        label=agent_label(info),
        split=split,
        explore=explore,
        seed=seed,
        env_config=env_config,
        room_types=room_types,
    )


def navigation_report(records: Sequence[Mapping[str, Any]], **about: Any) -> dict[str, Any]:
    """The report of played episodes: ``about`` (checkpoint, split, ...), the aggregates, the episodes."""
    aggregated = metrics.aggregate(records)
    report: dict[str, Any] = {**about, **aggregated}
    report["episodes"] = len(records)
    if "checkpoint" in report:
        report["checkpoint"] = str(report["checkpoint"])
    report["per_episode"] = [dict(r) for r in records]
    return report


# ---------------------------------------------------------------- model selection


def find_trials(paths: Sequence[str | os.PathLike]) -> list[tuple[Path, list[Path]]]:
    """(trial directory, its checkpoints oldest first) for each path, in order.

    A path is a trial directory (``checkpoint_NNNNNN`` subdirectories, or
    Tune's params.json / result.json) or an experiment directory, whose
    trials are taken in name order. AnalysisError naming the path for a
    missing path, a file, a checkpoint directory, a trial without
    checkpoints and a directory that holds no trial.
    """
    if not paths:
        raise AnalysisError("no trial directory given")
    trials: list[tuple[Path, list[Path]]] = []
    for given in paths:
        path = Path(given).expanduser().resolve()
        if not path.exists():
            raise AnalysisError(f"{path}: no such trial directory")
        if not path.is_dir():
            raise AnalysisError(f"{path}: a trial directory is a directory, this is a file")
        if (path / ctor_file_name()).is_file():
            raise AnalysisError(
                f"{path}: a checkpoint, not a trial directory; pass the trial directory that "
                "holds its checkpoint_NNNNNN directories"
            )
        if _is_trial(path):
            members = [path]
        else:
            members = sorted(p for p in path.iterdir() if p.is_dir() and _is_trial(p))
            if not members:
                raise AnalysisError(
                    f"{path}: neither a trial directory (checkpoint_NNNNNN, params.json) nor "
                    "an experiment directory of trials"
                )
        for trial in members:
            checkpoints = trial_checkpoints(trial)
            if not checkpoints:
                raise AnalysisError(
                    f"{trial}: a trial directory without checkpoints (no checkpoint_NNNNNN); "
                    "train with checkpoint_config checkpoint_frequency or checkpoint_at_end"
                )
            if trial not in (t for t, _ in trials):
                trials.append((trial, checkpoints))
    return trials


def _is_trial(path: Path) -> bool:
    return any((path / name).is_file() for name in TRIAL_FILES) or bool(trial_checkpoints(path))


def best_checkpoint(val_reports: Sequence[Mapping[str, Any]]) -> int:
    """Index of the best val report: highest success, ties by SPL, then the earliest."""
    if not val_reports:
        raise AnalysisError("no val reports to choose from")
    best = 0
    for i, report in enumerate(val_reports):
        key = (report["success"], report["spl"])
        if key > (val_reports[best]["success"], val_reports[best]["spl"]):
            best = i  # strictly better only: an equal later checkpoint keeps the earlier
    return best


def select_and_test(
    trial_dirs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    episodes: int | None = None,
    explore: bool = True,
    num_envs: int | None = None,
    seed: int = 0,
    env_config: Mapping[str, Any] | None = None,
    labels: Sequence[str] | None = None,
    log: Callable[[str], None] | None = None,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """SAVN's ``full_eval`` per trial: every checkpoint on val, the best one on test.

    Each of ``trial_dirs`` (trial or experiment directories, see
    :func:`find_trials`) gives one row: all its checkpoints evaluated on val
    (:func:`evaluate_navigation`'s episodes, seed and settings, so all
    checkpoints and trials see the same episodes), the best by success
    (ties: SPL, then the earliest) evaluated on test. ``labels`` replace the
    rows' labels (default: :func:`agent_label`, made unique with the trial
    name). Writes ``out/navigation_select.json`` (every val result, the
    chosen checkpoint and its test report per trial) and
    ``out/navigation_select.md`` (the paper's table) together, or neither.
    ``log(line)`` gets a line per evaluation, ``progress(done, total)`` the
    episodes of the running one.
    """
    if episodes is not None:
        require_positive(episodes=episodes)
    if num_envs is not None:
        require_positive(num_envs=num_envs)
    check_out_dir(out)
    trials = find_trials(trial_dirs)
    if labels is not None and len(labels) != len(trials):
        raise AnalysisError(
            f"labels: {len(labels)} given for {len(trials)} trials "
            f"({', '.join(t.name for t, _ in trials)})"
        )
    # Every checkpoint is read (and judged) before the first episode is played.
    infos = [[_navigation_info(c) for c in checkpoints] for _, checkpoints in trials]
    agents = [agent_label(i[-1]) for i in infos] if labels is None else list(labels)
    rows = list(agents)
    if labels is None:
        rows = [
            f"{label} [{trial.name}]" if rows.count(label) > 1 else label
            for label, (trial, _) in zip(rows, trials, strict=True)
        ]
    say = log or (lambda line: None)
    settings = {
        "episodes": episodes,
        "explore": explore,
        "num_envs": DEFAULT_NUM_ENVS if num_envs is None else num_envs,
        "seed": seed,
        "overrides": env_config,
        "progress": progress,
    }
    results = []
    for (trial, _), trial_infos, label, agent in zip(trials, infos, rows, agents, strict=True):
        val = []
        for k, info in enumerate(trial_infos, 1):
            say(f"{label}: {info.path.name} ({k}/{len(trial_infos)}) on val")
            report = _evaluate(info, "val", **settings)
            say(f"  val success {report['success']:.3f}, spl {report['spl']:.3f}")
            val.append(report)
        best = best_checkpoint(val)
        chosen = trial_infos[best]
        say(f"{label}: best on val {chosen.path.name}; on test")
        test = _evaluate(chosen, "test", **settings)
        say(f"  test success {test['success']:.3f}, spl {test['spl']:.3f}")
        results.append(
            {
                "trial": str(trial),
                "label": label,
                "agent": agent,  # the label shared by an agent's runs (seeds)
                "algorithm": chosen.algorithm,
                "variant": variant_of(chosen.config),
                "method": paper_method(chosen.algorithm, chosen.config),
                "val": [_without_episodes(r) for r in val],
                "chosen": str(chosen.path),
                "chosen_val": _without_episodes(val[best]),
                "test": test,
            }
        )
    report = {
        "selection": "best val success, ties by val SPL, then the earliest checkpoint",
        "paper": {
            name: {"spl": spl, "success": success, "total_reward": reward}
            for name, (spl, success, reward) in PAPER_TABLE.items()
        },
        "episodes": results[0]["test"]["episodes"],
        "explore": explore,
        "seed": seed,
        "trials": results,
    }
    written = write_files(
        out,
        {SELECT_JSON: json_bytes(report), SELECT_MARKDOWN: selection_markdown(report).encode()},
    )
    return report, written


def _without_episodes(report: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k != "per_episode"}


def _percent(report: Mapping[str, Any], key: str) -> str:
    value = report.get(key)
    return "–" if value is None else f"{100 * value:.1f}"


def _paper_rows(trials: Sequence[Mapping[str, Any]]) -> list[tuple[str, ...]]:
    """The main table: the paper's four rows in its order, each run beside its method's numbers.

    A method with no run keeps its row ("no run"), so the table always shows
    the paper's four; runs of no paper method (e.g. DVEPPO) come last.
    """
    rows = []

    def measured(t: Mapping[str, Any]) -> tuple[str, str, str]:
        test = t["test"]
        return _percent(test, "spl"), _percent(test, "success"), f"{test['total_reward']:.3f}"

    for method, (spl, success, reward) in PAPER_TABLE.items():
        paper = (f"{spl}", f"{success}", f"{reward}")
        runs = [t for t in trials if t.get("method") == method]
        for t in runs:
            rows.append((method, t["label"], *measured(t), *paper))
        if not runs:
            rows.append((method, "no run", "–", "–", "–", *paper))
    for t in trials:
        if t.get("method") not in PAPER_TABLE:
            rows.append(("–", t["label"], *measured(t), "–", "–", "–"))
    return rows


#: The paper's navigation metrics: (key of a test report, column header, scale, digits).
_TABLE_METRICS = (
    ("spl", "SPL (%)", 100.0, 1),
    ("success", "Success (%)", 100.0, 1),
    ("total_reward", "Total Reward", 1.0, 3),
)


def pooled_name(trial: Mapping[str, Any]) -> str:
    """The row a trial's test result is pooled into: its paper method where it has one
    (``method``), else its agent label without the trial name (``agent``), else its label."""
    return trial.get("method") or trial.get("agent") or trial["label"]


def agent_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's rows: per agent (its runs pooled, e.g. the seeds), mean and sample std.

    Each row: ``agent``, ``runs`` and, per metric of the paper's table
    (spl, success, total_reward, on test, at the selected checkpoints),
    ``<metric>_mean`` and ``<metric>_std`` (ddof 1; NaN for one run). Agents
    in the order of their first run.
    """
    by_agent: dict[str, list[Mapping[str, Any]]] = {}
    for trial in report["trials"]:
        by_agent.setdefault(pooled_name(trial), []).append(trial["test"])
    rows = []
    for agent, tests in by_agent.items():
        row: dict[str, Any] = {"agent": agent, "runs": len(tests)}
        for key, _, _, _ in _TABLE_METRICS:
            values = np.array([float(t[key]) for t in tests])
            row[f"{key}_mean"] = float(values.mean())
            row[f"{key}_std"] = float(values.std(ddof=1)) if len(values) > 1 else float("nan")
        rows.append(row)
    return rows


def _mean_std(row: Mapping[str, Any], key: str, scale: float, digits: int) -> str:
    mean, std = scale * row[f"{key}_mean"], scale * row[f"{key}_std"]
    return f"{mean:.{digits}f}" if row["runs"] == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def selection_markdown(report: Mapping[str, Any]) -> str:
    """The paper's navigation table (test results of the selected checkpoints) and SAVN's buckets."""
    trials = report["trials"]
    main = markdown_table(
        (
            "Method",
            "Agent",
            "SPL (%)",
            "Success (%)",
            "Total Reward",
            "Paper SPL (%)",
            "Paper Success (%)",
            "Paper Total Reward",
        ),
        _paper_rows(trials),
        align="llrrrrrr",
    )
    buckets = [metrics.bucket_name(b) for b in metrics.BUCKETS]
    bucket_header = ["Agent"]
    for name in buckets:
        bucket_header += [f"SPL {name} (%)", f"Success {name} (%)"]
    bucket_rows = []
    for t in trials:
        row = [t["label"]]
        for name in buckets:
            row += [_percent(t["test"], f"{name}/spl"), _percent(t["test"], f"{name}/success")]
        bucket_rows.append(row)
    chosen = markdown_table(
        ("Agent", "Chosen checkpoint", "Val SPL (%)", "Val Success (%)", "Checkpoints"),
        [
            (
                t["label"],
                Path(t["chosen"]).name,
                _percent(t["chosen_val"], "spl"),
                _percent(t["chosen_val"], "success"),
                len(t["val"]),
            )
            for t in trials
        ],
        align="llrrr",
    )
    first = trials[0]["test"]
    pooled = agent_rows(report)
    by_agent = markdown_table(
        (
            "Agent",
            "Runs",
            *(header for _, header, _, _ in _TABLE_METRICS),
            *(f"Paper {header}" for _, header, _, _ in _TABLE_METRICS),
        ),
        [
            (
                row["agent"],
                row["runs"],
                *(_mean_std(row, key, scale, digits) for key, _, scale, digits in _TABLE_METRICS),
                *(str(v) for v in PAPER_TABLE.get(row["agent"], ("–",) * len(_TABLE_METRICS))),
            )
            for row in pooled
        ],
        align="lr" + "r" * 2 * len(_TABLE_METRICS),
    )
    return "\n".join(
        [
            "## Navigation: test split, checkpoint selected on val",
            "",
            f"{first['episodes']} test episodes per agent (seed {report['seed']}, "
            f"{'sampled' if report['explore'] else 'greedy'} actions); the checkpoint with the "
            "best val success (ties: SPL, then the earliest).",
            "",
            "### The paper's rows: each agent's runs pooled (mean ± sample std over runs)",
            "",
            by_agent,
            "",
            "Method: the paper's row, from each run's algorithm and critic (DVEIMPALA: A3C, "
            "SAVN: SAVN; a DVE critic: Dynamic). The paper's numbers are on AI2-THOR "
            "(SAVN's test split, 12 asynchronous workers).",
            "",
            "### Each run",
            "",
            main,
            "",
            "### SAVN's buckets (episodes with shortest path length L >= 1 and >= 5)",
            "",
            markdown_table(bucket_header, bucket_rows, align="l" + "r" * 2 * len(buckets)),
            "",
            "### Selection on val",
            "",
            chosen,
            "",
        ]
    )
