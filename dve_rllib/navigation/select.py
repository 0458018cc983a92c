"""SAVN's ``full_eval`` model selection (``rllib analyze navigation-select``).

:func:`select_and_test`: every checkpoint of a trial on val, the best by val
success (ties: val SPL, then the earliest checkpoint), that one on test; the
report and the paper's navigation table (``navigation.tables``) are written
together.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import check_out_dir, json_bytes, write_files
from dve_rllib.checkpoint.loading import ctor_file_name, is_trial_dir, trial_checkpoints
from dve_rllib.navigation.evaluate import (
    DEFAULT_NAVIGATION_NUM_ENVS,
    agent_label,
    evaluate_on_split,
    navigation_checkpoint,
)
from dve_rllib.navigation.tables import PAPER_TABLE, paper_method, selection_markdown
from dve_rllib.rollouts import Progress
from dve_rllib.variants import variant_of

SELECT_JSON = "navigation_select.json"
SELECT_MARKDOWN = "navigation_select.md"


def find_checkpointed_trials(paths: Sequence[str | os.PathLike]) -> list[tuple[Path, list[Path]]]:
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
        if is_trial_dir(path):
            members = [path]
        else:
            members = sorted(p for p in path.iterdir() if p.is_dir() and is_trial_dir(p))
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
    :func:`find_checkpointed_trials`) gives one row: all its checkpoints
    evaluated on val (``evaluate_navigation``'s episodes, seed and settings,
    so all checkpoints and trials see the same episodes), the best by success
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
    trials = find_checkpointed_trials(trial_dirs)
    if labels is not None and len(labels) != len(trials):
        raise AnalysisError(
            f"labels: {len(labels)} given for {len(trials)} trials "
            f"({', '.join(t.name for t, _ in trials)})"
        )
    # Every checkpoint is read (and judged) before the first episode is played.
    infos = [[navigation_checkpoint(c) for c in checkpoints] for _, checkpoints in trials]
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
        "num_envs": DEFAULT_NAVIGATION_NUM_ENVS if num_envs is None else num_envs,
        "seed": seed,
        "overrides": env_config,
        "progress": progress,
    }
    results = []
    for (trial, _), trial_infos, label, agent in zip(trials, infos, rows, agents, strict=True):
        val = []
        for k, info in enumerate(trial_infos, 1):
            say(f"{label}: {info.path.name} ({k}/{len(trial_infos)}) on val")
            report = evaluate_on_split(info, "val", **settings)
            say(f"  val success {report['success']:.3f}, spl {report['spl']:.3f}")
            val.append(report)
        best = best_checkpoint(val)
        chosen = trial_infos[best]
        say(f"{label}: best on val {chosen.path.name}; on test")
        test = evaluate_on_split(chosen, "test", **settings)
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
