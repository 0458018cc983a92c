"""``rllib analyze true-values | clusters | aic | decompose | navigation-select``: the analyses.

The commands of ``dve_rllib.analysis.true_values``, ``.value_clusters``,
``.decomposition`` and ``dve_rllib.navigation.select`` (SAVN's model selection). Each
writes its files (PNG, JSON, Markdown) into ``--out DIR``.

Each command is one row of :data:`ANALYSES`: its name, help and description,
its flags (parent parsers and its own arguments), the analysis function it
calls and how the parsed flags become that function's arguments. One runner,
:func:`run_analysis`, calls any of them.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from dve_rllib.analysis.mixtures import COVARIANCE_TYPES, DEFAULT_N_INIT  # numpy only
from dve_rllib.checkpoint.loading import CheckpointError
from dve_rllib.cli import common

TRUE_VALUES_DESCRIPTION = """\
The supplementary's "true MDP-specific value functions". For each of K (--levels)
training levels M_i, a copy of the trained module whose parameters are all
frozen except the critic head is fine-tuned on M_i alone (value loss only,
--steps Adam steps on the discounted returns of --episodes-per-level episodes);
every such head i then values J (--states) states s_j drawn from the episodes
of all K levels, giving the [K levels x J states] matrix V(s_j, M_i).

Writes DIR/true_values.npz (the input of `rllib analyze clusters` and `aic`),
DIR/true_values.json (a summary, with the fine-tuning error per level) and
DIR/true_values.png (a heatmap).
"""

CLUSTERS_DESCRIPTION = """\
The clustering hypothesis (paper Fig. 1). Per state s_j: the histogram of the
true values V(s_j, M_i) over the levels with a GMM (components chosen by AIC
over 1..--max-components) overlaid, next to the histogram of the trained
critic's V_hat over the --neighbours states nearest to s_j in CNN feature space
(from other episodes, farther than --min-distance).

Writes DIR/clusters.png and DIR/clusters.json.
"""

AIC_DESCRIPTION = """\
The choice of N_b. Fits GMMs with C = 1..--max-components components to the
true-values matrix, each level one sample of its J-dimensional value vector
(V(s_1, M_i), ..., V(s_J, M_i)), with per-state (diagonal) or spherical
covariance, and chooses N_b = argmin_C AIC. The curve is shown as AIC/N, N =
number of levels.

Writes DIR/aic.png and DIR/aic.json.
"""

DECOMPOSE_DESCRIPTION = """\
The implicit state-space decomposition of a Sparse DVE agent (paper sec. 8.1).
Plays episodes and assigns every step to the head with the largest alpha_i
(the sets S_i of the paper). Needs a DVE critic with N_b >= 2 heads.

Writes DIR/decomposition.json (share of steps per head, mean confusion
delta = 1 / (N_b sum_i alpha_i^2), mean alpha per head, head usage per level),
DIR/decomposition_tsne.png (t-SNE of the LSTM latents coloured by head) and
DIR/frames_head_<i>.png (frames among each head's most confident steps).
"""

NAVIGATION_SELECT_DESCRIPTION = """\
SAVN's model selection (full_eval) for navigation agents. For each trial
directory (or each trial of an experiment directory): every checkpoint_NNNNNN
is evaluated on the val split, the best by val success (ties: val SPL, then
the earliest checkpoint) is evaluated on the test split. All evaluations play
the same episodes: the first --episodes of each split's fixed sequence
(default 250 per room type, SAVN's), chosen by --seed.

Writes DIR/navigation_select.json (every val result, the chosen checkpoint and
its test report per trial) and DIR/navigation_select.md: the paper's
navigation table (one row per trial, labelled by its variant, A3C for a
scalar critic and Dynamic A3C for a DVE critic; SPL and Success in %, Total
Reward), SAVN's GreaterThan/1 and /5 buckets and the selection on val.
"""

EPILOG = """\
examples:
  rllib analyze true-values results/x/checkpoint_000100 --levels 50 --states 1000 --out analysis
  rllib analyze clusters analysis/true_values.npz --states 4 --neighbours 200 --out analysis
  rllib analyze aic analysis/true_values.npz --max-components 10 --out analysis
  rllib analyze decompose results/x/checkpoint_000100 --episodes 20 --out analysis
  rllib analyze navigation-select results/nav/DVEIMPALA_navigation_00000 \
      results/nav/DVEIMPALA_navigation_00001 --out nav_table
"""


#: An argument of a command: ``parser.add_argument(*flags, **options)``.
Argument = tuple[tuple[str, ...], dict[str, Any]]


def arg(*flags: str, **options: Any) -> Argument:
    """One argument, as ``add_argument`` takes it."""
    return flags, options


@dataclasses.dataclass(frozen=True)
class OneOf:
    """Arguments of which at most one may be given (a mutually exclusive group)."""

    arguments: tuple[Argument, ...]


@dataclasses.dataclass(frozen=True)
class Analysis:
    """One ``rllib analyze`` command.

    `function` ("module:name", imported when the command runs) is called as
    ``function(*positional, **keywords, **extra)``: `positional` and the
    values of `keywords` name attributes of the parsed arguments (a callable
    value computes the argument from them), `extra` are the runner's
    helpers (``log``: a line printer; ``progress``: see `progress`). It
    returns ``(report, written paths)``; `show` prints what the command says
    about the report before the written paths are listed.
    """

    name: str
    help: str
    description: str
    parents: Callable[[], list[argparse.ArgumentParser]]  # built anew: argparse copies them
    arguments: tuple[Argument | OneOf, ...]
    function: str
    positional: tuple[str, ...]
    keywords: Mapping[str, str | Callable[[argparse.Namespace], Any]]
    log: bool = False
    #: The progress reporter passed as ``progress=``, if any: a context
    #: manager built from the parsed arguments that yields the callback.
    progress: Callable[[argparse.Namespace], contextlib.AbstractContextManager] | None = None
    show: Callable[[Any, argparse.Namespace], None] | None = None


def same(*names: str) -> dict[str, str]:
    """Keyword arguments that take the parsed argument of the same name."""
    return {name: name for name in names}


def _explore(args: argparse.Namespace) -> bool:
    return not args.deterministic


def _dveppo_checkpoint(more: str = "") -> argparse.ArgumentParser:
    """CHECKPOINT and --trust-checkpoint (the analyses that load a checkpoint verify it)."""
    parent = common.checkpoint_parent(f"a checkpoint_NNNNNN directory of a DVEPPO trial{more}")
    common.add_trust_checkpoint(parent)
    return parent


def _true_values_file() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "true_values",
        type=Path,
        metavar="TRUE_VALUES",
        help="a true_values.npz of `rllib analyze true-values`",
    )
    return parent


def _mixtures(largest: str) -> argparse.ArgumentParser:
    """``--max-components`` and ``--n-init``: the GMMs of ``clusters`` and ``aic``."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--max-components",
        type=common.positive_int,
        default=10,
        metavar="C",
        help=f"{largest} (default %(default)s)",
    )
    parent.add_argument(
        "--n-init",
        type=common.positive_int,
        default=DEFAULT_N_INIT,
        metavar="N",
        help="EM initializations per GMM fit (default %(default)s)",
    )
    return parent


@contextlib.contextmanager
def _progress_bar(total: int, desc: str, unit: str) -> Iterator[Callable[..., None]]:
    """A tqdm bar, shown from the first step on (not for input refused before any work).

    Yields ``progress(done, total=None)``: ``done`` steps of ``total`` are done
    (the analyses that report their total pass it; the bar's is fixed).
    """
    from tqdm import tqdm

    bar = None

    def progress(done: int, _total: int | None = None) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, desc=desc, unit=unit)
        bar.update(done - bar.n)

    try:
        yield progress
    finally:
        if bar is not None:
            bar.close()


def _episode_lines(args: argparse.Namespace) -> contextlib.AbstractContextManager:
    """``progress(done, total)`` printing 'episodes done/total' every tenth of the way."""

    def progress(done: int, total: int) -> None:
        step = max(1, total // 10)
        if done == total or done % step == 0:
            print(f"    episodes {done}/{total}", flush=True)

    return contextlib.nullcontext(progress)


def _show_aic(report: dict, args: argparse.Namespace) -> None:
    print(
        f"N_b = argmin AIC = {report['num_heads']} "
        f"(C = 1..{args.max_components}, {report['levels']} levels)"
    )


def _show_decomposition(report: dict, args: argparse.Namespace) -> None:
    shares = ", ".join(f"head {i} {share:.1%}" for i, share in enumerate(report["share_per_head"]))
    print(f"{report['steps']} steps: {shares}; mean confusion {report['mean_confusion']:.3f}")


def _show_navigation_table(report: dict, args: argparse.Namespace) -> None:
    for trial in report["trials"]:
        test = trial["test"]
        print(
            f"{trial['label']}: {trial['chosen']} on test: SPL {100 * test['spl']:.1f} %, "
            f"success {100 * test['success']:.1f} %, total reward {test['total_reward']:.3f}"
        )


ANALYSES: tuple[Analysis, ...] = (
    Analysis(
        name="true-values",
        help="true per-level value functions V(s_j, M_i) from per-level fine-tuned critic heads",
        description=TRUE_VALUES_DESCRIPTION,
        parents=lambda: [
            _dveppo_checkpoint(),
            common.num_envs_parent(),
            common.seed_parent("seed of the level choice, the actions, the states"),
            common.out_dir_parent(),
        ],
        arguments=(
            arg(
                "--levels",
                type=common.positive_int,
                default=50,
                metavar="K",
                help="training levels K (paper Fig. 1: 50)",
            ),
            arg(
                "--states",
                type=common.positive_int,
                default=1000,
                metavar="J",
                help="states J (paper: 1000)",
            ),
            arg(
                "--episodes-per-level",
                type=common.positive_int,
                default=4,
                metavar="E",
                help="episodes played per level (default %(default)s)",
            ),
            arg(
                "--steps",
                type=common.positive_int,
                default=500,
                metavar="S",
                help="Adam steps per level's head (default %(default)s)",
            ),
            arg(
                "--lr",
                type=common.positive_float,
                default=1e-3,
                help="Adam learning rate (default %(default)s)",
            ),
        ),
        function="dve_rllib.analysis.true_values:estimate_true_values",
        positional=("checkpoint", "out"),
        keywords=same("levels", "states", "episodes_per_level", "steps", "lr", "num_envs", "seed"),
        log=True,
    ),
    Analysis(
        name="clusters",
        help="clustering hypothesis (Fig. 1): V(s, M_i) over levels with a GMM vs the critic's "
        "V_hat on similar states",
        description=CLUSTERS_DESCRIPTION,
        parents=lambda: [
            _true_values_file(),
            _mixtures("largest GMM tried"),
            common.seed_parent("seed of the state choice and the GMMs"),
            common.out_dir_parent(),
        ],
        arguments=(
            OneOf(
                (
                    arg(
                        "--state",
                        type=common.non_negative_int,
                        action="append",
                        metavar="J",
                        help="state index j (repeatable)",
                    ),
                    arg(
                        "--states",
                        type=common.positive_int,
                        default=4,
                        metavar="N",
                        help="N states drawn at random (default %(default)s)",
                    ),
                )
            ),
            arg(
                "--neighbours",
                type=common.positive_int,
                default=200,
                metavar="K",
                help="similar states k (paper: 200)",
            ),
            arg(
                "--min-distance",
                type=float,
                default=0.0,
                metavar="D",
                help="duplicate filter on ||phi(s_j) - phi(s)|| (default %(default)s)",
            ),
        ),
        function="dve_rllib.analysis.value_clusters:value_clusters",
        positional=("true_values", "out"),
        keywords=same(
            "state", "states", "neighbours", "min_distance", "max_components", "n_init", "seed"
        ),
    ),
    Analysis(
        name="aic",
        help="choice of N_b: AIC/N of GMMs with 1..max components on the [levels x states] values",
        description=AIC_DESCRIPTION,
        parents=lambda: [
            _true_values_file(),
            _mixtures("largest C (paper: 10)"),
            common.seed_parent("seed of the GMMs"),
            common.out_dir_parent(),
        ],
        arguments=(
            arg(
                "--covariance",
                choices=COVARIANCE_TYPES,
                default="diag",
                help="GMM covariance (default %(default)s)",
            ),
        ),
        function="dve_rllib.analysis.value_clusters:aic_choice",
        positional=("true_values", "out"),
        keywords=same("max_components", "covariance", "n_init", "seed"),
        progress=lambda args: _progress_bar(args.max_components, "fitting GMMs", "C"),
        show=_show_aic,
    ),
    Analysis(
        name="decompose",
        help="state-space decomposition of a Sparse DVE agent: steps per head, t-SNE, frames per "
        "head",
        description=DECOMPOSE_DESCRIPTION,
        parents=lambda: [
            _dveppo_checkpoint(" (N_b >= 2)"),
            common.episodes_parent(20),
            common.level_set_parent(
                "train", "the agent's training levels (default) or the disjoint unseen test levels"
            ),
            common.deterministic_parent(),
            common.num_envs_parent(),
            common.seed_parent("seed of the levels, actions and subsamples"),
            common.out_dir_parent(),
        ],
        arguments=(
            arg(
                "--tsne-points",
                type=common.positive_int,
                default=3000,
                metavar="N",
                help="steps in the t-SNE (default %(default)s)",
            ),
            arg(
                "--grid",
                type=common.positive_int,
                default=8,
                metavar="N",
                help="frames per side of each head's grid (default %(default)s)",
            ),
        ),
        function="dve_rllib.analysis.decomposition:decompose",
        positional=("checkpoint", "out"),
        keywords={
            **same("episodes", "levels"),
            "explore": _explore,
            **same("num_envs", "tsne_points", "grid", "seed"),
        },
        log=True,
        progress=lambda args: _progress_bar(args.episodes, "playing", "episode"),
        show=_show_decomposition,
    ),
    Analysis(
        name="navigation-select",
        help="navigation (SAVN's full_eval): every checkpoint on val, the best on test; the "
        "paper's navigation table",
        description=NAVIGATION_SELECT_DESCRIPTION,
        parents=lambda: [
            common.deterministic_parent(),
            common.num_envs_parent(4, "envs played in one batch (default %(default)s)"),
            common.seed_parent("seed of the episodes and the sampled actions"),
            common.out_dir_parent(),
            common.trust_checkpoint_parent(),
        ],
        arguments=(
            arg(
                "trials",
                type=Path,
                nargs="+",
                metavar="TRIAL_DIR",
                help="a trial directory with checkpoint_NNNNNN directories, or an experiment "
                "directory (each of its trials); one table row each",
            ),
            arg(
                "--episodes",
                type=common.positive_int,
                metavar="N",
                help="episodes per evaluation (default: 250 per room type, SAVN's)",
            ),
            arg(
                "--label",
                action="append",
                metavar="TEXT",
                help="the table label of each trial, in order (repeat once per trial; default: "
                "from the variant, e.g. A3C, Dynamic A3C (Sparse DVE))",
            ),
        ),
        function="dve_rllib.navigation.select:select_and_test",
        positional=("trials", "out"),
        keywords={
            "episodes": "episodes",
            "explore": _explore,
            **same("num_envs", "seed"),
            "labels": "label",
        },
        log=True,
        progress=_episode_lines,
        show=_show_navigation_table,
    ),
)


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Adds ``rllib analyze`` and one command per row of `ANALYSES`."""
    analyze = commands.add_parser(
        "analyze",
        help="the paper's analyses: true per-level values, value clusters, AIC choice of N_b, "
        "decomposition, navigation model selection",
        description="The paper's analyses of a trained agent. Each command writes its PNG, "
        "JSON and Markdown files into --out DIR.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    analyses = analyze.add_subparsers(dest="analysis", metavar="ANALYSIS", required=True)
    for analysis in ANALYSES:
        parser = analyses.add_parser(
            analysis.name,
            help=analysis.help,
            description=analysis.description,
            formatter_class=argparse.RawDescriptionHelpFormatter,
            parents=analysis.parents(),
        )
        for argument in analysis.arguments:
            if isinstance(argument, OneOf):
                group = parser.add_mutually_exclusive_group()
                for flags, options in argument.arguments:
                    group.add_argument(*flags, **options)
            else:
                flags, options = argument
                parser.add_argument(*flags, **options)
        parser.set_defaults(func=functools.partial(run_analysis, analysis))


def run_analysis(analysis: Analysis, args: argparse.Namespace) -> int:
    """Runs one ``rllib analyze`` command: calls its function, prints what it wrote."""
    if hasattr(args, "trust_checkpoint"):  # it loads checkpoints: verified before unpickling
        common.verified_checkpoints(_loaded_checkpoints(args), args.trust_checkpoint)
    module, _, name = analysis.function.partition(":")
    function = getattr(importlib.import_module(module), name)
    positional = [getattr(args, attribute) for attribute in analysis.positional]
    keywords = {
        key: value(args) if callable(value) else getattr(args, value)
        for key, value in analysis.keywords.items()
    }
    if analysis.log:
        keywords["log"] = _say
    progress = analysis.progress(args) if analysis.progress else contextlib.nullcontext()
    with progress as callback:
        if callback is not None:
            keywords["progress"] = callback
        report, written = function(*positional, **keywords)
    if analysis.show is not None:
        analysis.show(report, args)
    return _written(written)


def _loaded_checkpoints(args: argparse.Namespace) -> list[Path]:
    """The checkpoints the command will load: its CHECKPOINT, or every one of its trials.

    A path that is no checkpoint gives none: the analysis names that problem
    itself, in its own order (its --out first), before it unpickles anything.
    """
    from dve_rllib.checkpoint.loading import checkpoints_under, ctor_file_name, resolve_checkpoint

    if getattr(args, "checkpoint", None) is not None:
        try:
            checkpoint = resolve_checkpoint(args.checkpoint)
        except CheckpointError:
            return []
        return [checkpoint] if (checkpoint / ctor_file_name()).is_file() else []
    return [c for path in getattr(args, "trials", None) or () for c in checkpoints_under(path)]


def _say(line: str) -> None:
    print(line, flush=True)


def _written(paths: list[Path]) -> int:
    for path in paths:
        print(f"written: {path}")
    return common.EXIT_OK
