"""`rllib results`: the paper's Table 1 and learning curves from many Tune trials.

Input: Ray Tune result directories written by ``rllib train file`` (every dir
holding ``params.json`` and ``result.json`` is a trial: one run of one game,
one variant and one seed). How evaluations are counted (a *report*: RLlib
repeats an evaluation's numbers in later rows) and where env steps come from
(``dve/env_steps``, which survives a Tune restore): docs/results.md.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.analysis.outputs import figure_png, markdown_table, prepare_out_dir, write_files
from dve_rllib.episode_metrics import NAV_EFFICIENCY_DISPLAY_SCALE, navigation_efficiency
from dve_rllib.variants import PAPER_GAMES, VARIANT_LABELS, VARIANTS, game_class, variant_of

LEVELS = ("test", "train")
# Where each level set's episode metrics are: the evaluation env runners play
# the unseen test levels (evaluation_config.env_config.level_split = "test"),
# the training env runners the training levels.
LEVEL_PREFIX = {"test": "evaluation/env_runners", "train": "env_runners"}
LEVEL_DESCRIPTION = {
    "test": "unseen test levels (evaluation env runners)",
    "train": "training levels (training env runners)",
}
DEFAULT_LAST_K = 3

# A Trial's variant is its label (Table 1's headers); the table's columns use the slug.
_SLUG_OF_LABEL = {variant.label: slug for slug, variant in VARIANTS.items()}

_DISPLAY_NAMES = {
    "bigfish": "BigFish",
    "bossfight": "BossFight",
    "caveflyer": "CaveFlyer",
    "chaser": "Chaser",
    "climber": "Climber",
    "coinrun": "CoinRun",
    "dodgeball": "DodgeBall",
    "fruitbot": "FruitBot",
    "heist": "Heist",
    "jumper": "Jumper",
    "leaper": "Leaper",
    "maze": "Maze",
    "miner": "Miner",
    "ninja": "Ninja",
    "plunder": "Plunder",
    "starpilot": "StarPilot",
}

# Table 1's two metric groups: (column prefix, Markdown header).
METRICS = (
    ("total_reward", "Total Reward"),
    ("navigation_efficiency_x1e-2", "Nav. Efficiency [×1e-2]"),
)

# Runs of one game whose lengths differ by more than this are flagged.
_LENGTH_TOLERANCE = 0.05


class IncompleteTrialError(AnalysisError):
    """A trial with no result rows yet, or that never reported the chosen metric.

    Separate from other AnalysisErrors so that ``--skip-incomplete`` can skip
    runs that are still starting or never evaluated, but not broken files.
    """


class ResultsWarning(UserWarning):
    """Something in the runs that makes the table less trustworthy, but not wrong input."""


@dataclass(frozen=True, eq=False)
class Trial:
    """One training run: which cell of Table 1 it belongs to, and its result rows.

    ``rows`` holds one row per training iteration (sorted, restored iterations
    deduplicated), with the nested result dicts flattened to ``a/b/c``
    columns; the per-row copy of the config is dropped (it is ``config``).
    """

    path: Path
    game: str
    variant: str
    seed: str
    config: dict[str, Any]
    rows: pd.DataFrame


@dataclass(frozen=True)
class FinalMetrics:
    """A run's final performance: the means over its last K reports of one level set."""

    total_reward: float
    episode_length: float
    navigation_efficiency: float  # total_reward / episode_length (not x 100)
    reports: int  # reports averaged: K, or fewer if the run reported fewer


# --------------------------------------------------------------------------- loading


def trial_dirs(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """The trial dirs under each path (itself, or found recursively), sorted, each once.

    Raises AnalysisError for a path that does not exist, is not a directory,
    or holds no trial dir (an empty run directory).
    """
    found: dict[Path, None] = {}
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise AnalysisError(f"{path}: no such file or directory")
        if not path.is_dir():
            raise AnalysisError(
                f"{path}: not a directory (pass a storage, experiment or trial directory)"
            )
        under = []
        for root, dirs, files in os.walk(path):
            if "params.json" in files and "result.json" in files:
                under.append(Path(root))
                dirs.clear()  # a trial's checkpoints hold no trials
            dirs.sort()
        if not under:
            raise AnalysisError(
                f"{path}: empty run directory: no trial directory (one with params.json "
                "and result.json) under it"
            )
        for trial_dir in under:
            found.setdefault(trial_dir.resolve(), None)
    return sorted(found)


def find_trials(paths: Iterable[str | os.PathLike]) -> list[Trial]:
    """Load every trial under the given storage / experiment / trial dirs."""
    return [load_trial(d) for d in trial_dirs(paths)]


def load_trial(trial_dir: str | os.PathLike) -> Trial:
    """Read one trial dir: its cell (game, variant, seed) from params.json, rows from result.json."""
    path = Path(trial_dir)
    config = _read_params(path / "params.json")
    game, variant = _cell_of(path, config)
    seed = config.get("seed")
    return Trial(
        path=path,
        game=game,
        variant=variant,
        # Without a fixed seed, distinct runs are distinct seeds.
        seed=path.name if seed is None else str(seed),
        config=config,
        rows=_read_results(path / "result.json"),
    )


def _read_params(path: Path) -> dict[str, Any]:
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AnalysisError(f"{path}: unreadable or malformed params.json: {err}") from err
    if not isinstance(config, dict):
        raise AnalysisError(
            f"{path}: malformed params.json: expected a JSON object, got {type(config).__name__}"
        )
    return config


def _cell_of(path: Path, config: dict[str, Any]) -> tuple[str, str]:
    """(game, variant) of a DVEPPO config; AnalysisError for anything else."""
    if "dve_value_head" not in config:
        dve_keys = sorted(k for k in config if k.startswith("dve_"))
        raise AnalysisError(
            f"{path}: not a DVEPPO run: params.json has no 'dve_value_head' (found "
            f"{len(config)} keys, env={config.get('env')!r}, dve_* keys: {dve_keys or 'none'})"
        )
    slug = variant_of(config)
    if slug is None:
        head, schedule = config["dve_value_head"], config.get("dve_cc_schedule", "off")
        raise AnalysisError(
            f"{path}: unknown DVEPPO variant: dve_value_head={head!r}, dve_cc_schedule={schedule!r}"
        )
    env_config = config.get("env_config")
    game = env_config.get("env_name") if isinstance(env_config, dict) else None
    if not isinstance(game, str) or not game:
        raise AnalysisError(
            f"{path}: params.json has no env_config.env_name (env={config.get('env')!r}, "
            f"env_config={env_config!r}); the game of a run is its ProcGen env_name"
        )
    return game, VARIANTS[slug].label


def _read_results(path: Path) -> pd.DataFrame:
    """The rows of a result.json, flattened to ``a/b/c`` columns as Tune flattens them."""
    from ray.tune.utils import flatten_dict

    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise AnalysisError(f"{path}: unreadable result.json: {err}") from err
    lines = [(number, line) for number, line in enumerate(text.splitlines(), 1) if line.strip()]
    rows = []
    for number, line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            if number == lines[-1][0] and not text.endswith("\n"):
                # Tune appends whole lines; an unterminated last one is being written.
                warnings.warn(
                    f"{path}: ignoring the unfinished last line {number} (run still writing?)",
                    ResultsWarning,
                    stacklevel=2,
                )
                continue
            raise AnalysisError(f"{path}: line {number}: malformed JSON: {err}") from err
        if not isinstance(row, dict) or not isinstance(row.get("training_iteration"), int):
            raise AnalysisError(
                f"{path}: line {number}: malformed result row: expected a JSON object with "
                "an integer training_iteration"
            )
        row.pop("config", None)  # a copy of params.json in every row
        rows.append(flatten_dict(row, delimiter="/"))
    if not rows:
        raise IncompleteTrialError(f"{path}: no result rows yet (the trial never reported)")
    frame = pd.DataFrame.from_records(rows)
    # After a Tune restore, the iterations after the checkpoint are reported again.
    frame = frame.drop_duplicates("training_iteration", keep="last")
    return frame.sort_values("training_iteration", ignore_index=True)


# --------------------------------------------------------------------------- metrics


def _check_levels(levels: str) -> str:
    if levels not in LEVELS:
        raise ValueError(f"levels must be one of {LEVELS}, got {levels!r}")
    return levels


def _env_steps(trial: Trial) -> pd.Series:
    """Env steps at each row: DVEPPO's restore-proof count, else RLlib's lifetime counter."""
    for key in ("dve/env_steps", "num_env_steps_sampled_lifetime"):
        if key in trial.rows:
            return trial.rows[key]
    raise AnalysisError(f"{trial.path}: result rows have no env step count (dve/env_steps)")


def level_reports(trial: Trial, levels: str) -> pd.DataFrame:
    """The trial's reports of one level set, in order (see the module docstring for "report").

    Columns: training_iteration, env_steps, total_reward, episode_length.
    Raises IncompleteTrialError, naming the trial dir and the key, if the run
    never reported the metric.
    """
    prefix = LEVEL_PREFIX[_check_levels(levels)]
    rows = trial.rows
    keys = {
        "total_reward": f"{prefix}/episode_return_mean",
        "episode_length": f"{prefix}/episode_len_mean",
    }
    finite = pd.Series(True, index=rows.index)
    for key in keys.values():
        values = pd.to_numeric(rows[key], errors="coerce") if key in rows else None
        if values is None or not np.isfinite(values).any():
            evaluated = any(c.startswith("evaluation/") for c in rows.columns)
            never = levels == "test" and not evaluated
            hint = "; evaluation never ran (evaluation_interval)" if never else ""
            raise IncompleteTrialError(
                f"{trial.path}: never reported {key}, the metric of the "
                f"{LEVEL_DESCRIPTION[levels]}{hint}"
            )
        finite &= np.isfinite(values)
    env_steps = _env_steps(trial)
    reported = rows[finite]
    signature = [
        c for c in (f"{prefix}/weights_seq_no", f"{prefix}/num_episodes_lifetime") if c in rows
    ]
    if signature:  # drop the repeats of the previous report
        sig = reported[signature]
        reported = reported[sig.ne(sig.shift()).any(axis=1)]
    out = pd.DataFrame(
        {
            "training_iteration": reported["training_iteration"],
            "env_steps": env_steps[reported.index],
            **{name: pd.to_numeric(reported[key]) for name, key in keys.items()},
        }
    )
    return out.reset_index(drop=True)


def final_metrics(trial: Trial, levels: str = "test", last_k: int = DEFAULT_LAST_K) -> FinalMetrics:
    """Final performance of a run: mean reward and length over its last ``last_k`` reports.

    Navigation efficiency is the ratio of those two means (the paper's mean
    reward / mean episode length), not the mean of per-report ratios.
    """
    if last_k < 1:
        raise ValueError(f"last_k must be >= 1, got {last_k}")
    last = level_reports(trial, levels).tail(last_k)
    reward = float(last["total_reward"].mean())
    length = float(last["episode_length"].mean())
    return FinalMetrics(
        total_reward=reward,
        episode_length=length,
        navigation_efficiency=navigation_efficiency(reward, length),
        reports=len(last),
    )


# --------------------------------------------------------------------------- table 1


def _game_order(game: str) -> tuple[int, int, str]:
    return (0, PAPER_GAMES.index(game), "") if game in PAPER_GAMES else (1, 0, game)


def _column(metric: str, variant: str, stat: str) -> str:
    """A Table 1 column, by the variant's slug: ``total_reward_sparse_dve_mean``."""
    return f"{metric}_{_SLUG_OF_LABEL[variant]}_{stat}"


def _cells(trials: Sequence[Trial]) -> dict[tuple[str, str], list[Trial]]:
    """Trials by (game, variant), refusing two runs of one cell that claim the same seed."""
    cells: dict[tuple[str, str], dict[str, Trial]] = {}
    for trial in trials:
        seeds = cells.setdefault((trial.game, trial.variant), {})
        if trial.seed in seeds:
            raise AnalysisError(
                f"{trial.path}: same game ({trial.game}), variant ({trial.variant}) and seed "
                f"({trial.seed}) as {seeds[trial.seed].path}; one run per seed, pass only one"
            )
        seeds[trial.seed] = trial
    return {cell: list(seeds.values()) for cell, seeds in cells.items()}


def _final_value(final: FinalMetrics, metric: str) -> float:
    if metric == "total_reward":
        return final.total_reward
    return final.navigation_efficiency * NAV_EFFICIENCY_DISPLAY_SCALE


def table1(
    trials: Sequence[Trial], levels: str = "test", last_k: int = DEFAULT_LAST_K
) -> pd.DataFrame:
    """Table 1: one row per game, mean/std/n over seeds of each variant's final metrics.

    Index: game (the paper's class-1 then class-2 order, then the other games
    by name). Columns: ``environment``, ``class`` (1, 2 or <NA>),
    ``<metric>_<variant>_{mean,std,n}`` for metric in total_reward /
    navigation_efficiency_x1e-2 and variant in ppo / dve / sparse_dve (std
    is the sample std, NaN for one run; n = 0 where a variant has no run),
    ``levels`` and ``last_k``. Warns (ResultsWarning) where the pooled runs
    are not comparable: different env_config or dve_* settings, unequal
    lengths, fewer than last_k reports, evaluation not on test levels.
    """
    _check_levels(levels)
    if not trials:
        raise AnalysisError("no trials to tabulate")
    cells = _cells(trials)
    finals = {t: final_metrics(t, levels, last_k) for t in trials}
    _warn_incomparable(trials, cells, finals, levels, last_k)

    records = []
    for game in sorted({t.game for t in trials}, key=_game_order):
        record: dict[str, Any] = {
            "game": game,
            "environment": _DISPLAY_NAMES.get(game, game),
            "class": game_class(game),
        }
        for metric, _ in METRICS:
            for variant in VARIANT_LABELS:
                runs = [finals[t] for t in cells.get((game, variant), [])]
                series = pd.Series([_final_value(f, metric) for f in runs], dtype=float)
                # NaN mean without runs, NaN std with one
                record[_column(metric, variant, "mean")] = series.mean()
                record[_column(metric, variant, "std")] = series.std(ddof=1)
                record[_column(metric, variant, "n")] = len(runs)
        record["levels"] = levels
        record["last_k"] = last_k
        records.append(record)
    frame = pd.DataFrame.from_records(records).set_index("game")
    frame["class"] = frame["class"].astype("Int64")
    return frame


def _warn_incomparable(
    trials: Sequence[Trial],
    cells: dict[tuple[str, str], list[Trial]],
    finals: dict[Trial, FinalMetrics],
    levels: str,
    last_k: int,
) -> None:
    def warn(message: str) -> None:
        warnings.warn(message, ResultsWarning, stacklevel=3)

    for trial in trials:
        final = finals[trial]
        if final.reports < last_k:
            warn(
                f"{trial.path}: only {final.reports} {levels}-level report(s), "
                f"fewer than last_k = {last_k}"
            )
        if levels == "test":
            eval_env = (trial.config.get("evaluation_config") or {}).get("env_config")
            split = (eval_env if isinstance(eval_env, dict) else trial.config["env_config"]).get(
                "level_split"
            )
            if split != "test":
                warn(
                    f"{trial.path}: its evaluation did not play the unseen test levels "
                    f"(evaluation env_config level_split={split!r})"
                )
    by_game: dict[str, list[Trial]] = {}
    for trial in trials:
        by_game.setdefault(trial.game, []).append(trial)
    for game, runs in by_game.items():
        if len({json.dumps(t.config.get("env_config"), sort_keys=True) for t in runs}) > 1:
            warn(f"{game}: the runs have different env_config; their variants are not comparable")
        steps = {t.path: int(_env_steps(t).iloc[-1]) for t in runs}
        shortest = min(steps, key=steps.__getitem__)
        if steps[shortest] < (1 - _LENGTH_TOLERANCE) * max(steps.values()):
            warn(
                f"{game}: runs of unequal length ({steps[shortest]:,} to {max(steps.values()):,} "
                f"env steps; shortest: {shortest}); final performance compares unequal training"
            )
    for (game, variant), runs in cells.items():
        keys = sorted({k for t in runs for k in t.config if k.startswith("dve_")})
        differing = [k for k in keys if len({json.dumps(t.config.get(k)) for t in runs}) > 1]
        if differing:
            warn(f"{game} {variant}: pooling runs with different {', '.join(differing)} as seeds")


def _format_cell(mean: float, std: float, n: int, bold: bool) -> str:
    if n == 0:
        return "—"
    text = f"{mean:.2f}" if n == 1 else f"{mean:.2f} ± {std:.2f}"
    return f"**{text}**" if bold else text


def table1_markdown(table: pd.DataFrame) -> str:
    """Table 1 as Markdown in the paper's layout: best variant of each metric in bold.

    A metric is bolded only where at least two variants have runs (ties: all).
    """
    header = ["Class", "Environment"] + [
        f"{title}: {variant}" for _, title in METRICS for variant in VARIANT_LABELS
    ]
    rows = []
    previous_class: object = "none yet"
    for _, row in table.iterrows():
        klass = None if pd.isna(row["class"]) else int(row["class"])
        label = "" if klass == previous_class else (f"Class {klass}" if klass else "Other")
        previous_class = klass
        cells = [label, row["environment"]]
        for metric, _ in METRICS:
            means = {
                v: row[_column(metric, v, "mean")]
                for v in VARIANT_LABELS
                if row[_column(metric, v, "n")] > 0
                and math.isfinite(row[_column(metric, v, "mean")])
            }
            best = max(means.values()) if len(means) >= 2 else None
            for v in VARIANT_LABELS:
                cells.append(
                    _format_cell(
                        row[_column(metric, v, "mean")],
                        row[_column(metric, v, "std")],
                        int(row[_column(metric, v, "n")]),
                        bold=best is not None and means.get(v) == best,
                    )
                )
        rows.append(cells)

    levels, last_k = table["levels"].iloc[0], int(table["last_k"].iloc[0])
    source = "evaluation reports" if levels == "test" else "training-iteration reports"
    counts = "; ".join(
        f"{row['environment']} "
        + "/".join(str(int(row[_column("total_reward", v, "n")])) for v in VARIANT_LABELS)
        for _, row in table.iterrows()
    )
    single = any((table[_column("total_reward", v, "n")] == 1).any() for v in VARIANT_LABELS)
    notes = [
        f"Final performance on the {LEVEL_DESCRIPTION[levels]}: per run, the mean of its last "
        f"{last_k} {source}. Cells: mean ± sample std (ddof = 1) over runs; bold: the best "
        "variant. Navigation efficiency = mean total reward / mean episode length, × 100.",
        f"Runs per cell ({'/'.join(VARIANT_LABELS)}): {counts}."
        + (" A cell with n = 1 shows no ±." if single else ""),
    ]
    title = "**Table 1: final performance comparison.**"
    lines = markdown_table(header, rows, align="ll" + "r" * (len(header) - 2))
    return "\n".join([title, "", lines, "", *notes]) + "\n"


# --------------------------------------------------------------------------- writing


def write_table(table: pd.DataFrame, out_dir: str | os.PathLike) -> list[Path]:
    """Write ``table1.md`` (the paper's layout) and ``table1.csv`` (the numbers) to out_dir."""
    path = prepare_out_dir(out_dir)
    files = {
        "table1.md": table1_markdown(table).encode(),
        "table1.csv": table.to_csv().encode(),
    }
    return write_files(path, files)


# --------------------------------------------------------------------------- curves


def learning_curve(trials: Sequence[Trial], levels: str = "test") -> pd.DataFrame:
    """Mean, min and max over runs of reward and episode length against env steps.

    The grid is every env step at which some run reported; each run is
    linearly interpolated onto it within its own first..last report (NaN
    outside), so where fewer runs reach a step the statistics cover the runs
    that reached it (column ``n``).
    """
    reports = [level_reports(t, levels).sort_values("env_steps") for t in trials]
    grid = np.unique(np.concatenate([r["env_steps"].to_numpy(float) for r in reports]))
    out: dict[str, np.ndarray] = {"env_steps": grid}
    for metric in ("total_reward", "episode_length"):
        per_run = np.full((len(reports), len(grid)), np.nan)
        for i, r in enumerate(reports):
            x, y = r["env_steps"].to_numpy(float), r[metric].to_numpy(float)
            inside = (grid >= x[0]) & (grid <= x[-1])
            per_run[i, inside] = np.interp(grid[inside], x, y)
        out[f"{metric}_mean"] = np.nanmean(per_run, axis=0)
        out[f"{metric}_min"] = np.nanmin(per_run, axis=0)
        out[f"{metric}_max"] = np.nanmax(per_run, axis=0)
    out["n"] = np.isfinite(per_run).sum(axis=0)
    return pd.DataFrame(out)


def _curve_filename(game: str) -> str:
    return f"curves_{re.sub(r'[^A-Za-z0-9_.-]', '_', game)}.png"


def plot_learning_curves(
    trials: Sequence[Trial], out_dir: str | os.PathLike, levels: str = "test"
) -> list[Path]:
    """One PNG per game, ``curves_<game>.png``: reward and episode length against env steps.

    One line per variant (the mean over its runs, see learning_curve) with a
    band from the min to the max over runs (``figures.learning_curves_figure``).
    """
    from dve_rllib.analysis.figures import learning_curves_figure

    _check_levels(levels)
    prepare_out_dir(out_dir)
    cells = _cells(trials)
    files = {}
    for game in sorted({t.game for t in trials}, key=_game_order):
        curves = [
            (_SLUG_OF_LABEL[variant], variant, learning_curve(runs, levels), len(runs))
            for variant in VARIANT_LABELS
            if (runs := cells.get((game, variant)))
        ]
        title = (
            f"{_DISPLAY_NAMES.get(game, game)}: {LEVEL_DESCRIPTION[levels]}; "
            "mean over runs, band = min to max"
        )
        files[_curve_filename(game)] = figure_png(
            learning_curves_figure(title, curves), tight=False
        )
    return write_files(out_dir, files)


# --------------------------------------------------------------------------- all of it


@dataclass(frozen=True)
class Results:
    """What :func:`tabulate` read and wrote."""

    trial_dirs: list[Path]  # every trial dir found
    trials: list[Trial]  # the ones tabulated (without the skipped)
    table: pd.DataFrame  # table1()
    written: list[Path]  # table1.md, table1.csv, curves_<game>.png


def tabulate(
    paths: Iterable[str | os.PathLike],
    out: str | os.PathLike,
    *,
    levels: str = "test",
    last_k: int = DEFAULT_LAST_K,
    skip_incomplete: bool = False,
    log: Callable[[str], None] | None = None,
) -> Results:
    """Table 1 and the learning curves of every trial under ``paths``, written into ``out``.

    ``levels`` and ``last_k`` as in :func:`table1`. A trial with no result
    rows yet, or that never reported the chosen levels, is an error, or with
    ``skip_incomplete`` skipped with a ResultsWarning. ``log`` gets a line
    per trial read. AnalysisError if no trial is left.
    """
    say = log or (lambda line: None)
    paths = list(paths)
    dirs = trial_dirs(paths)
    say(f"reading {len(dirs)} trial director{'y' if len(dirs) == 1 else 'ies'}")
    trials = []
    for number, trial_dir in enumerate(dirs, 1):
        try:
            trial = load_trial(trial_dir)
            reports = len(level_reports(trial, levels))
        except IncompleteTrialError as err:
            if not skip_incomplete:
                raise
            warnings.warn(f"skipped: {err}", ResultsWarning, stacklevel=2)
            continue
        say(
            f"  [{number}/{len(dirs)}] {trial.game} {trial.variant} seed {trial.seed}: "
            f"{len(trial.rows)} iterations, {reports} {levels}-level reports  ({trial_dir})"
        )
        trials.append(trial)
    if not trials:
        raise AnalysisError(f"{', '.join(map(str, paths))}: no complete trial to tabulate")
    cells = _cells(trials)
    summary = "; ".join(
        f"{game}: "
        + ", ".join(f"{v} x{len(cells[(game, v)])}" for v in VARIANT_LABELS if (game, v) in cells)
        for game in sorted({t.game for t in trials}, key=_game_order)
    )
    say(f"loaded {len(trials)} trial{'' if len(trials) == 1 else 's'}: {summary}")
    table = table1(trials, levels, last_k)
    written = write_table(table, out) + plot_learning_curves(trials, out, levels)
    return Results(trial_dirs=dirs, trials=trials, table=table, written=written)
